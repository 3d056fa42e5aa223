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

from scipy.signal import butter, filtfilt  # noqa: E402

import tasks.ik as ik  # noqa: E402
from schemas.markerset import evaluate_markerset, load_markerset  # noqa: E402
from schemas.motion import forward_kinematics  # noqa: E402
from synthetic.body import JOINT_NAMES  # noqa: E402
from synthetic.session import SessionOptions, generate_trial  # noqa: E402
from tasks.ik import TRIAL_ROUNDS, calibrate_on_trial, solve_motion  # noqa: E402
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
    t_trial = median_seconds(
        lambda: solve_motion(
            dynamic.markers_measured, dynamic.labels, calibration, rate=dynamic.rate, trial_rounds=TRIAL_ROUNDS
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
        (f"solve_motion, trial_rounds={TRIAL_ROUNDS} (not dense72's default)", t_trial),
    ):
        print(f"| {name} | {t * 1000:.0f} | {t / t_formulas:.1f} | {t / t_fk:.1f} |")
    print(f"\nskeleton build + FK/IK: {total:.2f} s for {n_frames / dynamic.rate:.0f} s of capture "
          f"(target < 2 s); {total / t_formulas:.1f} x the formulas alone, {total / t_fk:.1f} x the reference FK")
    accuracy(args.seeds)
    hip_parts(args.seeds)
    hip_smoothing(args.seeds)
    real_captures()


def _generated(ms, n_seeds: int):
    """Seed, occlusion, the dynamic trial (index 3, 12 s) and its static calibration
    (2 s), for seeds 1..n_seeds with occlusion off and on."""
    for seed in range(1, n_seeds + 1):
        for occlusion in (False, True):
            options = SessionOptions(occlusion=occlusion, trial_seconds=12.0, static_seconds=2.0)
            static = generate_trial(ms, seed=seed, index=0, options=options)
            dynamic = generate_trial(ms, seed=seed, index=3, options=options)
            yield seed, occlusion, dynamic, calibrate_skeleton(static.markers_measured, static.labels, ms)


# Joints a marker set gained in ik 1.4 (CMU's two-segment trunk): the last column of
# the accuracy table leaves them out, to compare with the tables of earlier versions.
_NEW_JOINTS = {"cmu41": ("upperthoracic",)}


def accuracy(n_seeds: int) -> None:
    """Joint centres, bones and hip displacement against the generator's truth."""
    print("\n## Generated sessions (truth known), 12 s trials, occlusion off and on\n")
    print("Hip displacement error is the distance between the solved and the true displacement "
          "vectors; 'moving' restricts it to frames where the true displacement exceeds 1 mm. "
          "Peak: the true largest displacement and the solved one at that frame.\n")
    print("| set | seed / trial | occlusion | joint-centre error median / p95 mm | bone dev max m | "
          "hip error median / p95 / max mm | hip error while moving median / p95 mm | peak true / solved mm | "
          "marker RMS mm | trial refit rounds | joint-centre error without joints new in ik 1.4 median / p95 mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for markerset in ("dense72", "core30", "plugin_gait_fullbody", "cmu41"):
        for seed, occlusion, dynamic, cal in _generated(load_markerset(markerset), n_seeds):
            res = solve_motion(dynamic.markers_measured, dynamic.labels, cal, rate=dynamic.rate)
            truth = np.stack(
                [dynamic.pose.joint_positions[:, JOINT_NAMES.index(n)] for n in res.skeleton.joint_names], axis=1
            )
            err = np.linalg.norm(res.world_positions - truth, axis=2)
            shared = [j for j, n in enumerate(res.skeleton.joint_names) if n not in _NEW_JOINTS.get(markerset, ())]
            hip = np.linalg.norm(res.parameters["hip_displacement_vectors"] - dynamic.pose.hip_displacements, axis=2)
            true_norm = np.linalg.norm(dynamic.pose.hip_displacements, axis=2)
            moving = hip[true_norm > 0.001]
            peak = np.unravel_index(np.argmax(true_norm), true_norm.shape)
            print(f"| {markerset} | {seed} / 3 | {'on' if occlusion else 'off'} | "
                  f"{1e3 * np.nanmedian(err):.2f} / {1e3 * np.nanpercentile(err, 95):.2f} | "
                  f"{np.nanmax(res.bone_length_deviation):.1e} | "
                  f"{1e3 * np.nanmedian(hip):.2f} / {1e3 * np.nanpercentile(hip, 95):.2f} / "
                  f"{1e3 * np.nanmax(hip):.2f} | "
                  f"{1e3 * np.nanmedian(moving):.2f} / {1e3 * np.nanpercentile(moving, 95):.2f} | "
                  f"{1e3 * true_norm[peak]:.1f} / {1e3 * res.hip_displacement[peak]:.1f} | "
                  f"{1e3 * np.sqrt(np.nanmean(res.marker_rms**2)):.2f} | "
                  f"{res.parameters['trial_calibration']['rounds']} | "
                  f"{1e3 * np.nanmedian(err[:, shared]):.2f} / {1e3 * np.nanpercentile(err[:, shared], 95):.2f} |")


# What each part of the femoral head's estimate does (dense72, hip displacement p95):
# the free thigh cluster with the static trial's head on the samples as given is
# ik 1.2.0; each column adds one part, the last is the solver as shipped.
_PARTS = {
    "ik 1.2.0": {"lowpass_hz": None, "HINGE_MAX_OFF_AXIS_DEG": -1.0, "QUIET_ELEVATION_DEG": 0.0},
    "+ hinged knee": {"lowpass_hz": None, "QUIET_ELEVATION_DEG": 0.0},
    "+ head on quiet frames": {"lowpass_hz": None, "HINGE_MAX_OFF_AXIS_DEG": -1.0},
    "+ 12 Hz marker low-pass": {"HINGE_MAX_OFF_AXIS_DEG": -1.0, "QUIET_ELEVATION_DEG": 0.0},
    "hinge + head": {"lowpass_hz": None},
    "all three (shipped)": {},
}


def _solve_with(dynamic, cal, parts: dict):
    constants = {k: v for k, v in parts.items() if k.isupper()}
    saved = {k: getattr(ik, k) for k in constants}
    try:
        for k, v in constants.items():
            setattr(ik, k, v)
        return solve_motion(dynamic.markers_measured, dynamic.labels, cal, rate=dynamic.rate,
                            lowpass_hz=parts.get("lowpass_hz", ik.MARKER_LOWPASS_HZ))
    finally:
        for k, v in saved.items():
            setattr(ik, k, v)


def hip_parts(n_seeds: int) -> None:
    """The hip displacement error with each part of the head's estimate on its own."""
    print("\n## Hip displacement (dense72): what each part does\n")
    print("Vector error median / p95 mm against the truth; occlusion off, then on.\n")
    print("| seed / trial | occlusion | " + " | ".join(_PARTS) + " |")
    print("|---|---|" + "---|" * len(_PARTS))
    for seed, occlusion, dynamic, cal in _generated(load_markerset("dense72"), n_seeds):
        cells = []
        for parts in _PARTS.values():
            res = _solve_with(dynamic, cal, parts)
            err = np.linalg.norm(res.parameters["hip_displacement_vectors"] - dynamic.pose.hip_displacements, axis=2)
            cells.append(f"{1e3 * np.median(err):.2f} / {1e3 * np.percentile(err, 95):.2f}")
        print(f"| {seed} / 3 | {'on' if occlusion else 'off'} | " + " | ".join(cells) + " |")


def hip_smoothing(n_seeds: int) -> None:
    """Would a low-pass of the solved hip displacement help? dense72, occlusion off."""
    print("\n## Hip displacement after a zero-phase low-pass (dense72, occlusion off, experiment only)\n")
    print("Not applied by the solver. Vector error median / p95 mm, and the peak true / solved mm.\n")
    cutoffs = (None, 5.0, 1.0, 0.3)
    print("| seed / trial | " + " | ".join("unfiltered" if c is None else f"{c:g} Hz" for c in cutoffs) + " |")
    print("|---|" + "---|" * len(cutoffs))
    ms = load_markerset("dense72")
    for seed in range(1, n_seeds + 1):
        options = SessionOptions(occlusion=False, trial_seconds=12.0, static_seconds=2.0)
        static = generate_trial(ms, seed=seed, index=0, options=options)
        dynamic = generate_trial(ms, seed=seed, index=3, options=options)
        cal = calibrate_skeleton(static.markers_measured, static.labels, ms)
        res = solve_motion(dynamic.markers_measured, dynamic.labels, cal, rate=dynamic.rate)
        solved, truth = res.parameters["hip_displacement_vectors"], dynamic.pose.hip_displacements
        peak = np.unravel_index(np.argmax(np.linalg.norm(truth, axis=2)), truth.shape[:2])
        cells = []
        for cutoff in cutoffs:
            v = solved if cutoff is None else filtfilt(*butter(2, cutoff / (0.5 * dynamic.rate)), solved, axis=0)
            err = np.linalg.norm(v - truth, axis=2)
            cells.append(f"{1e3 * np.median(err):.2f} / {1e3 * np.percentile(err, 95):.2f}, "
                         f"{1e3 * np.linalg.norm(truth[peak]):.1f} / {1e3 * np.linalg.norm(v[peak]):.1f}")
        print(f"| {seed} / 3 | " + " | ".join(cells) + " |")


def _rms(result) -> float:
    return float(np.sqrt(np.nanmean(result.marker_rms**2)))


def _solve_part(capture, calibration, frames: slice = slice(None), **options):
    return solve_motion(np.asarray(capture.positions)[frames], capture.labels, calibration, rate=capture.rate,
                        origin=np.asarray(capture.origin)[frames], **options)


def real_captures() -> None:
    """Marker reconstruction RMS on the real captures (read in place), the refit measured
    in-sample and on the half of the trial it did not see."""
    print("\n## Real captures: marker reconstruction RMS over the trial (mm)\n")
    print("Static calibration as given (`trial_rounds=0`), with the refinement sweeps; the default "
          "(refitted on the trial, the set's `trial_calibration`); refitted on one half of the trial "
          "and measured on the other (first half -> second, second -> first).\n")
    print("| capture | set | static only | static, refine_sweeps=2 | refitted (default) | refitted, refine_sweeps=2 | "
          "held out: 1st -> 2nd / 2nd -> 1st | rounds | bone length change max mm |")
    print("|---|---|---|---|---|---|---|---|---|")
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
        positions, origin = np.asarray(capture.positions), np.asarray(capture.origin)
        default = _solve_part(capture, cal)
        cells = [_rms(_solve_part(capture, cal, trial_rounds=0)),
                 _rms(_solve_part(capture, cal, trial_rounds=0, refine_sweeps=2)),
                 _rms(default), _rms(_solve_part(capture, cal, refine_sweeps=2))]
        half = positions.shape[0] // 2
        held = []
        for fit, test in ((slice(0, half), slice(half, None)), (slice(half, None), slice(0, half))):
            fitted = calibrate_on_trial(positions[fit], capture.labels, cal, origin=origin[fit])
            held.append(_rms(_solve_part(capture, fitted, test, trial_rounds=0)))
        trial = default.parameters["trial_calibration"]
        lengths = np.asarray(default.skeleton.segment_lengths) - np.asarray(cal.skeleton.segment_lengths)
        print(f"| {name} | {cal.skeleton.markerset} | " + " | ".join(f"{1e3 * c:.1f}" for c in cells)
              + f" | {1e3 * held[0]:.1f} / {1e3 * held[1]:.1f} | {trial['rounds']} | "
              f"{1e3 * np.abs(lengths).max():.0f} |")

if __name__ == "__main__":
    main()
