"""Gap-filling benchmark: our methods beside the strongest existing fillers, same gaps.

Real captures with complete marker trajectories are holed with spans of 0.1, 0.25, 0.5,
1 and 2 s (up to half the trial's duration), in one marker at a time and in three
markers at once, and with gap patterns copied from two captures with real occlusions;
every method refills the same holes and the 3-D error against the deleted samples is
reported in millimetres (mean and 95th percentile), with the share of deleted samples
each method filled. Model outputs (angles, forces, virtual and segment-axis points,
centre of mass) are not markers and are left out. A speed case (72 markers, 60 s,
120 Hz, 5 % missing) times the combined filler against linear interpolation in the
same process, on one core.

Run: ``.venv/bin/python bench/bench_gapfill.py --workers 2`` (two to four minutes on two
cores). ``--speed-only`` runs just the speed case (the same capture and gaps, best of
``--repeats``) and prints seconds and the ratio to linear interpolation; ``--methods
auto`` runs only the named fillers, for a quick look at their errors (written under
``out/bench_gapfill_partial``); ``--held-out`` compares ``auto`` with the peers on the
corpus captures the benchmark does not use (``bench/results_gapfill_heldout.md``), a
check that the method was not tuned to the benchmark's files. Needs the benchmark
extra (``gapfill``, ``kineticstoolkit``, ``matplotlib``).
"""

from __future__ import annotations

import os

# One BLAS thread per process: the speed case is a one-core measurement and the
# scenarios run in a two-process pool.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from multiprocessing import Pool  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.interpolate import CubicSpline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.gapfill import distance_spread, fill_gaps  # noqa: E402
from tasks.ingest import read_c3d  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "c3d"
GAP_SECONDS = (0.1, 0.25, 0.5, 1.0, 2.0)
PATTERN_SOURCES = ("c3d-org/codamotion_gaitwands.c3d", "ezc3d/vicon_upper_limb.c3d")
# The real captures holed by the benchmark: (file, name, static trial or None).
BENCHMARK_CAPTURES = (
    ("cmu/cmu_85_02.c3d", "cmu_85_02", None),
    ("hdm05/HDM_dg_06-03_03_120.c3d", "hdm05", None),
    ("pycgm/Movement_trial.c3d", "pycgm", "pycgm/Static_trial.c3d"),
)
# A held-out capture needs this many complete markers for rigid neighbours to exist.
HELD_OUT_MIN_MARKERS = 6
# Plug-in Gait segment axes (origin, anterior, lateral, proximal) and similar outputs.
_MODEL_SEGMENTS = (
    "PEL|[LR]FE|[LR]TI|[LR]FO|[LR]TO|HED|[LR]CL|TRX|[LR]HU|[LR]RA|[LR]HN"
)
# Model outputs of other labs' models: segment axes and origins, joint centres.
_MODEL_POINTS = r"(AXIS[XYZ]|ORIGIN)\w*|\w*JC\d*|\w*MidCen"
_MODEL_OUTPUT = re.compile(rf"^(\*\d+|CentreOfMass.*|({_MODEL_SEGMENTS})[OALP]|{_MODEL_POINTS})$")

OURS = ("linear", "spline", "rigid3", "rigid_ls", "pca", "auto")
PEERS = (
    "peer_gapfill_rbt",
    "peer_gloersen_pca",
    "peer_paper_one_edge",
    "peer_ktk_cluster",
    "peer_ktk_cubic",
    "peer_linear",
    "peer_cubic_spline",
)


@dataclass(frozen=True)
class Trial:
    """Complete marker trajectories of one capture: ``(n_frames, n_markers, 3)`` m."""

    name: str
    positions: np.ndarray
    rate: float
    labels: tuple[str, ...]
    reference: np.ndarray | None = None


@dataclass(frozen=True)
class Scenario:
    """One holed copy of a trial: ``holes`` is ``(n_frames, n_markers)`` bool."""

    trial: str
    kind: str
    seconds: float | None
    holes: np.ndarray


def is_marker(label: str, kind: str) -> bool:
    """A physical marker, not a model output (by POINT kind and by name)."""
    return kind == "marker" and not _MODEL_OUTPUT.match(label)


def load_trial(relative: str, name: str, reference: str | None = None) -> Trial:
    """The complete markers of a capture (and of its static trial, if given)."""
    capture = read_c3d(DATA / relative)
    keep = [
        i
        for i, (label, kind) in enumerate(zip(capture.labels, capture.point_kinds, strict=True))
        if is_marker(label, kind) and not np.isnan(capture.positions[:, i]).any()
    ]
    labels = tuple(capture.labels[i] for i in keep)
    static = None
    if reference is not None:
        ref = read_c3d(DATA / reference)
        index = {label: i for i, label in enumerate(ref.labels)}
        if all(label in index for label in labels):
            static = ref.positions[:, [index[label] for label in labels]]
    return Trial(name, capture.positions[:, keep].copy(), capture.rate, labels, static)


def generated_trials() -> list[Trial]:
    """The first dynamic trial of a generated session, true marker paths as the complete
    data and the static trial's true paths as reference; empty without the generator."""
    try:
        from synthetic.session import write_session
    except ImportError:
        return []
    folder = write_session(ROOT / "out" / "bench_gapfill" / "generated", seed=20261212, n_trials=1)
    truth = sorted((folder / "truth").glob("*_trial01.parquet"))
    static = sorted((folder / "truth").glob("*_static.parquet"))
    if not truth:
        return []
    positions, labels = truth_markers(truth[0])
    reference = truth_markers(static[0], labels)[0] if static else None
    # The first 8 s: enough for 2 s gaps, and it keeps the benchmark within minutes.
    return [Trial("generated_dense72", positions[:960], 120.0, labels, reference)]


def truth_markers(path: Path, labels: tuple[str, ...] | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """True marker positions ``(n_frames, n_markers, 3)`` m from a generator truth file."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=["frame", "kind", "name", "x", "y", "z"]).to_pydict()
    kinds = np.array([str(k) for k in table["kind"]])
    keep = kinds == "marker"
    names = np.array([str(n) for n in table["name"]])[keep]
    frames = np.array(table["frame"])[keep]
    xyz = np.stack([np.array(table[c])[keep] for c in "xyz"], axis=1)
    order = labels if labels is not None else tuple(dict.fromkeys(names.tolist()))
    column = {label: i for i, label in enumerate(order)}
    positions = np.full((frames.max() + 1, len(order), 3), np.nan)
    positions[frames, [column[n] for n in names]] = xyz
    return positions, order


def real_gap_patterns() -> list[tuple[np.ndarray, float]]:
    """Missing masks ``(n_frames,)`` of markers with interior gaps, with their rate."""
    patterns = []
    for relative in PATTERN_SOURCES:
        capture = read_c3d(DATA / relative)
        missing = np.isnan(capture.positions).any(axis=2)
        for i, kind in enumerate(capture.point_kinds):
            column = missing[:, i]
            if kind == "marker" and 0 < column.mean() < 0.6 and _has_interior_gap(column):
                patterns.append((column, capture.rate))
    return patterns


def _has_interior_gap(column: np.ndarray) -> bool:
    measured = np.flatnonzero(~column)
    return measured.size > 1 and bool(column[measured[0] : measured[-1]].any())


def single_gap_scenarios(trial: Trial, rng: np.random.Generator, n: int) -> list[Scenario]:
    """``n`` one-marker gaps per length, at random markers and places, interior only."""
    scenarios = []
    n_frames, n_markers, _ = trial.positions.shape
    for seconds in usable_lengths(trial):
        length = round(seconds * trial.rate)
        for _ in range(n):
            holes = np.zeros((n_frames, n_markers), dtype=bool)
            start = int(rng.integers(1, n_frames - length))
            holes[start : start + length, int(rng.integers(n_markers))] = True
            scenarios.append(Scenario(trial.name, "single", seconds, holes))
    return scenarios


def multi_gap_scenarios(trial: Trial, rng: np.random.Generator, n: int) -> list[Scenario]:
    """``n`` cases per length of three markers missing at once (overlapping spans)."""
    scenarios = []
    n_frames, n_markers, _ = trial.positions.shape
    for seconds in usable_lengths(trial):
        length = round(seconds * trial.rate)
        for _ in range(n):
            holes = np.zeros((n_frames, n_markers), dtype=bool)
            centre = int(rng.integers(1, n_frames - length))
            for marker in rng.choice(n_markers, size=3, replace=False):
                shift = int(rng.integers(-length // 2, length // 2 + 1))
                start = int(np.clip(centre + shift, 1, n_frames - length - 1))
                holes[start : start + length, marker] = True
            scenarios.append(Scenario(trial.name, "multi", seconds, holes))
    return scenarios


def pattern_scenarios(
    trial: Trial, patterns: list[tuple[np.ndarray, float]], rng: np.random.Generator, n: int
) -> list[Scenario]:
    """``n`` cases of three markers holed with real occlusion masks, resampled in time."""
    scenarios = []
    n_frames, n_markers, _ = trial.positions.shape
    for _ in range(n):
        holes = np.zeros((n_frames, n_markers), dtype=bool)
        for marker in rng.choice(n_markers, size=3, replace=False):
            column, rate = patterns[int(rng.integers(len(patterns)))]
            holes[:, marker] = _resampled_window(column, rate, trial.rate, n_frames, rng)
        holes[0] = holes[-1] = False  # interior gaps only: ends are a separate question
        scenarios.append(Scenario(trial.name, "real-pattern", None, holes))
    return scenarios


def _resampled_window(
    column: np.ndarray, rate: float, target_rate: float, n_frames: int, rng: np.random.Generator
) -> np.ndarray:
    source_index = np.arange(n_frames) * rate / target_rate
    span = int(np.ceil(source_index[-1])) + 1
    offset = int(rng.integers(0, max(column.size - span, 0) + 1))
    picked = np.clip(offset + np.round(source_index).astype(int), 0, column.size - 1)
    return column[picked]


def usable_lengths(trial: Trial) -> list[float]:
    """Gap lengths up to half the trial's duration."""
    duration = trial.positions.shape[0] / trial.rate
    return [s for s in GAP_SECONDS if s <= duration / 2]


# Peers -------------------------------------------------------------------------------


def gap_runs(column: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a boolean ``(n_frames,)`` column."""
    padded = np.r_[0, column.astype(np.int8), 0]
    steps = np.diff(padded)
    return list(zip(np.flatnonzero(steps == 1), np.flatnonzero(steps == -1), strict=True))


def rigid_donors(
    holed: np.ndarray, marker: int, start: int, stop: int, spread: np.ndarray, count: int = 3
) -> list[int]:
    """The ``count`` most rigid donors visible throughout ``[start-1, stop]``, by the
    ``(n_points, n_points)`` ``distance_spread`` (metres)."""
    frames = slice(max(start - 1, 0), min(stop + 1, holed.shape[0]))
    visible = ~np.isnan(holed[frames]).any(axis=(0, 2))
    visible[marker] = False
    spread = np.where(visible, spread[marker], np.inf)
    order = [int(i) for i in np.argsort(spread, kind="stable") if np.isfinite(spread[i])]
    return order[:count]


def peer_gapfill_rbt(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """PyPI gapfill 0.0.7 rigid-body fill from the three most rigid donors per gap."""
    np.int = int  # type: ignore[attr-defined]  # noqa: NPY001 (gapfill 0.0.7 uses the removed alias)
    from gapfill import gapfill as gf

    spread = distance_spread(holed)
    filled = holed.copy()
    for marker in range(holed.shape[1]):
        for start, stop in gap_runs(np.isnan(holed[:, marker]).any(axis=1)):
            donors = rigid_donors(holed, marker, start, stop, spread)
            if len(donors) < 3:
                continue
            target = holed[:, marker].copy()
            cluster = np.stack([holed[:, d] for d in donors])
            ok, _ = gf.fill_marker_gap_rbt(target, cluster)
            if ok:
                filled[start:stop, marker] = target[start:stop]
    return filled


def peer_ktk_cluster(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """Kinetics Toolkit cluster tracking: target plus its three most rigid donors.

    The cluster is defined from every frame where all four are seen (the library's
    averaging), then tracked over the gap and its edge frames only, for speed.
    """
    import kineticstoolkit.lab as ktk

    spread = distance_spread(holed)
    filled = holed.copy()
    for marker in range(holed.shape[1]):
        for start, stop in gap_runs(np.isnan(holed[:, marker]).any(axis=1)):
            donors = rigid_donors(holed, marker, start, stop, spread)
            if len(donors) < 3:
                continue
            members = [*donors, marker]
            names = [f"m{i}" for i in members]
            cluster = ktk.kinematics.create_cluster(_ktk_series(holed, rate, members, names), names=names)
            window = slice(max(start - 1, 0), min(stop + 1, holed.shape[0]))
            tracked = ktk.kinematics.track_cluster(
                _ktk_series(holed[window], rate, members, names), cluster
            )
            filled[start:stop, marker] = tracked.data[names[-1]][start - window.start : stop - window.start, :3]
    return filled


def _ktk_series(positions: np.ndarray, rate: float, members: list[int], names: list[str]):
    import kineticstoolkit.lab as ktk

    series = ktk.TimeSeries(time=np.arange(positions.shape[0]) / rate)
    for name, index in zip(names, members, strict=True):
        series.data[name] = np.c_[positions[:, index], np.ones(positions.shape[0])]
    return series


def peer_ktk_cubic(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """Kinetics Toolkit interpolation (``fill_missing_samples``, cubic)."""
    import kineticstoolkit.lab as ktk

    series = ktk.TimeSeries(time=np.arange(holed.shape[0]) / rate)
    for i in range(holed.shape[1]):
        series.data[f"m{i}"] = np.c_[holed[:, i], np.ones(holed.shape[0])]
    done = series.fill_missing_samples(0, method="cubic")
    return np.stack([done.data[f"m{i}"][:, :3] for i in range(holed.shape[1])], axis=1)


def _per_marker_interp(holed: np.ndarray,
                       fit: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    filled = holed.copy()
    frames = np.arange(holed.shape[0])
    for marker in range(holed.shape[1]):
        missing = np.isnan(holed[:, marker]).any(axis=1)
        if missing.any() and (~missing).sum() > 3:
            filled[missing, marker] = fit(frames[~missing], holed[~missing, marker], frames[missing])
    return filled


def peer_linear(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """Linear interpolation over all measured samples (numpy)."""
    return _per_marker_interp(
        holed, lambda t, y, q: np.stack([np.interp(q, t, y[:, k]) for k in range(3)], axis=1)
    )


def peer_cubic_spline(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """Interpolating cubic spline through all measured samples (scipy)."""
    return _per_marker_interp(holed, lambda t, y, q: CubicSpline(t, y, axis=0)(q))


def peer_gloersen_pca(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """Gløersen and Federolf (2016) PCA over the whole trial, no joining at the edges."""
    return fill_gaps(
        holed, rate=rate, method="pca", pca_join_edges=False, pca_window_s=None, pca_solve_missing=False
    )[0]


def peer_paper_one_edge(holed: np.ndarray, rate: float, reference) -> np.ndarray:
    """The paper's three-marker dummy marker, local coordinates from one edge only."""
    return fill_gaps(holed, rate=rate, reference=reference, method="rigid3", rigid_carry="one_edge")[0]


def ours(method: str) -> Callable[[np.ndarray, float, np.ndarray | None], np.ndarray]:
    """Our method with its interpolation limits lifted, so every gap is attempted."""
    unlimited = {"linear_max_gap_s": None, "spline_max_gap_s": None}

    def run(holed: np.ndarray, rate: float, reference) -> np.ndarray:
        return fill_gaps(holed, rate=rate, reference=reference, method=method, **unlimited)[0]

    return run


FILLERS: dict[str, Callable] = {
    **{m: ours(m) for m in OURS},
    "peer_gapfill_rbt": peer_gapfill_rbt,
    "peer_gloersen_pca": peer_gloersen_pca,
    "peer_paper_one_edge": peer_paper_one_edge,
    "peer_ktk_cluster": peer_ktk_cluster,
    "peer_ktk_cubic": peer_ktk_cubic,
    "peer_linear": peer_linear,
    "peer_cubic_spline": peer_cubic_spline,
}


# Running -----------------------------------------------------------------------------

_TRIALS: dict[str, Trial] = {}
_METHODS: list[str] = []


def _init_worker(trials: dict[str, Trial], methods: tuple[str, ...]) -> None:
    _TRIALS.update(trials)
    _METHODS[:] = methods
    import warnings

    warnings.filterwarnings("ignore")


def run_scenario(scenario: Scenario) -> dict:
    """Errors (mm) of every filler on one scenario's holes."""
    trial = _TRIALS[scenario.trial]
    holed = trial.positions.copy()
    holed[scenario.holes] = np.nan
    truth = trial.positions[scenario.holes]
    result = {"trial": scenario.trial, "kind": scenario.kind, "seconds": scenario.seconds, "errors": {}, "filled": {}}
    for name in _METHODS or FILLERS:
        filler = FILLERS[name]
        try:
            estimate = filler(holed, trial.rate, trial.reference)[scenario.holes]
        except Exception as error:  # a peer that fails on a case is reported, not fatal
            result.setdefault("failures", {})[name] = repr(error)[:200]
            estimate = np.full_like(truth, np.nan)
        error_mm = np.linalg.norm(estimate - truth, axis=1) * 1000.0
        result["errors"][name] = error_mm[np.isfinite(error_mm)].tolist()
        result["filled"][name] = [int(np.isfinite(error_mm).sum()), int(error_mm.size)]
    return result


def summarise(results: list[dict]) -> dict:
    """Mean and p95 error (mm) and fill coverage per trial, kind, length and method."""
    table: dict = {}
    for r in results:
        key = (r["trial"], r["kind"], r["seconds"])
        cell = table.setdefault(key, {})
        for name, errors in r["errors"].items():
            entry = cell.setdefault(name, {"errors": [], "filled": 0, "total": 0})
            entry["errors"].extend(errors)
            entry["filled"] += r["filled"][name][0]
            entry["total"] += r["filled"][name][1]
    summary = {}
    for key, cell in table.items():
        summary[key] = {
            name: {
                "mean_mm": float(np.mean(e["errors"])) if e["errors"] else float("nan"),
                "p95_mm": float(np.percentile(e["errors"], 95)) if e["errors"] else float("nan"),
                "coverage": e["filled"] / max(e["total"], 1),
            }
            for name, e in cell.items()
        }
    return summary


def speed_case(
    trial: Trial, patterns: list[tuple[np.ndarray, float]], rng: np.random.Generator, repeats: int = 3
) -> dict:
    """72 markers, 60 s, 120 Hz, 5 % missing: combined filler timed against linear.

    Best of ``repeats`` runs each, interleaved, in the same process; on a shared machine
    the ratio to linear interpolation is the steadier figure.
    """
    positions, holes = speed_capture(trial, patterns, rng)
    holed = positions.copy()
    holed[holes] = np.nan
    timings = {"linear": np.inf, "auto": np.inf}
    filled = {}
    for _ in range(max(repeats, 1)):
        for method in timings:
            began = time.perf_counter()
            filled[method] = fill_gaps(holed, rate=120.0, method=method)[0]
            timings[method] = min(timings[method], time.perf_counter() - began)
    # The speed must not come from leaving gaps out or filling them badly.
    error_mm = np.linalg.norm(filled["auto"][holes] - positions[holes], axis=1) * 1000.0
    n_gaps = sum(len(gap_runs(holes[:, m])) for m in range(holes.shape[1]))
    return {
        "source": trial.name,
        "shape": list(positions.shape),
        "missing_fraction": float(holes.mean()),
        "gaps": n_gaps,
        "seconds": timings,
        "ratio_auto_to_linear": timings["auto"] / timings["linear"],
        "repeats": max(repeats, 1),
        "auto_coverage": float(np.isfinite(error_mm).mean()),
        "auto_mean_error_mm": float(np.nanmean(error_mm)),
    }


def speed_capture(
    trial: Trial, patterns: list[tuple[np.ndarray, float]], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The speed case's complete positions ``(7200, 72, 3)`` m and its holes
    ``(7200, 72)`` bool: 5 % of samples, in gaps as long as real occlusions."""
    positions = _speed_positions(trial, rng)
    holes = np.zeros(positions.shape[:2], dtype=bool)
    lengths = [b - a for column, rate in patterns for a, b in gap_runs(column) if a > 0 and b < column.size]
    lengths_s = np.array(lengths, dtype=float) / np.array(
        [rate for column, rate in patterns for a, b in gap_runs(column) if a > 0 and b < column.size]
    )
    while holes.mean() < 0.05:
        length = max(1, round(float(rng.choice(lengths_s)) * 120.0))
        start = int(rng.integers(1, positions.shape[0] - length - 1))
        holes[start : start + length, int(rng.integers(positions.shape[1]))] = True
    return positions, holes


def _speed_positions(trial: Trial, rng: np.random.Generator) -> np.ndarray:
    """A 60 s, 72-marker capture from a real one: the motion played forwards and back,
    plus markers placed rigidly on the triangles of existing ones."""
    n_frames = 60 * 120
    forth_back = np.concatenate([trial.positions, trial.positions[::-1]])
    repeats = int(np.ceil(n_frames / forth_back.shape[0]))
    motion = np.concatenate([forth_back] * repeats)[:n_frames]
    extra = []
    spread = distance_spread(trial.positions)
    while motion.shape[1] + len(extra) < 72:
        anchor = int(rng.integers(trial.positions.shape[1]))
        a, b = (int(i) for i in np.argsort(spread[anchor])[:2])
        u, v = rng.uniform(0.1, 0.4, size=2)
        extra.append(motion[:, anchor] + u * (motion[:, a] - motion[:, anchor])
                     + v * (motion[:, b] - motion[:, anchor]))
    if not extra:
        return motion[:, :72]
    return np.concatenate([motion, np.stack(extra, axis=1)], axis=1)


def write_outputs(summary: dict, speed: dict, out_dir: Path, results_md: Path, elapsed: float, command: str) -> None:
    """results.json, the plot, and the markdown table."""
    out_dir.mkdir(parents=True, exist_ok=True)
    records = [
        {"trial": t, "kind": k, "seconds": s, "method": m, **v}
        for (t, k, s), cell in summary.items()
        for m, v in cell.items()
    ]
    (out_dir / "results.json").write_text(
        json.dumps({"cells": records, "speed": speed, "elapsed_s": elapsed, "command": command}, indent=1)
    )
    plot_path = out_dir / "gapfill_errors.png"
    if all(len(cell) == len(FILLERS) for cell in summary.values()):
        _plot(summary, plot_path)
    results_md.write_text(_markdown(summary, speed, plot_path, elapsed, command))


def best_peer(cell: dict) -> tuple[str, float] | None:
    """The peer with the lowest mean error among those that filled at least as much as
    the combined filler did (a peer that skips the hard gaps is not ahead); None when no
    peer filled that much."""
    if "auto" not in cell:
        return None
    least = min(cell["auto"]["coverage"], 0.95)
    usable = {
        n: v["mean_mm"] for n, v in cell.items()
        if n.startswith("peer_") and v["coverage"] >= least and np.isfinite(v["mean_mm"])
    }
    if not usable:
        return None
    name = min(usable, key=usable.__getitem__)
    return name, usable[name]


def _markdown(summary: dict, speed: dict, plot_path: Path, elapsed: float, command: str) -> str:
    lines = [
        "# Gap-filling benchmark",
        "",
        f"Produced by `{command}` in {elapsed:.0f} s. Plot: `{_shown(plot_path)}`.",
        "Errors are 3-D distances to the deleted samples in mm: mean / 95th percentile;",
        "`cov` is the share of deleted samples the method filled (errors are over filled",
        "samples only). Peers are marked `peer_`. `auto` is the combined filler.",
        "",
    ]
    keys = sorted(summary, key=lambda k: (k[0], k[1], -1 if k[2] is None else k[2]))
    for trial in dict.fromkeys(k[0] for k in keys):
        for kind in dict.fromkeys(k[1] for k in keys if k[0] == trial):
            cells = [k for k in keys if k[0] == trial and k[1] == kind]
            lines += _markdown_block(trial, kind, cells, summary)
    lines += ["## Speed", "", speed_line(speed), ""]
    return "\n".join(lines)


def speed_line(speed: dict) -> str:
    """The speed case in one sentence."""
    return (
        f"{speed['shape'][1]} markers ({speed['source']}, played forwards and back), "
        f"{speed['shape'][0]} frames at 120 Hz, "
        f"{100 * speed['missing_fraction']:.1f} % missing in {speed['gaps']} gaps, one core, "
        f"best of {speed.get('repeats', 2)}: "
        f"auto {speed['seconds']['auto']:.3f} s, linear {speed['seconds']['linear']:.4f} s, "
        f"ratio auto/linear {speed['ratio_auto_to_linear']:.1f}; auto filled "
        f"{speed.get('auto_coverage', float('nan')):.3f} of the holes, mean error "
        f"{speed.get('auto_mean_error_mm', float('nan')):.2f} mm."
    )


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _markdown_block(trial: str, kind: str, cells: list, summary: dict) -> list[str]:
    heads = ["real patterns" if k[2] is None else f"{k[2]} s" for k in cells]
    lines = [f"## {trial}: {kind} gaps", "", "| method | " + " | ".join(heads) + " |", "|---|" + "---|" * len(cells)]
    for method in (*OURS, *PEERS):
        row = []
        for k in cells:
            v = summary[k].get(method)
            row.append("n/a" if v is None else f"{_mm(v['mean_mm'])} / {_mm(v['p95_mm'])} (cov {v['coverage']:.2f})")
        lines.append(f"| {method} | " + " | ".join(row) + " |")
    verdict = []
    for k in cells:
        best = best_peer(summary[k])
        if best is None:
            verdict.append("no peer filled as much")
            continue
        ratio = summary[k]["auto"]["mean_mm"] / best[1]
        # Three places near 1, where two would hide which is ahead.
        shown = f"{ratio:.3f}" if 0.99 <= ratio < 1.01 else f"{ratio:.2f}"
        verdict.append(f"{shown} x {best[0].removeprefix('peer_')}")
    lines.append("| **auto / best peer** | " + " | ".join(verdict) + " |")
    return [*lines, ""]


def _mm(value: float) -> str:
    """An error in mm: one decimal, or three significant digits below 1 mm (the
    generated trial's short gaps are filled to micrometres)."""
    return f"{value:.3g}" if abs(value) < 1.0 else f"{value:.1f}"


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted({(t, k) for t, k, s in summary if s is not None})
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4), squeeze=False)
    for ax, (trial, kind) in zip(axes[0], groups, strict=True):
        lengths = sorted(s for t, k, s in summary if (t, k) == (trial, kind) and s is not None)
        for method in ("auto", "rigid_ls", "pca", "peer_gapfill_rbt", "peer_gloersen_pca", "peer_paper_one_edge",
                       "peer_cubic_spline"):
            means = [summary[(trial, kind, s)][method]["mean_mm"] for s in lengths]
            ax.plot(lengths, means, marker="o", label=method, linewidth=2.5 if method == "auto" else 1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{trial} ({kind})", fontsize=9)
        ax.set_xlabel("gap length (s)")
        ax.set_ylabel("mean 3-D error (mm)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _command(argv: list[str]) -> str:
    """The command line a results file says it came from."""
    return " ".join(["python bench/bench_gapfill.py", *argv])


def held_out_trials() -> tuple[list[Trial], list[str]]:
    """The corpus captures the benchmark neither holes nor copies gap patterns from,
    with at least ``HELD_OUT_MIN_MARKERS`` complete markers; and a line for each other
    one saying why it was left out."""
    manifest = json.loads((DATA / "MANIFEST.json").read_text())
    used = {*PATTERN_SOURCES, *(p for path, _, static in BENCHMARK_CAPTURES for p in (path, static) if p)}
    trials, left_out = [], []
    for entry in manifest["files"]:
        path = entry["path"]
        if path in used or not path.endswith(".c3d"):
            continue
        try:
            trial = load_trial(path, Path(path).stem)
        except Exception as error:  # an unreadable file is reported, not fatal
            left_out.append(f"{path}: not read ({type(error).__name__})")
            continue
        n_frames, n_markers, _ = trial.positions.shape
        if n_markers < HELD_OUT_MIN_MARKERS or not usable_lengths(trial):
            left_out.append(f"{path}: {n_markers} complete markers, {n_frames / trial.rate:.1f} s")
            continue
        trials.append(trial)
    return trials, left_out


def run_held_out(args: argparse.Namespace) -> int:
    """``auto`` against the peers on the held-out captures: one-marker and three-marker
    gaps of every usable length, the same kind of cells as the benchmark's."""
    began = time.perf_counter()
    trials, left_out = held_out_trials()
    rng = np.random.default_rng(args.seed)
    n_single, n_multi = max(args.gaps // 2, 1), max(args.gaps // 6, 1)
    scenarios = []
    for trial in trials:
        scenarios += single_gap_scenarios(trial, rng, n_single)
        scenarios += multi_gap_scenarios(trial, rng, n_multi)
    methods = ("auto", *PEERS)
    with Pool(args.workers, initializer=_init_worker, initargs=({t.name: t for t in trials}, methods)) as pool:
        results = pool.map(run_scenario, scenarios, chunksize=2)
    summary = summarise(results)
    elapsed = time.perf_counter() - began
    command = _command(args.argv)
    lines = [
        "# Gap filling on held-out captures",
        "",
        f"Produced by `{command}` in {elapsed:.0f} s.",
        "The corpus captures that the benchmark (`results_gapfill.md`) does not use, holed",
        f"the same way: {n_single} one-marker gaps and {n_multi} "
        "three-marker cases per length.",
        "Mean 3-D error in mm of `auto` and of the best peer that filled as much (`cov`:",
        "share of the deleted samples filled).",
        "",
        "| capture | rate (Hz) | markers | gaps | length (s) | auto | best peer | auto / peer |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rates = {t.name: (t.rate, t.positions.shape[1]) for t in trials}
    ahead = compared = 0
    for key in sorted(summary, key=lambda k: (k[0], k[1], k[2])):
        cell = summary[key]
        best = best_peer(cell)
        auto = cell["auto"]
        peer = "none filled as much" if best is None else f"{best[0].removeprefix('peer_')} {_mm(best[1])}"
        ratio = "" if best is None else f"{auto['mean_mm'] / best[1]:.3f}"
        if best is not None:
            compared += 1
            ahead += auto["mean_mm"] < best[1]
        rate, n_markers = rates[key[0]]
        lines.append(
            f"| {key[0]} | {rate:.1f} | {n_markers} | {key[1]} | {key[2]} | "
            f"{_mm(auto['mean_mm'])} (cov {auto['coverage']:.2f}) | {peer} | {ratio} |"
        )
    lines += ["", f"`auto` ahead of the best peer in {ahead} of {compared} cells.", ""]
    if left_out:
        lines += ["Left out:", "", *[f"- {line}" for line in left_out], ""]
    args.held_out_md.write_text("\n".join(lines))
    print(args.held_out_md.read_text())
    return 0


def rerender(results_json: Path, out_dir: Path, results_md: Path) -> int:
    """Rebuild the markdown and plot of an earlier run from its results.json."""
    saved = json.loads(results_json.read_text())
    summary: dict = {}
    for record in saved["cells"]:
        key = (record["trial"], record["kind"], record["seconds"])
        summary.setdefault(key, {})[record["method"]] = {
            k: record[k] for k in ("mean_mm", "p95_mm", "coverage")
        }
    write_outputs(
        summary, saved["speed"], out_dir, results_md, saved.get("elapsed_s", float("nan")),
        saved.get("command", "python bench/bench_gapfill.py"),
    )
    print(results_md.read_text())
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=20261212)
    parser.add_argument("--gaps", type=int, default=30, help="cases per length and kind")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="default out/bench_gapfill (with --methods: …_partial)")
    parser.add_argument("--results-md", type=Path, help="default bench/results_gapfill.md (with --methods: in --out)")
    parser.add_argument(
        "--from-json", type=Path, help="only re-render the table and plot from a results.json"
    )
    parser.add_argument(
        "--speed-only", action="store_true",
        help="only the speed case (same capture and gaps as a full run); writes nothing",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per method (best kept)")
    parser.add_argument(
        "--held-out", action="store_true",
        help="auto against the peers on the corpus captures the benchmark does not use",
    )
    parser.add_argument(
        "--held-out-md", type=Path, default=ROOT / "bench" / "results_gapfill_heldout.md",
        help="where --held-out writes its table",
    )
    parser.add_argument(
        "--methods", nargs="+", choices=sorted(FILLERS),
        help="run only these fillers (a quick look; the table then lacks the others)",
    )
    args = parser.parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else argv
    partial = args.methods is not None
    if args.out is None:
        args.out = ROOT / "out" / ("bench_gapfill_partial" if partial else "bench_gapfill")
    if args.results_md is None:
        args.results_md = args.out / "results.md" if partial else ROOT / "bench" / "results_gapfill.md"
    if args.from_json is not None:
        return rerender(args.from_json, args.out, args.results_md)
    if args.held_out:
        return run_held_out(args)
    began = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    generated = generated_trials()
    trials = [
        *(load_trial(path, name, reference=static) for path, name, static in BENCHMARK_CAPTURES),
        *generated,
    ]
    patterns = real_gap_patterns()
    scenarios = []
    # Scenarios are drawn even for the speed case alone: they advance the random state,
    # so the speed case's gaps are the same as in a full run.
    for trial in trials:
        scenarios += single_gap_scenarios(trial, rng, args.gaps)
        scenarios += multi_gap_scenarios(trial, rng, args.gaps // 3)
        scenarios += pattern_scenarios(trial, patterns, rng, 2 * args.gaps // 3)
    if args.speed_only:
        speed = speed_case(generated[0] if generated else trials[0], patterns, rng, args.repeats)
        print(speed_line(speed))
        return 0
    by_name = {t.name: t for t in trials}
    methods = tuple(args.methods or FILLERS)
    with Pool(args.workers, initializer=_init_worker, initargs=(by_name, methods)) as pool:
        results = pool.map(run_scenario, scenarios, chunksize=4)
    speed = speed_case(generated[0] if generated else trials[0], patterns, rng, args.repeats)
    summary = summarise(results)
    elapsed = time.perf_counter() - began
    command = _command(args.argv)
    write_outputs(summary, speed, args.out, args.results_md, elapsed, command)
    failures = [r["failures"] for r in results if "failures" in r]
    print(args.results_md.read_text())
    print(f"{len(scenarios)} scenarios, {len(failures)} with a failing filler, {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
