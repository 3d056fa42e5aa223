"""What appending one capture to the catalog costs as the archive grows.

    .venv/bin/python bench/bench_catalog.py [--sizes 10 1000 10000] [--out bench/results_catalog.md]

One real capture is archived (a short generated trial, no Prefect). The catalog is then
filled with ``N - 1`` more rows copied from its own (each with its own capture id,
location and sha256: the tables are what an archive of N captures holds, the bags
behind the copies are not), and appending the real capture again is timed: its
journal entry (what a worker writes) and the fold of that entry into the tables (what
the flow does every few seconds and at the end of a run). Each figure is the median
of ``--repeats`` appends; the ratio is against the smallest size, in the same run.
"""

from __future__ import annotations

import argparse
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
    from synthetic.session import write_session

    tmp = Path(tempfile.mkdtemp(prefix="bench-catalog-"))
    try:
        session = write_session(tmp / "inbox", seed=31, n_trials=1, trial_seconds=0.5, static_seconds=0.5)
        root = tmp / "archive"
        unit = next(batches.ingest_units([str(session)]))
        result = work.archive_capture(unit, str(root))
        assert result["status"] == "archived", result
        catalog.apply_journal(root)
        tables = catalog.load(root)
        real_captures = tables["captures"].to_pylist()
        real_derived = tables["derived"].to_pylist()
        audits = catalog.read_audits(root)
        out: dict[int, dict[str, float]] = {}
        for size in sizes:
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
            rows = catalog.load(root)["captures"].num_rows
            assert rows == size, (rows, size)
            out[size] = {"journal_s": statistics.median(journal_s), "fold_s": statistics.median(fold_s)}
            print(f"{size} captures: journal {out[size]['journal_s'] * 1000:.2f} ms, "
                  f"fold {out[size]['fold_s'] * 1000:.1f} ms", file=sys.stderr)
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
             "appends of one capture to a catalog of that many rows)", "",
             "| captures in the catalog | journal entry (ms) | against the smallest | fold into the tables (ms) "
             "| against the smallest |",
             "|---:|---:|---:|---:|---:|"]
    for size, f in sorted(figures.items()):
        lines.append(f"| {size} | {f['journal_s'] * 1000:.2f} | {f['journal_s'] / base['journal_s']:.2f}x | "
                     f"{f['fold_s'] * 1000:.1f} | {f['fold_s'] / base['fold_s']:.2f}x |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
