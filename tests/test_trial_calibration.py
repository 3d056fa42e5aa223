"""Calibration on the trial itself (``calibrate_on_trial``) and girdle-borne markers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import yaml

from schemas.calibration import SOCKET_CHAINS, SkeletonCalibration
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import MarkerSet, load_markerset, markerset_text
from schemas.motion import forward_kinematics
from synthetic.session import SessionOptions, generate_trial
from tasks.ik import calibrate_on_trial, predicted_markers, solve_capture, solve_motion
from tasks.ingest import read_c3d
from tasks.kinematics import compose_rotations, quaternions_to_matrices
from tasks.skeleton import (
    calibrate_skeleton,
    subject_measurements,
)
from tests.conftest import shared_c3d_dir
from tests.generated import calibrated_pair

SEED = 1
TRIAL = 3


def _session(name: str):
    return calibrated_pair(name, seed=SEED, trial=TRIAL)


@pytest.fixture(scope="module")
def pig_session():
    return _session("plugin_gait_fullbody")


def overall_rms(result) -> float:
    return float(np.sqrt(np.nanmean(result.marker_rms**2)))


def test_acromion_markers_follow_the_shoulder(pig_session):
    _, static, _, calibration = pig_session
    thorax = calibration.segments.index("thorax")
    for side in "lr":
        m = calibration.marker_labels.index(f"{side.upper()}SHO")
        assert calibration.marker_joint[m] == thorax
        assert calibration.marker_anchor[m] == calibration.skeleton.index(f"shoulder_{side}")
        assert m not in calibration.cluster_markers(thorax)
    result = solve_motion(static.markers_measured, static.labels, calibration, rate=static.rate, trial_rounds=0)
    world_r = compose_rotations(quaternions_to_matrices(result.local_rotations), result.skeleton.parents)
    predicted = predicted_markers(calibration, result.world_positions, world_r)
    for label in ("LSHO", "RSHO"):
        m = calibration.marker_labels.index(label)
        err = np.linalg.norm(predicted[:, m] - static.markers_measured[:, static.labels.index(label)], axis=1)
        assert np.median(err) < 0.003


def test_a_marker_may_only_follow_a_child_of_its_segments_joint():
    data = yaml.safe_load(markerset_text("plugin_gait_fullbody"))
    for marker in data["markers"]:
        if marker["label"] == "LSHO":
            marker["follows"] = "knee_l"
    with pytest.raises(ValueError, match="follows"):
        MarkerSet.model_validate(data)


def test_calibration_round_trip_keeps_the_anchors(pig_session):
    _, _, _, calibration = pig_session
    again = SkeletonCalibration.from_dict(calibration.to_dict(algorithm_version="test"))
    np.testing.assert_array_equal(again.marker_anchor, calibration.marker_anchor)
    # A calibration stored before anchors existed: every marker rides its own segment.
    old = calibration.to_dict(algorithm_version="test")
    del old["marker_anchor"]
    np.testing.assert_array_equal(SkeletonCalibration.from_dict(old).marker_anchor, calibration.marker_joint)


def test_the_trial_refits_a_wrong_bone(pig_session):
    _, _, dynamic, calibration = pig_session
    knee = calibration.skeleton.index("knee_l")
    offsets = np.array(calibration.skeleton.offsets)
    offsets[knee] += np.array([0.0, 0.0, 0.02])  # a thigh 2 cm short
    skeleton = dataclasses.replace(
        calibration.skeleton, offsets=offsets, segment_lengths=np.linalg.norm(offsets, axis=1)
    )
    wrong = dataclasses.replace(calibration, skeleton=skeleton)
    fitted = calibrate_on_trial(dynamic.markers_measured, dynamic.labels, wrong)
    error = np.linalg.norm(fitted.skeleton.offsets[knee] - calibration.skeleton.offsets[knee])
    assert error < 0.010  # measured 8 mm left of the 20 mm
    before = solve_motion(dynamic.markers_measured, dynamic.labels, wrong, rate=dynamic.rate, trial_rounds=0)
    after = solve_motion(dynamic.markers_measured, dynamic.labels, fitted, rate=dynamic.rate, trial_rounds=0)
    assert overall_rms(after) < overall_rms(before) - 0.002


def test_sockets_and_pelvis_keep_the_static_calibration(pig_session):
    _, _, dynamic, calibration = pig_session
    fitted = calibrate_on_trial(dynamic.markers_measured, dynamic.labels, calibration)
    assert fitted.parameters["trial_fit"]["rounds"] >= 1
    for name in SOCKET_CHAINS:
        j = calibration.skeleton.index(name)
        np.testing.assert_array_equal(fitted.skeleton.offsets[j], calibration.skeleton.offsets[j])
    pelvis = calibration.cluster_markers(0)
    np.testing.assert_array_equal(fitted.marker_local[pelvis], calibration.marker_local[pelvis])


def test_filled_samples_never_shape_the_calibration(pig_session):
    ms, _, _, calibration = pig_session
    options = SessionOptions(occlusion=True, trial_seconds=6.0, static_seconds=1.0)
    dynamic = generate_trial(ms, seed=SEED, index=TRIAL, options=options)
    missing = np.isnan(dynamic.markers_measured).any(axis=2)
    assert missing.any()
    # The same gaps "filled" with a guess 5 cm off and coded as filled.
    filled = np.where(missing[..., None], np.nan_to_num(dynamic.markers_measured) + 0.05, dynamic.markers_measured)
    origin = np.where(missing, 2, ORIGIN_MEASURED).astype(np.uint8)
    with_fill = calibrate_on_trial(filled, dynamic.labels, calibration, origin=origin)
    without = calibrate_on_trial(dynamic.markers_measured, dynamic.labels, calibration)
    np.testing.assert_allclose(with_fill.skeleton.offsets, without.skeleton.offsets, atol=1e-12)
    np.testing.assert_allclose(with_fill.marker_local, without.marker_local, atol=1e-12)


def test_the_result_is_predicted_from_its_own_constant_skeleton(pig_session):
    _, _, dynamic, calibration = pig_session
    result = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate)
    provenance = result.parameters["trial_calibration"]
    assert provenance["rounds"] >= 1 and provenance["frames"] > 0
    fitted = SkeletonCalibration.from_dict(provenance["calibration"])
    np.testing.assert_array_equal(fitted.skeleton.offsets, result.skeleton.offsets)
    # Bones constant at the refitted lengths; the arrays are their own FK.
    assert np.nanmax(result.bone_length_deviation) < 1e-9
    ok = np.isfinite(result.local_rotations).all(axis=(1, 2))
    world_p, world_r = forward_kinematics(
        result.skeleton.parents, result.root_translation[ok], result.local_rotations[ok],
        result.local_translations[ok],
    )
    np.testing.assert_allclose(world_p, result.world_positions[ok], atol=1e-12)
    # marker_rms compares measured markers with those the solved skeleton carries.
    predicted = predicted_markers(fitted, world_p, world_r)
    measured = np.stack([dynamic.markers_measured[ok, dynamic.labels.index(lab)] for lab in fitted.marker_labels], 1)
    err2 = np.sum((predicted - measured) ** 2, axis=2)
    rms = np.sqrt(np.nanmean(err2, axis=1))
    np.testing.assert_allclose(rms, result.marker_rms[ok], atol=1e-9)
    assert np.all(np.nanmax(np.sqrt(err2), axis=1) > 1e-4)  # nothing copied from the input


def test_a_set_whose_static_trial_measures_its_centres_is_not_refitted(pig_session):
    ms = load_markerset("dense72")
    assert not ms.trial_calibration
    assert load_markerset("plugin_gait_fullbody").trial_calibration
    assert load_markerset("cmu41").trial_calibration


def test_pycgm_movement_refit_on_one_half_predicts_the_other():
    folder = shared_c3d_dir() / "pycgm"
    static, movement = read_c3d(folder / "Static_trial.c3d"), read_c3d(folder / "Movement_trial.c3d")
    ms = load_markerset("plugin_gait_fullbody")
    calibration = calibrate_skeleton(
        np.asarray(static.positions), static.labels, ms, measurements=subject_measurements(static.parameters)
    )
    positions, origin = np.asarray(movement.positions), np.asarray(movement.origin)
    half = positions.shape[0] // 2
    fitted = calibrate_on_trial(positions[:half], movement.labels, calibration, origin=origin[:half])
    held_out = solve_motion(
        positions[half:], movement.labels, fitted, rate=movement.rate, origin=origin[half:], trial_rounds=0
    )
    static_only = solve_motion(
        positions[half:], movement.labels, calibration, rate=movement.rate, origin=origin[half:], trial_rounds=0
    )
    # Measured 8.5 mm on the unseen half, against 20 mm with the static calibration.
    assert overall_rms(held_out) < 0.010
    assert overall_rms(held_out) < 0.6 * overall_rms(static_only)
    in_sample = solve_capture(movement, calibration)
    assert (in_sample.joint_origin != ORIGIN_MISSING).mean() > 0.99


def test_a_marker_lost_for_the_whole_trial_leaves_the_rest_refitted(pig_session):
    _, _, dynamic, calibration = pig_session
    # The left leg gestures in this trial, so its thigh is the one the motion can refit.
    knee = calibration.skeleton.index("knee_l")
    offsets = np.array(calibration.skeleton.offsets)
    offsets[knee] += np.array([0.0, 0.0, 0.02])  # a left thigh 2 cm short
    skeleton = dataclasses.replace(calibration.skeleton, offsets=offsets,
                                   segment_lengths=np.linalg.norm(offsets, axis=1))
    wrong = dataclasses.replace(calibration, skeleton=skeleton)
    positions = dynamic.markers_measured.copy()
    positions[:, dynamic.labels.index("RTOE")] = np.nan  # the right foot unsolved throughout
    fitted = calibrate_on_trial(positions, dynamic.labels, wrong)
    fit = fitted.parameters["trial_fit"]
    assert fit["rounds"] >= 1 and fit["frames"] > 0 and fit["samples"] > 0
    error = np.linalg.norm(fitted.skeleton.offsets[knee] - calibration.skeleton.offsets[knee])
    assert error < 0.010  # as with every marker there


def test_a_trial_with_nothing_measured_records_no_refit(pig_session):
    _, _, dynamic, calibration = pig_session
    empty = np.full_like(dynamic.markers_measured[:30], np.nan)
    with pytest.warns(RuntimeWarning, match="no measured marker sample"):
        fitted = calibrate_on_trial(empty, dynamic.labels, calibration)
    assert fitted is calibration
    with pytest.warns(RuntimeWarning, match="no measured marker sample"):
        result = solve_motion(empty, dynamic.labels, calibration, rate=dynamic.rate)
    assert result.parameters["trial_calibration"]["rounds"] == 0
    assert "calibration" not in result.parameters["trial_calibration"]


@pytest.fixture(scope="module")
def cmu_session():
    ms, _, dynamic, calibration = _session("cmu41")
    return ms, dynamic, calibration


def test_a_joint_the_set_keeps_is_not_refitted_but_its_markers_are(cmu_session):
    ms, dynamic, calibration = cmu_session
    kept = [j.name for j in ms.joints if not j.trial_refit]
    assert kept == ["lumbosacral"]
    fitted = calibrate_on_trial(dynamic.markers_measured, dynamic.labels, calibration)
    assert fitted.parameters["trial_fit"]["rounds"] >= 1
    j = calibration.skeleton.index("lumbosacral")
    np.testing.assert_array_equal(fitted.skeleton.offsets[j], calibration.skeleton.offsets[j])
    moved = np.linalg.norm(fitted.marker_local - calibration.marker_local, axis=1)
    assert moved[calibration.cluster_markers(j)].max() > 1e-4
    # The joint above the upper trunk is refitted as before.
    upper = calibration.skeleton.index("upperthoracic")
    assert np.linalg.norm(fitted.skeleton.offsets[upper] - calibration.skeleton.offsets[upper]) > 1e-5


def test_the_cmu_trunk_has_two_segments_split_between_t10_and_c7(cmu_session):
    ms, _, _ = cmu_session
    segment_of = {m.label: m.segment for m in ms.markers}
    assert {segment_of[m] for m in ("T10", "STRN", "RBAC")} == {"thorax_lower"}
    assert {segment_of[m] for m in ("C7", "CLAV", "LSHO", "RSHO")} == {"thorax_upper"}
    assert ms.joint("upperthoracic").parent == "lumbosacral"
    for child in ("cervicothoracic", "shoulder_l", "shoulder_r"):
        assert ms.joint(child).parent == "upperthoracic"
