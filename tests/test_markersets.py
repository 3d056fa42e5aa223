"""Marker-set definitions: shape of the shipped sets, validation, and the formulas."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from schemas.markerset import (
    MarkerSet,
    available_markersets,
    evaluate_markerset,
    load_markerset,
    markerset_sha256,
)
from synthetic.body import JOINT_NAMES, LANDMARKS, SEGMENT_NAMES, landmark_for_label


def _manifest_labels(corpus: Path, path: str) -> list[str]:
    files = json.loads((corpus / "MANIFEST.json").read_text())["files"]
    return next(f["labels"] for f in files if f["path"] == path)


def test_shipped_sets_load() -> None:
    assert available_markersets() == ("cmu41", "core30", "dense72", "plugin_gait_fullbody")
    sizes = {name: len(load_markerset(name).markers) for name in available_markersets()}
    assert sizes == {"cmu41": 41, "core30": 30, "dense72": 72, "plugin_gait_fullbody": 39}
    assert len(markerset_sha256("dense72")) == 64


def test_core30_is_the_core_of_dense72_and_says_it_is_our_own_layout() -> None:
    core, dense = load_markerset("core30"), load_markerset("dense72")
    assert set(core.labels) < set(dense.labels)
    assert "project's own layout" in core.description
    assert "vendor" in core.description


def test_dense72_has_the_joint_and_spine_markers() -> None:
    dense = load_markerset("dense72")
    labels = set(dense.labels)
    for side in "LR":
        for joint in ("KN", "AN", "EL"):
            assert {f"{side}{joint}M", f"{side}{joint}F"} <= labels
        assert {f"{side}WRA", f"{side}WRB", f"{side}WRF", f"{side}TRO", f"{side}SHF", f"{side}SHB"} <= labels
    per_segment: dict[str, int] = {}
    for m in dense.markers:
        per_segment[m.segment] = per_segment.get(m.segment, 0) + 1
    spine = [s for s in ("lumbar", "thorax_lower", "thorax_middle", "thorax_upper") if per_segment.get(s, 0) >= 3]
    assert len(spine) == 4
    assert per_segment["neck"] >= 3
    knee = dense.joint("knee_l").centre
    assert knee.model_dump() == {"midpoint": [{"midpoint": ["LKNE", "LKNM"]}, "LKNF"]}


def test_vendor_labels_match_the_real_files(shared_c3d: Path) -> None:
    pig = _manifest_labels(shared_c3d, "pycgm/Static_trial.c3d")[:39]
    assert list(load_markerset("plugin_gait_fullbody").labels) == pig
    movement = _manifest_labels(shared_c3d, "pycgm/Movement_trial.c3d")
    assert set(pig) <= set(movement)
    cmu = [label.split(":", 1)[1] for label in _manifest_labels(shared_c3d, "cmu/cmu_85_02.c3d")]
    assert list(load_markerset("cmu41").labels) == cmu


@pytest.mark.parametrize("name", ["cmu41", "core30", "dense72", "plugin_gait_fullbody"])
def test_joint_names_are_truth_names_and_markers_exist_in_the_body(name: str) -> None:
    ms = load_markerset(name)
    assert set(ms.joint_names) <= set(JOINT_NAMES)
    assert ms.joint("root").parent is None
    for label in ms.labels:
        assert landmark_for_label(label, name) in LANDMARKS


def test_dense72_segments_are_the_body_model_segments() -> None:
    dense = load_markerset("dense72")
    assert set(dense.segments) == set(SEGMENT_NAMES)
    for m in dense.markers:
        assert LANDMARKS[landmark_for_label(m.label, "dense72")][0] == m.segment


def _tiny(**changes: object) -> dict:
    doc = {
        "name": "tiny",
        "schema_version": 1,
        "description": "test",
        "markers": [
            {"label": "A", "segment": "s"},
            {"label": "B", "segment": "s"},
            {"label": "C", "segment": "s"},
        ],
        "segments": {
            "s": {
                "origin": "j",
                "primary": {"axis": "z", "from": "A", "to": "B"},
                "secondary": {"axis": "x", "from": "A", "to": "C"},
            }
        },
        "joints": [
            {"name": "j", "parent": None, "segment": "s", "rotation_order": "XYZ",
             "centre": {"midpoint": [{"midpoint": ["A", "B"]}, "C"]}},
        ],
    }
    doc.update(changes)
    return doc


def test_formulas_known_values() -> None:
    ms = MarkerSet.model_validate(_tiny())
    points = {"A": np.array([[0.0, 0.0, 0.0]]), "B": np.array([[0.0, 0.0, 2.0]]), "C": np.array([[4.0, 0.0, 0.0]])}
    centres, frames = evaluate_markerset(ms, points)
    np.testing.assert_allclose(centres["j"], [[2.0, 0.0, 0.5]])
    origin, rotation = frames["s"]
    np.testing.assert_allclose(origin, [[2.0, 0.0, 0.5]])
    np.testing.assert_allclose(rotation[0], np.eye(3), atol=1e-12)
    offset = {"in_frame": "s", "offset": [0.5, 0.0, 0.0], "at": "A", "scale": ["A", "B"]}
    joints = [*_tiny()["joints"],
              {"name": "k", "parent": "j", "segment": "t", "rotation_order": "YXZ", "centre": offset}]
    segments = {**_tiny()["segments"], "t": {"origin": "k", "primary": {"axis": "y", "along": ["s", "y"]},
                                              "secondary": {"axis": "z", "from": "A", "to": "B"}}}
    ms2 = MarkerSet.model_validate(_tiny(joints=joints, segments=segments))
    centres2, frames2 = evaluate_markerset(ms2, points)
    # A + R @ (0.5 * |A - B|, 0, 0) = (1, 0, 0)
    np.testing.assert_allclose(centres2["k"], [[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(frames2["t"][1][0], np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    "changes",
    [
        {"joints": [{"name": "j", "parent": None, "segment": "s", "rotation_order": "XYZ",
                     "centre": {"weighted": [["A", 0.5], ["B", 0.6]]}}]},
        {"joints": [{"name": "j", "parent": None, "segment": "s", "rotation_order": "XYZ", "centre": "NOPE"}]},
        {"joints": [{"name": "j", "parent": None, "segment": "s", "rotation_order": "XXZ", "centre": "A"}]},
        {"joints": [{"name": "j", "parent": None, "segment": "s", "rotation_order": "XYZ",
                     "centre": {"in_frame": "s", "offset": [0, 0, 0]}}]},
        {"markers": [{"label": "A", "segment": "nowhere"}]},
    ],
    ids=["weights", "unknown-point", "rotation-order", "cycle", "unknown-segment"],
)
def test_invalid_definitions_are_refused(changes: dict) -> None:
    with pytest.raises(ValidationError):
        MarkerSet.model_validate(_tiny(**changes))


@pytest.mark.parametrize("name", ["cmu41", "core30", "dense72", "plugin_gait_fullbody"])
def test_shipped_offsets_match_the_body_model(name: str) -> None:
    from synthetic.markerset_offsets import offset_drift

    drift = offset_drift(name)
    assert drift  # every set has joints fixed in a segment frame
    assert max(drift.values()) < 1e-4, drift
