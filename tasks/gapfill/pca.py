"""Gap filling from marker intercorrelations, after Gløersen and Federolf (2016).

The trial's frames where the gap's marker and its predictors are all measured are
stacked into one matrix (one row per frame, three columns per marker), centred, and
weighted so that markers near the gap's marker count more (a Gaussian of their mean
distance). The gap's marker itself gets a small weight, so the principal components
carry how it co-varies with the others without the unknown values steering the
projection. A frame in the gap is projected onto the leading components with the
marker's columns at their mean, and the marker is read back from the reconstruction.
Positions are metres, lab frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.conventions import ORIGIN_PCA
from tasks.gapfill.context import FillContext
from tasks.gapfill.curves import edge_join_correction
from tasks.gapfill.gaps import Gap
from tasks.gapfill.outcome import REASON_EDGE_TOO_LONG, GapOutcome, precheck, unfilled

# Fewer training frames than this (or than three per retained component) is no basis
# for a covariance estimate.
MIN_TRAINING_FRAMES = 20


@dataclass(frozen=True)
class PcaRecipe:
    """How one PCA fill is made, in frames.

    ``variance_kept``: fraction of the weighted variance the retained components
    explain; ``target_weight``: weight of the gap's marker; ``distance_scale``: metres,
    the Gaussian width of the distance weighting (None: the median predictor
    distance); ``window_frames``: frames either side of the gap used for training
    (None: the whole trial); ``join_edges``: fade the estimate's miss at the gap's
    measured edges across the gap so the path has no step; ``max_predictors``: keep
    only that many predictors, nearest first (None: all), to bound the cost;
    ``solve_missing``: solve for the marker's coordinates that bring the frame closest
    to the retained subspace, rather than reading them off one projection (which
    shrinks them towards the mean); ``training_stride``: train on every that-many-th
    frame only (by absolute frame index), since neighbouring frames of a smooth motion
    add cost but almost no new postures; never thinned below ``min_training_frames``
    (see ``thinning``); ``min_resolved``: with ``solve_missing``, the least weight
    (of 1) with which the retained components along a direction of the marker's
    coordinates must reach the predictors for the shrinkage to be undone in full;
    below it the correction is capped, as there the predictors hardly constrain the
    marker and undoing the shrinkage would amplify noise (see ``_project_rows``)."""

    variance_kept: float = 0.99999
    target_weight: float = 0.02
    distance_scale: float | None = 0.2
    window_frames: int | None = None
    join_edges: bool = True
    max_predictors: int | None = None
    solve_missing: bool = True
    training_stride: int = 1
    min_training_frames: int = 60
    min_resolved: float = 0.01


def pca_fill(
    positions: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    recipe: PcaRecipe,
    nearness: np.ndarray | None = None,
) -> np.ndarray | None:
    """Fill one gap of ``positions`` ``(n_frames, n_points, 3)`` metres from the others.

    ``measured`` is the ``(n_frames, n_points)`` mask; ``nearness`` the ``(n_points,)``
    mean distance (metres) of every point to the gap's marker, used with
    ``max_predictors``. Returns ``(gap.length, 3)`` metres, or None when no marker is
    measured throughout the gap or too few frames remain for training.
    """
    lo, hi = _window(gap, recipe.window_frames)
    window_measured = measured[lo:hi]
    predictors = usable_predictors(window_measured, gap, lo)
    if recipe.max_predictors is not None and nearness is not None:
        ranked = nearness[predictors]
        order = np.argsort(np.where(np.isnan(ranked), np.inf, ranked), kind="stable")
        predictors = np.sort(predictors[order[: recipe.max_predictors]])
    if predictors.size == 0:
        return None
    columns = np.concatenate(([gap.marker], predictors))
    training = lo + np.flatnonzero(window_measured[:, columns].all(axis=1))
    stride = thinning(training.size, recipe)
    if stride > 1:
        training = training[training % stride == 0]
    if training.size < MIN_TRAINING_FRAMES:
        return None
    join = recipe.join_edges and gap.is_interior
    first, last = (gap.start - 1, gap.stop + 1) if join else (gap.start, gap.stop)
    edges = positions[[gap.start - 1, gap.stop], gap.marker] if join else None
    return estimate_marker(
        positions[training][:, columns], positions[first:last, predictors], recipe, edges
    )


def estimate_marker(
    train: np.ndarray, query: np.ndarray, recipe: PcaRecipe, edges: np.ndarray | None = None
) -> np.ndarray:
    """The marker at the query frames, from its intercorrelations with the predictors.

    ``train`` ``(n, m, 3)`` metres holds the marker (point 0) and its ``m - 1``
    predictors at the training frames, ``query`` ``(r, m - 1, 3)`` metres the predictors
    at the frames to estimate. Returns ``(r, 3)`` metres; with ``edges`` ``(2, 3)``, the
    marker measured at the first and last query frame (the gap's edge frames), only the
    ``r - 2`` frames between them, joined to the measured path at both ends.
    """
    rebuilt = _project_rows(train, query, recipe)
    if edges is None:
        return rebuilt
    return rebuilt[1:-1] + edge_join_correction(
        rebuilt[0], rebuilt[-1], edges[0], edges[1], rebuilt.shape[0] - 2
    )


def thinning(n_training: int, recipe: PcaRecipe) -> int:
    """The stride actually used for ``n_training`` candidate training frames: at most
    ``training_stride``, and small enough to keep ``min_training_frames`` of them
    (in a short trial every frame counts)."""
    return max(1, min(recipe.training_stride, n_training // max(recipe.min_training_frames, 1)))


def _window(gap: Gap, window_frames: int | None) -> tuple[int, int]:
    if window_frames is None:
        return 0, gap.n_frames
    return max(gap.start - window_frames, 0), min(gap.stop + window_frames, gap.n_frames)


def usable_predictors(window_measured: np.ndarray, gap: Gap, lo: int) -> np.ndarray:
    """Markers measured throughout the gap and its edge frames, and in most frames
    where the marker is; ``window_measured`` ``(n, n_points)`` is the mask from frame
    ``lo`` on."""
    first = max(gap.start - 1, 0) - lo
    last = min(gap.stop + 1, gap.n_frames) - lo
    in_gap = window_measured[first:last].all(axis=0)
    with_marker = window_measured[window_measured[:, gap.marker]]
    # A predictor missing often would shrink the training set for every other one.
    if with_marker.size:
        mostly_there = with_marker.sum(axis=0) / with_marker.shape[0] >= 0.9
    else:
        mostly_there = in_gap
    chosen = in_gap & mostly_there
    chosen[gap.marker] = False
    return np.flatnonzero(chosen)


def _project_rows(train: np.ndarray, query: np.ndarray, recipe: PcaRecipe) -> np.ndarray:
    """The marker (point 0 of ``train`` ``(n, m, 3)``) at the ``query`` ``(r, m - 1, 3)``
    frames of its predictors; ``(r, 3)`` metres."""
    mean = train.mean(axis=0)
    weights = _marker_weights(train, recipe)[:, None]
    weighted = ((train - mean) * weights).reshape(train.shape[0], -1)
    # Eigenvectors of the small column covariance are the principal axes, at a
    # fraction of the cost of an SVD of the tall training matrix; eigh sorts them by
    # increasing variance, so the retained ones are the last.
    variances, axes = np.linalg.eigh(weighted.T @ weighted)
    kept = _components_kept(variances, recipe.variance_kept, train.shape[0])
    basis = axes[:, axes.shape[1] - kept :]
    target_rows = basis[:3]
    # The marker is unknown in the query frames: its columns stay at the mean (zero),
    # so only the predictors' rows of the basis take part in the scores.
    predictors = ((query - mean[1:]) * weights[1:]).reshape(query.shape[0], -1)
    estimate = (predictors @ basis[3:]) @ target_rows.T
    if recipe.solve_missing:
        # The marker's coordinates that put the whole frame closest to the retained
        # subspace: the one-step projection above, undone of its shrinkage, which is
        # ``I - B B^T`` for the marker's rows ``B`` of the basis. Along an eigenvector of
        # ``B B^T`` with eigenvalue ``s`` the retained components reach the predictors
        # with only ``1 - s`` of their weight. Near ``s = 1`` they are the marker's own
        # motion (all of it when every component is kept, as on a rigid cluster whose
        # local coordinates are noise): the predictors do not determine the marker
        # there, the exact solution divides rounding noise by almost nothing, and a
        # 1e-13 m change of the input moved fills by 1e-5 m. Capping the gain at
        # ``1 / min_resolved`` leaves such a direction near the mean and the others
        # exact, and bounds how much the predictors' noise is amplified.
        overlap, directions = np.linalg.eigh(target_rows @ target_rows.T)
        gain = 1.0 / np.maximum(1.0 - overlap, recipe.min_resolved)
        estimate = (estimate @ directions) * gain @ directions.T
    return estimate / recipe.target_weight + mean[0]


def _marker_weights(train: np.ndarray, recipe: PcaRecipe) -> np.ndarray:
    """Gaussian weight of each predictor's mean distance to the marker; small for it."""
    offset = train[:, 1:] - train[:, :1]
    # The three squares added one by one: numpy's reduction over a length-3 axis costs
    # more than the arithmetic.
    distance = np.sqrt(offset[..., 0] ** 2 + offset[..., 1] ** 2 + offset[..., 2] ** 2).mean(axis=0)
    scale = recipe.distance_scale or float(np.median(distance))
    weights = np.empty(distance.size + 1)
    weights[0] = recipe.target_weight
    np.maximum(np.exp(-0.5 * (distance / scale) ** 2), 1e-6, out=weights[1:])
    return weights


_SMALLEST_NORMAL = np.finfo(float).tiny


def _components_kept(variances: np.ndarray, variance_kept: float, n_rows: int) -> int:
    """How many of the largest of the increasing ``variances`` to keep."""
    descending = np.maximum(variances[::-1], 0.0)
    share = np.cumsum(descending) / max(descending.sum(), _SMALLEST_NORMAL)
    kept = int(np.searchsorted(share, variance_kept) + 1)
    return max(1, min(kept, descending.size, n_rows // 3))


def pca_recipe(
    ctx: FillContext,
    window_s: float | None,
    max_predictors: int | None = None,
    training_rate_hz: float | None = None,
) -> PcaRecipe:
    """The PCA settings at the trial's rate, training on ``window_s`` either side, on
    frames thinned to about ``training_rate_hz`` (None: every frame)."""
    s = ctx.settings.pca
    stride = 1 if training_rate_hz is None else max(1, int(ctx.rate // training_rate_hz))
    window = None if window_s is None else round(window_s * ctx.rate)
    return PcaRecipe(
        variance_kept=s.variance_kept,
        target_weight=s.target_weight,
        distance_scale=s.distance_scale,
        window_frames=window,
        join_edges=s.join_edges,
        max_predictors=max_predictors,
        solve_missing=s.solve_missing,
        training_stride=stride,
    )


def run_pca(ctx: FillContext, gap: Gap, recipe: PcaRecipe) -> GapOutcome:
    """One PCA fill with the given recipe, predictors ranked by distance."""
    nearness = ctx.rigidity.distance_mean[gap.marker]
    values = pca_fill(ctx.positions, ctx.measured, gap, recipe, nearness)
    if values is None:
        reason = "no marker measured throughout the gap, or too few training frames"
        return unfilled(gap, "pca", reason)
    return GapOutcome(gap, values, ORIGIN_PCA, "pca")


def fill_pca(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Principal-component fill (see ``pca_fill``), trained on the trial.

    A gap at a trial end is filled only up to ``edge_max_gap_s`` and without joining.
    """
    s = ctx.settings
    refusal = precheck(ctx, gap, "pca", s.pca.max_gap_s)
    if refusal is not None:
        return refusal
    if not gap.is_interior and gap.length > ctx.seconds_to_frames(s.edge.max_gap_s):
        return unfilled(gap, "pca", REASON_EDGE_TOO_LONG)
    return run_pca(ctx, gap, pca_recipe(ctx, s.pca.window_s))
