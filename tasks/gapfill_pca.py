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

from tasks.gapfill_gaps import Gap
from tasks.gapfill_interp import edge_join_correction

# Fewer training frames than this (or than three per retained component) is no basis
# for a covariance estimate.
_MIN_TRAINING_FRAMES = 20


@dataclass(frozen=True)
class PcaSettings:
    """``variance_kept``: fraction of the weighted variance the retained components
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
    settings: PcaSettings,
    nearness: np.ndarray | None = None,
) -> np.ndarray | None:
    """Fill one gap of ``positions`` ``(n_frames, n_points, 3)`` metres from the others.

    ``measured`` is the ``(n_frames, n_points)`` mask; ``nearness`` the ``(n_points,)``
    mean distance (metres) of every point to the gap's marker, used with
    ``max_predictors``. Returns ``(gap.length, 3)`` metres, or None when no marker is
    measured throughout the gap or too few frames remain for training.
    """
    lo, hi = _window(gap, settings.window_frames)
    window_measured = measured[lo:hi]
    predictors = _predictors(window_measured, gap, lo)
    if settings.max_predictors is not None and nearness is not None:
        order = np.argsort(np.nan_to_num(nearness[predictors], nan=np.inf), kind="stable")
        predictors = np.sort(predictors[order[: settings.max_predictors]])
    if predictors.size == 0:
        return None
    columns = np.r_[gap.marker, predictors]
    training = window_measured[:, columns].all(axis=1)
    stride = thinning(int(np.count_nonzero(training)), settings)
    if stride > 1:
        training &= np.arange(lo, hi) % stride == 0
    if np.count_nonzero(training) < _MIN_TRAINING_FRAMES:
        return None
    window = positions[lo:hi][:, columns]
    join = settings.join_edges and gap.is_interior
    rows = np.arange(gap.start - 1 if join else gap.start, gap.stop + 1 if join else gap.stop)
    rebuilt = _project_rows(window, training, rows - lo, settings)
    if not join:
        return rebuilt
    target = positions[:, gap.marker]
    estimate = rebuilt[1:-1]
    return estimate + edge_join_correction(
        rebuilt[0], rebuilt[-1], target[gap.start - 1], target[gap.stop], gap.length
    )


def thinning(n_training: int, settings: PcaSettings) -> int:
    """The stride actually used for ``n_training`` candidate training frames: at most
    ``training_stride``, and small enough to keep ``min_training_frames`` of them
    (in a short trial every frame counts)."""
    return max(1, min(settings.training_stride, n_training // max(settings.min_training_frames, 1)))


def _window(gap: Gap, window_frames: int | None) -> tuple[int, int]:
    if window_frames is None:
        return 0, gap.n_frames
    return max(gap.start - window_frames, 0), min(gap.stop + window_frames, gap.n_frames)


def _predictors(window_measured: np.ndarray, gap: Gap, lo: int) -> np.ndarray:
    """Markers measured throughout the gap and its edge frames, and in most frames
    where the marker is."""
    first = max(gap.start - 1, 0) - lo
    last = min(gap.stop + 1, gap.n_frames) - lo
    in_gap = window_measured[first:last].all(axis=0)
    with_marker = window_measured[window_measured[:, gap.marker]]
    # A predictor missing often would shrink the training set for every other one.
    mostly_there = with_marker.mean(axis=0) >= 0.9 if with_marker.size else in_gap
    chosen = in_gap & mostly_there
    chosen[gap.marker] = False
    return np.flatnonzero(chosen)


def _project_rows(
    window: np.ndarray, training: np.ndarray, rows: np.ndarray, settings: PcaSettings
) -> np.ndarray:
    """The marker (column block 0) estimated at ``rows`` of ``window`` ``(n, m, 3)``."""
    train = window[training]
    mean = train.mean(axis=0)
    weights = _marker_weights(train, settings)
    column_weights = np.repeat(weights, 3)
    weighted = (train - mean).reshape(train.shape[0], -1) * column_weights
    # Eigenvectors of the small column covariance are the principal axes, at a
    # fraction of the cost of an SVD of the tall training matrix.
    variances, axes = np.linalg.eigh(weighted.T @ weighted)
    variances, axes = np.clip(variances[::-1], 0.0, None), axes[:, ::-1]
    kept = _components_kept(np.sqrt(variances), settings.variance_kept, train.shape[0])
    basis = axes[:, :kept]
    query = (window[rows] - mean).reshape(rows.size, -1) * column_weights
    query[:, :3] = 0.0  # the marker is unknown here: its mean is the neutral value
    scores = query @ basis
    estimate = scores @ basis[:3].T
    if settings.solve_missing:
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
        target_rows = basis[:3]
        overlap, directions = np.linalg.eigh(target_rows @ target_rows.T)
        gain = 1.0 / np.maximum(1.0 - overlap, settings.min_resolved)
        estimate = (estimate @ directions) * gain @ directions.T
    return estimate / column_weights[:3] + mean[0]


def _marker_weights(train: np.ndarray, settings: PcaSettings) -> np.ndarray:
    """Gaussian weight of each predictor's mean distance to the marker; small for it."""
    distance = np.linalg.norm(train[:, 1:] - train[:, :1], axis=2).mean(axis=0)
    scale = settings.distance_scale or float(np.median(distance))
    weights = np.exp(-0.5 * (distance / scale) ** 2)
    return np.r_[settings.target_weight, np.maximum(weights, 1e-6)]


def _components_kept(singular: np.ndarray, variance_kept: float, n_rows: int) -> int:
    share = np.cumsum(singular**2) / max(np.sum(singular**2), np.finfo(float).tiny)
    kept = int(np.searchsorted(share, variance_kept) + 1)
    return max(1, min(kept, singular.size, n_rows // 3))
