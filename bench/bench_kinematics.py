"""Skeleton build + FK/IK: cost on a 72-marker, 60 s, 120 Hz trial on one core, and
accuracy against the generator's truth and on the real captures.

    .venv/bin/python bench/bench_kinematics.py [--repeat N] [--seconds S] [--seeds K]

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
from synthetic.body import JOINT_NAMES  # noqa: E402
from synthetic.session import SessionOptions, generate_trial  # noqa: E402
from tasks.ik import solve_capture, solve_motion  # noqa: E402
from tasks.ingest import read_c3d  # noqa: E402
from tasks.skeleton import calibrate_skeleton, subject_measurements  # noqa: E402

CORPUS = REPO.parent / "shared" / "data" / "c3d"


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
    parser.add_argument("--seeds", type=int, default=3)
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
    t_refined = median_seconds(
        lambda: solve_motion(
            dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, refine_sweeps=1
        ),
        args.repeat,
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
        ("solve_motion, refine_sweeps=1", t_refined),
    ):
        print(f"| {name} | {t * 1000:.0f} | {t / t_formulas:.1f} | {t / t_fk:.1f} |")
    print(f"\nskeleton build + FK/IK: {total:.2f} s for {n_frames / dynamic.rate:.0f} s of capture "
          f"(target < 2 s); {total / t_formulas:.1f} x the formulas alone, {total / t_fk:.1f} x the reference FK")
    accuracy(args.seeds)
    real_captures()


def accuracy(n_seeds: int) -> None:
    """Joint centres, bones and hip displacement against the generator's truth."""
    print("\n## Generated sessions (truth known), 12 s trials, occlusion off and on\n")
    print("Hip displacement error is the distance between the solved and the true displacement "
          "vectors; 'moving' restricts it to frames where the true displacement exceeds 1 mm. "
          "Peak: the true largest displacement and the solved one at that frame.\n")
    print("| set | seed / trial | occlusion | joint-centre error median / p95 mm | bone dev max m | "
          "hip error median / p95 / max mm | hip error while moving median / p95 mm | peak true / solved mm | "
          "marker RMS mm |")
    print("|---|---|---|---|---|---|---|---|---|")
    for markerset in ("dense72", "core30", "plugin_gait_fullbody", "cmu41"):
        ms = load_markerset(markerset)
        for seed in range(1, n_seeds + 1):
            for occlusion in (False, True):
                options = SessionOptions(occlusion=occlusion, trial_seconds=12.0, static_seconds=2.0)
                static = generate_trial(ms, seed=seed, index=0, options=options)
                dynamic = generate_trial(ms, seed=seed, index=3, options=options)
                cal = calibrate_skeleton(static.markers_measured, static.labels, ms)
                res = solve_motion(dynamic.markers_measured, dynamic.labels, cal, rate=dynamic.rate)
                truth = np.stack(
                    [dynamic.pose.joint_positions[:, JOINT_NAMES.index(n)] for n in res.skeleton.joint_names], axis=1
                )
                err = np.linalg.norm(res.world_positions - truth, axis=2)
                hip = np.linalg.norm(res.parameters["hip_displacement_vectors"] - dynamic.pose.hip_displacements, axis=2)
                true_norm = np.linalg.norm(dynamic.pose.hip_displacements, axis=2)
                moving = hip[true_norm > 0.001]
                peak = np.unravel_index(np.argmax(true_norm), true_norm.shape)
                print(f"| {markerset} | {seed} / 3 | {'on' if occlusion else 'off'} | "
                      f"{1e3 * np.nanmedian(err):.2f} / {1e3 * np.nanpercentile(err, 95):.2f} | "
                      f"{np.nanmax(res.bone_length_deviation):.1e} | "
                      f"{1e3 * np.nanmedian(hip):.2f} / {1e3 * np.nanpercentile(hip, 95):.2f} / {1e3 * np.nanmax(hip):.2f} | "
                      f"{1e3 * np.nanmedian(moving):.2f} / {1e3 * np.nanpercentile(moving, 95):.2f} | "
                      f"{1e3 * true_norm[peak]:.1f} / {1e3 * res.hip_displacement[peak]:.1f} | "
                      f"{1e3 * np.sqrt(np.nanmean(res.marker_rms**2)):.2f} |")


def real_captures() -> None:
    """Marker reconstruction RMS on the real captures (read in place)."""
    print("\n## Real captures: marker reconstruction RMS over the trial (mm)\n")
    print("| capture | set | refine_sweeps=0 | refine_sweeps=1 | refine_sweeps=2 |")
    print("|---|---|---|---|---|")
    static = read_c3d(CORPUS / "pycgm" / "Static_trial.c3d")
    movement = read_c3d(CORPUS / "pycgm" / "Movement_trial.c3d")
    cmu = read_c3d(CORPUS / "cmu" / "cmu_85_02.c3d")
    pig = calibrate_skeleton(np.asarray(static.positions), static.labels, load_markerset("plugin_gait_fullbody"),
                             measurements=subject_measurements(static.parameters))
    cmu_cal = calibrate_skeleton(np.asarray(cmu.positions), cmu.labels, load_markerset("cmu41"))
    for name, capture, cal in (
        ("pycgm Static_trial", static, pig),
        ("pycgm Movement_trial (static-calibrated)", movement, pig),
        ("cmu_85_02 (its own reference)", cmu, cmu_cal),
    ):
        cells = []
        for sweeps in (0, 1, 2):
            res = solve_capture(capture, cal) if sweeps == 0 else solve_motion(
                np.asarray(capture.positions), capture.labels, cal, rate=capture.rate,
                origin=np.asarray(capture.origin), refine_sweeps=sweeps,
            )
            cells.append(f"{1e3 * np.sqrt(np.nanmean(res.marker_rms**2)):.1f}")
        print(f"| {name} | {cal.skeleton.markerset} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
