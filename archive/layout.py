"""Where things are inside a capture's bag: the one place the package layout is spelled.

    <package>/data/original/<file>.c3d      the original, byte for byte
    <package>/data/derived/<version_key>/   one derived version (its files: the stages'
                                            outputs, ``flows.stages.STAGES``)
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

PAYLOAD: Final = "data"
ORIGINAL: Final = "original"
DERIVED: Final = "derived"


def original_dir(package: Path) -> Path:
    return package / PAYLOAD / ORIGINAL


def original_member(file_name: str) -> str:
    """The original's path inside its bag, as manifests and records name it."""
    return f"{PAYLOAD}/{ORIGINAL}/{file_name}"


def derived_root(package: Path) -> Path:
    """The folder holding every derived version of a package."""
    return package / PAYLOAD / DERIVED


def derived_version(package: Path, version_key: str) -> Path:
    return derived_root(package) / version_key
