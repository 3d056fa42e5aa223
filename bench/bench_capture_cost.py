"""What one capture costs in the pipeline's stages, against a bare ezc3d read of it.

    .venv/bin/python bench/bench_capture_cost.py [--trials 9] [--trial-seconds 12]
        [--peak-seconds 60] [--no-rss] [--rounds 3] [--out bench/results_capture_cost.md]

In one process and without Prefect: runs every stage once on a 2 s session (untimed:
what a worker process pays once), generates a session (``write_session``), reads every
file once with a bare ``ezc3d.c3d(path)`` (the baseline, best of three passes), then
runs each stage function of ``flows/stages.py`` in sequence per trial, as the pipeline
runs them (the static trial first, then each dynamic trial with the static trial's work
folder). The read and the stages are measured in ``--rounds`` rounds (3), each the read,
the stages and the read again (the faster read counts), and the round of the median
ratio is reported. Reports per-stage seconds, the ratio pipeline / read with and without
the QC report, and, for one 60 s dynamic trial (72 markers, 120 Hz), the tracemalloc
peak of each stage call against the size of the trial's float64 marker array, and the
resident-memory peak of each stage run in a fresh forked child.

``measure_capture_cost(...)`` returns the figures as a dict for other benchmarks.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import gc
import os
import shutil
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import ezc3d  # noqa: E402
import yaml  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from archive.carriers import load_capture  # noqa: E402
from flows import stages  # noqa: E402
from flows.allocator import keep_freed_memory_for_reuse  # noqa: E402
from schemas.hashing import sha256_of_file  # noqa: E402
from synthetic.session import write_session  # noqa: E402

STAGE_ORDER = ("ingest", "validate", "gapfill", "skeleton", "motion", "export", "report")


def _trial_files(session: Path) -> tuple[Path, list[Path], dict[str, Any]]:
    meta = yaml.safe_load((session / "session.yaml").read_text())
    static = session / meta["static_trial"]
    dynamics = [session / t["file"] for t in meta["trials"] if not t["static"]]
    return static, dynamics, meta


def _stage_calls(original: Path, work: Path, static_work: Path | None, meta: dict[str, Any],
                 static_sha: str | None = None) -> list[tuple[str, Callable[[], Any]]]:
    """The stage calls for one capture, in the pipeline's order, as closures.

    Later stages need what ingest learnt (marker set, parameters): ``state`` carries it,
    as the pipeline's job dict does. Each closure does what the Prefect task around the
    stage does (e.g. gap fill loads the static capture as its reference).
    """
    state: dict[str, Any] = {}
    sha = sha256_of_file(original)

    def ingest():
        capture, outcome = stages.run_ingest(original, work, stages.INGEST_TIMEOUT_S)
        markerset = stages.detect_markerset(capture.labels, meta.get("marker_set"))
        state["markerset"] = markerset
        state["parameters"] = stages.stage_parameters(
            markerset=markerset, sha256=sha, static_sha256=static_sha)
        return outcome

    def validate():
        return stages.run_validate(work, source_path=str(original))[1]

    def gapfill():
        reference = load_capture(static_work) if static_work else None
        return stages.run_gapfill(work, reference, state["parameters"]["gapfill"])

    def skeleton():
        return stages.run_skeleton(work, static_work, state["markerset"])

    def motion():
        return stages.run_motion(work, state["markerset"], state["parameters"]["motion"])

    def export():
        state["provenance"] = stages.capture_provenance(
            sha256=sha, original_name=original.name, parameters=state["parameters"],
            markerset=state["markerset"], reader=None, session=None, flow_run_id=None)
        return stages.run_export(work, state["provenance"])

    def report():
        facts = {"capture id": original.stem, "version key": state["provenance"]["version_key"]}
        return stages.run_report(work, f"QC report: {original.name}", facts, provenance=state["provenance"])

    calls = dict(ingest=ingest, validate=validate, gapfill=gapfill, skeleton=skeleton, motion=motion,
                 export=export, report=report)
    return [(name, calls[name]) for name in STAGE_ORDER]


def _check(name: str, outcome: Any, original: Path) -> None:
    status = getattr(outcome, "status", "done")
    if status == "failed":
        raise RuntimeError(f"{original.name}: stage {name} failed: {outcome.note}")


def bare_read_seconds(files: list[Path], passes: int = 3) -> float:
    best = float("inf")
    for _ in range(passes):
        started = time.perf_counter()
        for f in files:
            ezc3d.c3d(str(f))
        best = min(best, time.perf_counter() - started)
    return best


def _vm_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def _rss_in_fork(fn: Callable[[], Any]) -> int | None:
    """Resident-memory growth in bytes of ``fn`` run in a forked child, or None.

    The child resets its peak (``/proc/self/clear_refs`` 5, Linux), so the figure is
    the high-water mark during ``fn`` minus the resident size it started from, not
    the parent's history that ``ru_maxrss`` would carry over.
    """
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(read_fd)
        code = 1
        try:
            gc.collect()
            Path("/proc/self/clear_refs").write_text("5")
            start = _vm_kib("VmRSS")
            fn()
            os.write(write_fd, str((_vm_kib("VmHWM") - start) * 1024).encode())
            code = 0
        except BaseException:
            pass
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd) as pipe:
        text = pipe.read()
    _, status = os.waitpid(pid, 0)
    return int(text) if os.waitstatus_to_exitcode(status) == 0 and text else None


def _run_capture(original: Path, work: Path, static_work: Path | None, meta: dict[str, Any],
                 seconds: dict[str, float], static_sha: str | None = None) -> None:
    for name, call in _stage_calls(original, work, static_work, meta, static_sha):
        started = time.perf_counter()
        outcome = call()
        seconds[name] += time.perf_counter() - started
        _check(name, outcome, original)


def _run_session(files: list[Path], work_root: Path, meta: dict[str, Any]) -> dict[str, float]:
    """Every stage on ``files`` as the pipeline runs a session: the static trial
    (``files[0]``) first, then each dynamic trial with the static's work folder; the
    seconds of each stage, summed."""
    static, dynamics = files[0], files[1:]
    seconds = {n: 0.0 for n in STAGE_ORDER}
    static_work = work_root / static.stem
    _run_capture(static, static_work, None, meta, seconds)
    static_sha = sha256_of_file(static)
    for original in dynamics:
        _run_capture(original, work_root / original.stem, static_work, meta, seconds, static_sha)
    return seconds


def _warm_up(root: Path, seed: int) -> float:
    """Every stage once on a 2 s session, untimed in the figures: what a worker process
    pays once, not per trial (the libraries' lazy imports such as scipy.signal and
    matplotlib, the reader server's start), as the bare read is measured warm too.
    Returns its seconds."""
    started = time.perf_counter()
    session = write_session(root / "inbox-warm", seed=seed, n_trials=1, trial_seconds=2.0)
    static, dynamics, meta = _trial_files(session)
    _run_session([static, dynamics[0]], root / "warm", meta)
    return time.perf_counter() - started


def _memory_trial(root: Path, seed: int, seconds: float, rss: bool) -> dict[str, Any]:
    """tracemalloc and RSS peaks per stage for one dynamic trial of ``seconds``."""
    session = write_session(root / "inbox-peak", seed=seed, n_trials=1, trial_seconds=seconds)
    static, dynamics, meta = _trial_files(session)
    static_work = root / "peak" / static.stem
    _run_capture(static, static_work, None, meta, {n: 0.0 for n in STAGE_ORDER})
    original = dynamics[0]
    work = root / "peak" / original.stem
    peaks: dict[str, int] = {}
    calls = _stage_calls(original, work, static_work, meta, sha256_of_file(static))
    gc.collect()
    tracemalloc.start()
    try:
        for name, call in calls:
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            _check(name, call(), original)
            peaks[name] = tracemalloc.get_traced_memory()[1] - base
            gc.collect()
    finally:
        tracemalloc.stop()
    capture = load_capture(work)
    n_frames, n_points = capture.positions.shape[:2]
    array_bytes = n_frames * n_points * 3 * 8
    out: dict[str, Any] = {"n_frames": n_frames, "n_points": n_points, "rate": capture.rate,
                           "array_bytes": array_bytes, "tracemalloc_peak_bytes": peaks,
                           "tracemalloc_peak_max_bytes": max(peaks.values()),
                           "peak_over_array": max(peaks.values()) / array_bytes}
    if rss:
        # Every stage reads its inputs from disk, so each can rerun alone in a fork
        # (its outputs are overwritten with the same content).
        rss_work = root / "peak-rss" / original.stem
        rss_calls = _stage_calls(original, rss_work, static_work, meta, sha256_of_file(static))
        deltas: dict[str, int | None] = {}
        for name, call in rss_calls:
            deltas[name] = _rss_in_fork(call)
            # The fork's state (marker set, parameters) does not come back: run the
            # stage here too so that the next stage has them.
            call()
        out["rss_delta_bytes"] = deltas
    return out


def measure_capture_cost(*, trials: int = 9, trial_seconds: float = 12.0, seed: int = 2003,
                         peak_seconds: float | None = 60.0, rss: bool = True,
                         work_dir: Path | None = None, blas_threads: int | None = 1,
                         rounds: int = 1) -> dict[str, Any]:
    """Time every stage on a generated session against a bare ezc3d read.

    Returns ``seconds`` per stage (summed over the session's trials), ``read_s`` (the
    bare read of the same files), ``ratio`` and ``ratio_without_report`` (pipeline /
    read), and under ``memory`` the peaks of one ``peak_seconds`` dynamic trial (None:
    not measured). ``work_dir`` keeps the generated files; otherwise a temporary
    folder is used and removed. ``blas_threads`` holds the BLAS and OpenMP pools to
    that many threads while the stages run, as the pipeline's workers do
    (``flows/work.py``: one thread per capture); None leaves them as they are. The C
    allocator keeps freed memory for reuse, as every unit of work sets it
    (``flows/allocator.py``), before the baseline and the stages alike.
    ``rounds``: the read and the stages are measured that many times, each round the
    read, the stages and the read again (the faster read counts); the figures are the
    round of the median ratio, ``round_ratios`` every round's (on a shared machine one
    round's read and stages see the same load), and ``best_ratio`` each stage's
    fastest round summed against the fastest read (best-of on both sides, as timeit
    takes it: what the machine gives without another load).
    """
    keep_freed_memory_for_reuse()
    root = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="bench-capture-cost-"))
    limits = threadpool_limits(limits=blas_threads) if blas_threads else contextlib.nullcontext()
    try:
        with limits:
            return _measure(root, trials=trials, trial_seconds=trial_seconds, seed=seed,
                            peak_seconds=peak_seconds, rss=rss, blas_threads=blas_threads, rounds=rounds)
    finally:
        if work_dir is None:
            shutil.rmtree(root, ignore_errors=True)


def _one_round(root: Path, files: list[Path], meta: dict[str, Any]) -> tuple[float, dict[str, float]]:
    """The bare read of ``files`` (best of three passes over all of them), every stage
    over them (:func:`_run_session`), and the bare read again: ``(read_s, seconds per
    stage)``, ``read_s`` the faster of the two reads (the baseline most favourable to
    the read, so the ratio errs high)."""
    read_before = bare_read_seconds(files)
    seconds = _run_session(files, root / "derived", meta)
    return min(read_before, bare_read_seconds(files)), seconds


def _measure(root: Path, *, trials: int, trial_seconds: float, seed: int, peak_seconds: float | None,
             rss: bool, blas_threads: int | None, rounds: int = 1) -> dict[str, Any]:
    warm_up_s = _warm_up(root, seed + 2)
    session = write_session(root / "inbox", seed=seed, n_trials=trials, trial_seconds=trial_seconds)
    static, dynamics, meta = _trial_files(session)
    files = [static, *dynamics]
    measured = [_one_round(root, files, meta) for _ in range(max(rounds, 1))]
    ratios = [sum(seconds.values()) / read for read, seconds in measured]
    by_ratio = sorted(range(len(measured)), key=ratios.__getitem__)
    read_s, seconds = measured[by_ratio[(len(by_ratio) - 1) // 2]]
    total = sum(seconds.values())
    without_report = total - seconds["report"]
    result: dict[str, Any] = {
        "blas_threads": blas_threads, "trials": trials, "trial_seconds": trial_seconds, "seed": seed,
        "files": len(files), "warm_up_s": warm_up_s,
        "read_s": read_s, "seconds": seconds, "total_s": total, "total_without_report_s": without_report,
        "ratio": total / read_s, "ratio_without_report": without_report / read_s,
        "round_ratios": ratios,
        "best_ratio": sum(min(sec[n] for _, sec in measured) for n in STAGE_ORDER) / min(r for r, _ in measured),
    }
    result["memory"] = _memory_trial(root, seed + 1, peak_seconds, rss) if peak_seconds else None
    return result


def _mib(n: int | None) -> str:
    return "n/a" if n is None else f"{n / 2**20:.1f}"


def format_markdown(r: dict[str, Any], command: str, elapsed_s: float) -> str:
    lines = [
        f"# Capture cost: {r['files']} generated trials (1 static + {r['trials']} dynamic of "
        f"{r['trial_seconds']:g} s, dense72, 120 Hz), stages in one process, no Prefect",
        "",
        f"- BLAS threads while the stages run: {r['blas_threads'] or 'as the libraries chose'} "
        "(the bare read uses none)",
        f"- first, every stage once on a 2 s session, not counted below: {r['warm_up_s']:.2f} s (what a worker "
        "pays once: the libraries' lazy imports, the reader server's start)",
        *([f"- {len(r['round_ratios'])} rounds, each the read, the stages and the read again (the faster read counts); "
           "pipeline / read per round: "
           + ", ".join(f"{x:.1f}x" for x in r["round_ratios"]) + "; the round of the median ratio is shown; "
           f"each stage's fastest round against the fastest read: {r['best_ratio']:.1f}x"]
          if len(r.get("round_ratios", ())) > 1 else []),
        f"- bare ezc3d read of the same {r['files']} files (best of 3): **{r['read_s']:.3f} s**",
        f"- all stages: {r['total_s']:.2f} s; pipeline / read = **{r['ratio']:.1f}x**",
        f"- without the QC report: {r['total_without_report_s']:.2f} s; pipeline / read = "
        f"**{r['ratio_without_report']:.1f}x** (target: at most 15x for the whole pipeline)",
        "",
        "| stage | seconds | per trial | x read |",
        "|---|---|---|---|",
    ]
    for name in STAGE_ORDER:
        s = r["seconds"][name]
        lines.append(f"| {name} | {s:.2f} | {s / r['files']:.3f} | {s / r['read_s']:.1f} |")
    m = r.get("memory")
    if m:
        lines += [
            "",
            f"Memory of one dynamic trial: {m['n_points']} points x {m['n_frames']} frames "
            f"({m['n_frames'] / m['rate']:g} s at {m['rate']:g} Hz); its float64 marker array "
            f"(n_frames*n_points*3*8) is **{_mib(m['array_bytes'])} MiB**.",
            f"Largest tracemalloc peak: **{_mib(m['tracemalloc_peak_max_bytes'])} MiB = "
            f"{m['peak_over_array']:.1f}x** the array (target: at most 10x).",
            "",
            "| stage | tracemalloc peak MiB | x array | RSS growth in a fresh fork MiB |",
            "|---|---|---|---|",
        ]
        rss = m.get("rss_delta_bytes") or {}
        for name in STAGE_ORDER:
            p = m["tracemalloc_peak_bytes"][name]
            lines.append(f"| {name} | {_mib(p)} | {p / m['array_bytes']:.1f} | {_mib(rss.get(name))} |")
    lines += [
        "",
        f"`{command}`, {dt.date.today().isoformat()}, {elapsed_s:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=9)
    parser.add_argument("--trial-seconds", type=float, default=12.0)
    parser.add_argument("--peak-seconds", type=float, default=60.0, help="0: skip the memory trial")
    parser.add_argument("--seed", type=int, default=2003)
    parser.add_argument("--no-rss", action="store_true", help="skip the forked RSS measurement")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="BLAS threads during the stages, as the pipeline's workers hold them (0: leave)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="measure the read and the stages this many times; the median round is shown")
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    args = parser.parse_args()
    started = time.perf_counter()
    result = measure_capture_cost(trials=args.trials, trial_seconds=args.trial_seconds, seed=args.seed,
                                  peak_seconds=args.peak_seconds or None, rss=not args.no_rss,
                                  blas_threads=args.blas_threads or None, rounds=args.rounds)
    command = ".venv/bin/python bench/bench_capture_cost.py " + " ".join(sys.argv[1:])
    text = format_markdown(result, command.strip(), time.perf_counter() - started)
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
