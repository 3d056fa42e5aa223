"""A generated nine-trial session end to end, on Prefect's embedded server.

    .venv/bin/python bench/bench_pipeline.py [--trials 9] [--trial-seconds 12] [--out DIR]

Reports: total wall time of the session flow with one worker thread (stages run one
after another, so the sum of the pure stage times is comparable with the wall time);
time per stage; Prefect's orchestration overhead (wall time minus the sum of the stage
times) as a share of the total; the ratio to merely reading the same C3D files with
ezc3d, measured in the same run; and the throughput of a batch of sessions on a local
Dask cluster with 1 and 2 worker processes.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import ezc3d  # noqa: E402
from distributed import LocalCluster  # noqa: E402
from prefect import flow  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from flows.ingest import find_c3d_files, group_by_session  # noqa: E402
from flows.pipeline import archive_session, dask_session_flow  # noqa: E402
from synthetic.session import write_session  # noqa: E402


def run_session(session_flow, session: Path, archive: Path) -> tuple[float, list[dict]]:
    group = group_by_session(find_c3d_files([session]), [session])[0]
    started = time.perf_counter()
    results = session_flow(session_id=group["session_id"], files=group["files"], static=group["static"],
                           session=group["session"], archive_root=str(archive))
    return time.perf_counter() - started, results


@flow(name="bench-warm-up")
def warm_up() -> int:
    """Starts the embedded server, so that its start-up is not counted below."""
    return 0


@flow(name="bench-batch")
def batch(session_flow, sessions: list[str], archive: str) -> int:
    n = 0
    for s in sessions:
        group = group_by_session(find_c3d_files([s]), [Path(s)])[0]
        n += len(session_flow(session_id=group["session_id"], files=group["files"], static=group["static"],
                              session=group["session"], archive_root=archive))
    return n


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=9)
    parser.add_argument("--trial-seconds", type=float, default=12.0)
    parser.add_argument("--batch-sessions", type=int, default=2)
    parser.add_argument("--batch-trials", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    try:
        session = write_session(work / "inbox", seed=2003, n_trials=args.trials, trial_seconds=args.trial_seconds)
        files = find_c3d_files([session])
        started = time.perf_counter()
        for f in files:
            ezc3d.c3d(str(f))
        read_s = time.perf_counter() - started

        warm_up()
        sequential = archive_session.with_options(task_runner=ThreadPoolTaskRunner(max_workers=1))
        wall, results = run_session(sequential, session, work / "archive-seq")
        per_stage: dict[str, float] = {}
        for r in results:
            for stage, rec in r["stages"].items():
                per_stage[stage] = per_stage.get(stage, 0.0) + rec["seconds"]
        stage_sum = sum(per_stage.values())
        statuses = {r["status"] for r in results}

        threads = archive_session.with_options(task_runner=ThreadPoolTaskRunner())
        parallel_wall, _ = run_session(threads, session, work / "archive-par")

        batch_sessions = [str(write_session(work / f"batch{i}", seed=100 + i, n_trials=args.batch_trials,
                                            trial_seconds=args.trial_seconds)) for i in range(args.batch_sessions)]
        throughput = {}
        for n_workers in (1, 2):
            # One cluster for the whole batch: its start-up is not the pipeline's cost.
            with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                              dashboard_address=None, silence_logs=logging.WARNING) as cluster:
                session_flow = dask_session_flow(address=cluster.scheduler_address)
                started = time.perf_counter()
                n = batch(session_flow, batch_sessions, str(work / f"archive-dask{n_workers}"))
                throughput[n_workers] = (n, time.perf_counter() - started)

        lines = [
            f"# Pipeline benchmark: {len(files)} generated trials ({args.trials} dynamic of ~{args.trial_seconds:g} s "
            f"+ 1 static), statuses {sorted(statuses)}",
            "",
            f"- session flow, one worker thread: **{wall:.1f} s** wall",
            f"- sum of pure stage times: {stage_sum:.1f} s; orchestration overhead "
            f"{wall - stage_sum:.1f} s = **{(wall - stage_sum) / wall:.0%}** of the wall time",
            f"- session flow, default thread pool: {parallel_wall:.1f} s wall "
            f"({wall / parallel_wall:.2f}x the one-thread run)",
            f"- bare ezc3d read of the same {len(files)} files: {read_s:.2f} s; pipeline / read = "
            f"**{wall / read_s:.0f}x**",
            "",
            "| stage | seconds | share of stage time |",
            "|---|---|---|",
            *[f"| {k} | {v:.2f} | {v / stage_sum:.0%} |" for k, v in per_stage.items()],
            "",
            f"Batch of {args.batch_sessions} sessions x {args.batch_trials + 1} trials on a local Dask cluster "
            "(started before timing):",
            "",
            "| Dask workers | captures | seconds | captures per minute |",
            "|---|---|---|---|",
            *[f"| {w} | {n} | {s:.1f} | {60 * n / s:.1f} |" for w, (n, s) in throughput.items()],
            "",
            f"2 workers / 1 worker throughput: **{(throughput[2][0] / throughput[2][1]) / (throughput[1][0] / throughput[1][1]):.2f}x**",
        ]
        text = "\n".join(lines) + "\n"
        print(text)
        if args.out:
            args.out.write_text(text)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
