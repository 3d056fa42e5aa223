"""The combined filler's decision: pick or blend candidates by expected error, or refuse.

A candidate's expected error is its validated error, or more where its fill of the real
gap breaks the marker's distances to its tightest neighbours (``rigid_error_floor``, a
lower bound on its error). The best, or an inverse-variance blend of those close to the
best, is used; the gap is left missing, with the reason, when even the best is expected
to be worse than ``trust_limit_m`` for its length.
"""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_COMBINED, ORIGIN_MISSING
from tasks.gapfill.auto_candidates import AGREED, RealFills
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap, ramps
from tasks.gapfill.neighbours import rigid_neighbours
from tasks.gapfill.outcome import GapOutcome, unfilled


def decide(
    ctx: FillContext,
    gap: Gap,
    real: RealFills,
    expected: dict[str, float],
    known_floors: dict[str, float] | None = None,
) -> GapOutcome:
    """Pick or blend by expected error; refuse when nothing is trustworthy.

    A candidate's expected error is the larger of its validated error and the error
    its real fill must at least have, judged by the marker's distances to its rigid
    neighbours (``rigid_error_floor``): validation near the gap cannot see a posture
    that occurs only inside it, but a fill that breaks the body's rigid distances
    shows it. Real fills not yet computed are computed best-validated first, and only
    until no remaining candidate could rank higher, so costly losers are never run on
    the real gap. ``known_floors`` are the candidates' floors where already computed.
    """
    s = ctx.settings
    adjusted, floors = _adjusted_errors(ctx, gap, real, expected, known_floors)
    if not adjusted:
        # No artificial gap fits (the marker is rarely measured), or no validated
        # candidate applies here: a fixed order, most constrained method first.
        return _by_rule(ctx, gap, real)
    ranked = sorted(adjusted, key=adjusted.__getitem__)
    best = adjusted[ranked[0]]
    by_expected = sorted(expected, key=expected.__getitem__)
    details: dict = {"expected_error_m": {n: round(expected[n], 6) for n in by_expected}}
    if any(floors.values()):
        details["rigid_error_floor_m"] = {n: round(v, 6) for n, v in floors.items()}
    limit = trust_limit_m(ctx, gap)
    if best > limit:
        reason = _refusal(best, limit, ranked[0], expected, floors)
        return GapOutcome(gap, None, ORIGIN_MISSING, "auto", reason, details)
    close = [n for n in ranked if adjusted[n] <= best * s.auto.blend_within][:3]
    if len(close) == 1:
        chosen = real.get(close[0])
        chosen.details.update(details)
        return _named(chosen, close[0])
    weights = np.array([1.0 / max(adjusted[n], 1e-5) ** 2 for n in close])
    weights /= weights.sum()
    blend = sum(w * real.get(n).values for w, n in zip(weights, close, strict=True))
    details["blend"] = {n: round(float(w), 4) for n, w in zip(close, weights, strict=True)}
    return GapOutcome(gap, blend, ORIGIN_COMBINED, "combined", None, details)


def _adjusted_errors(
    ctx: FillContext,
    gap: Gap,
    real: RealFills,
    expected: dict[str, float],
    known_floors: dict[str, float] | None = None,
) -> tuple[dict[str, float], dict[str, float]]:
    """Expected errors (metres) raised to each real fill's rigid-distance floor, for
    every candidate that could be the best or blend with it; and those floors."""
    blend_within = ctx.settings.auto.blend_within
    adjusted: dict[str, float] = {}
    floors: dict[str, float] = {}
    for name in sorted(expected, key=expected.__getitem__):
        # Adjusting only raises errors, so a candidate validated worse than the blend
        # range of the best adjusted one so far cannot take part.
        if adjusted and expected[name] > blend_within * min(adjusted.values()):
            break
        outcome = real.get(name)
        if outcome is None:
            continue
        if known_floors is not None and name in known_floors:
            floors[name] = known_floors[name]
        else:
            floors[name] = rigid_error_floor(ctx, gap, outcome.values)
        adjusted[name] = max(expected[name], floors[name])
    return adjusted, floors


def _refusal(
    best: float, limit: float, name: str, expected: dict[str, float], floors: dict[str, float]
) -> str:
    if floors.get(name, 0.0) > expected[name]:
        return (
            "every fill breaks the marker's distances to its rigid neighbours: the best "
            f"({name}) must be at least {1000 * best:.0f} mm off, above the "
            f"{1000 * limit:.0f} mm allowed for a gap of this length"
        )
    return (
        f"no method expected within {1000 * limit:.0f} mm (allowed for a gap of this "
        f"length): the best, {name}, is expected {1000 * best:.0f} mm off"
    )


def _by_rule(ctx: FillContext, gap: Gap, real: RealFills) -> GapOutcome:
    order = ("rigid_ls", "rigid3", "rigid_pca", "pca", "rigid_ls4", "spline", "linear")
    name = next((n for n in order if n in real.fillers and real.get(n) is not None), None)
    if name is None:
        return unfilled(gap, "auto", "no method applies to this gap")
    chosen = real.get(name)
    floor = rigid_error_floor(ctx, gap, chosen.values)
    limit = trust_limit_m(ctx, gap)
    if floor > limit:
        reason = (
            f"no artificial gap fits to validate a method, and the {name} fill breaks the "
            f"marker's distances to its rigid neighbours by {1000 * floor:.0f} mm"
        )
        details = {"rigid_error_floor_m": floor}
        return GapOutcome(gap, None, ORIGIN_MISSING, "auto", reason, details)
    chosen.details["selection"] = "rule: no validation window"
    return _named(chosen, name)


def trust_limit_m(ctx: FillContext, gap: Gap) -> float:
    """The largest expected error (metres) at which a gap of this length is filled.

    ``auto_max_expected_error_per_s_m`` per second of gap, at least
    ``auto_min_expected_error_m`` and at most ``auto_max_expected_error_m``: a long gap
    is allowed more error than a short one, where every good method is close, but
    never so much that a fill would mislead more than the gap would.
    """
    s = ctx.settings
    by_length = s.auto.max_expected_error_per_s_m * gap.length / ctx.rate
    at_least = max(by_length, s.auto.min_expected_error_m)
    return float(min(at_least, s.auto.max_expected_error_m))


def rigid_error_floor(ctx: FillContext, gap: Gap, values: np.ndarray) -> float:
    """The mean error (metres) a fill ``(gap.length, 3)`` must at least have.

    For the marker's tightest neighbours measured through the gap (distance standard
    deviation at most ``auto_floor_max_std_m``, as on one segment), a fill at
    distance ``d`` from one whose distance to the marker is ``mean`` with standard
    deviation ``std`` over the trial is at least ``|d - mean| - 3 std`` from the truth
    (the true distance stays within three deviations of its mean). The per-frame
    largest such excess over ``auto_floor_neighbours`` neighbours, averaged over the
    gap; 0 where no rigid neighbour is seen.
    """
    return float(rigid_error_floors(ctx, [gap], [values])[0])


def rigid_error_floors(ctx: FillContext, gaps: list[Gap], fills: list[np.ndarray]) -> np.ndarray:
    """``rigid_error_floor`` of fill ``fills[i]`` of gap ``gaps[i]`` for many at once:
    ``(len(gaps),)`` metres."""
    s = ctx.settings
    rigidity = ctx.rigidity
    most = s.auto.floor_neighbours
    index = np.zeros((len(gaps), most), dtype=np.int64)
    used = np.zeros((len(gaps), most), dtype=bool)
    for i, gap in enumerate(gaps):
        neighbours = rigid_neighbours(ctx, gap, s.rigid.max_distance_std_m)[:most]
        # Only neighbours on the marker's own segment: a pair that merely varies little
        # over the trial may still part in a posture seen only inside the gap.
        tight = rigidity.distance_std[gap.marker, neighbours] <= s.auto.floor_max_std_m
        neighbours = neighbours[tight]
        index[i, : neighbours.size] = neighbours
        used[i, : neighbours.size] = True
    lengths = np.array([g.length for g in gaps])
    owner = np.repeat(np.arange(len(gaps)), lengths)
    frame = np.repeat([g.start for g in gaps], lengths) + ramps(lengths)
    marker = np.array([g.marker for g in gaps])[owner]
    mean = rigidity.distance_mean[marker[:, None], index[owner]]
    band = 3.0 * rigidity.distance_std[marker[:, None], index[owner]]
    values = np.concatenate(fills)
    distance = np.linalg.norm(
        ctx.positions[frame[:, None], index[owner]] - values[:, None, :], axis=2
    )
    excess = np.where(used[owner], np.maximum(np.abs(distance - mean) - band, 0.0), 0.0)
    return np.bincount(owner, excess.max(axis=1), minlength=len(gaps)) / lengths


def agreed_floors(ctx: FillContext, reals: list[RealFills]) -> list[dict[str, float]]:
    """``rigid_error_floor`` of the agreed candidates' real fills, for many gaps at once."""
    wanted = [
        (g, name, real.done[name]) for g, real in enumerate(reals) for name in AGREED
        if name in real.fillers and real.done.get(name) is not None
    ]
    floors: list[dict[str, float]] = [{} for _ in reals]
    if wanted:
        values = rigid_error_floors(
            ctx, [o.gap for *_, o in wanted], [o.values for *_, o in wanted]
        )
        for (g, name, _), floor in zip(wanted, values, strict=True):
            floors[g][name] = float(floor)
    return floors


def _named(outcome: GapOutcome, name: str) -> GapOutcome:
    # Variants of one method (rigid_ls with fewer neighbours) report the method's name.
    outcome.method = "rigid_ls" if name.startswith("rigid_ls") else name
    return outcome
