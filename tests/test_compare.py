"""The marker-set comparison on a generated session (C3D files and truth on disk)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from flows.compare import SPINE_JOINTS, compare_markersets
from synthetic.session import write_session

SEED = 1


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path, Path]:
    root = tmp_path_factory.mktemp("compare")
    # Trial 3 of seed 1 is a developpe devant to about 174 degrees (left hip ~5 mm).
    folder = write_session(root, seed=SEED, n_trials=3, trial_seconds=6.0, static_seconds=1.0)
    stem = f"synthetic_s{SEED}"
    out = root / "report"
    numbers = compare_markersets(folder / f"{stem}_static.c3d", folder / f"{stem}_trial03.c3d", out)
    return numbers, out, folder / "truth" / f"{stem}_trial03.parquet"


def test_report_files_are_written(compared):
    numbers, out, _ = compared
    for name in ("compare.md", "compare.html", "compare.json", *numbers["plots"]):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert len(numbers["plots"]) == 4
    assert json.loads((out / "compare.json").read_text())["sets"]["core30"]["joint_count"] == 15
    md = (out / "compare.md").read_text()
    assert "| joints | 21 | 15 |" in md
    assert "<table" in (out / "compare.html").read_text()


def test_joint_counts_and_shared_structure(compared):
    numbers, _, _ = compared
    assert numbers["sets"]["dense72"]["joint_count"] == 21
    assert numbers["sets"]["core30"]["joint_count"] == 15
    assert len(numbers["shared_markers"]) == 30
    assert len(numbers["common_joints"]) == 15
    # Both sets place the root and the lumbosacral joint from the same pelvis markers.
    assert numbers["joint_centre_difference"]["root"]["p95"] < 0.002
    assert numbers["joint_centre_difference"]["lumbosacral"]["p95"] < 0.003
    # Without thigh or medial markers the subset turns its thigh with the foot and the
    # pelvis (two thirds of a turnout comes from the hip): the knees follow turnout to
    # within a centimetre, where a thigh turned with the pelvis alone put them 4-5 cm off.
    assert numbers["joint_centre_difference"]["knee_l"]["median"] < 0.01


def test_the_dense_set_reconstructs_markers_better(compared):
    numbers, _, _ = compared
    dense, core = numbers["sets"]["dense72"], numbers["sets"]["core30"]
    assert dense["marker_rms"]["median"] < 0.003
    assert dense["marker_rms_shared_markers"]["median"] < core["marker_rms_shared_markers"]["median"]


def test_spine_segments_and_their_range_of_motion(compared):
    numbers, _, _ = compared
    dense = numbers["sets"]["dense72"]["spine_range_of_motion"]
    core = numbers["sets"]["core30"]["spine_range_of_motion"]
    assert list(dense) == list(SPINE_JOINTS)
    assert list(core) == ["lumbosacral", "cervicothoracic"]
    for rom in (*dense.values(), *core.values()):
        assert len(rom["range_deg"]) == 3 and all(np.isfinite(rom["range_deg"]))


def test_hip_displacement_against_the_truth_file(compared):
    numbers, _, truth_path = compared
    table = pq.read_table(truth_path)
    hip = table.filter(pc.equal(table["kind"].cast("string"), "hip_displacement"))
    names = np.asarray(hip["name"].cast("string").to_pylist())
    vec = np.stack([hip[c].to_numpy() for c in "xyz"], axis=1)
    true_left = np.linalg.norm(vec[names == "left"], axis=1)
    dense_left = numbers["sets"]["dense72"]["hip_displacement"]["left"]
    assert true_left.max() > 0.004
    assert abs(dense_left["max"] - true_left.max()) < 0.002
    assert dense_left["median"] < np.median(true_left) + 0.002


def test_dense_set_can_fill_more_gaps_by_the_three_neighbour_rule(compared):
    numbers, _, _ = compared
    dense, core = numbers["sets"]["dense72"]["gaps"], numbers["sets"]["core30"]["gaps"]
    assert dense["gaps"] > 0 and core["gaps"] > 0
    assert dense["fillable_by_segment"] / dense["gaps"] > core["fillable_by_segment"] / core["gaps"]
    assert 0 <= core["fillable_by_rigidity"] <= core["gaps"]
    assert dense["markers_absent"] == 0 and core["markers_absent"] == 0
