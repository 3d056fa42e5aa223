"""The combined filler's candidates: which methods it weighs for a gap, and their fills.

Short gaps get the cheap candidates that are good at that length, longer gaps every
method (see ``candidates``). The candidates' fills of a real gap are computed when the
decision first asks for them (``RealFills``); the spline's and the line's, of real and
artificial gaps alike, in batches (``BATCHED``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap
from tasks.gapfill.linear import linear_fill, linear_fills, linear_outcome
from tasks.gapfill.outcome import GapOutcome
from tasks.gapfill.pca import PcaRecipe, pca_recipe, run_pca
from tasks.gapfill.rigid import fill_rigid3, fill_rigid_ls
from tasks.gapfill.rigid_pca import fill_rigid_pca
from tasks.gapfill.spline import interpolating_spline_fills, spline_fill, spline_outcome

Candidate = Callable[[FillContext, Gap], GapOutcome]


def candidates(ctx: FillContext, gap: Gap) -> dict[str, Candidate]:
    """The methods the combined filler weighs for a gap of this length, by name.

    Short gaps get only the cheap candidates that are good at that length (the
    spline, the rigid fit and, up to ``auto_linear_max_gap_s``, the straight line,
    which noisy markers can favour); longer gaps get every method: the three-marker
    dummy marker as well as the least-squares fits, because over a long gap one neighbour on
    the next segment can pull a six-marker fit where the three most mutually rigid
    neighbours stay true.
    """
    s = ctx.settings

    def recipe(c: FillContext, g: Gap) -> PcaRecipe:
        return pca_recipe(
            c, pca_window_s(c, g), s.auto.pca_max_predictors, s.auto.pca_training_rate_hz
        )

    def windowed_pca(c: FillContext, g: Gap) -> GapOutcome:
        return run_pca(c, g, recipe(c, g))

    def rigid_pca(c: FillContext, g: Gap) -> GapOutcome:
        return fill_rigid_pca(c, g, recipe(c, g))

    def rigid_ls_few(c: FillContext, g: Gap) -> GapOutcome:
        return fill_rigid_ls(c, g, max_neighbours=4)

    def cubic_spline(c: FillContext, g: Gap) -> GapOutcome:
        # An interpolating cubic spline through the samples around the gap (the
        # batched fills of fill_auto_trial give the same within rounding).
        values = spline_fill(
            c.positions[:, g.marker], c.measured[:, g.marker], g,
            rate=c.rate, context_s=s.spline.context_s, smoothing=0,
        )
        return spline_outcome(g, values)

    def straight(c: FillContext, g: Gap) -> GapOutcome:
        return linear_outcome(g, linear_fill(c.positions[:, g.marker], g))

    chosen: dict[str, Candidate] = {}
    if gap.length <= ctx.seconds_to_frames(s.auto.spline_max_gap_s):
        chosen["spline"] = cubic_spline
    chosen["rigid_ls"] = fill_rigid_ls
    if gap.length <= ctx.seconds_to_frames(s.auto.linear_max_gap_s):
        chosen["linear"] = straight
    if gap.length >= ctx.seconds_to_frames(s.auto.long_gap_s):
        extra = {
            "rigid3": fill_rigid3,
            "rigid_ls4": rigid_ls_few,
            "rigid_pca": rigid_pca,
            "pca": windowed_pca,
        }
        chosen.update({n: extra[n] for n in s.auto.long_candidates})
    return chosen


def pca_window_s(ctx: FillContext, gap: Gap) -> float:
    """Training reach either side of a gap: ``auto_pca_window_s``, or twice the gap
    when that is longer (a long gap needs postures from a longer stretch of motion)."""
    return max(ctx.settings.auto.pca_window_s, 2.0 * gap.length / ctx.rate)


def finite_outcome(outcome: GapOutcome) -> GapOutcome | None:
    """The outcome where it is a fill with finite values throughout, else None."""
    if outcome.values is not None and np.isfinite(outcome.values).all():
        return outcome
    return None


class RealFills:
    """The candidates' fills of the real gap, each computed when first asked for:
    most candidates lose the validation, and their real fill is never needed."""

    def __init__(self, ctx: FillContext, gap: Gap, fillers: dict[str, Candidate]) -> None:
        self.ctx, self.gap, self.fillers = ctx, gap, fillers
        self.done: dict[str, GapOutcome | None] = {}
        self.agreed = False

    def get(self, name: str) -> GapOutcome | None:
        """The named candidate's finite fill, or None where it does not apply."""
        if name not in self.done:
            self.done[name] = finite_outcome(self.fillers[name](self.ctx, self.gap))
        return self.done[name]


# Where the spline and the rigid fit agree, the candidates validated (those that apply).
AGREED = ("spline", "rigid_ls", "linear")


def agrees(ctx: FillContext, real: RealFills) -> bool:
    """True for a gap up to ``auto_agreement_max_gap_s`` where the interpolating
    spline and the rigid fit agree within ``auto_agreement_m`` everywhere.

    Two methods built on independent evidence (the marker's own path, its neighbours)
    that agree that closely leave the costly others little room to do better, so only
    the two (and the line) are weighed; which is nearest the truth still differs from
    gap to gap.
    """
    s = ctx.settings
    if real.gap.length > ctx.seconds_to_frames(s.auto.agreement_max_gap_s):
        return False
    spline, rigid = real.done.get("spline"), real.done.get("rigid_ls")
    if spline is None or rigid is None:
        return False
    return float(np.linalg.norm(spline.values - rigid.values, axis=1).max()) <= s.auto.agreement_m


def _spline_fills(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """The spline candidate's fills of many gaps, real or artificial, in one batch.

    An artificial gap's spline reads only the marker's own samples within the spline's
    context, all of which its cropped trial keeps as they are in the trial.
    """
    values = interpolating_spline_fills(
        ctx.positions, ctx.measured, gaps, rate=ctx.rate, context_s=ctx.settings.spline.context_s
    )
    return [spline_outcome(g, v) for g, v in zip(gaps, values, strict=True)]


def _linear_fills(ctx: FillContext, gaps: list[Gap]) -> list[GapOutcome]:
    """The straight line's fills of many gaps, real or artificial, in one batch."""
    values = linear_fills(ctx.positions, gaps)
    return [linear_outcome(g, v) for g, v in zip(gaps, values, strict=True)]


# The candidates filled in one batch for every gap, real and artificial, that has them.
BATCHED: dict[str, Callable[[FillContext, list[Gap]], list[GapOutcome]]] = {
    "spline": _spline_fills,
    "linear": _linear_fills,
}
