"""The project's conventions, stated once.

Arrays
    Positions are float64 ``(n_frames, n_points, 3)``, time first, in metres, in the
    lab frame as recorded (usually Z up). A missing sample is NaN in all three
    coordinates, never 0.
Per-sample origin
    A uint8 ``(n_frames, n_points)`` companion says where each sample came from, with
    the codes below. Ingest produces ``MEASURED`` and ``MISSING``, and ``FLAGGED`` only
    when told to admit the samples the recorder flagged invalid (see below); gap
    filling adds the others. A code other than ``MEASURED`` is never a measurement.
Flagged samples
    A sample whose C3D residual is negative was flagged invalid by the recorder. It is
    missing by default. With the explicit override ``--accept-flagged-samples`` ingest
    keeps the coordinates of those that are plausible (finite, not (0, 0, 0), inside
    the lab volume, not shared with another point of the frame) under ``FLAGGED``; the
    rest stay missing. Gap filling, skeleton calibration and the solver treat
    ``FLAGGED`` as missing: a filler may fill over such a sample (the fill gets its
    method's code), and one left unfilled keeps the recorder's coordinates and
    ``FLAGGED``; the ingested capture keeps them either way.
Units
    Metres and seconds everywhere inside the pipeline and in the archive. The C3D unit
    (POINT:UNITS) is converted at ingest only.
Rotations
    scipy ``Rotation`` (or 3x3 matrices) inside; Euler angles only at the edges, in each
    joint's declared order; quaternions are scalar-last ``(x, y, z, w)`` unless a file
    format says otherwise.
Export frames
    glTF: +Y up, metres. BVH: Y up, unit recorded in the archive metadata. OpenSim TRC:
    Y up, millimetres; MOT: angles in degrees, root translation in metres, lab frame.
    Gap-filled C3D: the lab frame as recorded, in the original's unit. Applied at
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
ORIGIN_FLAGGED: Final = 254
ORIGIN_MISSING: Final = 255

ORIGIN_NAMES: Final[dict[int, str]] = {
    ORIGIN_MEASURED: "measured",
    ORIGIN_LINEAR: "interpolated-linear",
    ORIGIN_SPLINE: "interpolated-spline",
    ORIGIN_RIGID3: "rigid-3",
    ORIGIN_RIGID_LS: "rigid-ls",
    ORIGIN_PCA: "pca",
    ORIGIN_COMBINED: "combined",
    ORIGIN_FLAGGED: "flagged-invalid",
    ORIGIN_MISSING: "missing",
}
ORIGIN_FLAGGED_MEANING: Final = "flagged invalid by the recorder (residual < 0); coordinates as stored, never measured"
# What each code says, in words, for the archive's own description of its files.
ORIGIN_MEANINGS: Final[dict[int, str]] = {
    ORIGIN_MEASURED: "measured by the capture system",
    ORIGIN_LINEAR: "filled by linear interpolation across the gap",
    ORIGIN_SPLINE: "filled by cubic spline interpolation across the gap",
    ORIGIN_RIGID3: "filled from three rigid neighbours (the marker held in their frame: a dummy marker)",
    ORIGIN_RIGID_LS: "filled from rigid neighbours by a least-squares fit of their frame",
    ORIGIN_PCA: "filled by principal component analysis of the other markers",
    ORIGIN_COMBINED: "filled by a weighted combination of several methods",
    ORIGIN_FLAGGED: ORIGIN_FLAGGED_MEANING,
    ORIGIN_MISSING: "missing: not measured and left unfilled (NaN coordinates)",
}
# A flagged coordinate farther than this from the lab origin (on any axis) lies outside
# any optical capture volume (the largest, sports halls, span a few tens of metres): a
# sentinel such as 1e9, not a position.
FLAGGED_LAB_HALF_EXTENT_M: Final = 25.0
# The override that admits flagged samples, as the command line spells it and provenance records it.
ACCEPT_FLAGGED_OPTION: Final = "--accept-flagged-samples"


def documented_origin_names(flagged_present: bool) -> dict[int, str]:
    """The origin-code table a derived file carries: every code, less ``FLAGGED`` when
    none of the file's samples holds it.

    Flagged samples exist only where an ingest admitted them; leaving the code out
    elsewhere keeps every other capture's files byte-for-byte what their version keys
    say they are.
    """
    if flagged_present:
        return dict(ORIGIN_NAMES)
    return {code: name for code, name in ORIGIN_NAMES.items() if code != ORIGIN_FLAGGED}

# One display colour per origin code (RGB hex), for every view that draws samples (the
# archive browser's markers, timeline and legend). Measured is quiet so that fills and
# holes stand out; a code not listed is drawn in ORIGIN_UNKNOWN_COLOUR.
ORIGIN_COLOURS: Final[dict[int, str]] = {
    ORIGIN_MEASURED: "#d5dbe0", ORIGIN_LINEAR: "#1f77b4", ORIGIN_SPLINE: "#17becf",
    ORIGIN_RIGID3: "#2ca02c", ORIGIN_RIGID_LS: "#bcbd22", ORIGIN_PCA: "#9467bd",
    ORIGIN_COMBINED: "#ff7f0e", ORIGIN_FLAGGED: "#e377c2", ORIGIN_MISSING: "#d62728",
}
ORIGIN_UNKNOWN_COLOUR: Final = "#000000"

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
