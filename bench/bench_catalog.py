"""What appending one capture to the catalog costs as the archive grows.

    .venv/bin/python bench/bench_catalog.py [--sizes 10 1000 10000] [--out bench/results_catalog.md]

One real capture is archived (a short generated trial, no Prefect). The catalog is then
filled with ``N - 1`` more rows copied from its own (each with its own capture id,
location and sha256: the tables are what an archive of N captures holds, the bags
behind the copies are not), and appending the real capture again is timed: its
journal entry (what a worker writes) and the fold of that entry into the catalog (what
the flow does every few seconds and at the end of a run: one segment appended). Each
figure is the median of ``--repeats`` appends; the ratio is against the smallest size,
in the same run.

Two more figures per size: the fold when the segments are one row short of being
written into the tables (the most segments a fold ever lists), and that rewrite
itself, which comes once per ``max(COMPACT_MIN_ROWS, COMPACT_SHARE * N)`` appended
rows; "amortised" adds its share to each append. ``load`` is what a reader pays with
those segments pending (it reads every row, so it grows with the archive).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _copies(rows: list[dict], key_rows: list[dict], n: int) -> tuple[list[dict], list[dict]]:
    """``n`` copies of the capture row (and its derived rows) under new names."""
    capture, derived = [], []
    for i in range(n):
        name = f"copy{i:06d}-{key_rows[0]['capture_id'][-12:]}"
        sha = f"{i:064x}"
        capture += [{**r, "capture_id": name, "location": f"captures/{name}", "sha256": sha} for r in key_rows]
        derived += [{**r, "capture_id": name} for r in rows]
    return capture, derived


def measure(sizes: list[int], repeats: int) -> dict[int, dict[str, float]]:
    from archive import catalog
    from flows import batches, work
    from flows.jobs import CaptureUnit
    from synthetic.session import write_session

    tmp = Path(tempfile.mkdtemp(prefix="bench-catalog-"))
    try:
        session = write_session(tmp / "inbox", seed=31, n_trials=1, trial_seconds=0.5, static_seconds=0.5)
        root = tmp / "archive"
        unit = next(batches.ingest_units([str(session)]))
        result = work.archive_capture(CaptureUnit.from_json(unit), str(root))
        assert result["status"] == "archived", result
        catalog.apply_journal(root)
        tables = catalog.load(root)
        real_captures = tables["captures"].to_pylist()
        real_derived = tables["derived"].to_pylist()
        audits = catalog.read_audits(root)
        out: dict[int, dict[str, float]] = {}
        # The first size is measured twice and the first pass dropped: it pays for the
        # imports and caches every later one finds warm.
        for size in [min(sizes), *sizes]:
            copies, copied_derived = _copies(real_derived, real_captures, size - 1)
            with catalog.archive_lock(root):
                catalog._write_tables(root, catalog.assemble(real_captures + copies, real_derived + copied_derived,
                                                             audits))
            journal_s, fold_s = [], []
            for _ in range(repeats):
                started = time.perf_counter()
                catalog.journal_capture(root, result["capture_id"])
                journal_s.append(time.perf_counter() - started)
                started = time.perf_counter()
                folded = catalog.apply_journal(root)
                fold_s.append(time.perf_counter() - started)
                assert folded == 1
            assert catalog.load(root)["captures"].num_rows == size
            # The segments one row short of a rewrite: copies of the last one.
            due_rows = max(catalog.COMPACT_MIN_ROWS, math.ceil(catalog.COMPACT_SHARE * size))
            files = catalog._segment_files(root)
            last = files[-1][0]
            for k in range(due_rows - 1 - len(files)):
                (last.parent / f"{time.time_ns():020d}-1-{k:08x}.json").write_bytes(last.read_bytes())
            generation = catalog._stored_generation(root)
            (last.parent / catalog.SEGMENT_COUNT_FILE).write_text(
                json.dumps({"base_generation": generation, "rows": due_rows - 1}))
            started = time.perf_counter()
            assert catalog.load(root)["captures"].num_rows == size
            load_s = time.perf_counter() - started
            catalog.journal_capture(root, result["capture_id"])
            with catalog.archive_lock(root):  # the fold without its rewrite: the segment alone
                files_before = len(catalog._segment_files(root))
                started = time.perf_counter()
                entries = [e for _, e in catalog._pending(root)]
                ops = [catalog._op_from_disk(root, e["kind"], e["name"]) for e in entries]
                due = catalog._rewrite_due(root, catalog._write_segment(root, catalog._stored_generation(root), ops))
                full_fold_s = time.perf_counter() - started
                for path, _ in catalog._pending(root):
                    path.unlink()
            assert due and files_before == due_rows - 1
            started = time.perf_counter()
            catalog.compact(root)
            rewrite_s = time.perf_counter() - started
            assert not catalog._segment_files(root)
            started = time.perf_counter()
            assert catalog.load(root)["captures"].num_rows == size
            bare_load_s = time.perf_counter() - started
            out[size] = {"journal_s": statistics.median(journal_s), "fold_s": statistics.median(fold_s),
                         "full_fold_s": full_fold_s, "rewrite_s": rewrite_s, "rewrite_every": due_rows,
                         "amortised_s": statistics.median(journal_s) + statistics.median(fold_s)
                         + rewrite_s / due_rows, "load_s": load_s,
                         "bare_load_s": bare_load_s}
            print(f"{size} captures: journal {out[size]['journal_s'] * 1000:.2f} ms, "
                  f"fold {out[size]['fold_s'] * 1000:.1f} ms, rewrite {rewrite_s * 1000:.0f} ms "
                  f"every {due_rows}", file=sys.stderr)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 1000, 10000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    figures = measure(args.sizes, args.repeats)
    base = figures[min(figures)]
    lines = ["# Catalog append cost", "",
             f"`.venv/bin/python bench/bench_catalog.py` ({time.strftime('%Y-%m-%d')}, median of {args.repeats} "
             "appends of one capture to a catalog of that many rows; ratios against the smallest size)", "",
             "| captures | journal entry (ms) | fold: one segment (ms) | fold, segments one row short of a rewrite "
             "(ms) | rewrite of the tables (ms) | rewrite every | amortised append (ms) | load with those "
             "segments (ms) | load, no segment (ms) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for size, f in sorted(figures.items()):
        def cell(key: str, digits: int = 1, f: dict[str, float] = f) -> str:
            return f"{f[key] * 1000:.{digits}f} ({f[key] / base[key]:.2f}x)"
        lines.append(f"| {size} | {cell('journal_s', 2)} | {cell('fold_s')} | {cell('full_fold_s')} | "
                     f"{cell('rewrite_s', 0)} | {f['rewrite_every']} | {cell('amortised_s')} | {cell('load_s', 0)} | "
                     f"{cell('bare_load_s', 0)} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
