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
    as text; ``rate`` is ``repr`` of the float so it reads back exactly;
``resolution``
    (2.0.0 on, joints and quality only: :data:`GRIDDED_TABLES`) JSON of the grid steps
    of :data:`RESOLUTION` the file's float values lie on.
``description``, ``rows``, ``columns``, ``origin_codes``, ``pandas``
    (2.1.0 on) the file's description of itself: see 2.1.0 below.

Tables
------
markers
    one row per (frame, point), point-major (all frames of the first point, then the
    next): ``frame`` int32, ``time`` float64, ``point`` string (cleaned C3D label),
    ``x, y, z`` float32 (NaN where missing; the nearest float32 to the ingested
    value, within half a float32 step: 6e-8 relative, 0.12 um below 2 m, the same
    relative resolution as the C3D's own float32 millimetres),
    ``residual`` float32 (as stored in the C3D; NaN when the reader gave none),
    ``origin`` uint8 (``schemas.conventions`` codes: 0 measured, 1-6 filled by a
    method, 254 flagged invalid by the recorder and admitted at ingest with
    ``--accept-flagged-samples``: the recorder's coordinates, never a measurement,
    255 missing).
joints
    one row per (frame, joint), joint-major: ``frame``, ``time``, ``joint`` string,
    ``x, y, z`` float32 world position, ``qx, qy, qz, qw`` float32 rotation relative to
    the parent (root: to the lab), ``e1, e2, e3`` float32 degrees in the joint's
    declared order (``skeleton.rotation_order``), and beyond the minimal contract:
    ``tx, ty, tz`` float32 the joint's translation in its parent's frame (the rest
    offset on the position grid, except for joints that move in their socket, e.g. the
    hips; the reader gives a joint that never leaves that grid point its float64 rest
    offset back; the root's world position is its ``x, y, z``),
    ``euler_singular`` bool (near gimbal lock: the Euler angles there are not
    meaningful), ``origin`` uint8 (measured, filled by a method, or 255 unsolved).
    Values are the solver's float64 rounded to the grids of :data:`RESOLUTION`.
skeleton
    one row per joint in index order (parents before children): ``joint``,
    ``parent`` (null for the root), ``offset_x, offset_y, offset_z`` float64 metres in
    the parent's frame, ``rotation_order`` (scipy intrinsic sequence such as ``"YXZ"``),
    ``segment_length`` float64 metres.
quality
    one row per frame: ``frame``, ``time``, ``marker_rms``, ``bone_length_deviation``,
    ``hip_displacement_left``, ``hip_displacement_right``,
    ``shoulder_displacement_left``, ``shoulder_displacement_right``, all float32
    metres on the position grid; per-frame solver arrays follow as float32 columns
    (their original dtype in the ``per_frame_parameters`` metadata).

Versions
--------
The version is semantic for readers of the files: a major step when a column a reader
may rely on changes type, meaning or disappears; minor for added columns or metadata;
patch for a change in how the same values are written.

1.0.0
    frame-major rows; every coordinate, rotation, angle and quality value float64.
2.0.0
    markers, joints and quality values float32 (derived values on the grids of
    :data:`RESOLUTION`), markers point-major and joints joint-major, ``resolution``
    metadata. Major: a column's type narrows (a reader comparing Arrow schemas or
    expecting doubles breaks) and the values are no longer the float64 bits. Files
    are smaller than the C3D they came from, but for captures of few markers solving
    many joints (``bench/results_exports.md``); ``archive.motion_parquet`` reads both.
2.1.0
    each file describes itself (``schemas.description``): metadata ``description``,
    ``rows``, ``columns`` (per column: meaning, unit, frame, axes, code table),
    ``origin_codes``, and ``pandas`` (whose ``attributes`` pandas shows as
    ``DataFrame.attrs``); the metadata is also the Arrow schema's, inside the
    serialised schema (``ARROW:schema``), so Arrow readers see it on the table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import pyarrow as pa

from schemas.conventions import ORIGIN_MISSING

SCHEMA_VERSION: Final = "2.1.0"
# Versions ``archive.motion_parquet`` reads; older archives stay readable.
READABLE_SCHEMA_VERSIONS: Final = ("1.0.0", "2.0.0", "2.1.0")

# Grid steps of the derived values. Powers of two, so that a float32 holds each grid
# point exactly (positions below 16 m, angles below 4096 degrees; beyond, the value is
# stored as the nearest float32 and float32's own rounding is the bound) and the
# mantissa bits below the step are zeros, which zstd removes. Rounding to a grid errs
# by at most half its step:
#   position_m  2**-20 m   = 0.95 um   (error <= 0.48 um; marker noise is 0.1-1 mm)
#   quaternion  2**-21     = 4.8e-7    per component (rotation error about 1e-6 rad)
#   euler_deg   2**-12 deg = 2.4e-4 deg (error <= 1.2e-4 deg = 2.1e-6 rad)
RESOLUTION: Final[dict[str, float]] = {
    "position_m": 2.0**-20,
    "quaternion": 2.0**-21,
    "euler_deg": 2.0**-12,
}

# The tables whose float columns lie on those grids (and whose files say so in
# ``resolution``): markers are stored as the nearest float32, skeleton as float64.
GRIDDED_TABLES: Final = ("joints", "quality")

_NAME = pa.dictionary(pa.int32(), pa.string())

MARKERS: Final = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("point", _NAME),
        ("x", pa.float32()),
        ("y", pa.float32()),
        ("z", pa.float32()),
        ("residual", pa.float32()),
        ("origin", pa.uint8()),
    ]
)

JOINTS: Final = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("joint", _NAME),
        ("x", pa.float32()),
        ("y", pa.float32()),
        ("z", pa.float32()),
        ("qx", pa.float32()),
        ("qy", pa.float32()),
        ("qz", pa.float32()),
        ("qw", pa.float32()),
        ("e1", pa.float32()),
        ("e2", pa.float32()),
        ("e3", pa.float32()),
        ("tx", pa.float32()),
        ("ty", pa.float32()),
        ("tz", pa.float32()),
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
        ("marker_rms", pa.float32()),
        ("bone_length_deviation", pa.float32()),
        ("hip_displacement_left", pa.float32()),
        ("hip_displacement_right", pa.float32()),
        ("shoulder_displacement_left", pa.float32()),
        ("shoulder_displacement_right", pa.float32()),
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
    "description",
    "rows",
    "columns",
    "pandas",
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
