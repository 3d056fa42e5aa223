"""What every per-gap filler shares: the trial, its masks, parameters and outcome type."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from tasks.gapfill_gaps import Gap
from tasks.gapfill_rigid import Rigidity, pairwise_rigidity

# Every tunable of every method, with its default. Lengths in metres, times in seconds.
DEFAULT_PARAMETERS: dict[str, Any] = {
    # Interpolation never extrapolates; these cap the gap it will bridge.
    "linear_max_gap_s": 0.25,
    "spline_max_gap_s": 0.5,
    "spline_context_s": 0.25,
    # Roughness penalty (scipy's lam, s^3); None chooses it by generalised
    # cross-validation as Woltring's GCVSPL does, at about forty times the cost.
    "spline_smoothing": 1e-8,
    # Rigid fills: a neighbour whose distance to the marker varies more than this
    # (standard deviation over the trial) is not treated as rigidly attached.
    "rigid_max_distance_std_m": 0.03,
    "rigid_ls_max_neighbours": 6,
    "rigid_carry": "hermite",
    "rigid_slope_frames": 1,
    "rigid_slope_decay_s": 0.6,
    "rigid_max_gap_s": None,
    # Gaps touching a trial end: only rigid fills, short, from tight neighbours.
    "edge_max_gap_s": 0.5,
    "edge_max_distance_std_m": 0.01,
    # PCA (Gløersen and Federolf 2016 style).
    "pca_variance_kept": 0.99999,
    "pca_target_weight": 0.02,
    "pca_distance_scale": 0.2,
    "pca_window_s": None,
    "pca_join_edges": True,
    "pca_solve_missing": True,
    "pca_max_gap_s": None,
    # Combined filler. A gap is filled only when its best fill is expected within
    # per_s x its duration, clamped to [min, max].
    "auto_max_expected_error_m": 0.05,
    "auto_min_expected_error_m": 0.02,
    "auto_max_expected_error_per_s_m": 0.03,
    # Rigid neighbours that bound a fill's error from below (see rigid_error_floor).
    "auto_floor_neighbours": 3,
    "auto_floor_max_std_m": 0.004,
    "auto_short_gap_s": 0.05,
    "auto_long_gap_s": 0.2,
    # Candidates added from auto_long_gap_s on, besides the spline and rigid_ls: any of
    # rigid3, rigid_ls4 (rigid_ls over four neighbours), rigid_pca, pca.
    "auto_long_candidates": ("rigid3", "rigid_pca", "pca"),
    "auto_spline_max_gap_s": 0.5,
    # Linear interpolation is a candidate up to this length: on noisy markers it can
    # beat a spline that follows the noise of the samples around the gap.
    "auto_linear_max_gap_s": 0.25,
    "auto_agreement_m": 0.002,
    "auto_agreement_max_gap_s": 0.5,
    "auto_validation_windows": 2,
    # Frames of an artificial gap where the candidates' errors are measured.
    "auto_validation_rows": 4,
    "auto_pca_window_s": 1.0,
    "auto_pca_max_predictors": 16,
    # Postures a tenth of a second apart differ little; training on frames thinned to
    # this rate costs a fraction and loses almost nothing (None: every frame).
    "auto_pca_training_rate_hz": 40.0,
    "auto_blend_within": 1.5,
}


@dataclass
class GapOutcome:
    """The result for one gap: values ``(gap.length, 3)`` metres, or None and a reason."""

    gap: Gap
    values: np.ndarray | None
    origin: int
    method: str | None
    reason: str | None = None
    details: dict[str, Any] = field(default_factory=dict)


@dataclass
class FillContext:
    """One trial as the fillers see it.

    ``positions`` ``(n_frames, n_points, 3)`` metres, lab frame, NaN where missing;
    ``measured`` the boolean ``(n_frames, n_points)`` mask of measured samples;
    ``reference`` an optional ``(n_ref_frames, n_points, 3)`` static trial.
    Fillers read only measured samples, never another gap's fill, so the order in which
    gaps are filled does not matter. ``neighbours`` remembers each gap's usable rigid
    neighbours, which several candidate methods of one gap ask for.
    """

    positions: np.ndarray
    measured: np.ndarray
    rate: float
    reference: np.ndarray | None
    parameters: dict[str, Any]
    neighbours: dict[tuple, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @cached_property
    def rigidity(self) -> Rigidity:
        """Pairwise distance statistics over the trial pooled with the reference."""
        return pairwise_rigidity(self.positions, self.reference)

    def seconds_to_frames(self, seconds: float | None) -> float:
        """A duration as a frame count; None means no limit (infinite)."""
        return np.inf if seconds is None else seconds * self.rate


def merged_parameters(overrides: dict[str, Any]) -> dict[str, Any]:
    """Defaults updated with ``overrides``; an unknown name is an error, not ignored."""
    unknown = sorted(set(overrides) - set(DEFAULT_PARAMETERS))
    if unknown:
        raise TypeError(f"unknown gap-fill parameter(s): {', '.join(unknown)}")
    return {**DEFAULT_PARAMETERS, **overrides}
