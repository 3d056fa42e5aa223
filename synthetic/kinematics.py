"""Forward kinematics of the body model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from synthetic.body import JOINT_INDEX, JOINTS, SEGMENT_NAMES, Body


@dataclass(frozen=True)
class PoseSequence:
    """World pose of every segment over a trial.

    ``joint_positions``: ``(n_frames, n_joints, 3)`` metres, lab frame, ``JOINT_NAMES``
    order (the hip rows are the femoral-head centres, capsule point plus displacement).
    ``segment_rotations``: ``(n_frames, n_segments, 4)`` scalar-last quaternions, segment
    frame to lab, ``SEGMENT_NAMES`` order (segment i is moved by joint i).
    ``local_rotations``: ``(n_frames, n_joints, 4)``, each segment relative to its
    parent segment (the root's is relative to the lab).
    ``hip_capsules``: ``(n_frames, 2, 3)`` metres, lab frame, the capsule points
    (left, right) fixed in the pelvis. ``hip_displacements``: ``(n_frames, 2, 3)``
    metres, lab frame, femoral head minus capsule point.
    """

    joint_positions: np.ndarray
    segment_rotations: np.ndarray
    local_rotations: np.ndarray
    hip_capsules: np.ndarray
    hip_displacements: np.ndarray

    def segment_rotation(self, segment: str) -> Rotation:
        return Rotation.from_quat(self.segment_rotations[:, SEGMENT_NAMES.index(segment)])


def euler_rotation(order: str, angles_deg: np.ndarray) -> Rotation:
    """Rotation from angles ``(n, 3)`` in degrees about the rest x, y, z axes, composed
    in the joint's intrinsic ``order``."""
    column = {"X": 0, "Y": 1, "Z": 2}
    return Rotation.from_euler(order, angles_deg[:, [column[c] for c in order]], degrees=True)


def forward_kinematics(
    body: Body,
    angles_deg: np.ndarray,
    root_position: np.ndarray,
    hip_displacement_pelvis: np.ndarray,
    foot_targets: dict[str, tuple[Rotation, np.ndarray]] | None = None,
) -> PoseSequence:
    """Pose every segment.

    ``angles_deg``: ``(n_frames, n_joints, 3)`` degrees about the parent's rest x, y, z,
    composed in each joint's declared order. ``root_position``: ``(n_frames, 3)``
    metres, lab frame. ``hip_displacement_pelvis``: ``(n_frames, 2, 3)`` metres in the
    pelvis frame (left, right). ``foot_targets``: per side ``"l"``/``"r"``, a world
    rotation and a weight ``(n_frames,)`` in [0, 1]; the foot's world rotation is
    slerped toward the target by the weight (a planted foot stays flat whatever the
    leg above does).
    """
    n = angles_deg.shape[0]
    offsets = body.joint_offsets()
    positions = np.empty((n, len(JOINTS), 3))
    world: list[Rotation] = []
    local: list[Rotation] = []
    capsules = np.zeros((n, 2, 3))
    displacements = np.zeros((n, 2, 3))
    for i, joint in enumerate(JOINTS):
        rot_local = euler_rotation(joint.rotation_order, angles_deg[:, i])
        if joint.parent is None:
            rot_world = rot_local
            positions[:, i] = root_position
        else:
            p = JOINT_INDEX[joint.parent]
            parent_rot = world[p]
            offset = np.tile(offsets[i], (n, 1))
            positions[:, i] = positions[:, p] + parent_rot.apply(offset)
            if joint.name in ("hip_l", "hip_r"):
                side = 0 if joint.name == "hip_l" else 1
                capsules[:, side] = positions[:, i]
                displacements[:, side] = parent_rot.apply(hip_displacement_pelvis[:, side])
                positions[:, i] += displacements[:, side]
            rot_world = parent_rot * rot_local
            side_key = {"foot_l": "l", "foot_r": "r"}.get(joint.segment)
            if foot_targets is not None and side_key in foot_targets:
                target, weight = foot_targets[side_key]
                delta = (rot_world.inv() * target).as_rotvec()
                rot_world = rot_world * Rotation.from_rotvec(delta * weight[:, None])
                rot_local = parent_rot.inv() * rot_world
        world.append(rot_world)
        local.append(rot_local)
    return PoseSequence(
        joint_positions=positions,
        segment_rotations=np.stack([r.as_quat() for r in world], axis=1),
        local_rotations=np.stack([r.as_quat() for r in local], axis=1),
        hip_capsules=capsules,
        hip_displacements=displacements,
    )


def landmark_positions(body: Body, pose: PoseSequence, landmarks: list[str]) -> np.ndarray:
    """``(n_frames, n_landmarks, 3)`` metres, lab frame: rigidly attached landmarks."""
    seg_index, offsets = body.marker_offsets(landmarks)
    out = np.empty((pose.joint_positions.shape[0], len(landmarks), 3))
    for k in range(len(landmarks)):
        i = seg_index[k]
        rot = Rotation.from_quat(pose.segment_rotations[:, i])
        out[:, k] = pose.joint_positions[:, i] + rot.apply(offsets[k])
    return out


def translate(pose: PoseSequence, shift: np.ndarray) -> PoseSequence:
    """The same pose moved by ``shift`` ``(n_frames, 3)`` metres (lab frame)."""
    return PoseSequence(
        joint_positions=pose.joint_positions + shift[:, None, :],
        segment_rotations=pose.segment_rotations,
        local_rotations=pose.local_rotations,
        hip_capsules=pose.hip_capsules + shift[:, None, :],
        hip_displacements=pose.hip_displacements,
    )


def contact_landmarks() -> tuple[str, str]:
    """Landmarks pinned to the floor for a supporting foot (ball of the foot)."""
    return ("LTOE", "RTOE")
