"""Captures taken through the pipeline's stages up to the exports, for the tests that
read the exported files back with independent readers.

Real files are read in place from the shared corpus (missing ones fail the test);
generated sessions are written by ``synthetic.session``, their static trial first,
as the pipeline orders them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from archive.carriers import load_capture
from archive.motion_parquet import read_markers
from flows import stages
from schemas.capture import Capture
from schemas.tables import MarkerSamples
from synthetic.session import write_session
from tests.conftest import shared_c3d_dir

# Real captures with gaps the filler closes (Vicon, Codamotion), a full-body set the
# skeleton stages solve (Plug-in Gait, CMU), and one in integer format.
REAL_FILES = (
    "ezc3d/vicon_upper_limb.c3d",
    "c3d-org/codamotion_gaitwands.c3d",
    "pycgm/Movement_trial.c3d",
    "cmu/cmu_85_02.c3d",
    "c3d-org/Eb015pi.c3d",
)


@dataclass(frozen=True)
class Exported:
    """One capture's derived directory after the export stage."""

    name: str
    work: Path
    capture: Capture
    markers: MarkerSamples
    exports: dict[str, Any]
    markerset: str | None


def export_capture(original: Path, work: Path, static_work: Path | None = None, name: str = "") -> Exported:
    """Run ingest, gap filling, skeleton, motion and export on ``original`` in ``work``
    (``static_work``: the derived directory of its session's static trial, or None)."""
    capture, _ = stages.run_ingest(original, work, stages.INGEST_TIMEOUT_S)
    reference = load_capture(static_work) if static_work else None
    assert stages.run_gapfill(work, reference, stages.GAPFILL_PARAMETERS).status == "done"
    markerset = stages.detect_markerset(capture.labels)
    stages.run_skeleton(work, static_work, markerset)
    stages.run_motion(work, markerset, stages.MOTION_PARAMETERS)
    outcome = stages.run_export(work, {"source_sha256": capture.source_sha256})
    assert outcome.status == "done", outcome.note
    return Exported(name or original.name, work, capture, read_markers(work / "markers.parquet"),
                    json.loads((work / "exports.json").read_text()), markerset)


def export_real(relative: str, root: Path) -> Exported:
    original = shared_c3d_dir() / relative
    assert original.is_file(), f"{original} is missing from the shared corpus"
    return export_capture(original, root / relative.replace("/", "_"), name=relative)


def export_generated(root: Path, seed: int = 5, trial_seconds: float = 3.0) -> Exported:
    """The dynamic trial of a generated dense-72 session (occlusion gaps on), its
    static trial archived first as the reference."""
    session = write_session(root / "inbox", seed=seed, n_trials=1, trial_seconds=trial_seconds,
                            static_seconds=0.5)
    trials = sorted(session.glob("*.c3d"))
    static = next(p for p in trials if "static" in p.name.lower())
    dynamic = next(p for p in trials if p != static)
    export_capture(static, root / "static")
    return export_capture(dynamic, root / "dynamic", static_work=root / "static", name=f"generated seed {seed}")


GENERATED = "generated"
# What the reader checks run on: the real files and one generated session.
EXPORT_SET = (*REAL_FILES, GENERATED)


def export_named(name: str, root: Path) -> Exported:
    """``export_generated`` for ``GENERATED``, else ``export_real`` of that corpus file."""
    return export_generated(root) if name == GENERATED else export_real(name, root)
