"""Which markers move rigidly with which: the neighbours the rigid fills hold a marker in.

A marker that moves rigidly with some neighbours keeps (nearly) constant distances to
them. The statistics of every pair's distance over the trial (and the static reference)
rank a gap's neighbours; the rigid fills (``rigid3``, ``rigid_ls``, ``rigid_pca``) and the
combined filler's error floor choose from that ranking. Positions are metres, lab frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations
from typing import TYPE_CHECKING

import numpy as np

from tasks.gapfill.gaps import Gap, missing_mask
from tasks.gapfill.outcome import (
    REASON_EDGE_LOOSE,
    REASON_EDGE_TOO_LONG,
    REASON_FEW_NEIGHBOURS,
    GapOutcome,
    precheck,
    unfilled,
)
from tasks.gapfill.settings import RigidSettings

if TYPE_CHECKING:
    from tasks.gapfill.context import FillContext


@dataclass(frozen=True)
class Rigidity:
    """How rigidly each pair of points moves together over the trial (and reference).

    ``distance_std`` and ``distance_mean`` are ``(n_points, n_points)`` metres: the
    standard deviation and mean of the distance between two points over the frames
    where both are measured; ``inf`` / NaN where they share too few frames.
    ``triplets`` remembers ``choose_triplet`` answers, which depend only on these
    statistics and are asked for again and again by a trial's gaps.
    """

    distance_std: np.ndarray
    distance_mean: np.ndarray
    triplets: dict = field(default_factory=dict, compare=False, repr=False)


def pairwise_rigidity(
    positions: np.ndarray,
    reference: np.ndarray | None,
    *,
    max_frames: int = 400,
    min_shared_frames: int = 10,
) -> Rigidity:
    """Pairwise distance statistics from the trial, pooled with the reference trial.

    ``positions`` ``(n_frames, n_points, 3)`` and ``reference`` ``(n_ref_frames,
    n_points, 3)``, metres, NaN where missing. Frames are subsampled evenly to at most
    ``max_frames`` (and a quarter of that from the reference) to bound the cost; a static
    reference adds one more pose, so a distance that differs between standing and
    dancing counts against rigidity.
    """
    sample = _even_subsample(positions, max_frames)
    if reference is not None and reference.shape[0] > 0:
        sample = np.concatenate([sample, _even_subsample(reference, max_frames // 4)])
    n_points = sample.shape[1]
    distance_std = np.full((n_points, n_points), np.inf)
    distance_mean = np.full((n_points, n_points), np.nan)
    # The statistics keep the last bits they had when computed on the (frames, points,
    # xyz) array as laid out in memory, where numpy's einsum and sums add in orders that
    # follow the layout: the three squares x and z then y where xyz is the innermost
    # axis (else x, y, z), and the distances over frames one after the other where
    # frames are outer to points (else pairwise). A trial's neighbours stay as they were.
    magnitude = np.abs(sample.strides)
    xyz_innermost = magnitude[2] < min(magnitude[0], magnitude[1])
    frames_innermost = magnitude[0] < magnitude[1]
    second, third = (2, 1) if xyz_innermost else (1, 2)
    # (xyz, points, frames): a point's offsets to all later ones, and every pair's sums
    # over frames, then run along contiguous rows.
    by_axis = np.ascontiguousarray(sample.transpose(2, 1, 0))
    # Room for the first point's pairs, reused by every later point's fewer ones.
    squares_room = np.empty((3, max(n_points - 1, 0), sample.shape[0]))
    distances_room = np.empty(squares_room.shape[1:])
    unseen_room = np.empty(squares_room.shape[1:], dtype=bool)
    # Each pair once, from its lower-numbered point: the statistics are symmetric.
    for point in range(n_points - 1):
        squares = squares_room[:, : n_points - 1 - point]
        np.subtract(by_axis[:, point + 1 :], by_axis[:, point : point + 1], out=squares)
        np.multiply(squares, squares, out=squares)
        distances = distances_room[: n_points - 1 - point]
        np.add(squares[0], squares[second], out=distances)
        np.add(distances, squares[third], out=distances)
        np.sqrt(distances, out=distances)
        unseen = np.isnan(distances, out=unseen_room[: n_points - 1 - point])
        shared = sample.shape[0] - unseen.sum(axis=1)
        enough = shared >= min_shared_frames
        if not enough.any():
            continue
        # nanmean and nanstd, two-pass, in place. A row's sum is pairwise; frame after
        # frame is the sum down the columns of a (frames, pairs) copy. The spreads were
        # always summed pairwise.
        np.copyto(distances, 0.0, where=unseen)
        totals = distances.sum(axis=1) if frames_innermost else np.ascontiguousarray(distances.T).sum(axis=0)
        if not enough.all():
            distances, unseen, totals, shared = distances[enough], unseen[enough], totals[enough], shared[enough]
        mean = totals / shared
        np.subtract(distances, mean[:, None], out=distances)
        np.copyto(distances, 0.0, where=unseen)
        np.multiply(distances, distances, out=distances)
        others = point + 1 + np.flatnonzero(enough)
        distance_mean[point, others] = distance_mean[others, point] = mean
        distance_std[point, others] = distance_std[others, point] = np.sqrt(distances.sum(axis=1) / shared)
    # A point is at distance 0 from itself wherever it is seen often enough.
    self_seen = (~missing_mask(sample)).sum(axis=0) >= min_shared_frames
    distance_mean[np.flatnonzero(self_seen), np.flatnonzero(self_seen)] = 0.0
    np.fill_diagonal(distance_std, np.inf)
    return Rigidity(distance_std, distance_mean)


def _even_subsample(positions: np.ndarray, max_frames: int) -> np.ndarray:
    step = max(1, int(np.ceil(positions.shape[0] / max(max_frames, 1))))
    return positions[::step]


def usable_neighbours(
    measured: np.ndarray,
    rigidity: Rigidity,
    gap: Gap,
    *,
    max_distance_std: float,
) -> np.ndarray:
    """Neighbours measured throughout the gap and its edge frames, most rigid first.

    ``measured`` is the boolean ``(n_frames, n_points)`` mask of measured samples.
    A neighbour whose distance to the gap's marker varies by more than
    ``max_distance_std`` metres (standard deviation) is not usable.
    """
    visible = measured[gap.with_edge_frames].all(axis=0)
    visible[gap.marker] = False
    spread = rigidity.distance_std[gap.marker]
    candidates = np.flatnonzero(visible & (spread <= max_distance_std))
    return candidates[np.argsort(spread[candidates], kind="stable")]


def choose_triplet(
    candidates: np.ndarray,
    rigidity: Rigidity,
    marker: int,
    *,
    pool_size: int = 6,
    min_triangle_height: float = 0.01,
) -> tuple[int, int, int] | None:
    """The three candidates that move most rigidly with ``marker`` and with each other.

    Among the ``pool_size`` most rigid candidates, picks the triplet with the smallest
    sum of distance standard deviations over all six pairs (marker-neighbour and
    neighbour-neighbour), skipping near-collinear triplets whose triangle is lower than
    ``min_triangle_height`` metres (their frame would be ill-defined). None when no
    triplet qualifies.
    """
    pool = candidates[:pool_size]
    if pool.size < 3:
        return None
    key = (marker, np.asarray(pool, dtype=np.int64).tobytes(), min_triangle_height)
    if key not in rigidity.triplets:
        rigidity.triplets[key] = _best_triplet(pool, rigidity, marker, min_triangle_height)
    return rigidity.triplets[key]


def _best_triplet(
    pool: np.ndarray, rigidity: Rigidity, marker: int, min_triangle_height: float
) -> tuple[int, int, int] | None:
    trios = _trios(pool.size)
    a, b, c = pool[trios[:, 0]], pool[trios[:, 1]], pool[trios[:, 2]]
    spread = rigidity.distance_std
    score = (
        spread[marker, a] + spread[marker, b] + spread[marker, c]
        + spread[a, b] + spread[b, c] + spread[a, c]
    )
    mean = rigidity.distance_mean
    height = _triangle_heights(mean[a, b], mean[b, c], mean[a, c])
    score = np.where((height >= min_triangle_height) & np.isfinite(score), score, np.inf)
    best = int(np.argmin(score))
    if not np.isfinite(score[best]):
        return None
    return int(a[best]), int(b[best]), int(c[best])


_TRIOS: dict[int, np.ndarray] = {}


def _trios(size: int) -> np.ndarray:
    """Every choice of three of ``size`` indices, ``(n, 3)``."""
    if size not in _TRIOS:
        _TRIOS[size] = np.array(list(combinations(range(size), 3)))
    return _TRIOS[size]


def _triangle_heights(ab: np.ndarray, bc: np.ndarray, ac: np.ndarray) -> np.ndarray:
    """Smallest height (metres) of triangles given their side lengths (Heron)."""
    half = (ab + bc + ac) / 2.0
    area_sq = half * (half - ab) * (half - bc) * (half - ac)
    with np.errstate(invalid="ignore"):
        heights = 2.0 * np.sqrt(np.maximum(area_sq, 0.0)) / np.maximum(np.maximum(ab, bc), ac)
    return np.where(np.isnan(heights), 0.0, heights)


def rigidity_weights(rigidity: Rigidity, marker: int, neighbours: np.ndarray) -> np.ndarray:
    """Least-squares weights: inverse variance of each neighbour's distance to ``marker``.

    A floor of 1 mm on the standard deviation keeps one near-perfect neighbour from
    taking all the weight.
    """
    spread = rigidity.distance_std[marker, neighbours]
    return 1.0 / (spread**2 + 1e-3**2)


def rigid_neighbours(ctx: FillContext, gap: Gap, max_std: float) -> np.ndarray:
    """``usable_neighbours`` of a gap, most rigid first, remembered in the context:
    every candidate method of a gap asks for them."""
    key = (gap.marker, gap.start, gap.stop, max_std)
    if key not in ctx.neighbours:
        ctx.neighbours[key] = usable_neighbours(
            ctx.measured, ctx.rigidity, gap, max_distance_std=max_std
        )
    return ctx.neighbours[key]


def rigid_candidates(ctx: FillContext, gap: Gap, method: str) -> np.ndarray | GapOutcome:
    """Usable neighbours for a rigid fill, or the outcome that refuses the gap."""
    s = ctx.settings
    refusal = precheck(ctx, gap, method, s.rigid.max_gap_s)
    if refusal is not None:
        return refusal
    max_std = s.rigid.max_distance_std_m
    if not gap.is_interior:
        if gap.length > ctx.seconds_to_frames(s.edge.max_gap_s):
            return unfilled(gap, method, REASON_EDGE_TOO_LONG)
        max_std = min(max_std, s.edge.max_distance_std_m)
    candidates = rigid_neighbours(ctx, gap, max_std)
    if candidates.size < 3:
        reason = REASON_FEW_NEIGHBOURS if gap.is_interior else REASON_EDGE_LOOSE
        return unfilled(gap, method, reason)
    return candidates


def distance_spread(positions: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """How rigidly each pair of points moves together: ``(n_points, n_points)`` metres,
    the standard deviation of their distance over the trial's frames where both are
    measured, pooled with ``reference``; ``inf`` where they share too few frames.

    ``positions`` ``(n_frames, n_points, 3)`` and ``reference`` ``(n_ref_frames,
    n_points, 3)`` metres, NaN where missing. The statistic the rigid fills rank
    neighbours by (see ``pairwise_rigidity``).
    """
    return pairwise_rigidity(positions, reference).distance_std


def rigid_triplets(
    positions: np.ndarray,
    measured: np.ndarray,
    gaps: list[Gap],
    *,
    reference: np.ndarray | None = None,
    max_distance_std_m: float = RigidSettings().max_distance_std_m,
) -> list[tuple[int, int, int] | None]:
    """For each gap, the three neighbours the dummy-marker rule (``rigid3``) would hold
    its marker in, or None where no three qualify.

    The rule's choice of neighbours only, without the limits on the gap's length and
    at the trial's ends: among the neighbours measured throughout the gap and its edge
    frames whose distance to the marker varied by at most ``max_distance_std_m``
    (metres, the rigid fills' default) over ``positions`` ``(n_frames, n_points, 3)``
    metres (pooled with ``reference``), the most mutually rigid triplet that spans a
    plane. ``measured`` is the boolean ``(n_frames, n_points)`` mask; ``gaps`` as
    ``find_gaps`` gives them.
    """
    rigidity = pairwise_rigidity(positions, reference)
    return [
        choose_triplet(
            usable_neighbours(measured, rigidity, gap, max_distance_std=max_distance_std_m),
            rigidity,
            gap.marker,
        )
        for gap in gaps
    ]
