"""Single-method fillers: one gap in, one outcome out, each with its limits stated."""

from __future__ import annotations

import numpy as np

from schemas.conventions import (
    ORIGIN_COMBINED,
    ORIGIN_LINEAR,
    ORIGIN_MISSING,
    ORIGIN_PCA,
    ORIGIN_RIGID3,
    ORIGIN_RIGID_LS,
    ORIGIN_SPLINE,
)
from tasks.gapfill_context import FillContext, GapOutcome
from tasks.gapfill_gaps import Gap
from tasks.gapfill_interp import linear_fill, spline_fill
from tasks.gapfill_local_pca import local_pca_fill
from tasks.gapfill_pca import PcaSettings, pca_fill
from tasks.gapfill_rigid import (
    RigidSettings,
    choose_triplet,
    rigid_fill,
    rigid_fill_many,
    usable_neighbours,
)

REASON_EDGE_INTERPOLATION = "gap touches a trial end: interpolation would extrapolate"
REASON_TOO_LONG = "gap longer than the method's maximum"
REASON_FEW_NEIGHBOURS = "fewer than three usable neighbours"
REASON_NO_TRIPLET = "no three usable neighbours span a plane"
REASON_NEVER_MEASURED = "marker never measured in the trial"
REASON_EDGE_LOOSE = "gap touches a trial end and no tight rigid neighbours are available"
REASON_EDGE_TOO_LONG = "gap touches a trial end and is longer than the edge maximum"


def unfilled(gap: Gap, method: str, reason: str) -> GapOutcome:
    """An outcome that leaves the gap missing and says why."""
    return GapOutcome(gap, None, ORIGIN_MISSING, method, reason)


def precheck(ctx: FillContext, gap: Gap, method: str, max_gap_s: float | None) -> GapOutcome | None:
    """The refusals every method shares: never-measured marker, gap too long."""
    if gap.is_leading and gap.is_trailing:
        return unfilled(gap, method, REASON_NEVER_MEASURED)
    if gap.length > ctx.seconds_to_frames(max_gap_s):
        return unfilled(gap, method, REASON_TOO_LONG)
    return None


def fill_linear(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Linear interpolation across an interior gap no longer than ``linear_max_gap_s``."""
    refusal = precheck(ctx, gap, "linear", ctx.parameters["linear_max_gap_s"])
    if refusal is not None:
        return refusal
    if not gap.is_interior:
        return unfilled(gap, "linear", REASON_EDGE_INTERPOLATION)
    values = linear_fill(ctx.positions[:, gap.marker], gap)
    return GapOutcome(gap, values, ORIGIN_LINEAR, "linear")


def fill_spline(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Smoothing-spline interpolation across an interior gap (see ``spline_fill``)."""
    p = ctx.parameters
    refusal = precheck(ctx, gap, "spline", p["spline_max_gap_s"])
    if refusal is not None:
        return refusal
    if not gap.is_interior:
        return unfilled(gap, "spline", REASON_EDGE_INTERPOLATION)
    values = spline_fill(
        ctx.positions[:, gap.marker],
        ctx.measured[:, gap.marker],
        gap,
        rate=ctx.rate,
        context_s=p["spline_context_s"],
        smoothing=p["spline_smoothing"],
    )
    if values is None:
        return unfilled(gap, "spline", "too few measured samples around the gap")
    return GapOutcome(gap, values, ORIGIN_SPLINE, "spline")


def rigid_neighbours(ctx: FillContext, gap: Gap, max_std: float) -> np.ndarray:
    """``usable_neighbours`` of a gap, most rigid first, remembered in the context:
    every candidate method of a gap asks for them."""
    key = (gap.marker, gap.start, gap.stop, max_std)
    if key not in ctx.neighbours:
        ctx.neighbours[key] = usable_neighbours(ctx.measured, ctx.rigidity, gap, max_distance_std=max_std)
    return ctx.neighbours[key]


def _rigid_candidates(ctx: FillContext, gap: Gap, method: str) -> np.ndarray | GapOutcome:
    """Usable neighbours for a rigid fill, or the outcome that refuses the gap."""
    p = ctx.parameters
    refusal = precheck(ctx, gap, method, p["rigid_max_gap_s"])
    if refusal is not None:
        return refusal
    max_std = p["rigid_max_distance_std_m"]
    if not gap.is_interior:
        if gap.length > ctx.seconds_to_frames(p["edge_max_gap_s"]):
            return unfilled(gap, method, REASON_EDGE_TOO_LONG)
        max_std = min(max_std, p["edge_max_distance_std_m"])
    candidates = rigid_neighbours(ctx, gap, max_std)
    if candidates.size < 3:
        reason = REASON_FEW_NEIGHBOURS if gap.is_interior else REASON_EDGE_LOOSE
        return unfilled(gap, method, reason)
    return candidates


def _settings(ctx: FillContext, frame_kind: str) -> RigidSettings:
    p = ctx.parameters
    return RigidSettings(
        frame_kind=frame_kind,
        carry=p["rigid_carry"],
        slope_frames=p["rigid_slope_frames"],
        slope_decay_frames=ctx.seconds_to_frames(p["rigid_slope_decay_s"]),
    )


def fill_rigid3(ctx: FillContext, gap: Gap) -> GapOutcome:
    """The dummy-marker fill: a local frame from the three most mutually rigid neighbours.

    The marker's local coordinates are read at the measured frames on both sides of the
    gap and carried across it, so the rebuilt path joins the measured one at both ends;
    at a trial end the one known value is held (short gaps, tight neighbours only).
    """
    candidates = _rigid_candidates(ctx, gap, "rigid3")
    if isinstance(candidates, GapOutcome):
        return candidates
    trio = choose_triplet(candidates, ctx.rigidity, gap.marker)
    if trio is None:
        return unfilled(gap, "rigid3", REASON_NO_TRIPLET)
    neighbours = np.array(trio)
    values = rigid_fill(
        ctx.positions, ctx.measured, gap, neighbours, np.ones(3), _settings(ctx, "triad")
    )
    return GapOutcome(
        gap, values, ORIGIN_RIGID3, "rigid3", details={"neighbours": neighbours.tolist()}
    )


def rigidity_weights(ctx: FillContext, marker: int, neighbours: np.ndarray) -> np.ndarray:
    """Least-squares weights: inverse variance of each neighbour's distance to ``marker``.

    A floor of 1 mm on the standard deviation keeps one near-perfect neighbour from
    taking all the weight.
    """
    spread = ctx.rigidity.distance_std[marker, neighbours]
    return 1.0 / (spread**2 + 1e-3**2)


def fill_rigid_ls(ctx: FillContext, gap: Gap, max_neighbours: int | None = None) -> GapOutcome:
    """Weighted Kabsch fit over up to ``rigid_ls_max_neighbours`` rigid neighbours.

    Carried across the gap from both edges like ``fill_rigid3``; ``max_neighbours``
    overrides the parameter.
    """
    candidates = _rigid_candidates(ctx, gap, "rigid_ls")
    if isinstance(candidates, GapOutcome):
        return candidates
    neighbours = candidates[: max_neighbours or ctx.parameters["rigid_ls_max_neighbours"]]
    if choose_triplet(neighbours, ctx.rigidity, gap.marker) is None:
        return unfilled(gap, "rigid_ls", REASON_NO_TRIPLET)
    weights = rigidity_weights(ctx, gap.marker, neighbours)
    values = rigid_fill(
        ctx.positions, ctx.measured, gap, neighbours, weights, _settings(ctx, "kabsch")
    )
    return GapOutcome(
        gap, values, ORIGIN_RIGID_LS, "rigid_ls", details={"neighbours": neighbours.tolist()}
    )


def fill_rigid_ls_many(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """``fill_rigid_ls`` for many gaps, the interior ones fitted in one batch."""
    outcomes: list[GapOutcome | None] = [None] * len(gaps)
    batch: list[tuple[int, np.ndarray]] = []
    for i, gap in enumerate(gaps):
        candidates = _rigid_candidates(ctx, gap, "rigid_ls")
        if isinstance(candidates, GapOutcome):
            outcomes[i] = candidates
            continue
        neighbours = candidates[: ctx.parameters["rigid_ls_max_neighbours"]]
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
    settings = _settings(ctx, frame_kind)
    if frame_kind == "triad":
        weights = [np.ones(3) for _ in gaps]
    else:
        weights = [rigidity_weights(ctx, g.marker, n) for g, n in zip(gaps, neighbours, strict=True)]
    if settings.carry in ("hermite", "linear"):
        return rigid_fill_many(ctx.positions, ctx.measured, gaps, neighbours, weights, settings, at)
    fills = [
        rigid_fill(ctx.positions, ctx.measured, g, n, w, settings)
        for g, n, w in zip(gaps, neighbours, weights, strict=True)
    ]
    return fills if at is None else [f[a] for f, a in zip(fills, at, strict=True)]


def pca_settings(
    ctx: FillContext,
    window_s: float | None,
    max_predictors: int | None = None,
    training_rate_hz: float | None = None,
) -> PcaSettings:
    """The PCA settings from the parameters, training on ``window_s`` either side,
    on frames thinned to about ``training_rate_hz`` (None: every frame)."""
    p = ctx.parameters
    stride = 1 if training_rate_hz is None else max(1, int(ctx.rate // training_rate_hz))
    window = None if window_s is None else round(window_s * ctx.rate)
    return PcaSettings(
        variance_kept=p["pca_variance_kept"],
        target_weight=p["pca_target_weight"],
        distance_scale=p["pca_distance_scale"],
        window_frames=window,
        join_edges=p["pca_join_edges"],
        max_predictors=max_predictors,
        solve_missing=p["pca_solve_missing"],
        training_stride=stride,
    )


def fill_pca(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Principal-component fill (see ``tasks.gapfill_pca``), trained on the trial.

    A gap at a trial end is filled only up to ``edge_max_gap_s`` and without joining.
    """
    p = ctx.parameters
    refusal = precheck(ctx, gap, "pca", p["pca_max_gap_s"])
    if refusal is not None:
        return refusal
    if not gap.is_interior and gap.length > ctx.seconds_to_frames(p["edge_max_gap_s"]):
        return unfilled(gap, "pca", REASON_EDGE_TOO_LONG)
    return run_pca(ctx, gap, pca_settings(ctx, p["pca_window_s"]))


def run_pca(ctx: FillContext, gap: Gap, settings: PcaSettings) -> GapOutcome:
    """One PCA fill with the given settings, predictors ranked by distance."""
    nearness = ctx.rigidity.distance_mean[gap.marker]
    values = pca_fill(ctx.positions, ctx.measured, gap, settings, nearness)
    if values is None:
        return unfilled(gap, "pca", "no marker measured throughout the gap, or too few training frames")
    return GapOutcome(gap, values, ORIGIN_PCA, "pca")


def fill_rigid_pca(ctx: FillContext, gap: Gap, settings: PcaSettings) -> GapOutcome:
    """PCA of local coordinates in the rigid neighbours' frame (``gapfill_local_pca``).

    Interior gaps only; it combines two methods, so its samples carry the combined
    origin code.
    """
    candidates = _rigid_candidates(ctx, gap, "rigid_pca")
    if isinstance(candidates, GapOutcome):
        return candidates
    if not gap.is_interior:
        return unfilled(gap, "rigid_pca", REASON_EDGE_INTERPOLATION)
    neighbours = candidates[: ctx.parameters["rigid_ls_max_neighbours"]]
    if choose_triplet(neighbours, ctx.rigidity, gap.marker) is None:
        return unfilled(gap, "rigid_pca", REASON_NO_TRIPLET)
    weights = rigidity_weights(ctx, gap.marker, neighbours)
    nearness = ctx.rigidity.distance_mean[gap.marker]
    values = local_pca_fill(
        ctx.positions, ctx.measured, gap, neighbours, weights, settings, nearness
    )
    if values is None:
        return unfilled(gap, "rigid_pca", "too few training frames in the local frame")
    return GapOutcome(
        gap, values, ORIGIN_COMBINED, "rigid_pca", details={"neighbours": neighbours.tolist()}
    )
