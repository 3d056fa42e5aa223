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
tables in other layouts (float64 as schema 1.0.0 wrote them, plain float32, the derived
values as Parquet DECIMALs stored as delta-coded integers, rows frame-major, no ``time``
column, footers without the Arrow schema or with compact JSON, other zstd levels) so
that each choice of ``archive.motion_parquet`` is a measurement. ``--corpus`` adds every readable file of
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
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from archive import motion_parquet  # noqa: E402
from archive.motion_parquet import FILE_NAMES, marker_samples_from_capture, write_motion_archive  # noqa: E402
from schemas.markerset import load_markerset  # noqa: E402
from schemas.provenance import build_provenance, stage_record  # noqa: E402
from schemas.tables import QUALITY, SCHEMA_VERSION  # noqa: E402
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


JSON_KEYS = ("provenance", "names", "motion_parameters", "per_frame_parameters", "resolution")


def relaid(
    table: pa.Table, values: dict[str, np.ndarray | pa.Array] | None, frame_major: bool, with_time: bool,
    compact_json: bool = False,
) -> pa.Table:
    """``table`` with some value columns replaced by ``values`` (numpy or Arrow arrays),
    rows re-sorted, ``time`` kept or not, the JSON metadata without spaces or as written."""
    columns, fields = [], []
    for field, column in zip(table.schema, table.columns, strict=True):
        if field.name == "time" and not with_time:
            continue
        if values is not None and field.name in values:
            column = values[field.name]
            column = column if isinstance(column, pa.Array) else pa.array(column)
            field = pa.field(field.name, column.type)
        columns.append(column)
        fields.append(field)
    metadata = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if compact_json:  # no space after "," and ":"; the same JSON values
        metadata = {k: json.dumps(json.loads(v), sort_keys=True, separators=(",", ":")) if k in JSON_KEYS else v
                    for k, v in metadata.items()}
    out = pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=metadata))
    names = [c for c in ("point", "joint") if c in out.column_names]
    if frame_major and names and "frame" in out.column_names:
        key = np.asarray(out.column(names[0]).combine_chunks().indices)
        out = out.take(np.lexsort((key, out.column("frame").to_numpy())))
    return out


def parquet_file(table: pa.Table, **options) -> io.BytesIO:
    """``table`` written by ``archive.motion_parquet.write_parquet`` with ``options``, in memory."""
    buffer = io.BytesIO()
    motion_parquet.write_parquet(table, buffer, **options)
    return buffer


def parquet_bytes(table: pa.Table, **options) -> int:
    """Size of ``table`` written by ``archive.motion_parquet.write_parquet`` with ``options``."""
    return parquet_file(table, **options).tell()


MOVING = ("x", "y", "z", "qx", "qy", "qz", "qw", "e1", "e2", "e3")  # the joints' columns that change every frame


def value_bytes(meta: pq.FileMetaData, columns: tuple[str, ...]) -> float:
    """Compressed bytes per value of ``columns`` in one Parquet file, from its footer
    ``meta`` (column chunks only)."""
    chunks = [meta.row_group(g).column(c) for g in range(meta.num_row_groups) for c in range(meta.num_columns)]
    stored = sum(c.total_compressed_size for c in chunks if c.path_in_schema in columns)
    return stored / max(meta.num_rows * len(columns), 1)


# Decimal places of the DECIMAL candidate against the grids written: 1 um (error 0.5 um,
# a little coarser than the 2^-20 m grid's 0.48), 1e-7 per quaternion component (5e-8
# against 2.4e-7), 1e-4 degree (5e-5 against 1.2e-4). A DECIMAL's resolution is a power
# of ten.
DECIMAL_PLACES = {"position_m": 6, "quaternion": 7, "euler_deg": 4}


def decimal_array(values: np.ndarray, places: int) -> pa.Array:
    """float64 ``values`` ``(N,)`` as an Arrow DECIMAL of ``places`` places, the unscaled
    integer ``round(value * 10**places)``, NaN as null; precision 9 (Parquet INT32) when
    every value fits, else 18 (INT64). Errs by at most half a step."""
    values = np.asarray(values, dtype=np.float64)
    missing = np.isnan(values)
    units = np.round(np.where(missing, 0.0, values) * 10.0**places).astype(np.int64)
    precision = 9 if np.abs(units).max(initial=0) < 10**9 else 18
    # Arrow's decimal128: 16 bytes little-endian two's complement, the integer then its sign.
    raw = np.stack([units, units >> 63], axis=1)
    validity = pa.py_buffer(np.packbits(~missing, bitorder="little")) if missing.any() else None
    return pa.Array.from_buffers(pa.decimal128(precision, places), len(units), [validity, pa.py_buffer(raw)],
                                 null_count=int(missing.sum()))


WRITTEN = "as written: float32 on grids, point/joint-major, byte-stream-split, zstd 3"
DECIMALS = "derived values DECIMAL(9,6) m, (9,7) quaternion, (9,4) deg as INT32, delta-coded"
CANDIDATE = "DECIMALs delta-coded, no Arrow schema, compact JSON (all three ideas together)"
NO_DELTA = "DECIMALs plain (no delta coding)"
BSS_DECIMALS = "DECIMALs byte-stream-split instead of delta-coded"
COARSER = "DECIMALs one place coarser (10 um, 1e-6 per quaternion component, 1e-3 deg)"
QUAT6 = "DECIMALs, quaternions 6 places (error 5e-7, over the 2.4e-7 promised)"
EULER3 = "DECIMALs, Euler angles 3 places (error 5e-4 deg, over the 1.2e-4 promised)"
NO_SCHEMA = "as written without the Arrow schema (ARROW:schema) in the footers"
COMPACT = "as written with the JSON metadata compact (no spaces after separators)"
NEAREST = "float32 nearest (no grids), point/joint-major, byte-stream-split"
WIDENED = "as written but in float64 columns (the same values)"


def layout_study(
    markers, motion, provenance, only: tuple[str, ...] | None = None, timing_runs: int = 1
) -> list[tuple[str, dict[str, int], float, float]]:
    """Bytes per table of the archive in the written layout and in the alternatives
    (``only``: the named ones), with the processor seconds the four writes took (best
    of ``timing_runs``; the values already laid out) and the joints' bytes per value of
    their moving columns (:data:`MOVING`)."""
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
    # The columns on the grids, by kind: the joints' and quality's metres (the contract's
    # and the per-frame arrays in metres).
    kind = {c: "position_m" for c in ("x", "y", "z", "tx", "ty", "tz")}
    kind |= {c: "quaternion" for c in ("qx", "qy", "qz", "qw")} | {c: "euler_deg" for c in ("e1", "e2", "e3")}
    metres = [c for c in tables["quality"].column_names if c in QUALITY.names[2:]
              or c.split("[")[0] in motion_parquet.METRE_PARAMETERS]
    gridded = {"joints": {c: kind[c] for c in f64["joints"]}, "quality": dict.fromkeys(metres, "position_m")}

    def decimals(places: dict[str, int]) -> dict[str, dict[str, pa.Array]]:
        """The gridded columns as DECIMALs of ``places`` per kind, from the float64 values."""
        return {t: {c: decimal_array(f64[t][c], places[k]) for c, k in cols.items()} for t, cols in gridded.items()}

    def sizes(values=None, frame_major=False, with_time=True, compact_json=False, **kw):
        laid = {name: relaid(t, (values or {}).get(name), frame_major, with_time, compact_json)
                for name, t in tables.items()}
        seconds = []
        for _ in range(timing_runs):
            # Processor time: the write is one thread, and wall time on a shared machine
            # counts the neighbours.
            start = time.process_time()
            files = {name: parquet_file(t, **kw) for name, t in laid.items()}
            seconds.append(time.process_time() - start)
        return ({name: f.tell() for name, f in files.items()}, min(seconds),
                value_bytes(pq.read_metadata(files["joints"]), MOVING))

    layouts = {
        WRITTEN: lambda: sizes(),
        "float64 (schema 1.0.0 values), frame-major, plain": lambda: sizes(
            f64, frame_major=True, byte_stream_split=False),
        "float64, point/joint-major, byte-stream-split": lambda: sizes(f64),
        NEAREST: lambda: sizes(f32),
        WIDENED: lambda: sizes(widened),
        DECIMALS: lambda: sizes(decimals(DECIMAL_PLACES)),
        CANDIDATE: lambda: sizes(decimals(DECIMAL_PLACES), compact_json=True, store_schema=False),
        NO_DELTA: lambda: sizes(decimals(DECIMAL_PLACES), decimal_encoding="PLAIN"),
        BSS_DECIMALS: lambda: sizes(decimals(DECIMAL_PLACES), decimal_encoding="BYTE_STREAM_SPLIT"),
        QUAT6: lambda: sizes(decimals(DECIMAL_PLACES | {"quaternion": 6})),
        EULER3: lambda: sizes(decimals(DECIMAL_PLACES | {"euler_deg": 3})),
        COARSER: lambda: sizes(decimals({k: p - 1 for k, p in DECIMAL_PLACES.items()})),
        NO_SCHEMA: lambda: sizes(store_schema=False),
        COMPACT: lambda: sizes(compact_json=True),
        "as written but frame-major rows": lambda: sizes(frame_major=True),
        "as written but plain floats (no byte-stream-split)": lambda: sizes(byte_stream_split=False),
        "as written without the time column": lambda: sizes(with_time=False),
        "as written at zstd level 6": lambda: sizes(compression_level=6),
        "as written at zstd level 19": lambda: sizes(compression_level=19),
    }
    return [(name, *measure()) for name, measure in layouts.items() if only is None or name in only]


def corpus_sizes(corpus: Path, work: Path) -> list[tuple[str, str | None, dict[str, int], int, dict[str, Any]]]:
    """Per readable corpus file: (path, marker set, bytes per table, C3D bytes, others),
    the tables as the pipeline's stages write them (gap-filled markers; joints, skeleton
    and quality where a marker set applies). ``others`` holds the bytes per table of the
    same tables rebuilt (markers as read back) as written (``WRITTEN``) and as the DECIMAL
    candidate (``CANDIDATE``: for markers alone, its footers), and for a solved motion also
    on coarser decimals (``COARSER``), the footer bytes per table (``"footers"``) and the
    bytes per value of markers x, y, z and of the joints' moving columns."""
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
        archived = motion_parquet.read_markers(directory / FILE_NAMES["markers"])
        provenance = {"source_sha256": capture.source_sha256}
        if (directory / "motion.json").exists():
            study = layout_study(archived, load_carrier(directory, "motion"), provenance,
                                 only=(WRITTEN, CANDIDATE, COARSER))
            others = {name: per_table for name, per_table, *_ in study}
            others["candidate_joints_value_bytes"] = {name: b for name, *_, b in study}[CANDIDATE]
            footers = {n: pq.read_metadata(directory / f) for n, f in FILE_NAMES.items()}
            others["footers"] = {n: meta.serialized_size for n, meta in footers.items()}
            others["markers_value_bytes"] = value_bytes(footers["markers"], ("x", "y", "z"))
            others["joints_value_bytes"] = value_bytes(footers["joints"], MOVING)
        else:  # markers alone: only the footers' ideas apply
            table = motion_parquet.markers_table(archived, provenance)
            others = {WRITTEN: {"markers": parquet_bytes(table)}, CANDIDATE: {"markers": parquet_bytes(
                relaid(table, None, False, True, compact_json=True), store_schema=False)}}
        out.append((entry["path"], markerset, sizes, original.stat().st_size, others))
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
    for name, per_table, seconds, _ in study:
        lines.append(f"| {name} | " + " | ".join(str(per_table[t]) for t in FILE_NAMES)
                     + f" | {sum(per_table.values())} | {sum(per_table.values()) / c3d_bytes:.3f} | "
                     f"{seconds / written_seconds:.2f} |")
    rows, over = [], []
    if args.corpus:
        with tempfile.TemporaryDirectory() as tmp:
            rows = corpus_sizes(args.corpus, Path(tmp))
        lines += [
            "",
            f"Real corpus ({args.corpus.name}/, every readable file, archived by the pipeline's stages; the last "
            "columns rebuild the same tables, markers as read back, as written and in other layouts):",
            "",
            "| file | marker set | " + " | ".join(FILE_NAMES) + " | total | C3D | ratio | DECIMAL candidate "
            "against as written | candidate's ratio to C3D | ratio, DECIMALs one place coarser |",
            "|---|---|" + "---:|" * (len(FILE_NAMES) + 6),
        ]
        for path, markerset, per_table, c3d, others in rows:
            cells = " | ".join(str(per_table.get(t, "")) for t in FILE_NAMES)
            total = sum(per_table.values())
            mark = "" if total < c3d else " **over**"
            candidate = sum(others[CANDIDATE].values())
            coarser = f"{sum(others[COARSER].values()) / c3d:.3f}" if COARSER in others else ""
            lines.append(f"| {path} | {markerset or '-'} | {cells} | {total} | {c3d} | {total / c3d:.3f}{mark} | "
                         f"{candidate / sum(others[WRITTEN].values()):.3f} | {candidate / c3d:.3f} | {coarser} |")
        over = [(path, per_table, c3d, others) for path, _, per_table, c3d, others in rows
                if "footers" in others and sum(per_table.values()) >= c3d]
        if over:
            lines += [
                "",
                "The captures over their C3D, per table (bytes as written -> as the DECIMAL candidate; footers as "
                "written; bytes per value of markers x, y, z and of the joints' ten moving columns x..e3, as written "
                "-> as DECIMALs):",
                "",
                "| file | C3D | markers | joints | skeleton | quality | footers (4 files) | B/value markers | "
                "B/value joints | C3D less markers |",
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for path, per_table, c3d, others in over:
                cells = " | ".join(f"{others[WRITTEN][t]} -> {others[CANDIDATE][t]}" for t in FILE_NAMES)
                lines.append(f"| {path} | {c3d} | {cells} | {sum(others['footers'].values())} | "
                             f"{others['markers_value_bytes']:.2f} | {others['joints_value_bytes']:.2f} -> "
                             f"{others['candidate_joints_value_bytes']:.2f} | {c3d - per_table['markers']} |")
    header = [
        "# Export benchmark",
        "",
        run_line(f".venv/bin/python bench/bench_exports.py --repeat {args.repeat} --seconds {args.seconds:g}"
                 + (f" --corpus {args.corpus}" if args.corpus else "")),
        "",
    ]
    ratio = {name: sum(per_table.values()) / c3d_bytes for name, per_table, *_ in study}
    study_bytes = {name: per_table for name, per_table, *_ in study}
    seconds = {name: t / written_seconds for name, _, t, _ in study}
    joints_value_bytes = {name: b for name, *_, b in study}

    def saved(name: str, table: str | None = None) -> str:
        """How much smaller layout ``name`` is than as written, in percent (one table or all)."""
        if table:
            return f"{100 * (1 - study_bytes[name][table] / study_bytes[WRITTEN][table]):.1f} %"
        return f"{100 * (1 - ratio[name] / ratio[WRITTEN]):.1f} %"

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
        f"{ratio[NEAREST]:.3f}; the grids",
        "  zero the mantissa bits below a micrometre, which zstd then drops.",
        f"- float32 columns against float64 ones holding the same values: "
        f"{ratio[WIDENED]:.3f} in float64 (markers grow, joints",
        "  shrink a little); float32 says the values' precision in the column type.",
        f"- byte-stream-split against plain floats: {ratio['as written but plain floats (no byte-stream-split)']:.3f}"
        " without it.",
        f"- point/joint-major rows (each column a run of smooth series) against frame-major: "
        f"{ratio['as written but frame-major rows']:.3f} frame-major.",
        f"- the time column costs {100 * (ratio[WRITTEN] / ratio['as written without the time column'] - 1):.1f} %"
        " of the archive and stays: DuckDB users query time.",
        f"- zstd level 3: level 6 saves {100 * (1 - ratio['as written at zstd level 6'] / ratio[WRITTEN]):.1f} % "
        f"for {seconds['as written at zstd level 6']:.2f} times the write time, level 19 "
        f"{100 * (1 - ratio['as written at zstd level 19'] / ratio[WRITTEN]):.0f} % for "
        f"{seconds['as written at zstd level 19']:.0f} times.",
        "",
        "Measured and not adopted: the derived values as Parquet DECIMALs (a schema 3.0.0 candidate).",
        "",
        "- DECIMAL(9,6) metres, (9,7) quaternion components, (9,4) degrees, stored as INT32 and",
        f"  delta-coded: {ratio[DECIMALS]:.3f} of the C3D, {saved(DECIMALS)} smaller than as written (joints "
        f"{saved(DECIMALS, 'joints')},",
        f"  quality {saved(DECIMALS, 'quality')}). A smooth series moves a few thousand steps a frame,",
        "  which DELTA_BINARY_PACKED codes in the bits of the spread",
        f"  of each 32-value block ({joints_value_bytes[WRITTEN]:.2f} bytes per moving joint value as written, "
        f"{joints_value_bytes[DECIMALS]:.2f} as",
        f"  DECIMALs); byte-stream-split decimals {ratio[BSS_DECIMALS]:.3f}, plain {ratio[NO_DELTA]:.3f}.",
        "  Powers of ten cannot match the binary grids: to promise no less, quaternions need 7",
        "  places (4.8 times finer than 2^-21) and angles 4 (2.4 times finer than 2^-12); with 6",
        f"  places for quaternions {ratio[QUAT6]:.3f}, 3 for angles {ratio[EULER3]:.3f}, "
        "both less precise than promised.",
        f"- no Arrow schema in the footers: {ratio[NO_SCHEMA]:.3f} "
        f"({sum(study_bytes[WRITTEN].values()) - sum(study_bytes[NO_SCHEMA].values())} B in four files); pyarrow then",
        "  reads the names as plain strings unless asked for dictionaries, a type change for readers",
        "  comparing Arrow schemas.",
        f"- compact JSON metadata: {ratio[COMPACT]:.3f} "
        f"({sum(study_bytes[WRITTEN].values()) - sum(study_bytes[COMPACT].values())} B; the motion parameters hold the",
        "  calibration's 17-digit floats, which no spacing changes).",
        f"- all three together: {ratio[CANDIDATE]:.3f}, {saved(CANDIDATE)} smaller for this capture.",
    ]
    if rows:
        solved = [o for *_, o in rows if "footers" in o]
        before = sum(sum(o[WRITTEN].values()) for o in solved)
        after = sum(sum(o[CANDIDATE].values()) for o in solved)
        alone = [o for *_, o in rows if "footers" not in o]
        alone_saved = 1 - sum(o[CANDIDATE]["markers"] for o in alone) / sum(o[WRITTEN]["markers"] for o in alone)
        notes += [
            f"  Over the corpus: the {len(solved)} solved captures {100 * (1 - after / before):.1f} % smaller "
            f"({before} -> {after} B), the {len(alone)} marker-only",
            f"  ones {100 * alone_saved:.1f} % (footers alone apply); "
            + ", ".join(f"{Path(p).name} {100 * (1 - sum(o[CANDIDATE].values()) / sum(o[WRITTEN].values())):.1f} % "
                        f"({sum(o[CANDIDATE].values()) / c3d:.3f} of its C3D)" for p, _, c3d, o in over) + ".",
        ]
    notes += [
        "- Not adopted: a new major version (every archived capture re-exported, readers' column",
        "  types changed) is worth it at 10 % of the whole archive for every capture, and these",
        "  save less, least where the lossless markers dominate. DECIMALs would also reach pandas",
        "  as Python `Decimal` objects (object columns) unless read with `dtype_backend=\"pyarrow\"`;",
        "  DuckDB reads them as exact DECIMAL(9,6) (tests/test_motion_parquet.py checks both; polars",
        "  was not measured).",
        "- Kept though derivable: quality's hip and shoulder displacements are the norms of the",
        "  displacement vectors that follow them, and the joints' positions and Euler angles follow",
        "  from the rotations; the contract (`schemas/tables.py`, DESIGN.md) promises each column.",
        "",
        "Still over the C3D: the two cmu41 captures of the corpus (their tables above). Their 41",
        "markers solve 16 joints: 160 moving derived values a frame against 123 measured ones. The",
        "markers, lossless float32 of full-entropy millimetres, take half the C3D; the joints'",
        "moving values cost more than 2 bytes each at the promised resolution in every layout",
        "measured (float32 on the grids, delta-coded DECIMALs), so the derived tables need more",
        "than the C3D leaves beside the markers. Only resolutions ten times coarser than promised",
        "come near: "
        + ", ".join(f"{Path(p).name} {sum(o[COARSER].values()) / c3d:.3f} of its C3D" for p, _, c3d, o in over)
        + ".",
        "(tests/test_motion_parquet_corpus.py marks them as strict expected failures.)",
    ]
    text = "\n".join(header + lines + notes)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
