"""Limb IK and the whole-body solve: invariants, generator truth, real captures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_RIGID_LS
from schemas.markerset import load_markerset
from schemas.motion import MotionResult, forward_kinematics
from synthetic.body import JOINT_NAMES
from synthetic.session import SessionOptions, generate_trial
from tasks.ik import aimed_chain, solve_capture, solve_motion, two_bone_ik
from tasks.ingest import read_c3d
from tasks.skeleton import calibrate_skeleton, subject_measurements
from tests.conftest import shared_c3d_dir

CLEAN = SessionOptions(occlusion=False, trial_seconds=6.0, static_seconds=1.0)
OCCLUDED = SessionOptions(occlusion=True, trial_seconds=6.0, static_seconds=1.0)
# Seed 1, trial 3 is a developpe devant to about 174 degrees: the left femoral head
# moves about 5 mm in its capsule.
SEED, TRIAL = 1, 3


def solve_generated(markerset: str, options: SessionOptions, seed: int = SEED, trial: int = TRIAL, **kw):
    ms = load_markerset(markerset)
    static = generate_trial(ms, seed=seed, index=0, options=options)
    dynamic = generate_trial(ms, seed=seed, index=trial, options=options)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    result = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, **kw)
    return calibration, dynamic, result


def joint_errors(result: MotionResult, dynamic) -> np.ndarray:
    """``(F, J)`` metres: solved joint centres against the generator's."""
    truth = np.stack([dynamic.pose.joint_positions[:, JOINT_NAMES.index(n)] for n in result.skeleton.joint_names],
                     axis=1)
    return np.linalg.norm(result.world_positions - truth, axis=2)


@pytest.fixture(scope="module")
def dense_clean():
    return solve_generated("dense72", CLEAN)


@pytest.fixture(scope="module")
def dense_occluded():
    return solve_generated("dense72", OCCLUDED, seed=5, trial=2)


# ---------------------------------------------------------------- the chains


def test_two_bone_ik_reaches_reachable_targets_with_exact_lengths():
    rng = np.random.default_rng(0)
    root = rng.normal(size=(500, 3))
    direction = rng.normal(size=(500, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    target = root + direction * rng.uniform(0.05, 0.79, size=(500, 1))
    pole = root + rng.normal(size=(500, 3))
    middle, end, residual = two_bone_ik(root, target, pole, 0.42, 0.40)
    # FK of the solution: root -> middle -> end, bones at their lengths, end on target.
    np.testing.assert_allclose(np.linalg.norm(middle - root, axis=1), 0.42, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(end - middle, axis=1), 0.40, atol=1e-12)
    np.testing.assert_allclose(end, target, atol=1e-12)
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    # The knee bends toward the pole: middle, root, end and pole share a plane.
    normal = np.cross(end - root, middle - root)
    np.testing.assert_allclose(np.sum(normal * (pole - root), axis=1), 0.0, atol=1e-9)
    u = (end - root) / np.linalg.norm(end - root, axis=1, keepdims=True)

    def off_line(p):
        v = p - root
        return v - np.sum(v * u, axis=1, keepdims=True) * u

    assert (np.sum(off_line(middle) * off_line(pole), axis=1) >= 0).all()


def test_two_bone_ik_out_of_reach_lands_on_the_line_and_reports_the_residual():
    root = np.zeros((3, 3))
    target = np.array([[0.0, 0.0, 1.0], [0.0, 0.9, 0.0], [0.01, 0.0, 0.0]])
    pole = np.array([[1.0, 0.0, 0.0]] * 3)
    middle, end, residual = two_bone_ik(root, target, pole, 0.42, 0.40)
    np.testing.assert_allclose(residual, [1.0 - 0.82, 0.9 - 0.82, 0.02 - 0.01], atol=1e-12)
    np.testing.assert_allclose(end[0], [0, 0, 0.82], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(middle - root, axis=1), 0.42, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(end - middle, axis=1), 0.40, atol=1e-12)


def test_aimed_chain_keeps_the_measured_knee_direction():
    rng = np.random.default_rng(1)
    root = rng.normal(size=(200, 3))
    knee = root + rng.normal(size=(200, 3))
    target = knee + rng.normal(size=(200, 3))
    middle, end, residual = aimed_chain(root, knee, target, 0.42, 0.40)
    np.testing.assert_allclose(np.linalg.norm(middle - root, axis=1), 0.42, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(end - middle, axis=1), 0.40, atol=1e-12)
    np.testing.assert_allclose(np.cross(middle - root, knee - root), 0.0, atol=1e-12)
    np.testing.assert_allclose(residual, np.abs(np.linalg.norm(target - middle, axis=1) - 0.40), atol=1e-12)
    # A target at the bone's length from the solved knee is reached exactly.
    exact = middle + 0.40 * (target - middle) / np.linalg.norm(target - middle, axis=1, keepdims=True)
    _, end2, residual2 = aimed_chain(root, knee, exact, 0.42, 0.40)
    np.testing.assert_allclose(end2, exact, atol=1e-12)
    np.testing.assert_allclose(residual2, 0.0, atol=1e-12)


# ---------------------------------------------------------------- generator truth


def test_dense72_joint_centres_meet_the_targets(dense_clean):
    _, dynamic, result = dense_clean
    err = joint_errors(result, dynamic)
    assert np.isfinite(err).all()
    assert np.median(err) < 0.005
    assert np.percentile(err, 95) < 0.010


def test_bone_lengths_are_constant(dense_clean):
    calibration, _, result = dense_clean
    assert np.nanmax(result.bone_length_deviation) < 1e-9
    sk = result.skeleton
    sockets = {sk.index(n) for n in ("hip_l", "hip_r", "shoulder_l", "shoulder_r")}
    for j in range(1, sk.n_joints):
        if j in sockets:
            continue
        length = np.linalg.norm(result.world_positions[:, j] - result.world_positions[:, sk.parents[j]], axis=1)
        np.testing.assert_allclose(length, sk.segment_lengths[j], atol=1e-9)
    # dense72's static trial measures its joint centres: no refit on the trial. Only
    # the femoral heads are recalibrated on the trial's quiet frames, which moves each
    # thigh's length by no more than the head moved.
    assert result.parameters["trial_calibration"]["rounds"] == 0
    knees = [sk.index(n) for n in ("knee_l", "knee_r")]
    others = [j for j in range(sk.n_joints) if j not in knees]
    np.testing.assert_array_equal(sk.segment_lengths[others], calibration.skeleton.segment_lengths[others])
    for hip, knee in zip(("hip_l", "hip_r"), knees, strict=True):
        change = np.linalg.norm(result.parameters["hip_head_calibration"][hip]["change_m"])
        assert abs(sk.segment_lengths[knee] - calibration.skeleton.segment_lengths[knee]) <= change + 1e-12


def test_hip_displacement_follows_the_truth(dense_clean):
    _, dynamic, result = dense_clean
    truth = dynamic.pose.hip_displacements
    assert np.linalg.norm(truth, axis=2).max() > 0.004  # the trial moves the head
    err = np.linalg.norm(result.parameters["hip_displacement_vectors"] - truth, axis=2)
    assert np.median(err) < 0.002
    assert np.percentile(err, 95) < 0.003
    peak = np.unravel_index(np.argmax(np.linalg.norm(truth, axis=2)), truth.shape[:2])
    assert abs(result.hip_displacement[peak] - np.linalg.norm(truth[peak])) < 0.002
    # The plain capsule-aimed IK reaches the capsule and sees none of it.
    assert result.parameters["hip_reach_residual"][peak] < 0.001


def test_motion_result_is_its_own_forward_kinematics(dense_clean):
    _, _, result = dense_clean
    world, _ = forward_kinematics(
        result.skeleton.parents, result.root_translation, result.local_rotations, result.local_translations
    )
    np.testing.assert_allclose(world, result.world_positions, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(result.local_rotations, axis=2), 1.0, atol=1e-12)
    fixed = [j for j, n in enumerate(result.skeleton.joint_names)
             if n not in ("hip_l", "hip_r", "shoulder_l", "shoulder_r")]
    np.testing.assert_allclose(
        result.local_translations[:, fixed[1:]],
        np.broadcast_to(result.skeleton.offsets[fixed[1:]], result.local_translations[:, fixed[1:]].shape),
    )


def test_quality_on_clean_generated_markers(dense_clean):
    _, _, result = dense_clean
    assert np.nanmax(result.marker_rms) < 0.004
    assert (result.joint_origin == ORIGIN_MEASURED).all()
    assert not np.isnan(result.euler_deg).any()
    assert result.euler_deg.shape == (result.n_frames, result.skeleton.n_joints, 3)
    gaps = np.array([g for g in result.parameters["euler_paper_gap_deg"].values() if np.isfinite(g)])
    assert gaps.size and (gaps < 1e-6).all()


def test_occluded_trial_says_which_joints_used_filled_data(dense_occluded):
    _, dynamic, result = dense_occluded
    assert dynamic.missing.any()
    codes = set(np.unique(result.joint_origin).tolist())
    assert ORIGIN_RIGID_LS in codes and ORIGIN_MEASURED in codes
    unsolved = result.joint_origin == ORIGIN_MISSING
    assert np.isnan(result.world_positions[unsolved]).all()
    assert np.isfinite(result.world_positions[~unsolved]).all()
    err = joint_errors(result, dynamic)
    assert np.nanmedian(err) < 0.005
    assert np.nanpercentile(err, 95) < 0.010


def test_a_medial_marker_that_comes_off_leaves_the_knee_tracked():
    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=SEED, index=0, options=CLEAN)
    dynamic = generate_trial(ms, seed=SEED, index=TRIAL, options=CLEAN)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    full = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=120.0)
    markers = dynamic.markers_measured.copy()
    markers[200:, ms.labels.index("LKNM")] = np.nan
    partial = solve_motion(markers, dynamic.labels, calibration, rate=120.0)
    knee = full.skeleton.index("knee_l")
    assert (partial.joint_origin[200:, knee] == ORIGIN_RIGID_LS).all()
    assert (partial.joint_origin[:200, knee] == ORIGIN_MEASURED).all()
    shift = np.linalg.norm(partial.world_positions[:, knee] - full.world_positions[:, knee], axis=1)
    assert shift.max() < 0.003
    assert partial.parameters["markers_predicted"] == len(markers) - 200


def test_full_capsule_pull_without_thigh_markers_is_the_plain_method():
    _, _, result = solve_generated("core30", CLEAN, capsule_pull=1.0)
    np.testing.assert_allclose(result.hip_displacement, result.parameters["hip_reach_residual"], atol=1e-12)
    assert result.parameters["hip_target_from_capsule"] == [1.0, 1.0]


def test_capsule_pull_outside_the_unit_interval_is_refused(dense_clean):
    calibration, dynamic, _ = dense_clean
    with pytest.raises(ValueError):
        solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=120.0, capsule_pull=1.5)


# ---------------------------------------------------------------- real captures


@pytest.fixture(scope="module")
def pycgm_pair():
    folder = shared_c3d_dir() / "pycgm"
    return read_c3d(folder / "Static_trial.c3d"), read_c3d(folder / "Movement_trial.c3d")


def test_pycgm_static_and_movement_marker_reconstruction(pycgm_pair):
    static, movement = pycgm_pair
    ms = load_markerset("plugin_gait_fullbody")
    calibration = calibrate_skeleton(
        np.asarray(static.positions), static.labels, ms, measurements=subject_measurements(static.parameters)
    )
    on_static = solve_capture(static, calibration)
    on_movement = solve_capture(movement, calibration)
    assert np.sqrt(np.nanmean(on_static.marker_rms**2)) < 0.004
    # Measured 6.5 mm RMS (22 mm with the static calibration as given): the set's
    # nominal joint centres are refitted to the trial's motion.
    assert on_movement.parameters["trial_calibration"]["rounds"] >= 1
    assert np.sqrt(np.nanmean(on_movement.marker_rms**2)) < 0.010
    assert np.nanmax(on_movement.bone_length_deviation) < 1e-9
    assert (on_movement.joint_origin != ORIGIN_MISSING).mean() > 0.99


def test_cmu_trial_as_its_own_reference(shared_c3d):
    capture = read_c3d(shared_c3d / "cmu" / "cmu_85_02.c3d")
    ms = load_markerset("cmu41")
    calibration = calibrate_skeleton(np.asarray(capture.positions), capture.labels, ms)
    result = solve_capture(capture, calibration)
    assert calibration.parameters["markers_absent"] == []
    # Measured 9.6 mm RMS on this acrobatic trial (13.3 mm without the refit).
    assert np.sqrt(np.nanmean(result.marker_rms**2)) < 0.010
    assert np.nanmax(result.bone_length_deviation) < 1e-9


def test_refinement_sweeps_lower_the_marker_error_and_keep_the_bones(shared_c3d):
    capture = read_c3d(shared_c3d / "cmu" / "cmu_85_02.c3d")
    ms = load_markerset("cmu41")
    calibration = calibrate_skeleton(np.asarray(capture.positions), capture.labels, ms)
    plain = solve_motion(np.asarray(capture.positions), capture.labels, calibration, rate=capture.rate, trial_rounds=0)
    refined = solve_motion(
        np.asarray(capture.positions), capture.labels, calibration, rate=capture.rate, refine_sweeps=2,
        trial_rounds=0,
    )
    rms = [float(np.sqrt(np.nanmean(r.marker_rms**2))) for r in (plain, refined)]
    assert rms[1] < rms[0] - 0.001  # measured 13.3 -> 11.5 mm
    assert np.nanmax(refined.bone_length_deviation) < 1e-9
    np.testing.assert_allclose(refined.hip_displacement, plain.hip_displacement, atol=1e-9)
    world, _ = forward_kinematics(
        refined.skeleton.parents, refined.root_translation, refined.local_rotations, refined.local_translations
    )
    np.testing.assert_allclose(world, refined.world_positions, atol=1e-12)


def test_empty_and_markerless_trials_give_well_formed_results(dense_clean):
    calibration, dynamic, _ = dense_clean
    empty = solve_motion(dynamic.markers_measured[:0], dynamic.labels, calibration, rate=120.0)
    assert empty.n_frames == 0 and empty.euler_deg.shape == (0, calibration.skeleton.n_joints, 3)
    blank = solve_motion(np.full_like(dynamic.markers_measured[:5], np.nan), dynamic.labels, calibration, rate=120.0)
    assert (blank.joint_origin == ORIGIN_MISSING).all()
    assert np.isnan(blank.world_positions).all() and np.isnan(blank.marker_rms).all()


def test_a_rigidly_moved_lab_moves_the_solution_and_leaves_the_joint_angles():
    ms = load_markerset("dense72")
    options = SessionOptions(occlusion=False, trial_seconds=2.0, static_seconds=1.0)
    static = generate_trial(ms, seed=3, index=0, options=options)
    dynamic = generate_trial(ms, seed=3, index=2, options=options)
    turn = Rotation.from_euler("zyx", [117.0, 11.0, -7.0], degrees=True).as_matrix()
    shift = np.array([2.0, -1.0, 0.3])

    def moved(p: np.ndarray) -> np.ndarray:
        return p @ turn.T + shift

    results = []
    for transform in (lambda p: p, moved):
        cal = calibrate_skeleton(transform(static.markers_measured), static.labels, ms)
        results.append(solve_motion(transform(dynamic.markers_measured), dynamic.labels, cal, rate=120.0))
    base, other = results
    np.testing.assert_allclose(other.world_positions, moved(base.world_positions), atol=1e-9)
    np.testing.assert_allclose(other.skeleton.offsets, base.skeleton.offsets, atol=1e-9)
    np.testing.assert_allclose(other.local_rotations[:, 1:], base.local_rotations[:, 1:], atol=1e-9)
    np.testing.assert_allclose(other.euler_deg[:, 1:], base.euler_deg[:, 1:], atol=1e-6)
    np.testing.assert_allclose(other.hip_displacement, base.hip_displacement, atol=1e-9)
    np.testing.assert_allclose(other.marker_rms, base.marker_rms, atol=1e-9)
    assert np.isfinite(base.shoulder_displacement).all()


def test_lowpass_keeps_gaps_and_fills_and_removes_noise():
    from tasks.ik import MIN_LOWPASS_RUN, lowpass_measured

    rng = np.random.default_rng(0)
    n = 600
    t = np.arange(n) / 120.0
    path = np.stack([np.sin(2 * np.pi * 0.5 * t), np.cos(2 * np.pi * 1.0 * t), 0.1 * t], axis=1)
    noisy = path + rng.normal(scale=0.001, size=path.shape)
    markers = np.stack([noisy, noisy, noisy], axis=1)
    codes = np.zeros((n, 3), dtype=np.uint8)
    markers[200:250, 1] = np.nan
    codes[200:250, 1] = ORIGIN_MISSING
    codes[300:320, 2] = 3
    markers[300:320, 2] = 5.0  # a filler's guess far off: it must not leak
    short = slice(320, 320 + MIN_LOWPASS_RUN - 2)
    codes[short.stop:short.stop + 10, 2] = 3
    out = lowpass_measured(markers, codes, 120.0, 12.0)
    assert np.isnan(out[200:250, 1]).all()
    np.testing.assert_array_equal(out[300:320, 2], markers[300:320, 2])
    # A stretch of measured samples too short to filter stays as given.
    np.testing.assert_array_equal(out[short, 2], markers[short, 2])
    inner = np.r_[20:180, 260:290, 500:580]
    for m in range(3):
        before = np.sqrt(np.mean((markers[inner, m] - path[inner]) ** 2))
        after = np.sqrt(np.mean((out[inner, m] - path[inner]) ** 2))
        assert after < 0.6 * before
    np.testing.assert_array_equal(lowpass_measured(markers, codes, 120.0, None), markers)


def test_zero_phase_filter_with_its_state_given_is_scipy_filtfilt_bit_for_bit():
    from scipy.signal import butter, filtfilt, lfilter_zi

    from tasks.ik import filtfilt_odd

    rng = np.random.default_rng(31)
    for case in range(60):
        b, a = butter(2, rng.uniform(0.02, 0.9))
        n = int(rng.integers(2, 400))
        x = rng.normal(size=(n,) if case % 3 == 0 else (n, int(rng.integers(1, 4)), 3)) * 10 ** rng.uniform(-3, 3)
        padlen = int(rng.integers(1, min(9, n - 1) + 1)) if n > 2 else 1
        expected = filtfilt(b, a, x, axis=0, padlen=padlen)
        got = filtfilt_odd(b, a, lfilter_zi(b, a), x, padlen)
        assert got.shape == x.shape and got.tobytes() == expected.tobytes(), (case, n, padlen)
