"""Ingest cost against a bare in-process ezc3d read of the same file, same run.

    .venv/bin/python bench/bench_ingest.py [--repeat N]

For every corpus file that ezc3d reads in-process without harm (MANIFEST.json), it
times: a bare ``ezc3d.c3d(path)``; ``parse_isolated`` (the child process alone); and
``read_c3d`` (child process + conversion + hashing). It also times a child that only
imports the readers, the fixed price of isolation. Results are medians over repeats,
given as ratios to the bare read because these machines are noisy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import ezc3d

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tasks.ingest import parse_isolated, read_c3d  # noqa: E402

CORPUS = REPO.parent / "shared" / "data" / "c3d"


def median_seconds(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    entries = json.loads((CORPUS / "MANIFEST.json").read_text())["files"]
    rows = []
    spawn = median_seconds(
        lambda: subprocess.run([sys.executable, "-c", "import numpy, ezc3d"], check=True),
        args.repeat,
    )
    for e in entries:
        ez = e["ezc3d_1_7_2"]
        if not (ez.get("ok") and ez.get("frames")):
            continue
        path = CORPUS / e["path"]
        bare = median_seconds(lambda p=path: ezc3d.c3d(str(p)), args.repeat)
        child = median_seconds(lambda p=path: parse_isolated(p), args.repeat)
        full = median_seconds(lambda p=path: read_c3d(p), args.repeat)
        rows.append((e["path"], e["bytes"], bare, child, full))
    print(f"child process that only imports numpy and ezc3d: {spawn * 1000:.0f} ms\n")
    print("| file | MB | bare ezc3d ms | child parse ms | read_c3d ms | read_c3d / bare | (read_c3d - spawn) / bare |")
    print("|---|---|---|---|---|---|---|")
    for name, size, bare, child, full in rows:
        print(f"| {name} | {size / 1e6:.2f} | {bare * 1000:.1f} | {child * 1000:.0f} | {full * 1000:.0f} | "
              f"{full / bare:.1f} | {(full - spawn) / bare:.1f} |")
    total_bare = sum(r[2] for r in rows)
    total_full = sum(r[4] for r in rows)
    print(f"\nall {len(rows)} files: bare {total_bare:.2f} s, read_c3d {total_full:.2f} s, "
          f"ratio {total_full / total_bare:.1f}; isolation's fixed cost {spawn * len(rows):.2f} s "
          f"({spawn * len(rows) / total_full:.0%} of read_c3d)")


if __name__ == "__main__":
    main()
