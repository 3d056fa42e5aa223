"""Typed errors. Every error that concerns an input file names that file."""

from __future__ import annotations

from pathlib import Path


class MocapArchiveError(Exception):
    """Base of every error the project raises on purpose."""


class InputFileError(MocapArchiveError):
    """A problem with one input file; ``path`` names it, ``reason`` says what."""

    kind = "input"
    # True when the error is a judgement on the file's content: it is quarantined. An
    # error of our own bounds (time, memory, a lost reader) says nothing about the file:
    # the original is kept under failed/ and tried again.
    judges_file = True

    def __init__(self, path: str | Path, reason: str, *, judges_file: bool | None = None) -> None:
        self.path = str(path)
        self.reason = reason
        if judges_file is not None:
            self.judges_file = judges_file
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
    """The reader process exceeded its time bound (a stalled process, a slow disk, a
    loaded machine: not a verdict on the file)."""

    kind = "c3d-reader-timeout"
    judges_file = False


class C3DReaderMemory(C3DReadError):
    """The reader process exceeded its memory bound (ours to raise: not a verdict on
    its own; with the other reader refusing the file too, it is one)."""

    kind = "c3d-reader-memory"
    judges_file = False


class C3DReaderUnavailable(C3DReadError):
    """The reader server stopped or fell silent before answering (not a verdict)."""

    kind = "c3d-reader-unavailable"
    judges_file = False


class C3DTruncated(C3DReadError):
    """The file holds fewer frames than its header or parameters declare."""

    kind = "c3d-truncated"


class C3DBadValue(C3DReadError):
    """A header or parameter number is not finite, negative or beyond any capture."""

    kind = "c3d-bad-value"


class InputRefused(InputFileError):
    """An input the archive will not take at all: a link leaving the folder it was
    found in, a dangling link, something that is not a regular file. Nothing of it is
    copied into the archive."""

    kind = "input-refused"


class ValidationFailed(InputFileError):
    """The file parsed but its content breaks a rule the archive enforces."""

    kind = "validation"


class SessionFileError(InputFileError):
    """A ``session.yaml`` that cannot describe its session: too large, not YAML, not
    the declared schema. ``path`` names the ``session.yaml``; the session's trials are
    quarantined with this reason."""

    kind = "session-file"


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
