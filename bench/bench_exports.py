"""Cost of every export of one capture, on one core, against a baseline in the same run.

    .venv/bin/python bench/bench_exports.py [--repeat N] [--seconds S] [--corpus DIR] [--out FILE.md]

The capture is a generated dense-72 trial (72 markers, ``--seconds`` long, 120 Hz,
occlusion gaps, hips moving in their capsule), written as a float C3D, read back by
ingest (so coordinates carry what a C3D holds) and solved by the skeleton stage.
Each writer is timed to a file in a temporary directory: the Parquet archive (markers,
joints, skeleton, quality), BVH, GLB (skinned mesh, animation and the marker nodes) and
the OpenEXR motion texture (joints and markers). The baseline is ``np.savez_compressed``
of the same arrays (a plain lossless dump); results are medians over repeats, given in
seconds and as ratios to the baseline because these machines are noisy. The process is
pinned to one CPU and every library is limited to one thread.

Sizes are deterministic: per Parquet table, in total and against the C3D, then the same
tables in other layouts (float64 as schema 1.0.0 wrote them, plain float32, rows
frame-major, no ``time`` column, other zstd levels) so that each choice of
``archive.motion_parquet`` is a measurement. ``--corpus`` adds every readable file of
the real C3D corpus, archived as the pipeline's stages archive it.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from archive import motion_parquet  # noqa: E402
from archive.motion_parquet import FILE_NAMES, marker_samples_from_capture, write_motion_archive  # noqa: E402
from schemas.markerset import load_markerset  # noqa: E402
from schemas.provenance import build_provenance, stage_record  # noqa: E402
from schemas.tables import QUALITY, RESOLUTION, SCHEMA_VERSION  # noqa: E402
from synthetic.c3dfile import write_c3d  # noqa: E402
from synthetic.session import SessionOptions, generate_trial  # noqa: E402
from tasks.export_bvh import write_bvh  # noqa: E402
from tasks.export_exr import write_exr  # noqa: E402
from tasks.export_gltf import write_gltf  # noqa: E402
from tasks.ik import solve_capture  # noqa: E402
from tasks.ingest import read_c3d  # noqa: E402
from tasks.skeleton import calibrate_skeleton  # noqa: E402

TARGET_SECONDS = 2.0


def run_line(command: str) -> str:
    """The results' first line: the command in backticks, when, and the load it ran under."""
    return (f"`{command}`, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average "
            f"{os.getloadavg()[0]:.1f} (shared machine: compare ratios, not seconds).")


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


def archive_tables(markers, motion, provenance) -> dict[str, pa.Table]:
    return {
        "markers": motion_parquet.markers_table(markers, provenance),
        "joints": motion_parquet.joints_table(motion, provenance),
        "skeleton": motion_parquet.skeleton_table(motion.skeleton, provenance, motion.rate, motion.first_frame),
        "quality": motion_parquet.quality_table(motion, provenance),
    }


def relaid(table: pa.Table, values: dict[str, np.ndarray] | None, frame_major: bool, with_time: bool) -> pa.Table:
    """``table`` with some float columns replaced by ``values``, rows re-sorted, ``time`` kept or not."""
    columns, fields = [], []
    for field, column in zip(table.schema, table.columns, strict=True):
        if field.name == "time" and not with_time:
            continue
        if values is not None and field.name in values:
            column = pa.array(values[field.name])
            field = pa.field(field.name, column.type)
        columns.append(column)
        fields.append(field)
    out = pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=table.schema.metadata))
    names = [c for c in ("point", "joint") if c in out.column_names]
    if frame_major and names and "frame" in out.column_names:
        key = np.asarray(out.column(names[0]).combine_chunks().indices)
        out = out.take(np.lexsort((key, out.column("frame").to_numpy())))
    return out


def parquet_bytes(table: pa.Table, **options) -> int:
    """Size of ``table`` written by ``archive.motion_parquet.write_parquet`` with ``options``."""
    buffer = io.BytesIO()
    motion_parquet.write_parquet(table, buffer, **options)
    return buffer.tell()


COARSE = 64  # the coarser grids' factor: 61 um, 3.1e-5 per quaternion component, 0.016 deg
WRITTEN = "as written: float32 on grids, point/joint-major, byte-stream-split, zstd 6"
COARSER = f"as written but the derived values on grids {COARSE} times coarser"


def layout_study(
    markers, motion, provenance, only: tuple[str, ...] | None = None, timing_runs: int = 1
) -> list[tuple[str, dict[str, int], float]]:
    """Bytes per table of the archive in the written layout and in the alternatives
    (``only``: the named ones), with the processor seconds the four writes took (best
    of ``timing_runs``; the values already laid out)."""
    tables = archive_tables(markers, motion, provenance)
    rows = motion_parquet._name_major
    # The float64 values 1.0.0 wrote, and float32 without the grids, from the carriers.
    f64: dict[str, dict[str, np.ndarray]] = {
        "markers": dict(zip("xyz", rows(markers.positions).T, strict=True)),
        "joints": {},
        "quality": dict(zip(
            list(QUALITY.names)[2:],
            (motion.marker_rms, motion.bone_length_deviation, *motion.hip_displacement.T,
             *motion.shoulder_displacement.T),
            strict=True,
        )),
    }
    for names, array in (
        (("x", "y", "z"), motion.world_positions), (("qx", "qy", "qz", "qw"), motion.local_rotations),
        (("e1", "e2", "e3"), motion.euler_deg), (("tx", "ty", "tz"), motion.local_translations),
    ):
        f64["joints"].update(zip(names, rows(array).T, strict=True))
    for name, array in motion_parquet.per_frame_parameters(motion).items():
        if np.issubdtype(array.dtype, np.floating):
            flat = array.reshape(motion.n_frames, -1).T
            f64["quality"].update(zip(motion_parquet._parameter_columns(name, array.shape[1:]), flat, strict=True))
    f32 = {t: {c: v.astype(np.float32) for c, v in cols.items()} for t, cols in f64.items()}
    # The written values in float64 columns (the 1.0.0 types): what float32 itself saves.
    widened = {
        name: {f.name: t.column(f.name).to_numpy().astype(np.float64) for f in t.schema
               if pa.types.is_float32(f.type) and f.name != "residual"}
        for name, t in tables.items()
    }
    step = {c: RESOLUTION["position_m"] for c in ("x", "y", "z", "tx", "ty", "tz")}
    step |= {c: RESOLUTION["quaternion"] for c in ("qx", "qy", "qz", "qw")}
    step |= {c: RESOLUTION["euler_deg"] for c in ("e1", "e2", "e3")}
    coarse = {
        "joints": {c: motion_parquet.on_grid(v, step[c] * COARSE) for c, v in f64["joints"].items()},
        "quality": {c: motion_parquet.on_grid(v, RESOLUTION["position_m"] * COARSE) for c, v in f64["quality"].items()},
    }

    def sizes(values=None, frame_major=False, with_time=True, **kw) -> tuple[dict[str, int], float]:
        laid = {name: relaid(t, (values or {}).get(name), frame_major, with_time) for name, t in tables.items()}
        seconds = []
        for _ in range(timing_runs):
            # Processor time: the write is one thread, and wall time on a shared machine
            # counts the neighbours.
            start = time.process_time()
            out = {name: parquet_bytes(t, **kw) for name, t in laid.items()}
            seconds.append(time.process_time() - start)
        return out, min(seconds)

    layouts = {
        WRITTEN: lambda: sizes(),
        "float64 (schema 1.0.0 values), frame-major, plain": lambda: sizes(
            f64, frame_major=True, byte_stream_split=False),
        "float64, point/joint-major, byte-stream-split": lambda: sizes(f64),
        "float32 nearest (no grids), point/joint-major, byte-stream-split": lambda: sizes(f32),
        "as written but in float64 columns (the same values)": lambda: sizes(widened),
        COARSER: lambda: sizes(coarse),
        "as written but frame-major rows": lambda: sizes(frame_major=True),
        "as written but plain floats (no byte-stream-split)": lambda: sizes(byte_stream_split=False),
        "as written without the time column": lambda: sizes(with_time=False),
        "as written at zstd level 3": lambda: sizes(compression_level=3),
        "as written at zstd level 19": lambda: sizes(compression_level=19),
    }
    return [(name, *measure()) for name, measure in layouts.items() if only is None or name in only]


def corpus_sizes(corpus: Path, work: Path) -> list[tuple[str, str | None, dict[str, int], int, dict[str, int] | None]]:
    """Per readable corpus file: (path, marker set, bytes per table, C3D bytes, bytes per
    table on the coarser grids or None), the tables as the pipeline's stages write them
    (gap-filled markers; joints, skeleton and quality where a marker set applies)."""
    from archive.carriers import load_carrier
    from flows import stages

    manifest = json.loads((corpus / "MANIFEST.json").read_text())["files"]
    out = []
    for entry in manifest:
        if not any(entry.get(r, {}).get("ok") and entry[r].get("frames") and entry[r].get("n_points")
                   for r in ("ezc3d_1_7_2", "py_c3d_0_6_0")):
            continue
        original = corpus / entry["path"]
        directory = work / entry["path"].replace("/", "__")
        directory.mkdir(parents=True)
        capture, _ = stages.run_ingest(original, directory, stages.INGEST_TIMEOUT_S)
        stages.run_gapfill(directory, None, stages.GAPFILL_PARAMETERS)
        markerset = stages.detect_markerset(capture.labels)
        stages.run_skeleton(directory, None, markerset)
        stages.run_motion(directory, markerset, stages.MOTION_PARAMETERS)
        stages.run_export(directory, {"source_sha256": capture.source_sha256})
        sizes = {n: (directory / f).stat().st_size for n, f in FILE_NAMES.items() if (directory / f).is_file()}
        coarser = None
        if (directory / "motion.json").exists():
            archived = motion_parquet.read_markers(directory / FILE_NAMES["markers"])
            # Rounded once more from the stored values: the same grid points up to ties.
            study = layout_study(archived, load_carrier(directory, "motion"), {"source_sha256": capture.source_sha256},
                                 only=(WRITTEN, COARSER))
            coarser = study[1][1]
        out.append((entry["path"], markerset, sizes, original.stat().st_size, coarser))
    return out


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
    parser.add_argument("--corpus", type=Path, default=None, help="the real C3D corpus (../shared/data/c3d)")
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
        table_bytes = {name: (out / "parquet" / f).stat().st_size for name, f in FILE_NAMES.items()}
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
        f"Sizes against the original C3D (float, mm), {c3d_bytes} B:",
        "",
        "| layout | " + " | ".join(FILE_NAMES) + " | total | ratio to C3D | write CPU time, ratio to as written |",
        "|---|" + "---:|" * (len(FILE_NAMES) + 3),
    ]
    study = layout_study(markers, motion, provenance, timing_runs=5)
    assert study[0][1] == table_bytes, "the study's written layout must be what write_motion_archive writes"
    written_seconds = study[0][2]
    for name, per_table, seconds in study:
        lines.append(f"| {name} | " + " | ".join(str(per_table[t]) for t in FILE_NAMES)
                     + f" | {sum(per_table.values())} | {sum(per_table.values()) / c3d_bytes:.3f} | "
                     f"{seconds / written_seconds:.2f} |")
    if args.corpus:
        with tempfile.TemporaryDirectory() as tmp:
            rows = corpus_sizes(args.corpus, Path(tmp))
        lines += [
            "",
            f"Real corpus ({args.corpus.name}/, every readable file, archived by the pipeline's stages):",
            "",
            "| file | marker set | " + " | ".join(FILE_NAMES) + f" | total | C3D | ratio | ratio, grids {COARSE}x coarser |",
            "|---|---|" + "---:|" * (len(FILE_NAMES) + 4),
        ]
        for path, markerset, per_table, c3d, coarser in rows:
            cells = " | ".join(str(per_table.get(t, "")) for t in FILE_NAMES)
            total = sum(per_table.values())
            mark = "" if total < c3d else " **over**"
            lines.append(f"| {path} | {markerset or '-'} | {cells} | {total} | {c3d} | {total / c3d:.3f}{mark} | "
                         + (f"{sum(coarser.values()) / c3d:.3f}" if coarser else "") + " |")
    header = [
        "# Export benchmark",
        "",
        run_line(f".venv/bin/python bench/bench_exports.py --repeat {args.repeat} --seconds {args.seconds:g}"
                 + (f" --corpus {args.corpus}" if args.corpus else "")),
        "",
    ]
    ratio = {name: sum(per_table.values()) / c3d_bytes for name, per_table, _ in study}
    seconds = {name: t / written_seconds for name, _, t in study}
    notes = [
        "",
        f"Schema {SCHEMA_VERSION} (`schemas/tables.py`). Before it, schema 1.0.0 (this benchmark on",
        "2026-12-12, commit a1f043a) wrote the four tables in 20057389 B, 2.42 times the C3D, the",
        "Parquet export at 0.34 of the baseline; the float64 frame-major row above redoes that",
        "layout in this run.",
        "",
        "What is stored, against the float64 the writer is given (asserted by the tests):",
        "",
        "- markers x, y, z: the nearest float32 to the ingested metres, within 2^-24 relative",
        "  (0.12 um below 2 m), the relative resolution of the C3D's own float32 millimetres; an",
        "  integer C3D's stored integers come back exactly through POINT:SCALE; residual, origin",
        "  bit for bit.",
        "- joints x, y, z, tx, ty, tz and the quality metres: a 2^-20 m grid (0.95 um), error at",
        "  most 0.48 um; FK of the stored rotations and translations within 5 um of the float64 FK;",
        "  BVH and glTF written from the re-read archive pose within 0.1 mm of the solved FK.",
        "- qx, qy, qz, qw: a 2^-21 grid, at most 2.4e-7 per component; e1, e2, e3: a 2^-12 degree",
        "  grid, at most 1.2e-4 degrees. The skeleton table stays float64, bit for bit.",
        "",
        "The choices, from the layout table (total against the C3D):",
        "",
        f"- float32 on the grids against the nearest float32: {ratio[WRITTEN]:.3f} against "
        f"{ratio['float32 nearest (no grids), point/joint-major, byte-stream-split']:.3f}; the grids",
        "  zero the mantissa bits below a micrometre, which zstd then drops.",
        f"- float32 columns against float64 ones holding the same values: "
        f"{ratio['as written but in float64 columns (the same values)']:.3f} in float64 (markers grow, joints",
        "  shrink a little); float32 says the values' precision in the column type.",
        f"- byte-stream-split against plain floats: {ratio['as written but plain floats (no byte-stream-split)']:.3f}"
        " without it.",
        f"- point/joint-major rows (each column a run of smooth series) against frame-major: "
        f"{ratio['as written but frame-major rows']:.3f} frame-major.",
        f"- the time column costs {100 * (ratio[WRITTEN] / ratio['as written without the time column'] - 1):.1f} %"
        " of the archive and stays: DuckDB users query time.",
        f"- zstd level 6: level 19 saves {100 * (1 - ratio['as written at zstd level 19'] / ratio[WRITTEN]):.0f} % "
        f"for {seconds['as written at zstd level 19']:.0f} times the write time, level 3 costs "
        f"{100 * (ratio['as written at zstd level 3'] / ratio[WRITTEN] - 1):.0f} %.",
        "",
        "Still over the C3D: the two cmu41 captures of the corpus. Their 41 markers solve 15",
        "joints, 195 derived values a frame against 123 measured ones, and the markers alone take",
        "half the C3D; grids 64 times coarser do not bring both under, so no layout of float",
        "columns measured here fits them at micrometre resolution.",
        "(tests/test_motion_parquet_corpus.py marks them as strict expected failures.)",
    ]
    text = "\n".join(header + lines + notes)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
