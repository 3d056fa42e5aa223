"""Rotation maths: Euler extraction (atan2 and the paper's formula), conversions, fits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.motion import forward_kinematics
from tasks.kinematics import (
    SINGULAR_MARGIN_DEG,
    aim_segment,
    compose_rotations,
    euler_angles,
    euler_atan2,
    euler_paper,
    euler_to_matrix,
    finite_rows,
    fit_rotation,
    matrices_to_quaternions,
    nan_rows,
    nearest_rotation,
    quaternions_to_matrices,
    relative_rotations,
    rigid_fit,
    rows_times,
    swing_rotation,
    unwrap_euler,
    weighted_cross_covariance,
)

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def random_angles(rng: np.random.Generator, n: int, middle_limit: float = 80.0) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi, size=(n, 3))
    a[:, 1] = np.radians(rng.uniform(-middle_limit, middle_limit, size=n))
    return a


@pytest.mark.parametrize("order", ORDERS)
def test_euler_to_matrix_matches_scipy_intrinsic(order):
    a = random_angles(np.random.default_rng(1), 200)
    np.testing.assert_allclose(euler_to_matrix(a, order), Rotation.from_euler(order, a).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_atan2_extraction_round_trips_away_from_lock(order):
    a = random_angles(np.random.default_rng(2), 500)
    got, singular = euler_atan2(euler_to_matrix(a, order), order)
    assert not singular.any()
    np.testing.assert_allclose(got, a, atol=1e-10)


@pytest.mark.parametrize("order", ORDERS)
def test_atan2_at_gimbal_lock_still_rebuilds_the_matrix(order):
    a = random_angles(np.random.default_rng(3), 100)
    a[:, 1] = np.where(np.arange(100) % 2, np.pi / 2, -np.pi / 2)
    m = euler_to_matrix(a, order)
    got, singular = euler_atan2(m, order)
    assert singular.all()
    np.testing.assert_allclose(euler_to_matrix(got, order), m, atol=1e-12)
    np.testing.assert_allclose(got[:, 2], 0.0)


def test_singular_flag_margin():
    near = np.radians(90.0 - SINGULAR_MARGIN_DEG + 0.5)
    far = np.radians(90.0 - SINGULAR_MARGIN_DEG - 0.5)
    m = euler_to_matrix(np.array([[0.3, near, 0.2], [0.3, far, 0.2]]), "YXZ")
    _, singular = euler_atan2(m, "YXZ")
    assert singular.tolist() == [True, False]


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-179.0, 179.0),
    y=st.floats(-84.0, 84.0),
    z=st.floats(-88.0, 88.0),
    order=st.sampled_from(ORDERS),
)
def test_paper_formula_equals_atan2_away_from_singularities(x, y, z, order):
    m = euler_to_matrix(np.radians([[x, y, z]]), order)
    paper = euler_paper(m, order)
    robust, _ = euler_atan2(m, order)
    # The paper counts clockwise as positive: its angles are the negatives.
    diff = (-paper - robust + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(diff, 0.0, atol=1e-9)


def test_paper_formula_known_values():
    # A right-handed 30 degree turn about z is -30 degrees clockwise-positive.
    np.testing.assert_allclose(np.degrees(euler_paper(euler_to_matrix(np.radians([[0, 0, 30]]), "XYZ"))),
                               [[0, 0, -30]], atol=1e-12)
    # X beyond 90 degrees needs the zz < 0 branch: X = 180 - asin(...).
    got = np.degrees(euler_paper(euler_to_matrix(np.radians([[150.0, 0, 0]]), "XYZ")))
    np.testing.assert_allclose(got, [[-150.0, 0, 0]], atol=1e-10)
    got = np.degrees(euler_paper(euler_to_matrix(np.radians([[0, 40.0, 0]]), "XYZ")))
    np.testing.assert_allclose(got, [[0, -40.0, 0]], atol=1e-10)


def test_unwrap_keeps_angles_continuous_over_frames():
    t = np.linspace(0, 4 * np.pi, 400)
    a = np.stack([t, 0.1 * np.sin(t), -t], axis=1)
    m = euler_to_matrix(a, "ZXY")
    got, _ = euler_atan2(m, "ZXY")
    unwrapped = unwrap_euler(got[:, None, :])[:, 0]
    np.testing.assert_allclose(unwrapped, a, atol=1e-9)
    assert np.abs(np.diff(unwrapped, axis=0)).max() < 0.1


def test_unwrap_skips_nan_frames():
    a = np.array([[3.1, 0, 0], [np.nan] * 3, [-3.1, 0, 0]])[:, None, :]
    out = unwrap_euler(a)[:, 0]
    assert np.isnan(out[1]).all()
    assert out[2, 0] == pytest.approx(-3.1 + 2 * np.pi)


def test_quaternion_round_trip_and_scipy_up_to_sign():
    r = Rotation.random(300, random_state=5)
    q = matrices_to_quaternions(r.as_matrix())
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quaternions_to_matrices(q), r.as_matrix(), atol=1e-12)
    ref = r.as_quat()
    sign = np.sign(np.sum(ref * q, axis=1))
    np.testing.assert_allclose(q, ref * sign[:, None], atol=1e-12)
    nan_in = np.full((2, 3, 3), np.nan)
    assert np.isnan(matrices_to_quaternions(nan_in)).all()


def test_rigid_fit_recovers_a_pose_with_missing_points():
    rng = np.random.default_rng(6)
    local = rng.normal(size=(6, 3)) * 0.1
    rot = Rotation.random(50, random_state=7).as_matrix()
    t = rng.normal(size=(50, 3))
    world = np.einsum("fij,mj->fmi", rot, local) + t[:, None, :]
    weights = np.ones((50, 6))
    world[::3, 0] = np.nan
    weights[::3, 0] = 0.0
    weights[1::5, :4] = 0.0  # only two points left: no pose
    r_fit, t_fit = rigid_fit(local, world, weights)
    ok = np.isfinite(t_fit).all(axis=1)
    assert not ok[1::5].any()
    np.testing.assert_allclose(r_fit[ok], rot[ok], atol=1e-10)
    np.testing.assert_allclose(t_fit[ok], t[ok], atol=1e-10)


def test_fit_rotation_recovers_a_rotation_and_refuses_a_line():
    rng = np.random.default_rng(8)
    rot = Rotation.random(20, random_state=9).as_matrix()
    local = rng.normal(size=(20, 4, 3))
    world = np.einsum("fij,fkj->fki", rot, local)
    np.testing.assert_allclose(fit_rotation(local, world, np.ones((20, 4))), rot, atol=1e-10)
    line = np.repeat(np.array([[[0.0, 0.0, 1.0]]]), 20, axis=0)
    assert np.isnan(fit_rotation(line, np.einsum("fij,fkj->fki", rot, line), np.ones((20, 1)))).all()


def test_swing_is_the_smallest_rotation_onto_the_direction():
    rng = np.random.default_rng(10)
    a = rng.normal(size=(100, 3))
    b = rng.normal(size=(100, 3))
    b[0] = -a[0]  # opposite directions
    b[1] = 2 * a[1]  # same direction
    m = swing_rotation(a, b)
    got = np.einsum("fij,fj->fi", m, a)
    np.testing.assert_allclose(got / np.linalg.norm(got, axis=1, keepdims=True),
                               b / np.linalg.norm(b, axis=1, keepdims=True), atol=1e-10)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", m, m), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    angle = np.arccos(np.clip((np.trace(m, axis1=1, axis2=2) - 1) / 2, -1, 1))
    between = np.arccos(np.clip(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1), -1, 1))
    np.testing.assert_allclose(angle, between, atol=1e-7)
    np.testing.assert_allclose(m[1], np.eye(3), atol=1e-12)


def test_aim_keeps_the_twist_about_the_bone():
    rot = Rotation.random(30, random_state=11).as_matrix()
    child = np.array([0.0, 0.0, -0.4])
    direction = np.einsum("fij,j->fi", Rotation.random(30, random_state=12).as_matrix(), child)
    aimed = aim_segment(rot, child, direction)
    np.testing.assert_allclose(aimed @ child, direction, atol=1e-12)
    # Aiming where the bone already points changes nothing.
    np.testing.assert_allclose(aim_segment(rot, child, rot @ child), rot, atol=1e-12)


def test_relative_rotations_invert_the_reference_forward_kinematics():
    rng = np.random.default_rng(13)
    parents = np.array([-1, 0, 1, 1, 0])
    local = Rotation.random(40 * 5, random_state=14).as_quat().reshape(40, 5, 4)
    offsets = rng.normal(size=(40, 5, 3))
    root = rng.normal(size=(40, 3))
    _, world_r = forward_kinematics(parents, root, local, offsets)
    back = relative_rotations(world_r, parents)
    np.testing.assert_allclose(back, quaternions_to_matrices(local), atol=1e-12)


def test_euler_angles_per_joint_report_paper_gap():
    a = random_angles(np.random.default_rng(15), 60, middle_limit=60)
    a[:, 2] = np.clip(a[:, 2], -1.2, 1.2)
    local = np.stack([euler_to_matrix(a, "ZXY"), euler_to_matrix(a, "YXZ")], axis=1)
    deg, singular, gap = euler_angles(local, ("ZXY", "YXZ"))
    assert deg.shape == (60, 2, 3) and singular.shape == (60, 2)
    assert (gap < 1e-8).all()
    np.testing.assert_allclose(euler_to_matrix(np.radians(deg[:, 1]), "YXZ"), local[:, 1], atol=1e-10)


def kabsch_by_svd(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    d = np.ones((len(m), 3))
    d[:, 2] = np.sign(np.linalg.det(u @ vt))
    return u @ (d[:, :, None] * vt)


def test_nearest_rotation_equals_kabsch_including_reflections_and_planes():
    rng = np.random.default_rng(16)
    m = rng.normal(size=(2000, 3, 3))
    got = nearest_rotation(m)
    np.testing.assert_allclose(got, kabsch_by_svd(m), atol=1e-9)
    # Rank two: vectors in a plane (three markers about their centroid).
    a = rng.normal(size=(500, 2, 3))
    b = rng.normal(size=(500, 2, 3))
    planar = np.einsum("fki,fkj->fij", b, a)
    np.testing.assert_allclose(nearest_rotation(planar), kabsch_by_svd(planar), atol=1e-9)
    dets = np.linalg.det(got)
    np.testing.assert_allclose(dets, 1.0, atol=1e-12)
    line = np.einsum("fi,fj->fij", rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
    assert np.isnan(nearest_rotation(line)).all()
    assert np.isnan(nearest_rotation(np.zeros((2, 3, 3)))).all()


def test_rigid_fit_with_exactly_three_points():
    rng = np.random.default_rng(17)
    local = rng.normal(size=(3, 3)) * 0.1
    rot = Rotation.random(100, random_state=18).as_matrix()
    t = rng.normal(size=(100, 3))
    world = np.einsum("fij,mj->fmi", rot, local) + t[:, None, :]
    r_fit, t_fit = rigid_fit(local, world, np.ones((100, 3)))
    np.testing.assert_allclose(r_fit, rot, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-10)


def test_written_out_products_match_numpy():
    rng = np.random.default_rng(19)
    v = rng.normal(size=(40, 7, 3))
    m = rng.normal(size=(40, 3, 3))
    np.testing.assert_allclose(rows_times(v, m), v @ m, atol=1e-12)
    a = rng.normal(size=(40, 7, 3))
    w = rng.uniform(size=(40, 7))
    np.testing.assert_allclose(
        weighted_cross_covariance(v, a, w), np.einsum("fk,fki,fkj->fij", w, v, a), atol=1e-12
    )


@pytest.mark.parametrize("order", ORDERS)
def test_the_other_angle_triplet_is_the_same_rotation(order):
    a = random_angles(np.random.default_rng(20), 50)
    other = np.stack([a[:, 0] + np.pi, np.pi - a[:, 1], a[:, 2] + np.pi], axis=1)
    np.testing.assert_allclose(euler_to_matrix(other, order), euler_to_matrix(a, order), atol=1e-12)


def test_abduction_past_ninety_degrees_stays_continuous():
    # A hip in YXZ order abducted (X, the middle axis) from 0 to 150 degrees with a
    # little flexion and turnout: extraction alone flips e1 and e3 by half a turn.
    t = np.linspace(0.0, 1.0, 240)
    truth = np.stack([np.radians(10 * t), np.radians(150 * t), np.radians(30 + 5 * t)], axis=1)
    m = euler_to_matrix(truth, "YXZ")
    raw, _ = euler_atan2(m, "YXZ")
    assert np.abs(np.diff(raw, axis=0)).max() > 3.0
    continuous = unwrap_euler(raw[:, None, :])[:, 0]
    assert np.abs(np.diff(continuous, axis=0)).max() < np.radians(5.0)
    np.testing.assert_allclose(euler_to_matrix(continuous, "YXZ"), m, atol=1e-9)
    locked = np.abs(np.abs(truth[:, 1]) - np.pi / 2) < np.radians(2.0)
    np.testing.assert_allclose(continuous[~locked], truth[~locked], atol=1e-6)


def test_compose_rotations_inverts_relative_rotations():
    rng = np.random.default_rng(3)
    parents = np.array([-1, 0, 1, 1, 0])
    world = Rotation.random(4 * 5, random_state=rng).as_matrix().reshape(4, 5, 3, 3)
    np.testing.assert_allclose(compose_rotations(relative_rotations(world, parents), parents), world, atol=1e-12)


def test_fit_rotation_shared_vectors_equal_the_per_frame_path():
    rng = np.random.default_rng(21)
    rot = Rotation.random(50, random_state=22).as_matrix()
    local = rng.normal(size=(6, 3))
    world = np.einsum("fij,kj->fki", rot, local) + 0.01 * rng.normal(size=(50, 6, 3))
    weights = rng.uniform(0.1, 2.0, size=(50, 6))
    world[3, 2] = np.nan
    weights[7, :4] = 0.0
    shared = fit_rotation(local, world, weights)
    per_frame = fit_rotation(np.broadcast_to(local, world.shape).copy(), world, weights)
    np.testing.assert_allclose(shared, per_frame, atol=1e-12)
    np.testing.assert_allclose(weighted_cross_covariance(np.nan_to_num(world), local, weights),
                               weighted_cross_covariance(np.nan_to_num(world), np.broadcast_to(local, world.shape),
                                                         weights),
                               atol=1e-12)


@pytest.mark.parametrize("shape,axes",
                         [((7, 5, 3), 1), ((7, 4, 3, 3), 2), ((6, 3, 3), 2), ((4, 0, 3), 1), ((4, 2, 0), 1)])
def test_finite_and_nan_rows_give_numpys_reductions(shape, axes):
    values = np.random.default_rng(4).normal(size=shape)
    flat = values.reshape(-1)
    flat[::5] = np.nan
    flat[1::7] = np.inf
    flat[2::11] = -np.inf
    reduced = tuple(range(len(shape) - axes, len(shape)))
    np.testing.assert_array_equal(finite_rows(values, axes), np.isfinite(values).all(axis=reduced))
    np.testing.assert_array_equal(finite_rows(values[:, ::-1], axes), np.isfinite(values[:, ::-1]).all(axis=reduced))
    np.testing.assert_array_equal(nan_rows(values), np.isnan(values).any(axis=-1))
