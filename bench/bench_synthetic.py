"""Synthetic session benchmark: how long a demo-sized session takes to write, and what
the occlusion model does to it.

Writes one static plus nine dynamic trials (the demo's session) and reports the wall
time, file sizes, the share of missing samples per trial, the gap-length distribution
(frames and seconds), the markers lost most often, and the hip displacement reached.

Run: ``.venv/bin/python bench/bench_synthetic.py [--seed N] [--trials K] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import ezc3d
import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from synthetic.occlusion import gap_lengths
from synthetic.session import write_session


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=2003)
    parser.add_argument("--trials", type=int, default=9)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_synthetic_"))

    start = time.perf_counter()
    folder = write_session(out, seed=args.seed, n_trials=args.trials)
    elapsed = time.perf_counter() - start

    gaps_all: list[np.ndarray] = []
    per_marker: dict[str, list[float]] = {}
    per_trial = []
    hip_max = 0.0
    rate = 120.0
    for path in sorted(folder.glob("*.c3d")):
        c3d = ezc3d.c3d(str(path))
        rate = float(c3d["parameters"]["POINT"]["RATE"]["value"][0])
        labels = list(c3d["parameters"]["POINT"]["LABELS"]["value"])
        missing = np.isnan(c3d["data"]["points"][:3]).any(axis=0).T  # (frames, markers)
        gaps = gap_lengths(missing)
        gaps_all.append(gaps)
        for label, fraction in zip(labels, missing.mean(axis=0), strict=True):
            per_marker.setdefault(label, []).append(float(fraction))
        dropouts = int(sum(missing[-1]))
        per_trial.append(
            {"trial": path.stem, "frames": missing.shape[0], "missing": round(float(missing.mean()), 4),
             "gaps": len(gaps), "markers_missing_at_end": dropouts}
        )
        table = pq.read_table(folder / "truth" / f"{path.stem}.parquet", columns=["kind", "x", "y", "z"])
        rows = table.filter(pc.equal(table.column("kind").cast("string"), "hip_displacement"))
        xyz = np.stack([rows.column(c).to_numpy() for c in ("x", "y", "z")], axis=1)
        hip_max = max(hip_max, float(np.linalg.norm(xyz, axis=1).max()))
    gaps = np.concatenate(gaps_all)
    dynamic = [t for t in per_trial if not t["trial"].endswith("static")]
    worst = sorted(((np.mean(v), k) for k, v in per_marker.items()), reverse=True)[:8]
    report = {
        "session": str(folder),
        "trials": len(per_trial),
        "seconds_to_write": round(elapsed, 2),
        "bytes": sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()),
        "missing_fraction_dynamic": round(float(np.mean([t["missing"] for t in dynamic])), 4),
        "gap_count": len(gaps),
        "gap_frames_percentiles_5_25_50_75_95_max": [
            int(v) for v in np.percentile(gaps, [5, 25, 50, 75, 95, 100])
        ],
        "gaps_over_1s": int((gaps > rate).sum()),
        "gaps_up_to_5_frames": int((gaps <= 5).sum()),
        "most_missing_markers": [[k, round(float(v), 3)] for v, k in worst],
        "hip_displacement_max_mm": round(hip_max * 1000.0, 2),
        "per_trial": per_trial,
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
