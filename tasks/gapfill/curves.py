"""Curve pieces several fillers share: a Hermite segment across a gap, and the fade
that joins a gap's estimate to the measured path at both edges. Metres, per frame."""

from __future__ import annotations

import numpy as np


def hermite_segment(
    before: np.ndarray,
    after: np.ndarray,
    slope_before: np.ndarray | None,
    slope_after: np.ndarray | None,
    length: int,
) -> np.ndarray:
    """``length`` interior samples ``(length, 3)`` of a curve from ``before`` to ``after``.

    ``before`` / ``after`` ``(3,)`` are the samples just outside the gap. With slopes
    (change per frame, ``(3,)``) the curve is a cubic Hermite segment that meets both
    with matching velocity; without, a straight line.
    """
    span = length + 1
    fraction = (np.arange(1, length + 1) / span)[:, None]
    line = before + fraction * (after - before)
    if slope_before is None or slope_after is None:
        return line
    # Hermite basis for the tangent terms; the position terms reduce to the line
    # plus the cubic's deviation from it.
    h10 = fraction**3 - 2 * fraction**2 + fraction
    h11 = fraction**3 - fraction**2
    chord = (after - before) / span
    return line + span * (h10 * (slope_before - chord) + h11 * (slope_after - chord))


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
