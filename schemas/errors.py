"""Typed errors. Every error that concerns an input file names that file."""

from __future__ import annotations

from pathlib import Path


class MocapArchiveError(Exception):
    """Base of every error the project raises on purpose."""


class InputFileError(MocapArchiveError):
    """A problem with one input file; ``path`` names it, ``reason`` says what."""

    kind = "input"

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def to_dict(self) -> dict[str, str]:
        return {"kind": self.kind, "path": self.path, "reason": self.reason}


class C3DReadError(InputFileError):
    """No reader could parse the file (refused, truncated, malformed)."""

    kind = "c3d-read"


class C3DReaderCrash(C3DReadError):
    """The reader process died (for example by a signal) while parsing the file."""

    kind = "c3d-reader-crash"


class C3DReaderTimeout(C3DReadError):
    """The reader process exceeded its time bound."""

    kind = "c3d-reader-timeout"


class C3DReaderMemory(C3DReadError):
    """The reader process exceeded its memory bound."""

    kind = "c3d-reader-memory"


class ValidationFailed(InputFileError):
    """The file parsed but its content breaks a rule the archive enforces."""

    kind = "validation"


class UnsafeNameError(MocapArchiveError):
    """A name from an input would leave the archive root or is not a usable name."""

    def __init__(self, name: str, reason: str) -> None:
        self.name = name
        self.reason = reason
        super().__init__(f"unsafe name {name!r}: {reason}")


class ChecksumMismatch(MocapArchiveError):
    """A copy's sha256 differs from the source's."""

    def __init__(self, path: str | Path, expected: str, actual: str) -> None:
        self.path = str(path)
        super().__init__(f"{path}: sha256 {actual} after copy, expected {expected}")
