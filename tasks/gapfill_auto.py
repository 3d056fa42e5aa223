"""The combined filler: per gap, the method that does best on the marker's own data.

Flicker (gaps up to ``auto_short_gap_s``) is bridged in bulk by a cubic through two
samples either side; those fills then count as measured when the longer gaps choose
their neighbours. For every longer interior gap the rigid fit is computed, all gaps in
one batch, and so are the interpolating splines and the rigid fits of the artificial
gaps below. The candidates are the interpolating spline (up to
``auto_spline_max_gap_s``), the rigid fit, the straight line (up to
``auto_linear_max_gap_s``: noisy markers can favour it), and from ``auto_long_gap_s`` on
``auto_long_candidates`` (the dummy marker, the PCA in the rigid neighbours' frame, the
plain PCA); but for a gap up to ``auto_agreement_max_gap_s`` where the spline and the
rigid fit agree within ``auto_agreement_m``, only those two and the line. Each
candidate fills artificial gaps of the same length cut from the same marker's measured
frames just before and just after the real gap, with the same neighbours withheld that
are missing during it. Those have a known answer, measured at ``auto_validation_rows``
frames spread over each, so each candidate gets an expected error for this marker, this
gap length and this stretch of motion. Where an artificial gap would leave the PCA candidates less
than half the marker's frames the real fill learns from (a short trial beside a long
gap, a marker with many gaps), each PCA candidate is validated with its own fill of the
real gap standing in as measured, so that it keeps the postures next to the real gap to
learn from. Where a candidate's fill of the real gap breaks the marker's distances to
its tightest neighbours by more, the expected error is raised to that lower bound.
The best is used, or an inverse-variance blend of those close to the best; the gap is
left missing, and the record says why, when the best expected error is above the limit
for its length (``trust_limit_m``) or nothing applies. The costly candidates' real fills
(the dummy marker, the PCAs) are computed only where they can win; the spline's and the
rigid fit's are computed for every gap, in batches. A gap at a trial end cannot be
validated this way (there is no far edge to join); it is filled only by the rigid fit
from tight neighbours, under the edge limits.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from schemas.conventions import (
    ORIGIN_COMBINED,
    ORIGIN_LINEAR,
    ORIGIN_MISSING,
    ORIGIN_RIGID3,
    ORIGIN_RIGID_LS,
    ORIGIN_SPLINE,
)
from tasks.gapfill_context import FillContext, GapOutcome
from tasks.gapfill_gaps import Gap, ramps
from tasks.gapfill_interp import (
    has_cubic_support,
    interpolating_spline_fills,
    linear_fill,
    linear_fills,
    short_gap_cubic,
    spline_fill,
)
from tasks.gapfill_methods import (
    REASON_FEW_NEIGHBOURS,
    REASON_NEVER_MEASURED,
    REASON_NO_TRIPLET,
    REASON_TOO_LONG,
    fill_rigid3,
    fill_rigid_ls,
    fill_rigid_ls_many,
    fill_rigid_pca,
    pca_settings,
    rigid_neighbours,
    rigid_values,
    run_pca,
    unfilled,
)
from tasks.gapfill_pca import PcaSettings
from tasks.gapfill_rigid import choose_triplet, support_frames

Candidate = Callable[[FillContext, Gap], GapOutcome]

# Measured frames required either side of an artificial gap, so every method sees the
# same kind of edge it sees at the real gap.
_VALIDATION_MARGIN = 4


def candidates(ctx: FillContext, gap: Gap) -> dict[str, Candidate]:
    """The methods the combined filler weighs for a gap of this length, by name.

    Short gaps get only the cheap candidates that are good at that length (the
    spline, the rigid fit and, up to ``auto_linear_max_gap_s``, the straight line,
    which noisy markers can favour); longer gaps get every method: the three-marker
    dummy marker as well as the least-squares fits, because over a long gap one neighbour on
    the next segment can pull a six-marker fit where the three most mutually rigid
    neighbours stay true.
    """
    p = ctx.parameters

    def settings(c: FillContext, g: Gap) -> PcaSettings:
        return pca_settings(
            c, pca_window_s(c, g), p["auto_pca_max_predictors"], p["auto_pca_training_rate_hz"]
        )

    def local_pca(c: FillContext, g: Gap) -> GapOutcome:
        return run_pca(c, g, settings(c, g))

    def rigid_pca(c: FillContext, g: Gap) -> GapOutcome:
        return fill_rigid_pca(c, g, settings(c, g))

    def rigid_ls_few(c: FillContext, g: Gap) -> GapOutcome:
        return fill_rigid_ls(c, g, max_neighbours=4)

    def cubic_spline(c: FillContext, g: Gap) -> GapOutcome:
        # An interpolating cubic spline through the samples around the gap (the
        # batched fills of fill_auto_trial give the same within rounding).
        values = spline_fill(
            c.positions[:, g.marker], c.measured[:, g.marker], g,
            rate=c.rate, context_s=p["spline_context_s"], smoothing=0,
        )
        return _spline_outcome(g, values)

    def straight(c: FillContext, g: Gap) -> GapOutcome:
        return _linear_outcome(g, linear_fill(c.positions[:, g.marker], g))

    chosen: dict[str, Candidate] = {}
    if gap.length <= ctx.seconds_to_frames(p["auto_spline_max_gap_s"]):
        chosen["spline"] = cubic_spline
    chosen["rigid_ls"] = fill_rigid_ls
    if gap.length <= ctx.seconds_to_frames(p["auto_linear_max_gap_s"]):
        chosen["linear"] = straight
    if gap.length >= ctx.seconds_to_frames(p["auto_long_gap_s"]):
        extra = {
            "rigid3": fill_rigid3, "rigid_ls4": rigid_ls_few, "rigid_pca": rigid_pca, "pca": local_pca
        }
        chosen.update({n: extra[n] for n in p["auto_long_candidates"]})
    return chosen


def _finite(outcome: GapOutcome) -> GapOutcome | None:
    if outcome.values is not None and np.isfinite(outcome.values).all():
        return outcome
    return None


class _RealFills:
    """The candidates' fills of the real gap, each computed when first asked for:
    most candidates lose the validation, and their real fill is never needed."""

    def __init__(self, ctx: FillContext, gap: Gap, fillers: dict[str, Candidate]) -> None:
        self.ctx, self.gap, self.fillers = ctx, gap, fillers
        self.done: dict[str, GapOutcome | None] = {}
        self.agreed = False

    def get(self, name: str) -> GapOutcome | None:
        """The named candidate's finite fill, or None where it does not apply."""
        if name not in self.done:
            self.done[name] = _finite(self.fillers[name](self.ctx, self.gap))
        return self.done[name]


def pca_window_s(ctx: FillContext, gap: Gap) -> float:
    """Training reach either side of a gap: ``auto_pca_window_s``, or twice the gap
    when that is longer (a long gap needs postures from a longer stretch of motion)."""
    return max(ctx.parameters["auto_pca_window_s"], 2.0 * gap.length / ctx.rate)


def fill_auto_trial(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """Fill every gap of a trial: flicker first, in bulk, then each longer gap.

    Gaps up to ``auto_short_gap_s`` get the cubic through two samples either side.
    Those fills then count as measured for choosing neighbours and predictors of the
    longer gaps (their own origin codes are kept), so that a neighbour that flickers
    for a frame during a long gap still helps to fill it.
    """
    short_max = ctx.seconds_to_frames(ctx.parameters["auto_short_gap_s"])
    short = [g for g in gaps if g.is_interior and g.length <= short_max]
    outcomes: dict[int, GapOutcome] = {}
    positions, measured = ctx.positions.copy(), ctx.measured.copy()
    for gap, values in zip(short, short_gap_cubic(ctx.positions, ctx.measured, short), strict=True):
        if has_cubic_support(ctx.measured, gap):
            outcome = GapOutcome(gap, values, ORIGIN_SPLINE, "spline")
            outcome.details["selection"] = "short gap: cubic through two samples either side"
        else:
            outcome = GapOutcome(gap, values, ORIGIN_LINEAR, "linear")
            outcome.details["selection"] = "short gap: too few samples for a cubic"
        outcomes[id(gap)] = outcome
        positions[gap.frames, gap.marker] = values
        measured[gap.frames, gap.marker] = True
    second = _with_samples(ctx, positions, measured, ctx.reference)
    longer = [g for g in gaps if id(g) not in outcomes]
    interior = [g for g in longer if g.is_interior]
    for gap in longer:
        if not gap.is_interior:
            outcomes[id(gap)] = fill_auto(second, gap)
    # Every longer interior gap has the rigid fit as a candidate: one batch for all.
    rigid = fill_rigid_ls_many(second, interior)
    for gap, outcome in zip(interior, _fill_interior(second, interior, rigid), strict=True):
        outcomes[id(gap)] = outcome
    return [outcomes[id(g)] for g in gaps]


def fill_auto(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Fill one gap with the best-validated method or blend (see the module text)."""
    if gap.is_leading and gap.is_trailing:
        return unfilled(gap, "auto", REASON_NEVER_MEASURED)
    if not gap.is_interior:
        return _fill_edge(ctx, gap)
    return _fill_interior(ctx, [gap], [fill_rigid_ls(ctx, gap)])[0]


def _fill_interior(ctx: FillContext, gaps: list[Gap], rigid: list[GapOutcome]) -> list[GapOutcome]:
    """Fill interior gaps, given each one's rigid fit ``rigid[i]``.

    Where the spline and the rigid fit agree (``_agrees``), only they (and the line,
    where it applies) are validated: the costly others cannot do much better there.
    The interpolating splines of every gap and artificial gap are computed in one
    batch, and so are the rigid fits (``rigid_ls``, ``rigid3``) of the artificial
    gaps (``_artificial_rigid_fills``), as the real gaps' rigid fits are.
    """
    reals = []
    for gap, outcome in zip(gaps, rigid, strict=True):
        real = _RealFills(ctx, gap, candidates(ctx, gap))
        real.done["rigid_ls"] = _finite(outcome)
        reals.append(real)
    for name, batch in _BATCHED.items():
        owners = [r for r in reals if name in r.fillers]
        for real, outcome in zip(owners, batch(ctx, [r.gap for r in owners]), strict=True):
            real.done[name] = _finite(outcome)
    for real in reals:
        if _agrees(ctx, real):
            real.fillers = {n: f for n, f in real.fillers.items() if n in _AGREED}
            real.agreed = True
    runs = _MeasuredRuns(ctx.measured)
    plans = {i: _validation_plan(ctx, gap, runs) for i, gap in enumerate(gaps)}
    trials = [
        (i, Gap(gaps[i].marker, start, start + length, gaps[i].n_frames))
        for i, (length, starts) in plans.items()
        for start in starts
    ]
    # by gap, candidate and artificial gap start
    artificial: dict[int, dict[tuple[str, int], GapOutcome]] = {i: {} for i in plans}
    for name in ("rigid_ls", "rigid3", *_BATCHED):
        wanted = [(i, trial) for i, trial in trials if name in reals[i].fillers]
        if name in _BATCHED:
            fills = _BATCHED[name](ctx, [trial for _, trial in wanted])
        else:
            fills = _artificial_rigid_fills(ctx, gaps, wanted, name, runs)
        for (i, trial), outcome in zip(wanted, fills, strict=True):
            artificial[i][name, trial.start] = outcome
    # The agreed gaps' errors and floors in one batch each (where artificial gaps fit).
    agreed = [i for i, real in enumerate(reals) if real.agreed and plans[i][1]]
    agreed_expected = dict(
        zip(agreed, _agreed_errors(ctx, [(reals[i], plans[i], artificial[i]) for i in agreed]), strict=True)
    )
    agreed_floors = dict(zip(agreed, _agreed_floors(ctx, [reals[i] for i in agreed]), strict=True))
    outcomes = []
    for i, real in enumerate(reals):
        if i in agreed_expected:
            outcome = _decide(ctx, real.gap, real, agreed_expected[i], agreed_floors[i])
        else:
            outcome = _decide(ctx, real.gap, real, _validated_errors(ctx, real, plans[i], artificial[i]))
        if real.agreed:
            weighed = ", ".join(real.fillers)
            outcome.details["agreement"] = f"spline and rigid_ls agree: only {weighed} weighed"
        outcomes.append(outcome)
    return outcomes


# Where the spline and the rigid fit agree, the candidates validated (those that apply).
_AGREED = ("spline", "rigid_ls", "linear")


def _agrees(ctx: FillContext, real: _RealFills) -> bool:
    """True for a gap up to ``auto_agreement_max_gap_s`` where the interpolating
    spline and the rigid fit agree within ``auto_agreement_m`` everywhere.

    Two methods built on independent evidence (the marker's own path, its neighbours)
    that agree that closely leave the costly others little room to do better, so only
    the two (and the line) are weighed; which is nearest the truth still differs from
    gap to gap.
    """
    p = ctx.parameters
    if real.gap.length > ctx.seconds_to_frames(p["auto_agreement_max_gap_s"]):
        return False
    spline, rigid = real.done.get("spline"), real.done.get("rigid_ls")
    if spline is None or rigid is None:
        return False
    return float(np.linalg.norm(spline.values - rigid.values, axis=1).max()) <= p["auto_agreement_m"]


def _agreed_errors(
    ctx: FillContext,
    gaps: list[tuple[_RealFills, tuple[int, list[int]], dict[tuple[str, int], GapOutcome]]],
) -> list[dict[str, float]]:
    """``_validated_errors`` of the agreed candidates for many gaps at once: for each
    ``(real fills, validation plan, preset artificial fills)`` the mean 3-D error
    (metres) of each candidate over its artificial gaps, scaled to the real gap's
    length, where every artificial gap got a fill."""
    most = ctx.parameters["auto_validation_rows"]
    width = len(_AGREED)
    values, truths, groups = [], [], []
    missed: set[int] = set()
    for g, (real, (length, starts), preset) in enumerate(gaps):
        rows = validation_rows(length, most)
        for start in starts:
            truth = ctx.positions[start + rows, real.gap.marker]
            for c, name in enumerate(_AGREED):
                if name not in real.fillers:
                    continue
                attempt = preset[name, start]
                if attempt.values is None:
                    missed.add(width * g + c)
                    continue
                values.append(_at_rows(attempt, rows))
                truths.append(truth)
                groups.append(np.full(rows.size, width * g + c))
    if not values:
        return [{} for _ in gaps]
    group = np.concatenate(groups)
    errors = np.linalg.norm(np.concatenate(values) - np.concatenate(truths), axis=1)
    sums = np.bincount(group, errors, minlength=width * len(gaps))
    counts = np.bincount(group, minlength=width * len(gaps))
    expected = []
    for g, (real, (length, _), _) in enumerate(gaps):
        scale = real.gap.length / length
        cells = {name: width * g + c for c, name in enumerate(_AGREED) if name in real.fillers}
        expected.append({
            name: float(scale * sums[k] / counts[k])
            for name, k in cells.items()
            if k not in missed and counts[k]
        })
    return expected


def _agreed_floors(ctx: FillContext, reals: list[_RealFills]) -> list[dict[str, float]]:
    """``rigid_error_floor`` of the agreed candidates' real fills, for many gaps at once."""
    wanted = [
        (g, name, real.done[name]) for g, real in enumerate(reals) for name in _AGREED
        if name in real.fillers and real.done.get(name) is not None
    ]
    floors: list[dict[str, float]] = [{} for _ in reals]
    if wanted:
        values = rigid_error_floors(ctx, [o.gap for *_, o in wanted], [o.values for *_, o in wanted])
        for (g, name, _), floor in zip(wanted, values, strict=True):
            floors[g][name] = float(floor)
    return floors


def _spline_fills(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """The spline candidate's fills of many gaps, real or artificial, in one batch.

    An artificial gap's spline reads only the marker's own samples within the spline's
    context, all of which its cropped trial keeps as they are in the trial.
    """
    values = interpolating_spline_fills(
        ctx.positions, ctx.measured, gaps, rate=ctx.rate, context_s=ctx.parameters["spline_context_s"]
    )
    return [_spline_outcome(g, v) for g, v in zip(gaps, values, strict=True)]


def _linear_fills(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """The straight line's fills of many gaps, real or artificial, in one batch."""
    values = linear_fills(ctx.positions, gaps)
    return [_linear_outcome(g, v) for g, v in zip(gaps, values, strict=True)]


# The candidates filled in one batch for every gap, real and artificial, that has them.
_BATCHED: dict[str, Callable[[FillContext, list[Gap]], list[GapOutcome]]] = {
    "spline": _spline_fills,
    "linear": _linear_fills,
}


def _linear_outcome(gap: Gap, values: np.ndarray) -> GapOutcome:
    return GapOutcome(gap, values, ORIGIN_LINEAR, "linear")


def _spline_outcome(gap: Gap, values: np.ndarray | None) -> GapOutcome:
    if values is None:
        return unfilled(gap, "spline", "too few measured samples around the gap")
    return GapOutcome(gap, values, ORIGIN_SPLINE, "spline")


def _fill_edge(ctx: FillContext, gap: Gap) -> GapOutcome:
    outcome = fill_rigid_ls(ctx, gap)
    if outcome.values is None:
        return unfilled(gap, "auto", outcome.reason or "edge gap")
    outcome.method = "rigid_ls"
    outcome.details["edge"] = "local coordinates held from the one measured side"
    return outcome


def _decide(
    ctx: FillContext,
    gap: Gap,
    real: _RealFills,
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
    p = ctx.parameters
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
    close = [n for n in ranked if adjusted[n] <= best * p["auto_blend_within"]][:3]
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
    real: _RealFills,
    expected: dict[str, float],
    known_floors: dict[str, float] | None = None,
) -> tuple[dict[str, float], dict[str, float]]:
    """Expected errors (metres) raised to each real fill's rigid-distance floor, for
    every candidate that could be the best or blend with it; and those floors."""
    blend_within = ctx.parameters["auto_blend_within"]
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


def _by_rule(ctx: FillContext, gap: Gap, real: _RealFills) -> GapOutcome:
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
    p = ctx.parameters
    by_length = p["auto_max_expected_error_per_s_m"] * gap.length / ctx.rate
    at_least = max(by_length, p["auto_min_expected_error_m"])
    return float(min(at_least, p["auto_max_expected_error_m"]))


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
    p = ctx.parameters
    rigidity = ctx.rigidity
    most = p["auto_floor_neighbours"]
    index = np.zeros((len(gaps), most), dtype=np.int64)
    used = np.zeros((len(gaps), most), dtype=bool)
    for i, gap in enumerate(gaps):
        neighbours = rigid_neighbours(ctx, gap, p["rigid_max_distance_std_m"])[:most]
        # Only neighbours on the marker's own segment: a pair that merely varies little
        # over the trial may still part in a posture seen only inside the gap.
        neighbours = neighbours[rigidity.distance_std[gap.marker, neighbours] <= p["auto_floor_max_std_m"]]
        index[i, : neighbours.size] = neighbours
        used[i, : neighbours.size] = True
    lengths = np.array([g.length for g in gaps])
    owner = np.repeat(np.arange(len(gaps)), lengths)
    frame = np.repeat([g.start for g in gaps], lengths) + ramps(lengths)
    marker = np.array([g.marker for g in gaps])[owner]
    mean = rigidity.distance_mean[marker[:, None], index[owner]]
    band = 3.0 * rigidity.distance_std[marker[:, None], index[owner]]
    values = np.concatenate(fills)
    distance = np.linalg.norm(ctx.positions[frame[:, None], index[owner]] - values[:, None, :], axis=2)
    excess = np.where(used[owner], np.clip(np.abs(distance - mean) - band, 0.0, None), 0.0)
    return np.bincount(owner, excess.max(axis=1), minlength=len(gaps)) / lengths


def _named(outcome: GapOutcome, name: str) -> GapOutcome:
    # Variants of one method (rigid_ls with fewer neighbours) report the method's name.
    outcome.method = "rigid_ls" if name.startswith("rigid_ls") else name
    return outcome


def _validated_errors(
    ctx: FillContext,
    real: _RealFills,
    plan: tuple[int, list[int]],
    preset: dict[tuple[str, int], GapOutcome],
) -> dict[str, float]:
    """Mean 3-D error (metres) of each method over artificial gaps near the real one,
    measured at each artificial gap's ``validation_rows``.

    Where only shorter artificial gaps fit, their errors are scaled up in proportion
    to the real gap's length: errors grow with gap length, and an estimate from a
    short stretch must not make a long gap look safe. Where an artificial gap leaves
    less than half the training frames of the real one (``_training_share``), a PCA
    candidate is validated with its own real fill in the real gap (from ``real``):
    without it the artificial gap's fill loses the postures next to the real gap and
    is rated several times worse than the real fill it stands for. ``plan`` is the
    gap's ``_validation_plan``; ``preset`` holds candidates' fills of the artificial
    gaps already computed, by name and start.
    """
    gap, fillers = real.gap, real.fillers
    withheld = ~ctx.measured[support_frames(gap)].all(axis=0)
    withheld[gap.marker] = False
    errors: dict[str, list[float]] = {name: [] for name in fillers}
    length, starts = plan
    scale = gap.length / length
    rows = validation_rows(length, ctx.parameters["auto_validation_rows"])
    for start in starts:
        truth = ctx.positions[start : start + length, gap.marker][rows]
        cropped = None
        for name, fill in fillers.items():
            if (name, start) in preset:
                attempt = preset[name, start]
            else:
                if cropped is None:
                    cropped = _artificial_gap(ctx, gap, start, length, withheld)
                    short = _training_share(ctx, gap, start, length) < _STAND_IN_SHARE
                trial_ctx, trial_gap, _ = cropped
                use = trial_ctx
                if short and name in _TRAINED:
                    own = real.get(name)
                    if own is not None:
                        use = _with_stand_in(trial_ctx, trial_gap, gap, start, own.values)
                attempt = fill(use, trial_gap)
            if attempt.values is None:
                errors[name].append(np.inf)
                continue
            errors[name].append(float(np.linalg.norm(_at_rows(attempt, rows) - truth, axis=1).mean()))
    return {
        name: scale * float(np.mean(e)) for name, e in errors.items() if e and np.isfinite(e).all()
    }


def _artificial_rigid_fills(
    ctx: FillContext, gaps: list[Gap], trials: list[tuple[int, Gap]], name: str, runs: _MeasuredRuns
) -> list[GapOutcome]:
    """The ``name`` (``rigid_ls`` or ``rigid3``) fill of each artificial gap
    ``trials[j] = (i, artificial gap)`` of ``gaps[i]``, in one batch: the fill
    ``_validated_errors`` would get from the artificial gap's cropped trial, at the
    artificial gap's ``validation_rows`` only (``details["rows"]``).

    There the neighbours missing during the real gap are withheld, so the usable
    neighbours are the real gap's usable ones also seen through the artificial gap, in
    the same order; and the fit reads only the frames around the artificial gap,
    which the crop leaves as they are in the trial. ``runs`` is the trial's
    ``_MeasuredRuns``.
    """
    p = ctx.parameters
    max_std, most = p["rigid_max_distance_std_m"], p["rigid_ls_max_neighbours"]
    usable = {i: rigid_neighbours(ctx, gaps[i], max_std) for i, _ in trials}
    longest = ctx.seconds_to_frames(p["rigid_max_gap_s"])
    counts = runs.counts
    outcomes: list[GapOutcome | None] = [None] * len(trials)
    batch: list[tuple[int, Gap, np.ndarray]] = []
    for j, (i, trial) in enumerate(trials):
        if trial.length > longest:
            outcomes[j] = unfilled(trial, name, REASON_TOO_LONG)
            continue
        support = support_frames(trial)
        within = counts[support.stop, usable[i]] - counts[support.start, usable[i]]
        seen = usable[i][within == support.stop - support.start]
        if seen.size < 3:
            outcomes[j] = unfilled(trial, name, REASON_FEW_NEIGHBOURS)
            continue
        # As fill_rigid3 and fill_rigid_ls: the triplet from all usable neighbours, or
        # the check that the least-squares cluster spans a plane.
        pool = seen if name == "rigid3" else seen[:most]
        trio = choose_triplet(pool, ctx.rigidity, trial.marker)
        if trio is None:
            outcomes[j] = unfilled(trial, name, REASON_NO_TRIPLET)
        else:
            batch.append((j, trial, np.array(trio) if name == "rigid3" else pool))
    kind, origin = ("triad", ORIGIN_RIGID3) if name == "rigid3" else ("kabsch", ORIGIN_RIGID_LS)
    at = [validation_rows(t.length, p["auto_validation_rows"]) for _, t, _ in batch]
    values = rigid_values(ctx, [t for _, t, _ in batch], [n for _, _, n in batch], kind, at)
    for (j, trial, neighbours), fill, rows in zip(batch, values, at, strict=True):
        details = {"neighbours": neighbours.tolist(), "rows": rows}
        outcomes[j] = GapOutcome(trial, fill, origin, name, details=details)
    return outcomes


@functools.lru_cache(maxsize=1024)
def validation_rows(length: int, most: int) -> np.ndarray:
    """The positions in an artificial gap of ``length`` frames where the candidates'
    errors are measured: ``most`` spread evenly (the middles of equal parts), or every
    frame of a gap up to ``2 * most`` frames. A fill's error changes smoothly along a
    gap, so its mean over a few evenly spread frames estimates the whole gap's, at a
    fraction of the rigid fits."""
    if most < 1:
        raise ValueError(f"auto_validation_rows must be at least 1, not {most}")
    # Up to twice as many frames as wanted, all of them: a few spread over a short gap
    # would miss its middle, where errors peak.
    spread = length > 2 * most
    rows = ((np.arange(most) + 0.5) * length / most).astype(np.int64) if spread else np.arange(length)
    rows.flags.writeable = False  # shared by every caller
    return rows


def _at_rows(attempt: GapOutcome, rows: np.ndarray) -> np.ndarray:
    """An artificial gap's fill at its validation ``rows``: the batched rigid fits are
    computed there only (``details["rows"]``), the others over the whole gap."""
    return attempt.values if "rows" in attempt.details else attempt.values[rows]


# Candidates that learn from the marker's measured frames near the gap.
_TRAINED = ("pca", "rigid_pca")
# Below this share of the real fill's training frames an artificial gap's PCA fill is
# given the candidate's own fill of the real gap.
_STAND_IN_SHARE = 0.5


def _training_share(ctx: FillContext, gap: Gap, start: int, length: int) -> float:
    """Measured frames of the marker within PCA reach of an artificial gap (the real
    gap and the artificial one missing) over those within reach of the real gap."""
    reach = round(pca_window_s(ctx, gap) * ctx.rate)
    seen = ctx.measured[:, gap.marker]
    real = seen[max(gap.start - reach, 0) : gap.stop + reach].sum()
    artificial = seen[max(start - reach, 0) : start + length + reach].sum() - length
    return float(artificial / real) if real else 1.0


def _with_samples(
    ctx: FillContext, positions: np.ndarray, measured: np.ndarray, reference: np.ndarray | None = None
) -> FillContext:
    """A context over other samples that keeps ``ctx``'s rigidity: rigidity is a
    property of the whole trial, and judging it again on changed or cropped samples
    would differ from what the real gap gets."""
    other = FillContext(positions, measured, ctx.rate, reference, ctx.parameters)
    other.__dict__["rigidity"] = ctx.rigidity
    return other


def _with_stand_in(
    cropped: FillContext, trial_gap: Gap, gap: Gap, start: int, values: np.ndarray
) -> FillContext:
    """An artificial gap's cropped context (``_artificial_gap``, artificial gap at trial
    frame ``start``) with the real gap's samples of the marker set to ``values``
    ``(gap.length, 3)`` metres and counted as measured, where the crop holds them."""
    lo = start - trial_gap.start
    first, last = max(gap.start - lo, 0), min(gap.stop - lo, trial_gap.n_frames)
    positions = cropped.positions.copy()
    measured = cropped.measured.copy()
    if first < last:
        positions[first:last, gap.marker] = values[first + lo - gap.start : last + lo - gap.start]
        measured[first:last, gap.marker] = True
    return _with_samples(cropped, positions, measured)


class _MeasuredRuns:
    """Where each marker has runs of measured frames long enough for an artificial gap:
    found once per marker, for every gap of a trial."""

    def __init__(self, measured: np.ndarray) -> None:
        self.measured = measured
        self.runs: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @functools.cached_property
    def counts(self) -> np.ndarray:
        """``(n_frames + 1, n_points)``: measured frames of every point before each
        frame, so a point is measured throughout frames a:b where the count grows by
        b - a."""
        zero = np.zeros((1, self.measured.shape[1]), np.int64)
        return np.concatenate((zero, np.cumsum(self.measured, axis=0)))

    def fit_ranges(self, marker: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """The frames ``s`` where ``length`` frames from ``s`` and ``_VALIDATION_MARGIN``
        frames either side are all measured, as ranges ``first[k] <= s <= last[k]``,
        ascending."""
        if marker not in self.runs:
            edges = np.flatnonzero(np.diff(np.concatenate(([0], self.measured[:, marker].view(np.int8), [0]))))
            self.runs[marker] = edges[0::2], edges[1::2]  # run k is frames starts[k]:stops[k]
        starts, stops = self.runs[marker]
        first, last = starts + _VALIDATION_MARGIN, stops - _VALIDATION_MARGIN - length
        keep = last >= first
        return first[keep], last[keep]


def _validation_plan(ctx: FillContext, gap: Gap, runs: _MeasuredRuns) -> tuple[int, list[int]]:
    """Length and start frames of the artificial gaps for a real one.

    The real gap's length when such a stretch of measured frames exists near it; in a
    trial too short for that, a half or a quarter of it, which still shows which method
    follows this marker best.
    """
    for length in (gap.length, gap.length // 2, gap.length // 4):
        if length < 2:
            break
        starts = _validation_starts(ctx, gap, length, runs.fit_ranges(gap.marker, length))
        if starts:
            return length, starts
    return gap.length, []


def _validation_starts(
    ctx: FillContext, gap: Gap, length: int, fits: tuple[np.ndarray, np.ndarray]
) -> list[int]:
    """Start frames of artificial gaps of ``length`` frames: the nearest of the frames
    ``fits`` allows (``_MeasuredRuns.fit_ranges``) before and after the real gap."""
    wanted = ctx.parameters["auto_validation_windows"]
    span = length + 2 * _VALIDATION_MARGIN
    first, last = fits
    latest_before = gap.start - 1 - length - _VALIDATION_MARGIN
    earliest_after = gap.stop + 1 + _VALIDATION_MARGIN
    n_before = int(np.searchsorted(first, latest_before, side="right"))  # ranges starting in time
    n_after = int(np.searchsorted(last, earliest_after, side="left"))  # ranges ending too soon
    starts: list[int] = []
    if n_before:
        starts.append(int(min(last[n_before - 1], latest_before)))
    if n_after < first.size:
        starts.append(int(max(first[n_after], earliest_after)))
    if len(starts) >= wanted:
        return starts[:wanted]
    # Farther ones only when one side has none: every allowed frame, nearest first.
    allowed = np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last, strict=True)] or [[]])
    allowed = allowed.astype(np.int64)
    before = allowed[allowed <= latest_before]
    after = allowed[allowed >= earliest_after]
    pool = np.concatenate((before[::-1][1:], after[1:]))
    for start in pool:
        if len(starts) >= wanted:
            break
        if all(abs(int(start) - s) >= span for s in starts):
            starts.append(int(start))
    return starts[:wanted]


def _artificial_gap(
    ctx: FillContext, gap: Gap, start: int, length: int, withheld: np.ndarray
) -> tuple[FillContext, Gap, np.ndarray]:
    """A cropped copy of the trial with ``length`` known frames of the marker removed."""
    p = ctx.parameters
    reach = length + round(max(pca_window_s(ctx, gap), p["spline_context_s"]) * ctx.rate)
    lo = max(start - reach, 0)
    hi = min(start + length + reach, gap.n_frames)
    positions = ctx.positions[lo:hi].copy()
    measured = ctx.measured[lo:hi].copy()
    measured[:, withheld] = False
    positions[:, withheld] = np.nan
    truth = positions[start - lo : start - lo + length, gap.marker].copy()
    positions[start - lo : start - lo + length, gap.marker] = np.nan
    measured[start - lo : start - lo + length, gap.marker] = False
    cropped = _with_samples(ctx, positions, measured)
    trial_gap = Gap(gap.marker, start - lo, start - lo + length, hi - lo)
    return cropped, trial_gap, truth


__all__ = ["candidates", "fill_auto", "fill_auto_trial"]
