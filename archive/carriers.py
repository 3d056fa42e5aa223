"""On-disk form of the in-memory carriers passed between stages.

A carrier is a directory: ``<name>.npz`` holds the arrays (uncompressed, exact float64),
``<name>.json`` everything else. Stages hand each other the directory's path and the
arrays' sha256, never the arrays themselves.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from archive.store import write_json_atomic
from schemas.capture import Capture
from schemas.hashing import sha256_of_file

_CAPTURE_ARRAYS = ("positions", "origin", "residuals", "analog")


def save_capture(capture: Capture, directory: Path, name: str = "capture") -> dict[str, str]:
    """Write ``capture`` under ``directory``; returns a reference (paths and hash)."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {k: getattr(capture, k) for k in _CAPTURE_ARRAYS if getattr(capture, k) is not None}
    npz = directory / f"{name}.npz"
    tmp = directory / f".{name}.tmp.npz"
    np.savez(tmp, **arrays)
    tmp.replace(npz)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(capture):
        if f.name in _CAPTURE_ARRAYS:
            continue
        value = getattr(capture, f.name)
        fields[f.name] = list(value) if isinstance(value, tuple) else value
    write_json_atomic(directory / f"{name}.json", fields)
    return {"dir": str(directory), "name": name, "arrays_sha256": sha256_of_file(npz)}


def load_capture(directory: Path, name: str = "capture") -> Capture:
    """Read a capture written by :func:`save_capture`."""
    fields = json.loads((directory / f"{name}.json").read_text())
    with np.load(directory / f"{name}.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for f in dataclasses.fields(Capture):
        if f.name in fields and isinstance(fields[f.name], list):
            fields[f.name] = tuple(fields[f.name])
    return Capture(**fields, **arrays)
