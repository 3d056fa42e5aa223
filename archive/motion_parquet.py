"""The Parquet motion archive: write and read ``markers``, ``joints``, ``skeleton`` and
``quality`` tables (schemas, resolution and data contract in :mod:`schemas.tables`).

Values are float32 (derived ones rounded to the power-of-two grids of
``schemas.tables.RESOLUTION``), rows run one point or joint at a time so that each
column holds smooth time series, floats are written byte-stream-split and ``frame``
delta-coded, then zstd level 3; names are dictionary-encoded. The four tables of a
72-marker trial take 0.87 of its C3D where float64 frame-major rows took 2.4 times it;
captures of few markers solving many joints (the CMU set's 41) stay above it, also with
the derived values as delta-coded DECIMALs (``bench/results_exports.md``). Every file
carries the file-level key-value metadata every Parquet reader sees: ``provenance``
(JSON), ``schema_version``, the units, rate, first frame and resolution, and its own
description (what each column means, its unit, frame and axes; the origin codes); the
same keys are the Arrow schema's metadata, and pandas shows them as ``attrs``. Each file is
written to a temporary name in its directory and renamed into place, so a reader never
sees half a file. The reader returns the carriers the writer was given (values as
stored: float32 widened to float64) and reads every version in
``READABLE_SCHEMA_VERSIONS``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from archive.store import atomic_path
from schemas.capture import Capture
from schemas.conventions import LENGTH_UNIT, QUATERNION_ORDER, TIME_UNIT
from schemas.description import file_entry, origin_code_table
from schemas.motion import MotionResult, Skeleton
from schemas.tables import (
    GRIDDED_TABLES,
    JOINTS,
    MARKERS,
    QUALITY,
    READABLE_SCHEMA_VERSIONS,
    RESOLUTION,
    SCHEMA_VERSION,
    SKELETON,
    MarkerSamples,
)

FILE_NAMES = {
    "markers": "markers.parquet",
    "joints": "joints.parquet",
    "skeleton": "skeleton.parquet",
    "quality": "quality.parquet",
}
COMPRESSION = "zstd"
# Metadata kept in the footer alone (``read_file_metadata`` has them), not on the Arrow schema.
FOOTER_ONLY_KEYS = frozenset({"motion_parameters"})
# Level 3: level 6 saves 2 to 3 % of the bytes for about 1.7 times the write time, 19 about
# 7 % for 26 times (bench/results_exports.md); the write is a tenth of a trial's exports.
COMPRESSION_LEVEL = 3
_DICTIONARY_COLUMNS = ["point", "joint", "parent", "rotation_order"]
# Per-frame solver arrays that ``tasks.ik.solve_motion`` documents in metres: they go on
# the position grid like the contract's quality columns; other arrays, of units not
# known here, keep the nearest float32.
METRE_PARAMETERS = frozenset({"hip_displacement_vectors", "shoulder_displacement_vectors", "hip_reach_residual"})


@dataclass(frozen=True)
class MotionArchive:
    """What one archive directory holds, as carriers.

    markers and motion are None when the directory has no such tables; provenance is
    the dict stored in the files; schema_version the version they were written with.
    """

    markers: MarkerSamples | None
    motion: MotionResult | None
    provenance: dict[str, Any]
    schema_version: str


def marker_samples_from_capture(
    capture: Capture, positions: np.ndarray | None = None, origin: np.ndarray | None = None
) -> MarkerSamples:
    """The capture's markers (model outputs such as angles dropped: they are not in metres).

    positions ``(F, P, 3)`` metres and origin uint8 ``(F, P)`` default to the capture's;
    pass the gap-filled ones (``tasks.gapfill.fill_gaps``) to archive what was filled,
    with the same point columns as the capture.
    """
    keep = capture.marker_indices
    pos = capture.positions if positions is None else positions
    org = capture.origin if origin is None else origin
    return MarkerSamples(
        labels=tuple(capture.labels[i] for i in keep),
        positions=np.ascontiguousarray(pos[:, keep], dtype=np.float64),
        origin=np.ascontiguousarray(org[:, keep], dtype=np.uint8),
        residuals=np.ascontiguousarray(capture.residuals[:, keep], dtype=np.float32),
        rate=float(capture.rate),
        first_frame=int(capture.first_frame),
    )


# -- tables -------------------------------------------------------------------------
def _names(labels: tuple[str, ...] | list[str], n_frames: int) -> pa.DictionaryArray:
    """Name-major name column: each label repeated once per frame."""
    indices = np.repeat(np.arange(len(labels), dtype=np.int32), n_frames)
    return pa.DictionaryArray.from_arrays(indices, pa.array(list(labels), pa.string()))


def _frame_time(n_frames: int, n_names: int, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Name-major ``frame`` int32 and ``time`` float64 seconds, ``(n_frames * n_names,)``."""
    frame = np.tile(np.arange(n_frames, dtype=np.int32), n_names)
    return frame, frame / rate


def _name_major(values: np.ndarray) -> np.ndarray:
    """``(F, N, K)`` to ``(N * F, K)`` rows: all frames of name 0, then name 1, ..."""
    values = np.asarray(values)
    width = int(np.prod(values.shape[2:], dtype=np.int64))
    return values.transpose(1, 0, *range(2, values.ndim)).reshape(values.shape[0] * values.shape[1], width)


def on_grid(values: np.ndarray, step: float) -> np.ndarray:
    """``values`` rounded to multiples of ``step`` (a power of two), as float32; NaN stays NaN.

    Errs by at most ``step / 2`` while the multiple fits float32's 24-bit significand
    (``|v| < 2**24 * step``); beyond that the value is the nearest float32 (rounding to
    the grid first would round twice), which errs by float32's own half step.
    """
    values = np.asarray(values, dtype=np.float64)
    gridded = np.round(values / step) * step
    return np.where(np.abs(values) < 2.0**24 * step, gridded, values).astype(np.float32)


def _metadata(table: str, rate: float, first_frame: int, provenance: dict[str, Any], **extra: str) -> dict[str, str]:
    meta = {
        "provenance": json.dumps(provenance, sort_keys=True, allow_nan=False),
        "schema_version": SCHEMA_VERSION,
        "table": table,
        "rate": repr(float(rate)),
        "first_frame": str(int(first_frame)),
        "length_unit": LENGTH_UNIT,
        "time_unit": TIME_UNIT,
        "frame": "lab",
        "quaternion_order": QUATERNION_ORDER,
    }
    if table in GRIDDED_TABLES:
        meta["resolution"] = json.dumps(RESOLUTION, sort_keys=True)
    meta.update(extra)
    return meta


# The metadata keys pandas also shows (``DataFrame.attrs``), parsed where they hold JSON.
_ATTRS_TEXT = ("table", "schema_version", "description", "rows", "length_unit", "time_unit", "frame",
               "quaternion_order", "markerset")
_ATTRS_JSON = ("provenance", "columns", "origin_codes", "resolution", "undescribed_columns")


def described(table: pa.Table) -> pa.Table:
    """``table`` with its description added to its metadata, from the registry
    (:mod:`schemas.description`): ``description`` and ``rows`` (what the file and one
    row hold), ``columns`` (JSON: per column its meaning, unit, frame, axes, code
    table), ``origin_codes`` (JSON, for tables with an ``origin`` column) and
    ``pandas``, the key pandas reads ``DataFrame.attrs`` from (its ``attributes``:
    these keys, the provenance and the timing, as JSON values). A column the registry
    does not describe is named under ``undescribed_columns``.
    """
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    entry = file_entry(FILE_NAMES[meta["table"]])
    if entry is None:
        raise KeyError(f"{FILE_NAMES[meta['table']]} has no entry in schemas/description.py")
    columns, undescribed = {}, []
    for name in table.column_names:
        column = entry.column(name)
        if column is None:
            undescribed.append(name)
            continue
        columns[name] = {k: v for k, v in column.as_dict().items()
                         if v is not None and k not in ("name", "dtype", "family")}
    meta["description"] = entry.meaning
    meta["rows"] = entry.rows or ""
    meta["columns"] = json.dumps(columns, sort_keys=True, separators=(",", ":"))
    if "origin" in table.column_names:
        meta["origin_codes"] = json.dumps(origin_code_table(), sort_keys=True, separators=(",", ":"))
    if undescribed:
        meta["undescribed_columns"] = json.dumps(undescribed)
    attributes: dict[str, Any] = {k: meta[k] for k in _ATTRS_TEXT if k in meta}
    attributes |= {k: json.loads(meta[k]) for k in _ATTRS_JSON if k in meta}
    attributes |= {"rate": float(meta["rate"]), "first_frame": int(meta["first_frame"]),
                   "more": "every other key of the file's key-value metadata (names, solver parameters)"}
    # The shape pyarrow gives this key (no index, columns as stored); pandas takes
    # ``attributes`` for ``attrs``.
    meta["pandas"] = json.dumps({"index_columns": [], "column_indexes": [], "columns": [],
                                 "attributes": attributes, "creator": {"library": "mocap-archive"}},
                                sort_keys=True, separators=(",", ":"), allow_nan=False)
    return table.replace_schema_metadata(meta)


def markers_table(markers: MarkerSamples, provenance: dict[str, Any]) -> pa.Table:
    """One row per (frame, point), point-major, with the file metadata attached.

    x, y, z are the nearest float32 to the given metres, on no grid: measured samples
    keep the C3D's own resolution, and gap-filled ones (``origin`` 1-6) and flagged ones
    (254, the recorder's coordinates) are stored alike.
    """
    f, p = markers.n_frames, markers.n_points
    frame, time = _frame_time(f, p, markers.rate)
    xyz = _name_major(markers.positions).astype(np.float32)
    columns = [
        frame, time, _names(markers.labels, f),
        xyz[:, 0], xyz[:, 1], xyz[:, 2],
        _name_major(markers.residuals)[:, 0].astype(np.float32),
        _name_major(markers.origin)[:, 0],
    ]
    meta = _metadata("markers", markers.rate, markers.first_frame, provenance, names=json.dumps(list(markers.labels)))
    return described(pa.Table.from_arrays(columns, schema=MARKERS.with_metadata(meta)))


def joints_table(motion: MotionResult, provenance: dict[str, Any]) -> pa.Table:
    """One row per (frame, joint), joint-major, values on the ``RESOLUTION`` grids.

    ``tx, ty, tz`` are ``local_translations`` as given (the root's, ignored by FK,
    included); ``root_translation`` is the root's ``x, y, z`` (the FK contract).
    """
    f, j = motion.n_frames, motion.skeleton.n_joints
    frame, time = _frame_time(f, j, motion.rate)
    xyz = on_grid(_name_major(motion.world_positions), RESOLUTION["position_m"])
    quat = on_grid(_name_major(motion.local_rotations), RESOLUTION["quaternion"])
    euler = on_grid(_name_major(motion.euler_deg), RESOLUTION["euler_deg"])
    local = on_grid(_name_major(motion.local_translations), RESOLUTION["position_m"])
    columns = [frame, time, _names(motion.skeleton.joint_names, f)]
    columns += [xyz[:, k] for k in range(3)] + [quat[:, k] for k in range(4)]
    columns += [euler[:, k] for k in range(3)] + [local[:, k] for k in range(3)]
    columns += [_name_major(motion.euler_singular)[:, 0].astype(bool), _name_major(motion.joint_origin)[:, 0]]
    meta = _metadata(
        "joints", motion.rate, motion.first_frame, provenance,
        names=json.dumps(list(motion.skeleton.joint_names)),
        motion_parameters=json.dumps(jsonable(other_parameters(motion)), sort_keys=True, allow_nan=False),
    )
    return described(pa.Table.from_arrays(columns, schema=JOINTS.with_metadata(meta)))


def skeleton_table(skeleton: Skeleton, provenance: dict[str, Any], rate: float, first_frame: int) -> pa.Table:
    """One row per joint in index order; the root's parent is null."""
    names = list(skeleton.joint_names)
    parent_idx = pa.array([int(i) if i >= 0 else None for i in skeleton.parents], pa.int32())
    orders = sorted(set(skeleton.rotation_orders))
    columns = [
        pa.DictionaryArray.from_arrays(pa.array(np.arange(len(names), dtype=np.int32)), pa.array(names, pa.string())),
        pa.DictionaryArray.from_arrays(parent_idx, pa.array(names, pa.string())),
        skeleton.offsets[:, 0], skeleton.offsets[:, 1], skeleton.offsets[:, 2],
        pa.DictionaryArray.from_arrays(
            pa.array([orders.index(o) for o in skeleton.rotation_orders], pa.int32()), pa.array(orders, pa.string())
        ),
        np.asarray(skeleton.segment_lengths, dtype=np.float64),
    ]
    meta = _metadata("skeleton", rate, first_frame, provenance, markerset=skeleton.markerset)
    return described(pa.Table.from_arrays(columns, schema=SKELETON.with_metadata(meta)))


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON data: arrays to lists, numpy scalars to numbers, and
    non-finite floats to null (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def per_frame_parameters(motion: MotionResult) -> dict[str, np.ndarray]:
    """Entries of ``motion.parameters`` that are numeric arrays with one row per frame."""
    return {
        k: v
        for k, v in motion.parameters.items()
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == motion.n_frames
        and (np.issubdtype(v.dtype, np.number) or v.dtype == bool)
    }


def other_parameters(motion: MotionResult) -> dict[str, Any]:
    per_frame = per_frame_parameters(motion)
    return {k: v for k, v in motion.parameters.items() if k not in per_frame}


def _parameter_columns(name: str, shape: tuple[int, ...]) -> list[str]:
    return [f"{name}[{','.join(map(str, i))}]" if i else name for i in np.ndindex(*shape)]


def quality_table(motion: MotionResult, provenance: dict[str, Any]) -> pa.Table:
    """One row per frame: how well the solved skeleton fits the markers.

    The contract's columns are metres on the position grid. Per-frame arrays among the
    motion's parameters (for example the hip displacement vectors, ``(F, 2, 3)``)
    follow, one column per element, named ``name[i,k]``, floats as float32 (on the
    position grid when :data:`METRE_PARAMETERS` says they are metres, else the nearest
    float32); metadata ``per_frame_parameters`` gives their shapes and original dtypes.
    """
    frame, time = _frame_time(motion.n_frames, 1, motion.rate)
    hip, shoulder = motion.hip_displacement, motion.shoulder_displacement
    step = RESOLUTION["position_m"]
    columns = [frame, time] + [
        on_grid(c, step)
        for c in (motion.marker_rms, motion.bone_length_deviation, hip[:, 0], hip[:, 1], shoulder[:, 0], shoulder[:, 1])
    ]
    fields = list(QUALITY)
    layout = {}
    for name, values in per_frame_parameters(motion).items():
        flat = values.reshape(motion.n_frames, int(np.prod(values.shape[1:], dtype=np.int64)))
        if np.issubdtype(flat.dtype, np.floating):
            flat = on_grid(flat, step) if name in METRE_PARAMETERS else flat.astype(np.float32)
        names = _parameter_columns(name, values.shape[1:])
        layout[name] = {"shape": list(values.shape[1:]), "dtype": values.dtype.str, "columns": names}
        for k, column in enumerate(names):
            array = pa.array(np.ascontiguousarray(flat[:, k]))
            columns.append(array)
            fields.append(pa.field(column, array.type))
    meta = _metadata("quality", motion.rate, motion.first_frame, provenance, per_frame_parameters=json.dumps(layout))
    schema = pa.schema(fields, metadata=meta)
    return described(
        pa.Table.from_arrays([c if isinstance(c, pa.Array) else np.asarray(c) for c in columns], schema=schema))


# -- files --------------------------------------------------------------------------
def write_parquet(
    table: pa.Table,
    sink: Any,
    *,
    compression_level: int = COMPRESSION_LEVEL,
    byte_stream_split: bool = True,
    decimal_encoding: str | None = "DELTA_BINARY_PACKED",
    store_schema: bool = True,
) -> None:
    """Write ``table`` to ``sink`` (a path or a writable binary file) as the archive does:
    zstd, dictionary names, byte-stream-split floats, delta-coded ``frame``, and the
    schema's metadata as the file's key-value metadata. The keywords exist to measure
    the alternatives (``bench/bench_exports.py``): decimal columns, which the archive
    does not write, go as INT32/INT64 in ``decimal_encoding`` (None: the writer's
    default); ``store_schema`` False leaves out the serialised Arrow schema."""
    names = set(table.column_names)
    # Byte-stream-split puts each float's exponent bytes side by side, where the smooth
    # series of a point or joint repeat them; frame counts up, which deltas code in bits.
    encodings = {
        f.name: "BYTE_STREAM_SPLIT" for f in table.schema if byte_stream_split and pa.types.is_floating(f.type)
    }
    if decimal_encoding:
        encodings |= {f.name: decimal_encoding for f in table.schema if pa.types.is_decimal(f.type)}
    if "frame" in names:
        encodings["frame"] = "DELTA_BINARY_PACKED"
    # With the serialised Arrow schema (ARROW:schema) the metadata stays on it, so that
    # Arrow and pandas readers see it as the table's own (``pq.read_table(...).schema
    # .metadata``, ``pd.read_parquet(...).attrs``); the writer copies it into the
    # footer's key-value metadata, which every other Parquet reader sees. Without that
    # schema, the footer is its one place. The solver's parameters, no description of
    # a column and the bulk of a joints file's metadata, stay in the footer only, not
    # twice more (the serialised schema is base64).
    metadata = table.schema.metadata or {}
    footer_only = {k: v for k, v in metadata.items() if k.decode() in FOOTER_ONLY_KEYS or not store_schema}
    table = table.replace_schema_metadata({k: v for k, v in metadata.items() if k not in footer_only} or None)
    with pq.ParquetWriter(
        sink,
        table.schema,
        compression=COMPRESSION,
        compression_level=compression_level,
        use_dictionary=[c for c in _DICTIONARY_COLUMNS if c in names],
        column_encoding=encodings,
        write_statistics=True,
        store_decimal_as_integer=True,
        store_schema=store_schema,
    ) as writer:
        writer.write_table(table)
        if footer_only:
            writer.add_key_value_metadata(footer_only)


def write_table(table: pa.Table, path: Path) -> Path:
    """Write one archive table to ``path`` (:func:`write_parquet`) through a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, ".parquet") as tmp:
        write_parquet(table, tmp)
    return path


def write_motion_archive(
    directory: Path,
    *,
    provenance: dict[str, Any],
    markers: MarkerSamples | None = None,
    motion: MotionResult | None = None,
) -> dict[str, Path]:
    """Write the tables that apply under ``directory``; returns ``{table: path}``.

    ``markers`` gives ``markers.parquet``; ``motion`` gives ``joints``, ``skeleton`` and
    ``quality``. The same provenance goes into every file.
    """
    directory = Path(directory)
    out: dict[str, Path] = {}
    if markers is not None:
        out["markers"] = write_table(markers_table(markers, provenance), directory / FILE_NAMES["markers"])
    if motion is not None:
        tables = {
            "joints": joints_table(motion, provenance),
            "skeleton": skeleton_table(motion.skeleton, provenance, motion.rate, motion.first_frame),
            "quality": quality_table(motion, provenance),
        }
        for name, table in tables.items():
            out[name] = write_table(table, directory / FILE_NAMES[name])
    return out


def read_file_metadata(path: Path) -> dict[str, str]:
    """The file-level key-value metadata of one archive file, as text."""
    return _text_metadata(pq.read_metadata(path))


def _text_metadata(meta: pq.FileMetaData) -> dict[str, str]:
    return {k.decode(): v.decode() for k, v in (meta.metadata or {}).items()}


def check_schema_version(meta: dict[str, str], path: Path) -> str:
    """The file's schema version; a ValueError when its major version is not one this
    reader knows (a newer minor only adds what this reader ignores)."""
    version = meta.get("schema_version", "")
    known = {v.split(".")[0] for v in READABLE_SCHEMA_VERSIONS}
    if version.split(".")[0] not in known:
        raise ValueError(f"{path}: schema version {version!r} is not readable "
                         f"(reads {', '.join(READABLE_SCHEMA_VERSIONS)})")
    return version


def _read_checked(path: Path) -> tuple[pa.Table, dict[str, str], str]:
    """One archive file's table, key-value metadata and checked schema version, its
    footer read once."""
    parquet = pq.ParquetFile(path)
    meta = _text_metadata(parquet.metadata)
    version = check_schema_version(meta, path)
    return parquet.read(), meta, version


def _name_indices(column: pa.ChunkedArray, names: list[str]) -> np.ndarray:
    lookup = {n: i for i, n in enumerate(names)}
    parts = []
    for chunk in column.chunks:
        if pa.types.is_dictionary(chunk.type):
            mapping = np.array([lookup[s] for s in chunk.dictionary.to_pylist()], dtype=np.int64)
            parts.append(mapping[chunk.indices.to_numpy(zero_copy_only=False)])
        else:
            parts.append(np.array([lookup[s] for s in chunk.to_pylist()], dtype=np.int64))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class _Cells:
    """Where each row of a table goes: its frame and name index, and whether the rows
    run in the writer's own order (name-major, frames in order), when a column is the
    ``(names, frames)`` grid as it stands."""

    frame: np.ndarray
    index: np.ndarray
    name_major: bool


def _grid(table: pa.Table, name_column: str, names: list[str], n_frames: int) -> _Cells:
    """Row -> (frame, name index), checking every cell of the grid appears exactly once."""
    frame = table.column("frame").to_numpy()
    index = _name_indices(table.column(name_column), names)
    n_cells = n_frames * len(names)
    message = f"{name_column} table does not hold exactly one row per frame and name"
    if len(frame) != n_cells or (len(frame) and not (frame.min() >= 0 and frame.max() < n_frames)):
        raise ValueError(message)
    cell = index * n_frames + frame.astype(np.int64)
    if not (np.bincount(cell, minlength=n_cells) == 1).all():
        raise ValueError(message)
    return _Cells(frame, index, bool(np.array_equal(cell, np.arange(n_cells))))


def _scatter(table: pa.Table, columns: list[str], where: _Cells, shape: tuple[int, int], dtype: Any) -> np.ndarray:
    out = np.empty((*shape, len(columns)), dtype=dtype)
    for k, c in enumerate(columns):
        values = table.column(c).to_numpy()
        if where.name_major:
            out[..., k] = values.reshape(shape[1], shape[0]).T
        else:
            out[where.frame, where.index, k] = values
    return out


def read_markers(path: Path) -> MarkerSamples:
    """``markers.parquet`` (any row order, float32 or 1.0.0's float64) back as
    :class:`~schemas.tables.MarkerSamples`, positions widened to float64."""
    table, meta, _ = _read_checked(path)
    labels = json.loads(meta["names"])
    n_frames = int(table.column("frame").to_numpy().max()) + 1 if table.num_rows else 0
    where = _grid(table, "point", labels, n_frames)
    shape = (n_frames, len(labels))
    return MarkerSamples(
        labels=tuple(labels),
        positions=_scatter(table, ["x", "y", "z"], where, shape, np.float64),
        origin=_scatter(table, ["origin"], where, shape, np.uint8)[..., 0],
        residuals=_scatter(table, ["residual"], where, shape, np.float32)[..., 0],
        rate=float(meta["rate"]),
        first_frame=int(meta["first_frame"]),
    )


def read_skeleton(path: Path) -> Skeleton:
    """``skeleton.parquet`` back as :class:`~schemas.motion.Skeleton`."""
    table, meta, _ = _read_checked(path)
    names = [str(s) for s in table.column("joint").to_pylist()]
    parents = np.array([-1 if p is None else names.index(p) for p in table.column("parent").to_pylist()],
                       dtype=np.int64)
    offsets = np.stack([table.column(c).to_numpy() for c in ("offset_x", "offset_y", "offset_z")], axis=1)
    return Skeleton(
        joint_names=tuple(names),
        parents=parents,
        rotation_orders=tuple(str(s) for s in table.column("rotation_order").to_pylist()),
        offsets=np.ascontiguousarray(offsets, dtype=np.float64),
        segment_lengths=table.column("segment_length").to_numpy().astype(np.float64),
        markerset=meta.get("markerset", ""),
    )


def rest_offsets_restored(local_translations: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``(F, J, 3)`` stored translations with each joint that never left its rest offset
    (every solved frame on the grid point nearest ``offsets[j]``) given back the float64
    offset itself, so that fixed joints read back exactly and only those that move in
    their socket differ from the skeleton (as the BVH and glTF writers test for).
    Such a joint then errs by at most one grid step; NaN frames stay NaN."""
    out = np.array(local_translations, dtype=np.float64)
    if not out.size:
        return out
    rest = on_grid(offsets, RESOLUTION["position_m"]).astype(np.float64)
    finite = np.isfinite(out).all(axis=2)
    at_rest = ((out == rest[None]).all(axis=2) | ~finite).all(axis=0)
    for j in np.flatnonzero(at_rest):
        out[finite[:, j], j] = offsets[j]
    return out


def read_motion(directory: Path) -> MotionResult:
    """``joints``, ``skeleton`` and ``quality`` back as :class:`~schemas.motion.MotionResult`.

    ``root_translation`` comes back as the root's world position, which FK makes it.
    """
    directory = Path(directory)
    skeleton = read_skeleton(directory / FILE_NAMES["skeleton"])
    joints_path = directory / FILE_NAMES["joints"]
    joints, meta, version = _read_checked(joints_path)
    names = list(skeleton.joint_names)
    quality_path = directory / FILE_NAMES["quality"]
    quality, quality_meta, quality_version = _read_checked(quality_path)
    if quality_version != version:
        raise ValueError(
            f"{quality_path}: schema version {quality_meta['schema_version']} differs from "
            f"{joints_path.name}'s {version}: the tables are not from one export"
        )
    n_frames = quality.num_rows
    where = _grid(joints, "joint", names, n_frames)
    shape = (n_frames, len(names))
    local_t = _scatter(joints, ["tx", "ty", "tz"], where, shape, np.float64)
    if int(version.split(".")[0]) >= 2:
        local_t = rest_offsets_restored(local_t, skeleton.offsets)
    world = _scatter(joints, ["x", "y", "z"], where, shape, np.float64)
    q = {c: quality.column(c).to_numpy() for c in quality.column_names}
    parameters = json.loads(meta.get("motion_parameters", "{}"))
    layout = json.loads(quality_meta.get("per_frame_parameters", "{}"))
    for name, spec in layout.items():
        stacked = np.stack([q[c] for c in spec["columns"]], axis=1) if spec["columns"] else np.zeros((n_frames, 0))
        parameters[name] = stacked.reshape(n_frames, *spec["shape"]).astype(np.dtype(spec["dtype"]))
    return MotionResult(
        skeleton=skeleton,
        rate=float(meta["rate"]),
        first_frame=int(meta["first_frame"]),
        root_translation=np.ascontiguousarray(world[:, 0]),
        local_rotations=_scatter(joints, ["qx", "qy", "qz", "qw"], where, shape, np.float64),
        local_translations=local_t,
        world_positions=world,
        euler_deg=_scatter(joints, ["e1", "e2", "e3"], where, shape, np.float64),
        euler_singular=_scatter(joints, ["euler_singular"], where, shape, bool)[..., 0],
        joint_origin=_scatter(joints, ["origin"], where, shape, np.uint8)[..., 0],
        hip_displacement=np.stack([q["hip_displacement_left"], q["hip_displacement_right"]], axis=1).astype(np.float64),
        shoulder_displacement=np.stack(
            [q["shoulder_displacement_left"], q["shoulder_displacement_right"]], axis=1
        ).astype(np.float64),
        marker_rms=q["marker_rms"].astype(np.float64),
        bone_length_deviation=q["bone_length_deviation"].astype(np.float64),
        parameters=parameters,
    )


def read_motion_archive(directory: Path) -> MotionArchive:
    """Every table present under ``directory``, as carriers, with the stored provenance."""
    directory = Path(directory)
    present = {name: directory / file for name, file in FILE_NAMES.items() if (directory / file).is_file()}
    if not present:
        raise FileNotFoundError(f"no archive tables under {directory}")
    meta = read_file_metadata(next(iter(present.values())))
    markers = read_markers(present["markers"]) if "markers" in present else None
    motion = read_motion(directory) if "joints" in present else None
    return MotionArchive(
        markers=markers,
        motion=motion,
        provenance=json.loads(meta["provenance"]),
        schema_version=meta["schema_version"],
    )
