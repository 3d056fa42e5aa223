"""On-disk form of the in-memory carriers passed between stages.

A carrier (any frozen dataclass of the project: Capture, SkeletonCalibration,
MotionResult ...) is written as two files: ``<name>.npz`` holds every numpy array
(uncompressed, exact), ``<name>.json`` everything else, with each array replaced by
``{"__array__": key}``, each nested dataclass by ``{"__dataclass__": "module.Class",
"fields": {...}}`` and each tuple by ``{"__tuple__": [...]}`` and each non-finite float by
``{"__float__": "nan"}``. Stages hand each other
the directory and the arrays' sha256, never the arrays themselves.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from archive.store import write_json_atomic
from schemas.capture import Capture
from schemas.hashing import sha256_of_file

_ALLOWED_MODULES = ("schemas.", "tasks.")


def _encode(value: Any, arrays: dict[str, np.ndarray], path: str) -> Any:
    if isinstance(value, np.ndarray):
        arrays[path] = value
        return {"__array__": path}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        return {
            "__dataclass__": f"{cls.__module__}.{cls.__qualname__}",
            "fields": {
                f.name: _encode(getattr(value, f.name), arrays, f"{path}.{f.name}")
                for f in dataclasses.fields(value)
            },
        }
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): _encode(v, arrays, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, np.generic):
        return _encode(value.item(), arrays, path)
    if isinstance(value, float) and not math.isfinite(value):
        return {"__float__": repr(value)}
    return value


def _decode(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if "__array__" in value:
            return arrays[value["__array__"]]
        if "__float__" in value:
            return float(value["__float__"])
        if "__tuple__" in value:
            return tuple(_decode(v, arrays) for v in value["__tuple__"])
        if "__dataclass__" in value:
            qualified = value["__dataclass__"]
            if not qualified.startswith(_ALLOWED_MODULES):
                raise ValueError(f"refusing to build {qualified}: not a project carrier")
            module, _, name = qualified.rpartition(".")
            cls = getattr(importlib.import_module(module), name)
            return cls(**{k: _decode(v, arrays) for k, v in value["fields"].items()})
        return {k: _decode(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    return value


def save_carrier(carrier: Any, directory: Path, name: str) -> dict[str, str]:
    """Write a dataclass carrier under ``directory``; returns a reference (paths and hash)."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    encoded = _encode(carrier, arrays, "root")
    npz = directory / f"{name}.npz"
    tmp = directory / f".{name}.tmp.npz"
    np.savez(tmp, **arrays)
    tmp.replace(npz)
    # One line: a carrier is read back by the next stage, not by people, and its
    # encoding was a tenth of a trial's JSON time when indented.
    write_json_atomic(directory / f"{name}.json", encoded, indent=None)
    return {"dir": str(directory), "name": name, "arrays_sha256": sha256_of_file(npz)}


def load_carrier(directory: Path, name: str) -> Any:
    """Read a carrier written by :func:`save_carrier`."""
    encoded = json.loads((directory / f"{name}.json").read_text())
    with np.load(directory / f"{name}.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return _decode(encoded, arrays)


class _ArraysOnDemand:
    """The arrays of one ``.npz``, each read when first asked for; the file is opened
    only if one is."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.npz: Any = None

    def __getitem__(self, key: str) -> np.ndarray:
        if self.npz is None:
            self.npz = np.load(self.path)
        return self.npz[key]

    def close(self) -> None:
        if self.npz is not None:
            self.npz.close()


def load_fields(directory: Path, name: str, fields: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """Some top-level fields of a dataclass carrier, without building the carrier.

    Reads ``<name>.json`` and, from ``<name>.npz``, only the arrays those fields hold
    (none at all for fields such as a capture's rate or labels): what a stage that
    needs a few fields of a large carrier pays instead of the whole. The values are
    the ones :func:`load_carrier` would give the carrier; the carrier's own checks
    (``__post_init__``) are not run. A KeyError names a field the carrier lacks.
    """
    encoded = json.loads((directory / f"{name}.json").read_text())
    if not isinstance(encoded, dict) or "__dataclass__" not in encoded:
        raise TypeError(f"{directory / name}.json holds no dataclass carrier")
    stored = encoded["fields"]
    arrays = _ArraysOnDemand(directory / f"{name}.npz")
    try:
        return {f: _decode(stored[f], arrays) for f in fields}
    finally:
        arrays.close()


def save_capture(capture: Capture, directory: Path, name: str = "capture") -> dict[str, str]:
    """Write a :class:`Capture` under ``directory``."""
    return save_carrier(capture, directory, name)


def load_capture(directory: Path, name: str = "capture") -> Capture:
    """Read a :class:`Capture` written by :func:`save_capture`."""
    capture = load_carrier(directory, name)
    if not isinstance(capture, Capture):
        raise TypeError(f"{directory / name}.json holds {type(capture).__name__}, not a Capture")
    return capture
