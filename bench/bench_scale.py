"""The archive at scale: batches of sessions on 1 and 2 workers, a migration of
thousands of loose files, a re-process of a whole archive after a version bump.

    .venv/bin/python bench/bench_scale.py [--out bench/results_scale.md]
        [--trial-seconds 12] [--pairs 3] [--migration-files 3000] [--skip-migration]
        [--migration-from bench/results_scale.json]

Everything runs in this one process against one Prefect API (a local server started
here, or ``PREFECT_API_URL``), so the ratios compare runs on the same machine at the
same time. Measured:

- Prefect API start: a first start in a new ``PREFECT_HOME`` (database created) and
  a second one.
- A nine-trial session (1 static + 9 dynamic) one capture at a time in this process:
  the sum of the captures' own times against the flow's wall time gives Prefect's
  share (task runs, flow run, run folder, catalog folds); the sum of the stage times
  against a bare ezc3d read of the same files gives the pipeline's cost per trial.
- Ingest of a batch of sessions x (1 static + 3 dynamic) on a local Dask cluster of
  1 and of 2 worker processes; clusters are started before timing (their start is
  reported apart, as a CLI run pays it once). The runs come in ``--pairs`` pairs (1
  then 2 workers, the next pair 2 then 1), each pair followed by the machine's own
  1-against-2 ratio on a pure-Python loop: the host's load moves from minute to
  minute, so each pair's ratio is read beside what two processes got at that time.
- Time per capture at 8, 16 and 32 captures on 2 workers (cost growth).
- Re-process of the 32-capture archive after a motion-stage version bump (applied in
  this process and in every worker), on 1 and on 2 workers.
- Migration of ``--migration-files`` loose copies of one short generated trial, each
  with distinct bytes (a trailing block holding its number), on 2 workers: every file
  accounted for, the flow's parameters' size.
- Peak memory: ru_maxrss of each worker process and of this one.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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

# Rounds of the cost-growth runs (8, 16 and 32 captures on 2 workers).
GROWTH_ROUNDS = 3


def bump_motion_version(tag: str) -> str:
    """A new motion-stage version in this process (run in every worker too)."""
    from flows import stages

    bumped = tuple(stages.StageSpec(s.name, s.version.split("+bench")[0] + tag, s.outputs)
                   if s.name == "motion" else s for s in stages.STAGES)
    stages.STAGES = bumped
    stages.STAGE_BY_NAME = {s.name: s for s in bumped}
    return stages.STAGE_BY_NAME["motion"].version


def worker_peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def cpu_snapshot() -> dict[str, float]:
    """CPU seconds so far of this process (the flow, its Prefect client, the Dask
    scheduler), of the run's API server and of every other process below this one
    (Dask workers and their reader and bagit children)."""
    import psutil

    me = psutil.Process()
    own = resource.getrusage(resource.RUSAGE_SELF)
    out = {"flow": own.ru_utime + own.ru_stime, "api": 0.0, "workers": 0.0}
    for child in me.children(recursive=True):
        try:
            times = child.cpu_times()
            command = " ".join(child.cmdline())
        except psutil.Error:
            continue
        # The local API server runs as ``python -m uvicorn ... prefect.server...``.
        out["api" if "uvicorn" in command else "workers"] += (times.user + times.system
                                                               + times.children_user + times.children_system)
    return out


def _timed_batch(batch_flow, folder: Path, count: int, archive: Path, address: str | None) -> dict:
    from flows import batches

    before = cpu_snapshot()
    started = time.perf_counter()
    summary = batch_flow(run_folder=str(folder), archive_root=str(archive.resolve()), run_name=folder.name,
                         dask_address=address)
    wall = time.perf_counter() - started
    after = cpu_snapshot()
    return {"wall": wall, "count": count, "results": batches.read_results(folder), "summary": summary,
            "folder": folder, "cpu_s": {k: after[k] - before[k] for k in after}}


def ingest(paths: list[Path], archive: Path, address: str | None = None) -> dict:
    from flows import batches
    from flows.pipeline import archive_batch

    folder, count = batches.plan_ingest([str(p) for p in paths], archive)
    return _timed_batch(archive_batch, folder, count, archive, address)


def reprocess(archive: Path, address: str | None) -> dict:
    from flows.pipeline import reprocess_batch
    from flows.reprocess import plan_archive, plan_reprocess

    folder, count = plan_reprocess(str(archive), plan_archive(str(archive)))
    return _timed_batch(reprocess_batch, folder, count, archive, address)


def raw_scaling(work: Path, n_files: int = 24, seconds: float = 4.0) -> dict:
    """The machine's own scaling of this work: loose copies of one trial through
    ``flows.work.archive_capture`` on a plain process pool of 1 and 2, no Prefect and
    no Dask (alternated 1, 2, 1, 2; each pool warmed by one capture per process)."""
    from concurrent.futures import ProcessPoolExecutor

    from flows import work as units
    from flows.jobs import CaptureUnit

    inbox = migration_inbox(work, n_files, seconds, name="raw")
    files = sorted(inbox.glob("*.c3d"))
    walls: dict[int, list[float]] = {}
    units_s: dict[int, list[float]] = {}
    for i, n in enumerate((1, 2, 1, 2)):
        with ProcessPoolExecutor(n) as pool:
            jobs = [CaptureUnit(path=str(files[0]), session={}, role="loose")] * n
            list(pool.map(units.archive_capture, jobs, [str(work / f"raw-warm{i}-{k}") for k in range(n)]))
            started = time.perf_counter()
            jobs = [CaptureUnit(path=str(f), session={}, role="loose") for f in files]
            results = list(pool.map(units.archive_capture, jobs, [str(work / f"raw-arch{i}")] * len(jobs)))
            walls.setdefault(n, []).append(time.perf_counter() - started)
            units_s.setdefault(n, []).append(sum(r["seconds"] for r in results))
        assert all(r["status"] == "archived" for r in results), {r["status"] for r in results}
        print(f"raw pool of {n}: {walls[n][-1]:.1f} s", file=sys.stderr)
    return {"files": n_files, "seconds": seconds, "walls": walls, "units_s": units_s}


def _units_seconds(run: dict) -> float:
    return sum(r.get("seconds", 0.0) for r in run["results"])


def _python_loop(n: int) -> int:
    total = 0
    for i in range(n):
        total += i % 7
    return total


def _array_sweeps(n: int) -> float:
    import numpy as np

    a, b = np.ones(4_000_000), np.ones(4_000_000)  # 32 MB each: beyond the caches
    for _ in range(n):
        a += b * 1.0001
    return float(a[0])


def _pool_seconds(kernel, size: int, n: int) -> float:
    """Wall time of 4 equal pieces ``kernel(size)`` on a new process pool of ``n``, the
    pool started and its processes' imports made first."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(n) as pool:
        list(pool.map(kernel, [size // 20] * n))
        started = time.perf_counter()
        list(pool.map(kernel, [size] * 4))
        return time.perf_counter() - started


def python_loop_ratio(size: int = 4_000_000) -> float:
    """What two processes get here now: 4 equal pieces of a pure-Python loop on a
    pool of 1 against a pool of 2 (wall time of 1 over wall time of 2)."""
    return _pool_seconds(_python_loop, size, 1) / _pool_seconds(_python_loop, size, 2)


def machine_scaling() -> dict:
    """The machine's own ceiling: a pure-Python loop and memory-bound numpy sweeps, the
    same work on a process pool of 1 and of 2 (alternated 1, 2, 1, 2), so that the
    workers' scaling can be read against what two processes get here at all."""
    kernels = {"python loop": (_python_loop, 8_000_000), "numpy sweeps over 32 MB arrays": (_array_sweeps, 60)}
    out: dict[str, dict[int, list[float]]] = {}
    for name, (kernel, size) in kernels.items():
        for n in (1, 2, 1, 2):
            out.setdefault(name, {}).setdefault(n, []).append(_pool_seconds(kernel, size, n))
    return out


def migration_inbox(work: Path, n_files: int, seconds: float, name: str = "migration") -> Path:
    from synthetic.session import write_session

    session = write_session(work / f"{name}-source", seed=77, n_trials=1, trial_seconds=seconds,
                            static_seconds=seconds)
    trial = next(session.glob("*trial01.c3d")).read_bytes()
    inbox = work / name
    inbox.mkdir()
    for i in range(n_files):
        # One extra 512-byte block after the data: distinct bytes, the same motion.
        block = f"copy {i:06d}".encode().ljust(512, b"\0")
        (inbox / f"legacy_{i:06d}.c3d").write_bytes(trial + block)
    return inbox


def main() -> None:
    parser = argparse.ArgumentParser()
    # The generator's own trial length; shorter trials measure Prefect's per-run cost
    # more than the workers.
    parser.add_argument("--trial-seconds", type=float, default=12.0)
    parser.add_argument("--batch-sessions", type=int, default=8)
    parser.add_argument("--pairs", type=int, default=3,
                        help="pairs of 1- and 2-worker runs, for ingest and for re-process")
    parser.add_argument("--migration-files", type=int, default=3000)
    parser.add_argument("--migration-seconds", type=float, default=0.5)
    parser.add_argument("--skip-migration", action="store_true")
    parser.add_argument("--migration-from", type=Path, default=None,
                        help="with --skip-migration: report the migration figures of an earlier run's JSON "
                             "(dated as that run)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    import dask
    from bench_capture_cost import bare_read_seconds
    from distributed import Client, LocalCluster

    from flows.api import run_api
    from flows.executors import LOCAL_CLUSTER_CONFIG
    from flows.ingest import find_c3d_files
    from synthetic.session import write_session

    work = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    os.environ["PREFECT_HOME"] = str(work / "prefect-home")
    lines: list[str] = []
    facts: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    try:
        with run_api() as first_api:
            pass
        with run_api() as api:
            facts["api_first_start_s"] = first_api.start_seconds
            facts["api_start_s"] = api.start_seconds
            print(f"API {api.url}: first start {first_api.start_seconds:.1f} s, then {api.start_seconds:.1f} s",
                  file=sys.stderr)

            # -- a nine-trial session, one capture at a time in this process --------
            # One capture first, not timed: this process pays its imports and starts its
            # reader server once, as every worker does before its first capture.
            ingest([write_session(work / "warm-nine", seed=8, n_trials=1, trial_seconds=2.0, static_seconds=1.0)],
                   work / "arch-warm-nine")
            nine = write_session(work / "nine", seed=2003, n_trials=9)
            files = find_c3d_files([nine])
            read_s = bare_read_seconds(files)
            run = ingest([nine], work / "arch-nine")
            units_s = sum(r["seconds"] for r in run["results"])
            per_stage: dict[str, float] = {}
            for r in run["results"]:
                for stage, rec in r["stages"].items():
                    per_stage[stage] = per_stage.get(stage, 0.0) + rec["seconds"]
            stage_s = sum(per_stage.values())
            facts["nine"] = {"wall": run["wall"], "units_s": units_s, "stage_s": stage_s, "read_s": read_s,
                             "per_stage": per_stage, "statuses": sorted({r["status"] for r in run["results"]})}
            print(f"nine-trial session: {run['wall']:.1f} s", file=sys.stderr)

            # -- sessions for the batches --------------------------------------------
            sessions = [write_session(work / "sessions", seed=500 + i, n_trials=3, trial_seconds=args.trial_seconds,
                                      static_seconds=2.0) for i in range(8)]
            batch = sessions[: args.batch_sessions]

            clusters = {}
            for n in (1, 2):
                started = time.perf_counter()
                # As ``--dask-workers N`` starts its cluster (flows.executors).
                with dask.config.set(LOCAL_CLUSTER_CONFIG):
                    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                           dashboard_address=None, silence_logs=40)
                client = Client(cluster)
                client.wait_for_workers(n)
                clusters[n] = (cluster, client, time.perf_counter() - started)
                print(f"cluster of {n}: {clusters[n][2]:.1f} s", file=sys.stderr)
            facts["cluster_start_s"] = {n: c[2] for n, c in clusters.items()}

            # Warm each worker (imports) with a one-capture run, not timed.
            warm = write_session(work / "warm", seed=9, n_trials=1, trial_seconds=1.0, static_seconds=1.0)
            for n, (cluster, _, _) in clusters.items():
                ingest([warm], work / f"arch-warm{n}", cluster.scheduler_address)

            facts["ingest"] = {}
            facts["machine_beside"] = {"ingest": [], "reprocess": []}
            order = [n for i in range(args.pairs) for n in ((1, 2) if i % 2 == 0 else (2, 1))]
            for i, n in enumerate(order):  # alternated pairs: the machine is noisy
                cluster = clusters[n][0]
                run = ingest(batch, work / f"arch-batch{n}-{time.monotonic_ns()}", cluster.scheduler_address)
                facts["ingest"].setdefault(n, []).append(
                    {"wall": run["wall"], "count": run["count"], "units_s": _units_seconds(run), "cpu_s": run["cpu_s"],
                     "statuses": sorted({r["status"] for r in run["results"]})})
                print(f"ingest {run['count']} on {n}: {run['wall']:.1f} s", file=sys.stderr)
                if i % 2:
                    facts["machine_beside"]["ingest"].append(python_loop_ratio())

            # GROWTH_ROUNDS rounds, each size once per round in a rotated order: one run per size
            # on a shared host measures the host's hour as much as the batch's size.
            facts["growth"] = {}
            address2 = clusters[2][0].scheduler_address
            sizes = (2, 4, 8)
            for round_ in range(GROWTH_ROUNDS):
                for k in sizes[round_ % len(sizes):] + sizes[:round_ % len(sizes)]:
                    archive = work / f"arch-growth{k}-{round_}"
                    run = ingest(sessions[:k], archive, address2)
                    entry = facts["growth"].setdefault(run["count"], {"walls": [], "statuses": []})
                    entry["walls"].append(run["wall"])
                    entry["statuses"] = sorted(set(entry["statuses"]) | {r["status"] for r in run["results"]})
                    print(f"growth {run['count']}: {run['wall']:.1f} s", file=sys.stderr)
            big_archive = work / "arch-growth8-0"

            facts["raw"] = raw_scaling(work, seconds=args.trial_seconds)
            facts["machine"] = machine_scaling()

            facts["reprocess"] = {}
            for i, n in enumerate(order):
                tag = f"+bench{i}"
                bump_motion_version(tag)
                for _, client, _ in clusters.values():
                    client.run(bump_motion_version, tag)
                # Each run starts from its own copy of the same archive: re-processing the
                # one archive again and again would give each later run one more derived
                # version per bag, and a bag's update grows with its versions.
                archive = work / f"arch-reprocess{i}"
                shutil.copytree(big_archive, archive, symlinks=True)
                run = reprocess(archive, clusters[n][0].scheduler_address)
                facts["reprocess"].setdefault(n, []).append(
                    {"wall": run["wall"], "count": run["count"], "units_s": _units_seconds(run), "cpu_s": run["cpu_s"],
                     "statuses": sorted({r["status"] for r in run["results"]})})
                print(f"reprocess {run['count']} on {n}: {run['wall']:.1f} s", file=sys.stderr)
                if i % 2:
                    facts["machine_beside"]["reprocess"].append(python_loop_ratio())

            if args.skip_migration and args.migration_from:
                earlier = json.loads(args.migration_from.read_text())
                facts["migration"] = {**earlier["migration"], "from": str(args.migration_from),
                                      "date": earlier.get("date", "an earlier run")}
            if not args.skip_migration:
                inbox = migration_inbox(work, args.migration_files, args.migration_seconds)
                run = ingest([inbox], work / "arch-migration", address2)
                counts: dict[str, int] = {}
                for r in run["results"]:
                    counts[r["status"]] = counts.get(r["status"], 0) + 1
                from prefect import get_client

                with get_client(sync_client=True) as prefect_client:
                    flow_run = prefect_client.read_flow_run(run["summary"]["flow_run_id"])
                # What one catalog fold costs on an archive of that size (one entry pending).
                from archive import catalog

                migrated = work / "arch-migration"
                catalog.journal_capture(migrated, next((migrated / "captures").iterdir()).name)
                started = time.perf_counter()
                catalog.apply_journal(migrated)
                fold_s = time.perf_counter() - started
                facts["migration"] = {"files": args.migration_files, "wall": run["wall"], "counts": counts,
                                      "catalog_fold_s": fold_s,
                                      "results": len(run["results"]),
                                      "parameters_bytes": len(json.dumps(flow_run.parameters)),
                                      "inputs_bytes": (run["folder"] / "inputs.jsonl").stat().st_size}
                print(f"migration {args.migration_files}: {run['wall']:.1f} s {counts}", file=sys.stderr)

            facts["worker_peak_rss_mb"] = {n: sorted(c[1].run(worker_peak_rss_mb).values())
                                           for n, c in clusters.items()}
            facts["parent_peak_rss_mb"] = worker_peak_rss_mb()
            for cluster, client, _ in clusters.values():
                client.close()
                cluster.close()
        lines = report(facts, args)
        text = "\n".join(lines) + "\n"
        print(text)
        (work / "facts.json").write_text(json.dumps(facts, indent=1, default=str))
        if args.out:
            args.out.write_text(text)
            args.out.with_suffix(".json").write_text(json.dumps(facts, indent=1, default=str) + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _median(values: list[float]) -> float:
    values = sorted(values)
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else (values[mid - 1] + values[mid]) / 2


def report(facts: dict, args: argparse.Namespace) -> list[str]:
    nine = facts["nine"]
    share = (nine["wall"] - nine["units_s"]) / nine["wall"]
    lines = [
        "# Scale benchmark",
        "",
        f"`.venv/bin/python bench/bench_scale.py --out bench/results_scale.md` "
        f"(trials of {args.trial_seconds:g} s in the batches), {time.strftime('%Y-%m-%d')}, 2 cores.",
        "",
        "## One session, one capture at a time (orchestration and cost per trial)",
        "",
        f"- Prefect API start: {facts['api_first_start_s']:.1f} s in a new PREFECT_HOME, "
        f"{facts['api_start_s']:.1f} s after (once per run, not per worker)",
        f"- nine-trial session (1 static + 9 dynamic, 12 s trials): **{nine['wall']:.1f} s** wall, statuses "
        f"{nine['statuses']}",
        f"- captures' own time {nine['units_s']:.1f} s; Prefect and the run's bookkeeping "
        f"{nine['wall'] - nine['units_s']:.1f} s = **{share:.1%}** of the wall time",
        f"- stage compute {nine['stage_s']:.1f} s against a bare ezc3d read of the same 10 files "
        f"{nine['read_s']:.2f} s: **{nine['stage_s'] / nine['read_s']:.1f}x** "
        f"(without the QC page {(nine['stage_s'] - nine['per_stage'].get('report', 0)) / nine['read_s']:.1f}x)",
        "",
        "| stage | seconds | share |",
        "|---|---:|---:|",
        *[f"| {k} | {v:.2f} | {v / nine['stage_s']:.0%} |" for k, v in nine["per_stage"].items()],
        "",
        "## Workers",
        "",
        "Local Dask clusters started before timing "
        f"({', '.join(f'{n} worker(s): {s:.1f} s' for n, s in facts['cluster_start_s'].items())}), "
        "warmed by a one-capture run; runs in pairs, 1 then 2 workers, the next pair 2 then 1. "
        "Each re-process run works on its own copy of the same archive (one derived version per "
        "capture before it, two after).",
        "",
        "Throughput 2 / 1: the median over the pairs of each pair's ratio (pairs in brackets). "
        "Machine beside: right after each pair, 4 pieces of a pure-Python loop on a pool of 1 "
        "against a pool of 2, the most two processes got from the host at that time. Busy: the "
        "captures' own seconds over the wall time and the workers (how full the orchestration "
        "keeps them). One capture 2 / 1: a capture's mean time when two run at once against one "
        "at a time.",
        "",
        "| work | captures | 1 worker (s) | 2 workers (s) | throughput 2 / 1 | machine beside | busy on 2 "
        "| one capture 2 / 1 |",
        "|---|---:|---|---|---:|---:|---:|---:|",
    ]

    def busy_and_slowdown(walls: dict, units: dict) -> tuple[str, str]:
        if not units:
            return "", ""
        busy = sum(units[2]) / (2 * sum(walls[2]))
        return f"{busy:.0%}", f"{sum(units[2]) / sum(units[1]):.2f}x"

    for name in ("ingest", "reprocess"):
        runs = facts[name]
        one, two = [r["wall"] for r in runs[1]], [r["wall"] for r in runs[2]]
        busy, slow = busy_and_slowdown({n: [r["wall"] for r in runs[n]] for n in (1, 2)},
                                       {n: [r["units_s"] for r in runs[n]] for n in (1, 2)})
        pairs = [a / b for a, b in zip(one, two, strict=True)]
        beside = facts.get("machine_beside", {}).get(name, [])
        lines.append(f"| {name} | {runs[1][0]['count']} | {', '.join(f'{w:.1f}' for w in one)} | "
                     f"{', '.join(f'{w:.1f}' for w in two)} | **{_median(pairs):.2f}x** "
                     f"({', '.join(f'{r:.2f}' for r in pairs)}) | "
                     + (f"{_median(beside):.2f}x ({', '.join(f'{r:.2f}' for r in beside)})" if beside else "")
                     + f" | {busy} | {slow} |")
    raw = facts["raw"]
    one, two = raw["walls"][1], raw["walls"][2]
    cpu_lines = []
    for name in ("ingest", "reprocess"):
        for n in (1, 2):
            runs = [r for r in facts[name][n] if "cpu_s" in r]
            if runs:
                count = sum(r["count"] for r in runs)
                per = {k: 1000 * sum(r["cpu_s"][k] for r in runs) / count for k in runs[0]["cpu_s"]}
                # Two cores shared by two workers and the flow and API: at most 2 W / (W + O)
                # of one worker's throughput, O running on the idle core beside one worker.
                ceiling = 2 * per["workers"] / (per["workers"] + per["flow"] + per["api"])
                cpu_lines.append(f"| {name} | {n} | " + " | ".join(f"{per[k]:.0f}" for k in ("workers", "flow", "api"))
                                 + f" | {100 * (per['flow'] + per['api']) / per['workers']:.0f}% | "
                                 + (f"{ceiling:.2f}x |" if n == 2 else "|"))
    busy, slow = busy_and_slowdown(raw["walls"], raw.get("units_s", {}))
    lines.append(f"| the same work without Prefect or Dask: {raw['files']} loose {raw['seconds']:g} s trials "
                 f"on a process pool | {raw['files']} | "
                 f"{', '.join(f'{w:.1f}' for w in one)} | {', '.join(f'{w:.1f}' for w in two)} | "
                 f"{_median(one) / _median(two):.2f}x | | {busy} | {slow} |")
    for kernel, walls in facts.get("machine", {}).items():
        one, two = walls[1], walls[2]
        lines.append(f"| the machine alone: {kernel}, 4 equal pieces | | {', '.join(f'{w:.2f}' for w in one)} | "
                     f"{', '.join(f'{w:.2f}' for w in two)} | {_median(one) / _median(two):.2f}x | | | |")
    if cpu_lines:
        lines += ["", "CPU per capture (ms): the workers and their reader and bagit children; this process "
                  "(the flow, its Prefect client, the Dask scheduler); the run's API server. On 2 cores the last "
                  "two take from the workers once both are busy. Ceiling on 2 cores: 2 W / (W + O), W the "
                  "workers' CPU and O the flow's and API's, per capture: the most two workers could give "
                  "against one with this CPU, on a host that gave two processes the full two cores "
                  "(derived from the CPU figures, not timed).", "",
                  "| work | workers | workers and their children | flow | API server | flow + API against workers "
                  "| ceiling on 2 cores |",
                  "|---|---:|---:|---:|---:|---:|---:|", *cpu_lines]
    lines += ["", "Statuses: " + "; ".join(
        f"{name} on {n}: {sorted({s for r in facts[name][n] for s in r['statuses']})}"
        for name in ("ingest", "reprocess") for n in (1, 2)), ""]
    growth = facts["growth"]
    base = None
    lines += ["## Cost growth (2 workers)", "",
              f"{GROWTH_ROUNDS} rounds, each size once per round, the order rotated from round to round; "
              "the median wall of each size.", "",
              "| captures | walls (s) | s per capture, median | against 8 |", "|---:|---|---:|---:|"]
    for count, g in sorted(growth.items(), key=lambda kv: int(kv[0])):
        walls = g["walls"]
        per = _median(walls) / int(count)
        base = base or per
        lines.append(f"| {count} | {', '.join(f'{w:.1f}' for w in walls)} | {per:.2f} | {per / base:.2f} |")
    if "migration" in facts:
        m = facts["migration"]
        lines += ["", "## Migration of loose files (2 workers)", "",
                  *([f"From the full run of {m['date']} (`{m['from']}`), not re-run here.", ""] if "from" in m else []),
                  f"- {m['files']} files of {args.migration_seconds:g} s: **{m['wall']:.0f} s** "
                  f"({m['wall'] / m['files']:.3f} s per file); results {m['results']}, {m['counts']}",
                  f"- the flow's parameters: {m['parameters_bytes']} bytes; the batch's inputs.jsonl "
                  f"{m['inputs_bytes'] / 1e6:.1f} MB, read by the flow from disk",
                  f"- one catalog fold on the migrated archive ({m['files']} rows): {m['catalog_fold_s']:.2f} s"]
    lines += ["", "## Peak memory", "",
              "- worker processes (ru_maxrss): "
              + "; ".join(f"{n} worker(s): " + ", ".join(f"{v:.0f} MB" for v in vs)
                          for n, vs in facts["worker_peak_rss_mb"].items()),
              "- this process (flow, Prefect client, nine-trial session run in it): "
              f"{facts['parent_peak_rss_mb']:.0f} MB"]
    return lines


if __name__ == "__main__":
    main()
