"""The rigid fills: ``rigid3``, the founding paper's dummy marker, and ``rigid_ls``.

A marker that moves rigidly with some neighbours keeps (nearly) constant coordinates in a
coordinate frame built from those neighbours. ``rigid3`` builds that frame in every
video frame from exactly three neighbours, ``rigid_ls`` by a weighted least-squares
rigid fit (Kabsch) over more (``frames``). The missing marker's local coordinates are
taken from the measured frames next to the gap, carried across the gap in the local
frame, and mapped back to the lab frame. All positions are metres in the lab frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.conventions import ORIGIN_RIGID3, ORIGIN_RIGID_LS
from tasks.gapfill.context import FillContext
from tasks.gapfill.curves import hermite_segment
from tasks.gapfill.frames import kabsch_frames, kabsch_frames_many, to_lab, to_local, triad_frames
from tasks.gapfill.gaps import Gap, ramps
from tasks.gapfill.neighbours import choose_triplet, rigid_candidates, rigidity_weights
from tasks.gapfill.outcome import REASON_NO_TRIPLET, GapOutcome, unfilled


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
class RigidRecipe:
    """How one rigid fill builds its frames and carries the local coordinates, in frames.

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
    recipe: RigidRecipe,
) -> np.ndarray:
    """Fill one gap from neighbours that are measured throughout it and at its edges.

    ``positions`` ``(n_frames, n_points, 3)`` metres; ``measured`` ``(n_frames,
    n_points)`` bool; ``neighbours`` point indices (three for a triad); ``weights`` one
    per neighbour for the Kabsch fit. Returns ``(gap.length, 3)`` metres, lab frame.
    """
    lo = max(gap.start - 1 - recipe.slope_frames, 0)
    hi = min(gap.stop + 1 + recipe.slope_frames, gap.n_frames)
    window = positions[lo:hi]
    rotations, origins = _cluster_frames(window[:, neighbours], weights, recipe, gap, lo)
    target = window[:, gap.marker]
    usable = measured[lo:hi][:, neighbours].all(axis=1) & measured[lo:hi, gap.marker]
    local = np.full_like(target, np.nan)
    local[usable] = to_local(rotations[usable], origins[usable], target[usable])
    before_index = gap.start - 1 - lo
    after_index = gap.stop - lo
    local_before = local[before_index] if gap.start > 0 else None
    local_after = local[after_index] if gap.stop < gap.n_frames else None
    if recipe.carry == "one_edge" and local_before is not None:
        local_after = None
    slopes = (None, None)
    if recipe.carry == "hermite":
        fade = np.exp(-gap.length / recipe.slope_decay_frames)
        slopes = (
            _faded(_edge_slope(local, before_index, -1, recipe.slope_frames), fade),
            _faded(_edge_slope(local, after_index, +1, recipe.slope_frames), fade),
        )
    carried = carry_local(local_before, local_after, slopes[0], slopes[1], gap.length)
    inside = slice(gap.start - lo, gap.stop - lo)
    return to_lab(rotations[inside], origins[inside], carried)


def _cluster_frames(
    neighbour_window: np.ndarray,
    weights: np.ndarray,
    recipe: RigidRecipe,
    gap: Gap,
    window_start: int,
) -> tuple[np.ndarray, np.ndarray]:
    # Frames that lack a neighbour get NaN axes; they are outside the gap by
    # construction and simply drop out of the local-coordinate estimates.
    if recipe.frame_kind == "triad":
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


def _edge_slope(
    local: np.ndarray, edge_index: int, outward: int, n_frames: int
) -> np.ndarray | None:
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
    recipe: RigidRecipe,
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
    reach = recipe.slope_frames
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
    if recipe.frame_kind == "triad":
        # Frames without a neighbour get NaN axes, as in rigid_fill, and drop out.
        rotations, centroids = triad_frames(cluster)
    else:
        rotations, centroids = kabsch_frames_many(positions, cluster, index, share, owner, edge)
    target = positions[frame, marker[owner]]
    usable = seen & measured[frame, marker[owner]]
    local = np.full((frame.size, 3), np.nan)
    local[usable] = to_local(rotations[usable], centroids[usable], target[usable])
    before = offsets + edge - lo
    after = before + 1 + counts
    local_before, local_after = local[before], local[after]
    slope_before = slope_after = None
    if recipe.carry == "hermite":
        fade = np.exp(-lengths / recipe.slope_decay_frames)[:, None]
        slope_before = _edge_slopes(local, before, offsets, sizes, -1, reach) * fade
        slope_after = _edge_slopes(local, after, offsets, sizes, +1, reach) * fade
    carried = _hermite_many(
        local_before, local_after, slope_before, slope_after, lengths, counts, wanted + 1
    )
    inside = np.repeat(before + 1, counts) + ramps(counts)
    values = to_lab(rotations[inside], centroids[inside], carried)
    return np.split(values, np.cumsum(counts)[:-1])


def _edge_slopes(
    local: np.ndarray,
    edge: np.ndarray,
    offsets: np.ndarray,
    sizes: np.ndarray,
    outward: int,
    reach: int,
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


def rigid_recipe(ctx: FillContext, frame_kind: str) -> RigidRecipe:
    """The rigid settings' carry, in frames at the trial's rate, for ``frame_kind``."""
    s = ctx.settings.rigid
    return RigidRecipe(
        frame_kind=frame_kind,
        carry=s.carry,
        slope_frames=s.slope_frames,
        slope_decay_frames=ctx.seconds_to_frames(s.slope_decay_s),
    )


def fill_rigid3(ctx: FillContext, gap: Gap) -> GapOutcome:
    """The dummy-marker fill: a local frame from the three most mutually rigid neighbours.

    The marker's local coordinates are read at the measured frames on both sides of the
    gap and carried across it, so the rebuilt path joins the measured one at both ends;
    at a trial end the one known value is held (short gaps, tight neighbours only).
    """
    candidates = rigid_candidates(ctx, gap, "rigid3")
    if isinstance(candidates, GapOutcome):
        return candidates
    trio = choose_triplet(candidates, ctx.rigidity, gap.marker)
    if trio is None:
        return unfilled(gap, "rigid3", REASON_NO_TRIPLET)
    neighbours = np.array(trio)
    values = rigid_fill(
        ctx.positions, ctx.measured, gap, neighbours, np.ones(3), rigid_recipe(ctx, "triad")
    )
    return GapOutcome(
        gap, values, ORIGIN_RIGID3, "rigid3", details={"neighbours": neighbours.tolist()}
    )


def fill_rigid_ls(ctx: FillContext, gap: Gap, max_neighbours: int | None = None) -> GapOutcome:
    """Weighted Kabsch fit over up to ``rigid_ls_max_neighbours`` rigid neighbours.

    Carried across the gap from both edges like ``fill_rigid3``; ``max_neighbours``
    overrides the parameter.
    """
    candidates = rigid_candidates(ctx, gap, "rigid_ls")
    if isinstance(candidates, GapOutcome):
        return candidates
    neighbours = candidates[: max_neighbours or ctx.settings.rigid.ls_max_neighbours]
    if choose_triplet(neighbours, ctx.rigidity, gap.marker) is None:
        return unfilled(gap, "rigid_ls", REASON_NO_TRIPLET)
    weights = rigidity_weights(ctx.rigidity, gap.marker, neighbours)
    values = rigid_fill(
        ctx.positions, ctx.measured, gap, neighbours, weights, rigid_recipe(ctx, "kabsch")
    )
    return GapOutcome(
        gap, values, ORIGIN_RIGID_LS, "rigid_ls", details={"neighbours": neighbours.tolist()}
    )


def fill_rigid_ls_many(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """``fill_rigid_ls`` for many gaps, the interior ones fitted in one batch."""
    outcomes: list[GapOutcome | None] = [None] * len(gaps)
    batch: list[tuple[int, np.ndarray]] = []
    for i, gap in enumerate(gaps):
        candidates = rigid_candidates(ctx, gap, "rigid_ls")
        if isinstance(candidates, GapOutcome):
            outcomes[i] = candidates
            continue
        neighbours = candidates[: ctx.settings.rigid.ls_max_neighbours]
        if not gap.is_interior:
            outcomes[i] = fill_rigid_ls(ctx, gap)
        elif choose_triplet(neighbours, ctx.rigidity, gap.marker) is None:
            outcomes[i] = unfilled(gap, "rigid_ls", REASON_NO_TRIPLET)
        else:
            batch.append((i, neighbours))
    values = rigid_values(ctx, [gaps[i] for i, _ in batch], [n for _, n in batch])
    for (i, neighbours), fill in zip(batch, values, strict=True):
        outcomes[i] = GapOutcome(
            gaps[i], fill, ORIGIN_RIGID_LS, "rigid_ls", details={"neighbours": neighbours.tolist()}
        )
    return outcomes


def rigid_values(
    ctx: FillContext,
    gaps: list[Gap],
    neighbours: list[np.ndarray],
    frame_kind: str = "kabsch",
    at: list[np.ndarray] | None = None,
) -> list[np.ndarray]:
    """The rigid fills ``(gap.length, 3)`` metres of interior gaps from the given
    neighbours (``neighbours[i]``, measured through gap ``i`` and its edges: three to
    six point indices for the weighted Kabsch frame, the triplet for ``"triad"``), in
    one batch where the carry allows it; with ``at``, only at positions ``at[i]`` of
    gap ``i`` (``(at[i].size, 3)``, see ``rigid_fill_many``)."""
    recipe = rigid_recipe(ctx, frame_kind)
    if frame_kind == "triad":
        weights = [np.ones(3) for _ in gaps]
    else:
        weights = [
            rigidity_weights(ctx.rigidity, g.marker, n)
            for g, n in zip(gaps, neighbours, strict=True)
        ]
    if recipe.carry in ("hermite", "linear"):
        return rigid_fill_many(ctx.positions, ctx.measured, gaps, neighbours, weights, recipe, at)
    fills = [
        rigid_fill(ctx.positions, ctx.measured, g, n, w, recipe)
        for g, n, w in zip(gaps, neighbours, weights, strict=True)
    ]
    return fills if at is None else [f[a] for f, a in zip(fills, at, strict=True)]
