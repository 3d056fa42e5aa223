"""What every file of a derived version holds, column by column: the one registry the
self-description of the archive is made from.

A derived version (``captures/<id>/data/derived/<version>/``) carries a ``README.md``
and a ``schema.json`` built from these entries (``archive.description``), and each
Parquet file carries its table's entries in its own metadata
(``archive.motion_parquet``), so a reader decades from now, without this code, learns
from the files themselves what each column means, its unit, frame, axes and type, and
what the origin codes say. A new output file is one new :class:`FileEntry`; a new
column one new :class:`Column`. ``tests/test_description.py`` fails on any file or
column of a generated archive that has no entry here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

from schemas.conventions import (
    LENGTH_UNIT,
    ORIGIN_MEANINGS,
    ORIGIN_NAMES,
    QUATERNION_ORDER,
    TIME_UNIT,
)

# Version of the description's layout (``schema.json``'s keys, the README's sections):
# a reader of one version reads every later minor.
DESCRIPTION_VERSION: Final = "1.0.0"
README_FILE: Final = "README.md"
SCHEMA_FILE: Final = "schema.json"

LAB: Final = "lab frame as recorded by the capture system (usually Z up)"
LAB_AXES: Final = "x, y, z: the capture system's own lab axes, right-handed"
PARENT: Final = "the parent joint's segment frame (the root's: the lab frame)"
ORIGIN_COLUMN_MEANING: Final = (
    "where the sample came from: an origin code (see origin_codes); anything but 0 is no measurement")


@dataclass(frozen=True)
class Column:
    """One column of a table (or one array of an archive of arrays, one channel of an
    image).

    ``unit`` None: the values are no physical quantity (names, indices, codes,
    flags); ``"1"`` a dimensionless number. ``frame`` and ``axes`` say in which
    coordinate frame and along which axes a vector's components lie. ``codes`` names
    the code table the values come from (``"origin"``: :data:`ORIGIN_NAMES`).
    ``dtype`` is stated for arrays and channels; a Parquet column's type is read from
    the file itself. A column whose ``family`` is True stands for every column named
    ``name[i]`` or ``name[i,k]`` (one per element of a per-frame array), with
    ``index`` saying what the indices are, or every array named ``name.<more>``.
    """

    name: str
    meaning: str
    unit: str | None = None
    frame: str | None = None
    axes: str | None = None
    codes: str | None = None
    dtype: str | None = None
    family: bool = False
    index: str | None = None

    def matches(self, name: str) -> bool:
        if not self.family:
            return name == self.name
        return (name.startswith(self.name + "[") and name.endswith("]")) or name.startswith(self.name + ".")

    def as_dict(self) -> dict[str, Any]:
        out = {"name": self.name, "meaning": self.meaning, "unit": self.unit, "frame": self.frame,
               "axes": self.axes, "codes": self.codes, "dtype": self.dtype}
        if self.family:
            out["family"] = True
            out["index"] = self.index
        return out


@dataclass(frozen=True)
class FileEntry:
    """One file a derived version may hold: its name, the step that writes it, its
    format, what it holds, and for a table what one row is and its columns."""

    name: str
    written_by: str
    format: str
    media_type: str
    meaning: str
    rows: str | None = None
    columns: tuple[Column, ...] = ()
    arrays: tuple[Column, ...] = ()

    def array(self, name: str) -> Column | None:
        """The entry describing the array ``name`` of a carrier's arrays file."""
        exact = [c for c in self.arrays if not c.family and c.matches(name)]
        return exact[0] if exact else next((c for c in self.arrays if c.family and c.matches(name)), None)

    def column(self, name: str) -> Column | None:
        """The entry describing column ``name`` (an exact one before a family)."""
        exact = [c for c in self.columns if not c.family and c.matches(name)]
        return exact[0] if exact else next((c for c in self.columns if c.family and c.matches(name)), None)


def _xyz(prefix: str, what: str, unit: str, frame: str, axes: str, names: tuple[str, ...] = ("x", "y", "z"),
         ) -> tuple[Column, ...]:
    return tuple(Column(f"{prefix}{n}", f"{what}, {n} component", unit, frame, axes) for n in names)


_FRAME = Column("frame", "frame index from 0 at the trial's first frame; the C3D frame number is "
                         "frame + first_frame (see capture.first_frame)")
_TIME = Column("time", "seconds from the trial's first frame: frame / rate", TIME_UNIT)
_ORIGIN = Column("origin", ORIGIN_COLUMN_MEANING, codes="origin")

MARKER_COLUMNS: Final = (
    _FRAME, _TIME,
    Column("point", "the marker's label, as in the C3D (whitespace stripped, duplicates made unique)"),
    *_xyz("", "marker position (NaN where missing)", LENGTH_UNIT, LAB, LAB_AXES),
    Column("residual", "the residual as stored in the C3D, in its point unit (POINT:UNITS); negative: the "
                       "recorder flagged the sample invalid; NaN: the reader gave none", "C3D point unit"),
    _ORIGIN,
)
_QUATERNION_AXES = f"scalar-last quaternion ({', '.join(QUATERNION_ORDER)}) of the rotation from the parent's frame"
JOINT_COLUMNS: Final = (
    _FRAME, _TIME,
    Column("joint", "the joint's name (skeleton.parquet lists the hierarchy)"),
    *_xyz("", "joint centre position", LENGTH_UNIT, LAB, LAB_AXES),
    *(Column(f"q{n}", f"rotation of the joint's segment relative to its parent, quaternion {n} component", "1",
             PARENT, _QUATERNION_AXES) for n in QUATERNION_ORDER),
    *(Column(f"e{k}", f"Euler angle {k} of the same rotation", "deg", PARENT,
             "intrinsic angles about the axes of the joint's rotation_order (skeleton.parquet), in that order")
      for k in (1, 2, 3)),
    *_xyz("t", "the joint's translation from its parent (the rest offset, but for joints that move in their "
               "socket such as the hips)", LENGTH_UNIT, PARENT, "x, y, z of the parent's frame"),
    Column("euler_singular", "true near gimbal lock: e1, e2, e3 are then not meaningful (the quaternion is)"),
    Column("origin", "whether the joint was solved from measured markers, from gap-filled ones (the filling "
                     "method's code), or not at all (255): an origin code (see origin_codes)", codes="origin"),
)
SKELETON_COLUMNS: Final = (
    Column("joint", "the joint's name; rows in index order, every parent before its children"),
    Column("parent", "the parent joint's name; null for the root"),
    *_xyz("offset_", "rest offset of the joint from its parent, calibrated on the static trial", LENGTH_UNIT,
          PARENT, "x, y, z of the parent's frame"),
    Column("rotation_order", "the axes of e1, e2, e3 (joints.parquet), as a scipy intrinsic sequence such as YXZ"),
    Column("segment_length", "distance from the joint to its parent at rest (root: 0)", LENGTH_UNIT),
)
_SIDE = "side 0 left, 1 right"
QUALITY_COLUMNS: Final = (
    _FRAME, _TIME,
    Column("marker_rms", "root mean square distance of the markers predicted from the solved skeleton to "
                         "the markers as given", LENGTH_UNIT),
    Column("bone_length_deviation", "largest deviation of a solved bone from its calibrated length", LENGTH_UNIT),
    *(Column(f"{joint}_displacement_{side}", f"distance of the solved {side} {joint} from its capsule point",
             LENGTH_UNIT) for joint in ("hip", "shoulder") for side in ("left", "right")),
    Column("hip_displacement_vectors", "solved hip joint minus its capsule point", LENGTH_UNIT, LAB, LAB_AXES,
           family=True, index=f"[side, axis]: {_SIDE}; axis 0, 1, 2 the lab x, y, z"),
    Column("shoulder_displacement_vectors", "solved shoulder joint minus its capsule point", LENGTH_UNIT, LAB,
           LAB_AXES, family=True, index=f"[side, axis]: {_SIDE}; axis 0, 1, 2 the lab x, y, z"),
    Column("hip_reach_residual", "the hip displacement the plain capsule-aimed two-bone IK would give",
           LENGTH_UNIT, family=True, index=f"[side]: {_SIDE}"),
)

# numpy dtypes a carrier's arrays file may hold (format 2: one values column each).
CARRIER_DTYPES: Final = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                         "float16", "float32", "float64")
CARRIER_ARRAY_COLUMNS: Final = (
    Column("name", "the array's name (the rows are described under arrays); an array of more than 256 MiB "
                   "spans consecutive rows of the same name, its bytes split over them in order"),
    Column("dtype", "the array's numpy dtype name (" + ", ".join(CARRIER_DTYPES) + "): the kind and width "
                    "of each element of values"),
    Column("shape", "the array's shape (empty for a single value); the values hold its product of elements"),
    Column("values", "the array's elements as raw bytes: little-endian, in row-major (C) order, each of the "
                     "dtype's width (integers two's complement, floats IEEE 754, bool one byte, 0 or 1); "
                     "uncompressed (unit, frame, axes: the array's, under arrays)"),
    # Carriers of format 2, written before the values were stored as bytes.
    *(Column(f"values_{d}", f"(carrier format 2) the values of an array of dtype {d}, flattened in row-major (C) "
                            "order; null in the rows of arrays of another dtype (unit, frame, axes: the array's, "
                            "under arrays)")
      for d in CARRIER_DTYPES),
)

_F = "(n_frames"
CAPTURE_ARRAYS: Final = (
    Column("positions", "every point's position as ingested (NaN where missing); model outputs "
                             "(points that are not markers) keep their raw C3D values and units",
           LENGTH_UNIT, LAB, LAB_AXES, dtype=f"float64 {_F}, n_points, 3)"),
    Column("origin", ORIGIN_COLUMN_MEANING, codes="origin", dtype=f"uint8 {_F}, n_points)"),
    Column("residuals", "residuals as stored in the C3D (negative: flagged invalid by the recorder)",
           "C3D point unit", dtype=f"float32 {_F}, n_points)"),
    Column("analog", "the analog channels as stored in the C3D (force plates, EMG), at analog_rate",
           "each channel's own (capture.json: analog_labels and the C3D parameters ANALOG:UNITS)",
           dtype="float64 (n_channels, n_samples)"),
)
GAPFILL_ARRAYS: Final = (
    Column("positions", "marker positions after gap filling (NaN where left unfilled)", LENGTH_UNIT, LAB,
           LAB_AXES, dtype=f"float64 {_F}, n_markers, 3)"),
    Column("origin", "origin code of every sample: measured, the filling method's code, or missing",
           codes="origin", dtype=f"uint8 {_F}, n_markers)"),
)
_SKELETON_ARRAYS = (
    Column("skeleton.parents", "each joint's parent index (-1 for the root)", dtype="int64 (n_joints,)"),
    Column("skeleton.offsets", "rest offset of each joint from its parent", LENGTH_UNIT, PARENT,
           "x, y, z of the parent's frame", dtype="float64 (n_joints, 3)"),
    Column("skeleton.segment_lengths", "distance of each joint to its parent at rest", LENGTH_UNIT,
           dtype="float64 (n_joints,)"),
)
CALIBRATION_ARRAYS: Final = (
    *_SKELETON_ARRAYS,
    Column("marker_joint", "index of the joint whose segment carries each marker",
           dtype="int64 (n_markers,)"),
    Column("marker_local", "each marker's position in its segment's frame", LENGTH_UNIT,
           "the segment frame of marker_joint", "x, y, z of that segment's frame", dtype="float64 (n_markers, 3)"),
    Column("marker_anchor", "index of the joint whose centre each marker's coordinates are taken from: "
                            "its segment's joint, or the child joint it follows (an acromion marker)",
           dtype="int64 (n_markers,)"),
    Column("centre_adjust", "per joint (centre_adjust.<joint>), the shift from the subject's measurements "
                            "applied to the marker set's joint centre", LENGTH_UNIT, "the joint's own segment frame",
           "x, y, z of that segment's frame", dtype="float64 (3,)", family=True),
)
MOTION_ARRAYS: Final = (
    *_SKELETON_ARRAYS,
    Column("root_translation", "the root joint's position", LENGTH_UNIT, LAB, LAB_AXES,
           dtype=f"float64 {_F}, 3)"),
    Column("local_rotations", "each joint's rotation relative to its parent", "1", PARENT, _QUATERNION_AXES,
           dtype=f"float64 {_F}, n_joints, 4)"),
    Column("local_translations", "each joint's translation from its parent", LENGTH_UNIT, PARENT,
           "x, y, z of the parent's frame", dtype=f"float64 {_F}, n_joints, 3)"),
    Column("world_positions", "joint centre positions", LENGTH_UNIT, LAB, LAB_AXES,
           dtype=f"float64 {_F}, n_joints, 3)"),
    Column("euler_deg", "Euler angles of local_rotations in each joint's rotation order", "deg", PARENT,
           "intrinsic angles in the joint's rotation_order", dtype=f"float64 {_F}, n_joints, 3)"),
    Column("euler_singular", "true near gimbal lock", dtype=f"bool {_F}, n_joints)"),
    Column("joint_origin", "origin code of each solved joint sample", codes="origin",
           dtype=f"uint8 {_F}, n_joints)"),
    Column("hip_displacement", "distance of each hip from its capsule point, left then right", LENGTH_UNIT,
           dtype=f"float64 {_F}, 2)"),
    Column("shoulder_displacement", "distance of each shoulder from its capsule point, left then right",
           LENGTH_UNIT, dtype=f"float64 {_F}, 2)"),
    Column("marker_rms", "root mean square distance of predicted to given markers", LENGTH_UNIT,
           dtype=f"float64 {_F},)"),
    Column("bone_length_deviation", "largest deviation of a bone from its calibrated length", LENGTH_UNIT,
           dtype=f"float64 {_F},)"),
    Column("parameters.hip_displacement_vectors", "solved hip minus capsule point, left then right",
           LENGTH_UNIT, LAB, LAB_AXES, dtype=f"float64 {_F}, 2, 3)"),
    Column("parameters.shoulder_displacement_vectors", "solved shoulder minus capsule point, left then right",
           LENGTH_UNIT, LAB, LAB_AXES, dtype=f"float64 {_F}, 2, 3)"),
    Column("parameters.hip_reach_residual", "the hip displacement plain capsule-aimed IK would give, left "
                                                 "then right", LENGTH_UNIT, dtype=f"float64 {_F}, 2)"),
    Column("parameters.trial_calibration", "the calibration refitted on the trial itself (marker sets "
           "declaring trial_calibration): the arrays of calibration.arrays.parquet under this prefix, with "
           "the same meanings and units", family=True),
)
EXR_CHANNELS: Final = (
    Column("R", "x of the point (row: frame from the top; column: the joints in index order, then the "
                "markers; names in the header's mocap/points)", LENGTH_UNIT,
           "export frame: +Y up (X = lab x, Y = lab z, Z = -lab y; header mocap/lab_to_export)",
           "X of the export frame", dtype="float32"),
    Column("G", "y of the point", LENGTH_UNIT, "export frame (as R)", "Y of the export frame (up)", dtype="float32"),
    Column("B", "z of the point", LENGTH_UNIT, "export frame (as R)", "Z of the export frame", dtype="float32"),
    Column("A", "the sample's origin code", codes="origin", dtype="float32 holding the integer code"),
)

_PARQUET = ("Apache Parquet", "application/vnd.apache.parquet")
_JSON = ("JSON (UTF-8)", "application/json")
_CARRIER_JSON = ('; content: the fields as plain JSON (structures as {"__type__", "fields"}, arrays as '
                 '{"__array__": name}, held in the .arrays.parquet of the same name)')
_ARRAYS_ROWS = "one per array, in the order of the JSON's arrays: its name, dtype, shape and values"


def _carrier(name: str, stage: str, subject: str, fields: str, arrays: tuple[Column, ...],
             ) -> tuple[FileEntry, FileEntry]:
    """The two files of one carrier: its arrays (a table) and its other fields (JSON)."""
    return (
        FileEntry(f"{name}.arrays.parquet", stage, *_PARQUET, f"the arrays of {subject}", _ARRAYS_ROWS,
                  CARRIER_ARRAY_COLUMNS, arrays),
        FileEntry(f"{name}.json", stage, *_JSON, f"{subject}: {fields}{_CARRIER_JSON}"),
    )


FILES: Final[tuple[FileEntry, ...]] = (
    *_carrier("capture", "ingest", "the capture as ingested", "labels, point kinds, rate, first frame, units, "
              "the C3D parameters, reader", CAPTURE_ARRAYS),
    FileEntry("validation.json", "validate", *_JSON, "the validation report: frames, rate, units, labels against "
              "the marker set, per-marker missing fraction and gaps, suspicious jumps, frozen markers, errors "
              "and warnings"),
    *_carrier("gapfill", "gapfill", "the gap-filled markers", "their labels and the filler's per-gap report "
              "(method chosen, candidates, validation)", GAPFILL_ARRAYS),
    *_carrier("calibration", "skeleton", "the skeleton calibrated on the static trial", "joint names, "
              "rotation orders, segments, marker set and labels", CALIBRATION_ARRAYS),
    *_carrier("motion", "motion", "the solved motion", "the skeleton and the solver's parameters (trial "
              "calibration, knee hinges, hip head calibration, marker low-pass)", MOTION_ARRAYS),
    FileEntry("markers.parquet", "export", *_PARQUET, "marker trajectories: measured, gap-filled (and how) or "
              "missing", "one per (frame, point), all frames of one point before the next", MARKER_COLUMNS),
    FileEntry("joints.parquet", "export", *_PARQUET, "the solved skeleton's joints over time",
              "one per (frame, joint), all frames of one joint before the next", JOINT_COLUMNS),
    FileEntry("skeleton.parquet", "export", *_PARQUET, "the skeleton: hierarchy and rest geometry",
              "one per joint, in index order", SKELETON_COLUMNS),
    FileEntry("quality.parquet", "export", *_PARQUET, "how well the solved skeleton fits the markers",
              "one per frame", QUALITY_COLUMNS),
    FileEntry("motion.bvh", "export", "Biovision Hierarchy (BVH) text", "text/plain",
              "the solved skeleton and motion for animation tools: Y up (X = lab x, Y = lab z, Z = -lab y), "
              "lengths in the unit exports.json states (bvh.unit), rotations in degrees in each joint's order"),
    FileEntry("motion.glb", "export", "glTF 2.0 binary", "model/gltf-binary",
              "the skeleton as a skin with its animation, and the markers, +Y up, metres; the asset's extras "
              "carry the provenance and the origin codes, each node's extras its samples that are not measured"),
    FileEntry("motion.exr", "export", "OpenEXR scanline image, float32, ZIP", "image/x-exr",
              "joint and marker positions as a texture: one row per frame, one column per point; header "
              "attributes under mocap/ (rate, first_frame, points, origin_codes, provenance)", "one per frame",
              EXR_CHANNELS),
    FileEntry("motion_root_only.bvh", "export", "Biovision Hierarchy (BVH) text", "text/plain",
              "the same motion for readers that refuse position channels below the root: only the root "
              "translates; the joints that move in their socket are held at their rest offset (exports.json: "
              "bvh_root_only, with the largest error that makes)"),
    FileEntry("markers.c3d", "export", "C3D (float points)", "application/octet-stream",
              "the gap-filled markers for biomechanics tools: lab frame as recorded, the original's unit, rate "
              "and first frame; residual 0 on filled samples, -1 on missing ones; the ORIGIN parameter group "
              "holds the origin codes (CODES, NAMES) and the runs of samples that are not measured"),
    FileEntry("markers.trc", "export", "OpenSim TRC marker file (tab separated text)", "text/tab-separated-values",
              "the gap-filled markers for OpenSim: one row per frame (C3D frame number, seconds from the first "
              "frame, X Y Z per marker), Y up (X = lab x, Y = lab z, Z = -lab y), in the header's Units; NaN "
              "where missing; which samples are filled is in markers.parquet and exports.json"),
    FileEntry("motion.mot", "export", "OpenSim MOT storage file (tab separated text)", "text/tab-separated-values",
              "the joint angles for OpenSim: time in seconds, the root translation in metres (lab frame), each "
              "joint's Euler angles in degrees in its rotation order; an unsolved sample holds the last solved "
              "value (exports.json lists those runs)"),
    FileEntry("exports.json", "export", *_JSON, "what the export stage wrote: the Parquet files, and for BVH, "
              "glTF and EXR their unit, axes, frame mapping and checks"),
    FileEntry("qc.html", "report", "HTML page, images embedded", "text/html",
              "the quality-control page: coverage, gaps, fills and fit, for a person to look at"),
    FileEntry("qc.json", "report", *_JSON, "the QC verdict for programs: verdict (pass, warn, fail or null), "
              "its reasons, and each measure with its value, unit, thresholds and level"),
    FileEntry(README_FILE, "report", "Markdown text", "text/markdown",
              "this derived version described for a person: every file and column"),
    FileEntry(SCHEMA_FILE, "report", *_JSON, "this derived version described for a program: every file and "
              "column (meaning, unit, frame, axes, type), the origin codes, the capture's timing, the stages' "
              "versions and parameters"),
    FileEntry("provenance.json", "package", *_JSON, "where this version came from: the original's sha256 and "
              "name, the stage chain (versions, parameters), its key, library versions, the session, and the "
              "run's own record (time, flow run, per-stage timings, the source's path in its inbox and the host)"),
)
FILE_BY_NAME: Final[dict[str, FileEntry]] = {f.name: f for f in FILES}


def file_entry(name: str) -> FileEntry | None:
    """The registry entry of a derived file named ``name``, None when there is none."""
    return FILE_BY_NAME.get(name)


def origin_code_table() -> dict[str, dict[str, str]]:
    """Every origin code as text (JSON keys), with its name and meaning."""
    return {str(code): {"name": name, "meaning": ORIGIN_MEANINGS[code]} for code, name in ORIGIN_NAMES.items()}


CONVENTIONS: Final[dict[str, str]] = {
    "length_unit": LENGTH_UNIT,
    "time_unit": TIME_UNIT,
    "lab_frame": LAB,
    "missing": "NaN in every coordinate of a missing sample, never 0; its origin code 255",
    "frame": "frame i is at i / rate seconds from the first frame; the C3D frame number is i + first_frame",
    "quaternion_order": QUATERNION_ORDER + " (scalar last)",
    "rotations": "Euler angles intrinsic, in each joint's rotation_order, degrees",
}
