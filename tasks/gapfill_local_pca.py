"""Marker intercorrelations in a moving local frame: the rigid fit and PCA together.

Over a long gap a marker drifts in the frame of its rigid neighbours (skin slides, and a
neighbour on the next segment turns with the joint). That drift follows the posture,
and the posture shows in where the other markers sit in the same frame. So the whole
window around the gap is expressed in the neighbours' least-squares frame (lab-frame
motion of the cluster removed), the marker's local path is predicted from the others by
the principal-component fill, and the result is mapped back to the lab frame.
Positions are metres.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tasks.gapfill_gaps import Gap
from tasks.gapfill_pca import PcaSettings, pca_fill, thinning
from tasks.gapfill_rigid import kabsch_frames, to_lab


def local_pca_fill(
    positions: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    neighbours: np.ndarray,
    weights: np.ndarray,
    settings: PcaSettings,
    nearness: np.ndarray,
) -> np.ndarray | None:
    """Fill one interior gap from neighbours' frame plus PCA of local coordinates.

    ``positions`` ``(n_frames, n_points, 3)`` metres, ``measured`` ``(n_frames,
    n_points)``; ``neighbours`` indices measured throughout the gap and its edges, with
    Kabsch ``weights``; ``settings.window_frames`` bounds the training window;
    ``nearness`` ``(n_points,)`` metres ranks predictors. Returns ``(gap.length, 3)``
    metres, lab frame, or None when the PCA has too little to learn from.
    """
    reach = settings.window_frames if settings.window_frames is not None else gap.n_frames
    lo, hi = max(gap.start - reach, 0), min(gap.stop + reach, gap.n_frames)
    # Only the training frames and the gap with its edge frames are needed in the local
    # frame; the gap's run stays contiguous so it is still one gap there.
    columns = _columns(measured, gap, neighbours, nearness, settings.max_predictors)
    frames = np.arange(lo, hi)
    n_training = int(np.count_nonzero(measured[lo:hi][:, columns].all(axis=1)))
    keep = (frames % thinning(n_training, settings) == 0) | (
        (frames >= gap.start - 1) & (frames <= gap.stop)
    )
    frames = frames[keep]
    window = positions[frames[:, None], columns]
    window_measured = measured[frames[:, None], columns]
    cluster = np.arange(1, 1 + neighbours.size)
    cluster_seen = window_measured[:, cluster].all(axis=1)
    first = int(np.searchsorted(frames, gap.start))
    local_measured = window_measured & cluster_seen[:, None]
    # The PCA reads local coordinates only where the marker is measured (its training
    # frames) and in the gap with its edge frames; the other frames keep their mask,
    # which chooses the predictors, but need no rigid fit. The cluster is measured in
    # every used frame (the neighbours span the gap and its edges).
    used = local_measured[:, 0].copy()
    used[first - 1 : first + gap.length + 1] = True
    template = window[first - 1, cluster]
    rotations, origins = kabsch_frames(window[used][:, cluster], weights, template)
    local = np.full(window.shape, np.nan)
    # local[n, p, :] = R[n].T @ (x[n, p] - o[n]), as one batched product
    local[used] = np.einsum("npi,nij->npj", window[used] - origins[:, None, :], rotations)
    local[~local_measured] = np.nan
    local_gap = Gap(0, first, first + gap.length, frames.size)
    estimate = pca_fill(
        local,
        local_measured,
        local_gap,
        replace(settings, window_frames=None, max_predictors=None, training_stride=1),
    )
    if estimate is None:
        return None
    # The gap's rows among the fitted ones: every used row before it, then the gap.
    before = int(np.count_nonzero(used[:first]))
    inside = slice(before, before + gap.length)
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
    order = np.argsort(np.nan_to_num(nearness[others], nan=np.inf), kind="stable")
    if max_predictors is not None:
        order = order[: max(max_predictors - neighbours.size, 0)]
    return np.r_[gap.marker, neighbours, others[order]]
