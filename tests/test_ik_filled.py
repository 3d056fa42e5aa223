"""The whole-body solve trusts measured samples over gap-filled ones."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.conventions import ORIGIN_COMBINED, ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import load_markerset
from synthetic.session import SessionOptions, generate_trial
from tasks.ik import solve_motion
from tasks.skeleton import calibrate_skeleton

OPTIONS = SessionOptions(occlusion=False, trial_seconds=4.0, static_seconds=1.0)
# Seed 1, trial 3 is a developpe devant: the left femoral head moves about 5 mm in its
# capsule around frame 420, inside the span the fills below cover.
SEED, TRIAL = 1, 3
SPAN = slice(250, 600)


@pytest.fixture(scope="module")
def generated():
    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=SEED, index=0, options=OPTIONS)
    dynamic = generate_trial(ms, seed=SEED, index=TRIAL, options=OPTIONS)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    return ms, dynamic, calibration


def badly_filled(ms, dynamic, labels: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trial with ``labels`` over ``SPAN`` once as a gap (NaN, missing) and once as
    a wrong fill coded combined: 8 to 12 cm off, on a direction that turns slowly."""
    gapped = dynamic.markers_measured.copy()
    filled = dynamic.markers_measured.copy()
    origin = np.full(filled.shape[:2], ORIGIN_MEASURED, dtype=np.uint8)
    n = SPAN.stop - SPAN.start
    phase = np.linspace(0.0, np.pi, n)
    for k, label in enumerate(labels):
        m = ms.labels.index(label)
        direction = np.stack([np.cos(phase + k), np.sin(phase + k), 0.5 * np.ones(n)], axis=1)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        size = 0.08 + 0.04 * np.sin(phase)[:, None]
        filled[SPAN, m] += size * direction
        gapped[SPAN, m] = np.nan
        origin[SPAN, m] = ORIGIN_COMBINED
    gapped_origin = np.where(np.isnan(gapped).any(axis=2), ORIGIN_MISSING, ORIGIN_MEASURED).astype(np.uint8)
    return filled, origin, gapped, gapped_origin


def solve_both(generated, labels: list[str]):
    ms, dynamic, calibration = generated
    filled, origin, gapped, gapped_origin = badly_filled(ms, dynamic, labels)
    with_fill = solve_motion(filled, dynamic.labels, calibration, rate=dynamic.rate, origin=origin)
    without = solve_motion(gapped, dynamic.labels, calibration, rate=dynamic.rate, origin=gapped_origin)
    return dynamic, with_fill, without


def test_filled_markers_on_a_thigh_its_measured_markers_pose_change_nothing(generated):
    # LKNE, LKNM and LTHI stay measured: a well-spread triangle that poses the thigh.
    dynamic, with_fill, without = solve_both(generated, ["LKNF", "LTRO"])
    shift = np.linalg.norm(with_fill.world_positions - without.world_positions, axis=2)
    assert np.isfinite(shift).all()
    assert shift.max() < 0.0005
    hip_shift = np.abs(with_fill.hip_displacement - without.hip_displacement)
    assert hip_shift.max() < 0.0002
    # The knee's formula read the cluster's prediction of LKNF, not the fill, and says so.
    np.testing.assert_array_equal(with_fill.joint_origin, without.joint_origin)
    knee = with_fill.skeleton.index("knee_l")
    assert (with_fill.joint_origin[SPAN, knee] != ORIGIN_MEASURED).all()
    assert with_fill.parameters["markers_predicted"] == without.parameters["markers_predicted"]
    truth = np.linalg.norm(dynamic.pose.hip_displacements[:, 0], axis=1)
    assert truth[SPAN].max() > 0.004
    assert np.abs(with_fill.hip_displacement[:, 0] - truth).max() < 0.008


def test_a_thigh_only_filled_samples_could_pose_leaves_the_head_to_the_measurements(generated):
    # Only LKNE and LTHI stay measured: nothing measures the femoral head, so the hip
    # is solved as without the fills, and the joints that read them keep their code.
    _, with_fill, without = solve_both(generated, ["LKNM", "LKNF", "LTRO"])
    hip_shift = np.abs(with_fill.hip_displacement - without.hip_displacement)
    assert np.nanmax(hip_shift) < 0.0005
    sk = with_fill.skeleton
    for name in ("hip_l", "knee_l", "ankle_l"):
        j = sk.index(name)
        shift = np.linalg.norm(with_fill.world_positions[:, j] - without.world_positions[:, j], axis=1)
        assert np.nanmax(shift) < 0.002, name
        assert (with_fill.joint_origin[SPAN, j] == ORIGIN_COMBINED).all(), name
    assert np.isfinite(with_fill.world_positions).all()
