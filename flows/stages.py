"""The pipeline's stages as file-to-file steps: read inputs from a derived directory,
call the pure stage functions in ``tasks/``, write outputs beside them.

Each stage declares its name, ALGORITHM_VERSION, parameters and the files it writes,
so a derived directory says exactly which stage made which file, and re-processing can
reuse the files of every stage whose chain is unchanged. Prefect wraps these in
``flows/pipeline.py``; nothing here imports Prefect.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from archive import qc
from archive.carriers import (
    CARRIER_FORMAT,
    carrier_files,
    load_capture,
    load_carrier,
    load_fields,
    save_capture,
    save_carrier,
)
from archive.description import write_description
from archive.layout import original_member
from archive.motion_parquet import COMPRESSION_LEVEL, write_motion_archive
from archive.store import write_json_atomic
from schemas import tables
from schemas.capture import Capture, flagged_as_missing, marker_indices_of
from schemas.conventions import (
    ACCEPT_FLAGGED_OPTION,
    ORIGIN_FLAGGED,
    ORIGIN_FLAGGED_MEANING,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
)
from schemas.description import DESCRIPTION_VERSION, README_FILE, SCHEMA_FILE
from schemas.markerset import available_markersets, load_markerset, markerset_sha256
from schemas.provenance import build_provenance, stage_record, version_key
from schemas.tables import MarkerSamples
from tasks import (
    export_bvh,
    export_c3d,
    export_exr,
    export_gltf,
    export_opensim,
    gapfill,
    ik,
    skeleton,
    validate,
)
from tasks import ingest as ingest_stage
from tasks.unmeasured_samples import OriginRuns

# The QC page is derived like any output: a change in its rendering is a new version
# (1.4.1: the same pixels, deflated by ISA-L).
QC_VERSION = "1.4.1"
# A marker set applies to a capture when this share of its labels is present.
MARKERSET_MIN_COVERAGE = 0.9


# What the exported files carry of the provenance. Version 2: the record without the
# fields of one run (created_utc, flow_run_id), which stay in provenance.json beside
# them, so that a derived file's bytes depend only on its inputs and stage versions
# (a parallel and a sequential run write the same files).
# Version 3: the session's paths relative to the inbox root; where the original was
# delivered (``delivery``: its inbox path and host) is a fact of the run, kept out.
EMBEDDED_PROVENANCE_VERSION = "3"
RUN_SPECIFIC_PROVENANCE_KEYS = ("created_utc", "flow_run_id", "stages", "delivery")


def embedded_provenance(provenance: dict[str, Any]) -> dict[str, Any]:
    """The provenance written into exported files: ``provenance`` less its run fields,
    with a note of where they are."""
    kept = {k: v for k, v in provenance.items() if k not in RUN_SPECIFIC_PROVENANCE_KEYS}
    kept["run_record"] = ("provenance.json beside this file (created_utc, flow_run_id, per-stage timings, "
                          "delivery)")
    return kept


def carrier_version(algorithm_version: str) -> str:
    """A carrier-writing stage's version: its algorithm's, plus the carrier format it
    writes, so that a derived version of carriers in an older format is re-made (in
    today's format) by a re-process."""
    return f"{algorithm_version}+carrier-{CARRIER_FORMAT}"


# The exports for biomechanics tools and the BVH for readers that take position
# channels on the root only.
C3D_FILE = "markers.c3d"
TRC_FILE = "markers.trc"
MOT_FILE = "motion.mot"
BVH_ROOT_ONLY_FILE = "motion_root_only.bvh"
BVH_ROOT_ONLY_VERSION = "1"
BVH_ROOT_ONLY_DROPS = ("the hip and shoulder displacement: the joints that move in their socket are held at "
                       "their rest offset (position channels on the root only); motion.bvh keeps it")


@dataclass(frozen=True)
class StageSpec:
    name: str
    version: str
    outputs: tuple[str, ...]


STAGES: tuple[StageSpec, ...] = (
    StageSpec("ingest", carrier_version(ingest_stage.ALGORITHM_VERSION), carrier_files("capture")),
    StageSpec("validate", validate.ALGORITHM_VERSION, ("validation.json",)),
    StageSpec("gapfill", carrier_version(gapfill.ALGORITHM_VERSION), carrier_files("gapfill")),
    StageSpec("skeleton", carrier_version(skeleton.ALGORITHM_VERSION), carrier_files("calibration")),
    StageSpec("motion", carrier_version(ik.ALGORITHM_VERSION), carrier_files("motion")),
    StageSpec(
        "export",
        # The Parquet schema is part of what the export stage makes: a new schema version
        # makes archived exports stale just as a new writer version does; so is the
        # tables' compression level, which changes their bytes (not their values).
        "+".join((export_bvh.ALGORITHM_VERSION, export_gltf.ALGORITHM_VERSION, export_exr.ALGORITHM_VERSION,
                  f"parquet-{tables.SCHEMA_VERSION}", f"zstd-{COMPRESSION_LEVEL}",
                  f"provenance-{EMBEDDED_PROVENANCE_VERSION}",
                  f"c3d-{export_c3d.ALGORITHM_VERSION}", f"opensim-{export_opensim.ALGORITHM_VERSION}",
                  f"bvh-root-only-{BVH_ROOT_ONLY_VERSION}")),
        ("markers.parquet", "joints.parquet", "skeleton.parquet", "quality.parquet",
         "motion.bvh", "motion.glb", "motion.exr", "exports.json",
         C3D_FILE, TRC_FILE, MOT_FILE, BVH_ROOT_ONLY_FILE),
    ),
    # The report stage also writes the version's description of itself.
    StageSpec("report", f"{QC_VERSION}+description-{DESCRIPTION_VERSION}",
              (qc.QC_FILE, qc.QC_RECORD_FILE, README_FILE, SCHEMA_FILE)),
)
STAGE_NAMES = tuple(s.name for s in STAGES)
STAGE_BY_NAME = {s.name: s for s in STAGES}


def detect_markerset(labels: tuple[str, ...] | list[str], declared: str | None = None) -> str | None:
    """The marker set a capture uses: the declared one, else the fullest match.

    A set matches when at least ``MARKERSET_MIN_COVERAGE`` of its labels are present;
    among matches the largest set wins (dense72 over its core30 subset).
    """
    if declared:
        return declared if declared in available_markersets() else None
    present = set(labels)
    best: tuple[int, str] | None = None
    for name in available_markersets():
        wanted = load_markerset(name).labels
        coverage = sum(label in present for label in wanted) / len(wanted)
        if coverage >= MARKERSET_MIN_COVERAGE and (best is None or len(wanted) > best[0]):
            best = (len(wanted), name)
    return best[1] if best else None


INGEST_TIMEOUT_S = 60.0
GAPFILL_PARAMETERS = {"method": "auto"}
MOTION_PARAMETERS = {"capsule_pull": 0.0}


def stage_parameters(*, markerset: str | None, sha256: str, static_sha256: str | None,
                     accept_flagged_samples: bool = False) -> dict[str, dict[str, Any]]:
    """Every stage's parameters for one capture, as today's pipeline sets them.

    ``static_sha256`` names the session's static trial (the gap filler's reference and
    the skeleton's calibration), None when the capture is its own reference. The one
    definition both the first run and re-processing use, so "stale" means a real change.
    ``accept_flagged_samples`` (the override ``--accept-flagged-samples``) is an ingest
    parameter only when given, so that every other capture keeps its version key.
    """
    ingest = {"timeout_s": INGEST_TIMEOUT_S, "readers": ["ezc3d", "c3d"]}
    if accept_flagged_samples:
        ingest["accept_flagged_samples"] = True
    return {
        "ingest": ingest,
        "validate": {"max_speed_m_s": validate.DEFAULT_MAX_SPEED_M_S,
                     "frozen_seconds": validate.DEFAULT_FROZEN_SECONDS},
        "gapfill": {**GAPFILL_PARAMETERS, "reference_sha256": static_sha256},
        "skeleton": {"markerset": markerset, "markerset_sha256": markerset_sha256(markerset) if markerset else None,
                     "calibrated_on_sha256": static_sha256 or sha256},
        "motion": dict(MOTION_PARAMETERS),
    }


def capture_provenance(*, sha256: str, original_name: str, parameters: dict[str, dict[str, Any]],
                       markerset: str | None, reader: str | None, session: dict[str, Any] | None,
                       flow_run_id: str | None, work: Path | None = None,
                       delivery: dict[str, Any] | None = None) -> dict[str, Any]:
    """The provenance of one derived version: chain, its key, per-stage keys, software,
    and the overrides it was made under (``note_overrides``; ``work`` holds its ingested
    capture, when there is one yet). ``delivery``: where the original came from, its
    path relative to the inbox root and the host's label (never a machine path)."""
    chain = stage_chain(parameters)
    provenance = build_provenance(
        source_sha256=sha256, source_name=original_name, chain=chain, reader=reader, flow_run_id=flow_run_id,
        session=session,
        markerset={"name": markerset, "sha256": parameters["skeleton"]["markerset_sha256"]} if markerset else None,
    )
    provenance["stage_keys"] = prefix_keys(sha256, chain)
    if delivery is not None:
        provenance["delivery"] = delivery
    if work is not None:
        note_overrides(provenance, parameters, work)
    return provenance


def note_overrides(provenance: dict[str, Any], parameters: dict[str, dict[str, Any]], work: Path) -> None:
    """Record in ``provenance`` the overrides of the archive's rules its capture was
    ingested under: which option, and how many samples it admitted (read from the
    capture in ``work``). A capture made without one gets no ``overrides`` key."""
    if not parameters.get("ingest", {}).get("accept_flagged_samples"):
        return
    counts = load_fields(work, "capture", ("missing_rule_counts",))["missing_rule_counts"]
    provenance["overrides"] = [{
        "option": ACCEPT_FLAGGED_OPTION, "stage": "ingest", "parameter": "accept_flagged_samples",
        "samples_admitted": int(counts.get("flagged_admitted", 0)),
        "samples_flagged": int(counts.get("flagged", 0)),
        "origin_code": ORIGIN_FLAGGED, "meaning": ORIGIN_FLAGGED_MEANING,
    }]


def stage_chain(parameters: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The derivation chain: each stage's version and its parameters, in order."""
    return [stage_record(s.name, s.version, parameters.get(s.name, {})) for s in STAGES]


def prefix_keys(source_sha256: str, chain: list[dict[str, Any]]) -> dict[str, str]:
    """Per stage, the key of the chain up to and including it (what its outputs depend on)."""
    return {rec["stage"]: version_key(source_sha256, chain[: i + 1]) for i, rec in enumerate(chain)}


@dataclass
class StageOutcome:
    status: str  # "done", "skipped", "failed"
    seconds: float
    note: str = ""
    summary: dict[str, Any] | None = None


def _timed(fn: Callable[[], tuple[str, str, dict[str, Any] | None]]) -> StageOutcome:
    started = time.perf_counter()
    status, note, summary = fn()
    return StageOutcome(status, time.perf_counter() - started, note, summary)


def run_gapfill(work: Path, reference: Capture | None, parameters: dict[str, Any]) -> StageOutcome:
    def go():
        # The capture's fields the filler needs: not its residuals, analog or parameters.
        capture = load_fields(work, "capture", ("positions", "origin", "labels", "point_kinds", "rate"))
        labels = capture["labels"]
        markers = marker_indices_of(capture["point_kinds"])
        positions = capture["positions"][:, markers]
        codes = capture["origin"][:, markers]
        ref = None
        if reference is not None and reference.labels == labels:
            # The reference's flagged samples are no measurement either.
            ref = flagged_as_missing(np.asarray(reference.positions), np.asarray(reference.origin))[0][:, markers]
        status, failure = "done", ""
        try:
            filled, origin, report = gapfill.fill_gaps_with_report(
                positions, rate=capture["rate"], reference=ref, method=parameters.get("method", "auto"),
                origin=codes,
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            # A filler that breaks on this data leaves every gap open rather than
            # stopping the capture: later stages work on the measured samples alone.
            status, failure = "failed", f"{type(exc).__name__}: {exc}; every gap left unfilled"
            origin = capture["origin"][:, markers].copy()
            filled = positions.copy()
            report = {"method": parameters.get("method", "auto"), "error": failure}
        report["reference"] = "static trial" if ref is not None else "the trial's own frames"
        save_carrier(
            {"labels": tuple(labels[i] for i in markers), "positions": filled, "origin": origin,
             "report": report},
            work, "gapfill",
        )
        # Not measured before (missing or flagged); not filled after.
        before = int((codes != ORIGIN_MEASURED).sum())
        after = int(np.isin(origin, (ORIGIN_MISSING, ORIGIN_FLAGGED)).sum())
        note = failure or f"{before - after} of {before} missing samples filled"
        return status, note, {
            "missing_before": before, "missing_after": after, "reference": report["reference"]}

    return _timed(go)


def run_skeleton(work: Path, static_work: Path | None, markerset: str | None) -> StageOutcome:
    """Calibrate on the static trial (``static_work``: its derived directory) or on the
    capture's own frames when there is none."""

    def go():
        if markerset is None:
            return "skipped", "labels match no known marker set", None
        source = static_work or work
        c3d_parameters = load_fields(source, "capture", ("parameters",))["parameters"]
        filled = load_carrier(source, "gapfill")
        ms = load_markerset(markerset)
        calibration = skeleton.calibrate_skeleton(
            filled["positions"], filled["labels"], ms, static_origin=filled["origin"],
            measurements=skeleton.subject_measurements(c3d_parameters) or None,
        )
        save_carrier(calibration, work, "calibration")
        where = "static trial" if static_work is not None else "the trial's own frames"
        return "done", f"{markerset} calibrated on {where}", {
            "markerset": markerset, "joints": calibration.skeleton.n_joints, "calibrated_on": where}

    return _guarded(go)


def run_motion(work: Path, markerset: str | None, parameters: dict[str, Any]) -> StageOutcome:
    def go():
        if not (work / "calibration.json").exists():
            return "skipped", "no skeleton calibration", None
        # Of the capture, only its timing (the markers come gap-filled).
        capture = load_fields(work, "capture", ("rate", "first_frame"))
        filled = load_carrier(work, "gapfill")
        calibration = load_carrier(work, "calibration")
        motion = ik.solve_motion(
            filled["positions"], filled["labels"], calibration, rate=capture["rate"], origin=filled["origin"],
            first_frame=capture["first_frame"], capsule_pull=parameters.get("capsule_pull", 0.0),
            markerset=load_markerset(markerset) if markerset else None,
        )
        save_carrier(motion, work, "motion")
        hip = np.nanmax(motion.hip_displacement, axis=0) if motion.n_frames else np.zeros(2)
        return "done", f"{motion.skeleton.n_joints} joints over {motion.n_frames} frames", {
            "marker_rms_median_m": float(np.nanmedian(motion.marker_rms)) if motion.n_frames else None,
            "hip_displacement_max_m": [float(v) for v in hip],
        }

    return _guarded(go)


def run_export(work: Path, provenance: dict[str, Any]) -> StageOutcome:
    def go():
        # The gap-filled markers with the capture's residuals and timing (what
        # ``marker_samples_from_capture`` gives, without reading the raw positions).
        capture = load_fields(work, "capture", ("labels", "point_kinds", "residuals", "rate", "first_frame",
                                                "units_declared", "unit_scale"))
        filled = load_carrier(work, "gapfill")
        keep = marker_indices_of(capture["point_kinds"])
        markers = MarkerSamples(
            labels=tuple(capture["labels"][i] for i in keep), positions=filled["positions"],
            origin=filled["origin"],
            residuals=np.ascontiguousarray(capture["residuals"][:, keep], dtype=np.float32),
            rate=float(capture["rate"]), first_frame=int(capture["first_frame"]),
        )
        motion = load_carrier(work, "motion") if (work / "motion.json").exists() else None
        provenance_in_files = embedded_provenance(provenance)
        written = write_motion_archive(work, provenance=provenance_in_files, markers=markers, motion=motion)
        meta: dict[str, Any] = {"parquet": sorted(p.name for p in written.values())}
        meta["exr"] = export_exr.write_exr(motion, work / "motion.exr", markers=markers,
                                           provenance=provenance_in_files)
        # What several writers record or animate, found once: the runs of samples that
        # are not measurements (markers: TRC, glTF, C3D; joints: BVH, glTF, MOT) and the
        # joints' held rotations in the export axes (BVH, glTF).
        marker_runs = OriginRuns.of(markers.origin)
        joint_runs = OriginRuns.of(motion.joint_origin) if motion is not None else None
        bvh = None
        if motion is not None:
            rotations = export_bvh.export_rotations(motion)
            # Both BVH files (this one and the root-only one) from one set of angles.
            bvh = export_bvh.BvhChannels(motion, rotations=rotations, joint_runs=joint_runs)
            meta["bvh"] = export_bvh.write_document(bvh.document(export_bvh.SOCKET_CHANNELS), work / "motion.bvh")
            meta["gltf"] = export_gltf.write_gltf(motion, work / "motion.glb", markers=markers,
                                                  provenance=provenance_in_files, rotations=rotations,
                                                  joint_runs=joint_runs, marker_runs=marker_runs)
        files = meta["parquet"] + ["motion.exr"] + (["motion.bvh", "motion.glb"] if motion else [])
        files += write_biomechanics_exports(work, markers, motion, capture, meta, bvh=bvh, marker_runs=marker_runs,
                                            joint_runs=joint_runs)
        write_json_atomic(work / "exports.json", meta)
        return "done", ", ".join(files), {"files": files}

    return _guarded(go)


def write_biomechanics_exports(work: Path, markers: MarkerSamples, motion: Any, capture: dict[str, Any],
                               meta: dict[str, Any], bvh: export_bvh.BvhChannels | None = None, *,
                               marker_runs: OriginRuns | None = None,
                               joint_runs: OriginRuns | None = None) -> list[str]:
    """The gap-filled C3D, the TRC and, with a motion, the MOT and the root-only BVH
    into ``work``; their metadata into ``meta``. Returns the names written. ``bvh``:
    the motion's BVH channels when they are made already (for ``motion.bvh``);
    ``marker_runs`` and ``joint_runs``: ``OriginRuns.of`` the markers' and the joints'
    origin, when they are found already.

    A C3D the format cannot hold (more runs of filled samples than a parameter section
    has room for) is recorded in ``meta`` with the reason instead of failing the stage.
    """
    written = []
    marker_runs = OriginRuns.of(markers.origin) if marker_runs is None else marker_runs
    try:
        meta["c3d"] = export_c3d.write_c3d(markers, work / C3D_FILE, units_declared=capture["units_declared"],
                                           unit_scale=float(capture["unit_scale"]), marker_runs=marker_runs)
        written.append(C3D_FILE)
    except export_c3d.C3dExportError as exc:
        meta["c3d"] = {"format": "c3d", "not_written": str(exc)}
    meta["trc"] = export_opensim.write_trc(markers, work / TRC_FILE, marker_runs=marker_runs)
    written.append(TRC_FILE)
    if motion is not None:
        if joint_runs is None:
            joint_runs = OriginRuns.of(motion.joint_origin)
        meta["mot"] = export_opensim.write_mot(motion, work / MOT_FILE, joint_runs=joint_runs)
        channels = bvh if bvh is not None else export_bvh.BvhChannels(motion, joint_runs=joint_runs)
        root_only = export_bvh.write_document(channels.document(export_bvh.SOCKET_REST), work / BVH_ROOT_ONLY_FILE)
        meta["bvh_root_only"] = {**root_only, "file": BVH_ROOT_ONLY_FILE, "drops": BVH_ROOT_ONLY_DROPS}
        written += [MOT_FILE, BVH_ROOT_ONLY_FILE]
    return written


def _guarded(fn) -> StageOutcome:
    """A stage that fails on the data (not on I/O) is recorded, not raised: the
    capture is still archived with what came before."""
    started = time.perf_counter()
    try:
        status, note, summary = fn()
    except (ValueError, np.linalg.LinAlgError, KeyError, IndexError) as exc:
        return StageOutcome("failed", time.perf_counter() - started, f"{type(exc).__name__}: {exc}")
    return StageOutcome(status, time.perf_counter() - started, note, summary)


def run_ingest(original: Path, work: Path, timeout_s: float, sha256: str | None = None,
               accept_flagged_samples: bool = False) -> tuple[Capture, StageOutcome]:
    """Parse the archived original; ``sha256``, when the caller has just verified the
    copy against it, spares hashing the file once more. ``accept_flagged_samples``
    admits the plausible samples the recorder flagged invalid, coded 254."""
    started = time.perf_counter()
    # Where the original lies in its package, not the staging folder it was read from.
    capture = ingest_stage.read_c3d(original, timeout_s=timeout_s, source_path=original_member(original.name),
                                    sha256=sha256, accept_flagged_samples=accept_flagged_samples)
    save_capture(capture, work)
    summary = None
    if accept_flagged_samples:
        summary = {"accept_flagged_samples": True,
                   "flagged_admitted": int(capture.missing_rule_counts.get("flagged_admitted", 0))}
    return capture, StageOutcome("done", time.perf_counter() - started, capture.reader, summary)


def run_report(work: Path, title: str | None = None, facts: dict[str, Any] | None = None,
               stage_log: dict[str, Any] | None = None, *, provenance: dict[str, Any] | None = None,
               ) -> StageOutcome:
    """The QC page and verdict, from the files already in the derived directory and the
    stages' record so far (``stage_log``: why a stage was skipped), then the directory's
    description of itself (``README.md``, ``schema.json``), last so that it lists every
    file the stages wrote. ``provenance`` gives the description its stage chain; the
    pipeline always passes it (without, the description names no stages)."""
    def go():
        page = qc.write_qc_report(work, title=title, facts=facts, stage_log=stage_log)
        verdict = json_verdict(work / qc.QC_RECORD_FILE)
        described = write_description(work, provenance or {})
        files = ", ".join(p.name for p in (page, *described))
        return "done", f"{files}, {qc.QC_RECORD_FILE}: {verdict or 'no verdict'}", {"qc_verdict": verdict}

    return _guarded(go)


def json_verdict(path: Path) -> str | None:
    """The ``verdict`` of a written ``qc.json``."""
    return json.loads(path.read_text()).get("verdict")


def run_validate(work: Path, source_path: str | None = None,
                 expected_labels: list[str] | None = None) -> tuple[dict[str, Any], StageOutcome]:
    """The validation report into ``validation.json``; ``source_path`` names the file
    the user gave (the carrier knows only the archived copy)."""
    started = time.perf_counter()
    capture = load_capture(work)
    report = validate.validate_capture(capture, expected_labels=expected_labels)
    if source_path is not None:
        report["path"] = source_path
    write_json_atomic(work / "validation.json", report)
    return report, StageOutcome("done", time.perf_counter() - started,
                                f"{len(report['errors'])} errors, {len(report['warnings'])} warnings")


def run_named_stage(name: str, work: Path, context: dict[str, Any]) -> StageOutcome:
    """Run one stage by name; ``context`` holds what the stage needs beyond ``work``:
    ``original`` (the archived C3D), ``static_work`` (the static trial's derived
    directory or None), ``markerset``, ``parameters`` (per stage), ``provenance`` and,
    for the report, ``stage_log`` (the stages' record so far)."""
    static_work = Path(context["static_work"]) if context.get("static_work") else None
    if name == "ingest":
        ingest = context["parameters"]["ingest"]
        return run_ingest(Path(context["original"]), work, ingest["timeout_s"],
                          accept_flagged_samples=bool(ingest.get("accept_flagged_samples")))[1]
    if name == "validate":
        return run_validate(work)[1]
    if name == "gapfill":
        reference = load_capture(static_work) if static_work else None
        return run_gapfill(work, reference, context["parameters"]["gapfill"])
    if name == "skeleton":
        return run_skeleton(work, static_work, context["markerset"])
    if name == "motion":
        return run_motion(work, context["markerset"], context["parameters"]["motion"])
    if name == "export":
        return run_export(work, context["provenance"])
    if name == "report":
        return run_report(work, context.get("title"), context.get("facts"), context.get("stage_log"),
                          provenance=context["provenance"])
    raise KeyError(f"unknown stage {name!r}")
