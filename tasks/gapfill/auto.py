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

from tasks.gapfill.auto_candidates import (
    AGREED,
    BATCHED,
    RealFills,
    agrees,
    candidates,
    finite_outcome,
)
from tasks.gapfill.auto_decision import agreed_floors, decide
from tasks.gapfill.auto_validation import (
    MeasuredRuns,
    agreed_errors,
    artificial_rigid_fills,
    validated_errors,
    validation_plan,
)
from tasks.gapfill.context import FillContext
from tasks.gapfill.flicker import fill_flicker
from tasks.gapfill.gaps import Gap
from tasks.gapfill.outcome import REASON_NEVER_MEASURED, GapOutcome, unfilled
from tasks.gapfill.rigid import fill_rigid_ls, fill_rigid_ls_many


def fill_auto_trial(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """Fill every gap of a trial: flicker first, in bulk, then each longer gap.

    Gaps up to ``auto_short_gap_s`` get the cubic through two samples either side.
    Those fills then count as measured for choosing neighbours and predictors of the
    longer gaps (their own origin codes are kept), so that a neighbour that flickers
    for a frame during a long gap still helps to fill it.
    """
    short_max = ctx.seconds_to_frames(ctx.settings.auto.short_gap_s)
    short = [g for g in gaps if g.is_interior and g.length <= short_max]
    outcomes: dict[int, GapOutcome] = {}
    positions, measured = ctx.positions.copy(), ctx.measured.copy()
    for outcome in fill_flicker(ctx, short):
        gap = outcome.gap
        outcomes[id(gap)] = outcome
        positions[gap.frames, gap.marker] = outcome.values
        measured[gap.frames, gap.marker] = True
    second = ctx.with_samples(positions, measured, ctx.reference)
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

    Where the spline and the rigid fit agree (``agrees``), only they (and the line,
    where it applies) are validated: the costly others cannot do much better there.
    The interpolating splines of every gap and artificial gap are computed in one
    batch, and so are the rigid fits (``rigid_ls``, ``rigid3``) of the artificial
    gaps (``artificial_rigid_fills``), as the real gaps' rigid fits are.
    """
    reals = []
    for gap, outcome in zip(gaps, rigid, strict=True):
        real = RealFills(ctx, gap, candidates(ctx, gap))
        real.done["rigid_ls"] = finite_outcome(outcome)
        reals.append(real)
    for name, batch in BATCHED.items():
        owners = [r for r in reals if name in r.fillers]
        for real, outcome in zip(owners, batch(ctx, [r.gap for r in owners]), strict=True):
            real.done[name] = finite_outcome(outcome)
    for real in reals:
        if agrees(ctx, real):
            real.fillers = {n: f for n, f in real.fillers.items() if n in AGREED}
            real.agreed = True
    runs = MeasuredRuns(ctx.measured)
    plans = {i: validation_plan(ctx, gap, runs) for i, gap in enumerate(gaps)}
    trials = [
        (i, Gap(gaps[i].marker, start, start + length, gaps[i].n_frames))
        for i, (length, starts) in plans.items()
        for start in starts
    ]
    # by gap, candidate and artificial gap start
    artificial: dict[int, dict[tuple[str, int], GapOutcome]] = {i: {} for i in plans}
    for name in ("rigid_ls", "rigid3", *BATCHED):
        wanted = [(i, trial) for i, trial in trials if name in reals[i].fillers]
        if name in BATCHED:
            fills = BATCHED[name](ctx, [trial for _, trial in wanted])
        else:
            fills = artificial_rigid_fills(ctx, gaps, wanted, name, runs)
        for (i, trial), outcome in zip(wanted, fills, strict=True):
            artificial[i][name, trial.start] = outcome
    # The agreed gaps' errors and floors in one batch each (where artificial gaps fit).
    agreed = [i for i, real in enumerate(reals) if real.agreed and plans[i][1]]
    expected = agreed_errors(ctx, [(reals[i], plans[i], artificial[i]) for i in agreed])
    agreed_expected = dict(zip(agreed, expected, strict=True))
    agreed_floor = dict(zip(agreed, agreed_floors(ctx, [reals[i] for i in agreed]), strict=True))
    outcomes = []
    for i, real in enumerate(reals):
        if i in agreed_expected:
            outcome = decide(ctx, real.gap, real, agreed_expected[i], agreed_floor[i])
        else:
            validated = validated_errors(ctx, real, plans[i], artificial[i])
            outcome = decide(ctx, real.gap, real, validated)
        if real.agreed:
            weighed = ", ".join(real.fillers)
            outcome.details["agreement"] = f"spline and rigid_ls agree: only {weighed} weighed"
        outcomes.append(outcome)
    return outcomes


def _fill_edge(ctx: FillContext, gap: Gap) -> GapOutcome:
    outcome = fill_rigid_ls(ctx, gap)
    if outcome.values is None:
        return unfilled(gap, "auto", outcome.reason or "edge gap")
    outcome.method = "rigid_ls"
    outcome.details["edge"] = "local coordinates held from the one measured side"
    return outcome
