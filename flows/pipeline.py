"""Prefect flows: one capture through every stage, a session, a batch of paths.

Per capture: archive the original (sha256 checked after the copy, before anything
else) -> ingest -> validate -> gap fill -> skeleton -> motion (FK/IK) -> export ->
package. Everything is built in a staging package beside the archive and moved into
``captures/`` by one rename at the end; a refused capture goes to ``quarantine/``.
A session's static trial runs first, to calibrate the skeleton; its dynamic trials
follow, in parallel when the session runs on Dask worker processes. Tasks pass small
dicts of paths and hashes, never arrays.
"""

from __future__ import annotations

import os
import re
import traceback
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.context import get_run_context
from prefect.futures import wait
from prefect.task_runners import ThreadPoolTaskRunner

from archive import bagging, catalog
from archive.carriers import load_capture
from archive.store import ArchiveStore, Staged, latest_version_key, write_json_atomic
from flows import progress, stages
from flows.ingest import find_c3d_files, group_by_session, retry_on_io
from schemas.errors import InputFileError
from schemas.hashing import sha256_of_file


def _passing(job: dict[str, Any]) -> bool:
    """True when a job has nothing more to do (duplicate, refused or failed)."""
    return "duplicate_of" in job or "error" in job


def _record(job: dict[str, Any], stage: str, outcome: stages.StageOutcome) -> dict[str, Any]:
    record = {"status": outcome.status, "seconds": round(outcome.seconds, 4), "note": outcome.note,
              "worker_pid": os.getpid()}
    if outcome.summary:
        record["summary"] = outcome.summary
    return {**job, "stages": {**job.get("stages", {}), stage: record}}


@task(name="archive-original", retries=2, retry_delay_seconds=1, retry_condition_fn=retry_on_io)
def archive_original(job: dict[str, Any], archive_root: str) -> dict[str, Any]:
    """Hash the source, recognise a duplicate, copy it into a staging package verified."""
    store = ArchiveStore(archive_root)
    sha = sha256_of_file(job["path"])
    earlier = store.find_sha256(sha)
    if earlier is not None:
        return {**job, "sha256": sha, "duplicate_of": list(earlier)}
    staged = store.stage_original(job["path"], sha)
    work = staged.staging_dir / "work"
    work.mkdir()
    return {**job, "sha256": sha, "staging_dir": str(staged.staging_dir), "original": str(staged.original),
            "capture_id": staged.capture_id, "work": str(work)}


@task(name="ingest")
def ingest(job: dict[str, Any]) -> dict[str, Any]:
    """Parse the archived copy in a child process and fix the derivation chain."""
    if _passing(job):
        return job
    try:
        capture, outcome = stages.run_ingest(Path(job["original"]), Path(job["work"]), stages.INGEST_TIMEOUT_S)
    except InputFileError as exc:
        return {**job, "error": {**exc.to_dict(), "path": job["path"], "message": f"{job['path']}: {exc.reason}"}}
    markerset = stages.detect_markerset(capture.labels, job.get("session", {}).get("marker_set"))
    parameters = stages.stage_parameters(markerset=markerset, sha256=job["sha256"],
                                         static_sha256=job.get("static_sha256"))
    job = {**job, "reader": capture.reader, "markerset": markerset, "parameters": parameters,
           "frames": capture.n_frames, "points": capture.n_points, "rate": capture.rate}
    return _record(job, "ingest", outcome)


@task(name="validate")
def validate_capture(job: dict[str, Any], expected_labels: list[str] | None = None) -> dict[str, Any]:
    if _passing(job):
        return job
    report, outcome = stages.run_validate(Path(job["work"]), source_path=job["path"],
                                          expected_labels=expected_labels)
    job = _record({**job, "validation_status": report["status"],
                   "warnings": [w["message"] for w in report["warnings"]]}, "validate", outcome)
    if report["errors"]:
        return {**job, "error": {"kind": "validation", "path": job["path"],
                                 "message": "; ".join(f"{job['path']}: {e['message']}" for e in report["errors"]),
                                 "report": report}}
    return job


@task(name="gap-fill")
def gap_fill(job: dict[str, Any]) -> dict[str, Any]:
    if _passing(job):
        return job
    static_work = job.get("static_work")
    reference = load_capture(Path(static_work)) if static_work else None
    return _record(job, "gapfill", stages.run_gapfill(Path(job["work"]), reference, job["parameters"]["gapfill"]))


@task(name="skeleton")
def build_skeleton(job: dict[str, Any]) -> dict[str, Any]:
    if _passing(job):
        return job
    static_work = Path(job["static_work"]) if job.get("static_work") else None
    return _record(job, "skeleton", stages.run_skeleton(Path(job["work"]), static_work, job["markerset"]))


@task(name="motion")
def solve_motion(job: dict[str, Any]) -> dict[str, Any]:
    if _passing(job):
        return job
    outcome = stages.run_motion(Path(job["work"]), job["markerset"], job["parameters"]["motion"])
    return _record(job, "motion", outcome)


@task(name="export")
def export(job: dict[str, Any], flow_run_id: str | None) -> dict[str, Any]:
    if _passing(job):
        return job
    # Made once per capture: the files written here, the QC page and provenance.json
    # all carry this same record.
    provenance = stages.capture_provenance(
        sha256=job["sha256"], original_name=Path(job["original"]).name, parameters=job["parameters"],
        markerset=job.get("markerset"), reader=job.get("reader"), session=job.get("session"),
        flow_run_id=flow_run_id)
    job = {**job, "provenance": provenance}
    return _record(job, "export", stages.run_export(Path(job["work"]), provenance))


@task(name="qc-report")
def qc_report(job: dict[str, Any]) -> dict[str, Any]:
    if _passing(job):
        return job
    facts = {"capture id": job["capture_id"], "version key": job["provenance"]["version_key"]}
    return _record(job, "report", stages.run_report(Path(job["work"]), f"QC report: {Path(job['path']).name}",
                                                   facts))


@task(name="package", retries=2, retry_delay_seconds=1, retry_condition_fn=retry_on_io)
def package(job: dict[str, Any], archive_root: str, flow_run_id: str | None) -> dict[str, Any]:
    """Move the finished package into ``captures/`` (or the original into quarantine)."""
    result = _package(job, archive_root, flow_run_id)
    progress.capture_finished(result["status"])
    get_run_logger().info("%s: %s", Path(job["path"]).name, result["status"])
    return result


def _package(job: dict[str, Any], archive_root: str, flow_run_id: str | None) -> dict[str, Any]:
    store = ArchiveStore(archive_root)
    result = {k: job.get(k) for k in ("path", "sha256", "capture_id", "reader", "frames", "points", "rate")}
    result.update(errors=[], warnings=list(job.get("warnings", [])), stages=job.get("stages", {}))
    if job.get("session", {}).get("warning"):
        result["warnings"].append(job["session"]["warning"])
    if "duplicate_of" in job:
        status, earlier = job["duplicate_of"]
        return {**result, "status": "duplicate", "capture_id": earlier if status == "archived" else None,
                "warnings": [f"same sha256 as the {status} {earlier}"]}
    staged = Staged(Path(job["staging_dir"]), Path(job["original"]), job["sha256"], job["capture_id"])
    if "error" in job:
        report = job["error"].get("report") or {"status": "error", "path": job["path"], "sha256": job["sha256"],
                                                "errors": [job["error"]], "warnings": result["warnings"]}
        where = store.quarantine_staged(staged, report)
        catalog.record_quarantine(archive_root, job["sha256"])
        return {**result, "status": "quarantined", "errors": [job["error"]["message"]], "quarantine": str(where)}
    provenance = {**job["provenance"], "stages": job.get("stages", {})}
    chain, key = provenance["chain"], provenance["version_key"]
    work = Path(job["work"])
    write_json_atomic(work / "provenance.json", provenance)
    derived = staged.staging_dir / "data" / "derived" / key
    derived.parent.mkdir(parents=True, exist_ok=True)
    work.rename(derived)
    record = {
        "capture_id": job["capture_id"], "sha256": job["sha256"],
        "original": f"data/original/{Path(job['original']).name}", "source_path": job["path"],
        "session": job.get("session", {}), "role": job.get("role"), "markerset": job.get("markerset"),
        "static_capture_id": job.get("static_capture_id"), "reader": job.get("reader"),
        "validation_status": job.get("validation_status"),
        "derived": {key: {"chain": chain, "parameters": job["parameters"], "created_utc": provenance["created_utc"],
                          "stages": job.get("stages", {}), "sequence": 0}},
    }
    bagging.make_package_bag(staged.staging_dir, record)
    try:
        target = store.commit(staged, record)
    except FileExistsError:
        store.discard(staged)
        return {**result, "status": "duplicate", "warnings": [*result["warnings"], "archived meanwhile by another writer"]}
    store.clear_failed(job["sha256"])
    catalog.record_capture(archive_root, job["capture_id"])
    _link_qc_report(job, target / "data" / "derived" / key)
    return {**result, "status": "archived", "package": str(target), "version_key": key,
            "derived_dir": str(target / "data" / "derived" / key)}


def _link_qc_report(job: dict[str, Any], derived: Path) -> None:
    """A Prefect markdown artifact per capture that links its QC page and sums it up."""
    page = derived / "qc.html"
    if not page.is_file():
        return
    rows = "\n".join(f"| {name} | {rec['status']} | {rec['note'][:80]} |" for name, rec in job.get("stages", {}).items())
    create_markdown_artifact(
        key=re.sub(r"[^a-z0-9-]", "-", f"qc-{job['capture_id']}".lower())[:100],
        markdown=f"# {job['capture_id']}\n\n[QC report]({page.as_uri()})\n\n| stage | status | note |\n|---|---|---|\n{rows}\n",
        description=f"QC report of {Path(job['path']).name}",
    )


def _failure_result(job: dict[str, Any], staged_job: dict[str, Any] | None, archive_root: str,
                    exc: BaseException) -> dict[str, Any]:
    """A capture whose tasks failed unexpectedly: reported, its original kept under
    ``failed/`` for the next ingest to retry, never dropped."""
    message = f"{job['path']}: internal error: {type(exc).__name__}: {exc}"
    result = {"path": job["path"], "sha256": (staged_job or {}).get("sha256"), "status": "failed",
              "capture_id": None, "reader": None, "frames": None, "points": None, "rate": None,
              "errors": [message], "warnings": [], "stages": {}}
    if staged_job and staged_job.get("staging_dir") and Path(staged_job["original"]).exists():
        staged = Staged(Path(staged_job["staging_dir"]), Path(staged_job["original"]),
                        staged_job["sha256"], staged_job["capture_id"])
        report = {"status": "error", "path": job["path"], "sha256": staged.sha256,
                  "errors": [{"kind": "internal", "path": job["path"], "message": message,
                              "traceback": "".join(traceback.format_exception(exc))[-4000:]}], "warnings": []}
        result["failed"] = str(ArchiveStore(archive_root).quarantine_staged(staged, report, failed=True))
        catalog.record_quarantine(archive_root, staged.sha256, failed=True)
    return {**result, "status": "failed"}


def _submit_capture(job: dict[str, Any], archive_root: str, run_id: str | None) -> list:
    """Submit one capture's chain of tasks; returns their futures in order."""
    futures = [archive_original.submit(job, archive_root)]
    futures.append(ingest.submit(futures[-1]))
    futures.append(validate_capture.submit(futures[-1]))
    futures.append(gap_fill.submit(futures[-1]))
    futures.append(build_skeleton.submit(futures[-1]))
    futures.append(solve_motion.submit(futures[-1]))
    futures.append(export.submit(futures[-1], run_id))
    futures.append(qc_report.submit(futures[-1]))
    futures.append(package.submit(futures[-1], archive_root, run_id))
    return futures


def _first_failure(futures: list) -> BaseException | None:
    """The exception of the first task in a chain that failed (later ones never ran)."""
    for fut in futures:
        if fut.state.is_failed() or fut.state.is_crashed():
            outcome = fut.result(raise_on_failure=False)
            if isinstance(outcome, BaseException):
                return outcome
    return None


def _collect(submitted: list[tuple[dict[str, Any], list]], archive_root: str) -> list[dict[str, Any]]:
    wait([futures[-1] for _, futures in submitted])
    results = []
    for job, futures in submitted:
        try:
            results.append(futures[-1].result())
        except Exception as exc:  # one capture's failure must not lose the others
            cause = _first_failure(futures) or exc
            try:
                staged_job = futures[0].result(raise_on_failure=False)
            except Exception:
                staged_job = None
            results.append(_failure_result(job, staged_job if isinstance(staged_job, dict) else None,
                                           archive_root, cause))
            progress.capture_finished("failed")
    return results


def _static_work(result: dict[str, Any]) -> str | None:
    """The derived directory of an archived static trial, whose calibration others use."""
    if result.get("status") == "archived" and result["stages"].get("skeleton", {}).get("status") == "done":
        return result["derived_dir"]
    return None


# The stages are CPU-bound Python and numpy: threads only contend for the GIL (measured
# in bench/bench_pipeline.py: a nine-trial session takes 58 s on one worker thread and
# 94 s on Prefect's default pool). Parallelism comes from processes (Dask) instead.
@flow(name="archive-session", flow_run_name="session-{session_id}", log_prints=True,
      task_runner=ThreadPoolTaskRunner(max_workers=1))
def archive_session(session_id: str, files: list[str], static: str | None, session: dict[str, Any],
                    archive_root: str, file_sessions: dict[str, dict[str, Any]] | None = None,
                    ) -> list[dict[str, Any]]:
    """One session: the static trial first (it calibrates the skeleton), then every
    dynamic trial with that calibration (in parallel under a Dask task runner)."""
    logger = get_run_logger()
    run_id = str(get_run_context().flow_run.id)
    results: list[dict[str, Any]] = []
    static_work = static_sha = None
    static_result: dict[str, Any] = {}
    if static is not None:
        job = {"path": static, "session": session, "role": "static"}
        results += _collect([(job, _submit_capture(job, archive_root, run_id))], archive_root)
        static_result = results[-1]
        static_work = _static_work(static_result)
        if static_result["status"] == "duplicate" and static_result.get("capture_id"):
            static_work = _archived_static_work(archive_root, static_result["capture_id"])
        static_sha = static_result.get("sha256") if static_work else None
        logger.info("static trial %s: %s%s", Path(static).name, static_result["status"],
                    "" if static_work else " (no calibration: dynamic trials calibrate on their own frames)")
    submitted = []
    for path in files:
        if path == static:
            continue
        job = {"path": path, "session": (file_sessions or {}).get(path, session),
               "role": "dynamic" if static else "loose",
               "static_work": static_work, "static_sha256": static_sha,
               "static_capture_id": static_result.get("capture_id") if static_work else None}
        submitted.append((job, _submit_capture(job, archive_root, run_id)))
    results += _collect(submitted, archive_root)
    _log_summary(logger, session_id, results)
    return results


def _archived_static_work(archive_root: str, capture_id: str) -> str | None:
    import json

    package = ArchiveStore(archive_root).capture_dir(capture_id)
    record = json.loads((package / "capture.json").read_text())
    derived = package / "data" / "derived" / latest_version_key(record)
    if (derived / "calibration.json").exists():
        return str(derived)
    return None


def _log_summary(logger, name: str, results: list[dict[str, Any]]) -> None:
    counts = {s: sum(r["status"] == s for r in results) for s in ("archived", "quarantined", "duplicate", "failed")}
    per_stage: dict[str, float] = {}
    for r in results:
        for stage, rec in r.get("stages", {}).items():
            per_stage[stage] = per_stage.get(stage, 0.0) + rec.get("seconds", 0.0)
    logger.info("%s: %d captures: %d archived, %d quarantined, %d duplicates, %d failed", name, len(results),
                counts["archived"], counts["quarantined"], counts["duplicate"], counts["failed"])
    if per_stage:
        logger.info("time per stage (s): %s", ", ".join(f"{k} {v:.2f}" for k, v in per_stage.items()))
    worst = max((r for r in results if r.get("stages", {}).get("gapfill")),
                key=lambda r: r["stages"]["gapfill"].get("summary", {}).get("missing_after", 0), default=None)
    if worst is not None:
        logger.info("most samples left missing after gap filling: %s (%s)", Path(worst["path"]).name,
                    worst["stages"]["gapfill"]["note"])
    for r in results:
        if r["status"] in ("quarantined", "failed"):
            logger.warning("%s %s: %s", r["status"], r["path"], "; ".join(r["errors"])[:300])
        for stage, rec in r.get("stages", {}).items():
            if rec["status"] == "failed":
                logger.warning("%s: stage %s failed: %s", Path(r["path"]).name, stage, rec["note"][:300])


def dask_session_flow(n_workers: int = 2, address: str | None = None):
    """``archive_session`` on Dask through prefect-dask's DaskTaskRunner: on the
    scheduler at ``address``, or on a local cluster of ``n_workers`` worker processes
    (one thread each) started for the run."""
    from prefect_dask import DaskTaskRunner

    if address:
        return archive_session.with_options(task_runner=DaskTaskRunner(address=address))
    runner = DaskTaskRunner(cluster_kwargs={"n_workers": n_workers, "threads_per_worker": 1,
                                            "processes": True, "dashboard_address": None})
    return archive_session.with_options(task_runner=runner)


@flow(name="archive-paths", log_prints=True)
def archive_paths(paths: list[str], archive_root: str, dask_workers: int = 0) -> list[dict[str, Any]]:
    """Every C3D under ``paths`` through the pipeline, session by session.

    Returns one result per input file: archived, quarantined, duplicate, or failed (our
    side broke; the original is kept under ``failed/`` and retried next time). With
    ``dask_workers`` > 0 each session's captures run on a local Dask cluster of that
    many worker processes; otherwise on Prefect's default thread pool.
    """
    logger = get_run_logger()
    swept = ArchiveStore(archive_root).sweep_staging()
    if swept:
        logger.warning("removed %d staging packages left by interrupted runs", len(swept))
    for line in bagging.recover_interrupted_updates(archive_root):
        logger.warning("interrupted bag update: %s", line)
    files = find_c3d_files(paths)
    groups = group_by_session(files, [Path(p) for p in paths])
    logger.info("found %d C3D files in %d sessions", len(files), len(groups))
    results: list[dict[str, Any]] = []
    session_flow = dask_session_flow(dask_workers) if dask_workers > 0 else archive_session
    for group in groups:
        results += session_flow(session_id=group["session_id"], files=group["files"], static=group["static"],
                                   session=group["session"], archive_root=archive_root,
                                   file_sessions=group.get("file_sessions"))
    return results
