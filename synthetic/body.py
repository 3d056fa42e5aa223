"""The body model: segment tree, joint positions at rest, landmarks on segments.

Body frame at rest: the performer stands upright facing +x, y to the left, z up, feet on
the floor (z = 0), arms hanging with palms facing the thighs. Every segment frame is
parallel to the lab axes in this rest pose, so a segment's world rotation is the product
of the joint rotations down its chain and the identity means "rest".

Positions are given for a reference performer of ``REFERENCE_HEIGHT`` metres and scaled
uniformly with height. Only left-side and midline points are written out; the right side
is the mirror image (y -> -y).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE_HEIGHT = 1.65


@dataclass(frozen=True)
class Joint:
    """One joint; it moves ``segment`` relative to the parent joint's segment."""

    name: str
    parent: str | None
    segment: str
    rotation_order: str  # scipy intrinsic sequence, e.g. "YXZ"
    rest_position: tuple[float, float, float]  # metres, body frame, reference height
    radius: float  # metres, capsule radius of ``segment`` for occlusion
    end: str | None  # name of the joint or end point at the distal end of ``segment``


# Distal end points of terminal segments (not joints), metres, reference height.
_END_POINTS_LEFT: dict[str, tuple[float, float, float]] = {
    "head_top": (-0.005, 0.0, 1.65),
    "hand_end_l": (-0.01, 0.18, 0.61),
    "toe_end_l": (0.17, 0.09, 0.02),
}

# name, parent, segment, order, rest position (left/midline), capsule radius, distal end
_JOINTS_LEFT: tuple[tuple, ...] = (
    ("root", None, "pelvis", "ZXY", (-0.01, 0.0, 0.96), 0.11, "lumbosacral"),
    ("lumbosacral", "root", "lumbar", "YXZ", (-0.04, 0.0, 1.00), 0.11, "thoracolumbar"),
    ("thoracolumbar", "lumbosacral", "thorax_lower", "YXZ", (-0.05, 0.0, 1.10), 0.12, "midthoracic"),
    ("midthoracic", "thoracolumbar", "thorax_middle", "YXZ", (-0.05, 0.0, 1.20), 0.13, "upperthoracic"),
    ("upperthoracic", "midthoracic", "thorax_upper", "YXZ", (-0.045, 0.0, 1.29), 0.12, "cervicothoracic"),
    ("cervicothoracic", "upperthoracic", "neck", "YXZ", (-0.04, 0.0, 1.38), 0.05, "craniovertebral"),
    ("craniovertebral", "cervicothoracic", "head", "YXZ", (-0.01, 0.0, 1.50), 0.095, "head_top"),
    ("sternoclavicular_l", "upperthoracic", "clavicle_l", "YXZ", (0.04, 0.02, 1.35), 0.03, "shoulder_l"),
    ("shoulder_l", "sternoclavicular_l", "upperarm_l", "YXZ", (-0.01, 0.175, 1.32), 0.045, "elbow_l"),
    ("elbow_l", "shoulder_l", "forearm_l", "YXZ", (-0.01, 0.185, 1.02), 0.035, "wrist_l"),
    ("wrist_l", "elbow_l", "hand_l", "YXZ", (-0.01, 0.185, 0.77), 0.03, "hand_end_l"),
    ("hip_l", "root", "thigh_l", "YXZ", (0.0, 0.085, 0.88), 0.065, "knee_l"),
    ("knee_l", "hip_l", "shank_l", "YXZ", (0.0, 0.085, 0.475), 0.045, "ankle_l"),
    ("ankle_l", "knee_l", "foot_l", "YXZ", (0.0, 0.085, 0.075), 0.04, "toe_end_l"),
)

# Landmarks: label, segment, rest position (left/midline), metres, reference height.
# Joint-side triples are placed so that the marker-set formulas (midpoint of the
# lateral/medial midpoint and the front marker) land on the joint centre at rest.
_LANDMARKS_LEFT: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    # head
    ("LFHD", "head", (0.09, 0.05, 1.60)),
    ("LBHD", "head", (-0.09, 0.05, 1.60)),
    # neck and spine (midline markers sit on spinous processes)
    ("C4", "neck", (-0.075, 0.0, 1.46)),
    ("LNEK", "neck", (0.0, 0.055, 1.45)),
    ("C7", "thorax_upper", (-0.10, 0.0, 1.39)),
    ("T3", "thorax_upper", (-0.12, 0.0, 1.33)),
    ("CLAV", "thorax_upper", (0.06, 0.0, 1.36)),
    ("T6", "thorax_middle", (-0.13, 0.0, 1.25)),
    ("LMBK", "thorax_middle", (-0.115, 0.05, 1.23)),
    ("STRN", "thorax_middle", (0.11, 0.0, 1.22)),
    ("T10", "thorax_lower", (-0.125, 0.0, 1.16)),
    ("LRIB", "thorax_lower", (-0.125, 0.09, 1.12)),
    ("L3", "lumbar", (-0.11, 0.0, 1.03)),
    ("LLMB", "lumbar", (-0.10, 0.045, 1.07)),
    # pelvis
    ("LASI", "pelvis", (0.07, 0.115, 0.95)),
    ("LPSI", "pelvis", (-0.09, 0.045, 0.97)),
    ("LILC", "pelvis", (-0.01, 0.14, 1.00)),
    # shoulder girdle and arm
    ("LSHO", "clavicle_l", (-0.01, 0.185, 1.37)),
    ("LSHF", "clavicle_l", (0.04, 0.165, 1.27)),
    ("LSHB", "clavicle_l", (-0.06, 0.165, 1.27)),
    ("LUPA", "upperarm_l", (-0.03, 0.225, 1.17)),
    ("LELB", "upperarm_l", (-0.03, 0.22, 1.02)),
    ("LELM", "upperarm_l", (-0.03, 0.15, 1.02)),
    ("LELF", "upperarm_l", (0.01, 0.185, 1.02)),
    ("LFRM", "forearm_l", (-0.02, 0.215, 0.90)),
    ("LWRA", "forearm_l", (0.015, 0.165, 0.77)),
    ("LWRB", "forearm_l", (-0.035, 0.165, 0.77)),
    ("LWRF", "forearm_l", (-0.01, 0.205, 0.77)),
    ("LFIN", "hand_l", (-0.01, 0.18, 0.68)),
    # leg
    ("LTRO", "thigh_l", (0.01, 0.16, 0.84)),
    ("LTHI", "thigh_l", (0.0, 0.14, 0.66)),
    ("LKNE", "thigh_l", (-0.04, 0.135, 0.46)),
    ("LKNM", "thigh_l", (-0.04, 0.035, 0.46)),
    ("LKNF", "thigh_l", (0.04, 0.085, 0.49)),
    ("LSHN", "shank_l", (0.045, 0.085, 0.28)),
    ("LTIB", "shank_l", (0.0, 0.13, 0.28)),
    ("LANK", "shank_l", (-0.03, 0.12, 0.07)),
    ("LANM", "shank_l", (-0.03, 0.05, 0.07)),
    ("LANF", "shank_l", (0.03, 0.085, 0.08)),
    ("LHEE", "foot_l", (-0.06, 0.085, 0.035)),
    ("LTOE", "foot_l", (0.14, 0.095, 0.025)),
    ("LMT5", "foot_l", (0.11, 0.13, 0.02)),
    # a marker on the scapula, used by vendor gait sets as an asymmetry marker
    ("LSCA", "thorax_upper", (-0.10, 0.09, 1.28)),
)

# Labels that other marker sets use for a landmark of this model.
LANDMARK_ALIASES: dict[str, str] = {
    "LFWT": "LASI",
    "RFWT": "RASI",
    "LBWT": "LPSI",
    "RBWT": "RPSI",
    "RBAK": "RSCA",
    "RBAC": "RSCA",
}
# CMU's shin marker is lateral, like the gait set's tibia marker.
MARKERSET_ALIASES: dict[str, dict[str, str]] = {
    "cmu41": {"LSHN": "LTIB", "RSHN": "RTIB"},
}


def _mirror_name(name: str) -> str | None:
    """Right-side twin of a left-side name, or None for a midline name."""
    if name.endswith("_l"):
        return name[:-2] + "_r"
    if len(name) == 4 and name[0] == "L":
        return "R" + name[1:]
    return None


def _mirror(p: tuple[float, float, float]) -> tuple[float, float, float]:
    return (p[0], -p[1], p[2])


def _build_joints() -> tuple[Joint, ...]:
    joints: list[Joint] = []
    for name, parent, segment, order, pos, radius, end in _JOINTS_LEFT:
        joints.append(Joint(name, parent, segment, order, pos, radius, end))
        twin = _mirror_name(name)
        if twin is not None:
            twin_parent = _mirror_name(parent) or parent
            twin_end = _mirror_name(end) or end
            joints.append(
                Joint(twin, twin_parent, _mirror_name(segment), order, _mirror(pos), radius, twin_end)
            )
    return tuple(joints)


def _build_landmarks() -> dict[str, tuple[str, tuple[float, float, float]]]:
    table: dict[str, tuple[str, tuple[float, float, float]]] = {}
    for label, segment, pos in _LANDMARKS_LEFT:
        table[label] = (segment, pos)
        twin = _mirror_name(label)
        if twin is not None and pos[1] != 0.0:
            table[twin] = (_mirror_name(segment) or segment, _mirror(pos))
    return table


def _build_end_points() -> dict[str, tuple[float, float, float]]:
    table = dict(_END_POINTS_LEFT)
    for name, pos in _END_POINTS_LEFT.items():
        twin = _mirror_name(name)
        if twin is not None:
            table[twin] = _mirror(pos)
    return table


JOINTS: tuple[Joint, ...] = _build_joints()
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}
SEGMENT_NAMES: tuple[str, ...] = tuple(j.segment for j in JOINTS)
SEGMENT_TO_JOINT: dict[str, str] = {j.segment: j.name for j in JOINTS}
LANDMARKS: dict[str, tuple[str, tuple[float, float, float]]] = _build_landmarks()
END_POINTS: dict[str, tuple[float, float, float]] = _build_end_points()


def landmark_for_label(label: str, markerset: str) -> str:
    """The body-model landmark a marker-set label stands for."""
    name = MARKERSET_ALIASES.get(markerset, {}).get(label, label)
    name = LANDMARK_ALIASES.get(name, name)
    if name not in LANDMARKS:
        raise KeyError(f"marker {label!r} of set {markerset!r} has no landmark in the body model")
    return name


@dataclass(frozen=True)
class Body:
    """A performer: the rest geometry scaled to ``height`` (metres)."""

    height: float

    @property
    def scale(self) -> float:
        return self.height / REFERENCE_HEIGHT

    def joint_rest_positions(self) -> np.ndarray:
        """``(n_joints, 3)`` metres, body frame at rest, in ``JOINT_NAMES`` order."""
        return np.array([j.rest_position for j in JOINTS], dtype=np.float64) * self.scale

    def joint_offsets(self) -> np.ndarray:
        """``(n_joints, 3)`` metres: each joint's rest position relative to its parent
        joint, in the parent segment's frame (the root's row is its rest position)."""
        rest = self.joint_rest_positions()
        offsets = rest.copy()
        for i, joint in enumerate(JOINTS):
            if joint.parent is not None:
                offsets[i] = rest[i] - rest[JOINT_INDEX[joint.parent]]
        return offsets

    def capsule_radii(self) -> np.ndarray:
        """``(n_segments,)`` metres, in ``SEGMENT_NAMES`` order."""
        return np.array([j.radius for j in JOINTS], dtype=np.float64) * self.scale

    def segment_end_offsets(self) -> np.ndarray:
        """``(n_segments, 3)`` metres: the distal end of each segment in its own frame."""
        rest = self.joint_rest_positions()
        ends = np.empty_like(rest)
        for i, joint in enumerate(JOINTS):
            if joint.end in JOINT_INDEX:
                end = rest[JOINT_INDEX[joint.end]]
            else:
                end = np.asarray(END_POINTS[joint.end]) * self.scale
            ends[i] = end - rest[i]
        return ends

    def marker_offsets(self, landmarks: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Segment index ``(n_markers,)`` and offset ``(n_markers, 3)`` (metres, in the
        segment's frame) of each named landmark."""
        rest = self.joint_rest_positions()
        seg_index = np.empty(len(landmarks), dtype=np.int64)
        offsets = np.empty((len(landmarks), 3), dtype=np.float64)
        for k, name in enumerate(landmarks):
            segment, pos = LANDMARKS[name]
            i = SEGMENT_NAMES.index(segment)
            seg_index[k] = i
            offsets[k] = np.asarray(pos) * self.scale - rest[i]
        return seg_index, offsets
