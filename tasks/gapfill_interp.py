"""Interpolation of one marker across one interior gap: linear and smoothing spline.

Both work on the marker's own trajectory only, so they suit short gaps. Neither
extrapolates: a gap at either end of the trial is never filled here.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import make_smoothing_spline

from tasks.gapfill_gaps import Gap

# make_smoothing_spline needs at least this many samples to fit.
_MIN_SPLINE_SAMPLES = 5


def linear_fill(trajectory: np.ndarray, gap: Gap) -> np.ndarray:
    """Straight line from the last measured sample before the gap to the first after.

    ``trajectory`` is one marker's ``(n_frames, 3)`` positions (metres, lab frame); the
    gap must be interior. Returns ``(gap.length, 3)`` metres.
    """
    before = trajectory[gap.start - 1]
    after = trajectory[gap.stop]
    fraction = np.arange(1, gap.length + 1) / (gap.length + 1)
    return before + fraction[:, None] * (after - before)


def edge_join_correction(
    estimate_before: np.ndarray,
    estimate_after: np.ndarray,
    measured_before: np.ndarray,
    measured_after: np.ndarray,
    length: int,
) -> np.ndarray:
    """Offset ``(length, 3)`` that makes a gap estimate meet the measured path.

    The estimate's miss at the last measured frame before the gap and at the first
    after it (each ``(3,)`` metres) is faded linearly across the gap, so the filled path
    runs into the measured samples on both sides without a step.
    """
    fraction = np.arange(1, length + 1) / (length + 1)
    miss_before = measured_before - estimate_before
    miss_after = measured_after - estimate_after
    return (1.0 - fraction)[:, None] * miss_before + fraction[:, None] * miss_after


def context_frames(measured: np.ndarray, gap: Gap, n_context: int) -> np.ndarray:
    """Measured frame indices within ``n_context`` frames either side of the gap.

    ``measured`` is the marker's boolean ``(n_frames,)`` mask.
    """
    lo = max(gap.start - n_context, 0)
    hi = min(gap.stop + n_context, gap.n_frames)
    window = np.r_[lo : gap.start, gap.stop : hi]
    return window[measured[window]]


def spline_fill(
    trajectory: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    *,
    rate: float,
    context_s: float,
    smoothing: float | None,
) -> np.ndarray | None:
    """Smoothing cubic spline through measured samples around the gap.

    In the manner of Woltring's generalised cross-validated spline: the roughness
    penalty is chosen by generalised cross-validation unless ``smoothing`` (scipy's
    ``lam``, in s^3) is given. The spline is fitted to the measured samples within
    ``max(context_s, gap duration)`` either side, evaluated inside the gap, and joined
    to the measured path at both ends. ``trajectory`` is ``(n_frames, 3)`` metres,
    ``measured`` ``(n_frames,)`` bool. Returns ``(gap.length, 3)`` metres, or None
    when too few samples surround the gap.
    """
    n_context = max(round(context_s * rate), gap.length, _MIN_SPLINE_SAMPLES)
    frames = context_frames(measured, gap, n_context)
    n_before = int(np.count_nonzero(frames < gap.start))
    if n_before < 2 or frames.size - n_before < 2 or frames.size < _MIN_SPLINE_SAMPLES:
        return None
    times = frames / rate
    gap_times = np.arange(gap.start, gap.stop) / rate
    edge_times = np.array([gap.start - 1, gap.stop]) / rate
    estimate = np.empty((gap.length, 3))
    at_edges = np.empty((2, 3))
    for axis in range(3):
        spline = make_smoothing_spline(times, trajectory[frames, axis], lam=smoothing)
        estimate[:, axis] = spline(gap_times)
        at_edges[:, axis] = spline(edge_times)
    correction = edge_join_correction(
        at_edges[0], at_edges[1], trajectory[gap.start - 1], trajectory[gap.stop], gap.length
    )
    return estimate + correction
