"""Rigid-body gap filling from neighbouring markers.

A marker that moves rigidly with some neighbours keeps (nearly) constant coordinates in a
coordinate frame built from those neighbours. Two ways to build that frame per video
frame are offered: from exactly three neighbours (the dummy-marker method of the
project's founding paper) and by a weighted least-squares rigid fit (Kabsch) over more
neighbours. The missing marker's local coordinates are taken from the measured frames
next to the gap, carried across the gap in the local frame, and mapped back to the lab
frame. All positions are metres in the lab frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from tasks.gapfill_gaps import Gap, ramps
from tasks.gapfill_interp import hermite_segment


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
    # Each pair once, from its lower-numbered point: the statistics are symmetric.
    for point in range(n_points - 1):
        offsets = sample[:, point + 1 :] - sample[:, point : point + 1]
        distances = np.sqrt(np.einsum("fpd,fpd->fp", offsets, offsets))
        seen = ~np.isnan(distances)
        shared = seen.sum(axis=0)
        enough = shared >= min_shared_frames
        if not enough.any():
            continue
        # nanmean and nanstd, two-pass, without their per-call overhead
        zeroed = np.where(seen, distances, 0.0)
        mean = zeroed.sum(axis=0)[enough] / shared[enough]
        spread = np.where(seen[:, enough], distances[:, enough] - mean, 0.0)
        others = point + 1 + np.flatnonzero(enough)
        distance_mean[point, others] = distance_mean[others, point] = mean
        distance_std[point, others] = distance_std[others, point] = np.sqrt(
            (spread**2).sum(axis=0) / shared[enough]
        )
    # A point is at distance 0 from itself wherever it is seen often enough.
    self_seen = (~np.isnan(sample).any(axis=2)).sum(axis=0) >= min_shared_frames
    distance_mean[np.flatnonzero(self_seen), np.flatnonzero(self_seen)] = 0.0
    np.fill_diagonal(distance_std, np.inf)
    return Rigidity(distance_std, distance_mean)


def _even_subsample(positions: np.ndarray, max_frames: int) -> np.ndarray:
    step = max(1, int(np.ceil(positions.shape[0] / max(max_frames, 1))))
    return positions[::step]


def support_frames(gap: Gap) -> slice:
    """The gap's frames plus the measured frame on each side that exists."""
    return slice(max(gap.start - 1, 0), min(gap.stop + 1, gap.n_frames))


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
    visible = measured[support_frames(gap)].all(axis=0)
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
        heights = 2.0 * np.sqrt(np.clip(area_sq, 0.0, None)) / np.maximum(np.maximum(ab, bc), ac)
    return np.where(np.isnan(heights), 0.0, heights)


def triad_frames(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal frames built from three markers, one per video frame.

    ``neighbours`` is ``(n, 3, 3)``: n video frames, three markers, xyz metres. The
    origin is the first marker, x points to the second, z is normal to the plane of the
    three. Returns rotations ``(n, 3, 3)`` (columns are the local axes in the lab
    frame) and origins ``(n, 3)``, so that ``lab = R @ local + origin``.
    """
    origin = neighbours[:, 0]
    x_axis = _unit(neighbours[:, 1] - origin)
    z_axis = _unit(np.cross(x_axis, neighbours[:, 2] - origin))
    y_axis = np.cross(z_axis, x_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=2), origin


def kabsch_frames(
    neighbours: np.ndarray, weights: np.ndarray, template: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transforms taking ``template`` onto each frame.

    ``neighbours`` ``(n, k, 3)`` metres, ``weights`` ``(k,)`` non-negative,
    ``template`` ``(k, 3)`` the same markers in one pose. Returns rotations ``(n, 3, 3)``
    and origins ``(n, 3)`` (the weighted centroid of each frame) with
    ``lab = R @ (template_point - template_centroid) + origin`` in the least-squares
    sense; a local coordinate is therefore relative to the template's centroid.
    """
    share = weights / weights.sum()
    template_centroid = share @ template
    centroids = share @ neighbours
    template_centred = (template - template_centroid) * share[:, None]
    centred = neighbours - centroids[:, None, :]
    covariance = template_centred.T @ centred
    return best_rotations(covariance), centroids


def best_rotations(covariance: np.ndarray) -> np.ndarray:
    """Rotations ``(n, 3, 3)`` maximising ``trace(R @ H)`` for each ``H`` in ``(n, 3, 3)``.

    From the SVD ``H = U S V^T``: ``R = V U^T``, with the last axis of ``V`` flipped where
    that would otherwise be a reflection. For many matrices at once the same rotation
    is found as the polar factor of ``H^T`` by Newton's iteration, several times faster
    than numpy's one-matrix-at-a-time SVD; matrices where that does not apply (a
    reflection would fit better, or the fit is degenerate) or does not converge get
    the SVD.
    """
    if covariance.shape[0] < _POLAR_MIN_BATCH:
        return _svd_rotations(covariance)
    rotations, converged = _polar_rotations(covariance)
    if not converged.all():
        rotations[~converged] = _svd_rotations(covariance[~converged])
    return rotations


# Below this many matrices the per-call cost of the elementwise iteration exceeds the SVD's.
_POLAR_MIN_BATCH = 200


def _svd_rotations(covariance: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(covariance)
    v = np.swapaxes(vt, 1, 2)
    flip = np.linalg.det(v @ np.swapaxes(u, 1, 2)) < 0
    v[flip, :, 2] *= -1.0
    return v @ np.swapaxes(u, 1, 2)


def _polar_rotations(covariance: np.ndarray, max_iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal polar factors of ``H^T`` ``(n, 3, 3)`` and where they are the answer.

    Newton's iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling ``g``
    (Higham 1986); it keeps the sign of ``det X``, so only ``det H > 0`` yields the
    proper rotation the SVD would give.
    """
    norm = np.sqrt(np.einsum("nij,nij->n", covariance, covariance))
    x = np.swapaxes(covariance, 1, 2) / np.where(norm > 0, norm, 1.0)[:, None, None]
    usable = _determinants(x) > 1e-9
    x[~usable] = np.eye(3)
    change = np.full(x.shape[0], np.inf)
    for _ in range(max_iterations):
        cofactors = _cofactors(x)
        det = np.einsum("ij,ij->i", x[:, 0], cofactors[:, 0])
        scale = np.abs(det) ** (-1.0 / 3.0)
        step = 0.5 * (scale[:, None, None] * x + cofactors / (scale * det)[:, None, None])
        change = np.abs(step - x).max(axis=(1, 2))
        x = step
        if change.max() < 1e-14:
            break
    return x, usable & (change < 1e-12)


def _cofactors(x: np.ndarray) -> np.ndarray:
    """Cofactor matrices ``(n, 3, 3)``: row ``i`` is the cross product of the other two
    rows, so that ``X^-T = C / det X``."""
    # Gathered from the transposed, flattened matrices, one contiguous row per entry,
    # not by two fancy indexings per factor; built column-major per matrix so the
    # result has the strides the fancy indexing gave, and the einsum reductions over it
    # add in the same order.
    rows = np.ascontiguousarray(x.reshape(x.shape[0], 9).T)
    take = _COFACTOR_TAKE
    products = rows[take[0]] * rows[take[1]] - rows[take[2]] * rows[take[3]]
    return products.reshape(3, 3, x.shape[0]).transpose(2, 1, 0)


def _cofactor_take() -> np.ndarray:
    """Flat indices into a 3x3 matrix of the four factors of each cofactor entry,
    entries in column-major order."""
    shift_a, shift_b = np.array([1, 2, 0]), np.array([2, 0, 1])
    row, col = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    row, col = row.T.ravel(), col.T.ravel()

    def flat(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return 3 * rows[row] + cols[col]

    return np.stack([
        flat(shift_a, shift_a), flat(shift_b, shift_b), flat(shift_a, shift_b), flat(shift_b, shift_a)
    ])


_COFACTOR_TAKE = _cofactor_take()


def _determinants(x: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x[:, 0], _cofactors(x)[:, 0])


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def to_local(rotations: np.ndarray, origins: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Lab points ``(n, 3)`` into each frame's local coordinates ``(n, 3)``."""
    # einsum, not a stacked matmul: numpy's matmul over many 3x3 stacks is far slower.
    return np.einsum("ni,nij->nj", points - origins, rotations)


def to_lab(rotations: np.ndarray, origins: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Local coordinates ``(n, 3)`` back into the lab frame ``(n, 3)``."""
    return np.einsum("nij,nj->ni", rotations, local) + origins


def carry_local(
    local_before: np.ndarray | None,
    local_after: np.ndarray | None,
    slope_before: np.ndarray | None,
    slope_after: np.ndarray | None,
    length: int,
) -> np.ndarray:
    """Local coordinates ``(length, 3)`` across a gap from its edge values.

    ``local_before`` / ``local_after`` are the marker's local coordinates ``(3,)`` at
    the measured frames just before and after the gap (None at a trial end, where the
    one known value is held). With slopes (local velocity, metres per frame, ``(3,)``)
    the path is a cubic Hermite curve, so it meets the measured path with matching
    velocity; without, a straight line.
    """
    if local_before is None or local_after is None:
        held = local_after if local_before is None else local_before
        return np.repeat(held[None, :], length, axis=0)
    return hermite_segment(local_before, local_after, slope_before, slope_after, length)


@dataclass(frozen=True)
class RigidSettings:
    """How a rigid fill builds its frames and carries the local coordinates.

    ``frame_kind`` is ``"triad"`` (three neighbours) or ``"kabsch"`` (weighted fit);
    ``carry`` is ``"hermite"`` (both edges, matching velocity), ``"linear"`` (both
    edges) or ``"one_edge"`` (the coordinates at the frame before the gap held through
    it, as a plain dummy marker); ``slope_frames`` is how many measured frames estimate
    the local velocity at each edge; ``slope_decay_frames`` fades the velocity terms
    for long gaps (weight ``exp(-length / slope_decay_frames)``), where a velocity seen
    at the edge says little about the middle of the gap.
    """

    frame_kind: str = "kabsch"
    carry: str = "hermite"
    slope_frames: int = 1
    slope_decay_frames: float = np.inf


def rigid_fill(
    positions: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    neighbours: np.ndarray,
    weights: np.ndarray,
    settings: RigidSettings,
) -> np.ndarray:
    """Fill one gap from neighbours that are measured throughout it and at its edges.

    ``positions`` ``(n_frames, n_points, 3)`` metres; ``measured`` ``(n_frames,
    n_points)`` bool; ``neighbours`` point indices (three for a triad); ``weights`` one
    per neighbour for the Kabsch fit. Returns ``(gap.length, 3)`` metres, lab frame.
    """
    lo = max(gap.start - 1 - settings.slope_frames, 0)
    hi = min(gap.stop + 1 + settings.slope_frames, gap.n_frames)
    window = positions[lo:hi]
    rotations, origins = _cluster_frames(window[:, neighbours], weights, settings, gap, lo)
    target = window[:, gap.marker]
    usable = measured[lo:hi][:, neighbours].all(axis=1) & measured[lo:hi, gap.marker]
    local = np.full_like(target, np.nan)
    local[usable] = to_local(rotations[usable], origins[usable], target[usable])
    before_index = gap.start - 1 - lo
    after_index = gap.stop - lo
    local_before = local[before_index] if gap.start > 0 else None
    local_after = local[after_index] if gap.stop < gap.n_frames else None
    if settings.carry == "one_edge" and local_before is not None:
        local_after = None
    slopes = (None, None)
    if settings.carry == "hermite":
        fade = np.exp(-gap.length / settings.slope_decay_frames)
        slopes = (
            _faded(_edge_slope(local, before_index, -1, settings.slope_frames), fade),
            _faded(_edge_slope(local, after_index, +1, settings.slope_frames), fade),
        )
    carried = carry_local(local_before, local_after, slopes[0], slopes[1], gap.length)
    inside = slice(gap.start - lo, gap.stop - lo)
    return to_lab(rotations[inside], origins[inside], carried)


def _cluster_frames(
    neighbour_window: np.ndarray,
    weights: np.ndarray,
    settings: RigidSettings,
    gap: Gap,
    window_start: int,
) -> tuple[np.ndarray, np.ndarray]:
    # Frames that lack a neighbour get NaN axes; they are outside the gap by
    # construction and simply drop out of the local-coordinate estimates.
    if settings.frame_kind == "triad":
        return triad_frames(neighbour_window)
    edge = gap.start - 1 if gap.start > 0 else gap.stop
    template = neighbour_window[edge - window_start]
    filled = np.nan_to_num(neighbour_window, nan=0.0)
    rotations, origins = kabsch_frames(filled, weights, template)
    missing = np.isnan(neighbour_window).any(axis=(1, 2))
    rotations[missing] = np.nan
    origins[missing] = np.nan
    return rotations, origins


def _faded(slope: np.ndarray | None, fade: float) -> np.ndarray | None:
    return None if slope is None else slope * fade


def _edge_slope(local: np.ndarray, edge_index: int, outward: int, n_frames: int) -> np.ndarray | None:
    """Local velocity (metres per frame) at a gap edge from measured frames beyond it."""
    if edge_index < 0 or edge_index >= local.shape[0] or np.isnan(local[edge_index]).any():
        return None
    for reach in range(n_frames, 0, -1):
        far = edge_index + outward * reach
        if 0 <= far < local.shape[0] and not np.isnan(local[far]).any():
            return (local[edge_index] - local[far]) / (-outward * reach)
    return None


def rigid_fill_many(
    positions: np.ndarray,
    measured: np.ndarray,
    gaps: list[Gap],
    neighbours: list[np.ndarray],
    weights: list[np.ndarray],
    settings: RigidSettings,
    at: list[np.ndarray] | None = None,
) -> list[np.ndarray]:
    """``rigid_fill`` for many interior gaps at once.

    The same result as one ``rigid_fill`` per gap, in one batch of rigid fits over
    every gap's frames: a trial has hundreds of gaps of a few dozen frames, where
    per-gap array overheads would cost more than the arithmetic. ``neighbours[i]`` and
    ``weights[i]`` are gap ``i``'s (at most six, at least three; exactly three, in
    order, for a ``"triad"`` frame). Interior gaps and the ``"hermite"`` or
    ``"linear"`` carry only. ``at[i]``, when given, are the only positions in gap
    ``i`` (0 is its first frame, ascending) where the fill is wanted: the fits of the
    other frames are then skipped. Returns one ``(gap.length, 3)`` array per gap
    (``(at[i].size, 3)`` with ``at``), metres, lab frame.
    """
    if not gaps:
        return []
    n_frames = positions.shape[0]
    width = max(len(n) for n in neighbours)
    reach = settings.slope_frames
    starts = np.array([g.start for g in gaps])
    stops = np.array([g.stop for g in gaps])
    lo = np.maximum(starts - 1 - reach, 0)
    hi = np.minimum(stops + 1 + reach, n_frames)
    lengths = stops - starts
    if at is None:
        counts, wanted = lengths, ramps(lengths)
    else:
        counts, wanted = np.array([a.size for a in at]), np.concatenate(at)
    # Each gap's frames: the edge and slope frames before it, the wanted frames inside,
    # the edge and slope frames after it.
    n_before, n_after = starts - lo, hi - stops
    sizes = n_before + counts + n_after
    owner = np.repeat(np.arange(len(gaps)), sizes)
    offsets = np.r_[0, np.cumsum(sizes)[:-1]]
    frame = np.empty(sizes.sum(), dtype=np.int64)
    for first, count, values in (
        (offsets, n_before, np.repeat(lo, n_before) + ramps(n_before)),
        (offsets + n_before, counts, np.repeat(starts, counts) + wanted),
        (offsets + n_before + counts, n_after, np.repeat(stops, n_after) + ramps(n_after)),
    ):
        frame[np.repeat(first, count) + ramps(count)] = values
    # Pad every cluster to the same width with copies of its first neighbour at zero
    # weight: they change neither the centroid nor the fit.
    index = np.empty((len(gaps), width), dtype=np.int64)
    share = np.zeros((len(gaps), width))
    for i, (n, w) in enumerate(zip(neighbours, weights, strict=True)):
        index[i] = n[0]
        index[i, : len(n)] = n
        share[i, : len(w)] = w / w.sum()
    marker = np.array([g.marker for g in gaps])
    edge = np.array([g.start - 1 for g in gaps])
    cluster = positions[frame[:, None], index[owner]]
    seen = measured[frame[:, None], index[owner]].all(axis=1)
    if settings.frame_kind == "triad":
        # Frames without a neighbour get NaN axes, as in rigid_fill, and drop out.
        rotations, centroids = triad_frames(cluster)
    else:
        rotations, centroids = _kabsch_many(positions, cluster, index, share, owner, edge)
    target = positions[frame, marker[owner]]
    usable = seen & measured[frame, marker[owner]]
    local = np.full((frame.size, 3), np.nan)
    local[usable] = to_local(rotations[usable], centroids[usable], target[usable])
    before = offsets + edge - lo
    after = before + 1 + counts
    local_before, local_after = local[before], local[after]
    slope_before = slope_after = None
    if settings.carry == "hermite":
        fade = np.exp(-lengths / settings.slope_decay_frames)[:, None]
        slope_before = _edge_slopes(local, before, offsets, sizes, -1, reach) * fade
        slope_after = _edge_slopes(local, after, offsets, sizes, +1, reach) * fade
    carried = _hermite_many(local_before, local_after, slope_before, slope_after, lengths, counts, wanted + 1)
    inside = np.repeat(before + 1, counts) + ramps(counts)
    values = to_lab(rotations[inside], centroids[inside], carried)
    return np.split(values, np.cumsum(counts)[:-1])


def _kabsch_many(
    positions: np.ndarray,
    cluster: np.ndarray,
    index: np.ndarray,
    share: np.ndarray,
    owner: np.ndarray,
    edge: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``rigid_fill_many``'s weighted Kabsch frames: rotations ``(n, 3, 3)`` and
    centroids ``(n, 3)`` of every frame's ``cluster`` ``(n, width, 3)`` metres, the
    templates at each gap's frame ``edge``."""
    cluster = np.nan_to_num(cluster, nan=0.0)
    template = positions[edge[:, None], index]
    centroids = np.einsum("nk,nkd->nd", share[owner], cluster)
    template_centred = (template - np.einsum("gk,gkd->gd", share, template)[:, None, :]) * share[:, :, None]
    covariance = np.einsum("nki,nkj->nij", template_centred[owner], cluster - centroids[:, None, :])
    return best_rotations(covariance), centroids


def _edge_slopes(
    local: np.ndarray, edge: np.ndarray, offsets: np.ndarray, sizes: np.ndarray, outward: int, reach: int
) -> np.ndarray:
    """``_edge_slope`` for many edges at once: ``(n_gaps, 3)``, NaN where none."""
    slopes = np.full((edge.size, 3), np.nan)
    for step in range(1, reach + 1):
        far = edge + outward * step
        inside = (far >= offsets) & (far < offsets + sizes)
        candidate = np.full((edge.size, 3), np.nan)
        candidate[inside] = (local[edge[inside]] - local[far[inside]]) / (-outward * step)
        # _edge_slope takes the farthest measured frame within reach.
        slopes = np.where(np.isnan(candidate).any(axis=1)[:, None], slopes, candidate)
    return slopes


def _hermite_many(
    before: np.ndarray,
    after: np.ndarray,
    slope_before: np.ndarray | None,
    slope_after: np.ndarray | None,
    lengths: np.ndarray,
    counts: np.ndarray,
    position: np.ndarray,
) -> np.ndarray:
    """``hermite_segment`` for many gaps at ``counts[i]`` positions each (``position``,
    1 for a gap's first frame, gap after gap): ``(sum(counts), 3)``; a gap with a NaN
    slope gets the straight line."""
    owner = np.repeat(np.arange(lengths.size), counts)
    span = (lengths + 1)[owner][:, None].astype(float)
    fraction = position[:, None] / span
    line = before[owner] + fraction * (after - before)[owner]
    if slope_before is None or slope_after is None:
        return line
    h10 = fraction**3 - 2 * fraction**2 + fraction
    h11 = fraction**3 - fraction**2
    chord = (after - before)[owner] / span
    curve = line + span * (h10 * (slope_before[owner] - chord) + h11 * (slope_after[owner] - chord))
    straight = np.isnan(slope_before).any(axis=1) | np.isnan(slope_after).any(axis=1)
    return np.where(straight[owner][:, None], line, curve)
