"""Capture packages as BagIt bags (RFC 8493), made and updated with the ``bagit`` library.

A package under ``captures/<capture_id>/`` is a bag::

    bagit.txt, bag-info.txt                     declaration and descriptive fields
    manifest-sha256.txt, tagmanifest-sha256.txt fixity of every payload and tag file
    capture.json                                the capture record (a tag file)
    data/original/<file>.c3d                    the original, byte-for-byte
    data/derived/<version_key>/...              one directory per chain of stage versions

``bag-info.txt`` carries the session's performer, piece, date and licence, the
original's file name and sha256, and one ``Derived-Version`` line per derived directory.

Making a bag happens in staging, before the package is renamed into ``captures/``.
Adding a derived version to an archived bag never edits it in place:

1. under the archive lock, the bag is cloned into ``.staging/upd-*/bag`` (payload files
   hard-linked, since bagit never rewrites them; tag files copied, since bagit
   rewrites those in place) and the new derived directory is moved into the clone;
2. the clone's payload manifests are the old bag's lines as they were, plus the new
   version's files, hashed before the lock was taken (they are the writer's own, in
   staging): an update costs the new version, not the bag. What the new version is
   made from must hash as the old manifest says, or the update is refused: the
   original (also hashed before the lock) and the archived files a reused stage
   hard-linked into it. No other archived file is read, nor ever listed with a new
   hash, so a file that rotted on disk is never blessed by an update: it keeps its
   recorded hash and the fixity audit (``mocap-archive verify``) finds it;
3. a journal ``swap.json`` is written, then the clone and the archived bag are
   exchanged with one ``renameat2(RENAME_EXCHANGE)`` (atomic on Linux ext4, xfs,
   btrfs, tmpfs); where that call is unavailable, two renames are made instead and
   :func:`recover_interrupted_updates` finishes a swap cut between them, from the
   journal;
4. the new bag's tagmanifest is anchored in ``audits/anchors.jsonl``
   (:mod:`archive.anchors`) under that log's lock; when the anchor cannot be written the
   swap is undone, and a recovery that completes a swap anchors the bag it put in place;
5. the working directory (now holding the superseded bag) is removed.

An interrupt before step 3 leaves the archived bag untouched (the new outputs, moved
into the clone, are discarded by the recovery and made again by the next run); after
it, the new bag is complete and valid. Either way the bag under ``captures/`` is a
valid bag. A writer killed by a signal releases the lock with its life (``flock``).
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import bagit

from archive import anchors
from archive.catalog import archive_lock
from archive.layout import derived_root, derived_version, original_member
from archive.store import contained_path, safe_component, write_json_atomic
from schemas.errors import ChecksumMismatch, UnsafeNameError
from schemas.hashing import sha256_of_file

ALGORITHMS = ("sha256",)
BAGIT_VERSION = "1.0"
RECORD_NAME = "capture.json"
UPDATE_PREFIX = "upd-"
JOURNAL_NAME = "swap.json"
MAX_TAG_VALUE_CHARS = 1000
_PAYLOAD_TOP = {"original", "derived"}
_CONTROL = re.compile(r"[\x00-\x1f\x7f]+")

# bagit's make_bag and Bag.save change the process's working directory while they run.
# Flows run tasks in threads that open relative paths, so those two calls run in a
# child process of their own (bagit alone, no project import), never in this one. The
# child stays up and takes one job per line, so a batch pays its start (a Python
# interpreter and bagit's import, about 0.1 s) once per process, not twice per capture.
_BAGIT_CHILD = """
import json, sys, traceback, bagit
for line in sys.stdin:
    job = json.loads(line)
    try:
        if job["op"] == "make":
            bagit.make_bag(job["dir"], bag_info=job["info"], processes=job["processes"],
                           checksums=job["checksums"])
        else:
            bag = bagit.Bag(job["dir"])
            bag.info.update(job["info"])
            bag.save(processes=job["processes"], manifests=job["manifests"])
        reply = {"ok": True}
    except Exception as exc:
        reply = {"ok": False, "error": "".join(traceback.format_exception(exc))[-2000:]}
    sys.stdout.write(json.dumps(reply) + "\\n")
    sys.stdout.flush()
"""


class _BagitChild:
    """The long-lived bagit child of this process (one per process: a forked copy of
    the caller starts its own); one job at a time."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._pid = -1

    def _alive(self) -> subprocess.Popen:
        if self._proc is None or self._pid != os.getpid() or self._proc.poll() is not None:
            self._proc = subprocess.Popen([sys.executable, "-c", _BAGIT_CHILD], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            self._pid = os.getpid()
        return self._proc

    def close(self) -> None:
        """End the child (its input closed, it leaves its loop); at exit of this process."""
        proc, self._proc = self._proc, None
        if proc is None or self._pid != os.getpid():
            return
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def run(self, job: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            proc = self._alive()
            try:
                proc.stdin.write(json.dumps(job) + "\n")
                proc.stdin.flush()
                line = proc.stdout.readline()
            except (BrokenPipeError, OSError) as exc:
                line, error = "", exc
            else:
                error = None
            if not line:
                self._proc = None
                return {"ok": False, "error": f"the bagit child process ended ({error or proc.poll()})"}
            return json.loads(line)


_BAGIT = _BagitChild()
atexit.register(_BAGIT.close)


def _run_bagit(op: str, directory: Path, *, info: dict[str, Any], processes: int, manifests: bool = False) -> None:
    """``make_bag`` (op ``make``) or ``Bag.save`` (op ``save``, ``info`` merged into
    bag-info) on ``directory`` in the bagit child; raises ``bagit.BagError`` on failure."""
    job = {"op": op, "dir": str(directory), "info": info, "processes": processes,
           "checksums": list(ALGORITHMS), "manifests": manifests}
    reply = _BAGIT.run(job)
    if not reply["ok"]:
        raise bagit.BagError(f"bagit {op} failed on {directory}: {reply['error']}")


class BagUpdateError(RuntimeError):
    """A derived version could not be added; the archived bag is unchanged."""


def tag_value(value: Any) -> str:
    """A bag-info value from untrusted data: one line, no control characters, bounded."""
    if isinstance(value, dict):
        value = value.get("id", json.dumps(value, sort_keys=True, default=str))
    text = _CONTROL.sub(" ", str(value))
    text = " ".join(text.split())
    return text[:MAX_TAG_VALUE_CHARS]


def performer_name(performer: Any) -> str | None:
    """The performer as one string: the ``id`` of a mapping, or the value itself."""
    if performer is None:
        return None
    return tag_value(performer)


def bag_info_for(record: dict[str, Any], derived_keys: list[str]) -> dict[str, Any]:
    """``bag-info.txt`` fields of a capture record (as written to ``capture.json``).

    Values are single lines (see :func:`tag_value`); ``Derived-Version`` is repeated,
    one per derived directory, sorted.
    """
    session = record.get("session") or {}
    info: dict[str, Any] = {
        "External-Identifier": tag_value(record.get("capture_id", "")),
        "Original-File": tag_value(Path(str(record.get("original", ""))).name),
        "Original-SHA256": tag_value(record.get("sha256", "")),
        "Bagging-Date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "Bag-Software-Agent": f"mocap-archive (bagit.py {bagit.VERSION})",
    }
    fields = {
        "Bag-Group-Identifier": session.get("session_id"),
        "Performer": performer_name(session.get("performer")),
        "Piece": session.get("piece"),
        "Capture-Date": session.get("date"),
        "Licence": session.get("licence", session.get("license")),
        "Marker-Set": session.get("marker_set"),
    }
    info.update({k: tag_value(v) for k, v in fields.items() if v is not None})
    description = "Optical motion capture"
    if "Piece" in info:
        description += f": {info['Piece']}"
    if "Performer" in info:
        description += f", performed by {info['Performer']}"
    info["External-Description"] = tag_value(description)
    if derived_keys:
        info["Derived-Version"] = sorted(derived_keys)
    return info


def _derived_keys(payload_dir: Path) -> list[str]:
    derived = payload_dir / "derived"
    return sorted(p.name for p in derived.iterdir() if p.is_dir()) if derived.is_dir() else []


def _declare_version(bag_dir: Path) -> None:
    # bagit.py declares BagIt 0.97; RFC 8493 is 1.0 and bagit.py reads 1.0 bags alike.
    text = f"BagIt-Version: {BAGIT_VERSION}\nTag-File-Character-Encoding: UTF-8\n"
    (bag_dir / "bagit.txt").write_text(text, encoding="utf-8")


def _check_original(bag: bagit.Bag, record: dict[str, Any]) -> None:
    """The manifest's hash of the original must be the record's sha256."""
    name = Path(str(record.get("original", ""))).name
    entry = bag.entries.get(original_member(name))
    if entry is None:
        raise FileNotFoundError(f"{bag.path}: the original data/original/{name} is not in the bag")
    if entry["sha256"] != record.get("sha256"):
        raise ChecksumMismatch(f"{bag.path}/data/original/{name}", str(record.get("sha256")), entry["sha256"])


def make_package_bag(package_dir: str | Path, record: dict[str, Any], *, processes: int = 1) -> bagit.Bag:
    """Make a staged package (``data/original``, ``data/derived``) a bag, in place.

    ``record`` is the capture record; it is written as the tag file ``capture.json``
    (the same bytes ``ArchiveStore.commit`` writes, so a later commit leaves the
    tagmanifest valid). Refuses a directory that is already a bag or holds anything but
    ``data/{original,derived}``, ``capture.json`` and the store's dot files (left out
    of the bag and kept). Only for a package still in staging: the directory is
    rearranged while bagit works. Returns the valid bag.
    """
    package_dir = Path(package_dir).resolve()
    if (package_dir / "bagit.txt").exists():
        raise ValueError(f"{package_dir} is already a bag")
    payload = package_dir / "data"
    # Dot files at the top of a staging package are the store's bookkeeping (which
    # process owns it): kept out of the bag, put back afterwards, removed by commit.
    bookkeeping = {p.name: p.read_bytes() for p in package_dir.iterdir() if p.name.startswith(".") and p.is_file()}
    top = {p.name for p in package_dir.iterdir()} - set(bookkeeping)
    inner = {p.name for p in payload.iterdir()} if payload.is_dir() else set()
    if not payload.is_dir() or top - {"data", RECORD_NAME} or inner - _PAYLOAD_TOP or "original" not in inner:
        raise ValueError(f"{package_dir}: expected data/original, data/derived and capture.json only, "
                         f"found {sorted(top)}")
    derived_keys = _derived_keys(payload)
    (package_dir / RECORD_NAME).unlink(missing_ok=True)
    for name in bookkeeping:
        (package_dir / name).unlink()
    # bagit makes a bag by moving a directory's contents into data/: lift the payload
    # folders up one level first so they land back where they were.
    for name in sorted(inner):
        os.rename(payload / name, package_dir / name)
    payload.rmdir()
    _run_bagit("make", package_dir, info=bag_info_for(record, derived_keys), processes=processes)
    _declare_version(package_dir)
    write_json_atomic(package_dir / RECORD_NAME, record)
    # Saving again puts the new bagit.txt and capture.json under the tagmanifest.
    _run_bagit("save", package_dir, info={}, processes=processes)
    for name, content in bookkeeping.items():
        (package_dir / name).write_bytes(content)
    bag = bagit.Bag(str(package_dir))
    _check_original(bag, record)
    bag.validate(processes=processes)
    return bag


def validate_bag(package_dir: str | Path, *, processes: int = 1) -> None:
    """Re-hash every file of a bag; raises ``bagit.BagError`` (or its
    ``BagValidationError``, with per-file details) when anything differs."""
    bagit.Bag(str(Path(package_dir).resolve())).validate(processes=processes)


def is_valid_bag(package_dir: str | Path, *, processes: int = 1) -> bool:
    """True when :func:`validate_bag` passes."""
    try:
        validate_bag(package_dir, processes=processes)
    except bagit.BagError:
        return False
    return True


# -- adding a derived version to an archived bag ------------------------------------

def _hash_files(directory: Path) -> dict[str, tuple[str, os.stat_result]]:
    """The sha256 and stat of every file under ``directory``, by its path relative to it."""
    return {path.relative_to(directory).as_posix(): (sha256_of_file(path), path.stat())
            for path in sorted(p for p in directory.rglob("*") if p.is_file())}


def _write_carried_manifests(old_bag: bagit.Bag, new: Path, version_key: str, capture_id: str,
                             version_files: dict[str, tuple[str, os.stat_result]],
                             original_files: dict[str, tuple[str, os.stat_result]]) -> str:
    """Write the clone's payload manifest and return its Payload-Oxum.

    The old bag's entries are carried over as they are and only the new version's files
    (``version_files``, hashed by the caller: :func:`_hash_files` of the version's
    directory) are added, so an update costs the new version, not the whole bag with
    every version before it. What the new version is made from must agree with the old
    manifest: the original (``original_files``, read again when ingest is re-run) and
    every file of the new version that is a hard link of an archived one (a reused
    stage's outputs). Any other archived file is neither read nor re-listed with a new
    hash: a file that rotted on disk keeps its recorded hash, so the fixity audit finds
    it; no update blesses it. Raises ``BagUpdateError`` naming the files that differ, or
    for a bag whose manifests are not those of ``ALGORITHMS`` (this archive makes none).
    """
    if set(old_bag.algorithms) != set(ALGORITHMS):
        raise BagUpdateError(f"{capture_id}: the bag's manifests are {sorted(old_bag.algorithms)}, "
                             f"not {list(ALGORITHMS)}")
    (algorithm,) = ALGORITHMS
    recorded = {rel: digests[algorithm] for rel, digests in old_bag.payload_entries().items()}
    entries, differ, by_inode, total_bytes = dict(recorded), [], {}, 0
    for rel, digest in recorded.items():
        stat = (new / rel).stat()
        by_inode[(stat.st_dev, stat.st_ino)] = rel
        total_bytes += stat.st_size
        if rel.startswith("data/original/"):
            # One the caller could not read before the lock (the bag was being swapped
            # by a writer without renameat2) is read now.
            known = original_files.get(rel.removeprefix("data/original/"))
            if (known[0] if known else sha256_of_file(new / rel)) != digest:
                differ.append(rel)
    version_rel = derived_version(new, version_key).relative_to(new).as_posix()
    for name, (digest, stat) in version_files.items():
        source = by_inode.get((stat.st_dev, stat.st_ino))
        if source is not None and digest != recorded[source]:
            differ.append(source)
        entries[f"{version_rel}/{name}"] = digest
        total_bytes += stat.st_size
    if differ:
        raise BagUpdateError(f"{capture_id}: files differ from the archived manifest: {', '.join(sorted(differ))}")
    lines = "".join(f"{digest}  {bagit._encode_filename(rel)}\n" for rel, digest in sorted(entries.items()))
    (new / f"manifest-{algorithm}.txt").write_text(lines, encoding="utf-8")
    return f"{total_bytes}.{len(entries)}"


def _clone_bag(source: Path, target: Path) -> None:
    """Copy a bag's tree: payload files hard-linked (copied across filesystems), tag
    files copied, so that rewriting the clone's tag files never touches the source."""
    for dirpath, dirnames, filenames in os.walk(source):
        rel = Path(dirpath).relative_to(source)
        (target / rel).mkdir(parents=True, exist_ok=True)
        dirnames.sort()
        for name in filenames:
            src, dst = Path(dirpath) / name, target / rel / name
            if rel.parts[:1] == ("data",):
                try:
                    os.link(src, dst)
                    continue
                except OSError:
                    pass
            shutil.copy2(src, dst)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories atomically with renameat2(RENAME_EXCHANGE); False when the
    system or filesystem cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(a))


def _swap_in(work: Path, target: Path, root: Path) -> None:
    """Put ``work/bag`` at ``target`` (an existing bag), old bag into ``work``."""
    new, old = work / "bag", work / "old"
    # The journal names the new bag's tagmanifest, so that a recovery finishing this
    # swap can anchor what it put in place, and only that.
    state = anchors.tagmanifest_state(new)
    write_json_atomic(work / JOURNAL_NAME, {"target": str(target.relative_to(root)), "new": "bag", "old": "old",
                                            "tagmanifest_sha256": state[0] if state else None})
    if not _exchange(new, target):
        os.rename(target, old)
        try:
            os.rename(new, target)
        except OSError:
            os.rename(old, target)
            raise


def _swap_back(work: Path, target: Path) -> None:
    """Undo :func:`_swap_in`: the superseded bag back at ``target``, the new one in ``work/bag``."""
    new, old = work / "bag", work / "old"
    if old.is_dir():
        os.rename(target, new)
        os.rename(old, target)
    elif not _exchange(new, target):
        raise OSError(f"cannot swap {target} back with {new}")


def _anchor_recovered(root: Path, target: Path, plan: dict[str, Any]) -> str | None:
    """Anchor a bag whose update swap a recovery saw through, when its tagmanifest is
    the one the update's journal planned and the log does not hold it yet."""
    planned = plan.get("tagmanifest_sha256")
    state = anchors.tagmanifest_state(target)
    if not planned or state is None or state[0] != planned:
        return None
    last = anchors.AnchorLog.read(root).latest.get(target.name)
    if last is not None and last.tagmanifest_sha256 == planned:
        return None
    with anchors.appending(root) as log:
        log.append(target.name, target, "derived-version-added")
    return f"anchored the updated {plan['target']}"


def recover_interrupted_updates(root: str | Path) -> list[str]:
    """Finish or discard bag updates cut short, from their journals in ``.staging``.

    Call with the archive lock held, or before writers start; returns one line per
    working directory handled. A swap cut between its two renames is completed; an
    update interrupted before its swap is discarded (the archived bag never changed).
    """
    root = Path(root).resolve()
    staging = root / ".staging"
    done: list[str] = []
    with archive_lock(root):
        for work in sorted(staging.glob(f"{UPDATE_PREFIX}*")) if staging.is_dir() else []:
            journal = work / JOURNAL_NAME
            if journal.is_file():
                plan = json.loads(journal.read_text())
                target = contained_path(root, *Path(plan["target"]).parts)
                if not target.exists():
                    for candidate in (work / plan["new"], work / plan["old"]):
                        if candidate.is_dir():
                            os.rename(candidate, target)
                            done.append(f"completed the swap of {plan['target']}")
                            break
                if target.is_dir() and (anchored := _anchor_recovered(root, target, plan)):
                    done.append(anchored)
            shutil.rmtree(work, ignore_errors=True)
            done.append(f"removed {work.name}")
    return done


def add_derived_version(
    root: str | Path,
    capture_id: str,
    source_dir: str | Path,
    version_key: str,
    entry: dict[str, Any] | None = None,
    *,
    processes: int = 1,
) -> Path:
    """Add ``source_dir`` to the archived bag of ``capture_id`` as ``data/derived/<version_key>``.

    ``source_dir`` (on the archive's filesystem, e.g. under ``.staging``) is moved into
    the bag; ``entry`` (chain, created_utc, ...) is recorded under
    ``capture.json["derived"][version_key]``. Earlier derived versions stay. Built
    beside the bag and swapped in by rename under the archive lock (see the module
    docstring). Raises ``FileExistsError`` when the version exists (outputs are never
    overwritten), ``UnsafeNameError`` for a key that is not a plain safe name,
    ``BagUpdateError`` when the existing bag does not hash as its manifest says.
    Returns the new derived directory's path in the archive.
    """
    root = Path(root).resolve()
    source_dir = Path(source_dir).resolve()
    if safe_component(version_key) != version_key:
        raise UnsafeNameError(version_key, "a version key must be a plain safe name")
    package = contained_path(root / "captures", safe_component(capture_id))
    if derived_version(package, version_key).exists():  # checked again under the lock
        raise FileExistsError(f"{capture_id}: derived version {version_key} already archived")
    # Hashed before the lock: the new version's files are this writer's own (in staging),
    # and the archived ones they are checked against, the original and the files a
    # reused stage hard-linked, are never rewritten. The archive lock is then held for
    # the clone, the manifests and the swap only, not for reading 25 MB per capture, so
    # writers on many workers do not queue behind each other's hashing.
    version_files = _hash_files(source_dir)
    try:
        original_files = _hash_files(package / "data" / "original")
    except OSError:  # the bag is being swapped (no renameat2): read under the lock
        original_files = {}
    with archive_lock(root):
        recover_interrupted_updates(root)
        old_bag = bagit.Bag(str(package))
        if derived_version(package, version_key).exists():
            raise FileExistsError(f"{capture_id}: derived version {version_key} already archived")
        (root / ".staging").mkdir(exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=root / ".staging", prefix=UPDATE_PREFIX))
        new = work / "bag"
        try:
            _clone_bag(package, new)
            derived_root(new).mkdir(exist_ok=True)
            os.rename(source_dir, derived_version(new, version_key))
            record = json.loads((new / RECORD_NAME).read_text())
            record.setdefault("derived", {})[version_key] = entry or {}
            write_json_atomic(new / RECORD_NAME, record)
            info = bag_info_for(record, _derived_keys(new / "data"))
            info["Bagging-Date"] = old_bag.info.get("Bagging-Date", info["Bagging-Date"])
            info["Payload-Oxum"] = _write_carried_manifests(old_bag, new, version_key, capture_id,
                                                            version_files, original_files)
            _run_bagit("save", new, info=info, processes=processes, manifests=False)
            bagit.Bag(str(new)).validate(processes=processes, completeness_only=True)
            # Swap and anchor under the log's lock: a bag whose anchor could not be
            # written is swapped back, so the archived bag and its anchor never part.
            with anchors.appending(root) as log:
                _swap_in(work, package, root)
                try:
                    log.append(package.name, package, "derived-version-added")
                except BaseException:
                    _swap_back(work, package)
                    raise
        except BaseException:
            staged_version = derived_version(new, version_key)
            if staged_version.is_dir() and package.is_dir() and not derived_version(package, version_key).exists():
                # The swap did not happen: give the caller its outputs back.
                os.rename(staged_version, source_dir)
            raise
        finally:
            # A bag missing from captures/ means a swap was cut short: keep the working
            # directory for recover_interrupted_updates rather than lose the bag.
            if package.is_dir():
                shutil.rmtree(work, ignore_errors=True)
    return derived_version(package, version_key)
