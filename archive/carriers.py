"""On-disk form of the carriers passed between stages.

A carrier (a dataclass named in ``schemas.carrier_types``: Capture,
SkeletonCalibration, MotionResult, or a plain mapping of fields) is written as two
files of documented formats, format 3:

``<name>.json``
    ``{"carrier_format": 3, "arrays_file": "<name>.arrays.parquet", "arrays": [names,
    in row order], "content": ...}``. In ``content`` each structure is
    ``{"__type__": "<type name>", "fields": {...}}`` (the type names of
    ``schemas.carrier_types``, never a Python class path), each array
    ``{"__array__": "<name>"}``, each tuple ``{"__tuple__": [...]}`` and each
    non-finite float ``{"__float__": "nan" | "inf" | "-inf"}``; anything else is plain
    JSON.
``<name>.arrays.parquet``
    One row per array, in the order of ``arrays``: ``name`` (string), ``dtype``
    (string, the numpy name: bool, int8 ... int64, uint8 ... uint64, float16, float32,
    float64), ``shape`` (list of int64; empty for a 0-d array) and ``values`` (binary):
    the array's elements as raw bytes, little-endian, in row-major (C) order, each of
    the dtype's width (integers two's complement, floats IEEE 754, bool one byte, 0 or
    1), so the values hold the product of ``shape`` times that width bytes. An array of
    more than 256 MiB (``PART_BYTES``) spans consecutive rows of the same name, dtype
    and shape, its bytes split in order; join the rows' values. Exact: the bytes are
    the arrays' own, NaN payloads and -0.0 included. The file states the same in its
    footer (the Arrow schema's metadata ``description``, ``byte_order``,
    ``value_order``). Uncompressed, no dictionaries or statistics on ``values``; arrays
    are gathered into row groups of about 1 MiB (``ROW_GROUP_BYTES``), a larger array
    alone in its own, so that a reader of one large array reads only its bytes.

Why raw bytes (format 3) rather than a Parquet list of values (format 2), measured on
the 12 carriers of a generated session (a static and two dynamic 12 s trials, dense72 at
120 Hz: 84 arrays, 25 MB), writing and then reading every arrays file, in one process
(pyarrow 26): format 2 (a list column per dtype, snappy, one row group per array) took
205 ms, this layout 70 ms (0.34). Reading is a copy of each value's bytes, where a list
column decodes its levels element by element. The others measured: list columns
uncompressed 151 ms or lz4 201 ms; one fixed-size-list column per array 120 ms; binary
values with snappy 134 ms or lz4 112 ms (zstd, a row group per array: 158 ms); binary
values a row group per array 87 ms (each row group costs the writer and the reader more
than a small array's values) or all in one 77 ms (and a reader of one array then reads
all). Compression would save a quarter of the carriers' size (18.6 MB against 24.8 MB)
at one and a half to two times the time; uncompressed, a 12 s trial's derived version is
a tenth larger than in format 2 (25.1 MB against 22.7 MB). Page checksums were left out:
they doubled the write and read time, and a derived version's bytes are checked by its
bag's sha256 manifest. Through :func:`save_carrier` and :func:`load_carrier` (JSON and
the file system's sync and rename included), the same carriers save in 0.6 and load in
0.3 of format 2's time, and a stage reading a capture's positions and origin
(:func:`load_fields`) in 0.34.

Carriers of format 2 (``<name>.arrays.parquet`` of one row and one row group per
array: ``name``, ``dtype``, ``shape`` and the values flattened in row-major order in
the one column ``values_<dtype>``, a list of that type, that is not null) and of format
1 (``<name>.npz`` beside a ``<name>.json`` naming Python classes under
``__dataclass__``) are still read; format 1 through ``schemas.carrier_types``'s map of
the class paths it holds; nothing is imported by its path. Stages hand each other the
directory and the arrays' sha256, never the arrays themselves.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from archive.store import atomic_path, write_json_atomic
from schemas.capture import Capture
from schemas.carrier_types import CARRIER_TYPES, LEGACY_CLASS_PATHS, TYPE_NAMES

CARRIER_FORMAT: Final = 3
# The formats load_carrier reads: 1 (.npz), 2 (list columns) and 3 (raw bytes).
READABLE_FORMATS: Final = (1, 2, 3)
ARRAYS_SUFFIX: Final = ".arrays.parquet"
LEGACY_ARRAYS_SUFFIX: Final = ".npz"
# A row's values are at most this many bytes: Parquet holds a binary value's length
# in 32 bits, and a reader of such a file need not hold a value of gigabytes at once.
PART_BYTES: Final = 1 << 28
# About this many bytes of values per row group (module docstring).
ROW_GROUP_BYTES: Final = 1 << 20
ARRAYS_SCHEMA: Final = pa.schema(
    [pa.field("name", pa.string(), nullable=False), pa.field("dtype", pa.string(), nullable=False),
     pa.field("shape", pa.list_(pa.int64()), nullable=False),
     pa.field("values", pa.large_binary(), nullable=False, metadata={
         b"description": b"the array's elements as raw bytes: little-endian, row-major (C) order, each of the "
                         b"width of dtype (integers two's complement, floats IEEE 754, bool one byte 0 or 1)"})],
    metadata={
        b"description": b"mocap-archive carrier arrays, format 3: one row per array (name, numpy dtype name, "
                        b"shape, values); the values are the array's bytes, little-endian, in row-major (C) "
                        b"order, the product of shape times the dtype's width of them; an array of more than "
                        b"2**28 bytes spans consecutive rows of the same name, its bytes split in order",
        b"carrier_format": b"3", b"byte_order": b"little", b"value_order": b"row-major (C)"})


class CarrierError(ValueError):
    """A carrier file that cannot be read as one: named with the reason."""


def carrier_files(name: str) -> tuple[str, str]:
    """The two files a carrier called ``name`` is written as (arrays, then JSON)."""
    return f"{name}{ARRAYS_SUFFIX}", f"{name}.json"


def has_carrier(directory: Path, name: str) -> bool:
    """Whether ``directory`` holds a carrier ``name`` of either format."""
    return (directory / f"{name}.json").is_file() and (
        (directory / f"{name}{ARRAYS_SUFFIX}").is_file() or (directory / f"{name}{LEGACY_ARRAYS_SUFFIX}").is_file())


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _encode(value: Any, arrays: dict[str, np.ndarray], path: str) -> Any:
    if isinstance(value, np.ndarray):
        arrays[path] = value
        return {"__array__": path}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        type_name = TYPE_NAMES.get(type(value))
        if type_name is None:
            raise TypeError(f"{type(value).__name__} has no carrier type name (schemas/carrier_types.py)")
        return {"__type__": type_name, "fields": {
            f.name: _encode(getattr(value, f.name), arrays, _join(path, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): _encode(v, arrays, _join(path, str(k))) for k, v in value.items()}
    if isinstance(value, np.generic):
        return _encode(value.item(), arrays, path)
    if isinstance(value, float) and not math.isfinite(value):
        return {"__float__": repr(value)}
    return value


def _decode(value: Any, arrays: Any, source: Path) -> Any:
    if isinstance(value, dict):
        if "__array__" in value:
            return arrays[value["__array__"]]
        if "__float__" in value:
            return float(value["__float__"])
        if "__tuple__" in value:
            return tuple(_decode(v, arrays, source) for v in value["__tuple__"])
        if "__type__" in value or "__dataclass__" in value:
            cls = _carrier_type(value, source)
            return cls(**{k: _decode(v, arrays, source) for k, v in value["fields"].items()})
        return {k: _decode(v, arrays, source) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, arrays, source) for v in value]
    return value


def _carrier_type(value: dict[str, Any], source: Path) -> type:
    name = value.get("__type__")
    if name is None:  # format 1: a class path, mapped, never imported
        path = value["__dataclass__"]
        name = LEGACY_CLASS_PATHS.get(path)
        if name is None:
            raise CarrierError(f"{source}: names the class {path!r}, which no carrier type maps")
    cls = CARRIER_TYPES.get(name)
    if cls is None:
        raise CarrierError(f"{source}: unknown carrier type {name!r}")
    return cls


def _little_endian_bytes(name: str, array: np.ndarray) -> np.ndarray:
    """``array``'s elements as the bytes format 3 stores: uint8, row-major (C) order,
    little-endian."""
    if array.dtype.byteorder == ">" or array.dtype.kind not in "biuf":
        raise TypeError(f"array {name}: dtype {array.dtype} is not stored in a carrier")
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return little.reshape(-1).view(np.uint8)


def _arrays_rows(arrays: dict[str, np.ndarray]) -> list[tuple[str, str, list[int], np.ndarray]]:
    """The rows of a format-3 arrays file: name, dtype, shape and the bytes of one part."""
    rows = []
    for name, array in arrays.items():
        data = _little_endian_bytes(name, array)
        shape = list(array.shape)
        rows += [(name, array.dtype.name, shape, data[at:at + PART_BYTES])
                 for at in range(0, max(len(data), 1), PART_BYTES)]
    return rows


def _row_groups(rows: list[tuple[str, str, list[int], np.ndarray]]) -> list[list[int]]:
    """Consecutive rows gathered into row groups of about ``ROW_GROUP_BYTES``: a new
    group starts before a row that would take a non-empty one past it."""
    groups: list[list[int]] = []
    size = 0
    for i, row in enumerate(rows):
        if not groups or size + len(row[3]) > ROW_GROUP_BYTES:
            groups.append([])
            size = 0
        groups[-1].append(i)
        size += len(row[3])
    return groups


def _group_table(rows: list[tuple[str, str, list[int], np.ndarray]]) -> pa.Table:
    """One row group's rows as a table of the format-3 schema; the values are not
    copied into a Python object on the way."""
    parts = [row[3] for row in rows]
    offsets = np.zeros(len(parts) + 1, dtype=np.int64)
    np.cumsum([len(p) for p in parts], out=offsets[1:])
    data = parts[0] if len(parts) == 1 else np.concatenate(parts)
    values = pa.LargeBinaryArray.from_buffers(pa.large_binary(), len(parts),
                                              [None, pa.py_buffer(offsets), pa.py_buffer(data)])
    return pa.Table.from_arrays([pa.array([r[0] for r in rows], pa.string()),
                                 pa.array([r[1] for r in rows], pa.string()),
                                 pa.array([r[2] for r in rows], pa.list_(pa.int64())), values], schema=ARRAYS_SCHEMA)


def _write_arrays(arrays: dict[str, np.ndarray], path: Path) -> None:
    rows = _arrays_rows(arrays)
    # Uncompressed: for these float arrays compression saves a quarter of the bytes at
    # three times the time (module docstring). Dictionaries and statistics only on the
    # small columns: min/max of a values cell would copy it into the footer.
    with pq.ParquetWriter(path, ARRAYS_SCHEMA, compression="none", use_dictionary=["name", "dtype"],
                          write_statistics=["name", "dtype"]) as writer:
        for group in _row_groups(rows):
            writer.write_table(_group_table([rows[i] for i in group]), row_group_size=len(group))


def _read_parquet(path: Path, read: Callable[[pq.ParquetFile], Any]) -> Any:
    """``read`` of the Parquet file at ``path``; a file Parquet cannot read is a
    CarrierError naming it (a missing one stays FileNotFoundError)."""
    try:
        return read(pq.ParquetFile(path))
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise CarrierError(f"{path}: not a readable carrier arrays file ({exc})") from exc


def _array_of_rows(path: Path, name: str, dtype_name: str, shape: list[int], parts: list[Any]) -> np.ndarray:
    """The array held by the format-3 rows of one name: their values' bytes joined,
    as ``dtype_name`` little-endian, reshaped to ``shape``; a fresh, writable copy."""
    try:
        dtype = np.dtype(dtype_name)
    except TypeError as exc:
        raise CarrierError(f"{path}: array {name!r} has the unknown dtype {dtype_name!r}") from exc
    if dtype.kind not in "biuf" or dtype.name != dtype_name:
        raise CarrierError(f"{path}: array {name!r} has the dtype {dtype_name!r}, which no carrier holds")
    if any(p is None for p in parts):
        raise CarrierError(f"{path}: array {name!r} has no values")
    if not isinstance(shape, list) or any(not isinstance(n, int) or n < 0 for n in shape):
        raise CarrierError(f"{path}: array {name!r} has the shape {shape!r}, not a list of sizes")
    expected = math.prod(shape) * dtype.itemsize
    held = sum(p.size for p in parts)
    if held != expected:
        raise CarrierError(f"{path}: array {name!r} holds {held} bytes, "
                           f"not the {expected} of {dtype_name} {tuple(shape)}")
    # One copy, so that stages may write into what they read, as they could with .npz
    # arrays; joined as bytes, since a part need not end on an element.
    flat = np.concatenate([np.frombuffer(p, dtype=np.uint8) for p in parts]).view(dtype.newbyteorder("<"))
    return flat.astype(dtype, copy=False).reshape(shape)


def _binary_values(chunk: pa.Array) -> list[pa.Buffer | None]:
    """Each value of a binary array as a slice of its data buffer, None where null: no
    copy, where a scalar's ``as_buffer`` copies its bytes."""
    if chunk.null_count:
        return [None if not v.is_valid else v.as_buffer() for v in chunk]
    # A file that another tool rewrote without the Arrow schema reads as binary, of
    # 32-bit offsets.
    offset_type = np.int64 if pa.types.is_large_binary(chunk.type) else np.int32
    _, offsets_buffer, data = chunk.buffers()
    offsets = np.frombuffer(offsets_buffer, dtype=offset_type)[chunk.offset:chunk.offset + len(chunk) + 1].tolist()
    if data is None:  # every value empty
        return [pa.py_buffer(b"") for _ in range(len(chunk))]
    return [data.slice(start, end - start) for start, end in itertools.pairwise(offsets)]


def _arrays_of_table(path: Path, table: pa.Table) -> dict[str, np.ndarray]:
    """Every array held by rows of a format-3 arrays table, by name."""
    names = table.column("name").to_pylist()
    dtypes = table.column("dtype").to_pylist()
    shapes = table.column("shape").to_pylist()
    values_type = table.schema.field("values").type
    if not (pa.types.is_large_binary(values_type) or pa.types.is_binary(values_type)):
        raise CarrierError(f"{path}: the values column is {values_type}, not binary")
    values = [part for chunk in table.column("values").chunks for part in _binary_values(chunk)]
    out: dict[str, np.ndarray] = {}
    start = 0
    for i in range(1, len(names) + 1):
        if i == len(names) or names[i] != names[start]:
            if names[start] in out:
                raise CarrierError(f"{path}: array {names[start]!r} is in rows that do not follow each other")
            out[names[start]] = _array_of_rows(path, names[start], dtypes[start], shapes[start], values[start:i])
            start = i
    return out


def save_carrier(carrier: Any, directory: Path, name: str) -> None:
    """Write a carrier under ``directory`` (format 3): ``<name>.json`` and its arrays file.

    No hash is taken here: the bag's manifest hashes every file once it is packaged."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    content = _encode(carrier, arrays, "")
    arrays_file, json_file = carrier_files(name)
    with atomic_path(directory / arrays_file, ARRAYS_SUFFIX) as tmp:
        _write_arrays(arrays, tmp)
    # One line: a carrier is read back by the next stage, not by people, and its
    # encoding was a tenth of a trial's JSON time when indented.
    write_json_atomic(directory / json_file, {"carrier_format": CARRIER_FORMAT, "arrays_file": arrays_file,
                                              "arrays": list(arrays), "content": content}, indent=None)


class _ArraysOnDemand:
    """The arrays of one carrier, each read when first asked for; the file is opened
    only if one is."""

    def __init__(self, directory: Path, name: str, stored: dict[str, Any]) -> None:
        self.format = stored.get("carrier_format", 1)
        self.path = directory / (f"{name}{LEGACY_ARRAYS_SUFFIX}" if self.format == 1 else stored["arrays_file"])
        self.names: list[str] = stored.get("arrays", [])
        self.file: Any = None
        self.table: pa.Table | None = None  # format 2, read whole
        self.arrays: dict[str, np.ndarray] = {}  # format 3, read
        self.groups: dict[str, list[int]] | None = None  # format 3: each name's row groups

    def read_all(self) -> None:
        """Read every array at once (for a reader that wants them all): one read of the
        file is several times faster than a read a row group."""
        if self.format == 1 or not self.names:
            return
        table = _read_parquet(self.path, lambda f: f.read(use_threads=False))
        if self.format == 2:
            self.table = table
        else:
            self.arrays = _arrays_of_table(self.path, table)

    def __getitem__(self, key: str) -> np.ndarray:
        if self.format == 1:
            if self.file is None:
                self.file = np.load(self.path)
            return self.file[key]
        if self.format == 2:
            return self._format_2(key)
        if key not in self.arrays:
            self._read_format_3(key)
        # Given away, not kept: each caller may write into what it gets, and the reader
        # holds no second copy of a carrier's arrays.
        return self.arrays.pop(key)

    def _read_format_3(self, key: str) -> None:
        """Read only the row groups that hold ``key`` (what load_fields pays)."""
        if self.groups is None:
            self.groups = {}
            metadata, names = _read_parquet(self.path, lambda f: (
                f.metadata, f.read(columns=["name"], use_threads=False).column("name").to_pylist()))
            row = 0
            for group in range(metadata.num_row_groups):
                end = row + metadata.row_group(group).num_rows
                for name in dict.fromkeys(names[row:end]):
                    self.groups.setdefault(name, []).append(group)
                row = end
        if key not in self.groups:
            raise CarrierError(f"{self.path}: holds no array {key!r}")
        table = _read_parquet(self.path, lambda f: f.read_row_groups(self.groups[key], use_threads=False))
        rows = [i for i, name in enumerate(table.column("name").to_pylist()) if name == key]
        self.arrays[key] = _arrays_of_table(self.path, table.take(rows))[key]

    def _format_2(self, key: str) -> np.ndarray:
        if key not in self.names:
            raise CarrierError(f"{self.path}: holds no array {key!r}")
        if self.table is not None:
            row = self.table.slice(self.names.index(key), 1)
        else:
            row = _read_parquet(self.path, lambda f: f.read_row_group(self.names.index(key), use_threads=False))
        try:
            dtype = np.dtype(row.column("dtype")[0].as_py())
            shape = tuple(row.column("shape")[0].as_py())
            column = row.column(f"values_{dtype.name}")
            values = (column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()).flatten()
            # A copy: stages may write into what they read, as they could with .npz arrays.
            return np.array(values.to_numpy(zero_copy_only=False), dtype=dtype).reshape(shape)
        except (pa.ArrowException, KeyError, TypeError, ValueError) as exc:
            raise CarrierError(f"{self.path}: array {key!r} cannot be read ({exc})") from exc

    def close(self) -> None:
        if self.file is not None and self.format == 1:
            self.file.close()


def _stored(directory: Path, name: str) -> tuple[dict[str, Any], Any]:
    """The carrier's JSON and its content, for any format it reads."""
    path = directory / f"{name}.json"
    try:
        stored = json.loads(path.read_text())
    except ValueError as exc:
        raise CarrierError(f"{path}: not a carrier ({exc})") from exc
    if isinstance(stored, dict) and "carrier_format" in stored:
        if stored["carrier_format"] not in READABLE_FORMATS[1:]:
            raise CarrierError(f"{path}: carrier format {stored['carrier_format']!r} is not readable "
                               f"(reads {', '.join(map(str, READABLE_FORMATS))})")
        return stored, stored["content"]
    return {}, stored  # format 1: the content itself


def load_carrier(directory: Path, name: str) -> Any:
    """Read a carrier written by :func:`save_carrier`, or one of format 1 or 2."""
    stored, content = _stored(directory, name)
    arrays = _ArraysOnDemand(directory, name, stored)
    arrays.read_all()
    try:
        return _decode(content, arrays, directory / f"{name}.json")
    finally:
        arrays.close()


def load_fields(directory: Path, name: str, fields: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """Some top-level fields of a dataclass carrier, without building the carrier.

    Reads ``<name>.json`` and only the arrays those fields hold (none at all for fields
    such as a capture's rate or labels): what a stage that needs a few fields of a
    large carrier pays instead of the whole. The values are the ones
    :func:`load_carrier` would give the carrier; the carrier's own checks
    (``__post_init__``) are not run. A KeyError names a field the carrier lacks.
    """
    stored, content = _stored(directory, name)
    if not isinstance(content, dict) or not ("__type__" in content or "__dataclass__" in content):
        raise TypeError(f"{directory / name}.json holds no dataclass carrier")
    arrays = _ArraysOnDemand(directory, name, stored)
    try:
        return {f: _decode(content["fields"][f], arrays, directory / f"{name}.json") for f in fields}
    finally:
        arrays.close()


def save_capture(capture: Capture, directory: Path, name: str = "capture") -> None:
    """Write a :class:`Capture` under ``directory``."""
    save_carrier(capture, directory, name)


def load_capture(directory: Path, name: str = "capture") -> Capture:
    """Read a :class:`Capture` written by :func:`save_capture`."""
    capture = load_carrier(directory, name)
    if not isinstance(capture, Capture):
        raise TypeError(f"{directory / name}.json holds {type(capture).__name__}, not a Capture")
    return capture
