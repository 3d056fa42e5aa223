"""Finding gaps: maximal runs of missing frames in one marker's trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasks.kinematics import nan_rows


@dataclass(frozen=True)
class Gap:
    """One run of missing samples of one marker.

    ``start`` is the first missing frame and ``stop`` one past the last, as frame indices
    into the trial (0-based). ``n_frames`` is the trial's length, so a gap knows whether
    it touches either end of the trial.
    """

    marker: int
    start: int
    stop: int
    n_frames: int

    @property
    def length(self) -> int:
        """Number of missing frames."""
        return self.stop - self.start

    @property
    def is_leading(self) -> bool:
        """True when the gap starts at the trial's first frame."""
        return self.start == 0

    @property
    def is_trailing(self) -> bool:
        """True when the gap runs to the trial's last frame."""
        return self.stop == self.n_frames

    @property
    def is_interior(self) -> bool:
        """True when the marker is measured on both sides of the gap."""
        return not (self.is_leading or self.is_trailing)

    @property
    def frames(self) -> slice:
        """The gap's frames as a slice along the time axis."""
        return slice(self.start, self.stop)

    @property
    def with_edge_frames(self) -> slice:
        """The gap's frames plus the measured frame on each side that exists."""
        return slice(max(self.start - 1, 0), min(self.stop + 1, self.n_frames))


def missing_mask(positions: np.ndarray) -> np.ndarray:
    """Boolean ``(n_frames, n_points)``: True where any coordinate is NaN.

    ``positions`` is ``(n_frames, n_points, 3)``; a sample with any NaN coordinate is
    treated as missing as a whole.
    """
    return nan_rows(positions)


def find_gaps(missing: np.ndarray) -> list[Gap]:
    """Every maximal run of True in each column of ``missing`` ``(n_frames, n_points)``.

    Gaps are ordered by marker, then by start frame.
    """
    n_frames, n_points = missing.shape
    padded = np.zeros((n_frames + 2, n_points), dtype=np.int8)
    padded[1:-1] = missing
    steps = np.diff(padded, axis=0)
    gaps: list[Gap] = []
    for marker in range(n_points):
        starts = np.flatnonzero(steps[:, marker] == 1)
        stops = np.flatnonzero(steps[:, marker] == -1)
        gaps.extend(
            Gap(marker, int(a), int(b), n_frames) for a, b in zip(starts, stops, strict=True)
        )
    return gaps


def ramps(counts: np.ndarray) -> np.ndarray:
    """0, 1, ..., counts[i] - 1 for every i in turn, one array: the positions within
    their own gap of many gaps' frames laid end to end."""
    return np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
