"""One unit of parallel work: a capture through every stage, or one capture re-processed.

These are plain functions of small dicts (paths, hashes, parameters), with no Prefect:
they run wherever a worker is (this process, a local Dask worker process, a Dask worker
on another host that sees the same archive root) and return a small result dict. The
Prefect layer (``flows/pipeline.py``, ``flows/reprocess.py``) only schedules them and
records their outcome.

Per capture: archive the original (sha256 checked after the copy, before anything
else) -> ingest -> validate -> gap fill -> skeleton -> motion (FK/IK) -> export -> QC
page -> package. Everything is built in a staging package beside the archive and moved
into ``captures/`` by one rename at the end; a refused capture goes to ``quarantine/``,
a capture whose processing broke on our side to ``failed/`` (retried next time).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import tempfile
import time
import traceback
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

from archive import bagging, catalog
from archive.carriers import load_capture
from archive.layout import derived_version, original_member
from archive.store import (
    ArchiveStore,
    Staged,
    displayable,
    displayable_tree,
    latest_version_key,
    write_json_atomic,
)
from flows import stages
from flows.allocator import keep_freed_memory_for_reuse
from flows.ingest import refusal_reason
from flows.jobs import CaptureJob, CaptureResult, CaptureUnit, ReprocessPlan
from schemas.errors import InputFileError, InputRefused, SessionFileError
from schemas.hashing import sha256_of_file
from schemas.provenance import host_label, inbox_relative, portable_session

T = TypeVar("T")

# Archive writes that fail on I/O (a busy network filesystem) are tried this often.
IO_ATTEMPTS = 3
IO_RETRY_DELAY_S = 1.0
# Ingests in a row whose readers our bounds stopped before a file is judged unreadable.
MAX_UNJUDGED_TRIES = 3

RESULT_KEYS = ("path", "sha256", "status", "capture_id", "reader", "frames", "points", "rate", "errors",
               "warnings")


def worker_identity() -> dict[str, Any]:
    """Which process did the work: recorded with every stage, never in derived files."""
    return {"host": socket.gethostname(), "pid": os.getpid()}


@contextmanager
def single_threaded_numerics():
    """BLAS and OpenMP pools held to one thread while a capture is processed.

    A worker is one core's worth of work; several BLAS threads per worker only contend
    for the same cores. One thread also makes the floating-point summation order the
    same in every kind of worker, so parallel and sequential runs write the same bytes.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


def _with_io_retries(fn: Callable[[], T]) -> T:
    for attempt in range(IO_ATTEMPTS):
        try:
            return fn()
        except InputFileError:
            raise
        except OSError:
            if attempt == IO_ATTEMPTS - 1:
                raise
            time.sleep(IO_RETRY_DELAY_S)
    raise AssertionError("unreachable")


def stage_log_entry(outcome: stages.StageOutcome) -> dict[str, Any]:
    """What a run records of one stage: its outcome and the process that ran it."""
    identity = worker_identity()
    record = {"status": outcome.status, "seconds": round(outcome.seconds, 4), "note": outcome.note,
              "worker_pid": identity["pid"], "worker_host": identity["host"]}
    if outcome.summary:
        record["summary"] = _finite_or_none(outcome.summary)
    return record


def _finite_or_none(value: Any) -> Any:
    """A stage summary with NaN and infinities as None: JSON (and provenance.json)
    has no such numbers, and a summary of a capture with no measured hip is NaN."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _record(job: CaptureJob, stage: str, outcome: stages.StageOutcome) -> CaptureJob:
    return replace(job, stages={**job.stages, stage: stage_log_entry(outcome)})


def archive_original(job: CaptureJob, archive_root: str) -> CaptureJob:
    """Hash the source, recognise a duplicate, copy it into a staging package verified."""
    store = ArchiveStore(archive_root)
    if job.inbox:
        # Checked again here: a link may have been swapped since the batch was planned.
        reason = refusal_reason(Path(job.path), Path(job.inbox))
        if reason is not None:
            raise InputRefused(job.path, reason)
    # ``read_from``: where the bytes are when they are not at ``path`` any more (an
    # original taken back out of quarantine to be judged again).
    source = job.read_from or job.path
    sha = sha256_of_file(source)
    earlier = store.find_sha256(sha)
    if earlier is not None:
        status, name = earlier
        location = f"{'captures' if status == 'archived' else 'quarantine'}/{name}"
        # Moved in by a writer killed before it told the catalog: told now.
        restored = catalog.restore_missing_entry(archive_root, location)
        if status == "archived" and (store.failed / sha).is_dir():
            # Left by a writer killed between archiving a retried failure and clearing it.
            store.clear_failed(sha)
            catalog.journal_quarantine(archive_root, sha, failed=True)
        return replace(job, sha256=sha, duplicate_of=tuple(earlier), catalog_restored=location if restored else None)
    staged = store.stage_original(source, sha)
    work = staged.staging_dir / "work"
    work.mkdir()
    return replace(job, sha256=sha, staging_dir=str(staged.staging_dir), original=str(staged.original),
                   capture_id=staged.capture_id, work=str(work))


def check_session(job: CaptureJob) -> CaptureJob:
    """Refuse a trial whose session description was refused when the batch was planned.

    Run once the original is staged (hashed and copied), so the trial is quarantined
    with its original kept and the reason recorded, like any refused file; the other
    sessions of the batch go on."""
    session = job.session or {}
    if session.get("kind") != "invalid":
        return job
    path = displayable(job.path)
    message = f"{path}: its session description {session.get('file')} was refused: {session.get('reason')}"
    return replace(job, error={"kind": SessionFileError.kind, "path": path, "message": message})


def ingest(job: CaptureJob) -> CaptureJob:
    """Parse the archived copy in a child process and fix the derivation chain."""
    accept_flagged = job.accept_flagged_samples
    try:
        capture, outcome = stages.run_ingest(Path(job.original), Path(job.work), stages.INGEST_TIMEOUT_S,
                                             sha256=job.sha256, accept_flagged_samples=accept_flagged)
    except InputFileError as exc:
        if not exc.judges_file:
            raise  # our bound stopped the reader: failed/, retried, never quarantined
        return replace(job, error={**exc.to_dict(), "path": job.path, "message": f"{job.path}: {exc.reason}"})
    markerset = stages.detect_markerset(capture.labels, (job.session or {}).get("marker_set"))
    parameters = stages.stage_parameters(markerset=markerset, sha256=job.sha256, static_sha256=job.static_sha256,
                                         accept_flagged_samples=accept_flagged)
    job = replace(job, reader=capture.reader, markerset=markerset, parameters=parameters,
                  frames=capture.n_frames, points=capture.n_points, rate=capture.rate)
    return _record(job, "ingest", outcome)


def delivered_inbox(job: CaptureUnit) -> str | None:
    """The inbox root a capture was delivered under (``delivered_inbox``: recorded for
    an original judged again after it left the inbox)."""
    return job.inbox or job.delivered_inbox


def delivered_path(job: CaptureUnit) -> str:
    """The capture's source path relative to its inbox root, as the archive records it."""
    if job.delivered_as is not None:
        return displayable(job.delivered_as)
    return displayable(inbox_relative(job.path, delivered_inbox(job)))


def portable_report(report: dict[str, Any], job: CaptureUnit, staged: Staged, archive_root: str) -> dict[str, Any]:
    """A quarantine or failure report as the archive keeps it: the source path relative
    to the inbox, the host label, the session's paths relative, every text
    :func:`displayable` (as :func:`displayable_tree` makes it) and no machine path in
    any message (the delivered path, the staged copy, the inbox and archive roots are
    rewritten; a traceback keeps the code's own paths, which say where the fault is)."""
    relative = delivered_path(job)
    inbox = delivered_inbox(job)
    prefixes = [(displayable(job.path), relative),
                (displayable(str(staged.original)), original_member(staged.original.name))]
    prefixes += [(displayable(str(root)) + os.sep, "") for root in (Path(archive_root), Path(archive_root).resolve())]
    if inbox:
        prefixes += [(displayable(str(root)) + os.sep, "") for root in (Path(inbox), Path(inbox).resolve())]

    # One walk does both: each text made displayable, then its machine paths rewritten.
    def rewrite(value: Any) -> Any:
        if isinstance(value, str):
            value = displayable(value)
            for old, new in prefixes:
                value = value.replace(old, new)
            return value
        if isinstance(value, dict):
            return {displayable(k) if isinstance(k, str) else k: rewrite(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [rewrite(v) for v in value]
        return value

    kept = {k: v for k, v in report.items() if k not in ("inbox", "session", "path")}
    return {**rewrite(kept), "path": relative, "source_host": host_label(), "session": archived_session(job)}


def archived_session(job: CaptureUnit) -> dict[str, Any]:
    """The job's session as the archive records it: its paths relative to the inbox."""
    if job.delivered_as is not None:
        return dict(job.session or {})  # taken back from a report that keeps it relative already
    return portable_session(job.session, delivered_inbox(job))


def validate(job: CaptureJob, expected_labels: list[str] | None = None) -> CaptureJob:
    report, outcome = stages.run_validate(Path(job.work), source_path=delivered_path(job),
                                          expected_labels=expected_labels)
    job = _record(replace(job, validation_status=report["status"],
                          warnings=tuple(w["message"] for w in report["warnings"])), "validate", outcome)
    if report["errors"]:
        return replace(job, error={"kind": "validation", "path": job.path,
                                   "message": "; ".join(f"{job.path}: {e['message']}" for e in report["errors"]),
                                   "report": report})
    return job


def gapfill(job: CaptureJob) -> CaptureJob:
    reference = load_capture(Path(job.static_work)) if job.static_work else None
    return _record(job, "gapfill", stages.run_gapfill(Path(job.work), reference, job.parameters["gapfill"]))


def skeleton(job: CaptureJob) -> CaptureJob:
    static_work = Path(job.static_work) if job.static_work else None
    return _record(job, "skeleton", stages.run_skeleton(Path(job.work), static_work, job.markerset))


def motion(job: CaptureJob) -> CaptureJob:
    outcome = stages.run_motion(Path(job.work), job.markerset, job.parameters["motion"])
    return _record(job, "motion", outcome)


def export(job: CaptureJob, flow_run_id: str | None) -> CaptureJob:
    # Made once per capture: the files written here, the QC page and provenance.json
    # all carry this same record.
    provenance = stages.capture_provenance(
        sha256=job.sha256, original_name=Path(job.original).name, parameters=job.parameters,
        markerset=job.markerset, reader=job.reader, session=archived_session(job),
        flow_run_id=flow_run_id, work=Path(job.work),
        delivery={"path": delivered_path(job), "host": host_label()})
    return _record(replace(job, provenance=provenance), "export", stages.run_export(Path(job.work), provenance))


def report(job: CaptureJob) -> CaptureJob:
    facts = {"capture id": job.capture_id, "version key": job.provenance["version_key"]}
    title = f"QC report: {displayable(Path(job.path).name)}"
    return _record(job, "report", stages.run_report(Path(job.work), title, facts, job.stages,
                                                    provenance=job.provenance))


def _staged(job: CaptureJob) -> Staged:
    """The staging package ``archive_original`` made for ``job``."""
    return Staged(Path(job.staging_dir), Path(job.original), job.sha256, job.capture_id)


def package(job: CaptureJob, archive_root: str) -> CaptureResult:
    """Move the finished package into ``captures/`` (or the original into quarantine).

    The catalog learns of it through its journal (``catalog.journal_capture``): one small
    file per capture, folded into the tables in batches, so a batch of thousands does
    not rewrite the tables thousands of times.
    """
    store = ArchiveStore(archive_root)
    result: CaptureResult = {"path": job.path, "sha256": job.sha256, "capture_id": job.capture_id,
                             "reader": job.reader, "frames": job.frames, "points": job.points, "rate": job.rate,
                             "errors": [], "warnings": [*job.session_warnings, *job.warnings], "stages": job.stages}
    session = job.session or {}
    if session.get("warning"):  # as recorded by earlier versions
        result["warnings"].append(session["warning"])
    if job.duplicate_of is not None:
        status, earlier = job.duplicate_of
        warnings = [f"same sha256 as the {status} {earlier}"]
        if job.catalog_restored:
            warnings.append(f"{job.catalog_restored} was missing from the catalog: listed again")
        return {**result, "status": "duplicate", "capture_id": earlier if status == "archived" else None,
                "warnings": warnings}
    staged = _staged(job)
    if job.error is not None:
        refusal = job.error.get("report") or {"status": "error", "path": job.path, "sha256": job.sha256,
                                              "errors": [job.error], "warnings": result["warnings"]}
        # Kept so that the original can be judged again later as the trial it was.
        refusal = portable_report({**refusal, "role": job.role}, job, staged, archive_root)
        # Journaled ahead of the move: a kill right after it leaves the entry behind.
        catalog.journal_quarantine(archive_root, job.sha256, staging=staged.staging_dir)
        where = store.quarantine_staged(staged, refusal)
        return {**result, "status": "quarantined", "errors": [job.error["message"]], "quarantine": str(where)}
    provenance = {**job.provenance, "stages": job.stages}
    chain, key = provenance["chain"], provenance["version_key"]
    work = Path(job.work)
    write_json_atomic(work / "provenance.json", provenance)
    derived = derived_version(staged.staging_dir, key)
    derived.parent.mkdir(parents=True, exist_ok=True)
    work.rename(derived)
    record = {
        "capture_id": job.capture_id, "sha256": job.sha256,
        "original": original_member(Path(job.original).name), "source_path": delivered_path(job),
        "source_host": host_label(),
        "session": archived_session(job), "role": job.role, "markerset": job.markerset,
        "static_capture_id": job.static_capture_id, "reader": job.reader,
        "validation_status": job.validation_status,
        "derived": {key: {"chain": chain, "parameters": job.parameters, "created_utc": provenance["created_utc"],
                          "stages": job.stages, "sequence": 0}},
    }
    bagging.make_package_bag(staged.staging_dir, record)
    # Journaled ahead of the rename, naming the staging package: a kill between the
    # rename and anything after it leaves the entry, and the next reader lists the
    # capture. The entry waits while the package is still in staging.
    catalog.journal_capture(archive_root, job.capture_id, staging=staged.staging_dir)
    try:
        # The commit anchors the bag; a requeue says so in the anchor log.
        target = store.commit(staged, record, event=job.anchor_event)
    except FileExistsError:
        store.discard(staged)
        return {**result, "status": "duplicate",
                "warnings": [*result["warnings"], "archived meanwhile by another writer"]}
    store.clear_failed(job.sha256)
    return {**result, "status": "archived", "package": str(target), "version_key": key,
            "derived_dir": str(derived_version(target, key))}


def _earlier_unjudged_tries(store: ArchiveStore, sha256: str | None) -> int:
    """How many ingests in a row stopped this content's readers on our bounds."""
    if not sha256:
        return 0
    try:
        failure = json.loads((store.failed / sha256 / "report.json").read_text())
    except (OSError, ValueError):
        return 0
    tries = failure.get("unjudged_tries") if isinstance(failure, dict) else None
    return tries if isinstance(tries, int) and tries > 0 else 0


def failure_result(job: CaptureUnit, staged_job: CaptureJob | None, archive_root: str,
                   exc: BaseException) -> CaptureResult:
    """A capture whose processing broke unexpectedly: reported, its original kept under
    ``failed/`` for the next ingest to retry, never dropped.

    A reader stopped by our bounds is a failure too, but one that repeats on every try
    is the file's doing (some damage sends a reader into an endless loop): on the
    ``MAX_UNJUDGED_TRIES``-th ingest in a row it is quarantined, naming the tries, and
    ``mocap-archive requeue`` can try it again later.
    """
    store = ArchiveStore(archive_root)
    sha = staged_job.sha256 if staged_job else None
    unjudged = isinstance(exc, InputFileError) and not exc.judges_file
    tries = _earlier_unjudged_tries(store, sha) + 1 if unjudged else 0
    quarantine = unjudged and tries >= MAX_UNJUDGED_TRIES
    if quarantine:
        message = (f"{job.path}: {exc.reason}, on {tries} ingests in a row: refused as a file the readers "
                   "cannot finish")
        kind = exc.kind
    elif unjudged:
        message = f"{job.path}: not judged, tried again by the next ingest (try {tries}): {exc.reason}"
        kind = exc.kind
    else:
        message = f"{job.path}: internal error: {type(exc).__name__}: {exc}"
        kind = "internal"
    result = {"path": job.path, "sha256": sha, "status": "quarantined" if quarantine else "failed",
              "capture_id": None, "reader": None, "frames": None, "points": None, "rate": None,
              "errors": [message], "warnings": [], "stages": staged_job.stages if staged_job else {}}
    if staged_job and staged_job.staging_dir and Path(staged_job.original).exists():
        staged = _staged(staged_job)
        failure = {"status": "error", "path": job.path, "sha256": staged.sha256,
                   "errors": [{"kind": kind, "path": job.path, "message": message,
                               "traceback": "".join(traceback.format_exception(exc))[-4000:]}], "warnings": [],
                   "role": job.role}
        if unjudged:
            failure["unjudged_tries"] = tries
        failure = portable_report(failure, job, staged, archive_root)
        if quarantine:
            catalog.journal_quarantine(archive_root, staged.sha256, staging=staged.staging_dir)
            result["quarantine"] = str(store.quarantine_staged(staged, failure))
            store.clear_failed(staged.sha256)
            catalog.journal_quarantine(archive_root, staged.sha256, failed=True)
            return displayable_tree(result)
        catalog.journal_quarantine(archive_root, staged.sha256, failed=True, staging=staged.staging_dir)
        result["failed"] = str(store.quarantine_staged(staged, failure, failed=True))
    elif quarantine:
        result["status"] = "failed"  # nothing staged to quarantine: the source is left as it was
    return displayable_tree(result)


def refused_result(job: CaptureUnit, exc: InputRefused) -> CaptureResult:
    """An input not taken at all (a link out of the inbox, a dangling link): reported
    with the reason; nothing of it enters the archive."""
    return displayable_tree({"path": job.path, "sha256": None, "status": "refused", "capture_id": None,
                             "reader": None, "frames": None, "points": None, "rate": None,
                             "errors": [f"{job.path}: {exc.reason}"], "warnings": [], "stages": {}})


def archive_capture(unit: CaptureUnit, archive_root: str, flow_run_id: str | None = None) -> CaptureResult:
    """One capture through every stage into the archive; returns its result.

    ``unit``: ``path`` (the file as the user gave it), ``session`` (its fields),
    ``role`` (static, dynamic or loose) and, for a dynamic trial, ``static_work`` (the
    static trial's archived derived directory), ``static_sha256``, ``static_capture_id``;
    ``accept_flagged_samples`` True admits the samples the recorder flagged invalid
    (the override ``--accept-flagged-samples``, recorded in the ingest parameters and
    the provenance).
    Never raises for one capture's trouble: a refusal is a quarantined result, a failure
    on our side a failed one with the original under ``failed/``.
    """
    started = time.perf_counter()
    keep_freed_memory_for_reuse()
    staged_job: CaptureJob | None = None
    try:
        if unit.refused:
            raise InputRefused(unit.path, unit.refused)
        with single_threaded_numerics():
            staged_job = _with_io_retries(lambda: archive_original(CaptureJob.of(unit), archive_root))
            steps = (check_session, ingest, validate, gapfill, skeleton, motion,
                     lambda j: export(j, flow_run_id), report)
            for step in steps:
                if staged_job.passing:
                    break
                staged_job = step(staged_job)
            done = staged_job
            result = _with_io_retries(lambda: package(done, archive_root))
    except InputRefused as exc:
        result = refused_result(unit, exc)
    except Exception as exc:  # one capture's failure must not lose the batch
        result = failure_result(unit, staged_job, archive_root, exc)
    # What is reported names files as they can be shown (JSON, Parquet, Prefect);
    # the batch's inputs keep each name as it is on disk.
    return {**displayable_tree(result), "worker": worker_identity(),
            "seconds": round(time.perf_counter() - started, 4)}


def static_work_of(result: CaptureResult, archive_root: str) -> str | None:
    """The derived directory of a static trial whose calibration its session's dynamic
    trials use: just archived, or archived by an earlier run (a duplicate)."""
    if result.get("status") == "archived" and result["stages"].get("skeleton", {}).get("status") == "done":
        return result["derived_dir"]
    if result.get("status") == "duplicate" and result.get("capture_id"):
        derived = latest_derived_dir(ArchiveStore(archive_root).capture_dir(result["capture_id"]))
        if (derived / "calibration.json").exists():
            return str(derived)
    return None


# -- re-processing -------------------------------------------------------------------

def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def latest_derived_dir(package_dir: Path) -> Path:
    record = json.loads((package_dir / "capture.json").read_text())
    return derived_version(package_dir, latest_version_key(record))


def _recorded_source(record: dict[str, Any]) -> str | None:
    """A bag's recorded source path; of an absolute one (bags from before paths were
    kept relative to the inbox) only the file name."""
    source = record.get("source_path")
    return inbox_relative(source, None) if isinstance(source, str) and Path(source).is_absolute() else source


def reprocess_capture(plan: ReprocessPlan, archive_root: str, flow_run_id: str | None = None) -> CaptureResult:
    """Redo the stale stages of one capture into a new derived directory (see
    ``flows.reprocess``); returns what was redone and reused."""
    started = time.perf_counter()
    keep_freed_memory_for_reuse()
    store = ArchiveStore(archive_root)
    package_dir = Path(plan.package)
    record = json.loads((package_dir / "capture.json").read_text())
    old_dir = derived_version(package_dir, plan.latest)
    static_work = None
    if plan.static_capture_id:
        static_work = str(latest_derived_dir(store.capture_dir(plan.static_capture_id)))
    holding = Path(tempfile.mkdtemp(dir=store.staging, prefix="reprocess-"))
    try:
        work = holding / plan.new_key
        work.mkdir()
        stage_log: dict[str, Any] = {}
        for name in plan.reuse:
            for file_name in stages.STAGE_BY_NAME[name].outputs:
                if (old_dir / file_name).exists():
                    _link_or_copy(old_dir / file_name, work / file_name)
            stage_log[name] = {"status": "reused", "from": plan.latest}
        provenance = stages.capture_provenance(
            sha256=record["sha256"], original_name=Path(record["original"]).name, parameters=plan.parameters,
            markerset=record.get("markerset"), reader=record.get("reader"),
            # A bag from before paths were kept relative keeps only the names.
            session=portable_session(record.get("session"), None), flow_run_id=flow_run_id,
            delivery={"path": _recorded_source(record), "host": record.get("source_host")})
        if provenance["chain"] != list(plan.chain):
            # A worker whose code is not the planner's would label its outputs with a
            # version it did not run: refuse instead (hosts of a pool on different code).
            differ = [f"{a['stage']} {a['algorithm_version']} here, {b['algorithm_version']} planned"
                      for a, b in zip(provenance["chain"], plan.chain, strict=False) if a != b]
            raise RuntimeError(f"{plan.capture_id}: this worker's stage versions differ from the plan's: "
                               f"{'; '.join(differ) or 'different stages'}")
        context = {"original": str(package_dir / record["original"]), "static_work": static_work,
                   "markerset": record.get("markerset"), "parameters": plan.parameters,
                   "provenance": provenance, "title": f"QC report: {Path(record['original']).name}",
                   "facts": {"capture id": plan.capture_id, "version key": plan.new_key},
                   "stage_log": stage_log}
        if "ingest" in plan.reuse:
            stages.note_overrides(provenance, plan.parameters, work)
        with single_threaded_numerics():
            for name in plan.rerun:
                stage_log[name] = stage_log_entry(stages.run_named_stage(name, work, context))
                if name == "ingest":
                    # Known once the capture is read again: what the override admitted.
                    stages.note_overrides(provenance, plan.parameters, work)
        provenance["stages"] = stage_log
        write_json_atomic(work / "provenance.json", provenance)
        entry = {"chain": list(plan.chain), "parameters": plan.parameters, "created_utc": provenance["created_utc"],
                 "stages": stage_log, "previous": plan.latest, "sequence": len(record["derived"])}
        bagging.add_derived_version(archive_root, plan.capture_id, work, plan.new_key, entry)
    finally:
        shutil.rmtree(holding, ignore_errors=True)
    catalog.journal_capture(archive_root, plan.capture_id)
    return {"capture_id": plan.capture_id, "version_key": plan.new_key, "previous": plan.latest,
            "stages": stage_log, "status": "reprocessed", "worker": worker_identity(),
            "seconds": round(time.perf_counter() - started, 4)}
