"""The gap filler's provenance record: method, parameters and one entry per gap."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, documented_origin_names
from tasks.gapfill.context import FillContext
from tasks.gapfill.gaps import Gap
from tasks.gapfill.outcome import GapOutcome
from tasks.gapfill.version import ALGORITHM_VERSION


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
    flagged_record = {"flagged": {
        "samples": flagged, "treated_as": "missing", "left_unfilled": flagged_kept,
        "origin_code": ORIGIN_FLAGGED,
    }} if flagged else {}
    return {
        "stage": "gapfill",
        "algorithm_version": ALGORITHM_VERSION,
        "method": method,
        "parameters": {k: _jsonable(v) for k, v in ctx.settings.parameters().items()},
        "rate_hz": float(ctx.rate),
        "reference_frames": 0 if ctx.reference is None else int(ctx.reference.shape[0]),
        "origin_codes": {
            str(code): name for code, name in documented_origin_names(flagged_kept > 0).items()
        },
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
