"""The project's conventions, stated once.

Arrays
    Positions are float64 ``(n_frames, n_points, 3)``, time first, in metres, in the
    lab frame as recorded (usually Z up). A missing sample is NaN in all three
    coordinates, never 0.
Per-sample origin
    A uint8 ``(n_frames, n_points)`` companion says where each sample came from, with
    the codes below. Ingest produces only ``MEASURED`` and ``MISSING``; gap filling adds
    the others. A code other than ``MEASURED`` is never a measurement.
Units
    Metres and seconds everywhere inside the pipeline and in the archive. The C3D unit
    (POINT:UNITS) is converted at ingest only.
Rotations
    scipy ``Rotation`` (or 3x3 matrices) inside; Euler angles only at the edges, in each
    joint's declared order; quaternions are scalar-last ``(x, y, z, w)`` unless a file
    format says otherwise.
Export frames
    glTF: +Y up, metres. BVH: Y up, unit recorded in the archive metadata. Applied at
    export only.
"""

from __future__ import annotations

from typing import Final

# Per-sample origin codes (uint8). Stable: they are written into every archive table.
ORIGIN_MEASURED: Final = 0
ORIGIN_LINEAR: Final = 1
ORIGIN_SPLINE: Final = 2
ORIGIN_RIGID3: Final = 3
ORIGIN_RIGID_LS: Final = 4
ORIGIN_PCA: Final = 5
ORIGIN_COMBINED: Final = 6
ORIGIN_MISSING: Final = 255

ORIGIN_NAMES: Final[dict[int, str]] = {
    ORIGIN_MEASURED: "measured",
    ORIGIN_LINEAR: "interpolated-linear",
    ORIGIN_SPLINE: "interpolated-spline",
    ORIGIN_RIGID3: "rigid-3",
    ORIGIN_RIGID_LS: "rigid-ls",
    ORIGIN_PCA: "pca",
    ORIGIN_COMBINED: "combined",
    ORIGIN_MISSING: "missing",
}

LENGTH_UNIT: Final = "m"
TIME_UNIT: Final = "s"
QUATERNION_ORDER: Final = "xyzw"

# C3D POINT:UNITS spellings and their factor to metres.
UNIT_TO_METRES: Final[dict[str, float]] = {
    "mm": 1e-3,
    "millimeter": 1e-3,
    "millimeters": 1e-3,
    "millimetre": 1e-3,
    "millimetres": 1e-3,
    "cm": 1e-2,
    "centimeter": 1e-2,
    "centimeters": 1e-2,
    "centimetre": 1e-2,
    "centimetres": 1e-2,
    "m": 1.0,
    "meter": 1.0,
    "meters": 1.0,
    "metre": 1.0,
    "metres": 1.0,
}

# Missing-sample rule applied at ingest: any one of these marks a sample missing.
MISSING_RULES: Final = ("nan", "negative_residual", "exact_zero")
