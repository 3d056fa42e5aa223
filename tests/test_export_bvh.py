"""BVH export, read back by bvhio (a parser that is not ours)."""

from __future__ import annotations

import re

import bvhio
import numpy as np
import pybvh
import pytest
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_MISSING
from schemas.motion import MotionResult, Skeleton, forward_kinematics
from tasks.export_bvh import (
    LAB_TO_Y_UP,
    BvhChannels,
    bvh_document,
    continuous_euler,
    export_rotation_order,
    unwrap_turns,
    write_bvh,
)
from tests.test_export_fixtures import make_motion

TOLERANCE_M = 1e-4


def bvhio_world_positions(path, joint_names, n_frames, unit_per_metre=100.0) -> np.ndarray:
    """Joint world positions ``(F, J, 3)`` in lab metres, as bvhio poses the file."""
    root = bvhio.readAsHierarchy(str(path))
    joints = {joint.Name: joint for joint, _, _ in root.layout()}
    out = np.empty((n_frames, len(joint_names), 3))
    for f in range(n_frames):
        root.loadPose(f)
        for j, name in enumerate(joint_names):
            out[f, j] = np.array(joints[name].PositionWorld) / unit_per_metre
    return out @ LAB_TO_Y_UP  # export -> lab: the inverse of a rotation is its transpose


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bvhio_world_positions_equal_our_fk_in_every_frame(tmp_path, seed):
    motion = make_motion(seed=seed, n_frames=90, amplitude_deg=80.0)
    path = tmp_path / "motion.bvh"
    write_bvh(motion, path)
    positions = bvhio_world_positions(path, motion.skeleton.joint_names, motion.n_frames)
    error = np.abs(positions - motion.world_positions).max()
    assert error < TOLERANCE_M, f"max deviation {error * 1000:.4f} mm"


@pytest.mark.parametrize("unit,per_metre", [("m", 1.0), ("mm", 1000.0)])
def test_other_units_pose_the_same_in_bvhio(tmp_path, unit, per_metre):
    motion = make_motion(seed=8, n_frames=30)
    path = tmp_path / "motion.bvh"
    assert write_bvh(motion, path, unit=unit)["unit_per_metre"] == per_metre
    positions = bvhio_world_positions(path, motion.skeleton.joint_names, motion.n_frames, per_metre)
    assert np.abs(positions - motion.world_positions).max() < TOLERANCE_M


def test_unsolved_samples_are_held_and_listed(tmp_path):
    motion = make_motion(seed=5, n_frames=60, unsolved=30)
    rotations = np.array(motion.local_rotations)
    rotations[motion.joint_origin == ORIGIN_MISSING] = np.nan
    motion = MotionResult(**{**motion.__dict__, "local_rotations": rotations})
    path = tmp_path / "motion.bvh"
    meta = write_bvh(motion, path)
    positions = bvhio_world_positions(path, motion.skeleton.joint_names, motion.n_frames)
    solved = np.isfinite(motion.world_positions).all(axis=2)
    # A held rotation moves the joint's children, not the joint itself.
    chains_ok = np.ones_like(solved)
    for j in range(1, motion.skeleton.n_joints):
        chains_ok[:, j] = (chains_ok[:, motion.skeleton.parents[j]]
                           & (motion.joint_origin[:, motion.skeleton.parents[j]] != ORIGIN_MISSING))
    check = solved & chains_ok
    assert np.abs(positions[check] - motion.world_positions[check]).max() < TOLERANCE_M
    assert np.isfinite(positions).all()
    for j, name in enumerate(motion.skeleton.joint_names):
        runs = meta["not_measured"].get(name, [])
        codes = np.zeros(motion.n_frames, dtype=np.uint8)
        for start, length, code in runs:
            codes[start : start + length] = code
        np.testing.assert_array_equal(codes, motion.joint_origin[:, j])


def test_file_layout_frame_time_format_and_line_endings():
    motion = make_motion(seed=3, n_frames=25, rate=120.0)
    doc = bvh_document(motion)
    data = doc.encode()
    assert b"\r" not in data and data.endswith(b"\n")
    lines = doc.text.split("\n")
    assert lines[0] == "HIERARCHY" and lines[1] == "ROOT root"
    assert lines[3].strip() == "OFFSET 0.000000 0.000000 0.000000"
    motion_at = lines.index("MOTION")
    assert lines[motion_at + 1] == "Frames: 25"
    assert float(lines[motion_at + 2].split(":")[1]) == pytest.approx(1 / 120.0, abs=1e-8)
    rows = [r for r in lines[motion_at + 3 :] if r]
    assert len(rows) == 25
    n_channels = sum(int(line.split()[1]) for line in lines[:motion_at] if line.strip().startswith("CHANNELS"))
    number = re.compile(r"-?\d+\.\d{6}")
    for row in rows:
        values = row.split(" ")
        assert len(values) == n_channels and all(number.fullmatch(v) for v in values)
    assert doc.text.count("{") == doc.text.count("}")


def test_each_joint_keeps_its_declared_order_and_sockets_get_positions():
    motion = make_motion(seed=4, n_frames=10)
    meta = bvh_document(motion).metadata
    for name, order in zip(motion.skeleton.joint_names, motion.skeleton.rotation_orders, strict=True):
        rot = [c[0] for c in meta["channels"][name] if c.endswith("rotation")]
        assert "".join(rot) == export_rotation_order(order)
    assert sorted(meta["position_channel_joints"]) == ["hip_l", "hip_r", "shoulder_l", "shoulder_r"]
    assert meta["channels"]["root"][:3] == ["Xposition", "Yposition", "Zposition"]
    assert meta["unit"] == "cm" and meta["unit_per_metre"] == 100.0 and "Y up" in meta["axes"]
    assert export_rotation_order("ZXY") == "YXZ" and export_rotation_order("XYZ") == "XZY"


def one_joint_motion(rotation: Rotation, translation: np.ndarray) -> MotionResult:
    n = len(translation)
    sk = Skeleton(("root",), np.array([-1]), ("XYZ",), np.zeros((1, 3)), np.zeros(1))
    q = rotation.as_quat().reshape(n, 1, 4)
    zeros = np.zeros((n, 1, 3))
    return MotionResult(
        skeleton=sk, rate=100.0, first_frame=1, root_translation=translation, local_rotations=q,
        local_translations=zeros, world_positions=translation[:, None, :], euler_deg=zeros,
        euler_singular=np.zeros((n, 1), dtype=bool), joint_origin=np.zeros((n, 1), dtype=np.uint8),
        hip_displacement=np.zeros((n, 2)), shoulder_displacement=np.zeros((n, 2)),
        marker_rms=np.zeros(n), bone_length_deviation=np.zeros(n),
    )


def test_known_values_of_a_single_joint():
    motion = one_joint_motion(Rotation.from_euler("z", [90.0], degrees=True), np.array([[1.0, 2.0, 3.0]]))
    doc = bvh_document(motion)
    row = doc.text.strip().split("\n")[-1].split()
    # lab (1, 2, 3) m -> Y up (1, 3, -2) m -> cm; lab z-rotation is the BVH Y rotation.
    assert row[:3] == ["100.000000", "300.000000", "-200.000000"]
    channels = doc.metadata["channels"]["root"][3:]
    angles = dict(zip(channels, map(float, row[3:]), strict=True))
    assert angles == {"Xrotation": 0.0, "Zrotation": 0.0, "Yrotation": 90.0}
    metres = bvh_document(motion, unit="m").text.strip().split("\n")[-1].split()
    assert metres[:3] == ["1.000000", "3.000000", "-2.000000"]
    with pytest.raises(ValueError):
        bvh_document(motion, unit="inch")


def test_angles_stay_continuous_through_a_full_turn_and_gimbal_lock():
    # Pitch sweeps 0 -> 180 deg (through the XYZ singularity at 90) while yaw turns twice.
    n = 721
    sweep = np.linspace(0.0, 180.0, n)
    rotation = Rotation.from_euler("XYZ", np.stack([0.3 * sweep, sweep, 4 * sweep], axis=1), degrees=True)
    angles = continuous_euler(rotation, "XYZ", n)[:, 0]
    assert np.abs(np.diff(angles, axis=0)).max() < 5.0
    np.testing.assert_allclose(
        (Rotation.from_euler("XYZ", angles, degrees=True) * rotation.inv()).magnitude(), 0.0, atol=1e-6
    )


def test_angles_of_a_seeded_motion_are_continuous(tmp_path):
    motion = make_motion(seed=6, n_frames=240)
    doc = bvh_document(motion)
    lines = doc.text.split("\n")
    rows = np.array([[float(v) for v in r.split()] for r in lines[lines.index("MOTION") + 3 :] if r])
    step = np.abs(np.diff(rows, axis=0)).max()
    assert step < 20.0  # degrees or centimetres per frame at 120 Hz; a wrap would be ~360


def test_a_motion_without_frames_is_a_hierarchy_with_an_empty_motion_section():
    doc = bvh_document(make_motion(seed=1, n_frames=0))
    lines = doc.text.split("\n")
    assert lines[lines.index("MOTION") + 1] == "Frames: 0"
    assert lines[-1] == "" and lines[-2].startswith("Frame Time:")


def test_rest_sockets_for_root_only_readers_pose_as_stated_in_pybvh(tmp_path):
    # pybvh takes position channels on the root only; socket_translation="rest" serves it.
    motion = make_motion(seed=12, n_frames=60)
    path = tmp_path / "motion.bvh"
    meta = write_bvh(motion, path, socket_translation="rest")
    assert meta["position_channel_joints"] == [] and len(meta["socket_joints"]) == 4
    bvh = pybvh.read_bvh_file(str(path), world_up="+y")
    nodes = [node.name for node in bvh.nodes]
    posed = pybvh.frames_to_node_positions(bvh) / 100.0 @ LAB_TO_Y_UP
    positions = posed[:, [nodes.index(name) for name in motion.skeleton.joint_names]]
    rest = np.broadcast_to(motion.skeleton.offsets, motion.local_translations.shape)
    expected, _ = forward_kinematics(motion.skeleton.parents, motion.root_translation, motion.local_rotations, rest)
    assert np.abs(positions - expected).max() < TOLERANCE_M
    error = np.linalg.norm(positions - motion.world_positions, axis=2).max()
    assert meta["rest_approximation_max_error_m"] == pytest.approx(error, abs=TOLERANCE_M)
    assert 0.001 < error < 0.05  # the sockets move by up to about a centimetre


def test_socket_translation_must_be_known():
    with pytest.raises(ValueError):
        bvh_document(make_motion(seed=1, n_frames=3), socket_translation="ignore")


def test_unwrapping_turns_is_numpy_s_unwrap_bit_for_bit():
    rng = np.random.default_rng(10)
    walks = np.cumsum(rng.normal(0.0, 90.0, (300, 4, 3)), axis=0)
    half_turns = np.round(rng.uniform(-4, 4, (300, 4, 3))) * 180.0
    for angles in (walks, half_turns, rng.uniform(-720.0, 720.0, (50, 2, 3))):
        assert unwrap_turns(angles).tobytes() == np.unwrap(angles, period=360.0, axis=0).tobytes()


def test_both_variants_from_shared_channels_are_the_documents_made_alone():
    motion = make_motion(seed=3, n_frames=80, unsolved=10)
    shared = BvhChannels(motion)
    for choice in ("channels", "rest"):
        alone = bvh_document(motion, socket_translation=choice)
        made = shared.document(choice)
        assert made.text == alone.text and made.metadata == alone.metadata
