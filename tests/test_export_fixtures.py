"""Motion results and marker samples built for the export tests, and checks on them.

The joint tree is a ballet performer's (pelvis root, a four-segment spine, neck, head,
clavicles, arms, legs, feet) in a Z-up lab frame; every joint has its own rotation
order, so all six Tait-Bryan sequences occur. Local rotations are smooth seeded random
motions, the root turns more than a full circle (angle unwrapping must cope), and the
hips and shoulders move in their sockets: their local translation varies per frame.
World positions come from the reference ``forward_kinematics``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_LINEAR, ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_RIGID3
from schemas.motion import MotionResult, Skeleton, forward_kinematics
from schemas.tables import MarkerSamples

# name, parent, rotation order, rest offset in the parent's frame (metres, Z up)
JOINT_TREE: tuple[tuple[str, str | None, str, tuple[float, float, float]], ...] = (
    ("root", None, "ZXY", (0.0, 0.0, 0.0)),
    ("lumbosacral", "root", "YXZ", (-0.03, 0.0, 0.04)),
    ("thoracolumbar", "lumbosacral", "XYZ", (-0.01, 0.0, 0.10)),
    ("midthoracic", "thoracolumbar", "YZX", (0.0, 0.0, 0.10)),
    ("upperthoracic", "midthoracic", "ZYX", (0.005, 0.0, 0.09)),
    ("cervicothoracic", "upperthoracic", "XZY", (0.005, 0.0, 0.09)),
    ("craniovertebral", "cervicothoracic", "YXZ", (0.03, 0.0, 0.12)),
    ("sternoclavicular_l", "upperthoracic", "YXZ", (0.085, 0.02, 0.06)),
    ("shoulder_l", "sternoclavicular_l", "XYZ", (-0.05, 0.155, -0.03)),
    ("elbow_l", "shoulder_l", "YXZ", (0.0, 0.01, -0.30)),
    ("wrist_l", "elbow_l", "ZXY", (0.0, 0.0, -0.25)),
    ("sternoclavicular_r", "upperthoracic", "YXZ", (0.085, -0.02, 0.06)),
    ("shoulder_r", "sternoclavicular_r", "XYZ", (-0.05, -0.155, -0.03)),
    ("elbow_r", "shoulder_r", "YXZ", (0.0, -0.01, -0.30)),
    ("wrist_r", "elbow_r", "ZXY", (0.0, 0.0, -0.25)),
    ("hip_l", "root", "YXZ", (0.01, 0.085, -0.08)),
    ("knee_l", "hip_l", "YZX", (0.0, 0.0, -0.405)),
    ("ankle_l", "knee_l", "YXZ", (0.0, 0.0, -0.40)),
    ("toe_l", "ankle_l", "ZYX", (0.15, 0.005, -0.05)),
    ("hip_r", "root", "YXZ", (0.01, -0.085, -0.08)),
    ("knee_r", "hip_r", "YZX", (0.0, 0.0, -0.405)),
    ("ankle_r", "knee_r", "YXZ", (0.0, 0.0, -0.40)),
    ("toe_r", "ankle_r", "ZYX", (0.15, -0.005, -0.05)),
)
SOCKET_JOINTS = ("hip_l", "hip_r", "shoulder_l", "shoulder_r")


def make_skeleton() -> Skeleton:
    names = tuple(j[0] for j in JOINT_TREE)
    parents = np.array([-1 if j[1] is None else names.index(j[1]) for j in JOINT_TREE])
    offsets = np.array([j[3] for j in JOINT_TREE], dtype=np.float64)
    return Skeleton(
        joint_names=names,
        parents=parents,
        rotation_orders=tuple(j[2] for j in JOINT_TREE),
        offsets=offsets,
        segment_lengths=np.linalg.norm(offsets, axis=1),
        markerset="dense72",
    )


def make_motion(
    seed: int = 0,
    n_frames: int = 240,
    rate: float = 120.0,
    amplitude_deg: float = 70.0,
    unsolved: int = 0,
) -> MotionResult:
    """A smooth seeded random motion on :func:`make_skeleton`'s tree.

    ``unsolved`` joint samples (never the root) are marked ``ORIGIN_MISSING`` with NaN
    positions; a few others are marked filled.
    """
    rng = np.random.default_rng(seed)
    skeleton = make_skeleton()
    n_joints = skeleton.n_joints
    t = np.arange(n_frames)[:, None, None] / rate
    freq = rng.uniform(0.2, 1.5, size=(1, n_joints, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, n_joints, 3))
    amp = rng.uniform(0.2, 1.0, size=(1, n_joints, 3)) * amplitude_deg
    angles = amp * np.sin(2 * np.pi * freq * t + phase)
    # The root turns about the vertical, more than once over the trial (a pirouette).
    angles[:, 0, 2] = 400.0 * t[:, 0, 0] * rate / max(n_frames, 1) + 10.0
    rotations = np.empty((n_frames, n_joints, 4))
    for j, order in enumerate(skeleton.rotation_orders):
        column = ["XYZ".index(c) for c in order]
        rotations[:, j] = Rotation.from_euler(order, angles[:, j, column], degrees=True).as_quat()
    root = np.stack(
        [
            0.8 * np.sin(2 * np.pi * 0.1 * t[:, 0, 0]),
            0.5 * np.cos(2 * np.pi * 0.13 * t[:, 0, 0]) + 1.0,
            0.96 + 0.05 * np.sin(2 * np.pi * 0.7 * t[:, 0, 0]),
        ],
        axis=1,
    )
    local_t = np.broadcast_to(skeleton.offsets, (n_frames, n_joints, 3)).copy()
    local_t[:, 0] = 0.0
    socket_shift = np.zeros((n_frames, n_joints, 3))
    for name in SOCKET_JOINTS:
        j = skeleton.index(name)
        socket_shift[:, j] = 0.008 * np.sin(2 * np.pi * rng.uniform(0.3, 1.0, 3) * t[:, 0] + rng.uniform(0, 6, 3))
    local_t += socket_shift
    world, _ = forward_kinematics(skeleton.parents, root, rotations, local_t)
    euler = np.empty((n_frames, n_joints, 3))
    for j, order in enumerate(skeleton.rotation_orders):
        euler[:, j] = np.unwrap(Rotation.from_quat(rotations[:, j]).as_euler(order, degrees=True), period=360.0, axis=0)
    origin = np.full((n_frames, n_joints), ORIGIN_MEASURED, dtype=np.uint8)
    if n_frames:
        filled = rng.integers(0, n_frames * n_joints, size=max(n_frames // 10, 1))
        origin.reshape(-1)[filled] = ORIGIN_RIGID3
    if unsolved:
        cells = rng.choice(n_frames * (n_joints - 1), size=unsolved, replace=False)
        f, j = np.divmod(cells, n_joints - 1)
        origin[f, j + 1] = ORIGIN_MISSING
        world[f, j + 1] = np.nan
    hip = np.linalg.norm(socket_shift[:, [skeleton.index("hip_l"), skeleton.index("hip_r")]], axis=2)
    shoulder = np.linalg.norm(socket_shift[:, [skeleton.index("shoulder_l"), skeleton.index("shoulder_r")]], axis=2)
    return MotionResult(
        skeleton=skeleton,
        rate=rate,
        first_frame=1,
        root_translation=root,
        local_rotations=rotations,
        local_translations=local_t,
        world_positions=world,
        euler_deg=euler,
        euler_singular=np.abs(euler[..., 1]) > 85.0,
        joint_origin=origin,
        hip_displacement=hip,
        shoulder_displacement=shoulder,
        marker_rms=rng.uniform(0.001, 0.004, n_frames),
        bone_length_deviation=rng.uniform(0.0, 0.002, n_frames),
        parameters={
            "solver": "test",
            "iterations": 3,
            "hip_target_from_capsule": [0.25, float("nan")],
            "hip_displacement_vectors": socket_shift[:, [skeleton.index("hip_l"), skeleton.index("hip_r")]],
        },
    )


def make_markers(seed: int = 0, n_frames: int = 240, n_points: int = 72, rate: float = 120.0) -> MarkerSamples:
    """Seeded marker trajectories with gaps, some filled (linear, rigid-3), some not."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None, None] / rate
    base = rng.uniform([-0.3, -0.2, 0.0], [0.3, 0.2, 1.8], size=(1, n_points, 3))
    positions = base + 0.1 * np.sin(2 * np.pi * rng.uniform(0.2, 2, (1, n_points, 3)) * t)
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    for code in (ORIGIN_LINEAR, ORIGIN_RIGID3, ORIGIN_MISSING):
        for _ in range(max(n_points // 8, 1)):
            p = int(rng.integers(n_points))
            start = int(rng.integers(max(n_frames, 1)))
            origin[start : start + int(rng.integers(1, 30)), p] = code
    positions[origin == ORIGIN_MISSING] = np.nan
    residuals = rng.uniform(0.2, 2.0, (n_frames, n_points)).astype(np.float32)
    residuals[origin == ORIGIN_MISSING] = -1.0
    labels = tuple(f"M{i:02d}" for i in range(n_points))
    return MarkerSamples(labels, positions, origin, residuals, rate, first_frame=7)


def test_fixture_world_positions_follow_the_tree():
    motion = make_motion(seed=3, n_frames=50)
    sk = motion.skeleton
    for j in range(1, sk.n_joints):
        p = int(sk.parents[j])
        lengths = np.linalg.norm(motion.world_positions[:, j] - motion.world_positions[:, p], axis=1)
        np.testing.assert_allclose(lengths, np.linalg.norm(motion.local_translations[:, j], axis=1), atol=1e-12)
    assert set(sk.rotation_orders) == {"XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"}


def test_fixture_hips_move_in_their_sockets():
    motion = make_motion(seed=4, n_frames=100)
    hip = motion.skeleton.index("hip_l")
    spread = np.ptp(motion.local_translations[:, hip], axis=0)
    assert spread.max() > 0.005
    knee = motion.skeleton.index("knee_l")
    assert np.ptp(motion.local_translations[:, knee], axis=0).max() == 0.0


def test_fixture_markers_mark_their_gaps():
    markers = make_markers(seed=5)
    assert {0, ORIGIN_LINEAR, ORIGIN_RIGID3, ORIGIN_MISSING} <= set(np.unique(markers.origin).tolist())
    assert np.isnan(markers.positions[markers.origin == ORIGIN_MISSING]).all()
