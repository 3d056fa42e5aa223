"""Flicker: a cubic through two measured samples either side of each short gap.

The combined filler bridges gaps of a frame or two, by far the most common kind, in
bulk this way before it weighs methods for the longer ones. Metres, lab frame.
"""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_LINEAR, ORIGIN_SPLINE
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap, ramps
from tasks.gapfill.outcome import GapOutcome


def fill_flicker(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """The outcomes of ``short_gap_cubic`` for short interior ``gaps``: coded spline
    where two measured samples lie either side, linear where the fill is a line."""
    outcomes = []
    for gap, values in zip(gaps, short_gap_cubic(ctx.positions, ctx.measured, gaps), strict=True):
        if has_cubic_support(ctx.measured, gap):
            outcome = GapOutcome(gap, values, ORIGIN_SPLINE, "spline")
            outcome.details["selection"] = "short gap: cubic through two samples either side"
        else:
            outcome = GapOutcome(gap, values, ORIGIN_LINEAR, "linear")
            outcome.details["selection"] = "short gap: too few samples for a cubic"
        outcomes.append(outcome)
    return outcomes


def short_gap_cubic(
    positions: np.ndarray, measured: np.ndarray, gaps: list[Gap]
) -> list[np.ndarray | None]:
    """Cubic through two measured samples either side of each short interior gap.

    The polynomial fill of optical systems' editors, vectorised over many gaps at once
    because flicker of one or two frames is by far the most common gap. Where the
    second sample on a side is not measured the fill is linear between the edge
    samples. ``positions`` ``(n_frames, n_points, 3)`` metres, ``measured``
    ``(n_frames, n_points)``. Returns one ``(gap.length, 3)`` array per gap (None for a
    gap that is not interior).
    """
    interior = [g for g in gaps if g.is_interior]
    if not interior:
        return [None] * len(gaps)
    marker = np.array([g.marker for g in interior])
    start = np.array([g.start for g in interior])
    stop = np.array([g.stop for g in interior])
    n_frames = positions.shape[0]
    nodes = np.stack([start - 2, start - 1, stop, stop + 1], axis=1)
    inside = (nodes[:, 0] >= 0) & (nodes[:, 3] < n_frames)
    clipped = np.clip(nodes, 0, n_frames - 1)
    cubic_ok = inside & measured[clipped[:, 0], marker] & measured[clipped[:, 3], marker]
    lengths = stop - start
    owner = np.repeat(np.arange(len(interior)), lengths)
    frame = start[owner] + ramps(lengths)
    weights = _lagrange_weights(nodes[owner].astype(float), frame.astype(float))
    linear = ~cubic_ok[owner]
    span = (stop - start + 1)[owner][linear]
    fraction = (frame[linear] - start[owner][linear] + 1) / span
    weights[linear] = np.stack(
        [np.zeros_like(fraction), 1 - fraction, fraction, np.zeros_like(fraction)], axis=1
    )
    samples = positions[clipped[owner], marker[owner, None]]
    values = np.einsum("sk,skd->sd", weights, np.nan_to_num(samples))
    pieces = np.split(values, np.cumsum(lengths)[:-1])
    by_gap = {id(g): piece for g, piece in zip(interior, pieces, strict=True)}
    return [by_gap.get(id(g)) for g in gaps]


def has_cubic_support(measured: np.ndarray, gap: Gap) -> bool:
    """True when two measured samples lie on each side of an interior gap (else the
    short-gap fill is a straight line). ``measured`` is ``(n_frames, n_points)``."""
    if gap.start < 2 or gap.stop + 1 >= gap.n_frames:
        return False
    column = measured[:, gap.marker]
    return bool(column[gap.start - 2] and column[gap.stop + 1])


def _lagrange_weights(nodes: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Weights ``(n, 4)`` of the cubic through four nodes ``(n, 4)`` evaluated at ``(n,)``."""
    weights = np.ones_like(nodes)
    for j in range(4):
        for m in range(4):
            if m != j:
                weights[:, j] *= (at - nodes[:, m]) / (nodes[:, j] - nodes[:, m])
    return weights
