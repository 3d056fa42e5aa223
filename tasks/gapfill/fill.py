"""Filling a trial's gaps: every gap to the chosen method, the results put together."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MEASURED, ORIGIN_MISSING
from tasks.gapfill.auto import fill_auto, fill_auto_trial
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap, find_gaps, missing_mask
from tasks.gapfill.linear import fill_linear
from tasks.gapfill.outcome import GapOutcome
from tasks.gapfill.pca import fill_pca
from tasks.gapfill.record import gapfill_record
from tasks.gapfill.rigid import fill_rigid3, fill_rigid_ls
from tasks.gapfill.settings import GapFillSettings
from tasks.gapfill.spline import fill_spline

GapFiller = Callable[[FillContext, Gap], GapOutcome]

METHODS: dict[str, GapFiller] = {
    "linear": fill_linear,
    "spline": fill_spline,
    "rigid3": fill_rigid3,
    "rigid_ls": fill_rigid_ls,
    "pca": fill_pca,
    "auto": fill_auto,
}


def fill_gaps(
    positions: np.ndarray,
    *,
    rate: float,
    reference: np.ndarray | None = None,
    method: str = "auto",
    origin: np.ndarray | None = None,
    **params: Any,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill the gaps of one trial.

    Parameters
    ----------
    positions
        float64 ``(n_frames, n_points, 3)``, metres, lab frame, NaN where missing.
    rate
        Frame rate in Hz.
    reference
        Optional static trial ``(n_ref_frames, n_points, 3)``, metres, same points in
        the same order; used with the trial's own frames to judge which markers move
        rigidly together.
    method
        One of ``linear``, ``spline``, ``rigid3``, ``rigid_ls``, ``pca``, ``auto``.
    origin
        Optional uint8 ``(n_frames, n_points)`` codes of ``positions``. Only samples
        coded ``ORIGIN_MEASURED`` are measurements: any other (``ORIGIN_FLAGGED`` above
        all, finite though it is) is missing to the fillers. None: every finite sample
        is measured.
    params
        Overrides of ``DEFAULT_PARAMETERS`` (an unknown name raises TypeError).

    Returns
    -------
    filled
        float64 ``(n_frames, n_points, 3)`` metres; NaN where left unfilled.
    origin
        uint8 ``(n_frames, n_points)``: 0 measured, a method code where filled, 255
        left missing, 254 a flagged sample left unfilled (its coordinates kept).
    """
    filled, codes, _ = fill_gaps_with_report(
        positions, rate=rate, reference=reference, method=method, origin=origin, **params
    )
    return filled, codes


def fill_gaps_with_report(
    positions: np.ndarray,
    *,
    rate: float,
    reference: np.ndarray | None = None,
    method: str = "auto",
    origin: np.ndarray | None = None,
    **params: Any,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """``fill_gaps`` plus its provenance record (see ``gapfill_record``)."""
    given = np.asarray(positions)
    flagged = None
    if origin is not None:
        origin = np.asarray(origin)
        if origin.shape != given.shape[:2] or origin.dtype != np.uint8:
            raise ValueError(
                f"origin must be uint8 {given.shape[:2]}, got {origin.dtype} {origin.shape}"
            )
        flagged = origin == ORIGIN_FLAGGED
        unmeasured = origin != ORIGIN_MEASURED
        if unmeasured.any():
            # The fillers see NaN wherever there is no measurement, whatever is stored.
            positions = np.where(unmeasured[..., None], np.nan, given)
    ctx = _context(positions, rate, reference, params)
    filler = _filler(method)
    filled = ctx.positions.copy()
    codes = np.where(ctx.measured, ORIGIN_MEASURED, ORIGIN_MISSING).astype(np.uint8)
    filled[~ctx.measured] = np.nan
    gaps = find_gaps(~ctx.measured)
    if method == "auto":
        outcomes = fill_auto_trial(ctx, gaps)
    else:
        outcomes = [filler(ctx, gap) for gap in gaps]
    outcomes = [_finite_or_refused(outcome) for outcome in outcomes]
    for outcome in outcomes:
        if outcome.values is not None:
            filled[outcome.gap.frames, outcome.gap.marker] = outcome.values
            codes[outcome.gap.frames, outcome.gap.marker] = outcome.origin
    kept = 0
    if flagged is not None and flagged.any():
        # A flagged sample no method filled shows the recorder's coordinates, coded as such.
        keep = flagged & (codes == ORIGIN_MISSING)
        filled[keep] = given[keep]
        codes[keep] = ORIGIN_FLAGGED
        kept = int(keep.sum())
    n_flagged = int(flagged.sum()) if flagged is not None else 0
    record = gapfill_record(method, ctx, outcomes, flagged=n_flagged, flagged_kept=kept)
    return filled, codes, record


def _finite_or_refused(outcome: GapOutcome) -> GapOutcome:
    """A fill with any non-finite value is not a fill (degenerate geometry, say)."""
    if outcome.values is None or np.isfinite(outcome.values).all():
        return outcome
    reason = "the method gave non-finite values (degenerate neighbour geometry)"
    return GapOutcome(outcome.gap, None, ORIGIN_MISSING, outcome.method, reason)


def _filler(method: str) -> GapFiller:
    if method not in METHODS:
        raise ValueError(f"unknown gap-fill method {method!r}; choose from {sorted(METHODS)}")
    return METHODS[method]


def _context(
    positions: np.ndarray, rate: float, reference: np.ndarray | None, params: dict[str, Any]
) -> FillContext:
    positions = np.asarray(positions)
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"positions must be (n_frames, n_points, 3), got {positions.shape}")
    if positions.dtype != np.float64:
        raise ValueError(f"positions must be float64, got {positions.dtype}")
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate}")
    if reference is not None:
        reference = np.asarray(reference, dtype=np.float64)
        if reference.ndim != 3 or reference.shape[1:] != positions.shape[1:]:
            raise ValueError(
                f"reference must be (n_ref_frames, {positions.shape[1]}, 3), got {reference.shape}"
            )
    measured = ~missing_mask(positions)
    settings = GapFillSettings.from_parameters(params)
    return FillContext(positions, measured, float(rate), reference, settings)
