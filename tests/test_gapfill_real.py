"""Gap filling on real captures from ../shared/data/c3d, read in place.

These tests fail (never skip) when the shared data is absent.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from tasks.gapfill import fill_gaps, fill_gaps_with_report
from tasks.ingest import read_c3d

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "c3d"


def markers_of(relative: str) -> tuple[np.ndarray, float, tuple[str, ...]]:
    """Marker positions ``(n_frames, n_markers, 3)`` m (model outputs dropped), rate, labels."""
    path = DATA / relative
    assert path.is_file(), f"shared test data missing: {path}"
    capture = read_c3d(path)
    keep = [
        i
        for i, (label, kind) in enumerate(zip(capture.labels, capture.point_kinds, strict=True))
        if kind == "marker" and not label.startswith("*")
    ]
    return capture.positions[:, keep].copy(), capture.rate, tuple(capture.labels[i] for i in keep)


def assert_contract(holed: np.ndarray, filled: np.ndarray, origin: np.ndarray) -> None:
    measured = ~np.isnan(holed).any(axis=2)
    assert (filled[measured].view(np.uint64) == holed[measured].view(np.uint64)).all()
    assert np.array_equal(origin == ORIGIN_MEASURED, measured)
    assert np.isnan(filled[origin == ORIGIN_MISSING]).all()
    assert np.isfinite(filled[origin != ORIGIN_MISSING]).all()


@pytest.mark.parametrize(
    ("method", "bound_mm"), [("rigid3", 60.0), ("rigid_ls", 40.0), ("pca", 60.0), ("auto", 30.0)]
)
def test_cmu_half_second_gaps_are_filled_close_to_the_truth(method: str, bound_mm: float) -> None:
    truth, rate, _ = markers_of("cmu/cmu_85_02.c3d")
    assert truth.shape == (810, 41, 3) and not np.isnan(truth).any()
    rng = np.random.default_rng(85)
    holed = truth.copy()
    holes = np.zeros(truth.shape[:2], dtype=bool)
    for marker in rng.choice(truth.shape[1], size=6, replace=False):
        start = int(rng.integers(10, truth.shape[0] - 70))
        holes[start : start + 60, marker] = True
    holed[holes] = np.nan
    filled, origin = fill_gaps(holed, rate=rate, method=method)
    assert_contract(holed, filled, origin)
    assert (origin[holes] != ORIGIN_MISSING).mean() > 0.8
    error_mm = 1000 * np.linalg.norm(filled[holes] - truth[holes], axis=1)
    assert np.nanmean(error_mm) < bound_mm


def test_combined_filler_beats_linear_interpolation_on_cmu() -> None:
    truth, rate, _ = markers_of("cmu/cmu_85_02.c3d")
    holed = truth.copy()
    holed[300:360, 29] = np.nan  # the left elbow, 0.5 s
    auto, _ = fill_gaps(holed, rate=rate, method="auto")
    linear, _ = fill_gaps(holed, rate=rate, method="linear", linear_max_gap_s=None)
    auto_error = np.linalg.norm(auto[300:360, 29] - truth[300:360, 29], axis=1).mean()
    linear_error = np.linalg.norm(linear[300:360, 29] - truth[300:360, 29], axis=1).mean()
    assert auto_error < 0.5 * linear_error


@pytest.mark.parametrize(
    "relative", ["ezc3d/vicon_upper_limb.c3d", "c3d-org/codamotion_gaitwands.c3d"]
)
def test_real_occlusions_are_filled_or_explained(relative: str) -> None:
    holed, rate, _ = markers_of(relative)
    assert np.isnan(holed).any(), "these captures have real gaps"
    filled, origin, report = fill_gaps_with_report(holed, rate=rate, method="auto")
    assert_contract(holed, filled, origin)
    report = json.loads(json.dumps(report))
    summary = report["summary"]
    assert summary["gaps"] == len(report["gaps"]) > 0
    assert summary["samples_unfilled"] == int((origin == ORIGIN_MISSING).sum())
    for entry in report["gaps"]:
        assert entry["filled"] or entry["reason"], entry
        rows = slice(entry["start"], entry["start"] + entry["length"])
        codes = set(np.unique(origin[rows, entry["marker"]]).tolist())
        assert codes == {entry["origin"]}
    assert summary["gaps_filled"] > 0


def test_codamotion_marker_never_seen_stays_missing_with_its_reason() -> None:
    holed, rate, labels = markers_of("c3d-org/codamotion_gaitwands.c3d")
    never = labels.index("Marker56")
    _, origin, report = fill_gaps_with_report(holed, rate=rate, method="auto")
    assert (origin[:, never] == ORIGIN_MISSING).all()
    entry = next(g for g in report["gaps"] if g["marker"] == never)
    assert entry["reason"] == "marker never measured in the trial"


def test_pycgm_static_trial_serves_as_reference() -> None:
    truth, rate, labels = markers_of("pycgm/Movement_trial.c3d")
    static, _, static_labels = markers_of("pycgm/Static_trial.c3d")
    names = [label for label in labels if len(label) == 4 and label in static_labels][:20]
    columns = [labels.index(n) for n in names]
    moving = truth[:, columns]
    reference = static[:, [static_labels.index(n) for n in names]]
    assert not np.isnan(moving).any()
    holed = moving.copy()
    holed[100:160, 3] = np.nan
    filled, origin = fill_gaps(holed, rate=rate, reference=reference, method="rigid3")
    assert_contract(holed, filled, origin)
    error_mm = 1000 * np.linalg.norm(filled[100:160, 3] - moving[100:160, 3], axis=1)
    assert error_mm.mean() < 20.0
