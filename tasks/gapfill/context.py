"""One trial as every per-gap filler sees it: its samples, masks and settings."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from tasks.gapfill.neighbours import Rigidity, pairwise_rigidity
from tasks.gapfill.settings import GapFillSettings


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
    settings: GapFillSettings
    neighbours: dict[tuple, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    @cached_property
    def rigidity(self) -> Rigidity:
        """Pairwise distance statistics over the trial pooled with the reference."""
        return pairwise_rigidity(self.positions, self.reference)

    def seconds_to_frames(self, seconds: float | None) -> float:
        """A duration as a frame count; None means no limit (infinite)."""
        return np.inf if seconds is None else seconds * self.rate

    def with_samples(
        self, positions: np.ndarray, measured: np.ndarray, reference: np.ndarray | None = None
    ) -> FillContext:
        """A context over other samples that keeps this one's rigidity: rigidity is a
        property of the whole trial, and judging it again on changed or cropped samples
        would differ from what the real gap gets."""
        other = FillContext(positions, measured, self.rate, reference, self.settings)
        other.__dict__["rigidity"] = self.rigidity
        return other
