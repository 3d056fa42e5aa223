"""The anchor log: each bag's tagmanifest hash, kept outside the bag, append-only, chained.

A bag's manifests say what its files should hash to, but whoever can edit a file can
also re-make the manifests, and a catalog rebuilt from such a bag agrees with it. The
anchor log keeps, outside every bag, the sha256 of each bag's ``tagmanifest-sha256.txt``
(which covers ``bag-info.txt``, ``manifest-sha256.txt``, ``capture.json``,
``bagit.txt``) as it was when the pipeline itself wrote the bag, so an audit can tell a
re-manifested bag from one the pipeline made.

``audits/anchors.jsonl`` under the archive root holds one JSON object per line, keys
sorted, no spaces, ASCII, ending in ``\\n``::

    capture_id          the bag's folder name under captures/
    event               archived | derived-version-added | requeued | anchored-existing
    format              1
    prev_sha256         sha256 of the previous line's bytes, its newline included
                        (64 zeros on the first line)
    tag_files           {tag file name: its sha256}, as the tagmanifest lists them
    tagmanifest_sha256  sha256 of the bag's tagmanifest-sha256.txt
    utc                 when the line was written, ISO 8601 UTC

A bag's latest line is the state it must be in. Lines are only ever appended, each
with one ``write`` under an exclusive ``flock`` of the log, then ``fsync``; a write that
fails part-way is cut back to where it began, so the log never ends in half a line
written by this code. Nothing here imports the rest of the archive package: the store,
the bagging code and the audit all use it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

LOG_LOCATION = "audits/anchors.jsonl"
TAGMANIFEST = "tagmanifest-sha256.txt"
FORMAT = 1
GENESIS = "0" * 64
EVENTS = ("archived", "derived-version-added", "requeued", "anchored-existing")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_TAIL_CHUNK = 1 << 16


class AnchorLogError(RuntimeError):
    """The anchor log cannot be appended to as it stands (names the file and why)."""


def log_path(root: str | Path) -> Path:
    """Where the anchor log of the archive at ``root`` lives."""
    return Path(root).resolve() / LOG_LOCATION


def line_sha256(line: bytes) -> str:
    """The hash the next line chains to: sha256 of ``line`` as stored, newline included
    (what ``sed -n Np audits/anchors.jsonl | sha256sum`` prints)."""
    return hashlib.sha256(line).hexdigest()


def tagmanifest_state(package: Path) -> tuple[str, dict[str, str]] | None:
    """(sha256 of the bag's tagmanifest, {tag file: sha256 it lists}); None without one."""
    try:
        data = (package / TAGMANIFEST).read_bytes()
    except FileNotFoundError:
        return None
    listed = {}
    for text in data.decode("utf-8", errors="replace").splitlines():
        parts = text.strip().split(maxsplit=1)
        if len(parts) == 2:
            listed[parts[1]] = parts[0].lower()
    return hashlib.sha256(data).hexdigest(), listed


@dataclass(frozen=True)
class Anchor:
    """One valid line of the log; ``line`` counts from 1."""

    line: int
    capture_id: str
    event: str
    tagmanifest_sha256: str
    tag_files: dict[str, str]
    utc: str


@dataclass(frozen=True)
class LogProblem:
    """A line of the log that is not what it should be: ``kind`` is ``chain`` (its
    ``prev_sha256`` is not the previous line's hash) or ``invalid``."""

    line: int
    kind: str
    text: str


def _parse(raw: bytes) -> tuple[dict[str, Any] | None, str | None]:
    try:
        entry = json.loads(raw)
    except ValueError as exc:
        return None, f"not JSON ({exc})"
    if not isinstance(entry, dict):
        return None, "not a JSON object"
    for key in ("capture_id", "event", "utc"):
        if not isinstance(entry.get(key), str):
            return None, f"no text field {key!r}"
    for key in ("tagmanifest_sha256", "prev_sha256"):
        if not isinstance(entry.get(key), str) or not _SHA256.fullmatch(entry[key]):
            return None, f"{key!r} is not a sha256 hex digest"
    if not isinstance(entry.get("tag_files", {}), dict):
        return None, "'tag_files' is not an object"
    return entry, None


@dataclass
class AnchorLog:
    """The anchor log of one archive as read, each line checked against the chain.

    ``latest`` maps each capture id to its last valid anchor; ``line_hashes[i]`` is the
    hash of line ``i + 1``; ``problems`` names every line that breaks the chain or is
    not an anchor. :meth:`refresh` reads what was appended since.
    """

    path: Path
    exists: bool = False
    latest: dict[str, Anchor] = field(default_factory=dict)
    line_hashes: list[str] = field(default_factory=list)
    problems: list[LogProblem] = field(default_factory=list)
    partial: LogProblem | None = None
    _offset: int = 0

    @classmethod
    def read(cls, root: str | Path) -> AnchorLog:
        log = cls(log_path(root))
        log.refresh()
        return log

    @property
    def n_lines(self) -> int:
        return len(self.line_hashes)

    @property
    def head(self) -> str:
        """The hash the next line must carry as ``prev_sha256``."""
        return self.line_hashes[-1] if self.line_hashes else GENESIS

    def all_problems(self) -> list[LogProblem]:
        return self.problems + ([self.partial] if self.partial else [])

    def refresh(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return
        self.exists = True
        try:
            # Shared: a writer's line is either all there or not yet (works read-only too).
            fcntl.flock(fd, fcntl.LOCK_SH)
            size = os.fstat(fd).st_size
            chunks = []
            position = self._offset
            while position < size:
                chunk = os.pread(fd, min(1 << 20, size - position), position)
                if not chunk:
                    break
                chunks.append(chunk)
                position += len(chunk)
        finally:
            os.close(fd)
        data = b"".join(chunks)
        end = data.rfind(b"\n") + 1
        for raw in data[:end].split(b"\n")[:-1]:
            self._add(raw + b"\n")
        self._offset += end
        rest = data[end:]
        self.partial = None if not rest else LogProblem(
            self.n_lines + 1, "invalid", f"cut short ({len(rest)} bytes, no newline): a write was interrupted")

    def _add(self, raw: bytes) -> None:
        number = self.n_lines + 1
        entry, error = _parse(raw)
        if error is not None:
            self.problems.append(LogProblem(number, "invalid", f"not an anchor entry: {error}"))
        elif entry["prev_sha256"] != self.head:
            before = f"line {number - 1}" if number > 1 else "the start of the log"
            self.problems.append(LogProblem(
                number, "chain", f"prev_sha256 {entry['prev_sha256']} is not the hash of {before} ({self.head}): "
                                 f"{before} was edited, or lines before {number} were deleted or inserted"))
        if entry is not None:
            tag_files = {str(k): str(v) for k, v in (entry.get("tag_files") or {}).items()}
            self.latest[entry["capture_id"]] = Anchor(number, entry["capture_id"], entry["event"],
                                                      entry["tagmanifest_sha256"], tag_files, entry["utc"])
        self.line_hashes.append(line_sha256(raw))


class AnchorWriter:
    """Appends lines to a log whose exclusive lock the caller holds (see :func:`appending`)."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd = fd
        self._prev = self._last_line_hash()

    def _last_line_hash(self) -> str:
        size = os.fstat(self._fd).st_size
        if size == 0:
            return GENESIS
        if os.pread(self._fd, 1, size - 1) != b"\n":
            raise AnchorLogError(
                f"{self.path}: the last line is cut short (no newline), so no line can be chained after it; "
                "`mocap-archive verify` names it. Nothing is chained to it: move the partial line out of the "
                "log into a note beside it, then archive again")
        start = size - 1
        while start > 0:
            begin = max(0, start - _TAIL_CHUNK)
            found = os.pread(self._fd, start - begin, begin).rfind(b"\n")
            if found >= 0:
                start = begin + found + 1
                break
            start = begin
        return line_sha256(os.pread(self._fd, size - start, start))

    def append(self, capture_id: str, package: Path, event: str) -> dict[str, Any] | None:
        """Anchor the bag at ``package`` as it is now; the entry written, or None when
        ``package`` holds no tagmanifest (nothing to anchor)."""
        if event not in EVENTS:
            raise ValueError(f"unknown anchor event {event!r}; one of {', '.join(EVENTS)}")
        state = tagmanifest_state(package)
        if state is None:
            return None
        entry = {"capture_id": capture_id, "event": event, "format": FORMAT, "prev_sha256": self._prev,
                 "tag_files": state[1], "tagmanifest_sha256": state[0],
                 "utc": datetime.now(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")}
        line = (json.dumps(entry, sort_keys=True, separators=(",", ":"), ensure_ascii=True) + "\n").encode("ascii")
        size = os.fstat(self._fd).st_size
        try:
            if os.write(self._fd, line) != len(line):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a short write: the disk filled
            os.fsync(self._fd)
        except OSError as exc:
            # Cut back our own partial line: a torn last line would stop every later append.
            try:
                os.ftruncate(self._fd, size)
            except OSError:
                pass
            raise OSError(exc.errno, f"cannot append to the anchor log: {exc.strerror or exc}",
                          str(self.path)) from exc
        self._prev = line_sha256(line)
        return entry


@contextmanager
def appending(root: str | Path) -> Iterator[AnchorWriter]:
    """Hold the anchor log's exclusive lock and yield a writer for it.

    Taken after the archive lock where both are held (never the other way round), so
    the two cannot deadlock. Creates ``audits/anchors.jsonl`` when absent.
    """
    path = log_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    created = not path.exists()
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        if created:
            # The new name must survive a power cut as surely as the lines written to it.
            folder = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(folder)
            finally:
                os.close(folder)
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield AnchorWriter(path, fd)
    finally:
        os.close(fd)
