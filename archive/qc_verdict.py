"""The QC verdict of one capture: its measures, taken from the archived arrays, and
pass / warn / fail against the thresholds declared in ``schemas/qc_thresholds.py``.

Both steps are pure: :func:`capture_measures` takes arrays and returns numbers,
:func:`judge` takes numbers and returns the verdict with its reasons.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.qc_thresholds import QC_THRESHOLDS, QC_THRESHOLDS_VERSION, VERDICTS, QCThreshold


def fill_mask(origin: np.ndarray) -> np.ndarray:
    """``(F, P)`` bool: the samples of ``origin`` ``(F, P)`` uint8 that a gap filler
    made (neither measured, nor missing, nor flagged by the recorder)."""
    origin = np.asarray(origin)
    return ~np.isin(origin, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED))


def longest_run(mask: np.ndarray) -> int:
    """The longest run of True down the first axis of ``mask`` ``(F, P)`` bool, in
    samples, over every column (0 when none is True)."""
    mask = np.asarray(mask, bool)
    if mask.size == 0:
        return 0
    # The columns end to end, each closed by a False, so that no run crosses into the
    # next; then every run's start and end at once rather than a step per frame.
    closed = np.zeros((mask.shape[1], mask.shape[0] + 1), np.int8)
    closed[:, :-1] = mask.T
    edges = np.flatnonzero(np.diff(np.concatenate(([0], closed.ravel(), [0]))))
    return int((edges[1::2] - edges[::2]).max()) if edges.size else 0


def bone_length_swing(world_positions: np.ndarray, parents: Sequence[int]) -> float:
    """The largest range (max - min over frames) of one bone's length, metres.

    world_positions ``(F, J, 3)`` metres, lab frame, NaN where unsolved; ``parents``
    ``(J,)`` each joint's parent index (-1 for the root). NaN when no bone is solved
    in any frame."""
    p = np.asarray(world_positions, float)
    bones = [j for j, parent in enumerate(parents) if parent >= 0]
    if not bones or p.shape[0] == 0:
        return float("nan")
    idx = np.array(bones)
    lengths = np.linalg.norm(p[:, idx] - p[:, np.asarray(parents)[idx]], axis=2)
    solved = np.isfinite(lengths).any(axis=0)
    if not solved.any():
        return float("nan")
    lengths = lengths[:, solved]
    return float(np.max(np.nanmax(lengths, axis=0) - np.nanmin(lengths, axis=0)))


def capture_measures(*, rate: float, filled_origin: np.ndarray | None = None,
                     body_markers: np.ndarray | None = None, marker_rms: np.ndarray | None = None,
                     world_positions: np.ndarray | None = None,
                     parents: Sequence[int] | None = None) -> dict[str, float | None]:
    """The measures :data:`~schemas.qc_thresholds.QC_THRESHOLDS` judge, None where the
    capture has no input for them.

    rate Hz; filled_origin ``(F, P)`` uint8, the marker samples' origin codes after gap
    filling, of which only the columns ``body_markers`` ``(P,)`` bool count (markers
    on the body: not unlabelled trajectories nor a model's virtual points, see
    ``schemas.point_groups``; all when None); marker_rms ``(F,)`` metres per frame
    (the solved skeleton's markers against
    the measured ones); world_positions ``(F, J, 3)`` metres with ``parents`` ``(J,)``,
    the solved joints. Returned in the thresholds' units: mm, percent, seconds.
    """
    out: dict[str, float | None] = dict.fromkeys(t.measure for t in QC_THRESHOLDS)
    origin = None if filled_origin is None else np.asarray(filled_origin)
    if origin is not None and body_markers is not None:
        origin = origin[:, np.asarray(body_markers, bool)]
    if origin is not None and origin.size:
        filled = fill_mask(origin)
        out["filled_percent"] = 100.0 * float(filled.mean())
        out["unfilled_percent"] = 100.0 * float(np.isin(origin, (ORIGIN_MISSING, ORIGIN_FLAGGED)).mean())
        out["longest_fill_s"] = longest_run(filled) / rate
    if marker_rms is not None:
        rms = np.asarray(marker_rms, float)
        rms = rms[np.isfinite(rms)]
        out["marker_rms_median_mm"] = float(np.median(rms)) * 1000 if rms.size else None
    if world_positions is not None and parents is not None:
        swing = bone_length_swing(world_positions, parents)
        out["bone_length_swing_mm"] = swing * 1000 if np.isfinite(swing) else None
    return out


@dataclass(frozen=True)
class Verdict:
    """``verdict`` pass, warn, fail, or None when no measure could be taken; one
    reason per measure, worst first."""

    verdict: str | None
    reasons: tuple[str, ...]
    levels: Mapping[str, str | None]

    def to_dict(self, measures: Mapping[str, float | None]) -> dict[str, Any]:
        """The record written to ``qc.json``."""
        return {
            "verdict": self.verdict,
            "reasons": list(self.reasons),
            "thresholds_version": QC_THRESHOLDS_VERSION,
            "measures": {
                t.measure: {"value": measures.get(t.measure), "unit": t.unit, "label": t.label,
                            "warn_above": t.warn_above, "fail_above": t.fail_above,
                            "level": self.levels.get(t.measure)}
                for t in QC_THRESHOLDS},
        }


def measure_level(value: float | None, threshold: QCThreshold) -> str | None:
    """pass at or below ``warn_above``, warn up to ``fail_above``, fail beyond; None
    for a measure not taken (None or NaN)."""
    if value is None or not np.isfinite(value):
        return None
    if value > threshold.fail_above:
        return "fail"
    if value > threshold.warn_above:
        return "warn"
    return "pass"


def _number(value: float, unit: str) -> str:
    return f"{value:.3g} {unit}" if unit != "%" else f"{value:.3g} %"


def judge(measures: Mapping[str, float | None], thresholds: Sequence[QCThreshold] = QC_THRESHOLDS) -> Verdict:
    """The verdict of ``measures`` (measure name to value in its threshold's unit, None
    when not taken): the worst level of the measures taken, with a reason for each."""
    levels: dict[str, str | None] = {}
    reasons: list[tuple[int, str]] = []
    for t in thresholds:
        value = measures.get(t.measure)
        level = measure_level(value, t)
        levels[t.measure] = level
        if level is None:
            reasons.append((-1, f"{t.label}: not measured"))
        elif level == "pass":
            reasons.append((0, f"{t.label} {_number(value, t.unit)}: within {_number(t.warn_above, t.unit)}"))
        else:
            limit = t.warn_above if level == "warn" else t.fail_above
            reasons.append((VERDICTS.index(level), f"{t.label} {_number(value, t.unit)}: above "
                            f"{_number(limit, t.unit)} ({level})"))
    taken = [VERDICTS.index(level) for level in levels.values() if level is not None]
    verdict = VERDICTS[max(taken)] if taken else None
    reasons.sort(key=lambda r: -r[0])
    return Verdict(verdict, tuple(text for _, text in reasons), levels)
