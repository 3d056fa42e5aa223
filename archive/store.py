"""The archive on disk: layout, safe names, atomic moves, originals, quarantine.

Layout under the archive root::

    captures/<capture_id>/capture.json              what the capture is (ids, session, hashes)
    captures/<capture_id>/data/original/<file>.c3d  the original, byte-for-byte
    captures/<capture_id>/data/derived/<version_key>/...
    quarantine/<sha256>/<file>.c3d + report.json    a refused original and why
    failed/<sha256>/<file>.c3d + report.json        an original whose processing failed on our
                                                    side; retried by the next ingest
    .staging/                                       work in progress, never read as archive

Every package is assembled under ``.staging`` on the same filesystem and moved into
place with one ``rename``, so an interrupted run leaves no partial package.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import stat
import tempfile
import time
import unicodedata
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from archive import anchors
from archive.layout import derived_root, original_dir
from schemas.errors import ChecksumMismatch, UnsafeNameError
from schemas.hashing import sha256_of_file

MAX_NAME_CHARS = 80
OWNER_FILE = ".owner"
STAGING_PREFIX = "pkg-"
# A staging package whose owner file is empty, unreadable or garbled is swept once
# it has been left alone this long: a live writer fills its owner file within
# microseconds of making the folder.
ORPHAN_GRACE_S = 300.0
# One with no owner file at all waits longer: a live writer takes the file out while
# the bag is made (hashing a large payload takes a while) and just before the move.
UNOWNED_GRACE_S = 24 * 3600.0
_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._-]+")


def safe_component(name: str) -> str:
    """One path component made from an untrusted name (file name, label, session field).

    Keeps ASCII letters, digits, ``.``, ``_`` and ``-``; everything else (separators,
    NUL, ``..``) becomes ``_``. Never empty, never starts with a dot, at most
    ``MAX_NAME_CHARS`` characters (a long name keeps a hash of the full one).
    """
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    cleaned = _UNSAFE_CHARS.sub("_", ascii_name).strip("._") or "unnamed"
    if len(cleaned) > MAX_NAME_CHARS:
        tag = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        cleaned = cleaned[: MAX_NAME_CHARS - 9] + "-" + tag
    return cleaned


def displayable(text: str) -> str:
    """``text`` (a name from the file system, or a message holding one) as valid
    Unicode, for JSON, Parquet, logs and the Prefect API.

    Names that are not UTF-8 arrive as strings holding lone surrogates (Python's
    ``surrogateescape``), which every UTF-8 encoder refuses; their bytes are shown as
    ``\\xNN`` instead. The name itself is kept as it was wherever a file is read.
    """
    if text.isascii():
        return text
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        pass
    try:
        raw = os.fsencode(text)
    except UnicodeEncodeError:  # a surrogate no file name decodes to
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
    return raw.decode("utf-8", "backslashreplace")


def displayable_tree(value: Any) -> Any:
    """``value`` (JSON-shaped: dicts, lists, text) with every text :func:`displayable`."""
    if isinstance(value, str):
        return displayable(value)
    if isinstance(value, dict):
        return {displayable(k) if isinstance(k, str) else k: displayable_tree(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [displayable_tree(v) for v in value]
    return value


def contained_path(root: Path, *parts: str) -> Path:
    """``root / parts`` after checking the result stays inside ``root``."""
    for part in parts:
        if "\x00" in part:
            raise UnsafeNameError(part, "contains a NUL byte")
    candidate = (root / Path(*parts)).resolve()
    if not candidate.is_relative_to(root.resolve()):
        raise UnsafeNameError("/".join(parts), f"leaves the archive root {root}")
    return candidate


def capture_id_for(file_name: str, sha256: str) -> str:
    """Readable, unique, filesystem-safe capture id: file stem plus the hash's start."""
    stem = Path(file_name.replace("\x00", "_")).stem
    return f"{safe_component(stem)[:60]}-{sha256[:12]}"


@contextmanager
def atomic_path(path: Path, suffix: str = "") -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block
    ends without error (after fsync), removed otherwise. A reader never sees half a file.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        # mkstemp makes the file private; archive files are meant to be read by others.
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_json_object(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``; empty when the file is missing, unreadable or holds
    something else (what the catalog and the pages make of a damaged record)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_json_atomic(path: Path, data: Any, *, indent: int | None = 2) -> None:
    """Write JSON to ``path`` through a temporary file and a rename; ``indent`` None
    writes one line (Python's C encoder: several times faster than an indented one)."""
    with atomic_path(path, ".json") as tmp:
        tmp.write_text(json.dumps(data, indent=indent, sort_keys=True, allow_nan=False) + "\n")


def latest_version_key(record: dict[str, Any]) -> str:
    """The newest derived version of a capture record (``derived[key]["sequence"]``)."""
    derived = record["derived"]
    return max(derived, key=lambda k: (derived[k].get("sequence", 0), derived[k].get("created_utc", "")))


def _process_start(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks since boot, from ``/proc``); None where
    that cannot be read. With the pid it names one process: pids are reused."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            fields = handle.read().rsplit(b")", 1)[1].split()
        return fields[19].decode()
    except (OSError, IndexError, UnicodeDecodeError):
        return None


def _process_alive(pid: int, started: str | None = None) -> bool:
    if pid <= 0:
        return False  # 0 and negative pids name process groups, not a writer
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    except OverflowError:
        return False
    if started is None:
        return True
    now = _process_start(pid)
    return now is None or now == started


def owner_line() -> str:
    """What a staging package's owner file says: host, pid and the process's start."""
    return f"{socket.gethostname()} {os.getpid()} {_process_start(os.getpid()) or '-'}\n"


def _read_owner(path: Path) -> tuple[str, int, str | None] | None:
    """(host, pid, start) from an owner file; None when it is missing, empty,
    unreadable or not one. Never follows a link nor blocks on a FIFO."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        text = os.read(fd, 512).decode("utf-8", "replace")
    except OSError:
        return None
    finally:
        os.close(fd)
    parts = text.split()
    if len(parts) not in (2, 3) or not (parts[1].isascii() and parts[1].isdigit()):
        return None
    started = parts[2] if len(parts) == 3 and parts[2] != "-" else None
    return parts[0], int(parts[1]), started


def refused_folder(root: str | Path, capture_id: str) -> Path | None:
    """The ``quarantine/<sha256>`` (or ``failed/<sha256>``) folder of an original that
    was not archived, named by the capture id ingest gave it or by its sha256; None
    when there is none. Reads only: safe on a read-only archive."""
    root = Path(root).resolve()
    match = re.fullmatch(r".*-([0-9a-f]{12})|([0-9a-f]{64})", capture_id)
    if match is None:
        return None
    prefix = match.group(1) or match.group(2)
    for kind in ("quarantine", "failed"):
        folder = root / kind
        for candidate in sorted(folder.glob(f"{prefix}*")) if folder.is_dir() else []:
            if not candidate.is_dir():
                continue
            if candidate.name == capture_id or any(
                    capture_id_for(p.name, candidate.name) == capture_id
                    for p in candidate.iterdir() if p.is_file() and p.name != "report.json"):
                return candidate
    return None


def _last_touched(folder: Path, owner_file: Path) -> float:
    """When a staging package or its owner file last changed (without following links)."""
    times = []
    for path in (folder, owner_file):
        try:
            times.append(os.lstat(path).st_mtime)
        except OSError:
            pass
    return max(times, default=0.0)


@dataclass(frozen=True)
class Staged:
    """An original copied into a staging package, its copy's hash checked."""

    staging_dir: Path
    original: Path
    sha256: str
    capture_id: str


class ArchiveStore:
    """An archive root on disk."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.captures = self.root / "captures"
        self.quarantine = self.root / "quarantine"
        self.staging = self.root / ".staging"
        self.failed = self.root / "failed"
        for d in (self.captures, self.quarantine, self.staging, self.failed):
            d.mkdir(parents=True, exist_ok=True)

    # -- lookup -----------------------------------------------------------------
    def capture_dir(self, capture_id: str) -> Path:
        return contained_path(self.captures, safe_component(capture_id))

    def find_sha256(self, sha256: str) -> tuple[str, str] | None:
        """(status, id) of an earlier copy of this content: archived or quarantined."""
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise UnsafeNameError(sha256, "not a sha256 hex digest")
        for record in self.captures.glob(f"*-{sha256[:12]}/capture.json"):
            if json.loads(record.read_text()).get("sha256") == sha256:
                return "archived", record.parent.name
        if (self.quarantine / sha256 / "report.json").exists():
            return "quarantined", sha256
        return None

    # -- writing ----------------------------------------------------------------
    def stage_original(self, source: str | Path, expected_sha256: str | None = None) -> Staged:
        """Copy ``source`` into a new staging package and verify the copy's sha256.

        The hash of the source is taken first (or given); the copy is hashed again
        after writing, and a mismatch raises :class:`ChecksumMismatch`.
        """
        source = Path(source)
        sha = expected_sha256 or sha256_of_file(source)
        staging_dir = Path(tempfile.mkdtemp(dir=self.staging, prefix=STAGING_PREFIX))
        # Written beside and renamed in: the owner file is never seen half written.
        owner_tmp = staging_dir / f"{OWNER_FILE}.tmp"
        owner_tmp.write_text(owner_line())
        os.rename(owner_tmp, staging_dir / OWNER_FILE)
        originals = original_dir(staging_dir)
        originals.mkdir(parents=True)
        stem = safe_component(Path(source.name).stem)
        original = originals / f"{stem}{source.suffix.lower() if source.suffix else '.c3d'}"
        shutil.copyfile(source, original)
        actual = sha256_of_file(original)
        if actual != sha:
            shutil.rmtree(staging_dir, ignore_errors=True)
            raise ChecksumMismatch(original, sha, actual)
        return Staged(staging_dir, original, sha, capture_id_for(source.name, sha))

    def commit(self, staged: Staged, record: dict[str, Any], *, event: str = "archived") -> Path:
        """Move a staged package into ``captures/<capture_id>`` with one rename.

        A bag is anchored in ``audits/anchors.jsonl`` (``event``: ``archived`` or
        ``requeued``) under the log's lock, in the same step: when the anchor cannot be
        written the package goes back to staging and the error is raised, so no bag
        stands in ``captures/`` unanchored. Returns the package path. A package already
        there for the same id (a concurrent writer won) raises ``FileExistsError`` and
        leaves the staged copy for cleanup.
        """
        write_json_atomic(staged.staging_dir / "capture.json", record)
        (staged.staging_dir / OWNER_FILE).unlink(missing_ok=True)
        target = self.capture_dir(staged.capture_id)
        bagged = (staged.staging_dir / anchors.TAGMANIFEST).is_file()
        with anchors.appending(self.root) if bagged else nullcontext() as log:
            try:
                os.rename(staged.staging_dir, target)
            except OSError as exc:
                if target.exists():
                    raise FileExistsError(f"capture {staged.capture_id} already archived") from exc
                raise
            if log is not None:
                try:
                    log.append(target.name, target, event)
                except BaseException:
                    # An unanchored bag would read as one put there by hand.
                    os.rename(target, staged.staging_dir)
                    raise
        return target

    def quarantine_staged(self, staged: Staged, report: dict[str, Any], *, failed: bool = False) -> Path:
        """Move a refused original and its report to ``quarantine/<sha256>``.

        With ``failed`` the original goes to ``failed/<sha256>`` instead: processing broke
        on our side, the file itself was not judged, and the next ingest retries it.
        """
        target = contained_path(self.failed if failed else self.quarantine, staged.sha256)
        if failed and target.exists():
            shutil.rmtree(target)
        write_json_atomic(staged.staging_dir / "report.json", report)
        holding = staged.staging_dir / "quarantine"
        holding.mkdir()
        shutil.move(str(staged.original), holding / staged.original.name)
        shutil.move(str(staged.staging_dir / "report.json"), holding / "report.json")
        try:
            os.rename(holding, target)
        except OSError:
            if not target.exists():
                raise
        shutil.rmtree(staged.staging_dir, ignore_errors=True)
        return target

    def discard(self, staged: Staged) -> None:
        shutil.rmtree(staged.staging_dir, ignore_errors=True)

    def clear_failed(self, sha256: str) -> None:
        """Forget an earlier failure of this content once it has been archived."""
        shutil.rmtree(contained_path(self.failed, sha256), ignore_errors=True)

    def sweep_staging(self, *, now: float | None = None) -> list[str]:
        """Remove staging packages (``.staging/pkg-*``) no live process owns.

        Swept: a package whose owner file names a process of this host that is gone
        (or whose pid now belongs to a later process); one whose owner file is empty,
        unreadable or not an owner line, once left alone ``ORPHAN_GRACE_S``; one with
        no owner file, after ``UNOWNED_GRACE_S``. Kept: packages of live processes (a
        concurrent writer) and of other hosts, whose processes cannot be seen from
        here. Only real folders directly under ``.staging`` are removed; a link there
        is left alone and nothing a package links to is followed. Returns the names
        removed.
        """
        removed = []
        host = socket.gethostname()
        now = time.time() if now is None else now
        for d in sorted(self.staging.iterdir()):
            if not d.name.startswith(STAGING_PREFIX) or d.is_symlink() or not d.is_dir():
                continue
            owner_file = d / OWNER_FILE
            owner = _read_owner(owner_file)
            if owner is not None:
                owner_host, pid, started = owner
                if owner_host != host or _process_alive(pid, started):
                    continue
            else:
                grace = ORPHAN_GRACE_S if os.path.lexists(owner_file) else UNOWNED_GRACE_S
                if now - _last_touched(d, owner_file) < grace:
                    continue
            shutil.rmtree(d, ignore_errors=True)
            if not os.path.lexists(d):
                removed.append(d.name)
        return removed

    def derived_dir(self, package: Path, key: str) -> Path:
        return contained_path(derived_root(package), safe_component(key))

