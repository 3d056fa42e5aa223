"""The combined filler: per gap, the method that does best on the marker's own data.

Flicker (gaps up to ``auto_short_gap_s``) is bridged in bulk by a cubic through two
samples either side; those fills then count as measured when the longer gaps choose
their neighbours. For every longer interior gap the rigid fit is computed, all gaps in
one batch, and so are the rigid fits of the artificial gaps below. A gap up to ``auto_agreement_max_gap_s`` where a quick cubic Hermite segment
and the rigid fit agree within ``auto_agreement_m`` takes their mean. Otherwise the
candidates are the interpolating spline (up to ``auto_spline_max_gap_s``), the rigid
fit, and from ``auto_long_gap_s`` on ``auto_long_candidates`` (the dummy marker, the
PCA in the rigid neighbours' frame, the plain PCA). Each candidate fills artificial gaps
of the same length cut from the same marker's measured frames just before and just after
the real gap, with the same neighbours withheld that are missing during it. Those have a
known answer, so each candidate gets an expected error for this marker, this gap length
and this stretch of motion. Where an artificial gap would leave the PCA candidates less
than half the marker's frames the real fill learns from (a short trial beside a long
gap, a marker with many gaps), each PCA candidate is validated with its own fill of the
real gap standing in as measured, so that it keeps the postures next to the real gap to
learn from. Where a candidate's fill of the real gap breaks the marker's distances to
its tightest neighbours by more, the expected error is raised to that lower bound.
The best is used, or an inverse-variance blend of those close to the best; the gap is
left missing, and the record says why, when the best expected error is above the limit
for its length (``trust_limit_m``) or nothing applies. Real fills are computed only for
the candidates that can win. A gap at a trial end cannot be validated this way (there is
no far edge to join); it is filled only by the rigid fit from tight neighbours, under the
edge limits.
"""

from __future__ import annotations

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
from tasks.gapfill_gaps import Gap
from tasks.gapfill_interp import has_cubic_support, hermite_fill, short_gap_cubic, spline_fill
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

    Short gaps get only the two cheap candidates that are good at that length (the
    spline and the rigid fit); longer gaps get every method: the three-marker dummy
    marker as well as the least-squares fits, because over a long gap one neighbour on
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
        # An interpolating cubic spline through the samples around the gap: the
        # validated candidate, where the quick Hermite segment of the agreement test
        # is too crude.
        values = spline_fill(
            c.positions[:, g.marker], c.measured[:, g.marker], g,
            rate=c.rate, context_s=p["spline_context_s"], smoothing=0,
        )
        if values is None:
            return unfilled(g, "spline", "too few measured samples around the gap")
        return GapOutcome(g, values, ORIGIN_SPLINE, "spline")

    chosen: dict[str, Candidate] = {}
    if gap.length <= ctx.seconds_to_frames(p["auto_spline_max_gap_s"]):
        chosen["spline"] = cubic_spline
    chosen["rigid_ls"] = fill_rigid_ls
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

    The rigid fits (``rigid_ls``, ``rigid3``) of every validated gap's artificial gaps
    are computed up front, one batch each (``_artificial_rigid_fills``), as the real
    gaps' are.
    """
    reals = []
    for gap, outcome in zip(gaps, rigid, strict=True):
        real = _RealFills(ctx, gap, candidates(ctx, gap))
        real.done["rigid_ls"] = _finite(outcome)
        reals.append(real)
    agreed = [_agreed_blend(ctx, real.gap, real) for real in reals]
    plans = {i: _validation_plan(ctx, gaps[i]) for i, a in enumerate(agreed) if a is None}
    trials = [
        (i, Gap(gaps[i].marker, start, start + length, gaps[i].n_frames))
        for i, (length, starts) in plans.items()
        for start in starts
    ]
    # by gap, candidate and artificial gap start
    artificial: dict[int, dict[tuple[str, int], GapOutcome]] = {i: {} for i in plans}
    for name in ("rigid_ls", "rigid3"):
        wanted = [(i, trial) for i, trial in trials if name in reals[i].fillers]
        for (i, trial), outcome in zip(wanted, _artificial_rigid_fills(ctx, gaps, wanted, name), strict=True):
            artificial[i][name, trial.start] = outcome
    outcomes = []
    for i, (real, blend) in enumerate(zip(reals, agreed, strict=True)):
        if blend is not None:
            outcomes.append(blend)
            continue
        expected = _validated_errors(ctx, real, plans[i], artificial[i])
        outcomes.append(_decide(ctx, real.gap, real, expected))
    return outcomes


def _agreed_blend(ctx: FillContext, gap: Gap, real: _RealFills) -> GapOutcome | None:
    """For a gap up to ``auto_agreement_max_gap_s`` where the spline and the rigid fit
    agree, their mean.

    Two methods built on independent evidence (the marker's own path, its neighbours)
    that agree within ``auto_agreement_m`` everywhere in the gap leave little to
    validate: each would have to be wrong in the same way. This saves the validation
    for the gaps that need it.
    """
    p = ctx.parameters
    if gap.length > ctx.seconds_to_frames(p["auto_agreement_max_gap_s"]):
        return None
    if "spline" not in real.fillers or "rigid_ls" not in real.fillers:
        return None
    rigid = real.get("rigid_ls")
    if rigid is None:
        return None
    spline = hermite_fill(ctx.positions[:, gap.marker], ctx.measured[:, gap.marker], gap)
    spread = float(np.linalg.norm(spline - rigid.values, axis=1).max())
    if spread > p["auto_agreement_m"]:
        return None
    details = {"selection": "spline and rigid_ls agree", "spread_m": round(spread, 6)}
    mean = 0.5 * (spline + rigid.values)
    return GapOutcome(gap, mean, ORIGIN_COMBINED, "combined", None, details)


def _fill_edge(ctx: FillContext, gap: Gap) -> GapOutcome:
    outcome = fill_rigid_ls(ctx, gap)
    if outcome.values is None:
        return unfilled(gap, "auto", outcome.reason or "edge gap")
    outcome.method = "rigid_ls"
    outcome.details["edge"] = "local coordinates held from the one measured side"
    return outcome


def _decide(
    ctx: FillContext, gap: Gap, real: _RealFills, expected: dict[str, float]
) -> GapOutcome:
    """Pick or blend by expected error; refuse when nothing is trustworthy.

    A candidate's expected error is the larger of its validated error and the error
    its real fill must at least have, judged by the marker's distances to its rigid
    neighbours (``rigid_error_floor``): validation near the gap cannot see a posture
    that occurs only inside it, but a fill that breaks the body's rigid distances
    shows it. Real fills are computed best-validated first, and only until no
    remaining candidate could rank higher, so losers are never run on the real gap.
    """
    p = ctx.parameters
    adjusted, floors = _adjusted_errors(ctx, gap, real, expected)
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
    ctx: FillContext, gap: Gap, real: _RealFills, expected: dict[str, float]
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
    order = ("rigid_ls", "rigid3", "rigid_pca", "pca", "rigid_ls4", "spline")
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
    p = ctx.parameters
    rigidity = ctx.rigidity
    neighbours = rigid_neighbours(ctx, gap, p["rigid_max_distance_std_m"])[: p["auto_floor_neighbours"]]
    # Only neighbours on the marker's own segment: a pair that merely varies little over
    # the trial may still part in a posture seen only inside the gap.
    tight = rigidity.distance_std[gap.marker, neighbours] <= p["auto_floor_max_std_m"]
    neighbours = neighbours[tight]
    if neighbours.size == 0:
        return 0.0
    mean = rigidity.distance_mean[gap.marker, neighbours]
    band = 3.0 * rigidity.distance_std[gap.marker, neighbours]
    distance = np.linalg.norm(ctx.positions[gap.frames][:, neighbours] - values[:, None, :], axis=2)
    excess = np.clip(np.abs(distance - mean) - band, 0.0, None)
    return float(excess.max(axis=1).mean())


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
    """Mean 3-D error (metres) of each method over artificial gaps near the real one.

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
    for start in starts:
        trial_ctx, trial_gap, truth = _artificial_gap(ctx, gap, start, length, withheld)
        short = _training_share(ctx, gap, start, length) < _STAND_IN_SHARE
        for name, fill in fillers.items():
            if (name, start) in preset:
                attempt = preset[name, start]
            else:
                use = trial_ctx
                if short and name in _TRAINED:
                    own = real.get(name)
                    if own is not None:
                        use = _with_stand_in(trial_ctx, trial_gap, gap, start, own.values)
                attempt = fill(use, trial_gap)
            if attempt.values is None:
                errors[name].append(np.inf)
            else:
                errors[name].append(float(np.linalg.norm(attempt.values - truth, axis=1).mean()))
    return {
        name: scale * float(np.mean(e)) for name, e in errors.items() if e and np.isfinite(e).all()
    }


def _artificial_rigid_fills(
    ctx: FillContext, gaps: list[Gap], trials: list[tuple[int, Gap]], name: str
) -> list[GapOutcome]:
    """The ``name`` (``rigid_ls`` or ``rigid3``) fill of each artificial gap
    ``trials[j] = (i, artificial gap)`` of ``gaps[i]``, in one batch: the fill
    ``_validated_errors`` would get from the artificial gap's cropped trial.

    There the neighbours missing during the real gap are withheld, so the usable
    neighbours are the real gap's usable ones also seen through the artificial gap, in
    the same order; and the fit reads only the frames around the artificial gap,
    which the crop leaves as they are in the trial.
    """
    p = ctx.parameters
    max_std, most = p["rigid_max_distance_std_m"], p["rigid_ls_max_neighbours"]
    usable = {i: rigid_neighbours(ctx, gaps[i], max_std) for i, _ in trials}
    outcomes: list[GapOutcome | None] = [None] * len(trials)
    batch: list[tuple[int, Gap, np.ndarray]] = []
    for j, (i, trial) in enumerate(trials):
        if trial.length > ctx.seconds_to_frames(p["rigid_max_gap_s"]):
            outcomes[j] = unfilled(trial, name, REASON_TOO_LONG)
            continue
        seen = usable[i][ctx.measured[support_frames(trial)][:, usable[i]].all(axis=0)]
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
    values = rigid_values(ctx, [t for _, t, _ in batch], [n for _, _, n in batch], kind)
    for (j, trial, neighbours), fill in zip(batch, values, strict=True):
        details = {"neighbours": neighbours.tolist()}
        outcomes[j] = GapOutcome(trial, fill, origin, name, details=details)
    return outcomes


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


def _validation_plan(ctx: FillContext, gap: Gap) -> tuple[int, list[int]]:
    """Length and start frames of the artificial gaps for a real one.

    The real gap's length when such a stretch of measured frames exists near it; in a
    trial too short for that, a half or a quarter of it, which still shows which method
    follows this marker best.
    """
    for length in (gap.length, gap.length // 2, gap.length // 4):
        if length < 2:
            break
        starts = _validation_starts(ctx, gap, length)
        if starts:
            return length, starts
    return gap.length, []


def _validation_starts(ctx: FillContext, gap: Gap, length: int) -> list[int]:
    """Start frames of artificial gaps of ``length`` frames: the nearest fits before
    and after the real gap."""
    wanted = ctx.parameters["auto_validation_windows"]
    marker_measured = ctx.measured[:, gap.marker]
    span = length + 2 * _VALIDATION_MARGIN
    # A run of ``span`` measured frames starting at s: all ones in a rolling sum.
    cumulative = np.r_[0, np.cumsum(marker_measured)]
    fits = np.flatnonzero(cumulative[span:] - cumulative[:-span] == span) + _VALIDATION_MARGIN
    before = fits[fits + length + _VALIDATION_MARGIN <= gap.start - 1]
    after = fits[fits - _VALIDATION_MARGIN >= gap.stop + 1]
    starts: list[int] = []
    if before.size:
        starts.append(int(before[-1]))
    if after.size:
        starts.append(int(after[0]))
    # Farther ones only when one side has none.
    pool = np.r_[before[::-1][1:], after[1:]]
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
