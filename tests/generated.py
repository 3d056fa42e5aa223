"""Generated sessions the solver tests share: a static and a dynamic trial of one marker
set, occlusion off, and the skeleton calibrated on the static one.

Built once per argument set and shared; callers copy an array before changing it.
"""

from __future__ import annotations

from functools import lru_cache

from schemas.calibration import SkeletonCalibration
from schemas.markerset import MarkerSet, load_markerset
from synthetic.session import SessionOptions, Trial, generate_trial
from tasks.skeleton import calibrate_skeleton


@lru_cache(maxsize=8)
def calibrated_pair(
    markerset: str, *, seed: int, trial: int, trial_seconds: float = 6.0, static_seconds: float = 1.0
) -> tuple[MarkerSet, Trial, Trial, SkeletonCalibration]:
    """``(marker set, static trial, dynamic trial ``trial``, calibration)`` of ``seed``."""
    ms = load_markerset(markerset)
    options = SessionOptions(occlusion=False, trial_seconds=trial_seconds, static_seconds=static_seconds)
    static = generate_trial(ms, seed=seed, index=0, options=options)
    dynamic = generate_trial(ms, seed=seed, index=trial, options=options)
    return ms, static, dynamic, calibrate_skeleton(static.markers_measured, static.labels, ms)
