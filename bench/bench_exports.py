"""Cost of every export of one capture, on one core, against a baseline in the same run.

    .venv/bin/python bench/bench_exports.py [--repeat N] [--seconds S] [--out FILE.md]

The capture is a generated dense-72 trial (72 markers, ``--seconds`` long, 120 Hz,
occlusion gaps, hips moving in their capsule), written as a float C3D, read back by
ingest (so coordinates carry what a C3D holds) and solved by the skeleton stage.
Each writer is timed to a file in a temporary directory: the Parquet archive (markers,
joints, skeleton, quality), BVH, GLB (skinned mesh, animation and the marker nodes) and
the OpenEXR motion texture (joints and markers). The baseline is ``np.savez_compressed``
of the same arrays (a plain lossless dump); results are medians over repeats, given in
seconds and as ratios to the baseline because these machines are noisy. The process is
pinned to one CPU and every library is limited to one thread.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from archive.motion_parquet import marker_samples_from_capture, write_motion_archive  # noqa: E402
from schemas.markerset import load_markerset  # noqa: E402
from schemas.provenance import build_provenance, stage_record  # noqa: E402
from synthetic.c3dfile import write_c3d  # noqa: E402
from synthetic.session import SessionOptions, generate_trial  # noqa: E402
from tasks.export_bvh import write_bvh  # noqa: E402
from tasks.export_exr import write_exr  # noqa: E402
from tasks.export_gltf import write_gltf  # noqa: E402
from tasks.ik import solve_capture  # noqa: E402
from tasks.ingest import read_c3d  # noqa: E402
from tasks.skeleton import calibrate_skeleton  # noqa: E402

TARGET_SECONDS = 2.0


def one_core() -> str:
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity)"


def capture(seconds: float, directory: Path):
    """A generated trial written as a float C3D and read back by ingest, then solved.

    Returns the motion, the markers as archived, and the C3D file's size in bytes.
    """
    ms = load_markerset("dense72")
    options = SessionOptions(trial_seconds=seconds)
    static = generate_trial(ms, seed=3, index=0, options=options)
    trial = generate_trial(ms, seed=3, index=1, options=options)
    path = directory / "trial.c3d"
    write_c3d(
        path, trial.markers_measured, trial.missing, list(trial.labels), [""] * len(trial.labels),
        trial.rate, "bench", "dense72", False,
    )
    ingested = read_c3d(path)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    motion = solve_capture(ingested, calibration)
    return motion, marker_samples_from_capture(ingested), path.stat().st_size


def median_seconds(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=None, help="also write the table as Markdown here")
    args = parser.parse_args()
    pinning = one_core()
    with tempfile.TemporaryDirectory() as tmp:
        motion, markers, c3d_bytes = capture(args.seconds, Path(tmp))
    provenance = build_provenance(
        source_sha256="0" * 64, source_name="bench.c3d", chain=[stage_record("export", "bench")]
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)

        def baseline() -> None:
            np.savez_compressed(
                out / "baseline.npz",
                positions=markers.positions, origin=markers.origin, residuals=markers.residuals,
                world=motion.world_positions, rotations=motion.local_rotations,
                translations=motion.local_translations, euler=motion.euler_deg,
            )

        writers = {
            "parquet archive (4 tables)": lambda: write_motion_archive(
                out / "parquet", provenance=provenance, markers=markers, motion=motion
            ),
            "bvh": lambda: write_bvh(motion, out / "motion.bvh"),
            "glb (+ marker nodes)": lambda: write_gltf(
                motion, out / "motion.glb", markers=markers, provenance=provenance
            ),
            "exr (joints + markers)": lambda: write_exr(
                motion, out / "motion.exr", markers=markers, provenance=provenance, num_threads=1
            ),
        }
        base = median_seconds(baseline, args.repeat)
        timings = {name: median_seconds(fn, args.repeat) for name, fn in writers.items()}
        sizes = {
            "parquet archive (4 tables)": sum(p.stat().st_size for p in (out / "parquet").iterdir()),
            "bvh": (out / "motion.bvh").stat().st_size,
            "glb (+ marker nodes)": (out / "motion.glb").stat().st_size,
            "exr (joints + markers)": (out / "motion.exr").stat().st_size,
        }
        base_size = (out / "baseline.npz").stat().st_size
        markers_bytes = (out / "parquet" / "markers.parquet").stat().st_size
    total = sum(timings.values())
    lines = [
        f"Capture: {markers.n_points} markers, {motion.skeleton.n_joints} joints, "
        f"{motion.n_frames} frames at {motion.rate:g} Hz ({motion.n_frames / motion.rate:g} s); "
        f"{pinning}; medians of {args.repeat} runs.",
        "",
        "| export | seconds | ratio to baseline | bytes |",
        "|---|---:|---:|---:|",
        f"| baseline: np.savez_compressed of the same arrays | {base:.3f} | 1.00 | {base_size} |",
    ]
    lines += [f"| {name} | {t:.3f} | {t / base:.2f} | {sizes[name]} |" for name, t in timings.items()]
    lines += [
        f"| **all exports** | **{total:.3f}** | **{total / base:.2f}** | {sum(sizes.values())} |",
        "",
        f"Target: all exports under {TARGET_SECONDS:g} s on one core: "
        f"{'met' if total < TARGET_SECONDS else 'NOT met'} ({total:.2f} s).",
        "",
        f"Sizes: original C3D (float, mm) {c3d_bytes} B; markers.parquet {markers_bytes} B "
        f"({markers_bytes / c3d_bytes:.2f} of the C3D); all four Parquet tables "
        f"{sizes['parquet archive (4 tables)']} B ({sizes['parquet archive (4 tables)'] / c3d_bytes:.2f}).",
    ]
    header = [
        "# Export benchmark",
        "",
        f"`.venv/bin/python bench/bench_exports.py --repeat {args.repeat} --seconds {args.seconds:g}`, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average "
        f"{os.getloadavg()[0]:.1f} (shared machine: compare ratios, not seconds).",
        "",
    ]
    notes = [
        "",
        "markers.parquet is lossless against the ingested capture (float64 metres from the",
        "C3D's float32 millimetres). The joints table holds solved, derived float64 values",
        "(positions, quaternions, Euler angles) that no lossless coder shrinks much, so the",
        "four tables together exceed the C3D; the original is archived beside them anyway.",
    ]
    text = "\n".join(header + lines + notes)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
