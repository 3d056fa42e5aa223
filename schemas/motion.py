"""The motion result: a solved skeleton over time, what every exporter reads.

A skeleton is a tree of joints (index 0 is the root; ``parents[j] < j`` for every
other joint, so a single pass in index order is a valid FK traversal). Each joint moves
one segment; its local frame is that segment's frame.

Forward kinematics, exactly as the arrays below are related::

    R_world[0]   = R_local[0]                     (root: rotation relative to the lab)
    p_world[0]   = root_translation
    R_world[j]   = R_world[parents[j]] * R_local[j]
    p_world[j]   = p_world[parents[j]] + R_world[parents[j]] @ local_translations[j]

``local_translations[:, j]`` equals ``offsets[j]`` (the rest offset calibrated on the
static trial) for every joint held at a fixed distance from its parent; joints that may
move in their socket (the hips in their capsule, the shoulders) carry the solved
per-frame offset, and ``hip_displacement`` / ``shoulder_displacement`` say by how much
they left the capsule point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.conventions import ORIGIN_MISSING


@dataclass(frozen=True)
class Skeleton:
    """Joint hierarchy and rest geometry, calibrated once per session.

    joint_names ``(n_joints,)``; parents ``(n_joints,)`` int, -1 for the root;
    rotation_orders: scipy intrinsic sequences (``"YXZ"``), the order of the Euler
    angles e1, e2, e3; offsets float64 ``(n_joints, 3)`` metres, each joint's rest
    position in its parent's frame (root: zeros); segment_lengths ``(n_joints,)``
    metres, the distance from each joint to its parent (root: 0).
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    rotation_orders: tuple[str, ...]
    offsets: np.ndarray
    segment_lengths: np.ndarray
    markerset: str = ""

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if self.parents.shape != (n,) or self.offsets.shape != (n, 3) or self.segment_lengths.shape != (n,):
            raise ValueError("parents (n,), offsets (n, 3) and segment_lengths (n,) must match joint_names")
        if len(self.rotation_orders) != n:
            raise ValueError("one rotation order per joint")
        if n and self.parents[0] != -1:
            raise ValueError("joint 0 must be the root (parent -1)")
        if any(not (0 <= self.parents[j] < j) for j in range(1, n)):
            raise ValueError("every joint's parent must come before it")
        for a in (self.parents, self.offsets, self.segment_lengths):
            a.setflags(write=False)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def index(self, name: str) -> int:
        return self.joint_names.index(name)


@dataclass(frozen=True)
class MotionResult:
    """A solved skeleton over one trial.

    Arrays (``F`` frames, ``J`` joints), metres and the lab frame unless stated:

    root_translation ``(F, 3)``; local_rotations ``(F, J, 4)`` unit quaternions
    ``(x, y, z, w)``, each joint relative to its parent (root: relative to the lab);
    local_translations ``(F, J, 3)`` in the parent's frame; world_positions ``(F, J, 3)``;
    euler_deg ``(F, J, 3)`` degrees in each joint's declared order, unwrapped over time;
    euler_singular ``(F, J)`` bool, frames within a few degrees of gimbal lock;
    joint_origin ``(F, J)`` uint8, ``ORIGIN_MEASURED`` when every marker behind the
    joint was measured, else the origin code of the filled marker used (or
    ``ORIGIN_MISSING`` when the joint could not be solved, positions then NaN);
    hip_displacement and shoulder_displacement ``(F, 2)`` metres, left then right;
    marker_rms ``(F,)`` metres, markers predicted from the solved skeleton against the
    measured ones; bone_length_deviation ``(F,)`` metres, the largest deviation of a
    solved bone from its calibrated length.
    """

    skeleton: Skeleton
    rate: float
    first_frame: int
    root_translation: np.ndarray
    local_rotations: np.ndarray
    local_translations: np.ndarray
    world_positions: np.ndarray
    euler_deg: np.ndarray
    euler_singular: np.ndarray
    joint_origin: np.ndarray
    hip_displacement: np.ndarray
    shoulder_displacement: np.ndarray
    marker_rms: np.ndarray
    bone_length_deviation: np.ndarray
    parameters: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        f, j = self.world_positions.shape[:2]
        expected = {
            "root_translation": (f, 3),
            "local_rotations": (f, j, 4),
            "local_translations": (f, j, 3),
            "world_positions": (f, j, 3),
            "euler_deg": (f, j, 3),
            "euler_singular": (f, j),
            "joint_origin": (f, j),
            "hip_displacement": (f, 2),
            "shoulder_displacement": (f, 2),
            "marker_rms": (f,),
            "bone_length_deviation": (f,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must be {shape}, got {getattr(self, name).shape}")
        if j != self.skeleton.n_joints:
            raise ValueError("world_positions must have one column per skeleton joint")
        if self.joint_origin.dtype != np.uint8:
            raise ValueError("joint_origin must be uint8")
        unsolved = self.joint_origin == ORIGIN_MISSING
        if not np.isnan(self.world_positions[unsolved]).all():
            raise ValueError("an unsolved joint (ORIGIN_MISSING) must have NaN positions")
        for name in expected:
            getattr(self, name).setflags(write=False)

    @property
    def n_frames(self) -> int:
        return int(self.world_positions.shape[0])

    @property
    def times(self) -> np.ndarray:
        """``(F,)`` seconds from the first frame."""
        return np.arange(self.n_frames) / self.rate


def forward_kinematics(
    parents: np.ndarray,
    root_translation: np.ndarray,
    local_rotations: np.ndarray,
    local_translations: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions and rotations from local ones (the module's FK equations).

    parents ``(J,)`` (-1 for the root at index 0, each parent before its child);
    root_translation ``(F, 3)`` metres, lab frame; local_rotations ``(F, J, 4)``
    quaternions ``(x, y, z, w)``; local_translations ``(F, J, 3)`` metres in the parent
    frame (the root's entry is ignored). Returns world_positions ``(F, J, 3)`` metres,
    lab frame, and world_rotations ``(F, J, 3, 3)`` matrices (segment to lab).
    """
    from scipy.spatial.transform import Rotation

    n_frames, n_joints = local_rotations.shape[:2]
    local = Rotation.from_quat(local_rotations.reshape(-1, 4)).as_matrix().reshape(n_frames, n_joints, 3, 3)
    world_r = np.empty_like(local)
    world_p = np.empty((n_frames, n_joints, 3))
    world_r[:, 0] = local[:, 0]
    world_p[:, 0] = root_translation
    for j in range(1, n_joints):
        p = int(parents[j])
        world_r[:, j] = world_r[:, p] @ local[:, j]
        world_p[:, j] = world_p[:, p] + np.einsum("fij,fj->fi", world_r[:, p], local_translations[:, j])
    return world_p, world_r
