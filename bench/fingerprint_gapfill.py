"""Fingerprints of the gap filler's outputs: sha256 of every array and record it returns.

A change meant to leave the numbers alone (a move, a rename, a faster equivalent) must
give the same fingerprints before and after. The cases are the gap-fill benchmark's
trials holed the benchmark's way (``bench_gapfill.py``, fewer cases per length), every
method on each; generated sessions read from their C3D files with their static trial as
reference and their origin codes, as the pipeline's gap-fill stage reads them; the
corpus captures with real occlusions the benchmark copies its gap patterns from; the
benchmark's speed capture (72 markers, 60 s, 5 % missing); and parameter variants that
take the fillers' other paths (one-edge and linear carry, the cross-validated spline, a
windowed PCA, every long-gap candidate).

Run: ``.venv/bin/python bench/fingerprint_gapfill.py --out FILE`` (a few minutes on one
core), then ``--against FILE`` after the change: exit 1 and the differing cases listed
when any fingerprint differs.
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import bench_gapfill as bench  # noqa: E402

from tasks.gapfill import fill_gaps_with_report  # noqa: E402
from tasks.ingest import read_c3d  # noqa: E402

GENERATED_SEEDS = (7, 20261212)
VARIANTS: dict[str, dict[str, Any]] = {
    "rigid3_one_edge": {"method": "rigid3", "rigid_carry": "one_edge"},
    "rigid_ls_linear_carry": {"method": "rigid_ls", "rigid_carry": "linear"},
    "spline_gcv": {"method": "spline", "spline_smoothing": None},
    "pca_windowed": {"method": "pca", "pca_window_s": 1.0, "pca_solve_missing": False},
    "auto_every_long_candidate": {
        "method": "auto", "auto_long_candidates": ("rigid3", "rigid_ls4", "rigid_pca", "pca"),
    },
    "auto_short_limits": {
        "method": "auto", "rigid_max_gap_s": 0.3, "auto_pca_training_rate_hz": None,
    },
}


def digest(array: np.ndarray) -> str:
    """sha256 of an array's dtype, shape and bytes."""
    array = np.ascontiguousarray(array)
    h = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    h.update(array.tobytes())
    return h.hexdigest()


def fingerprint(positions: np.ndarray, **kwargs: Any) -> dict[str, str]:
    """The three outputs of one ``fill_gaps_with_report`` call, hashed; the record as
    its JSON text, so key order and float formatting count too."""
    filled, codes, record = fill_gaps_with_report(positions, **kwargs)
    text = json.dumps(record, allow_nan=True)
    return {"filled": digest(filled), "origin": digest(codes),
            "record": hashlib.sha256(text.encode()).hexdigest()}


def benchmark_cases(gaps: int) -> Iterator[tuple[str, np.ndarray, dict[str, Any]]]:
    """The benchmark's trials and holes (``gaps`` cases per length), every method, with
    the benchmark's lifted interpolation limits."""
    rng = np.random.default_rng(20261212)
    trials = [
        *(
            bench.load_trial(path, name, reference=static)
            for path, name, static in bench.BENCHMARK_CAPTURES
        ),
        *bench.generated_trials(),
    ]
    patterns = bench.real_gap_patterns()
    scenarios = []
    for trial in trials:
        scenarios += bench.single_gap_scenarios(trial, rng, gaps)
        scenarios += bench.multi_gap_scenarios(trial, rng, max(gaps // 3, 1))
        scenarios += bench.pattern_scenarios(trial, patterns, rng, max(2 * gaps // 3, 1))
    by_name = {t.name: t for t in trials}
    unlimited = {"linear_max_gap_s": None, "spline_max_gap_s": None}
    for k, scenario in enumerate(scenarios):
        trial = by_name[scenario.trial]
        holed = trial.positions.copy()
        holed[scenario.holes] = np.nan
        for method in bench.OURS:
            name = f"bench/{k:04d}/{scenario.trial}/{scenario.kind}/{scenario.seconds}/{method}"
            yield name, holed, {"rate": trial.rate, "reference": trial.reference, "method": method,
                                **unlimited}
    speed_trial = by_name.get("generated_dense72", trials[0])
    positions, holes = bench.speed_capture(speed_trial, patterns, rng)
    holed = positions.copy()
    holed[holes] = np.nan
    for method in ("linear", "auto"):
        yield f"speed/{method}", holed, {"rate": 120.0, "method": method}
    for variant, params in VARIANTS.items():
        yield f"variant/{variant}", holed[:2400], {"rate": 120.0, **params}


def generated_session_cases(folder: Path) -> Iterator[tuple[str, np.ndarray, dict[str, Any]]]:
    """Generated sessions' dynamic trials as the gap-fill stage sees them: positions,
    origin codes, the static trial as reference; every method."""
    from synthetic.session import write_session

    for seed in GENERATED_SEEDS:
        session = write_session(folder, seed=seed, n_trials=2)
        static_path = next(session.glob("*_static.c3d"))
        static = read_c3d(static_path)
        reference = np.where((np.asarray(static.origin) == 0)[..., None], static.positions, np.nan)
        for path in sorted(session.glob("*_trial*.c3d")):
            capture = read_c3d(path)
            same = capture.labels == static.labels
            for method in bench.OURS:
                yield f"generated/{seed}/{path.stem}/{method}", np.asarray(capture.positions), {
                    "rate": capture.rate, "reference": reference if same else None,
                    "method": method, "origin": np.asarray(capture.origin),
                }


def real_occlusion_cases() -> Iterator[tuple[str, np.ndarray, dict[str, Any]]]:
    """The corpus captures whose real gaps the benchmark copies, filled as recorded."""
    for relative in bench.PATTERN_SOURCES:
        capture = read_c3d(bench.DATA / relative)
        markers = [i for i, kind in enumerate(capture.point_kinds) if kind == "marker"]
        positions = np.asarray(capture.positions)[:, markers]
        origin = np.asarray(capture.origin)[:, markers]
        for method in bench.OURS:
            yield f"corpus/{relative}/{method}", positions, {"rate": capture.rate, "method": method,
                                                             "origin": origin}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaps", type=int, default=6, help="benchmark cases per length and kind")
    parser.add_argument("--out", type=Path, help="write the fingerprints here (JSON)")
    parser.add_argument("--against", type=Path, help="compare with fingerprints written earlier")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    began = time.perf_counter()
    prints: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        cases = (
            real_occlusion_cases(),
            generated_session_cases(Path(scratch)),
            benchmark_cases(args.gaps),
        )
        for name, positions, kwargs in itertools.chain(*cases):
            prints[name] = fingerprint(positions, **kwargs)
    elapsed = time.perf_counter() - began
    print(f"{len(prints)} cases fingerprinted in {elapsed:.0f} s")
    if args.out is not None:
        args.out.write_text(json.dumps(prints, indent=1, sort_keys=True) + "\n")
    if args.against is not None:
        earlier = json.loads(args.against.read_text())
        differ = sorted(n for n in set(earlier) | set(prints) if earlier.get(n) != prints.get(n))
        for name in differ:
            print(f"differs: {name}")
        print(f"{len(prints)} cases, {len(earlier)} earlier, {len(differ)} differ")
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
