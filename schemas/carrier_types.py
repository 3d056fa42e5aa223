"""The carriers' type names: what a carrier file calls each structure it holds.

A carrier (``archive.carriers``) names the structure of each object it stores by one
of these short, documented names, never by where a Python class lives, so moving or
renaming a class does not make archived carriers unreadable. Each name is a schema:
the fields are those of the dataclass it maps to here, documented in its docstring.

Carriers written before the type names (format 1: ``<name>.npz`` beside ``<name>.json``)
named Python classes; :data:`LEGACY_CLASS_PATHS` maps every class path those carriers
hold to its type name, so they are read without importing anything by its path.
"""

from __future__ import annotations

from typing import Final

from schemas.calibration import SkeletonCalibration
from schemas.capture import Capture
from schemas.motion import MotionResult, Skeleton

CARRIER_TYPES: Final[dict[str, type]] = {
    "Capture": Capture,
    "Skeleton": Skeleton,
    "SkeletonCalibration": SkeletonCalibration,
    "MotionResult": MotionResult,
}
TYPE_NAMES: Final[dict[type, str]] = {cls: name for name, cls in CARRIER_TYPES.items()}

# Every class path a format-1 carrier was written with (archive/carriers.py until the
# type names), and the type each one is now.
LEGACY_CLASS_PATHS: Final[dict[str, str]] = {
    "schemas.capture.Capture": "Capture",
    "schemas.motion.Skeleton": "Skeleton",
    "schemas.motion.MotionResult": "MotionResult",
    "tasks.skeleton.SkeletonCalibration": "SkeletonCalibration",
}
