"""Ingest flows: originals into the archive, parsed, validated, filed or quarantined.

Each file goes: copy the original into a staging package and check its sha256 (before
anything else) -> parse in a child process -> validate -> move the package into
``captures/`` or the original into ``quarantine/``. Tasks pass paths and hashes only.
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path
from typing import Any

import yaml
from prefect import flow, get_run_logger, task
from prefect.context import get_run_context
from prefect.futures import wait

from archive.carriers import load_capture, save_capture
from archive.store import ArchiveStore, Staged, write_json_atomic
from schemas.errors import InputFileError
from schemas.hashing import sha256_of_file
from schemas.provenance import build_provenance, stage_record, version_key
from tasks import ingest as ingest_stage
from tasks import validate as validate_stage

INGEST_PARAMETERS = {"timeout_s": ingest_stage.DEFAULT_TIMEOUT_S, "readers": ["ezc3d", "c3d"]}


def _retry_on_io(task, task_run, state) -> bool:
    """Retry a task only when it failed on I/O (disk, network filesystem)."""
    try:
        state.result()
    except InputFileError:
        return False
    except OSError:
        return True
    except Exception:
        return False
    return False


def find_c3d_files(paths: list[str | Path]) -> list[Path]:
    """Every ``.c3d`` (any case) under the given files and folders, sorted, unique."""
    found: set[Path] = set()
    for p in map(Path, paths):
        if p.is_dir():
            found.update(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() == ".c3d")
        else:
            found.add(p)
    return sorted(found)


def session_of(file: Path, roots: list[Path]) -> dict[str, Any]:
    """The session a file belongs to: the nearest ``session.yaml`` at or below a root.

    A loose C3D (no ``session.yaml`` between it and the root it was found under) is a
    session of one trial.
    """
    here = file.resolve().parent
    stops = {r.resolve() for r in roots}
    while True:
        candidate = here / "session.yaml"
        if candidate.is_file():
            try:
                fields = yaml.safe_load(candidate.read_text()) or {}
                if not isinstance(fields, dict):
                    raise ValueError("not a mapping")
            except (yaml.YAMLError, ValueError) as exc:
                return {"kind": "loose", "warning": f"{candidate}: unreadable session.yaml ({exc})"}
            return {"kind": "session", "folder": str(here), **{str(k): v for k, v in fields.items()}}
        if here in stops or here.parent == here:
            return {"kind": "loose"}
        here = here.parent


@task(name="archive-original", retries=2, retry_delay_seconds=1, retry_condition_fn=_retry_on_io)
def archive_original(path: str, archive_root: str) -> dict[str, Any]:
    """Hash the source, recognise duplicates, copy it into a staging package verified."""
    store = ArchiveStore(archive_root)
    sha = sha256_of_file(path)
    earlier = store.find_sha256(sha)
    if earlier is not None:
        return {"path": path, "sha256": sha, "duplicate_of": earlier}
    staged = store.stage_original(path, sha)
    return {
        "path": path,
        "sha256": sha,
        "staging_dir": str(staged.staging_dir),
        "original": str(staged.original),
        "capture_id": staged.capture_id,
    }


@task(name="parse-c3d")
def parse_capture(ref: dict[str, Any]) -> dict[str, Any]:
    """Parse the archived copy in a child process; write the carrier to staging."""
    if "duplicate_of" in ref:
        return ref
    started = time.perf_counter()
    try:
        capture = ingest_stage.read_c3d(ref["original"], timeout_s=INGEST_PARAMETERS["timeout_s"])
    except InputFileError as exc:
        # Name the source the user gave, not the staging copy.
        return {**ref, "error": {**exc.to_dict(), "path": ref["path"], "message": f"{ref['path']}: {exc.reason}"}}
    work = Path(ref["staging_dir"]) / "work"
    carrier = save_capture(capture, work)
    return {**ref, "carrier": carrier, "reader": capture.reader, "parse_s": time.perf_counter() - started}


@task(name="validate-capture")
def validate_capture(ref: dict[str, Any], expected_labels: list[str] | None = None) -> dict[str, Any]:
    """Validate the parsed carrier; the report goes into the staging package."""
    if "duplicate_of" in ref or "error" in ref:
        return ref
    capture = load_capture(Path(ref["carrier"]["dir"]))
    report = validate_stage.validate_capture(capture, expected_labels=expected_labels)
    report["path"] = ref["path"]
    return {**ref, "report": report}


@task(name="file-capture", retries=2, retry_delay_seconds=1, retry_condition_fn=_retry_on_io)
def file_capture(ref: dict[str, Any], archive_root: str, session: dict[str, Any], flow_run_id: str | None) -> dict[str, Any]:
    """Move the package into ``captures/`` or the original into ``quarantine/``."""
    store = ArchiveStore(archive_root)
    result = {
        "path": ref["path"],
        "sha256": ref["sha256"],
        "capture_id": None,
        "reader": ref.get("reader"),
        "frames": None,
        "points": None,
        "rate": None,
        "errors": [],
        "warnings": [],
    }
    if "duplicate_of" in ref:
        status, earlier = ref["duplicate_of"]
        return {**result, "status": "duplicate", "capture_id": earlier if status == "archived" else None,
                "warnings": [f"same sha256 as the {status} {earlier}"]}
    staged = Staged(Path(ref["staging_dir"]), Path(ref["original"]), ref["sha256"], ref["capture_id"])
    session_warning = session.get("warning")
    if "error" in ref:
        report = {"status": "error", "path": ref["path"], "sha256": ref["sha256"],
                  "errors": [ref["error"]], "warnings": [session_warning] if session_warning else []}
        where = store.quarantine_staged(staged, report)
        return {**result, "status": "quarantined", "errors": [ref["error"]["message"]],
                "warnings": report["warnings"], "quarantine": str(where)}
    report = ref["report"]
    result.update(frames=report["frames"], points=report["points"], rate=report["rate"])
    result["warnings"] = [w["message"] for w in report["warnings"]] + ([session_warning] if session_warning else [])
    if report["errors"]:
        where = store.quarantine_staged(staged, report)
        return {**result, "status": "quarantined",
                "errors": [f"{ref['path']}: {e['message']}" for e in report["errors"]], "quarantine": str(where)}
    chain = [
        stage_record("ingest", ingest_stage.ALGORITHM_VERSION, INGEST_PARAMETERS),
        stage_record("validate", validate_stage.ALGORITHM_VERSION, report["parameters"]),
    ]
    key = version_key(ref["sha256"], chain)
    provenance = build_provenance(
        source_sha256=ref["sha256"], source_name=Path(ref["original"]).name, chain=chain,
        reader=ref["reader"], flow_run_id=flow_run_id, session=session,
    )
    derived = staged.staging_dir / "data" / "derived" / key
    derived.parent.mkdir(parents=True, exist_ok=True)
    (staged.staging_dir / "work").rename(derived)
    write_json_atomic(derived / "validation.json", report)
    write_json_atomic(derived / "provenance.json", provenance)
    record = {
        "capture_id": ref["capture_id"],
        "sha256": ref["sha256"],
        "original": f"data/original/{Path(ref['original']).name}",
        "source_path": ref["path"],
        "session": session,
        "derived": {key: {"chain": chain, "created_utc": provenance["created_utc"]}},
        "validation_status": report["status"],
    }
    try:
        package = store.commit(staged, record)
    except FileExistsError:
        store.discard(staged)
        return {**result, "status": "duplicate", "capture_id": ref["capture_id"],
                "warnings": [*result["warnings"], "archived meanwhile by another writer"]}
    return {**result, "status": "archived", "capture_id": ref["capture_id"], "package": str(package),
            "version_key": key}


def _account_for_failure(path: str, staged_ref: dict[str, Any] | None, archive_root: str, exc: BaseException) -> dict[str, Any]:
    """A result for a file whose tasks failed unexpectedly: quarantined, never dropped."""
    message = f"{path}: internal error: {type(exc).__name__}: {exc}"
    result = {"path": path, "sha256": (staged_ref or {}).get("sha256"), "status": "quarantined",
              "capture_id": None, "reader": None, "frames": None, "points": None, "rate": None,
              "errors": [message], "warnings": []}
    if staged_ref and "staging_dir" in staged_ref and Path(staged_ref["original"]).exists():
        staged = Staged(Path(staged_ref["staging_dir"]), Path(staged_ref["original"]),
                        staged_ref["sha256"], staged_ref["capture_id"])
        report = {"status": "error", "path": path, "sha256": staged.sha256,
                  "errors": [{"kind": "internal", "path": path, "message": message,
                              "traceback": "".join(traceback.format_exception(exc))[-4000:]}],
                  "warnings": []}
        result["quarantine"] = str(ArchiveStore(archive_root).quarantine_staged(staged, report))
    return result


@flow(name="ingest-files", log_prints=True)
def ingest_files(paths: list[str], archive_root: str, expected_labels: list[str] | None = None) -> list[dict[str, Any]]:
    """Ingest and validate every C3D under ``paths`` into ``archive_root``.

    Returns one result per input file (archived, quarantined or duplicate).
    """
    logger = get_run_logger()
    roots = [Path(p) for p in paths]
    files = find_c3d_files(paths)
    run_id = str(get_run_context().flow_run.id)
    logger.info("found %d C3D files under %d paths", len(files), len(paths))
    futures = []
    for f in files:
        session = session_of(f, roots)
        staged = archive_original.submit(str(f), archive_root)
        parsed = parse_capture.submit(staged)
        checked = validate_capture.submit(parsed, expected_labels)
        futures.append((f, staged, file_capture.submit(checked, archive_root, session, run_id)))
    wait([fut for _, _, fut in futures])
    results = []
    for f, staged, fut in futures:
        try:
            results.append(fut.result())
        except Exception as exc:  # one file's failure must not lose the others
            try:
                staged_ref = staged.result(raise_on_failure=False)
            except Exception:
                staged_ref = None
            if not isinstance(staged_ref, dict):
                staged_ref = None
            results.append(_account_for_failure(str(f), staged_ref, archive_root, exc))
    counts = {s: sum(r["status"] == s for r in results) for s in ("archived", "quarantined", "duplicate")}
    logger.info("ingest summary: %d files: %d archived, %d quarantined, %d duplicates",
                len(results), counts["archived"], counts["quarantined"], counts["duplicate"])
    for r in results:
        if r["status"] == "quarantined":
            logger.warning("quarantined %s: %s", r["path"], "; ".join(r["errors"])[:300])
    return results
