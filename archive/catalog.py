"""The archive catalog: Parquet tables indexing the bags, queried with DuckDB.

Files under the archive root::

    catalog.parquet                 one row per original: archived, quarantined or failed
    catalog/derived.parquet         one row per derived version of a capture
    catalog/sessions.parquet        sessions (a loose C3D is a session of one capture)
    catalog/performers.parquet      performers, with session and capture counts
    catalog/pieces.parquet          pieces, likewise
    catalog/audits.parquet          fixity audits: when, how much was checked, how many failed
    catalog/fixity_problems.parquet each file an audit found changed, missing or extra
    catalog/segments/*.json         rows folded in since the tables were written (see below)
    catalog/journal/*.json          captures moved in whose rows are not folded in yet
    audits/<audit_id>.json          the audit records themselves (what was checked, what failed)
    .archive.lock                   the writers' lock

Everything in the catalog is derived from the bags, the quarantine folders and the
audit records, so :func:`rebuild` restores it, equal, from those alone. The tables
plus the segments of their generation are the catalog: a fold appends a segment, and
the tables are written afresh once the segments hold a quarter of their rows. Each table is
written through a temporary file and a rename, and all tables of one write carry the
same ``catalog_generation`` tag: a reader that finds tags from different writes (a
writer killed half-way) rebuilds instead of reading a mixed catalog. Writers hold the
archive lock exclusive, readers shared. A root this process cannot write (a read-only
mount) is still readable: the lock is taken on the existing lock file opened read-only,
and whatever a writable reader would fold or rebuild is assembled in memory instead.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import re
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import bagit
import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from archive.layout import derived_root, derived_version
from archive.store import (
    atomic_path,
    contained_path,
    displayable,
    read_json_object,
    safe_component,
    write_json_atomic,
)
from schemas.hashing import sha256_of_file

LOCK_NAME = ".archive.lock"
_log = logging.getLogger(__name__)

# Per-thread lock state, keyed by archive root: (fd, depth, mode). A thread that
# already holds the lock re-enters without blocking on itself, because flock locks
# belong to the open file and a second open in the same thread would deadlock.
_held = threading.local()


@contextmanager
def archive_lock(root: str | Path, *, shared: bool = False) -> Iterator[None]:
    """Hold the archive's lock (``<root>/.archive.lock``) for the ``with`` block.

    Writers take it exclusive (the default); readers that need a consistent view take
    it ``shared``. Processes and threads are serialised (``fcntl.flock`` on a file of
    its own per holder). Re-entrant within one thread; asking for exclusive while
    holding shared raises ``RuntimeError`` (an upgrade would not be atomic).
    """
    root = Path(root).resolve()
    if not root.is_dir():
        root.mkdir(parents=True, exist_ok=True)
    table: dict[Path, list] = getattr(_held, "table", None) or {}
    _held.table = table
    entry = table.get(root)
    if entry is not None:
        if entry[2] == "shared" and not shared:
            raise RuntimeError(f"cannot upgrade a shared archive lock on {root} to exclusive")
        entry[1] += 1
        try:
            yield
        finally:
            entry[1] -= 1
        return
    fd = _open_lock_file(root, shared=shared)
    if fd is None:
        table[root] = [None, 1, "shared"]
        try:
            yield
        finally:
            del table[root]
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        table[root] = [fd, 1, "shared" if shared else "exclusive"]
        try:
            yield
        finally:
            del table[root]
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


# Why a reader may not be able to create the lock file: the root cannot be written, or
# the disk (or the quota) has no room for one more file.
_NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT)
_unlocked_roots: set[Path] = set()


def _open_lock_file(root: Path, *, shared: bool) -> int | None:
    """The lock file's descriptor; None when a reader may go without one.

    A reader on a root it cannot write (a read-only mount, an auditor's account, a full
    disk) opens an existing lock file read-only: flock works on any open file, so it
    still waits for writers using the same root through a writable path. Without a lock file no
    writer has ever used the root (writers create it before anything else), so the
    reader goes on unlocked and says so once.
    """
    path = root / LOCK_NAME
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        if not shared or exc.errno not in _NOT_WRITABLE:
            raise
    try:
        return os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        if root not in _unlocked_roots:
            _unlocked_roots.add(root)
            _log.warning("%s has no %s and none can be made there: reading it without the archive lock",
                         root, LOCK_NAME)
        return None


def is_writable(root: str | Path) -> bool:
    """Whether this process may write under ``root`` (False on a read-only mount)."""
    return os.access(Path(root), os.W_OK)


# -- layout and schemas -------------------------------------------------------------

CATALOG_FILE = "catalog.parquet"
TABLES_DIR = "catalog"
AUDITS_DIR = "audits"
SCHEMA_VERSION = "1"
_GENERATION_KEY = b"catalog_generation"

_S, _I32, _I64, _B = pa.string(), pa.int32(), pa.int64(), pa.bool_()

SCHEMAS: dict[str, pa.Schema] = {
    # One row per original in the archive, archived or quarantined (catalog.parquet).
    "captures": pa.schema([
        ("sha256", _S), ("status", _S), ("capture_id", _S), ("location", _S),
        ("original_file", _S), ("source_path", _S), ("session_id", _S), ("performer", _S),
        ("piece", _S), ("capture_date", _S), ("licence", _S), ("marker_set", _S),
        ("validation_status", _S), ("n_derived", _I32), ("latest_version_key", _S),
        ("latest_created_utc", _S), ("bagging_date", _S), ("payload_bytes", _I64),
        ("payload_files", _I32), ("tagmanifest_sha256", _S), ("quarantine_reason", _S), ("fixity_status", _S),
        ("fixity_checked_utc", _S),
        # The latest derived version's QC verdict (its qc.json): pass, warn, fail; NULL unknown.
        ("qc_verdict", _S),
    ]),
    "derived": pa.schema([
        ("capture_id", _S), ("version_key", _S), ("created_utc", _S), ("stages", _S),
        ("chain_json", _S), ("validation_status", _S), ("has_qc", _B), ("files", _I32),
        ("bytes", _I64),
    ]),
    "sessions": pa.schema([
        ("session_id", _S), ("performer", _S), ("piece", _S), ("capture_date", _S),
        ("licence", _S), ("marker_set", _S), ("n_captures", _I32),
    ]),
    "performers": pa.schema([("performer", _S), ("n_sessions", _I32), ("n_captures", _I32)]),
    "pieces": pa.schema([("piece", _S), ("n_sessions", _I32), ("n_captures", _I32)]),
    "audits": pa.schema([
        ("audit_id", _S), ("started_utc", _S), ("finished_utc", _S), ("n_checked", _I32),
        ("n_files", _I64), ("n_bytes", _I64), ("n_problems", _I32), ("ok", _B),
    ]),
    "fixity_problems": pa.schema([
        ("audit_id", _S), ("location", _S), ("path", _S), ("problem", _S),
        ("expected", _S), ("found", _S),
    ]),
}
SORT_KEYS: dict[str, list[str]] = {
    "captures": ["status", "capture_id", "sha256"],
    "derived": ["capture_id", "version_key"],
    "sessions": ["session_id"],
    "performers": ["performer"],
    "pieces": ["piece"],
    "audits": ["started_utc", "audit_id"],
    "fixity_problems": ["audit_id", "location", "path", "problem"],
}


class CatalogError(RuntimeError):
    """The catalog cannot be read or written."""


def table_path(root: Path, name: str) -> Path:
    """Where table ``name`` lives: ``catalog.parquet`` at the root for captures, else
    ``catalog/<name>.parquet``."""
    return root / CATALOG_FILE if name == "captures" else root / TABLES_DIR / f"{name}.parquet"


# -- rows from the archive on disk --------------------------------------------------

def _text(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, dict) and "id" in value:
        value = value["id"]
    if not isinstance(value, str):
        value = json.dumps(value, sort_keys=True, default=str)
    # A file name that is not UTF-8 (kept as written by an older ingest) cannot go
    # into Parquet as it is.
    return displayable(value)


def _bag_info(package: Path) -> dict[str, Any]:
    """The tags of a bag's ``bag-info.txt`` (a tag given twice: a list), in the encoding
    its ``bagit.txt`` declares; empty when the folder has no bag declaration naming a
    version and an encoding, or its tag files cannot be read.

    Only the two tag files are read (the manifests are the fixity audit's business):
    opening the bag with bagit would also parse every manifest line and resolve each
    path, a cost that grows with the bag's versions and is paid by every catalog fold."""
    try:
        declaration = bagit._load_tag_file(str(package / "bagit.txt"))
        version, encoding = declaration.get("BagIt-Version"), declaration.get("Tag-File-Character-Encoding")
        if not isinstance(version, str) or not isinstance(encoding, str):
            return {}
        return dict(bagit._load_tag_file(str(package / "bag-info.txt"), encoding=encoding))
    except (OSError, LookupError, UnicodeError, bagit.BagError):
        return {}


def _first(value: Any) -> Any:
    return value[0] if isinstance(value, list) else value


def _tree_size(directory: Path) -> tuple[int, int]:
    files = [p for p in directory.rglob("*") if p.is_file()] if directory.is_dir() else []
    return len(files), sum(p.stat().st_size for p in files)


def _stages(chain: Any) -> str | None:
    if not isinstance(chain, list):
        return None
    return " > ".join(f"{s.get('stage')}@{s.get('algorithm_version')}" for s in chain if isinstance(s, dict))


def derived_rows(package: Path, record: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per ``data/derived/<version_key>/`` of a package."""
    rows = []
    entries = record.get("derived") if isinstance(record.get("derived"), dict) else {}
    derived = derived_root(package)
    for version in sorted(p for p in derived.iterdir() if p.is_dir()) if derived.is_dir() else []:
        entry = entries.get(version.name) or {}
        provenance = read_json_object(version / "provenance.json")
        chain = entry.get("chain", provenance.get("chain"))
        n_files, n_bytes = _tree_size(version)
        rows.append({
            "capture_id": package.name,
            "version_key": version.name,
            "created_utc": _text(entry.get("created_utc", provenance.get("created_utc"))),
            "stages": _stages(chain),
            "chain_json": json.dumps(chain, sort_keys=True) if chain is not None else None,
            "validation_status": _text(read_json_object(version / "validation.json").get("status")),
            "has_qc": (version / "qc.html").is_file(),
            "files": n_files,
            "bytes": n_bytes,
        })
    return rows


def capture_rows(package: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The catalog rows of one archived package: its captures row and derived rows.

    Read from ``capture.json`` with ``bag-info.txt`` filling what the record lacks.
    """
    record = read_json_object(package / "capture.json")
    info = _bag_info(package)
    session = record.get("session") if isinstance(record.get("session"), dict) else {}
    derived = derived_rows(package, record)
    latest = max(derived, key=lambda r: (r["created_utc"] or "", r["version_key"]), default=None)
    oxum = str(_first(info.get("Payload-Oxum", "")) or "")
    if re.fullmatch(r"\d+\.\d+", oxum):
        n_bytes, n_files = (int(x) for x in oxum.split("."))
    else:
        n_files, n_bytes = _tree_size(package / "data")
    session_id = session.get("session_id", _first(info.get("Bag-Group-Identifier")))
    # The marker set is the one the skeleton stage of the latest version ran with (a
    # loose file's is detected, not declared); bags without that record keep the
    # declared one.
    chain = json.loads(latest["chain_json"]) if latest and latest["chain_json"] else []
    skeleton_links = [link for link in chain if isinstance(link, dict) and link.get("stage") == "skeleton"]
    declared_set = session.get("marker_set", _first(info.get("Marker-Set")))
    marker_set = (skeleton_links[-1].get("parameters") or {}).get("markerset") if skeleton_links else declared_set
    row = {
        "sha256": _text(record.get("sha256", _first(info.get("Original-SHA256")))),
        "status": "archived",
        "capture_id": package.name,
        "location": f"captures/{package.name}",
        "original_file": _text(Path(str(record.get("original", ""))).name or _first(info.get("Original-File"))),
        "source_path": _text(record.get("source_path")),
        # A loose C3D is a session of one trial: its capture names the session.
        "session_id": _text(session_id) or package.name,
        "performer": _text(session.get("performer", _first(info.get("Performer")))),
        "piece": _text(session.get("piece", _first(info.get("Piece")))),
        "capture_date": _text(session.get("date", _first(info.get("Capture-Date")))),
        "licence": _text(session.get("licence", session.get("license", _first(info.get("Licence"))))),
        "marker_set": _text(marker_set),
        "validation_status": _text(record.get("validation_status", latest and latest["validation_status"])),
        "n_derived": len(derived),
        "latest_version_key": latest and latest["version_key"],
        "latest_created_utc": latest and latest["created_utc"],
        "bagging_date": _text(_first(info.get("Bagging-Date"))),
        "payload_bytes": n_bytes,
        "payload_files": n_files,
        # The catalog keeps the hash of each bag's tagmanifest, the one file no manifest
        # inside the bag covers, so a fixity audit can name it when it changes.
        "tagmanifest_sha256": (sha256_of_file(tagmanifest)
                               if (tagmanifest := package / "tagmanifest-sha256.txt").is_file() else None),
        "quarantine_reason": None,
        "qc_verdict": latest and _qc_verdict(derived_version(package, latest["version_key"])),
    }
    return row, derived


def _qc_verdict(version: Path) -> str | None:
    """The verdict a derived version's ``qc.json`` records; None when it has none (a
    version made before the verdict existed) or an unknown word."""
    verdict = read_json_object(version / "qc.json").get("verdict")
    return verdict if verdict in ("pass", "warn", "fail") else None


def _reason(report: dict[str, Any]) -> str | None:
    errors = report.get("errors") or []
    messages = [e.get("message", str(e)) if isinstance(e, dict) else str(e) for e in errors]
    return "; ".join(messages)[:2000] or None


def quarantine_row(folder: Path, status: str = "quarantined") -> dict[str, Any]:
    """The captures row of one ``quarantine/<sha256>/`` folder (or, with status
    ``failed``, of a ``failed/<sha256>/`` one: kept for the next ingest to retry)."""
    report = read_json_object(folder / "report.json")
    originals = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name != "report.json")
    n_files, n_bytes = _tree_size(folder)
    row = dict.fromkeys(SCHEMAS["captures"].names)
    row.update({
        "sha256": folder.name,
        "status": status,
        "location": f"{folder.parent.name}/{folder.name}",
        "original_file": originals[0] if originals else None,
        "source_path": _text(report.get("path")),
        "validation_status": _text(report.get("status")),
        "n_derived": 0,
        "payload_bytes": n_bytes,
        "payload_files": n_files,
        "quarantine_reason": _reason(report),
    })
    return row


def read_audits(root: Path) -> list[dict[str, Any]]:
    """Every fixity audit recorded under ``<root>/audits/``, oldest first."""
    folder = root / AUDITS_DIR
    audits = [read_json_object(p) for p in sorted(folder.glob("*.json"))] if folder.is_dir() else []
    return sorted((a for a in audits if a.get("audit_id")), key=lambda a: (a.get("started_utc", ""), a["audit_id"]))


# -- assembling and writing the tables ----------------------------------------------

def _apply_fixity(captures: list[dict[str, Any]], audits: list[dict[str, Any]]) -> None:
    """Fixity status of each row from the latest audit that checked its location."""
    latest: dict[str, tuple[str, str]] = {}
    for audit in audits:
        failed = {p.get("location") for p in audit.get("problems", [])}
        for location in audit.get("checked", []):
            latest[location] = ("failed" if location in failed else "ok", audit.get("finished_utc"))
        for location in failed - set(audit.get("checked", [])):
            latest[location] = ("failed", audit.get("finished_utc"))
    for row in captures:
        row["fixity_status"], row["fixity_checked_utc"] = latest.get(row["location"], ("unverified", None))


def _group(captures: list[dict[str, Any]], key: str) -> list[dict[str, Any]]:
    groups: dict[str, dict[str, set[str]]] = {}
    for row in captures:
        if row["status"] == "archived" and row[key] is not None:
            g = groups.setdefault(row[key], {"sessions": set(), "captures": set()})
            g["sessions"].add(row["session_id"])
            g["captures"].add(row["capture_id"])
    return [{key: k, "n_sessions": len(v["sessions"]), "n_captures": len(v["captures"])} for k, v in groups.items()]


def _sessions(captures: list[dict[str, Any]]) -> list[dict[str, Any]]:
    sessions: dict[str, dict[str, Any]] = {}
    fields = ("performer", "piece", "capture_date", "licence", "marker_set")
    for row in sorted((r for r in captures if r["status"] == "archived"), key=lambda r: r["capture_id"]):
        s = sessions.setdefault(row["session_id"], {"session_id": row["session_id"], "n_captures": 0,
                                                    **{f: row[f] for f in fields}})
        s["n_captures"] += 1
    return list(sessions.values())


def _audit_tables(audits: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    rows, problems = [], []
    for a in audits:
        rows.append({
            "audit_id": a["audit_id"], "started_utc": a.get("started_utc"), "finished_utc": a.get("finished_utc"),
            "n_checked": len(a.get("checked", [])), "n_files": a.get("n_files", 0), "n_bytes": a.get("n_bytes", 0),
            "n_problems": len(a.get("problems", [])), "ok": not a.get("problems"),
        })
        for p in a.get("problems", []):
            problems.append({"audit_id": a["audit_id"],
                             **{k: _text(p.get(k)) for k in SCHEMAS["fixity_problems"].names[1:]}})
    return rows, problems


def assemble(captures: list[dict[str, Any]], derived: list[dict[str, Any]],
             audits: list[dict[str, Any]]) -> dict[str, pa.Table]:
    """Every catalog table from captures rows, derived rows and audit records, sorted."""
    _apply_fixity(captures, audits)
    audit_rows, problem_rows = _audit_tables(audits)
    rows = {
        "captures": captures, "derived": derived, "sessions": _sessions(captures),
        "performers": _group(captures, "performer"), "pieces": _group(captures, "piece"),
        "audits": audit_rows, "fixity_problems": problem_rows,
    }
    tables = {}
    for name, schema in SCHEMAS.items():
        table = pa.Table.from_pylist([{k: r.get(k) for k in schema.names} for r in rows[name]], schema=schema)
        tables[name] = table.sort_by([(k, "ascending") for k in SORT_KEYS[name]])
    return tables


def _write_tables(root: Path, tables: dict[str, pa.Table]) -> None:
    """Write every table atomically (temporary file, rename), one generation tag each."""
    generation = uuid.uuid4().hex
    for name, table in tables.items():
        path = table_path(root, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {_GENERATION_KEY: generation.encode(), b"schema_version": SCHEMA_VERSION.encode(),
                b"table": name.encode()}
        with atomic_path(path, ".parquet") as tmp:
            pq.write_table(table.replace_schema_metadata(meta), tmp, compression="zstd")


def _scan(root: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    captures: list[dict[str, Any]] = []
    derived: list[dict[str, Any]] = []
    for package in sorted((root / "captures").iterdir()) if (root / "captures").is_dir() else []:
        if package.is_dir():
            row, rows = capture_rows(package)
            captures.append(row)
            derived.extend(rows)
    for kind, status in (("quarantine", "quarantined"), ("failed", "failed")):
        for folder in sorted((root / kind).iterdir()) if (root / kind).is_dir() else []:
            if folder.is_dir():
                captures.append(quarantine_row(folder, status))
    return captures, derived


def build(root: str | Path) -> dict[str, pa.Table]:
    """The catalog tables as the archive on disk says (bags, quarantine, audit records),
    without writing them."""
    root = Path(root).resolve()
    captures, derived = _scan(root)
    return assemble(captures, derived, read_audits(root))


def rebuild(root: str | Path) -> dict[str, pa.Table]:
    """Rebuild the whole catalog from the bags, the quarantine and the audit records;
    write it atomically under the archive lock and return its tables."""
    root = Path(root).resolve()
    with archive_lock(root):
        # Entries written before the scan are covered by it; later ones stay pending.
        covered = [(path, entry) for path, entry in _pending(root) if _settled(root, entry)]
        tables = build(root)
        _write_tables(root, tables)
        _remove_segments(root, _segment_files(root))
        for path, _ in covered:
            path.unlink(missing_ok=True)
    return tables


def _stored(root: Path) -> tuple[dict[str, pa.Table], str] | None:
    """The stored tables and their generation tag, or None when any is missing,
    unreadable or of another write."""
    tables, generations = {}, set()
    for name in SCHEMAS:
        try:
            # ParquetFile, not read_table: the dataset layer it pulls in costs a second.
            table = pq.ParquetFile(table_path(root, name)).read()
        except (OSError, pa.ArrowException):
            return None
        generations.add((table.schema.metadata or {}).get(_GENERATION_KEY))
        tables[name] = table.replace_schema_metadata(None)
        if not tables[name].schema.equals(SCHEMAS[name]):
            return None  # written by a version of the catalog with other columns
    if len(generations) != 1 or None in generations:
        return None
    return tables, generations.pop().decode()


def _stored_generation(root: Path) -> str | None:
    """The generation tag all stored tables share, read from their footers only (what a
    fold needs, without reading rows); None when any is missing, unreadable or of
    another write."""
    generations = set()
    for name in SCHEMAS:
        try:
            metadata = pq.read_metadata(table_path(root, name))
        except (OSError, pa.ArrowException):
            return None
        if not metadata.schema.to_arrow_schema().remove_metadata().equals(SCHEMAS[name]):
            return None
        generations.add((metadata.metadata or {}).get(_GENERATION_KEY))
    if len(generations) != 1 or None in generations:
        return None
    return generations.pop().decode()


def _read_tables(root: Path) -> dict[str, pa.Table] | None:
    """The catalog as stored: the tables with the segments folded since they were
    written applied; None when the tables are missing, unreadable or torn."""
    stored = _stored(root)
    if stored is None:
        return None
    tables, generation = stored
    ops = _segment_ops(root, generation)
    if not ops:
        return tables
    captures, derived = _resolve(tables["captures"].to_pylist(), tables["derived"].to_pylist(), ops)
    return assemble(captures, derived, read_audits(root))


def _current_rows(root: Path, segments: list[tuple[Path, int]],
                  ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]] | None:
    """The capture and derived rows of the catalog as stored with ``segments`` (the
    segment files, as :func:`_segment_files` lists them) applied, not yet assembled into
    tables; None as for :func:`_read_tables`."""
    stored = _stored(root)
    if stored is None:
        return None
    tables, generation = stored
    return _resolve(tables["captures"].to_pylist(), tables["derived"].to_pylist(),
                    _segment_ops(root, generation, segments))


def load(root: str | Path) -> dict[str, pa.Table]:
    """The catalog's tables, consistent with one another.

    A catalog that is missing, or whose tables come from different writes (a writer
    killed between two renames), is rebuilt from the archive first; pending journal
    entries (captures moved in whose rows are not yet in the tables) are folded in.
    """
    root = Path(root).resolve()
    if not is_writable(root):
        # Nothing can be folded or rebuilt on disk: the same answer, assembled in memory.
        with archive_lock(root, shared=True):
            return current_in_memory(root)
    if has_pending(root):
        apply_journal(root)
    with archive_lock(root, shared=True):
        tables = _read_tables(root)
    if tables is None:
        with archive_lock(root):
            tables = _read_tables(root) or rebuild(root)
    return tables


def current_in_memory(root: str | Path) -> dict[str, pa.Table]:
    """The catalog as :func:`load` would leave it, without writing anything: the stored
    tables with pending journal entries folded in, or built from the archive. The
    caller holds the archive lock (shared is enough)."""
    root = Path(root).resolve()
    tables = _read_tables(root)
    if tables is None:
        return build(root)
    entries = _pending(root)
    if not entries:
        return tables
    ops = [_op_from_disk(root, entry["kind"], entry["name"]) for _, entry in entries]
    captures, derived = _resolve(tables["captures"].to_pylist(), tables["derived"].to_pylist(), ops)
    return assemble(captures, derived, read_audits(root))


def _update(root: Path, drop: Callable[[dict[str, Any]], bool], add_captures: list[dict[str, Any]],
            add_derived: list[dict[str, Any]], drop_derived: Callable[[dict[str, Any]], bool]) -> int:
    """Write every table afresh with rows dropped and added (the segments folded in);
    returns how many segment files there were."""
    with archive_lock(root):
        # Listed once: under the lock no other writer adds or removes a segment.
        segments = _segment_files(root)
        current = _current_rows(root, segments)
        if current is None:
            rebuild(root)
            return len(segments)
        captures = [r for r in current[0] if not drop(r)] + add_captures
        derived = [r for r in current[1] if not drop_derived(r)] + add_derived
        _write_tables(root, assemble(captures, derived, read_audits(root)))
        _remove_segments(root, segments)
        return len(segments)


def record_capture(root: str | Path, capture_id: str) -> None:
    """Update the catalog for ``captures/<capture_id>`` after a commit or a new derived
    version (re-reads that package; other rows are kept)."""
    root = Path(root).resolve()
    package = contained_path(root / "captures", safe_component(capture_id))
    if not package.is_dir():
        raise FileNotFoundError(f"no archived capture {package.name} under {root}")
    journal_capture(root, package.name)
    apply_journal(root)


# -- the journal: catalog updates of a batch, folded in together -----------------
#
# A worker that has just moved a package into captures/ (or an original into
# quarantine/ or failed/) writes one small file naming it under catalog/journal/.
# apply_journal folds every pending entry into the tables in one write and removes
# them; load() does so before reading. A batch of thousands then rewrites the tables
# a few times, not once per capture, and a run killed between the move and the
# fold loses nothing: the entry is still there for the next reader or writer.

JOURNAL_DIR = ("catalog", "journal")
_JOURNAL_KINDS = ("capture", "quarantine", "failed")


def journal_path(root: str | Path) -> Path:
    return Path(root).resolve().joinpath(*JOURNAL_DIR)


def _journal(root: str | Path, kind: str, name: str, staging: str | Path | None = None) -> Path:
    folder = journal_path(root)
    folder.mkdir(parents=True, exist_ok=True)
    entry = folder / f"{kind}-{safe_component(name)}-{uuid.uuid4().hex[:8]}.json"
    content: dict[str, Any] = {"kind": kind, "name": name, "written_ns": time.time_ns()}
    if staging is not None:
        content["staging"] = Path(staging).name
    write_json_atomic(entry, content)
    return entry


def journal_capture(root: str | Path, capture_id: str, *, staging: str | Path | None = None) -> Path:
    """Note that ``captures/<capture_id>`` was committed or gained a derived version.

    With ``staging`` (the ``.staging/pkg-*`` package about to be moved there) the
    entry is written before the move: a writer killed right after the rename leaves
    the entry, and the next reader folds the capture in. Until the move is done (the
    package still in staging) the entry waits; once the package is gone without
    having moved (discarded, swept), the entry is dropped.
    """
    return _journal(root, "capture", capture_id, staging)


def journal_quarantine(root: str | Path, sha256: str, *, failed: bool = False,
                       staging: str | Path | None = None) -> Path:
    """Note that ``quarantine/<sha256>`` (``failed/<sha256>`` with ``failed``) was
    filed; ``staging`` as for :func:`journal_capture`."""
    return _journal(root, "failed" if failed else "quarantine", sha256, staging)


def _entry_location(root: Path, entry: dict[str, Any]) -> Path:
    kind = entry["kind"]
    parent = {"capture": "captures", "quarantine": "quarantine", "failed": "failed"}[kind]
    return contained_path(root / parent, safe_component(entry["name"]))


def _settled(root: Path, entry: dict[str, Any]) -> bool:
    """Whether a journal entry can be folded and dropped: it announces no move, its
    move is done, or its move will never be (the staging package is gone)."""
    staging = entry.get("staging")
    if not isinstance(staging, str):
        return True
    if os.path.lexists(_entry_location(root, entry)):
        return True
    # The staging folder's own name, as mkdtemp made it: passed through safe_component,
    # a name ending in "_" would lose it and the package would look gone.
    if staging in ("", ".", "..") or "/" in staging or "\x00" in staging:
        return True  # not a staging folder's name: no move of ours to wait for
    return not os.path.lexists(root / ".staging" / staging)


def _pending(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    folder = root.joinpath(*JOURNAL_DIR)
    if not folder.is_dir():
        return []
    entries = []
    for path in folder.glob("*.json"):
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # a temporary file being renamed in, or gone meanwhile
        if entry.get("kind") in _JOURNAL_KINDS and isinstance(entry.get("name"), str):
            entries.append((path, entry))
    return sorted(entries, key=lambda e: (e[1].get("written_ns", 0), e[0].name))


def has_pending(root: str | Path) -> bool:
    folder = journal_path(root)
    return folder.is_dir() and any(folder.glob("*.json"))


# -- segments: the rows of each fold, appended beside the tables ---------------------
#
# A fold does not rewrite the tables: it writes the rows it re-read from disk as one
# segment under catalog/segments/, a JSON file of operations applied in order after the
# tables (drop the rows a key names, then add rows). Its cost is that of its own
# entries, whatever the size of the archive. Readers apply the segments whose
# base_generation is the tables' generation tag. Once the segments hold a quarter as
# many captures as the tables (and at least COMPACT_MIN_ROWS), a fold writes the tables
# afresh with them and removes them: each rewrite of n rows comes after n/4 appended
# ones, so the rewrites cost a constant per appended capture. A writer killed between
# the new tables and the removal leaves segments of an older generation, which every
# reader ignores and the next writer removes.

SEGMENTS_DIR = ("catalog", "segments")
SEGMENT_FORMAT = "mocap-archive catalog segment"
COMPACT_MIN_ROWS = 64
COMPACT_SHARE = 0.25
_SEGMENT_NAME = re.compile(r"^(\d{20})-(\d+)-[0-9a-f]{8}\.json$")


def segments_path(root: str | Path) -> Path:
    return Path(root).resolve().joinpath(*SEGMENTS_DIR)


def _segment_files(root: Path) -> list[tuple[Path, int]]:
    """The segment files in the order they were written, each with its row count (in
    its name, so that deciding on a rewrite reads no segment)."""
    folder = root.joinpath(*SEGMENTS_DIR)
    if not folder.is_dir():
        return []
    found = []
    for path in folder.iterdir():
        match = _SEGMENT_NAME.match(path.name)
        if match:
            found.append((path, int(match.group(2))))
    return sorted(found, key=lambda f: f[0].name)


def _segment_ops(root: Path, generation: str, segments: list[tuple[Path, int]] | None = None,
                 ) -> list[dict[str, Any]]:
    """The operations of every segment folded onto tables of ``generation``, in order;
    ``segments`` the segment files as :func:`_segment_files` lists them (listed here
    when not given)."""
    ops: list[dict[str, Any]] = []
    for path, _ in _segment_files(root) if segments is None else segments:
        try:
            segment = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise CatalogError(f"{path}: unreadable catalog segment ({exc}); "
                               "`mocap-archive catalog --rebuild` rebuilds the catalog from the archive") from exc
        if segment.get("base_generation") == generation:
            ops.extend(segment["ops"])
    return ops


SEGMENT_COUNT_FILE = "rows.json"


def _segment_rows(root: Path, generation: str) -> int:
    """How many capture rows the segments of ``generation`` hold: from the running count
    each fold keeps, so that deciding on a rewrite lists no folder; counted from the
    segments' names when the count is missing or of another generation."""
    try:
        count = json.loads(root.joinpath(*SEGMENTS_DIR, SEGMENT_COUNT_FILE).read_text())
        if count.get("base_generation") == generation and isinstance(count.get("rows"), int):
            return count["rows"]
    except (OSError, ValueError, AttributeError):
        pass
    return sum(n for _, n in _segment_files(root))


def _remove_segments(root: Path, segments: list[tuple[Path, int]]) -> None:
    """Remove the running count and ``segments`` (as :func:`_segment_files` lists them)."""
    root.joinpath(*SEGMENTS_DIR, SEGMENT_COUNT_FILE).unlink(missing_ok=True)
    for path, _ in segments:
        path.unlink(missing_ok=True)


def _op_from_disk(root: Path, kind: str, name: str) -> dict[str, Any]:
    """What one journal entry changes in the catalog, re-read from disk as it is now:
    the keys of the rows it replaces and the rows that replace them."""
    op: dict[str, Any] = {"kind": kind, "name": name, "drop_capture_ids": [], "drop_sha256": [],
                          "drop_locations": [], "captures": [], "derived": []}
    if kind == "capture":
        package = contained_path(root / "captures", safe_component(name))
        if not package.is_dir():
            return op
        row, rows = capture_rows(package)
        # A row of the same content elsewhere (failed/, retried and now archived) goes too.
        op.update(drop_capture_ids=[package.name], drop_sha256=[row["sha256"]] if row["sha256"] else [],
                  captures=[row], derived=rows)
        return op
    folder = contained_path(root / ("failed" if kind == "failed" else "quarantine"), safe_component(name))
    op["drop_locations"] = [f"{folder.parent.name}/{folder.name}"]
    if folder.is_dir():
        op["captures"] = [quarantine_row(folder, "failed" if kind == "failed" else "quarantined")]
    return op


def _resolve(captures: list[dict[str, Any]], derived: list[dict[str, Any]], ops: list[dict[str, Any]],
             ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The catalog rows after ``ops`` (in order): each op drops the capture rows whose
    capture_id, sha256 or location it names and the derived rows of those capture ids,
    then adds its rows. One pass over the tables' rows, whatever the number of ops."""
    # Backwards: an op's rows survive unless a later op drops them.
    dropped_ids: set[str] = set()
    dropped_shas: set[str] = set()
    dropped_locations: set[str] = set()

    def survives(row: dict[str, Any]) -> bool:
        return not (row.get("capture_id") in dropped_ids or row.get("sha256") in dropped_shas
                    or row.get("location") in dropped_locations)

    added: list[dict[str, Any]] = []
    added_derived: list[dict[str, Any]] = []
    for op in reversed(ops):
        added.extend(r for r in op["captures"] if survives(r))
        added_derived.extend(r for r in op["derived"] if r.get("capture_id") not in dropped_ids)
        dropped_ids.update(op["drop_capture_ids"])
        dropped_shas.update(op["drop_sha256"])
        dropped_locations.update(op["drop_locations"])
    kept = [r for r in captures if survives(r)]
    kept_derived = [r for r in derived if r.get("capture_id") not in dropped_ids]
    return kept + added, kept_derived + added_derived


def _write_segment(root: Path, generation: str, ops: list[dict[str, Any]]) -> int:
    """Append ``ops`` as a segment onto tables of ``generation``; returns how many capture
    rows the segments hold now."""
    n_rows = sum(len(op["captures"]) for op in ops)
    total = _segment_rows(root, generation) + n_rows
    folder = root.joinpath(*SEGMENTS_DIR)
    write_json_atomic(folder / f"{time.time_ns():020d}-{n_rows}-{uuid.uuid4().hex[:8]}.json",
                      {"format": SEGMENT_FORMAT, "schema_version": SCHEMA_VERSION,
                       "base_generation": generation, "ops": ops}, indent=None)
    # A count left behind by a kill here is low by one segment: the rewrite comes later.
    write_json_atomic(folder / SEGMENT_COUNT_FILE, {"base_generation": generation, "rows": total}, indent=None)
    return total


def _rewrite_due(root: Path, segment_rows: int) -> bool:
    """Whether segments holding ``segment_rows`` capture rows are enough for the tables
    to be written afresh."""
    if segment_rows < COMPACT_MIN_ROWS:
        return False
    try:
        table_rows = pq.read_metadata(table_path(root, "captures")).num_rows
    except (OSError, pa.ArrowException):
        return True
    return segment_rows >= COMPACT_SHARE * table_rows


def compact(root: str | Path) -> int:
    """Write the tables afresh with every segment folded in, and remove the segments;
    returns how many segment files there were."""
    return _update(Path(root).resolve(), lambda r: False, [], [], lambda r: False)


def apply_journal(root: str | Path) -> int:
    """Fold every pending journal entry into the catalog; returns how many.

    Each entry is re-read from the archive as it is now (a failed original archived
    since is gone from ``failed/`` and its row with it). The rows go into one new
    segment; the tables are written afresh only when the segments are due for it."""
    root = Path(root).resolve()
    with archive_lock(root):
        # An entry written before its move waits until the move is done or abandoned.
        entries = [(path, entry) for path, entry in _pending(root) if _settled(root, entry)]
        if not entries:
            return 0
        generation = _stored_generation(root)
        if generation is None:
            rebuild(root)
        else:
            ops = [_op_from_disk(root, entry["kind"], entry["name"]) for _, entry in entries]
            if _rewrite_due(root, _write_segment(root, generation, ops)):
                compact(root)
        for path, _ in entries:
            path.unlink(missing_ok=True)
        return len(entries)


def record_quarantine(root: str | Path, sha256: str, *, failed: bool = False) -> None:
    """Update the catalog for ``quarantine/<sha256>`` after a refused original is filed
    (with ``failed``: for ``failed/<sha256>``, an original whose processing broke)."""
    root = Path(root).resolve()
    kind, status = ("failed", "failed") if failed else ("quarantine", "quarantined")
    folder = contained_path(root / kind, safe_component(sha256))
    if not folder.is_dir():
        raise FileNotFoundError(f"no {status} original {folder.name} under {root}")
    journal_quarantine(root, folder.name, failed=failed)
    apply_journal(root)


def forget_location(root: str | Path, location: str) -> None:
    """Drop the row of a location that no longer exists (e.g. ``failed/<sha256>``
    cleared after a successful retry)."""
    root = Path(root).resolve()
    _update(root, lambda r: r["location"] == location, [], [], lambda r: False)


def record_audit(root: str | Path, audit: dict[str, Any]) -> Path:
    """File a fixity audit (``audit_id``, ``started_utc``, ``finished_utc``, ``checked``
    locations, ``n_files``, ``n_bytes``, ``problems``) as ``audits/<audit_id>.json`` and
    refresh the catalog's fixity tables and statuses. Returns the record's path."""
    root = Path(root).resolve()
    path = contained_path(root / AUDITS_DIR, safe_component(str(audit["audit_id"])) + ".json")
    with archive_lock(root):
        write_json_atomic(path, audit)
        _update(root, lambda r: False, [], [], lambda r: False)
    return path


# -- the catalog held against the archive on disk ------------------------------------

_LOCATION_KIND = {"captures": "capture", "quarantine": "quarantine", "failed": "failed"}


def _stored_locations(root: Path) -> set[str] | None:
    """The locations the stored catalog lists; None when there is no readable one (the
    next reader rebuilds the catalog from the archive anyway)."""
    tables = _read_tables(root)
    if tables is None:
        return None
    return {loc for loc in tables["captures"].column("location").to_pylist() if loc}


def _pending_locations(root: Path) -> set[str]:
    kinds = {v: k for k, v in _LOCATION_KIND.items()}
    return {f"{kinds[e['kind']]}/{safe_component(e['name'])}" for _, e in _pending(root)}


def restore_missing_entry(root: str | Path, location: str) -> bool:
    """Journal ``location`` (``captures/<id>``, ``quarantine/<sha256>`` or
    ``failed/<sha256>``) when it is on disk but neither the catalog nor a pending
    journal entry lists it: a writer killed between the move and its journal entry
    (before entries were written ahead of the move) left it out. Returns True when
    an entry was written."""
    root = Path(root).resolve()
    parent, _, name = location.partition("/")
    if parent not in _LOCATION_KIND or not name:
        raise ValueError(f"not an archive location: {location!r}")
    if not contained_path(root / parent, safe_component(name)).is_dir():
        return False
    with archive_lock(root, shared=True):
        listed = _stored_locations(root)
        if listed is None or location in listed or location in _pending_locations(root):
            return False
    _journal(root, _LOCATION_KIND[parent], name)
    return True


def _on_disk(root: Path) -> dict[str, Path]:
    found = {}
    for parent in _LOCATION_KIND:
        folder = root / parent
        for entry in sorted(folder.iterdir()) if folder.is_dir() else []:
            if entry.is_dir() and not entry.name.startswith("."):
                found[f"{parent}/{entry.name}"] = entry
    return found


def disk_catalog_differences(root: str | Path) -> list[str]:
    """Where the catalog and the archive on disk disagree, one line each, sorted.

    Named: a bag under ``captures/`` (or a ``quarantine/`` or ``failed/`` folder)
    the catalog does not list; a catalog row whose bag or folder is gone; a row of
    an archived capture whose folder is not a bag. Pending journal entries count as
    listed, as every reader folds them in first. An archive whose catalog is missing
    or torn between writes gives one line saying so (any reader rebuilds it). Reads
    only: safe on a read-only archive, under the shared lock.
    """
    root = Path(root).resolve()
    with archive_lock(root, shared=True):
        disk = _on_disk(root)
        tables = _read_tables(root)
        if tables is None:
            if not disk:
                return []
            return [f"{CATALOG_FILE}: missing, unreadable, of an older layout or torn between two writes; "
                    "`mocap-archive catalog --rebuild` rebuilds it from the archive"]
        ops = [_op_from_disk(root, entry["kind"], entry["name"]) for _, entry in _pending(root)]
        captures, _ = _resolve(tables["captures"].to_pylist(), [], ops)
    listed = {row["location"]: row for row in captures if row.get("location")}
    problems = []
    for location in sorted(set(disk) - set(listed)):
        what = "a bag" if (disk[location] / "bagit.txt").is_file() else "a folder"
        problems.append(f"{location}: {what} on disk that the catalog does not list")
    for location, row in sorted(listed.items()):
        if location not in disk:
            problems.append(f"{location}: listed in the catalog ({row.get('status')}) but not on disk")
        elif location.startswith("captures/") and not (disk[location] / "bagit.txt").is_file():
            problems.append(f"{location}: listed in the catalog but not a bag (no bagit.txt)")
    return sorted(problems)


# -- queries --------------------------------------------------------------------------

# Statements that only read; anything else would change nothing but a throw-away copy
# (the catalog is derived from the bags) and so would mislead whoever ran it.
_READING = ("SELECT", "EXPLAIN", "PRAGMA", "CALL")


class QueryRefused(CatalogError):
    """A statement that is not a read (DELETE, COPY, CREATE ...) given to :func:`query`."""


def _check_reading(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise CatalogError(f"query failed: {exc}") from exc
    for statement in statements:
        kind = str(statement.type).rsplit(".", 1)[-1]
        if kind == "COPY":
            raise QueryRefused("COPY is not run on the catalog; to write a result to a file use "
                               "`mocap-archive query --csv OUT` or `--parquet OUT` with a SELECT")
        if kind not in _READING:
            raise QueryRefused(f"only reading statements run on the catalog (SELECT, EXPLAIN, ...), not {kind}: "
                               "it is derived from the archive and changes only through ingest, reprocess "
                               "and catalog --rebuild")


@contextmanager
def _sealed_catalog(root: str | Path, sql: str) -> Iterator[duckdb.DuckDBPyConnection]:
    """An in-memory database holding the catalog's tables, with access to files off,
    after checking that ``sql`` only reads."""
    con = duckdb.connect(":memory:")
    try:
        _check_reading(con, sql)
        for name, table in load(root).items():
            con.register("incoming", table)
            con.execute(f"CREATE TABLE {name} AS SELECT * FROM incoming")
            con.unregister("incoming")
        con.execute("CREATE VIEW catalog AS SELECT * FROM captures")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
        yield con
    finally:
        con.close()


def query(root: str | Path, sql: str) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Run ``sql`` (DuckDB dialect) over the catalog; returns (column names, rows).

    Tables: ``captures`` (also as ``catalog``), ``derived``, ``sessions``,
    ``performers``, ``pieces``, ``audits``, ``fixity_problems``. The tables are copied
    into an in-memory database whose access to files is then switched off, so a query
    can neither read nor write anything outside it. A statement that does not only
    read raises :class:`QueryRefused`; a bad query raises :class:`CatalogError` with
    DuckDB's message.
    """
    with _sealed_catalog(root, sql) as con:
        try:
            cursor = con.execute(sql)
        except duckdb.Error as exc:
            raise CatalogError(f"query failed: {exc}") from exc
        if cursor.description is None:
            return [], []
        return [d[0] for d in cursor.description], [tuple(r) for r in cursor.fetchall()]


EXPORT_FORMATS = ("csv", "parquet")


def export_query(root: str | Path, sql: str, out: str | Path, fmt: str) -> int:
    """Write the result of ``sql`` over the catalog to a new file ``out`` as CSV (with a
    header) or Parquet; returns the number of rows. ``out`` must not exist: an
    existing file is never replaced (:class:`FileExistsError`)."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; one of {', '.join(EXPORT_FORMATS)}")
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise FileExistsError(f"{out} already exists")
    with _sealed_catalog(root, sql) as con:
        try:
            result = con.sql(sql).to_arrow_table()
        except duckdb.Error as exc:
            raise CatalogError(f"query failed: {exc}") from exc
    # The sealed database may not touch files; a second one, holding only the result,
    # writes it beside the target, then a hard link puts it in place only if nothing
    # has appeared there meanwhile.
    tmp = out.parent / f".tmp-{uuid.uuid4().hex}.{fmt}"
    writer = duckdb.connect(":memory:")
    try:
        relation = writer.from_arrow(result)
        if fmt == "csv":
            relation.write_csv(str(tmp), header=True)
        else:
            relation.write_parquet(str(tmp), compression="zstd")
        os.link(tmp, out)
    finally:
        writer.close()
        tmp.unlink(missing_ok=True)
    return result.num_rows


def _cell(value: Any) -> str:
    return "" if value is None else str(value)


def format_table(columns: list[str], rows: list[tuple[Any, ...]], *, max_width: int = 48) -> str:
    """Rows as an aligned plain-text table (cells cut to ``max_width`` characters)."""
    cells = [[_cell(v) if len(_cell(v)) <= max_width else _cell(v)[: max_width - 3] + "..." for v in row]
             for row in rows]
    widths = [max([len(c), *(len(r[i]) for r in cells)]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)).rstrip(),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(lines)


def format_json(columns: list[str], rows: list[tuple[Any, ...]]) -> str:
    """Rows as a JSON array of objects (values JSON cannot hold become strings)."""
    return json.dumps([dict(zip(columns, row, strict=True)) for row in rows], indent=2, default=str)
