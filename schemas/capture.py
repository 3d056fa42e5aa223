"""The canonical capture carrier: one C3D trial as the pipeline sees it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MEASURED, ORIGIN_MISSING

POINT_KIND_MARKER = "marker"
# Non-marker kinds follow the C3D POINT group's label lists (Vicon model outputs).
POINT_KINDS_NON_MARKER = ("angle", "force", "moment", "power", "scalar", "reaction")


def marker_indices_of(point_kinds: tuple[str, ...] | list[str]) -> np.ndarray:
    """Indices ``(n_markers,)`` int64 of the points of kind ``marker`` (physical or
    virtual markers, not model outputs)."""
    return np.array([i for i, k in enumerate(point_kinds) if k == POINT_KIND_MARKER], dtype=np.int64)


def flagged_as_missing(positions: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Samples the recorder flagged invalid, turned into missing ones for computing.

    positions ``(n_frames, n_points, 3)`` float64 metres, lab frame; origin
    ``(n_frames, n_points)`` uint8 codes. Returns ``(positions, origin)`` where every
    ``ORIGIN_FLAGGED`` sample is NaN and ``ORIGIN_MISSING``: a flagged coordinate is
    kept in the archive but never used as a measurement. The inputs themselves are
    returned when no sample is flagged (no copy).
    """
    flagged = np.asarray(origin) == ORIGIN_FLAGGED
    if not flagged.any():
        return positions, origin
    return (np.where(flagged[..., None], np.nan, positions),
            np.where(flagged, ORIGIN_MISSING, origin).astype(np.uint8))


@dataclass(frozen=True)
class Capture:
    """One trial, converted to the project's conventions.

    Attributes
    ----------
    positions
        float64 ``(n_frames, n_points, 3)``, metres, lab frame as recorded; NaN where
        missing. Points whose ``point_kinds`` entry is not ``"marker"`` (model outputs
        such as joint angles or forces) keep their raw C3D values and units.
    origin
        uint8 ``(n_frames, n_points)``: ``ORIGIN_MEASURED`` or ``ORIGIN_MISSING``, and
        ``ORIGIN_FLAGGED`` where an ingest admitted a sample the recorder flagged
        invalid (its coordinates as stored, finite, never a measurement).
    residuals
        float32 ``(n_frames, n_points)``: the residual as stored in the file (C3D
        convention: negative means invalid), NaN when the reader gives none.
    labels_raw, labels
        The labels as stored, and cleaned (whitespace stripped, ``Subject:`` prefix split
        into ``subjects``, empty labels named, duplicates made unique).
    rate
        Point rate in Hz. ``first_frame`` is the C3D first frame number (1-based in C3D).
    analog
        float64 ``(n_channels, n_samples)`` at ``analog_rate`` Hz, kept as read, or None.
    parameters
        Every C3D parameter as JSON-serialisable data:
        ``{group: {param: {"type", "description", "value"}}}``.
    missing_rule_counts
        How many samples each missing rule caught (``nan``, ``negative_residual``,
        ``exact_zero``) and in all (``missing``). Where ingest examined the coordinates
        the recorder flagged invalid (when admitting them, or when no marker sample is
        measured) it adds, over marker samples: ``flagged`` (residual < 0),
        ``flagged_plausible``, and the sentinels ``flagged_zero``, ``flagged_nonfinite``,
        ``flagged_outside_lab``, ``flagged_shared``; ``flagged_admitted`` counts those
        coded ``ORIGIN_FLAGGED``.
    """

    positions: np.ndarray
    origin: np.ndarray
    residuals: np.ndarray
    labels_raw: tuple[str, ...]
    labels: tuple[str, ...]
    subjects: tuple[str, ...]
    point_kinds: tuple[str, ...]
    rate: float
    first_frame: int
    source_path: str
    source_sha256: str
    reader: str
    processor: str
    units_declared: str | None
    unit_scale: float
    units_inferred: bool
    manufacturer: dict[str, Any] = field(default_factory=dict)
    parameters: dict[str, Any] = field(default_factory=dict)
    analog: np.ndarray | None = None
    analog_rate: float = 0.0
    analog_labels: tuple[str, ...] = ()
    missing_rule_counts: dict[str, int] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        p = self.positions
        if p.ndim != 3 or p.shape[2] != 3:
            raise ValueError(f"positions must be (n_frames, n_points, 3), got {p.shape}")
        if p.dtype != np.float64:
            raise ValueError(f"positions must be float64, got {p.dtype}")
        n_frames, n_points = p.shape[:2]
        for name in ("origin", "residuals"):
            a = getattr(self, name)
            if a.shape != (n_frames, n_points):
                raise ValueError(f"{name} must be {(n_frames, n_points)}, got {a.shape}")
        if self.origin.dtype != np.uint8:
            raise ValueError(f"origin must be uint8, got {self.origin.dtype}")
        for name in ("labels_raw", "labels", "subjects", "point_kinds"):
            if len(getattr(self, name)) != n_points:
                raise ValueError(f"{name} must have {n_points} entries")
        if len(set(self.labels)) != n_points:
            raise ValueError("cleaned labels must be unique")
        missing = self.origin == ORIGIN_MISSING
        # Coordinate by coordinate: a reduction over the trailing axis of three costs
        # several times these whole-array operations, for the same booleans.
        nan = np.isnan(p[..., 0]) | np.isnan(p[..., 1]) | np.isnan(p[..., 2])
        if not np.array_equal(missing, nan):
            raise ValueError("origin MISSING must coincide exactly with NaN positions")
        if not np.isin(self.origin, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED)).all():
            raise ValueError("a capture carries only measured, missing or flagged samples")
        if self.analog is not None:
            if self.analog.ndim != 2 or len(self.analog_labels) != self.analog.shape[0]:
                raise ValueError("analog must be (n_channels, n_samples) with one label each")
        for a in (p, self.origin, self.residuals):
            a.setflags(write=False)

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.positions.shape[1])

    @property
    def duration(self) -> float:
        """Seconds from the first to past the last frame."""
        return self.n_frames / self.rate if self.rate > 0 else 0.0

    @property
    def marker_indices(self) -> np.ndarray:
        """Indices of points that are physical or virtual markers, not model outputs."""
        return marker_indices_of(self.point_kinds)
