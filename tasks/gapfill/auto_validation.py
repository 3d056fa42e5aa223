"""The combined filler's validation: each candidate's expected error for one gap.

Each candidate fills artificial gaps of the real gap's length cut from the same
marker's measured frames just before and just after it, with the same neighbours
withheld that are missing during it (``validation_plan``, ``MeasuredRuns``). Those have
a known answer, measured at ``auto_validation_rows`` frames spread over each
(``validation_rows``), so each candidate gets an expected error for this marker, this
gap length and this stretch of motion (``validated_errors``; ``agreed_errors`` for many
gaps at once, ``artificial_rigid_fills`` the rigid fits of many artificial gaps in one
batch). Where an artificial gap would leave the PCA candidates less than half the
marker's frames the real fill learns from, each is validated with its own fill of the
real gap standing in as measured.
"""

from __future__ import annotations

import functools

import numpy as np

from schemas.conventions import ORIGIN_RIGID3, ORIGIN_RIGID_LS
from tasks.gapfill.auto_candidates import AGREED, RealFills, pca_window_s
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap
from tasks.gapfill.neighbours import choose_triplet, rigid_neighbours
from tasks.gapfill.outcome import (
    REASON_FEW_NEIGHBOURS,
    REASON_NO_TRIPLET,
    REASON_TOO_LONG,
    GapOutcome,
    unfilled,
)
from tasks.gapfill.rigid import rigid_values

# Measured frames required either side of an artificial gap, so every method sees the
# same kind of edge it sees at the real gap.
_VALIDATION_MARGIN = 4


def validated_errors(
    ctx: FillContext,
    real: RealFills,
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
    gap's ``validation_plan``; ``preset`` holds candidates' fills of the artificial
    gaps already computed, by name and start.
    """
    gap, fillers = real.gap, real.fillers
    withheld = ~ctx.measured[gap.with_edge_frames].all(axis=0)
    withheld[gap.marker] = False
    errors: dict[str, list[float]] = {name: [] for name in fillers}
    # (name, place in its errors, the fill's miss at the rows): measured in one batch below
    misses: list[tuple[str, int, np.ndarray]] = []
    length, starts = plan
    scale = gap.length / length
    rows = validation_rows(length, ctx.settings.auto.validation_rows)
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
            misses.append((name, len(errors[name]), _at_rows(attempt, rows) - truth))
            errors[name].append(np.nan)
    if misses:
        # Each artificial gap's mean 3-D miss over its rows, the same norms and means as
        # one gap at a time.
        means = np.linalg.norm(np.stack([miss for *_, miss in misses]), axis=2).mean(axis=1)
        for (name, place, _), mean in zip(misses, means, strict=True):
            errors[name][place] = float(mean)
    if not starts or not errors:
        return {}
    # (candidate, artificial gap): each row's mean as np.mean of the row alone gives it
    table = np.array(list(errors.values()))
    means, finite = table.mean(axis=1), np.isfinite(table).all(axis=1)
    return {name: scale * float(mean) for name, mean, ok in zip(errors, means, finite, strict=True) if ok}


def agreed_errors(
    ctx: FillContext,
    gaps: list[tuple[RealFills, tuple[int, list[int]], dict[tuple[str, int], GapOutcome]]],
) -> list[dict[str, float]]:
    """``validated_errors`` of the agreed candidates for many gaps at once: for each
    ``(real fills, validation plan, preset artificial fills)`` the mean 3-D error
    (metres) of each candidate over its artificial gaps, scaled to the real gap's
    length, where every artificial gap got a fill."""
    most = ctx.settings.auto.validation_rows
    width = len(AGREED)
    values, truths, groups = [], [], []
    missed: set[int] = set()
    for g, (real, (length, starts), preset) in enumerate(gaps):
        rows = validation_rows(length, most)
        for start in starts:
            truth = ctx.positions[start + rows, real.gap.marker]
            for c, name in enumerate(AGREED):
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
        cells = {name: width * g + c for c, name in enumerate(AGREED) if name in real.fillers}
        expected.append({
            name: float(scale * sums[k] / counts[k])
            for name, k in cells.items()
            if k not in missed and counts[k]
        })
    return expected


def artificial_rigid_fills(
    ctx: FillContext, gaps: list[Gap], trials: list[tuple[int, Gap]], name: str, runs: MeasuredRuns
) -> list[GapOutcome]:
    """The ``name`` (``rigid_ls`` or ``rigid3``) fill of each artificial gap
    ``trials[j] = (i, artificial gap)`` of ``gaps[i]``, in one batch: the fill
    ``validated_errors`` would get from the artificial gap's cropped trial, at the
    artificial gap's ``validation_rows`` only (``details["rows"]``).

    There the neighbours missing during the real gap are withheld, so the usable
    neighbours are the real gap's usable ones also seen through the artificial gap, in
    the same order; and the fit reads only the frames around the artificial gap,
    which the crop leaves as they are in the trial. ``runs`` is the trial's
    ``MeasuredRuns``.
    """
    s = ctx.settings
    max_std, most = s.rigid.max_distance_std_m, s.rigid.ls_max_neighbours
    usable = {i: rigid_neighbours(ctx, gaps[i], max_std) for i, _ in trials}
    longest = ctx.seconds_to_frames(s.rigid.max_gap_s)
    counts = runs.counts
    outcomes: list[GapOutcome | None] = [None] * len(trials)
    batch: list[tuple[int, Gap, np.ndarray]] = []
    for j, (i, trial) in enumerate(trials):
        if trial.length > longest:
            outcomes[j] = unfilled(trial, name, REASON_TOO_LONG)
            continue
        support = trial.with_edge_frames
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
    at = [validation_rows(t.length, s.auto.validation_rows) for _, t, _ in batch]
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
    if spread:
        rows = ((np.arange(most) + 0.5) * length / most).astype(np.int64)
    else:
        rows = np.arange(length)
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
    return cropped.with_samples(positions, measured)


class MeasuredRuns:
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
            column = self.measured[:, marker].view(np.int8)
            edges = np.flatnonzero(np.diff(np.concatenate(([0], column, [0]))))
            self.runs[marker] = edges[0::2], edges[1::2]  # run k is frames starts[k]:stops[k]
        starts, stops = self.runs[marker]
        first, last = starts + _VALIDATION_MARGIN, stops - _VALIDATION_MARGIN - length
        keep = last >= first
        return first[keep], last[keep]


def validation_plan(ctx: FillContext, gap: Gap, runs: MeasuredRuns) -> tuple[int, list[int]]:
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
    ``fits`` allows (``MeasuredRuns.fit_ranges``) before and after the real gap."""
    wanted = ctx.settings.auto.validation_windows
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
    ranges = [np.arange(a, b + 1) for a, b in zip(first, last, strict=True)]
    allowed = np.concatenate(ranges or [[]])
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
    s = ctx.settings
    reach = length + round(max(pca_window_s(ctx, gap), s.spline.context_s) * ctx.rate)
    lo = max(start - reach, 0)
    hi = min(start + length + reach, gap.n_frames)
    positions = ctx.positions[lo:hi].copy()
    measured = ctx.measured[lo:hi].copy()
    measured[:, withheld] = False
    positions[:, withheld] = np.nan
    truth = positions[start - lo : start - lo + length, gap.marker].copy()
    positions[start - lo : start - lo + length, gap.marker] = np.nan
    measured[start - lo : start - lo + length, gap.marker] = False
    cropped = ctx.with_samples(positions, measured)
    trial_gap = Gap(gap.marker, start - lo, start - lo + length, hi - lo)
    return cropped, trial_gap, truth
