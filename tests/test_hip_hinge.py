"""The femoral head through a hinged knee and a head calibrated on the trial's quiet
frames: the hinge's geometry, and the hip displacement against the generator's truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import tasks.ik as ik
from synthetic.body import JOINT_NAMES
from tasks.kinematics import axis_angle_matrix, hinge_axis, hinged_pair_fit
from tests.generated import calibrated_pair

# The benchmark's trials (bench/bench_kinematics.py): 12 s, a 2 s static trial.
BENCH = {"trial_seconds": 12.0, "static_seconds": 2.0}


def _hinge_motion(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    reference = Rotation.random(random_state=seed).as_matrix()
    angle = np.linspace(0.0, 2.0, n)
    return axis, reference, angle


def test_hinge_axis_recovers_the_axis_and_sees_a_twist():
    axis, reference, angle = _hinge_motion(200)
    relative = axis_angle_matrix(np.broadcast_to(axis, (200, 3)), angle) @ reference
    found, ref, found_angle, off = hinge_axis(relative)
    assert abs(abs(found @ axis) - 1.0) < 1e-9
    assert off < 1e-9
    sign = np.sign(found @ axis)
    np.testing.assert_allclose(
        axis_angle_matrix(np.broadcast_to(found, (200, 3)), found_angle) @ ref, relative, atol=1e-9
    )
    assert np.ptp(sign * found_angle) == pytest.approx(2.0, abs=1e-9)
    # A knee that also twists by +-10 degrees about another axis is no hinge.
    other = np.cross(axis, [1.0, 0.0, 0.0])
    other /= np.linalg.norm(other)
    twist = axis_angle_matrix(np.broadcast_to(other, (200, 3)), np.radians(10.0) * np.sin(np.linspace(0, 20, 200)))
    _, _, _, off = hinge_axis(twist @ relative)
    assert np.degrees(off) > ik.HINGE_MAX_OFF_AXIS_DEG


def test_hinged_pair_fit_recovers_an_exact_pose():
    n = 50
    axis, reference, angle = _hinge_motion(n, seed=3)
    rng = np.random.default_rng(4)
    upper_local = rng.normal(scale=0.1, size=(5, 3))
    lower_local = rng.normal(scale=0.1, size=(4, 3))
    offset = np.array([0.0, 0.0, -0.4])
    rot = Rotation.random(n, random_state=5).as_matrix()
    t = rng.normal(size=(n, 3))
    hinge = axis_angle_matrix(np.broadcast_to(axis, (n, 3)), angle) @ reference
    upper = t[:, None] + np.einsum("fij,mj->fmi", rot, upper_local)
    lower = t[:, None] + np.einsum("fij,fmj->fmi", rot, offset + np.einsum("fij,mj->fmi", hinge, lower_local))
    # Start a few degrees and millimetres off, as the clusters' own fits would.
    start = rot @ Rotation.from_rotvec(rng.normal(scale=0.03, size=(n, 3))).as_matrix()
    got_r, got_t, got_angle = hinged_pair_fit(
        start, t + rng.normal(scale=0.003, size=(n, 3)), angle + 0.02, upper_local, upper, np.ones((n, 5)),
        lower_local, lower, np.ones((n, 4)), offset, axis, reference, iterations=6,
    )
    np.testing.assert_allclose(got_r, rot, atol=1e-9)
    np.testing.assert_allclose(got_t, t, atol=1e-9)
    np.testing.assert_allclose(got_angle, angle, atol=1e-9)


def _hip_p95(seed: int, lowpass_hz: float | None = ik.MARKER_LOWPASS_HZ, **constants: float) -> tuple[float, dict]:
    _, _, dynamic, calibration = calibrated_pair("dense72", seed=seed, trial=3, **BENCH)
    saved = {k: getattr(ik, k) for k in constants}
    try:
        for k, v in constants.items():
            setattr(ik, k, v)
        result = ik.solve_motion(
            dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, lowpass_hz=lowpass_hz
        )
    finally:
        for k, v in saved.items():
            setattr(ik, k, v)
    err = np.linalg.norm(result.parameters["hip_displacement_vectors"] - dynamic.pose.hip_displacements, axis=2)
    return float(np.percentile(err, 95)), result.parameters


@pytest.mark.parametrize("seed", [1, 3])
def test_hip_displacement_p95_within_the_target(seed):
    p95, parameters = _hip_p95(seed)
    # The free thigh cluster with the static trial's head on the samples as given
    # (ik 1.2.0) gave 2.10 and 2.23 mm on these trials.
    assert p95 < 0.0017
    assert parameters["marker_lowpass_hz"] == ik.MARKER_LOWPASS_HZ
    assert all(k["applied"] for k in parameters["knee_hinges"].values())
    assert all(h["quiet_frames"] > 0 for h in parameters["hip_head_calibration"].values())
    old = {"lowpass_hz": None, "HINGE_MAX_OFF_AXIS_DEG": -1.0, "QUIET_ELEVATION_DEG": 0.0}
    free, _ = _hip_p95(seed, **old)
    assert free > 0.0020
    # Each of the three parts helps on its own.
    for part in old:
        alone = {k: v for k, v in old.items() if k != part}
        assert _hip_p95(seed, **alone)[0] < free


def test_a_twisting_knee_keeps_its_free_clusters():
    _, _, dynamic, calibration = calibrated_pair("dense72", seed=1, trial=3)
    markers = dynamic.markers_measured.copy()
    knee = dynamic.pose.joint_positions[:, JOINT_NAMES.index("knee_l")]
    ankle = dynamic.pose.joint_positions[:, JOINT_NAMES.index("ankle_l")]
    long_axis = (knee - ankle) / np.linalg.norm(knee - ankle, axis=1, keepdims=True)
    # The shank turns about its own long axis by up to 15 degrees, as a knee does.
    twist = axis_angle_matrix(long_axis, np.radians(15.0) * np.sin(np.linspace(0.0, 12.0, len(knee))))
    for label in ("LANK", "LANM", "LANF", "LSHN"):
        m = dynamic.labels.index(label)
        markers[:, m] = knee + np.einsum("fij,fj->fi", twist, markers[:, m] - knee)
    result = ik.solve_motion(markers, dynamic.labels, calibration, rate=dynamic.rate)
    hinges = result.parameters["knee_hinges"]
    assert not hinges["knee_l"]["applied"]
    assert hinges["knee_l"]["off_axis_deg"] > ik.HINGE_MAX_OFF_AXIS_DEG
    assert hinges["knee_r"]["applied"]
