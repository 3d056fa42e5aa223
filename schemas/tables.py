"""The Parquet motion archive: Arrow schemas of its four tables and their versions.

Every table is in metres, seconds and the lab frame as recorded. ``frame`` is 0-based
(the C3D frame number minus the trial's first frame, which the file metadata keeps under
``first_frame``); ``time`` is ``frame / rate`` seconds. Names (points, joints, parents,
rotation orders) are dictionary-encoded strings. Every file carries, as file-level
key-value metadata (visible to any Parquet reader, unlike Arrow field metadata):

``provenance``
    the provenance JSON (``schemas.provenance.build_provenance``);
``schema_version``
    :data:`SCHEMA_VERSION`;
``table``
    which of the four tables the file holds;
``rate``, ``first_frame``, ``length_unit``, ``time_unit``, ``frame``, ``quaternion_order``
    as text; ``rate`` is ``repr`` of the float so it reads back exactly.

Tables
------
markers
    one row per (frame, point), frame-major: ``frame`` int32, ``time`` float64,
    ``point`` string (cleaned C3D label), ``x, y, z`` float64 (NaN where missing),
    ``residual`` float32 (as stored in the C3D; NaN when the reader gave none),
    ``origin`` uint8 (``schemas.conventions`` codes: 0 measured, 1-6 filled by a
    method, 255 missing).
joints
    one row per (frame, joint), frame-major: ``frame``, ``time``, ``joint`` string,
    ``x, y, z`` float64 world position, ``qx, qy, qz, qw`` float64 rotation relative to
    the parent (root: to the lab), ``e1, e2, e3`` float64 degrees in the joint's
    declared order (``skeleton.rotation_order``), and beyond the minimal contract:
    ``tx, ty, tz`` float64 the joint's translation in its parent's frame (equal to the
    rest offset except for joints that move in their socket, e.g. the hips; the root's
    world position is its ``x, y, z``),
    ``euler_singular`` bool (near gimbal lock: the Euler angles there are not
    meaningful), ``origin`` uint8 (measured, filled by a method, or 255 unsolved).
skeleton
    one row per joint in index order (parents before children): ``joint``,
    ``parent`` (null for the root), ``offset_x, offset_y, offset_z`` float64 metres in
    the parent's frame, ``rotation_order`` (scipy intrinsic sequence such as ``"YXZ"``),
    ``segment_length`` float64 metres.
quality
    one row per frame: ``frame``, ``time``, ``marker_rms``, ``bone_length_deviation``,
    ``hip_displacement_left``, ``hip_displacement_right``,
    ``shoulder_displacement_left``, ``shoulder_displacement_right``, all float64 metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import pyarrow as pa

from schemas.conventions import ORIGIN_MISSING

SCHEMA_VERSION: Final = "1.0.0"

_NAME = pa.dictionary(pa.int32(), pa.string())

MARKERS: Final = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("point", _NAME),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("z", pa.float64()),
        ("residual", pa.float32()),
        ("origin", pa.uint8()),
    ]
)

JOINTS: Final = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("joint", _NAME),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("z", pa.float64()),
        ("qx", pa.float64()),
        ("qy", pa.float64()),
        ("qz", pa.float64()),
        ("qw", pa.float64()),
        ("e1", pa.float64()),
        ("e2", pa.float64()),
        ("e3", pa.float64()),
        ("tx", pa.float64()),
        ("ty", pa.float64()),
        ("tz", pa.float64()),
        ("euler_singular", pa.bool_()),
        ("origin", pa.uint8()),
    ]
)

SKELETON: Final = pa.schema(
    [
        ("joint", _NAME),
        ("parent", _NAME),
        ("offset_x", pa.float64()),
        ("offset_y", pa.float64()),
        ("offset_z", pa.float64()),
        ("rotation_order", _NAME),
        ("segment_length", pa.float64()),
    ]
)

QUALITY: Final = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("marker_rms", pa.float64()),
        ("bone_length_deviation", pa.float64()),
        ("hip_displacement_left", pa.float64()),
        ("hip_displacement_right", pa.float64()),
        ("shoulder_displacement_left", pa.float64()),
        ("shoulder_displacement_right", pa.float64()),
    ]
)

TABLES: Final[dict[str, pa.Schema]] = {
    "markers": MARKERS,
    "joints": JOINTS,
    "skeleton": SKELETON,
    "quality": QUALITY,
}

# Keys every archive file carries in its file-level key-value metadata.
METADATA_KEYS: Final = (
    "provenance",
    "schema_version",
    "table",
    "rate",
    "first_frame",
    "length_unit",
    "time_unit",
    "frame",
    "quaternion_order",
)


@dataclass(frozen=True)
class MarkerSamples:
    """Marker trajectories as archived: measured, filled (and how) or missing.

    labels ``(P,)`` cleaned point labels; positions float64 ``(F, P, 3)`` metres, lab
    frame, NaN where missing; origin uint8 ``(F, P)`` origin codes (a filled sample keeps
    the code of the method that filled it); residuals float32 ``(F, P)`` as stored in
    the C3D (NaN when unknown); rate Hz; first_frame the C3D number of frame 0.
    """

    labels: tuple[str, ...]
    positions: np.ndarray
    origin: np.ndarray
    residuals: np.ndarray
    rate: float
    first_frame: int = 1

    def __post_init__(self) -> None:
        f, p = self.positions.shape[:2]
        if self.positions.shape != (f, p, 3) or self.positions.dtype != np.float64:
            raise ValueError("positions must be float64 (n_frames, n_points, 3)")
        if self.origin.shape != (f, p) or self.origin.dtype != np.uint8:
            raise ValueError("origin must be uint8 (n_frames, n_points)")
        if self.residuals.shape != (f, p):
            raise ValueError("residuals must be (n_frames, n_points)")
        if len(self.labels) != p or len(set(self.labels)) != p:
            raise ValueError("one unique label per point")
        if not np.array_equal(self.origin == ORIGIN_MISSING, np.isnan(self.positions).any(axis=2)):
            raise ValueError("origin MISSING must coincide exactly with NaN positions")
        for a in (self.positions, self.origin, self.residuals):
            a.setflags(write=False)

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.positions.shape[1])
