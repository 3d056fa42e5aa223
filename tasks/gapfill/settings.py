"""The gap filler's tunables, one frozen group per method, with their defaults.

Lengths are metres, durations seconds; a maximum of None means no limit. Callers and
records name a tunable flat, as ``<group>_<field>`` (``rigid_carry`` is
``GapFillSettings.rigid.carry``, ``auto_pca_window_s`` is ``.auto.pca_window_s``):
those names are the ones the provenance records and the stage parameters carry.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any


@dataclass(frozen=True)
class LinearSettings:
    """Straight-line interpolation, which never extrapolates; ``max_gap_s`` caps the gap
    it bridges."""

    max_gap_s: float | None = 0.25


@dataclass(frozen=True)
class SplineSettings:
    """Smoothing-spline interpolation: ``max_gap_s`` caps the gap, ``context_s`` is the
    reach of measured samples either side it is fitted to, ``smoothing`` the roughness
    penalty (scipy's ``lam``, s^3; None chooses it by generalised cross-validation as
    Woltring's GCVSPL does, at about forty times the cost)."""

    max_gap_s: float | None = 0.5
    context_s: float = 0.25
    smoothing: float | None = 1e-8


@dataclass(frozen=True)
class RigidSettings:
    """The rigid fills (``rigid3``, ``rigid_ls``).

    A neighbour whose distance to the marker varies more than ``max_distance_std_m``
    (standard deviation over the trial) is not treated as rigidly attached;
    ``ls_max_neighbours`` bounds the least-squares cluster; ``carry`` is how the local
    coordinates cross the gap (``hermite``, ``linear`` or ``one_edge``, see
    ``rigid.RigidRecipe``), ``slope_frames`` how many measured frames estimate the
    local velocity at each edge and ``slope_decay_s`` how fast that velocity's
    influence fades over a long gap; ``max_gap_s`` caps the gap.
    """

    max_distance_std_m: float = 0.03
    ls_max_neighbours: int = 6
    carry: str = "hermite"
    slope_frames: int = 1
    slope_decay_s: float | None = 0.6
    max_gap_s: float | None = None


@dataclass(frozen=True)
class EdgeSettings:
    """Gaps touching a trial end: only rigid fills, up to ``max_gap_s``, from neighbours
    no looser than ``max_distance_std_m``."""

    max_gap_s: float | None = 0.5
    max_distance_std_m: float = 0.01


@dataclass(frozen=True)
class PcaSettings:
    """The principal-component fill (Gløersen and Federolf 2016 style); the fields are
    ``pca.PcaRecipe``'s, ``window_s`` (training reach either side, None: the whole
    trial) and ``max_gap_s`` in seconds."""

    variance_kept: float = 0.99999
    target_weight: float = 0.02
    distance_scale: float | None = 0.2
    window_s: float | None = None
    join_edges: bool = True
    solve_missing: bool = True
    max_gap_s: float | None = None


@dataclass(frozen=True)
class AutoSettings:
    """The combined filler (``auto``).

    A gap is filled only when its best fill is expected within
    ``max_expected_error_per_s_m`` times its duration, clamped to
    ``[min_expected_error_m, max_expected_error_m]``. ``floor_neighbours`` rigid
    neighbours no looser than ``floor_max_std_m`` bound a fill's error from below.
    Gaps up to ``short_gap_s`` are flicker, bridged in bulk; from ``long_gap_s`` on,
    ``long_candidates`` (any of ``rigid3``, ``rigid_ls4``: the least-squares fit over
    four neighbours, ``rigid_pca``, ``pca``) are weighed besides the spline (up to
    ``spline_max_gap_s``) and the rigid fit; the straight line is a candidate up to
    ``linear_max_gap_s``, as on noisy markers it can beat a spline that follows the
    noise of the samples around the gap. Where the gap is up to
    ``agreement_max_gap_s`` and the spline and the rigid fit agree within
    ``agreement_m``, only they and the line are weighed. ``validation_windows``
    artificial gaps per real one, each measured at ``validation_rows`` frames. The
    PCA candidates train on ``pca_window_s`` either side (or twice the gap), on at
    most ``pca_max_predictors`` markers, on frames thinned to about
    ``pca_training_rate_hz`` (postures a tenth of a second apart differ little;
    None: every frame). Candidates within ``blend_within`` times the best expected
    error are blended.
    """

    max_expected_error_m: float = 0.05
    min_expected_error_m: float = 0.02
    max_expected_error_per_s_m: float = 0.03
    floor_neighbours: int = 3
    floor_max_std_m: float = 0.004
    short_gap_s: float = 0.05
    long_gap_s: float = 0.2
    long_candidates: tuple[str, ...] = ("rigid3", "rigid_pca", "pca")
    spline_max_gap_s: float = 0.5
    linear_max_gap_s: float = 0.25
    agreement_m: float = 0.002
    agreement_max_gap_s: float = 0.5
    validation_windows: int = 2
    validation_rows: int = 4
    pca_window_s: float = 1.0
    pca_max_predictors: int = 16
    pca_training_rate_hz: float | None = 40.0
    blend_within: float = 1.5


@dataclass(frozen=True)
class GapFillSettings:
    """Every tunable of every method, by group."""

    linear: LinearSettings = field(default_factory=LinearSettings)
    spline: SplineSettings = field(default_factory=SplineSettings)
    rigid: RigidSettings = field(default_factory=RigidSettings)
    edge: EdgeSettings = field(default_factory=EdgeSettings)
    pca: PcaSettings = field(default_factory=PcaSettings)
    auto: AutoSettings = field(default_factory=AutoSettings)

    @classmethod
    def from_parameters(cls, overrides: Mapping[str, Any]) -> GapFillSettings:
        """The defaults with flat-named ``overrides`` applied; an unknown name is an
        error (TypeError), not ignored."""
        unknown = sorted(set(overrides) - set(_FLAT_NAMES))
        if unknown:
            raise TypeError(f"unknown gap-fill parameter(s): {', '.join(unknown)}")
        changed: dict[str, dict[str, Any]] = {}
        for flat, value in overrides.items():
            group, name = _FLAT_NAMES[flat]
            changed.setdefault(group, {})[name] = value
        defaults = cls()
        return replace(defaults, **{
            group: replace(getattr(defaults, group), **values) for group, values in changed.items()
        })

    def parameters(self) -> dict[str, Any]:
        """Every tunable by its flat name, in declaration order."""
        return {
            f"{group.name}_{item.name}": getattr(getattr(self, group.name), item.name)
            for group in fields(self)
            for item in fields(getattr(self, group.name))
        }


# flat name -> (group, field)
_FLAT_NAMES: dict[str, tuple[str, str]] = {
    f"{group.name}_{item.name}": (group.name, item.name)
    for group in fields(GapFillSettings)
    for item in fields(group.default_factory())
}

DEFAULT_PARAMETERS: dict[str, Any] = GapFillSettings().parameters()
