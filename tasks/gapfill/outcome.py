"""What a filler returns for one gap, and the refusals every method shares."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas.conventions import ORIGIN_MISSING
from tasks.gapfill.gaps import Gap

if TYPE_CHECKING:
    from tasks.gapfill.context import FillContext

REASON_EDGE_INTERPOLATION = "gap touches a trial end: interpolation would extrapolate"
REASON_TOO_LONG = "gap longer than the method's maximum"
REASON_FEW_NEIGHBOURS = "fewer than three usable neighbours"
REASON_NO_TRIPLET = "no three usable neighbours span a plane"
REASON_NEVER_MEASURED = "marker never measured in the trial"
REASON_EDGE_LOOSE = "gap touches a trial end and no tight rigid neighbours are available"
REASON_EDGE_TOO_LONG = "gap touches a trial end and is longer than the edge maximum"


@dataclass
class GapOutcome:
    """The result for one gap: values ``(gap.length, 3)`` metres, or None and a reason."""

    gap: Gap
    values: np.ndarray | None
    origin: int
    method: str | None
    reason: str | None = None
    details: dict[str, Any] = field(default_factory=dict)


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
