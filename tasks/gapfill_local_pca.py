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
from tasks.gapfill_pca import PcaSettings, pca_fill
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
    window = positions[lo:hi]
    window_measured = measured[lo:hi]
    cluster_seen = window_measured[:, neighbours].all(axis=1)
    template = window[gap.start - 1 - lo, neighbours]
    rotations, origins = kabsch_frames(
        np.nan_to_num(window[:, neighbours]), weights, template
    )
    local = np.einsum("nji,npj->npi", rotations, window - origins[:, None, :])
    local_measured = window_measured & cluster_seen[:, None]
    local[~local_measured] = np.nan
    local_gap = Gap(gap.marker, gap.start - lo, gap.stop - lo, hi - lo)
    estimate = pca_fill(
        local, local_measured, local_gap, replace(settings, window_frames=None), nearness
    )
    if estimate is None:
        return None
    inside = slice(gap.start - lo, gap.stop - lo)
    return to_lab(rotations[inside], origins[inside], estimate)
