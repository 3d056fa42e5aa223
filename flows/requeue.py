"""Judge quarantined originals again with today's code.

A quarantine is a verdict of the code of its day: a reader that refused a file, a check
since relaxed, or (before such stops went to ``failed/``) a reader stopped by the clock.
``requeue`` takes each chosen original out of ``quarantine/<sha256>/``, runs it through
every stage as an ingest would, and files it where the result says: archived under
``captures/``, quarantined again with the new reason (and the history of its earlier
verdicts in ``report.json``), or under ``failed/`` when our side broke again.

Each requeue is a run like any other, recorded under ``runs/<utc>-requeue-<id>/``
(``inputs.jsonl``, ``results.jsonl``, ``summary.json``), and the catalog learns of
every move through its journal. The captures run one after another in this process:
a requeue concerns the few files a change of code may rescue, not a batch.

While an original is being judged it waits in ``.staging/requeue-<sha256>/held/``;
a requeue that was killed leaves it there, and the next requeue puts it back first.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from archive import catalog
from archive.store import ArchiveStore, contained_path, write_json_atomic
from flows import batches, work
from flows.ingest import read_session
from flows.jobs import CaptureUnit
from schemas.hashing import sha256_of_file
from schemas.provenance import portable_session

HOLDING_PREFIX = "requeue-"
HELD = "held"
REPORT = "report.json"


def _report(folder: Path) -> dict[str, Any]:
    try:
        value = json.loads((folder / REPORT).read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _reason(report: dict[str, Any]) -> str:
    errors = report.get("errors") or []
    return "; ".join(e.get("message", str(e)) if isinstance(e, dict) else str(e) for e in errors)


def _original_in(folder: Path) -> Path | None:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.name != REPORT)
    return files[0] if files else None


def quarantined_sha256s(archive_root: str | Path) -> list[str]:
    """Every quarantined original's sha256, sorted."""
    store = ArchiveStore(archive_root)
    return sorted(d.name for d in store.quarantine.iterdir() if d.is_dir() and (d / REPORT).is_file())


def restore_interrupted(archive_root: str | Path) -> list[str]:
    """Put back originals a killed requeue left waiting in ``.staging``; their sha256s.

    One whose content has meanwhile been filed elsewhere (archived, quarantined or
    failed) is only a leftover copy and is removed.
    """
    store = ArchiveStore(archive_root)
    restored = []
    for holding in sorted(store.staging.glob(f"{HOLDING_PREFIX}*")):
        held = holding / HELD
        sha = holding.name[len(HOLDING_PREFIX):]
        if not re.fullmatch(r"[0-9a-f]{64}", sha):
            continue
        if held.is_dir() and store.find_sha256(sha) is None and not (store.failed / sha).exists():
            os.rename(held, store.quarantine / sha)
            catalog.journal_quarantine(store.root, sha)
            restored.append(sha)
        shutil.rmtree(holding, ignore_errors=True)
    return restored


def _filed(store: ArchiveStore, result: dict[str, Any], sha: str) -> bool:
    """True when the result's original is on disk where its status says it is."""
    status = result.get("status")
    if status == "archived":
        return bool(result.get("capture_id")) and any((store.capture_dir(result["capture_id"]) / "data" /
                                                       "original").glob("*"))
    if status == "quarantined":
        return (store.quarantine / sha / REPORT).is_file()
    if status == "failed":
        return (store.failed / sha / REPORT).is_file()
    if status == "duplicate":
        return bool(result.get("capture_id")) and store.capture_dir(result["capture_id"]).is_dir()
    return False


def _session_again(session: dict[str, Any], inbox: Path | None) -> tuple[dict[str, Any], str | None]:
    """A session whose description was refused is read again from its folder, where
    staff may have put it right since; any other is taken as recorded. The report keeps
    the folder relative to the inbox, so it is read again only when ``inbox`` is given
    (reports of earlier versions kept it absolute). Returns the session and, when it
    could not be read again, a warning saying why."""
    if session.get("kind") != "invalid":
        return session, None
    recorded = Path(str(session.get("folder") or ""))
    folder = recorded if recorded.is_absolute() else (inbox / recorded if inbox is not None else None)
    if folder is None:
        return session, "its session description was refused: give --inbox DIR to read it again from the inbox"
    if not folder.is_dir():
        return session, f"its session folder {folder} is gone: the description was not read again"
    if recorded.is_absolute():  # a report of an earlier version: judged under its own inbox
        return read_session(folder, [folder]), None
    # Relative to the inbox, as the report kept it, so the record stays as recorded.
    return portable_session(read_session(folder, [inbox]), inbox), None


def requeue_one(store: ArchiveStore, sha: str, run_name: str, *,
                accept_flagged_samples: bool = False, inbox: Path | None = None) -> dict[str, Any]:
    """Judge one quarantined original again; its result, with the earlier verdict.
    ``accept_flagged_samples`` as for ingest: the samples the recorder flagged invalid
    are admitted, coded 254 (a capture quarantined for having no measured sample may
    then be archived). ``inbox``: the inbox root it was delivered under, where a
    refused session description is read again."""
    folder = contained_path(store.quarantine, sha)
    report = _report(folder)
    previous = _reason(report)
    base = {"sha256": sha, "path": report.get("path"), "previous_status": "quarantined",
            "previous_reason": previous, "capture_id": None, "reader": None, "frames": None, "points": None,
            "rate": None, "warnings": []}
    original = _original_in(folder) if folder.is_dir() else None
    if original is None:
        return {**base, "status": "not-found", "errors": [f"{sha}: no quarantined original"]}
    if sha256_of_file(original) != sha:
        # Never move or judge bytes that are not the ones quarantined: fixity's case.
        return {**base, "status": "not-found",
                "errors": [f"{sha}: quarantine/{sha}/{original.name} does not match its sha256; left in place"]}
    holding = store.staging / f"{HOLDING_PREFIX}{sha}"
    holding.mkdir()
    held = holding / HELD
    os.rename(folder, held)
    role = report.get("role")
    session, unread = _session_again(report.get("session") or {"kind": "loose"}, inbox)
    recorded_path = report.get("path") or original.name
    if report.get("inbox") or Path(recorded_path).is_absolute():  # a report of an earlier version
        where = {"delivered_inbox": report.get("inbox")}
    else:  # its path and session relative to the inbox already (``--inbox`` only finds the folder)
        where = {"delivered_as": recorded_path}
    unit = CaptureUnit(path=recorded_path, read_from=str(held / original.name), session=session, role="loose",
                       anchor_event="requeued", accept_flagged_samples=accept_flagged_samples, **where)
    result = work.archive_capture(unit, str(store.root))
    if unread:
        result["warnings"] = [*result.get("warnings", []), unread]
    if role == "dynamic":
        result["warnings"] = [*result.get("warnings", []),
                              "judged again on its own: its session's static trial was not used"]
    if not _filed(store, result, sha):
        os.rename(held, folder)
        shutil.rmtree(holding, ignore_errors=True)
        return {**base, **result, "status": "quarantined", "previous_status": "quarantined",
                "errors": [*result.get("errors", []), f"{sha}: requeue left the original in quarantine"]}
    if result["status"] == "quarantined":
        history = [*report.get("requeued", []),
                   {"run": run_name, "utc": datetime.now(UTC).isoformat(timespec="seconds"),
                    "previous_reason": previous}]
        write_json_atomic(store.quarantine / sha / REPORT, {**_report(store.quarantine / sha), "requeued": history})
    shutil.rmtree(holding, ignore_errors=True)
    # The quarantine row goes (archived, failed) or is re-read (a new reason).
    catalog.journal_quarantine(store.root, sha)
    return {**base, **result, "previous_status": "quarantined", "previous_reason": previous}


def requeue(archive_root: str | Path, sha256s: list[str] | None = None, *,
            all_quarantined: bool = False, accept_flagged_samples: bool = False, inbox: Path | None = None
            ) -> tuple[Path | None, list[dict[str, Any]]]:
    """Judge quarantined originals again: those named by ``sha256s``, or every one with
    ``all_quarantined``. Returns the run folder (None when there was nothing to do)
    and one result per original, as ingest gives them plus ``previous_status`` and
    ``previous_reason``. An sha256 not in quarantine gets status ``not-found``.
    ``accept_flagged_samples`` is passed to every capture (see ``requeue_one``) and
    recorded in the run's summary; ``inbox`` as for ``requeue_one``."""
    store = ArchiveStore(archive_root)
    restore_interrupted(store.root)
    chosen = quarantined_sha256s(store.root) if all_quarantined else list(dict.fromkeys(sha256s or []))
    units = ({"index": i, "key": f"requeue:{sha}", "sha256": sha} for i, sha in enumerate(chosen))
    folder, total = batches.plan_batch(store.root, "requeue", units)
    if folder is None:
        return None, []
    started = time.perf_counter()
    log = batches.ResultLog(folder)
    results = []
    try:
        for unit in batches.read_lines(folder / batches.INPUTS):
            sha = str(unit["sha256"]).lower()
            if not re.fullmatch(r"[0-9a-f]{64}", sha):
                result = {"sha256": sha, "status": "not-found", "errors": [f"{sha!r} is not a sha256"]}
            else:
                result = requeue_one(store, sha, folder.name, accept_flagged_samples=accept_flagged_samples,
                                     inbox=inbox)
            result["index"] = unit["index"]
            log.append(result)
            results.append(result)
    finally:
        log.close()
        catalog.apply_journal(store.root)
    summary = {"run": folder.name, "kind": "requeue", "units": total, "counts": log.counts,
               "seconds": round(time.perf_counter() - started, 3), "executor": "in-process", "results": str(log.path)}
    if accept_flagged_samples:
        summary["overrides"] = {"accept_flagged_samples": True}
    write_json_atomic(folder / batches.SUMMARY, summary)
    return folder, results


def requeue_command(archive: Path, sha256s: list[str], all_quarantined: bool, as_json: bool, *,
                    accept_flagged_samples: bool = False, inbox: Path | None = None) -> int:
    """``mocap-archive requeue``: print the results; exit 0 when every original was
    filed (archived, quarantined or duplicate), 1 when one failed on our side, 2 when
    the archive or an sha256 was not found."""
    if not (archive / "captures").is_dir():
        print(f"mocap-archive requeue: {archive} is not an archive (no captures/)", file=sys.stderr)
        return 2
    if not sha256s and not all_quarantined:
        print("mocap-archive requeue: name quarantined sha256s or give --all-quarantined", file=sys.stderr)
        return 2
    if inbox is not None and not inbox.is_dir():
        print(f"mocap-archive requeue: --inbox {inbox} is not a folder", file=sys.stderr)
        return 2
    folder, results = requeue(archive, sha256s, all_quarantined=all_quarantined,
                              accept_flagged_samples=accept_flagged_samples, inbox=inbox)
    if as_json:
        json.dump([{k: r.get(k) for k in (*work.RESULT_KEYS, "previous_status", "previous_reason")}
                   for r in results], sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for r in results:
            archived_as = r.get("capture_id") if r["status"] in ("archived", "duplicate") else None
            print(f"{r['sha256']}: {r['status']}" + (f" as {archived_as}" if archived_as else ""))
            for e in r.get("errors") or []:
                print(f"    error: {e}")
        if folder is None:
            print("nothing in quarantine")
        else:
            print(f"results: {folder / batches.RESULTS}")
    if any(r["status"] == "not-found" for r in results):
        return 2
    return 1 if any(r["status"] == "failed" for r in results) else 0
