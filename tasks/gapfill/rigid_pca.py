"""``rigid_pca``: marker intercorrelations in the rigid neighbours' moving frame.

Over a long gap a marker drifts in the frame of its rigid neighbours (skin slides, and a
neighbour on the next segment turns with the joint). That drift follows the posture,
and the posture shows in where the other markers sit in the same frame. So the whole
window around the gap is expressed in the neighbours' least-squares frame (lab-frame
motion of the cluster removed), the marker's local path is predicted from the others by
the principal-component fill, and the result is mapped back to the lab frame.
The combined filler weighs it for long gaps; its samples carry the combined origin
code. Positions are metres.
"""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_COMBINED
from tasks.gapfill.context import FillContext
from tasks.gapfill.frames import kabsch_frames, to_lab
from tasks.gapfill.gaps import Gap
from tasks.gapfill.neighbours import choose_triplet, rigid_candidates, rigidity_weights
from tasks.gapfill.outcome import REASON_EDGE_INTERPOLATION, REASON_NO_TRIPLET, GapOutcome, unfilled
from tasks.gapfill.pca import (
    MIN_TRAINING_FRAMES,
    PcaRecipe,
    estimate_marker,
    thinning,
    usable_predictors,
)


def rigid_pca_fill(
    positions: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    neighbours: np.ndarray,
    weights: np.ndarray,
    recipe: PcaRecipe,
    nearness: np.ndarray,
) -> np.ndarray | None:
    """Fill one interior gap from neighbours' frame plus PCA of local coordinates.

    ``positions`` ``(n_frames, n_points, 3)`` metres, ``measured`` ``(n_frames,
    n_points)``; ``neighbours`` indices measured throughout the gap and its edges, with
    Kabsch ``weights``; ``recipe.window_frames`` bounds the training window;
    ``nearness`` ``(n_points,)`` metres ranks predictors. Returns ``(gap.length, 3)``
    metres, lab frame, or None when the PCA has too little to learn from.
    """
    reach = recipe.window_frames if recipe.window_frames is not None else gap.n_frames
    lo, hi = max(gap.start - reach, 0), min(gap.stop + reach, gap.n_frames)
    # Only the training frames and the gap with its edge frames are needed in the local
    # frame; the gap's run stays contiguous so it is still one gap there.
    columns = _columns(measured, gap, neighbours, nearness, recipe.max_predictors)
    frames = np.arange(lo, hi)
    window_measured = measured[lo:hi][:, columns]
    n_training = int(np.count_nonzero(window_measured.all(axis=1)))
    keep = (frames % thinning(n_training, recipe) == 0) | (
        (frames >= gap.start - 1) & (frames <= gap.stop)
    )
    frames = frames[keep]
    window_measured = window_measured[keep]
    cluster = np.arange(1, 1 + neighbours.size)
    # A point has local coordinates only where the whole cluster is measured.
    local_measured = window_measured & window_measured[:, cluster].all(axis=1)[:, None]
    first = int(np.searchsorted(frames, gap.start))
    local_gap = Gap(0, first, first + gap.length, frames.size)
    predictors = usable_predictors(local_measured, local_gap, 0)
    if predictors.size == 0:
        return None
    chosen = np.concatenate(([0], predictors))
    training = np.flatnonzero(local_measured[:, chosen].all(axis=1))
    if training.size < MIN_TRAINING_FRAMES:
        return None
    # The rigid fit is made in every frame where the marker has local coordinates and
    # in the gap with its edge frames, whichever predictors are chosen, so the batch
    # (whose size steers how its rotations are found) does not depend on them; the
    # PCA reads the training frames and the gap rows among them.
    fitted = local_measured[:, 0].copy()
    fitted[first - 1 : first + gap.length + 1] = True
    fitted = np.flatnonzero(fitted)
    block = positions[frames[fitted]][:, columns]
    template = positions[gap.start - 1, neighbours]
    rotations, origins = kabsch_frames(block[:, cluster], weights, template)
    join = recipe.join_edges
    if join:
        gap_rows = np.arange(first - 1, first + gap.length + 1)
    else:
        gap_rows = np.arange(first, first + gap.length)
    at = np.searchsorted(fitted, np.concatenate((training, gap_rows)))
    rotations, origins = rotations[at], origins[at]
    # local[n, p, :] = R[n].T @ (x[n, p] - o[n]), one small product per frame
    points = block[at] if chosen.size == columns.size else block[at][:, chosen]
    local = (points - origins[:, None, :]) @ rotations
    n_train = training.size
    edges = local[[n_train, -1], 0] if join else None
    estimate = estimate_marker(local[:n_train], local[n_train:, 1:], recipe, edges)
    inside = slice(at.size - gap.length - int(join), at.size - int(join))
    return to_lab(rotations[inside], origins[inside], estimate)


def _columns(
    measured: np.ndarray,
    gap: Gap,
    neighbours: np.ndarray,
    nearness: np.ndarray,
    max_predictors: int | None,
) -> np.ndarray:
    """The gap's marker, its rigid neighbours, then the nearest others measured across
    the gap, up to ``max_predictors`` points besides the marker."""
    first, last = max(gap.start - 1, 0), min(gap.stop + 1, gap.n_frames)
    spanning = measured[first:last].all(axis=0)
    spanning[gap.marker] = False
    spanning[neighbours] = False
    others = np.flatnonzero(spanning)
    ranked = nearness[others]
    order = np.argsort(np.where(np.isnan(ranked), np.inf, ranked), kind="stable")
    if max_predictors is not None:
        order = order[: max(max_predictors - neighbours.size, 0)]
    return np.concatenate(([gap.marker], neighbours, others[order]))


def fill_rigid_pca(ctx: FillContext, gap: Gap, recipe: PcaRecipe) -> GapOutcome:
    """PCA of local coordinates in the rigid neighbours' frame (``rigid_pca_fill``).

    Interior gaps only; it combines two methods, so its samples carry the combined
    origin code.
    """
    candidates = rigid_candidates(ctx, gap, "rigid_pca")
    if isinstance(candidates, GapOutcome):
        return candidates
    if not gap.is_interior:
        return unfilled(gap, "rigid_pca", REASON_EDGE_INTERPOLATION)
    neighbours = candidates[: ctx.settings.rigid.ls_max_neighbours]
    if choose_triplet(neighbours, ctx.rigidity, gap.marker) is None:
        return unfilled(gap, "rigid_pca", REASON_NO_TRIPLET)
    weights = rigidity_weights(ctx.rigidity, gap.marker, neighbours)
    nearness = ctx.rigidity.distance_mean[gap.marker]
    values = rigid_pca_fill(
        ctx.positions, ctx.measured, gap, neighbours, weights, recipe, nearness
    )
    if values is None:
        return unfilled(gap, "rigid_pca", "too few training frames in the local frame")
    return GapOutcome(
        gap, values, ORIGIN_COMBINED, "rigid_pca", details={"neighbours": neighbours.tolist()}
    )
