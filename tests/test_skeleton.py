"""Skeleton calibration on the static trial: tree, lengths, capsule points, markers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from schemas.calibration import SkeletonCalibration
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import evaluate_markerset, load_markerset
from synthetic.body import JOINT_NAMES
from synthetic.session import SessionOptions, generate_trial, performer_body
from tasks.ingest import read_c3d
from tasks.skeleton import (
    DEFAULT_MARKER_DIAMETER,
    MIN_CLUSTER_SPREAD,
    calibrate_skeleton,
    joint_order,
    marker_dependencies,
    measured_centres,
    measured_clusters,
    select_markers,
    subject_measurements,
    track_clusters,
)
from tests.conftest import shared_c3d_dir

OPTIONS = SessionOptions(occlusion=False, trial_seconds=4.0, static_seconds=1.0)
SEED = 2


@pytest.fixture(scope="module")
def dense_static():
    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=SEED, index=0, options=OPTIONS)
    return ms, static, calibrate_skeleton(static.markers_measured, static.labels, ms)


def test_tree_has_parents_first_and_the_declared_orders(dense_static):
    ms, _, cal = dense_static
    sk = cal.skeleton
    assert sk.joint_names[0] == "root" and sk.parents[0] == -1
    assert all(0 <= sk.parents[j] < j for j in range(1, sk.n_joints))
    assert set(sk.joint_names) == set(ms.joint_names)
    for name, order in zip(sk.joint_names, sk.rotation_orders, strict=True):
        assert order == ms.joint(name).rotation_order
    assert joint_order(ms) == sk.joint_names


@pytest.mark.parametrize("markerset", ["dense72", "core30", "plugin_gait_fullbody", "cmu41"])
def test_every_set_calibrates_on_a_generated_static_trial(markerset):
    ms = load_markerset(markerset)
    static = generate_trial(ms, seed=SEED, index=0, options=OPTIONS)
    cal = calibrate_skeleton(static.markers_measured, static.labels, ms)
    assert np.isfinite(cal.skeleton.offsets).all()
    assert np.isfinite(cal.marker_local).all()
    assert cal.parameters["markers_absent"] == []
    np.testing.assert_allclose(cal.skeleton.segment_lengths, np.linalg.norm(cal.skeleton.offsets, axis=1))


def test_dense72_segment_lengths_match_the_body(dense_static):
    _, _, cal = dense_static
    body, _ = performer_body(SEED, OPTIONS)
    true_offsets = body.joint_offsets()
    sk = cal.skeleton
    for j in range(1, sk.n_joints):
        true_length = np.linalg.norm(true_offsets[JOINT_NAMES.index(sk.joint_names[j])])
        assert abs(sk.segment_lengths[j] - true_length) < 0.002, sk.joint_names[j]


def test_hip_capsule_points_sit_left_and_right_below_the_root(dense_static):
    _, _, cal = dense_static
    capsule = cal.hip_capsule_in_pelvis
    np.testing.assert_allclose(capsule[0], cal.skeleton.offsets[cal.skeleton.index("hip_l")])
    assert capsule[0, 1] > 0.05 and capsule[1, 1] < -0.05  # y points left
    assert (capsule[:, 2] < 0).all()  # below the root
    np.testing.assert_allclose(capsule[0] * [1, -1, 1], capsule[1], atol=0.005)  # nearly mirror images
    assert np.isfinite(cal.shoulder_capsule_in_parent).all()


def test_static_markers_are_reproduced_by_their_segment_frames(dense_static):
    ms, static, cal = dense_static
    points = {label: static.markers_measured[:, m] for m, label in enumerate(ms.labels)}
    centres, frames = evaluate_markerset(ms, points)
    names = cal.skeleton.joint_names
    for m, label in enumerate(cal.marker_labels):
        j = cal.marker_joint[m]
        rot = frames[cal.segments[j]][1]
        predicted = centres[names[j]] + rot @ cal.marker_local[m]
        err = np.linalg.norm(predicted - points[label], axis=1)
        # Skin artefact (2 mm) and centres placed from neighbouring segments.
        assert np.median(err) < 0.004 and err.max() < 0.008, label


def test_clusters_track_the_joint_they_are_relative_to(dense_static):
    ms, static, cal = dense_static
    markers, _ = select_markers(static.markers_measured, static.labels, cal.marker_labels)
    rotations, origins = track_clusters(cal, markers, np.ones(markers.shape[:2]))
    points = {label: markers[:, m] for m, label in enumerate(ms.labels)}
    centres, _ = evaluate_markerset(ms, points)
    knee = cal.skeleton.index("knee_l")  # the shank carries ankle markers and LSHN
    assert np.linalg.norm(origins[:, knee] - centres["knee_l"], axis=1).max() < 0.004
    foot = cal.skeleton.index("ankle_l")  # two foot markers: no cluster
    assert np.isnan(origins[:, foot]).all()
    np.testing.assert_allclose(
        np.einsum("fji,fjk->fik", rotations[:, knee], rotations[:, knee]),
        np.broadcast_to(np.eye(3), rotations[:, knee].shape),
        atol=1e-10,
    )


def test_dependencies_name_the_markers_behind_a_joint():
    ms = load_markerset("dense72")
    deps = marker_dependencies(ms)
    assert {"LKNE", "LKNM", "LKNF"} <= deps["knee_l"]
    assert {"LASI", "RASI", "LPSI", "RPSI"} <= deps["hip_l"]
    assert "RKNE" not in deps["knee_l"]


def test_calibration_round_trips_through_json(dense_static):
    _, _, cal = dense_static
    again = SkeletonCalibration.from_dict(json.loads(json.dumps(cal.to_dict(algorithm_version="test"))))
    np.testing.assert_array_equal(again.skeleton.offsets, cal.skeleton.offsets)
    np.testing.assert_array_equal(again.marker_local, cal.marker_local)
    assert again.skeleton.joint_names == cal.skeleton.joint_names
    assert again.joint_markers == cal.joint_markers
    assert again.markerset_sha256 == cal.markerset_sha256


def test_a_trial_without_the_sets_markers_is_refused():
    ms = load_markerset("dense72")
    positions = np.zeros((10, 2, 3))
    with pytest.raises(ValueError, match="never defined"):
        calibrate_skeleton(positions, ["A", "B"], ms)


def test_an_absent_marker_is_reported_and_not_invented():
    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=SEED, index=0, options=OPTIONS)
    keep = [i for i, label in enumerate(static.labels) if label != "LTHI"]
    labels = [static.labels[i] for i in keep]
    cal = calibrate_skeleton(static.markers_measured[:, keep], labels, ms)
    assert cal.parameters["markers_absent"] == ["LTHI"]
    assert np.isnan(cal.marker_local[cal.marker_labels.index("LTHI")]).all()


def test_plugin_gait_subject_measurements_place_knee_and_ankle():
    static = read_c3d(shared_c3d_dir() / "pycgm" / "Static_trial.c3d")
    widths = subject_measurements(static.parameters)
    assert widths["knee_l"] == pytest.approx(0.144)
    assert widths["ankle_r"] == pytest.approx(0.089)
    assert "marker_diameter" not in widths
    ms = load_markerset("plugin_gait_fullbody")
    cal = calibrate_skeleton(np.asarray(static.positions), static.labels, ms, measurements=widths)
    assert {"knee_l", "knee_r", "ankle_l", "ankle_r"} <= set(cal.centre_adjust)
    markers, _ = select_markers(np.asarray(static.positions), static.labels, ms.labels)
    centres, _ = measured_centres(ms, markers, cal.centre_adjust)
    lateral = markers[:, ms.labels.index("LKNE")]
    distance = np.nanmedian(np.linalg.norm(centres["knee_l"] - lateral, axis=1))
    # The shift is the static mean; frame to frame the centre varies with the sway.
    assert distance == pytest.approx(0.5 * 0.144 + 0.5 * DEFAULT_MARKER_DIAMETER, abs=5e-4)


def test_subject_measurements_ignore_what_is_not_there():
    assert subject_measurements({}) == {}
    assert subject_measurements({"PROCESSING": {"LKneeWidth": {"value": [0.0]}}}) == {}
    got = subject_measurements({"PROCESSING": {"MarkerDiameter": {"value": [14.0]}, "RKneeWidth": {"value": [100]}}})
    assert got == {"marker_diameter": pytest.approx(0.014), "knee_r": pytest.approx(0.1)}


def test_a_thigh_triple_near_a_line_does_not_pose_the_thigh(dense_static):
    _, static, cal = dense_static
    markers, codes = select_markers(static.markers_measured, static.labels, cal.marker_labels)
    thigh = cal.skeleton.index("hip_l")
    for kept, poses in ((("LKNE", "LTRO", "LTHI"), False), (("LKNE", "LKNM", "LTHI"), True)):
        origin = codes.copy()
        for m in cal.cluster_markers(thigh):
            if cal.marker_labels[m] not in kept:
                origin[:, m] = ORIGIN_MISSING
        # The lateral triple lies within 7.3 mm (RMS) of a line, the head 8 cm off it.
        assert measured_clusters(cal, markers, origin)[:, thigh].all() == poses


def test_measured_clusters_judge_each_frame_by_its_own_measured_markers(dense_static):
    _, static, cal = dense_static
    markers, codes = select_markers(static.markers_measured, static.labels, cal.marker_labels)
    rng = np.random.default_rng(3)
    origin = np.where(rng.random(codes.shape) < 0.3, ORIGIN_MISSING, codes).astype(codes.dtype)
    got = measured_clusters(cal, markers, origin)
    thigh = cal.skeleton.index("hip_l")
    members = cal.cluster_markers(thigh)
    local = cal.marker_local[members]
    for f in range(0, len(origin), 7):
        seen = local[(origin[f, members] == ORIGIN_MEASURED) & np.isfinite(markers[f, members]).all(axis=1)]
        if len(seen) < 3:
            assert not got[f, thigh]
            continue
        spread = np.sqrt(np.linalg.eigvalsh(np.cov(seen.T, bias=True))[:2].sum())
        assert got[f, thigh] == (spread >= MIN_CLUSTER_SPREAD)
