"""Skeleton build + FK/IK cost on a 72-marker, 60 s, 120 Hz trial, one core.

    .venv/bin/python bench/bench_kinematics.py [--repeat N] [--seconds S]

Generates a dense72 session in memory (static trial and one dynamic trial, with the
generator's occlusion), then times ``calibrate_skeleton`` on the static trial and
``solve_motion`` on the dynamic one. The machine is shared and noisy, so each is also
given as a ratio to two baselines (times are CPU seconds of the process) timed in the same run on the same data:
``evaluate_markerset`` (the definition's formulas alone, once over the trial) and the
reference ``schemas.motion.forward_kinematics`` of the solved result. BLAS threads are
limited to one before numpy loads, so everything runs on one core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from schemas.markerset import evaluate_markerset, load_markerset  # noqa: E402
from schemas.motion import forward_kinematics  # noqa: E402
from synthetic.session import SessionOptions, generate_trial  # noqa: E402
from tasks.ik import solve_motion  # noqa: E402
from tasks.skeleton import calibrate_skeleton  # noqa: E402


def median_seconds(fn, repeat: int) -> float:
    """Median CPU seconds of this process: on a shared, loaded machine the wall clock
    mostly measures the neighbours, and the work here is single-threaded."""
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    ms = load_markerset("dense72")
    options = SessionOptions(trial_seconds=args.seconds, static_seconds=3.0)
    static = generate_trial(ms, seed=7, index=0, options=options)
    dynamic = generate_trial(ms, seed=7, index=1, options=options)
    n_frames = dynamic.markers_measured.shape[0]

    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    result = solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate)
    points = {label: dynamic.markers_measured[:, m] for m, label in enumerate(ms.labels)}

    t_formulas = median_seconds(lambda: evaluate_markerset(ms, points), args.repeat)
    t_fk = median_seconds(
        lambda: forward_kinematics(
            result.skeleton.parents, result.root_translation, np.nan_to_num(result.local_rotations, nan=0.5),
            result.local_translations,
        ),
        args.repeat,
    )
    t_calibrate = median_seconds(lambda: calibrate_skeleton(static.markers_measured, static.labels, ms), args.repeat)
    t_solve = median_seconds(
        lambda: solve_motion(dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate), args.repeat
    )
    total = t_calibrate + t_solve
    print(f"dense72: {len(ms.labels)} markers, dynamic {n_frames} frames ({n_frames / dynamic.rate:.0f} s at "
          f"{dynamic.rate:g} Hz), static {static.markers_measured.shape[0]} frames, "
          f"{dynamic.missing.mean():.1%} of dynamic samples missing; median of {args.repeat}, one core\n")
    print("| step | ms | / formulas | / reference FK |")
    print("|---|---|---|---|")
    for name, t in (
        ("baseline: evaluate_markerset (formulas, dynamic trial)", t_formulas),
        ("baseline: schemas.motion.forward_kinematics", t_fk),
        ("calibrate_skeleton (static trial)", t_calibrate),
        ("solve_motion (dynamic trial)", t_solve),
        ("skeleton build + FK/IK", total),
    ):
        print(f"| {name} | {t * 1000:.0f} | {t / t_formulas:.1f} | {t / t_fk:.1f} |")
    print(f"\nskeleton build + FK/IK: {total:.2f} s for {n_frames / dynamic.rate:.0f} s of capture "
          f"(target < 2 s); {total / t_formulas:.1f} x the formulas alone, {total / t_fk:.1f} x the reference FK")


if __name__ == "__main__":
    main()
