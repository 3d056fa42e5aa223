"""Samples the recorder flagged invalid (residual < 0) that still carry coordinates.

Without the override they are missing and a capture with nothing else is refused, the
reason saying what the flagged samples hold; with ``--accept-flagged-samples`` the
plausible ones are archived coded 254, never as measured, and gap filling and the
solver treat them as missing.
"""

from __future__ import annotations

import json
import re
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from archive.carriers import load_capture, load_carrier
from flows import stages
from schemas.capture import Capture
from schemas.conventions import (
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    documented_origin_names,
)
from schemas.markerset import load_markerset
from synthetic.c3dfile import write_c3d as write_generated_c3d
from synthetic.session import SessionOptions, generate_trial
from tasks.gapfill import fill_gaps
from tasks.ingest import RawRead, capture_from_raw, classify_flagged, read_c3d
from tasks.validate import validate_capture
from tests.c3d_files import body_like, flag_invalid, write_c3d
from tests.conftest import shared_c3d_dir

GIANT_SAMPLES = 10295
FILLED_CODES = (1, 2, 3, 4, 5, 6)


def _giant() -> Path:
    return shared_c3d_dir() / "c3d-org" / "giant.c3d"


def _reason_counts(message: str) -> tuple[int, int, int]:
    """(flagged, plausible, sentinel) as the refusal states them."""
    found = re.search(r"of the (\d+) marker samples the recorder flagged invalid \(residual < 0\), (\d+) carry "
                      r"finite, plausible coordinates .* and (\d+) sentinel values", message)
    assert found, message
    flagged, plausible, sentinel = (int(g) for g in found.groups())
    return flagged, plausible, sentinel


# -- the rule -------------------------------------------------------------------------

def test_flagged_samples_are_sorted_into_plausible_and_sentinel() -> None:
    nan = np.nan
    points = np.array([
        [(1.0, 2.0, 1.0), (0.0, 0.0, 0.0), (1e9, 1e9, 1e9), (-9.999, -9.999, -9.999), (-9.999, -9.999, -9.999)],
        [(1.1, 2.0, 1.0), (nan, nan, nan), (24.0, 0.0, 1.0), (26.0, 0.0, 1.0), (1.1, 2.0, 1.0)],
    ])
    residuals = np.full((2, 5), -1.0, dtype=np.float32)
    residuals[1, 0] = 0.5  # measured; the flagged point 4 of that frame repeats it
    found = classify_flagged(points, residuals)
    where = {name: sorted(zip(*np.nonzero(getattr(found, name)), strict=True))
             for name in ("plausible", "zero", "nonfinite", "outside_lab", "shared")}
    assert where == {"plausible": [(0, 0), (1, 2)], "zero": [(0, 1)], "nonfinite": [(1, 1)],
                     "outside_lab": [(0, 2), (1, 3)], "shared": [(0, 3), (0, 4), (1, 4)]}
    counts = found.counts()
    assert counts["flagged"] == 9 == sum(v for k, v in counts.items() if k != "flagged")


def test_flagged_code_is_documented_only_where_it_occurs() -> None:
    assert ORIGIN_NAMES[ORIGIN_FLAGGED] == "flagged-invalid"
    assert ORIGIN_FLAGGED not in documented_origin_names(False)
    assert documented_origin_names(True) == ORIGIN_NAMES
    # Files without flagged samples keep the table (and its order) they always had.
    assert list(documented_origin_names(False)) == [0, 1, 2, 3, 4, 5, 6, 255]


def _raw(points_mm: np.ndarray, residuals: np.ndarray, *, keeps_flagged: bool = True) -> RawRead:
    labels = [f"M{i}" for i in range(points_mm.shape[1])]
    parameters = {"POINT": {"LABELS": {"type": -1, "description": "", "value": labels},
                            "UNITS": {"type": -1, "description": "", "value": ["mm"]},
                            "RATE": {"type": 4, "description": "", "value": [100.0]}}}
    return RawRead(reader="c3d 0.6.0" if keeps_flagged else "ezc3d 1.7.2", points=points_mm,
                   residuals=residuals.astype(np.float32), analog=np.zeros((0, 0)), rate=100.0, first_frame=1,
                   analog_rate=0.0, parameters=parameters, keeps_flagged=keeps_flagged)


def _capture(raw: RawRead, accept: bool) -> Capture:
    return capture_from_raw(raw, source_path="x.c3d", source_sha256="0" * 64, processor="Intel",
                            accept_flagged_samples=accept)


def test_every_sample_flagged_is_refused_naming_plausible_and_sentinel_counts() -> None:
    points = body_like(n_frames=30, n_points=5)
    points[3, 1] = 0.0
    points[4:6, 2] = 1e9
    raw = _raw(points, np.full(points.shape[:2], -1.0))
    capture = _capture(raw, accept=False)
    assert (capture.origin == ORIGIN_MISSING).all() and np.isnan(capture.positions).all()
    report = validate_capture(capture)
    assert [e["code"] for e in report["errors"]] == ["no-measured-samples"]
    message = report["errors"][0]["message"]
    assert _reason_counts(message) == (150, 147, 3)
    assert "1 at (0, 0, 0)" in message and "2 outside the lab" in message and "--accept-flagged-samples" in message
    note = next(w["message"] for w in report["warnings"] if "the recorder flagged" in w["message"])
    assert "(1e+09, 1e+09, 1e+09) mm x 2" in note and "(0, 0, 0) mm x 1" in note


def test_accepted_flagged_samples_keep_their_coordinates_coded_flagged() -> None:
    points = body_like(n_frames=30, n_points=5)
    points[4:6, 2] = 1e9
    capture = _capture(_raw(points, np.full(points.shape[:2], -1.0)), accept=True)
    sentinel = np.zeros(points.shape[:2], dtype=bool)
    sentinel[4:6, 2] = True
    assert (capture.origin[~sentinel] == ORIGIN_FLAGGED).all() and (capture.origin[sentinel] == ORIGIN_MISSING).all()
    np.testing.assert_array_equal(capture.positions[~sentinel], points[~sentinel] * 1e-3)
    assert np.isnan(capture.positions[sentinel]).all()
    assert capture.missing_rule_counts["flagged_admitted"] == 148
    report = validate_capture(capture)
    assert report["status"] == "ok" and not report["errors"]
    assert report["flagged"]["samples"] == 148 and report["flagged"]["origin_code"] == ORIGIN_FLAGGED
    assert any(w["code"] == "no-measured-samples" for w in report["warnings"])
    assert not (capture.origin == ORIGIN_MEASURED).any()


def test_without_the_override_a_capture_with_measured_samples_is_read_as_before() -> None:
    points = body_like(n_frames=30, n_points=5)
    residuals = np.full(points.shape[:2], 0.5)
    residuals[10:14, 3] = -1.0
    capture = _capture(_raw(points, residuals), accept=False)
    assert set(capture.missing_rule_counts) == {"nan", "negative_residual", "exact_zero", "missing"}
    assert (capture.origin[10:14, 3] == ORIGIN_MISSING).all() and np.isnan(capture.positions[10:14, 3]).all()
    assert not any("flagged" in w for w in capture.warnings)
    assert "flagged" not in validate_capture(capture)


# -- a written file: ezc3d reads NaN, the coordinates are recovered --------------------

def _flagged_pair(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    """The same trial twice, once with some samples flagged invalid (coordinates kept)."""
    points = body_like(n_frames=200, n_points=8, seed=4)
    labels = [f"M{i}" for i in range(8)]
    plain = write_c3d(tmp_path / "plain.c3d", points, labels)
    flagged = np.zeros((200, 8), dtype=bool)
    flagged[50:60, 2] = True
    flagged[120, 5] = True
    marked = flag_invalid(write_c3d(tmp_path / "flagged.c3d", points, labels), flagged)
    return plain, marked, flagged


def test_file_with_flagged_samples_reads_them_as_missing_without_the_override(tmp_path: Path) -> None:
    plain, marked, flagged = _flagged_pair(tmp_path)
    capture = read_c3d(marked)
    assert capture.reader.startswith("ezc3d")
    assert (capture.origin[flagged] == ORIGIN_MISSING).all() and (capture.origin[~flagged] == ORIGIN_MEASURED).all()
    assert capture.missing_rule_counts["negative_residual"] == int(flagged.sum())
    assert "flagged" not in capture.missing_rule_counts
    np.testing.assert_array_equal(capture.positions[~flagged], read_c3d(plain).positions[~flagged])


def test_file_with_flagged_samples_keeps_them_with_the_override(tmp_path: Path) -> None:
    plain, marked, flagged = _flagged_pair(tmp_path)
    reference = read_c3d(plain)
    capture = read_c3d(marked, accept_flagged_samples=True)
    assert (capture.origin[flagged] == ORIGIN_FLAGGED).all() and (capture.origin[~flagged] == ORIGIN_MEASURED).all()
    # The recorder's coordinates, exactly as stored, and every measured sample as before.
    np.testing.assert_array_equal(capture.positions, reference.positions)
    assert (capture.residuals[flagged] < 0).all()
    assert capture.missing_rule_counts["flagged_admitted"] == int(flagged.sum())
    assert any("were read with c3d" in w for w in capture.warnings)


def test_gap_filling_of_an_ingested_file_treats_flagged_samples_as_missing(tmp_path: Path) -> None:
    _, marked, flagged = _flagged_pair(tmp_path)
    results = {}
    for accept in (False, True):
        work = tmp_path / f"work-{accept}"
        stages.run_ingest(marked, work, 60.0, accept_flagged_samples=accept)
        assert stages.run_gapfill(work, None, {"method": "auto"}).status == "done"
        results[accept] = (load_capture(work), load_carrier(work, "gapfill"))
    capture, filled = results[True]
    _, as_missing = results[False]
    measured = capture.origin == ORIGIN_MEASURED
    np.testing.assert_array_equal(filled["positions"][measured], capture.positions[measured])
    assert (filled["origin"][measured] == ORIGIN_MEASURED).all()
    # Exactly what filling the samples as missing gives, but where one stays unfilled.
    codes = filled["origin"]
    np.testing.assert_array_equal(np.where(codes == ORIGIN_FLAGGED, ORIGIN_MISSING, codes), as_missing["origin"])
    fills = flagged & np.isin(codes, FILLED_CODES)
    assert fills.any()
    np.testing.assert_array_equal(filled["positions"][fills], as_missing["positions"][fills])
    kept = codes == ORIGIN_FLAGGED
    np.testing.assert_array_equal(filled["positions"][kept], capture.positions[kept])
    assert not (codes[flagged] == ORIGIN_MEASURED).any()


# -- a generated trial: the filler never reads a flagged sample -------------------------

def test_gap_filler_treats_flagged_samples_of_a_generated_trial_as_missing(tmp_path: Path) -> None:
    ms = load_markerset("dense72")
    trial = generate_trial(ms, seed=11, index=1, options=SessionOptions(occlusion=False, trial_seconds=3.0))
    flagged = np.zeros(trial.missing.shape, dtype=bool)
    flagged[100:130, 10] = True   # a quarter of a second
    flagged[200:204, 30] = True   # flicker
    flagged[0:12, 50] = True      # at the trial's start
    flagged[250, 60] = True
    flagged[150:260, 20] = True   # almost a second
    # What the recorder stored under its invalid flag: off the marker's path by 5 cm.
    stored = trial.markers_measured.copy()
    stored[flagged] += 0.05
    path = tmp_path / "trial.c3d"
    write_generated_c3d(path, stored, np.zeros_like(flagged), list(trial.labels), [""] * len(trial.labels),
                        trial.rate, "P01", ms.name, False)
    flag_invalid(path, flagged)
    capture = read_c3d(path, accept_flagged_samples=True)
    assert (capture.origin[flagged] == ORIGIN_FLAGGED).all() and (capture.origin[~flagged] == ORIGIN_MEASURED).all()

    filled, codes = fill_gaps(np.asarray(capture.positions), rate=capture.rate, origin=np.asarray(capture.origin))
    measured = ~flagged
    np.testing.assert_array_equal(filled[measured], capture.positions[measured])
    assert (codes[measured] == ORIGIN_MEASURED).all()
    assert not (codes[flagged] == ORIGIN_MEASURED).any()
    kept = codes == ORIGIN_FLAGGED
    np.testing.assert_array_equal(filled[kept], capture.positions[kept])
    fills = flagged & ~kept
    assert fills.any() and np.isin(codes[fills], FILLED_CODES).all()
    # The same fills as with the flagged samples deleted: their coordinates were never read.
    deleted = np.where(flagged[..., None], np.nan, capture.positions)
    ref_filled, ref_codes = fill_gaps(deleted, rate=capture.rate)
    np.testing.assert_array_equal(np.where(kept, ORIGIN_MISSING, codes), ref_codes)
    np.testing.assert_array_equal(filled[fills], ref_filled[fills])
    # And nearer the true path than the recorder's values (8.7 cm off).
    error = np.linalg.norm(filled[fills] - trial.markers_measured[fills], axis=1)
    assert float(np.median(error)) < 0.02


# -- the real file: giant.c3d -----------------------------------------------------------

def test_giant_refusal_counts_the_plausible_and_sentinel_flagged_samples() -> None:
    capture = read_c3d(_giant())
    report = validate_capture(capture)
    assert report["status"] == "error"
    message = report["errors"][0]["message"]
    assert f"every one of {GIANT_SAMPLES} marker samples is missing" in message
    assert f"residual < 0: {GIANT_SAMPLES}" in message
    flagged, plausible, sentinel = _reason_counts(message)
    assert flagged == GIANT_SAMPLES and plausible + sentinel == GIANT_SAMPLES and plausible > GIANT_SAMPLES // 2
    assert plausible == capture.missing_rule_counts["flagged_plausible"]
    assert "--accept-flagged-samples" in message


@pytest.mark.flow
def test_giant_is_quarantined_by_default_and_archived_with_the_override(prefect_harness, tmp_path: Path) -> None:
    from flows.pipeline import archive_paths
    from flows.reprocess import plan_archive

    refused = archive_paths(paths=[str(_giant())], archive_root=str(tmp_path / "default"))
    assert [r["status"] for r in refused] == ["quarantined"]
    flagged, plausible, sentinel = _reason_counts(refused[0]["errors"][0])
    assert flagged == GIANT_SAMPLES and plausible + sentinel == GIANT_SAMPLES and plausible > 0

    archive = tmp_path / "accepted"
    results = archive_paths(paths=[str(_giant())], archive_root=str(archive), accept_flagged_samples=True)
    assert [r["status"] for r in results] == ["archived"], results
    derived = Path(results[0]["derived_dir"])

    markers = pq.read_table(derived / "markers.parquet")
    origin = np.asarray(markers.column("origin").to_numpy())
    n_flagged = int((origin == ORIGIN_FLAGGED).sum())
    assert n_flagged == plausible
    assert int((origin == ORIGIN_MEASURED).sum()) == 0
    assert int((origin == ORIGIN_MISSING).sum()) == GIANT_SAMPLES - plausible
    at_flagged = origin == ORIGIN_FLAGGED
    assert np.isfinite(markers.column("x").to_numpy()[at_flagged]).all()
    assert (markers.column("residual").to_numpy()[at_flagged] < 0).all()

    provenance = json.loads((derived / "provenance.json").read_text())
    assert provenance["overrides"] == [{
        "option": "--accept-flagged-samples", "stage": "ingest", "parameter": "accept_flagged_samples",
        "samples_admitted": plausible, "samples_flagged": GIANT_SAMPLES, "origin_code": ORIGIN_FLAGGED,
        "meaning": provenance["overrides"][0]["meaning"]}]
    ingest = next(link for link in provenance["chain"] if link["stage"] == "ingest")
    assert ingest["parameters"]["accept_flagged_samples"] is True
    embedded = json.loads(pq.read_metadata(derived / "markers.parquet").metadata[b"provenance"])
    assert embedded["overrides"][0]["samples_admitted"] == plausible
    # Nothing measured, nothing to fill from: every flagged sample stays as the recorder stored it.
    capture = load_capture(derived)
    np.testing.assert_array_equal(load_carrier(derived, "gapfill")["origin"], capture.origin)
    page = (derived / "qc.html").read_text()
    assert "flagged-invalid" in page and "flagged invalid by the recorder, as ingested" in page
    validation = json.loads((derived / "validation.json").read_text())
    assert validation["flagged"]["samples"] == plausible and validation["status"] == "ok"
    summary = json.loads(next((archive / "runs").glob("*/summary.json")).read_text())
    assert summary["overrides"] == {"accept_flagged_samples": True}
    # Re-processing keeps the override: nothing is stale, nothing is redone without it.
    assert not any(plan["stale"] for plan in plan_archive(str(archive)))


def test_cli_passes_the_override_to_the_ingest_flow(monkeypatch, tmp_path: Path) -> None:
    from flows import api, cli, pipeline

    seen: dict = {}

    def fake_batch(**kwargs):
        seen.update(kwargs)

    @contextmanager
    def fake_api():
        yield SimpleNamespace(url="http://api.invalid")

    monkeypatch.setattr(cli, "_prefect_environment", lambda: None)
    monkeypatch.setattr(pipeline, "archive_batch", fake_batch)
    monkeypatch.setattr(api, "run_api", fake_api)
    write_c3d(tmp_path / "t.c3d", body_like(), list("ABCDEF"))
    cli.main(["ingest", str(tmp_path / "t.c3d"), "--archive", str(tmp_path / "a"), "--accept-flagged-samples",
              "--json"])
    assert seen["accept_flagged_samples"] is True
    seen.clear()
    cli.main(["ingest", str(tmp_path / "t.c3d"), "--archive", str(tmp_path / "b"), "--json"])
    assert "accept_flagged_samples" not in seen


def test_requeue_command_passes_the_override(monkeypatch, tmp_path: Path) -> None:
    from flows import cli, requeue

    seen: list[dict] = []

    def fake_requeue(archive, sha256s, **kwargs):
        seen.append(kwargs)
        return None, []

    monkeypatch.setattr(requeue, "requeue", fake_requeue)
    (tmp_path / "a" / "captures").mkdir(parents=True)
    sha = "0" * 64
    cli.main(["requeue", "--archive", str(tmp_path / "a"), sha, "--accept-flagged-samples", "--json"])
    cli.main(["requeue", "--archive", str(tmp_path / "a"), sha, "--json"])
    assert [k.get("accept_flagged_samples") for k in seen] == [True, False]
