"""Validate: a structured report of what a capture contains and what is wrong with it.

The report is plain JSON-serialisable data. Errors send a capture to quarantine;
warnings travel with it into the archive.

A sample the recorder flagged invalid and ingest admitted (``ORIGIN_FLAGGED``) is not a
measurement: it counts with the missing samples in gaps and fractions, stays out of
the jump and frozen-marker checks, and is counted on its own under ``flagged``. A
capture with no measured marker sample is refused unless flagged samples were admitted.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from schemas.capture import Capture, flagged_as_missing
from schemas.conventions import (
    ACCEPT_FLAGGED_OPTION,
    FLAGGED_LAB_HALF_EXTENT_M,
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_NAMES,
)

ALGORITHM_VERSION = "1.0.0"

# Faster than any marker on a dancer (a foot in grand battement moves well under
# 15 m/s): a jump beyond it between consecutive frames is most likely a label swap.
DEFAULT_MAX_SPEED_M_S = 20.0
# Coordinates bit-identical for this long are a stuck or reconstructed-by-copy marker;
# real markers jitter by a few micrometres even on a still subject.
DEFAULT_FROZEN_SECONDS = 0.5
MAX_LISTED_EVENTS = 50


def gaps_of(missing: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True in a 1-D boolean array, as (start frame, length)."""
    padded = np.concatenate(([False], np.asarray(missing, dtype=bool), [False]))
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(s), int(e - s)) for s, e in zip(edges[::2], edges[1::2], strict=True)]


def gap_position(start: int, length: int, n_frames: int) -> str:
    """Where a gap lies: ``interior``, ``start``, ``end`` or ``whole`` (every frame)."""
    at_start, at_end = start == 0, start + length == n_frames
    if at_start and at_end:
        return "whole"
    if at_start:
        return "start"
    if at_end:
        return "end"
    return "interior"


def runs_of_equal(values: np.ndarray) -> list[tuple[int, int]]:
    """Runs of frames whose value repeats the previous frame's exactly.

    values ``(n_frames, 3)``, NaN where missing. Returns (first frame, length) of each
    run of two or more identical measured samples.
    """
    same = np.zeros(len(values), dtype=bool)
    if len(values) > 1:
        equal = (values[1:] == values[:-1]).all(axis=1)
        same[1:] = equal
    runs = gaps_of(same)
    return [(s - 1, n + 1) for s, n in runs]


def marker_speeds(positions: np.ndarray, rate: float) -> np.ndarray:
    """Speed between consecutive frames, m/s, NaN where either sample is missing.

    positions ``(n_frames, n_points, 3)`` metres; returns ``(n_frames - 1, n_points)``.
    """
    return np.linalg.norm(np.diff(positions, axis=0), axis=2) * rate


def flagged_summary(counts: dict[str, int]) -> str:
    """What ingest found under the recorder's invalid flags, from a capture's
    ``missing_rule_counts``; empty when it did not look."""
    if "flagged" not in counts:
        return ""
    flagged, plausible = counts["flagged"], counts.get("flagged_plausible", 0)
    return (f"of the {flagged} marker samples the recorder flagged invalid (residual < 0), {plausible} carry "
            f"finite, plausible coordinates (within {FLAGGED_LAB_HALF_EXTENT_M:g} m of the lab origin, no other "
            f"point's) and {flagged - plausible} sentinel values ({counts.get('flagged_zero', 0)} at (0, 0, 0), "
            f"{counts.get('flagged_nonfinite', 0)} not finite, {counts.get('flagged_outside_lab', 0)} outside "
            f"the lab (such as ±1e9), {counts.get('flagged_shared', 0)} another point's)")


def validate_capture(
    capture: Capture,
    *,
    expected_labels: Sequence[str] | None = None,
    max_speed_m_s: float = DEFAULT_MAX_SPEED_M_S,
    frozen_seconds: float = DEFAULT_FROZEN_SECONDS,
) -> dict[str, Any]:
    """Check a capture and describe it; returns the JSON-serialisable report."""
    errors: list[dict[str, Any]] = []
    warnings: list[dict[str, Any]] = [{"code": "ingest", "message": w} for w in capture.warnings]
    n_frames, n_points = capture.n_frames, capture.n_points
    markers = capture.marker_indices
    labels = capture.labels

    if n_frames == 0:
        errors.append({"code": "no-frames", "message": "the file holds no frames"})
    if n_points == 0:
        errors.append({"code": "no-points", "message": "the file holds no points"})
    if not (np.isfinite(capture.rate) and capture.rate > 0):
        errors.append({"code": "bad-rate", "message": f"point rate {capture.rate!r} Hz is not positive"})
    if capture.units_inferred:
        warnings.append({
            "code": "units-inferred",
            "message": f"units not declared; inferred scale {capture.unit_scale:g} m per unit",
        })

    # Not measured: missing, or flagged invalid by the recorder and admitted.
    missing = capture.origin != ORIGIN_MEASURED
    flagged = capture.origin == ORIGIN_FLAGGED
    marker_missing = missing[:, markers] if markers.size else np.zeros((n_frames, 0), bool)
    n_marker_samples = int(marker_missing.size)
    n_missing = int(marker_missing.sum())
    n_flagged = int(flagged[:, markers].sum()) if markers.size else 0
    counts = capture.missing_rule_counts
    if n_frames and markers.size and n_missing == n_marker_samples:
        found = flagged_summary(counts)
        rules = (f"NaN: {counts.get('nan', 0)}, residual < 0: {counts.get('negative_residual', 0)}, "
                 f"exactly zero: {counts.get('exact_zero', 0)}")
        if n_flagged:
            warnings.append({
                "code": "no-measured-samples",
                "message": (f"no marker sample is measured: {n_flagged} of {n_marker_samples} are flagged invalid "
                            f"by the recorder, admitted by {ACCEPT_FLAGGED_OPTION} as {ORIGIN_FLAGGED} "
                            f"{ORIGIN_NAMES[ORIGIN_FLAGGED]}, the rest missing ({rules})"),
            })
        else:
            advice = (f"; {ACCEPT_FLAGGED_OPTION} archives the plausible ones coded {ORIGIN_FLAGGED} "
                      f"{ORIGIN_NAMES[ORIGIN_FLAGGED]}, never as measured"
                      if counts.get("flagged_plausible", 0) else "")
            errors.append({
                "code": "no-measured-samples",
                "message": (f"every one of {n_marker_samples} marker samples is missing ({rules})"
                            + (f"; {found}{advice}" if found else "")),
            })
    elif n_frames and not markers.size and n_points:
        errors.append({"code": "no-markers", "message": "every point is a model output; no markers"})

    per_marker: dict[str, Any] = {}
    longest = {"marker": None, "start": 0, "length": 0, "seconds": 0.0}
    for column, index in enumerate(markers):
        gaps = gaps_of(marker_missing[:, column])
        per_marker[labels[index]] = {
            "missing_fraction": float(marker_missing[:, column].mean()) if n_frames else 0.0,
            "gaps": [
                {"start": s, "length": n, "where": gap_position(s, n, n_frames)} for s, n in gaps
            ],
        }
        for s, n in gaps:
            if n > longest["length"]:
                longest = {"marker": labels[index], "start": s, "length": n,
                           "seconds": n / capture.rate if capture.rate > 0 else 0.0}

    jumps: list[dict[str, Any]] = []
    frozen: list[dict[str, Any]] = []
    # Jumps and frozen markers are judged on measured samples only.
    measured_positions = flagged_as_missing(capture.positions, capture.origin)[0] if n_flagged else capture.positions
    if n_frames > 1 and markers.size and capture.rate > 0:
        speeds = marker_speeds(measured_positions[:, markers], capture.rate)
        fast_frames, fast_columns = np.nonzero(np.nan_to_num(speeds, nan=0.0) > max_speed_m_s)
        order = np.argsort(-speeds[fast_frames, fast_columns])
        for k in order[:MAX_LISTED_EVENTS]:
            jumps.append({
                "marker": labels[markers[fast_columns[k]]],
                "frame": int(fast_frames[k] + 1),
                "speed_m_s": float(speeds[fast_frames[k], fast_columns[k]]),
            })
        if fast_frames.size:
            warnings.append({
                "code": "suspicious-jumps",
                "message": f"{fast_frames.size} steps faster than {max_speed_m_s:g} m/s (likely label swaps)",
            })
        min_frozen = max(3, round(frozen_seconds * capture.rate))
        for index in markers:
            for s, n in runs_of_equal(measured_positions[:, index]):
                if n >= min_frozen:
                    frozen.append({"marker": labels[index], "start": s, "length": n})
        if frozen:
            warnings.append({
                "code": "frozen-markers",
                "message": f"{len({f['marker'] for f in frozen})} markers hold identical coordinates "
                           f"for {min_frozen} frames or more",
            })

    label_report: dict[str, Any] = {
        "unlabelled": [labels[i] for i in markers if labels[i].startswith(("unlabelled_", "*"))],
    }
    if expected_labels is not None:
        present = {labels[i] for i in markers}
        expected = list(expected_labels)
        label_report["expected"] = expected
        label_report["missing"] = [m for m in expected if m not in present]
        label_report["extra"] = sorted(present - set(expected) - set(label_report["unlabelled"]))
        if label_report["missing"]:
            warnings.append({
                "code": "expected-markers-absent",
                "message": f"{len(label_report['missing'])} expected markers absent: "
                           f"{', '.join(label_report['missing'][:10])}",
            })
    report_flagged = {"flagged": {
        "samples": n_flagged, "origin_code": ORIGIN_FLAGGED, "admitted_by": ACCEPT_FLAGGED_OPTION,
        "note": "flagged invalid by the recorder; coordinates as stored, counted with the missing samples, "
                "never as measured"}} if n_flagged else {}

    return {
        "algorithm_version": ALGORITHM_VERSION,
        "path": capture.source_path,
        "sha256": capture.source_sha256,
        "reader": capture.reader,
        "status": "error" if errors else "ok",
        "errors": errors,
        "warnings": warnings,
        "frames": n_frames,
        "points": n_points,
        "markers": int(markers.size),
        "model_outputs": n_points - int(markers.size),
        "rate": capture.rate,
        "duration_s": capture.duration,
        "units": {
            "declared": capture.units_declared,
            "inferred": capture.units_inferred,
            "metres_per_unit": capture.unit_scale,
        },
        "labels": label_report,
        "missing": {
            "fraction": n_missing / n_marker_samples if n_marker_samples else 0.0,
            "samples": n_missing,
            # "nan" counts every non-finite coordinate triple: many readers write NaN for
            # a gap, so it is a count here, not a warning.
            "rule_counts": dict(counts),
            "longest_gap": longest,
            "per_marker": per_marker,
        },
        **report_flagged,
        "jumps": jumps,
        "frozen": frozen[:MAX_LISTED_EVENTS],
        "parameters": {"max_speed_m_s": max_speed_m_s, "frozen_seconds": frozen_seconds},
    }
