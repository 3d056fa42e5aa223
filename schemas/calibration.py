"""The skeleton stage's carrier: a marker set calibrated on a static trial.

Written between stages by ``archive.carriers`` under the type name
``SkeletonCalibration`` (``schemas.carrier_types``); made by ``tasks.skeleton``.
Metres, segment frames as each field says.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.motion import Skeleton

# Joints that sit in a socket rather than at a fixed distance from their parent, and the
# two-bone chain (root, middle, end effector) that solves each of them.
HIP_CHAINS: dict[str, tuple[str, str, str]] = {
    "hip_l": ("ankle_l", "knee_l", "hip_l"),
    "hip_r": ("ankle_r", "knee_r", "hip_r"),
}
SHOULDER_CHAINS: dict[str, tuple[str, str, str]] = {
    "shoulder_l": ("wrist_l", "elbow_l", "shoulder_l"),
    "shoulder_r": ("wrist_r", "elbow_r", "shoulder_r"),
}
SOCKET_CHAINS = {**HIP_CHAINS, **SHOULDER_CHAINS}


@dataclass(frozen=True)
class SkeletonCalibration:
    """A marker set calibrated on one performer's static trial.

    skeleton
        The joint tree (parents before children), rotation orders, rest ``offsets``
        ``(J, 3)`` metres in the parent's segment frame and ``segment_lengths`` ``(J,)``.
        The hip rows of ``offsets`` are the capsule points in the pelvis frame; the
        shoulder rows the shoulders' rest points in their parent's frame.
    segments
        ``(J,)`` the segment each joint moves.
    marker_labels, marker_joint, marker_local, marker_anchor
        The set's markers (``(M,)``), the joint whose segment carries each (index into
        the skeleton, ``(M,)`` int) and its coordinates ``(M, 3)`` metres in that
        segment's frame relative to the centre of its anchor joint ``(M,)`` int: the
        segment's own joint, or for a marker that ``follows`` a child joint (an
        acromion marker on the shoulder girdle) that child, so the marker is carried by
        the child's centre and turned by the segment.
    joint_markers
        Per joint, the indices of every marker its centre and its segment frame depend
        on, through the definition's formulas (to say which joints used filled data).
    centre_adjust
        Per joint name, ``(3,)`` metres in the joint's own segment frame: a shift from
        subject measurements applied to the formula's centre (empty when none apply).
    markerset_sha256, parameters
        Provenance: the definition's hash and what the calibration used.
    """

    skeleton: Skeleton
    segments: tuple[str, ...]
    marker_labels: tuple[str, ...]
    marker_joint: np.ndarray
    marker_local: np.ndarray
    joint_markers: tuple[tuple[int, ...], ...]
    centre_adjust: dict[str, np.ndarray] = field(default_factory=dict)
    markerset_sha256: str = ""
    parameters: dict[str, Any] = field(default_factory=dict)
    marker_anchor: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = len(self.marker_labels)
        if self.marker_joint.shape != (m,) or self.marker_local.shape != (m, 3):
            raise ValueError("marker_joint (M,) and marker_local (M, 3) must match marker_labels")
        if len(self.segments) != self.skeleton.n_joints or len(self.joint_markers) != self.skeleton.n_joints:
            raise ValueError("one segment and one marker list per joint")
        if self.marker_anchor is None:
            object.__setattr__(self, "marker_anchor", self.marker_joint.copy())
        if self.marker_anchor.shape != (m,):
            raise ValueError("marker_anchor (M,) must match marker_labels")
        for a in (self.marker_joint, self.marker_local, self.marker_anchor):
            a.setflags(write=False)

    @property
    def hip_capsule_in_pelvis(self) -> np.ndarray:
        """``(2, 3)`` metres: the left and right hip capsule points in the pelvis frame,
        relative to the root (NaN for a hip the set does not define)."""
        return self._socket_offsets(tuple(HIP_CHAINS))

    @property
    def shoulder_capsule_in_parent(self) -> np.ndarray:
        """``(2, 3)`` metres: the shoulders' rest points in their parents' frames."""
        return self._socket_offsets(tuple(SHOULDER_CHAINS))

    def _socket_offsets(self, names: tuple[str, ...]) -> np.ndarray:
        out = np.full((2, 3), np.nan)
        for side, name in enumerate(names):
            if name in self.skeleton.joint_names:
                out[side] = self.skeleton.offsets[self.skeleton.index(name)]
        return out

    def cluster_markers(self, joint: int) -> np.ndarray:
        """Indices of the markers riding rigidly on the segment ``joint`` moves, ``(k,)``
        int (markers that follow a child joint's centre are not among them)."""
        return np.flatnonzero((self.marker_joint == joint) & (self.marker_anchor == joint))

    def to_dict(self, *, algorithm_version: str) -> dict[str, Any]:
        """JSON-serialisable form (lists of floats), for storing beside a session;
        ``algorithm_version`` is that of the skeleton stage that made it."""
        sk = self.skeleton
        return {
            "algorithm_version": algorithm_version,
            "markerset": sk.markerset,
            "markerset_sha256": self.markerset_sha256,
            "joint_names": list(sk.joint_names),
            "parents": sk.parents.tolist(),
            "rotation_orders": list(sk.rotation_orders),
            "offsets": sk.offsets.tolist(),
            "segment_lengths": sk.segment_lengths.tolist(),
            "segments": list(self.segments),
            "marker_labels": list(self.marker_labels),
            "marker_joint": self.marker_joint.tolist(),
            "marker_local": self.marker_local.tolist(),
            "marker_anchor": self.marker_anchor.tolist(),
            "joint_markers": [list(m) for m in self.joint_markers],
            "centre_adjust": {k: v.tolist() for k, v in self.centre_adjust.items()},
            "parameters": self.parameters,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SkeletonCalibration:
        """Inverse of ``to_dict``."""
        skeleton = Skeleton(
            joint_names=tuple(data["joint_names"]),
            parents=np.asarray(data["parents"], dtype=np.int64),
            rotation_orders=tuple(data["rotation_orders"]),
            offsets=np.asarray(data["offsets"], dtype=np.float64).reshape(-1, 3),
            segment_lengths=np.asarray(data["segment_lengths"], dtype=np.float64),
            markerset=data["markerset"],
        )
        return cls(
            skeleton=skeleton,
            segments=tuple(data["segments"]),
            marker_labels=tuple(data["marker_labels"]),
            marker_joint=np.asarray(data["marker_joint"], dtype=np.int64),
            marker_local=np.asarray(data["marker_local"], dtype=np.float64).reshape(-1, 3),
            joint_markers=tuple(tuple(int(i) for i in m) for m in data["joint_markers"]),
            centre_adjust={k: np.asarray(v, dtype=np.float64) for k, v in data["centre_adjust"].items()},
            markerset_sha256=data["markerset_sha256"],
            parameters=dict(data["parameters"]),
            marker_anchor=(
                np.asarray(data["marker_anchor"], dtype=np.int64) if "marker_anchor" in data else None
            ),
        )
