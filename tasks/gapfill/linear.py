"""Linear interpolation of one marker across interior gaps: the straight line from the
last measured sample before a gap to the first after. It reads only the marker's own
path and never extrapolates, so it suits short gaps; a gap at a trial end is refused."""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_LINEAR
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap, ramps
from tasks.gapfill.outcome import REASON_EDGE_INTERPOLATION, GapOutcome, precheck, unfilled


def linear_fill(trajectory: np.ndarray, gap: Gap) -> np.ndarray:
    """Straight line from the last measured sample before the gap to the first after.

    ``trajectory`` is one marker's ``(n_frames, 3)`` positions (metres, lab frame); the
    gap must be interior. Returns ``(gap.length, 3)`` metres.
    """
    before = trajectory[gap.start - 1]
    after = trajectory[gap.stop]
    fraction = np.arange(1, gap.length + 1) / (gap.length + 1)
    return before + fraction[:, None] * (after - before)


def linear_fills(positions: np.ndarray, gaps: list[Gap]) -> list[np.ndarray]:
    """``linear_fill`` of many interior gaps at once: gap ``g`` of column ``g.marker``
    of ``positions`` ``(n_frames, n_points, 3)`` metres. Returns one ``(g.length, 3)``
    array per gap, metres."""
    if not gaps:
        return []
    lengths = np.array([g.length for g in gaps])
    markers = np.array([g.marker for g in gaps])
    before = positions[np.array([g.start - 1 for g in gaps]), markers]
    after = positions[np.array([g.stop for g in gaps]), markers]
    owner = np.repeat(np.arange(len(gaps)), lengths)
    fraction = ((ramps(lengths) + 1) / (lengths + 1)[owner])[:, None]
    values = before[owner] + fraction * (after - before)[owner]
    return np.split(values, np.cumsum(lengths)[:-1])


def linear_outcome(gap: Gap, values: np.ndarray) -> GapOutcome:
    """A linear fill's outcome."""
    return GapOutcome(gap, values, ORIGIN_LINEAR, "linear")


def fill_linear(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Linear interpolation across an interior gap no longer than ``linear_max_gap_s``."""
    refusal = precheck(ctx, gap, "linear", ctx.settings.linear.max_gap_s)
    if refusal is not None:
        return refusal
    if not gap.is_interior:
        return unfilled(gap, "linear", REASON_EDGE_INTERPOLATION)
    return linear_outcome(gap, linear_fill(ctx.positions[:, gap.marker], gap))
