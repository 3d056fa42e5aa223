"""On-disk form of the carriers passed between stages.

A carrier (a dataclass named in ``schemas.carrier_types``: Capture,
SkeletonCalibration, MotionResult, or a plain mapping of fields) is written as two
files of documented formats, format 2:

``<name>.json``
    ``{"carrier_format": 2, "arrays_file": "<name>.arrays.parquet", "arrays": [names,
    in row order], "content": ...}``. In ``content`` each structure is
    ``{"__type__": "<type name>", "fields": {...}}`` (the type names of
    ``schemas.carrier_types``, never a Python class path), each array
    ``{"__array__": "<name>"}``, each tuple ``{"__tuple__": [...]}`` and each
    non-finite float ``{"__float__": "nan" | "inf" | "-inf"}``; anything else is plain
    JSON.
``<name>.arrays.parquet``
    One row (and one row group) per array: ``name`` (string), ``dtype`` (string, the
    numpy name: float64, float32, int64, uint8, bool ...), ``shape`` (list of int64)
    and the values, flattened in row-major (C) order, in the one column
    ``values_<dtype>`` (a list of that type) that is not null. Exact: the values are
    the arrays' own, NaN included.

Carriers of format 1 (``<name>.npz`` beside a ``<name>.json`` naming Python classes
under ``__dataclass__``) are still read, through ``schemas.carrier_types``'s map of the
class paths they hold; nothing is imported by its path. Stages hand each other the
directory and the arrays' sha256, never the arrays themselves.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from archive.store import atomic_path, write_json_atomic
from schemas.capture import Capture
from schemas.carrier_types import CARRIER_TYPES, LEGACY_CLASS_PATHS, TYPE_NAMES

CARRIER_FORMAT: Final = 2
ARRAYS_SUFFIX: Final = ".arrays.parquet"
LEGACY_ARRAYS_SUFFIX: Final = ".npz"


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


def _arrays_table(arrays: dict[str, np.ndarray]) -> pa.Table:
    dtypes = sorted({a.dtype.name for a in arrays.values()})
    columns: dict[str, list[Any]] = {"name": [], "dtype": [], "shape": [], **{f"values_{d}": [] for d in dtypes}}
    for name, array in arrays.items():
        if array.dtype.byteorder == ">" or array.dtype.kind not in "biuf":
            raise TypeError(f"array {name}: dtype {array.dtype} is not stored in a carrier")
        columns["name"].append(name)
        columns["dtype"].append(array.dtype.name)
        columns["shape"].append(list(array.shape))
        flat = pa.array(np.ascontiguousarray(array).reshape(-1), type=pa.from_numpy_dtype(array.dtype))
        for d in dtypes:
            columns[f"values_{d}"].append(flat if d == array.dtype.name else None)
    fields = [pa.field("name", pa.string()), pa.field("dtype", pa.string()), pa.field("shape", pa.list_(pa.int64()))]
    data: list[pa.Array] = [pa.array(columns["name"], pa.string()), pa.array(columns["dtype"], pa.string()),
                            pa.array(columns["shape"], pa.list_(pa.int64()))]
    for d in dtypes:
        value_type = pa.from_numpy_dtype(np.dtype(d))
        fields.append(pa.field(f"values_{d}", pa.list_(value_type)))
        data.append(_list_array(columns[f"values_{d}"], value_type))
    return pa.Table.from_arrays(data, schema=pa.schema(fields, metadata={
        b"description": b"mocap-archive carrier arrays: one row per array; values flattened in row-major order "
                        b"in the column values_<dtype>; reshape by shape"}))


def _list_array(items: list[pa.Array | None], value_type: pa.DataType) -> pa.Array:
    """A list column from per-row value arrays (None for a null row), without
    converting the values to Python."""
    offsets, mask, pieces, at = [0], [], [], 0
    for item in items:
        mask.append(item is None)
        if item is not None:
            pieces.append(item)
            at += len(item)
        offsets.append(at)
    values = pa.concat_arrays(pieces) if pieces else pa.array([], type=value_type)
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values, mask=pa.array(mask, pa.bool_()))


def save_carrier(carrier: Any, directory: Path, name: str) -> None:
    """Write a carrier under ``directory`` (format 2): ``<name>.json`` and its arrays file.

    No hash is taken here: the bag's manifest hashes every file once it is packaged."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    content = _encode(carrier, arrays, "")
    arrays_file, json_file = carrier_files(name)
    with atomic_path(directory / arrays_file, ARRAYS_SUFFIX) as tmp:
        # One row group per array, so that a reader wanting one array reads only it.
        # Snappy, no dictionaries and no statistics on the values: within a few ms of an
        # uncompressed .npz, and a third smaller for captures with gaps.
        pq.write_table(_arrays_table(arrays), tmp, row_group_size=1, compression="snappy",
                       use_dictionary=["name", "dtype"], write_statistics=["name", "dtype"])
    # One line: a carrier is read back by the next stage, not by people, and its
    # encoding was a tenth of a trial's JSON time when indented.
    write_json_atomic(directory / json_file, {"carrier_format": CARRIER_FORMAT, "arrays_file": arrays_file,
                                              "arrays": list(arrays), "content": content}, indent=None)


class _ArraysOnDemand:
    """The arrays of one carrier, each read when first asked for; the file is opened
    only if one is."""

    def __init__(self, directory: Path, name: str, stored: dict[str, Any]) -> None:
        self.legacy = "carrier_format" not in stored
        self.path = directory / (f"{name}{LEGACY_ARRAYS_SUFFIX}" if self.legacy else stored["arrays_file"])
        self.rows = {} if self.legacy else {n: i for i, n in enumerate(stored["arrays"])}
        self.file: Any = None
        self.table: pa.Table | None = None

    def read_all(self) -> None:
        """Read every array's row at once (for a reader that wants them all): one read
        of the file decodes them several times faster than a read a row group."""
        if not self.legacy and self.rows:
            self.table = pq.ParquetFile(self.path).read(use_threads=False)

    def __getitem__(self, key: str) -> np.ndarray:
        if self.table is not None:
            row = self.table.slice(self.rows[key], 1)
        elif self.legacy:
            if self.file is None:
                self.file = np.load(self.path)
            return self.file[key]
        else:
            if self.file is None:
                self.file = pq.ParquetFile(self.path)
            row = self.file.read_row_group(self.rows[key], use_threads=False)
        dtype = np.dtype(row.column("dtype")[0].as_py())
        shape = tuple(row.column("shape")[0].as_py())
        column = row.column(f"values_{dtype.name}")
        values = (column.chunk(0) if column.num_chunks == 1 else column.combine_chunks()).flatten()
        # A copy: stages may write into what they read, as they could with .npz arrays.
        return np.array(values.to_numpy(zero_copy_only=False), dtype=dtype).reshape(shape)

    def close(self) -> None:
        if self.file is not None and self.legacy:
            self.file.close()


def _stored(directory: Path, name: str) -> tuple[dict[str, Any], Any]:
    """The carrier's JSON and its content, for either format."""
    path = directory / f"{name}.json"
    try:
        stored = json.loads(path.read_text())
    except ValueError as exc:
        raise CarrierError(f"{path}: not a carrier ({exc})") from exc
    if isinstance(stored, dict) and "carrier_format" in stored:
        if stored["carrier_format"] != CARRIER_FORMAT:
            raise CarrierError(f"{path}: carrier format {stored['carrier_format']!r} is not readable "
                               f"(reads 1 and {CARRIER_FORMAT})")
        return stored, stored["content"]
    return {}, stored  # format 1: the content itself


def load_carrier(directory: Path, name: str) -> Any:
    """Read a carrier written by :func:`save_carrier`, or one of format 1."""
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
