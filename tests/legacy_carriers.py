"""The carrier writer of format 1, as the pipeline used it until carriers named their
types: ``<name>.npz`` for the arrays and ``<name>.json`` naming each dataclass by its
Python class path. Kept to make old bags in tests; nothing in the pipeline writes it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from schemas.calibration import SkeletonCalibration
from schemas.capture import Capture
from schemas.motion import MotionResult, Skeleton

# Where each carrier class lived when format 1 was written.
CLASS_PATHS = {
    Capture: "schemas.capture.Capture",
    Skeleton: "schemas.motion.Skeleton",
    MotionResult: "schemas.motion.MotionResult",
    SkeletonCalibration: "tasks.skeleton.SkeletonCalibration",
}
LEGACY_OUTPUTS = {"capture": "capture.npz", "gapfill": "gapfill.npz", "calibration": "calibration.npz",
                  "motion": "motion.npz"}


def _encode(value: Any, arrays: dict[str, np.ndarray], path: str) -> Any:
    if isinstance(value, np.ndarray):
        arrays[path] = value
        return {"__array__": path}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"__dataclass__": CLASS_PATHS[type(value)],
                "fields": {f.name: _encode(getattr(value, f.name), arrays, f"{path}.{f.name}")
                           for f in dataclasses.fields(value)}}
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


def save_carrier_v1(carrier: Any, directory: Path, name: str) -> dict[str, str]:
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    encoded = _encode(carrier, arrays, "root")
    np.savez(directory / f"{name}.npz", **arrays)
    (directory / f"{name}.json").write_text(json.dumps(encoded, sort_keys=True, allow_nan=False) + "\n")
    return {"dir": str(directory), "name": name, "arrays_sha256": ""}


def save_capture_v1(capture: Capture, directory: Path, name: str = "capture") -> dict[str, str]:
    return save_carrier_v1(capture, directory, name)
