"""Prefect flows over a batch of captures: ingest and the scheduling they share.

The unit of parallel work is the capture, across sessions. A batch (every session
under the given paths) is written to a run folder (``flows.batches``) and the flow is
given that folder, never the list of files. One executor (``flows.executors``: this
process, a local Dask cluster, or an existing scheduler) is started per run; each
session's static trial goes first and its dynamic trials then join the common queue.
Prefect sees a task run per run of captures on one lane: a lane takes the next ready
capture from the queue, hands it to a worker slot, waits, logs its outcome and takes
the next, up to ``CAPTURES_PER_TASK_RUN`` of them (``flows.work.archive_capture`` does
the work, without Prefect). On workers there are ``UNITS_PER_SLOT`` lanes per slot,
so at most that many captures are in flight per slot, and memory and the API's load
stay bounded whatever the batch size. Results are appended to the run folder as they
come.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.context import get_run_context
from prefect.task_runners import ThreadPoolTaskRunner

from archive import bagging, catalog
from archive.store import ArchiveStore, displayable, write_json_atomic
from flows import batches, progress, work
from flows.executors import Executor, open_executor
from flows.jobs import CaptureResult, CaptureUnit, JobRecordError, ReprocessPlan

# The scheduling state of the runs in this process, by flow run id (which every task is
# given): it holds a live cluster connection and the queue, and is not a task parameter.
_RUNS: dict[str, _LaneRun] = {}
# The catalog journal is folded into the tables at most this often during a run.
CATALOG_FOLD_INTERVAL_S = 10.0
# Enough task-runner threads for any window: they only wait on a worker slot.
MAX_IN_FLIGHT = 64
# Captures per task run. Each task run costs the flow and the API about 40 ms of CPU
# (three state changes recorded); taken from the same cores as the workers, per
# capture that was 5 % of a capture's own CPU. In runs of 8, a lane's task run is still
# short enough to show the run's progress, and each capture has its own log line.
CAPTURES_PER_TASK_RUN = 8
# Lanes per worker slot: one capture running, one waiting on the worker for it. With a
# single spare lane for the whole cluster, the worker that did not hold it waited for
# each hand-over (a result back, the next unit sent: about 20 ms a capture) and ended
# runs of 32 re-processed captures with 15 against 17 of them and a second of idle.
UNITS_PER_SLOT = 2


def _unit_label(unit: dict[str, Any]) -> str:
    # The Prefect API takes UTF-8 only: a file name that is not is shown escaped.
    return displayable(Path(unit.get("path") or unit.get("package") or unit["key"]).name)[:80]


def _log_capture(logger, label: str, result: CaptureResult) -> None:
    where = result.get("worker", {})
    logger.info("%s: %s (%.1f s on %s pid %s)", label, result["status"], result.get("seconds", 0.0),
                where.get("host"), where.get("pid"))
    if result["status"] in ("quarantined", "failed", "refused"):
        logger.warning("%s %s: %s", result["status"], result["path"], "; ".join(result["errors"])[:300])
    for stage, rec in result.get("stages", {}).items():
        if rec.get("status") == "failed":
            logger.warning("%s: stage %s failed: %s", label, stage, rec.get("note", "")[:300])


def _log_reprocessed(logger, label: str, result: CaptureResult) -> None:
    if result["status"] == "failed":
        logger.warning("%s: failed: %s", label, "; ".join(result.get("errors", []))[:300])
        return
    logger.info("%s: %s -> %s (%.1f s)", label, result["previous"], result["version_key"],
                result.get("seconds", 0.0))


@task(name="archive-captures", task_run_name="captures-from-{label}", cache_policy=NO_CACHE)
def archive_captures_task(flow_run_id: str, lane: int, first: dict[str, Any], label: str) -> dict[str, int]:
    """A lane of captures through every stage, one at a time on a worker slot, starting
    with ``first``; the count of each status."""
    return _RUNS[flow_run_id].run_lane(lane, first, get_run_logger(), _log_capture)


@task(name="reprocess-captures", task_run_name="reprocess-from-{label}", cache_policy=NO_CACHE)
def reprocess_captures_task(flow_run_id: str, lane: int, first: dict[str, Any], label: str) -> dict[str, int]:
    """A lane of re-processing plans, one at a time on a worker slot, starting with
    ``first``; the count of each status."""
    return _RUNS[flow_run_id].run_lane(lane, first, get_run_logger(), _log_reprocessed)


# Captures listed by name in a run's summary artifact; the rest are in results.jsonl.
SUMMARY_LISTED = 50


class RunDigest:
    """What the end of a run reports, gathered from each result as it comes (the
    results file is not read again): progress, time per stage, the capture with the
    most samples left missing, the captures that need a look (the first
    ``SUMMARY_LISTED`` of them)."""

    def __init__(self) -> None:
        self.per_stage: dict[str, float] = {}
        self.worst_gap: tuple[int, str, str] | None = None
        self.needing_look = 0
        self.rows: list[str] = []

    def add(self, r: dict[str, Any]) -> None:
        progress.capture_finished(r["status"])
        stages_ = r.get("stages", {})
        for stage, rec in stages_.items():
            self.per_stage[stage] = self.per_stage.get(stage, 0.0) + rec.get("seconds", 0.0)
        gap = stages_.get("gapfill")
        # Only a capture with samples still missing can be the one with the most.
        left = (gap or {}).get("summary", {}).get("missing_after") or 0
        if left > 0:
            if self.worst_gap is None or left > self.worst_gap[0]:
                self.worst_gap = (left, Path(r["path"]).name, gap["note"])
        failed_stages = [k for k, v in stages_.items() if v.get("status") == "failed"]
        if r.get("status") not in ("quarantined", "failed", "refused") and not failed_stages:
            return
        self.needing_look += 1
        if self.needing_look > SUMMARY_LISTED:
            return
        page = Path(r["derived_dir"]) / "qc.html" if r.get("derived_dir") else None
        link = f"[QC page]({page.as_uri()})" if page is not None and page.is_file() else "-"
        why = "; ".join(r.get("errors") or [f"stage {', '.join(failed_stages)} failed"])[:160].replace("|", "/")
        self.rows.append(f"| {Path(str(r.get('path') or r.get('capture_id'))).name} | {r['status']} | {why} | {link} |")

    def log(self, logger) -> None:
        if self.per_stage:
            logger.info("time per stage (s): %s", ", ".join(f"{k} {v:.2f}" for k, v in self.per_stage.items()))
        if self.worst_gap is not None:
            logger.info("most samples left missing after gap filling: %s (%s)", self.worst_gap[1], self.worst_gap[2])

    def publish(self, folder: Path, summary: dict[str, Any], title: str) -> None:
        """One Prefect markdown artifact per run: the counts, the captures that need a
        look with their QC pages, where the rest are. One per run, not per capture: a
        re-process of thousands of captures would otherwise leave thousands of
        artifacts and cost the API a write for each."""
        counts = ", ".join(f"{v} {k}" for k, v in sorted(summary["counts"].items())) or "nothing"
        text = [f"# {title}", "", f"{summary['units']} units: {counts}; {summary['seconds']:.0f} s on "
                f"{summary['executor']}.", "", f"Every result: `{folder / batches.RESULTS}`; a capture's QC page: "
                "`mocap-archive report --archive DIR CAPTURE_ID`.", ""]
        if self.rows:
            more = f", first {SUMMARY_LISTED} listed" if self.needing_look > SUMMARY_LISTED else ""
            text += [f"Needing a look ({self.needing_look}{more}):", "",
                     "| file | status | why | QC |", "|---|---|---|---|", *self.rows]
        create_markdown_artifact(key=f"run-{folder.name}".lower()[:100], markdown="\n".join(text) + "\n",
                                 description=title)


def release_after_static(unit: dict[str, Any], static_result: CaptureResult, archive_root: str) -> dict[str, Any]:
    """A dynamic trial's record made ready by its static trial: its calibration, if it has one."""
    static_work = work.static_work_of(static_result, archive_root) if static_result else None
    if not static_work:
        return unit
    return {**unit, "static_work": static_work, "static_sha256": static_result.get("sha256"),
            "static_capture_id": static_result.get("capture_id")}


class _LaneRun:
    """What one run's lanes share: the queue, the executor, the results file, the
    digest. Lanes run in the flow's task-runner threads; the queue, the results file
    and the digest are touched under one lock. ``events`` wakes the run's loop when a
    unit finishes (units it follows may be ready) or a lane ends."""

    def __init__(self, folder: Path, archive_root: str, executor: Executor, fn: Callable[..., CaptureResult],
                 unit_type: type[CaptureUnit] | type[ReprocessPlan], release: Callable, digest: RunDigest,
                 flow_run_id: str, overrides: dict[str, Any] | None) -> None:
        self.folder, self.archive_root, self.executor, self.fn = folder, archive_root, executor, fn
        self.unit_type, self.digest, self.flow_run_id, self.overrides = unit_type, digest, flow_run_id, overrides
        self.lock = threading.Lock()
        self.log = batches.ResultLog(folder)
        self.units = batches.WorkQueue(batches.read_lines(folder / batches.INPUTS),
                                       lambda unit, prior: release(unit, prior, archive_root))
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.running: dict[int, dict[str, Any]] = {}  # lane -> the unit it has taken

    def take_next(self, lane: int, orphans_too: bool = False) -> dict[str, Any] | None:
        """The next unit that can run, taken by ``lane`` (so a lane that breaks leaves
        it failed, never lost); with ``orphans_too`` (nothing in flight), also the units
        whose predecessor is not in the batch."""
        with self.lock:
            unit = self.units.next_ready()
            if unit is None and orphans_too and self.units.release_orphans():
                unit = self.units.next_ready()
            if unit is not None:
                self.running[lane] = unit
            return unit

    def run_one(self, unit: dict[str, Any], exc: BaseException | None = None) -> CaptureResult:
        """One unit on a worker slot, or, given the ``exc`` that stopped its lane, its
        failed result. A unit that raised (a worker lost, a bug of ours) or a record that
        is not a job is a failed result, never dropped."""
        try:
            job = self.unit_type.from_json({**unit, **self.overrides} if self.overrides else unit)
        except JobRecordError as bad:  # a run folder written by other code
            return {"path": unit.get("path"), "capture_id": unit.get("capture_id"), "status": "failed",
                    "errors": [f"{self.folder / batches.INPUTS}: record {unit.get('index')}: {bad}"]}
        if exc is None:
            try:
                return self.executor.submit(self.fn, job, self.archive_root, self.flow_run_id).result()
            except Exception as raised:
                exc = raised
        if isinstance(job, ReprocessPlan):  # the archived versions are untouched
            return {"capture_id": job.capture_id, "status": "failed",
                    "errors": [f"{job.capture_id}: internal error: {type(exc).__name__}: {exc}"]}
        return work.failure_result(job, None, self.archive_root, exc)

    def finish(self, lane: int, unit: dict[str, Any], result: CaptureResult) -> None:
        with self.lock:
            result["index"] = unit.get("index")
            self.units.done(unit, result)
            self.log.append(result)
            self.digest.add(result)
            self.running.pop(lane, None)
        self.events.put(("unit", lane, None))

    def run_lane(self, lane: int, first: dict[str, Any], logger,
                 log_result: Callable[[Any, str, CaptureResult], None]) -> dict[str, int]:
        """Units one after another, from ``first``, until ``CAPTURES_PER_TASK_RUN`` are
        done or none is ready; the count of each status."""
        counts: Counter[str] = Counter()
        unit: dict[str, Any] | None = first
        while unit is not None:
            result = self.run_one(unit)
            # Recorded before it is logged: a log that breaks cannot lose the result.
            self.finish(lane, unit, result)
            log_result(logger, _unit_label(unit), result)
            counts[str(result.get("status"))] += 1
            unit = self.take_next(lane) if counts.total() < CAPTURES_PER_TASK_RUN else None
        return dict(counts)

    def lane_ended(self, lane: int, future) -> None:
        """A lane whose task run broke or never started (not one capture: the task-run
        machinery, the API) leaves the unit it had taken recorded as failed, with the
        original kept."""
        try:
            future.result()
        except Exception as exc:
            with self.lock:
                unit = self.running.get(lane)
            if unit is not None:
                self.finish(lane, unit, self.run_one(unit, exc))


def run_units(folder: Path, archive_root: str, lane_task, fn: Callable[..., CaptureResult],
              unit_type: type[CaptureUnit] | type[ReprocessPlan], release: Callable, digest: RunDigest, *,
              dask_workers: int = 0, dask_address: str | None = None,
              overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every unit of ``folder/inputs.jsonl`` through ``fn`` on one executor, in lanes
    that are task runs of ``lane_task``.

    The queue orders the records of ``inputs.jsonl``; each is given to ``fn`` as a
    ``unit_type`` (``flows.jobs``), typed at the boundary.

    Called inside a flow. Keeps ``UNITS_PER_SLOT`` lanes per worker slot (one in this
    process), so as many units in flight, appends each result to
    ``folder/results.jsonl``, folds the catalog journal in every
    ``CATALOG_FOLD_INTERVAL_S``. ``overrides`` (the run's explicit
    departures from the archive's rules, such as ``accept_flagged_samples``) are given
    to every unit and recorded in the summary. Returns the run's summary (also written
    to ``folder/summary.json``)."""
    logger = get_run_logger()
    flow_run_id = str(get_run_context().flow_run.id)
    started = time.perf_counter()
    with open_executor(dask_workers, dask_address) as executor:
        executor_start_s = time.perf_counter() - started
        logger.info("running on %s (%d slots, ready in %.1f s)", executor.description, executor.slots,
                    executor_start_s)
        run = _LaneRun(folder, archive_root, executor, fn, unit_type, release, digest, flow_run_id, overrides)
        _RUNS[flow_run_id] = run
        window = 1 if executor.kind == "in-process" else min(MAX_IN_FLIGHT, UNITS_PER_SLOT * executor.slots)
        active: set[int] = set()
        lanes = itertools.count()
        last_fold = time.monotonic()
        try:
            while True:
                while len(active) < window:
                    lane = next(lanes)
                    # Taken before the task run exists: one that never starts leaves it failed.
                    unit = run.take_next(lane, orphans_too=not active)
                    if unit is None:
                        break
                    future = lane_task.submit(flow_run_id, lane, unit, _unit_label(unit))
                    future.add_done_callback(lambda f, lane=lane: run.events.put(("lane", lane, f)))
                    active.add(lane)
                if not active:
                    break
                kind, lane, future = run.events.get()
                if kind == "lane":
                    active.discard(lane)
                    run.lane_ended(lane, future)
                if time.monotonic() - last_fold > CATALOG_FOLD_INTERVAL_S:
                    catalog.apply_journal(archive_root)
                    last_fold = time.monotonic()
        finally:
            _RUNS.pop(flow_run_id, None)
            run.log.close()
            catalog.apply_journal(archive_root)
    summary = {"run": folder.name, "units": sum(run.log.counts.values()), "counts": run.log.counts,
               "seconds": round(time.perf_counter() - started, 3), "executor_start_s": round(executor_start_s, 3),
               "executor": executor.description,
               "slots": executor.slots, "flow_run_id": flow_run_id, "results": str(run.log.path)}
    if overrides:
        summary["overrides"] = dict(overrides)
    write_json_atomic(folder / batches.SUMMARY, summary)
    return summary


@flow(name="archive-batch", flow_run_name="batch-{run_name}", log_prints=True,
      task_runner=ThreadPoolTaskRunner(max_workers=MAX_IN_FLIGHT))
def archive_batch(run_folder: str, archive_root: str, run_name: str = "", dask_workers: int = 0,
                  dask_address: str | None = None, accept_flagged_samples: bool = False) -> dict[str, Any]:
    """Archive every capture listed in ``run_folder/inputs.jsonl``; returns a summary,
    the results being in ``run_folder/results.jsonl``. ``accept_flagged_samples``
    (``--accept-flagged-samples``) admits, in every capture, the plausible samples the
    recorder flagged invalid, coded 254 and never as measured; each capture's
    provenance records it."""
    logger = get_run_logger()
    store = ArchiveStore(archive_root)
    swept = store.sweep_staging()
    if swept:
        logger.warning("removed %d staging packages left by interrupted runs", len(swept))
    for line in bagging.recover_interrupted_updates(archive_root):
        logger.warning("interrupted bag update: %s", line)
    catalog.apply_journal(archive_root)
    digest = RunDigest()
    if accept_flagged_samples:
        logger.warning("samples flagged invalid by the recorder are admitted (--accept-flagged-samples)")
    summary = run_units(Path(run_folder), archive_root, archive_captures_task, work.archive_capture, CaptureUnit,
                        release_after_static,
                        digest, dask_workers=dask_workers, dask_address=dask_address,
                        overrides={"accept_flagged_samples": True} if accept_flagged_samples else None)
    counts = summary["counts"]
    logger.info("%d captures: %s", summary["units"], ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    digest.log(logger)
    digest.publish(Path(run_folder), summary, f"Ingest run {run_name or Path(run_folder).name}")
    return summary


def archive_paths(paths: list[str], archive_root: str, dask_workers: int = 0,
                  dask_address: str | None = None, accept_flagged_samples: bool = False) -> list[dict[str, Any]]:
    """Every C3D under ``paths`` through the pipeline; one result per input file.

    Each is archived, quarantined, a duplicate, or failed (our side broke; the original
    is kept under ``failed/`` and retried next time). With ``dask_workers`` > 0 the
    captures run on a local Dask cluster of that many worker processes, with
    ``dask_address`` on an existing scheduler; otherwise one at a time in this process.
    ``accept_flagged_samples`` as for ``archive_batch``. Nothing to ingest returns at
    once, without Prefect.
    """
    folder, _ = batches.plan_ingest(paths, archive_root)
    if folder is None:
        return []
    archive_batch(run_folder=str(folder), archive_root=str(Path(archive_root).resolve()), run_name=folder.name,
                  dask_workers=dask_workers, dask_address=dask_address, accept_flagged_samples=accept_flagged_samples)
    return batches.read_results(folder)


# -- re-processing ---------------------------------------------------------------

def _release_reprocess(unit: dict[str, Any], _static_result: dict[str, Any], _archive_root: str) -> dict[str, Any]:
    # The static trial's new derived directory is found on disk when the unit runs.
    return unit


@flow(name="reprocess", flow_run_name="reprocess-{run_name}", log_prints=True,
      task_runner=ThreadPoolTaskRunner(max_workers=MAX_IN_FLIGHT))
def reprocess_batch(run_folder: str, archive_root: str, run_name: str = "", dask_workers: int = 0,
                    dask_address: str | None = None) -> dict[str, Any]:
    """Redo every plan listed in ``run_folder/inputs.jsonl``; returns a summary, the
    results being in ``run_folder/results.jsonl``."""
    digest = RunDigest()
    summary = run_units(Path(run_folder), archive_root, reprocess_captures_task, work.reprocess_capture,
                        ReprocessPlan, _release_reprocess,
                        digest, dask_workers=dask_workers, dask_address=dask_address)
    get_run_logger().info("re-processed %d captures: %s", summary["units"], summary["counts"])
    digest.publish(Path(run_folder), summary, f"Re-process run {run_name or Path(run_folder).name}")
    return summary


