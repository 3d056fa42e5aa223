"""Gap filling: every missing marker sample filled by a named method, or left missing.

Positions are float64 ``(n_frames, n_points, 3)`` in metres, lab frame, NaN where a
sample is missing. Each filled sample gets the origin code of the method that produced
it (``schemas.conventions``): 1 linear, 2 spline, 3 rigid-3, 4 rigid-LS, 5 PCA,
6 combined (a weighted blend of several methods); 0 stays measured and 255 marks a
sample left missing. Measured samples are returned bit-identical.

Flagged samples (``ORIGIN_FLAGGED``, 254: the recorder flagged them invalid and ingest
admitted their coordinates) are missing to the fillers: given the ``origin`` codes, only
samples coded measured are read, a flagged sample is a gap like any other, and a fill
over it gets its method's code. One left unfilled keeps the recorder's coordinates and
its code 254, so the archive still shows what the recorder stored there.

Methods
    ``linear``, ``spline``
        Interpolation along the marker's own path; interior gaps only, each with a
        maximum gap length.
    ``rigid3``
        The founding paper's dummy marker: a local frame from the three neighbours that
        move most rigidly with the marker (least variation of distances over the trial
        and the static reference), the marker's local coordinates carried across the gap
        from both edges, the frame rebuilt in every frame.
    ``rigid_ls``
        The same with a weighted least-squares (Kabsch) frame over more neighbours.
    ``pca``
        Marker intercorrelations from a principal component analysis of the trial
        (after Gløersen and Federolf 2016), joined to the measured path at both ends.
    ``auto``
        Flicker (gaps up to ``auto_short_gap_s``) is bridged by a cubic through two
        samples either side, in bulk. For a longer gap the interpolating spline and the
        rigid fit are computed; where the gap is up to ``auto_agreement_max_gap_s``
        and the two agree within ``auto_agreement_m`` only they (and up to
        ``auto_linear_max_gap_s`` the straight line) are weighed. Otherwise every
        applicable method (also the line for short gaps, and from ``auto_long_gap_s`` on
        the dummy marker and both PCAs) is. Each is run on artificial gaps of the same length cut from the
        marker's own measured frames next to the real gap, and its error measured at
        ``auto_validation_rows`` frames spread over each. A candidate's expected error
        is that validated error, or more where its fill of the real gap breaks the
        marker's distances to its tightest neighbours (a lower bound on its error).
        The best, or an inverse-variance blend of those close to the best, is used;
        the gap is left missing, with the reason in the record, when even the best is
        expected to be worse than a limit that grows with the gap's length
        (``auto_max_expected_error_per_s_m``, between ``auto_min_expected_error_m`` and
        ``auto_max_expected_error_m``).

Gaps that touch either end of the trial cannot be interpolated; they are filled only by
rigid methods from tightly rigid neighbours, and only up to ``edge_max_gap_s``.
With fewer than three usable neighbours the rigid methods do not fill.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from schemas.conventions import (
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    documented_origin_names,
)
from tasks.gapfill_auto import fill_auto, fill_auto_trial
from tasks.gapfill_context import DEFAULT_PARAMETERS, FillContext, GapOutcome, merged_parameters
from tasks.gapfill_gaps import Gap, find_gaps, missing_mask
from tasks.gapfill_methods import fill_linear, fill_pca, fill_rigid3, fill_rigid_ls, fill_spline

# 1.3.0: where the spline and the rigid fit agree, the two are validated and chosen or
# blended, no longer averaged unvalidated; the straight line is a candidate for gaps up
# to 0.25 s (noisy markers); every candidate's validation error is measured at a few
# frames spread over each artificial gap; the PCA's shrinkage is undone with a capped
# gain (min_resolved), not a near-singular solve that magnified rounding 1e6 times.
ALGORITHM_VERSION = "1.3.0"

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
            raise ValueError(f"origin must be uint8 {given.shape[:2]}, got {origin.dtype} {origin.shape}")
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
    record = gapfill_record(method, ctx, outcomes, flagged=int(flagged.sum()) if flagged is not None else 0,
                            flagged_kept=kept)
    return filled, codes, record


def _finite_or_refused(outcome: GapOutcome) -> GapOutcome:
    """A fill with any non-finite value is not a fill (degenerate geometry, say)."""
    if outcome.values is None or np.isfinite(outcome.values).all():
        return outcome
    reason = "the method gave non-finite values (degenerate neighbour geometry)"
    return GapOutcome(outcome.gap, None, ORIGIN_MISSING, outcome.method, reason)


def gapfill_record(method: str, ctx: FillContext, outcomes: list[GapOutcome], *, flagged: int = 0,
                   flagged_kept: int = 0) -> dict[str, Any]:
    """JSON-serialisable provenance: method, parameters and one entry per gap.

    Each gap entry gives the marker index, first missing frame, length in frames,
    where it lies (``interior``, ``leading``, ``trailing`` or ``whole``), the method that
    filled it and its origin code, or ``null`` and the reason it was left missing.
    ``flagged`` samples (``ORIGIN_FLAGGED``) were gaps to the fillers; ``flagged_kept``
    of them were left unfilled with the recorder's coordinates. Both are recorded only
    when there were any.
    """
    gaps = [_gap_entry(outcome) for outcome in outcomes]
    filled_by = Counter(entry["method"] for entry in gaps if entry["filled"])
    flagged_record = {"flagged": {"samples": flagged, "treated_as": "missing", "left_unfilled": flagged_kept,
                                  "origin_code": ORIGIN_FLAGGED}} if flagged else {}
    return {
        "stage": "gapfill",
        "algorithm_version": ALGORITHM_VERSION,
        "method": method,
        "parameters": {k: _jsonable(v) for k, v in ctx.parameters.items()},
        "rate_hz": float(ctx.rate),
        "reference_frames": 0 if ctx.reference is None else int(ctx.reference.shape[0]),
        "origin_codes": {str(code): name for code, name in documented_origin_names(flagged_kept > 0).items()},
        "summary": {
            "gaps": len(gaps),
            "gaps_filled": sum(entry["filled"] for entry in gaps),
            "gaps_unfilled": sum(not entry["filled"] for entry in gaps),
            "samples_filled": sum(entry["length"] for entry in gaps if entry["filled"]),
            "samples_unfilled": sum(entry["length"] for entry in gaps if not entry["filled"]),
            "gaps_by_method": dict(sorted(filled_by.items())),
        },
        **flagged_record,
        "gaps": gaps,
    }


def _gap_entry(outcome: GapOutcome) -> dict[str, Any]:
    gap = outcome.gap
    filled = outcome.values is not None
    return {
        "marker": gap.marker,
        "start": gap.start,
        "length": gap.length,
        "position": _position(gap),
        "filled": filled,
        "method": outcome.method if filled else None,
        "tried": outcome.method,
        "origin": int(outcome.origin),
        "reason": outcome.reason,
        **{k: _jsonable(v) for k, v in outcome.details.items()},
    }


def _position(gap: Gap) -> str:
    if gap.is_leading and gap.is_trailing:
        return "whole"
    if gap.is_leading:
        return "leading"
    return "trailing" if gap.is_trailing else "interior"


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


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
    return FillContext(positions, measured, float(rate), reference, merged_parameters(params))


__all__ = [
    "ALGORITHM_VERSION",
    "DEFAULT_PARAMETERS",
    "METHODS",
    "fill_gaps",
    "fill_gaps_with_report",
    "gapfill_record",
]
