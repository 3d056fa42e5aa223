"""Gap filling: invariants over seeded random cases, exact rigid fills, known values."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.conventions import (
    ORIGIN_COMBINED,
    ORIGIN_LINEAR,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    ORIGIN_PCA,
    ORIGIN_RIGID3,
    ORIGIN_RIGID_LS,
    ORIGIN_SPLINE,
)
from tasks.gapfill import (
    ALGORITHM_VERSION,
    DEFAULT_PARAMETERS,
    METHODS,
    distance_spread,
    fill_gaps,
    fill_gaps_with_report,
    find_gaps,
    rigid_triplets,
)
from tasks.gapfill.settings import GapFillSettings

RATE_HZ = 100.0


def smooth_rigid_motion(rng: np.random.Generator, n_frames: int) -> tuple[Rotation, np.ndarray]:
    """A smooth random rigid motion: rotations (n_frames) and translations (n_frames, 3) m."""
    t = np.arange(n_frames) / RATE_HZ
    freqs = rng.uniform(0.2, 1.0, size=(2, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(2, 3))
    rotvec = 0.8 * np.sin(2 * np.pi * freqs[0] * t[:, None] + phases[0])
    translation = 0.3 * np.sin(2 * np.pi * freqs[1] * t[:, None] + phases[1]) + [0.0, 0.0, 1.0]
    return Rotation.from_rotvec(rotvec), translation


def rigid_cluster(
    rng: np.random.Generator, n_frames: int, n_markers: int
) -> tuple[np.ndarray, np.ndarray, Rotation, np.ndarray]:
    """One rigid cluster of markers moved by a known transform.

    Returns positions ``(n_frames, n_markers, 3)`` metres, the local marker coordinates
    ``(n_markers, 3)`` metres, and the rotations and translations applied.
    """
    local = rng.uniform(-0.12, 0.12, size=(n_markers, 3))
    rotations, translation = smooth_rigid_motion(rng, n_frames)
    matrices = rotations.as_matrix()
    positions = np.einsum("nij,kj->nki", matrices, local) + translation[:, None, :]
    return positions, local, rotations, translation


def two_segment_body(rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """Two rigid clusters of five markers, moving independently: ``(n_frames, 10, 3)`` m."""
    first, *_ = rigid_cluster(rng, n_frames, 5)
    second, *_ = rigid_cluster(rng, n_frames, 5)
    return np.concatenate([first, second], axis=1)


def punch_gaps(
    rng: np.random.Generator, positions: np.ndarray, n_gaps: int, max_length: int
) -> np.ndarray:
    """A copy of ``positions`` with ``n_gaps`` random runs of NaN (any marker, any place)."""
    holed = positions.copy()
    n_frames, n_points, _ = positions.shape
    for _ in range(n_gaps):
        length = int(rng.integers(1, max_length + 1))
        start = int(rng.integers(0, n_frames - length + 1))
        holed[start : start + length, int(rng.integers(n_points))] = np.nan
    return holed


ALL_METHODS = sorted(METHODS)


def assert_contract(holed: np.ndarray, filled: np.ndarray, origin: np.ndarray) -> None:
    """Measured samples bit-identical; origin codes match what is measured and filled."""
    measured = ~np.isnan(holed).any(axis=2)
    assert filled.shape == holed.shape and filled.dtype == np.float64
    assert origin.shape == holed.shape[:2] and origin.dtype == np.uint8
    assert np.array_equal(filled[measured], holed[measured])
    assert (filled[measured].view(np.uint64) == holed[measured].view(np.uint64)).all()
    assert np.array_equal(origin == ORIGIN_MEASURED, measured)
    assert np.isnan(filled[origin == ORIGIN_MISSING]).all()
    assert np.isfinite(filled[origin != ORIGIN_MISSING]).all()
    assert set(np.unique(origin).tolist()) <= set(ORIGIN_NAMES)


@pytest.mark.parametrize("method", ALL_METHODS)
@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=15, deadline=None)
def test_measured_samples_and_origin_codes_hold_for_random_gaps(method: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = two_segment_body(rng, 150)
    holed = punch_gaps(rng, truth, n_gaps=int(rng.integers(0, 8)), max_length=60)
    filled, origin = fill_gaps(holed, rate=RATE_HZ, method=method)
    assert_contract(holed, filled, origin)


@pytest.mark.parametrize("method", ["rigid3", "rigid_ls"])
def test_rigid_cluster_moved_by_known_transform_is_filled_exactly(method: str) -> None:
    rng = np.random.default_rng(7)
    positions, local, rotations, translation = rigid_cluster(rng, 300, 6)
    holed = positions.copy()
    holed[100:220, 2] = np.nan
    holed[40:90, 4] = np.nan
    filled, origin = fill_gaps(holed, rate=RATE_HZ, method=method)
    expected_code = ORIGIN_RIGID3 if method == "rigid3" else ORIGIN_RIGID_LS
    assert (origin[100:220, 2] == expected_code).all()
    assert (origin[40:90, 4] == expected_code).all()
    # The known transform applied to the marker's local coordinates gives the truth.
    rebuilt = rotations[100:220].apply(local[2]) + translation[100:220]
    np.testing.assert_allclose(filled[100:220, 2], rebuilt, atol=1e-9)
    np.testing.assert_allclose(filled, positions, atol=1e-9)


@pytest.mark.parametrize("method", ["rigid3", "rigid_ls"])
def test_rigid_fill_follows_a_rotation_that_interpolation_cannot(method: str) -> None:
    rng = np.random.default_rng(11)
    positions, *_ = rigid_cluster(rng, 400, 5)
    holed = positions.copy()
    holed[50:350, 0] = np.nan
    rigid, _ = fill_gaps(holed, rate=RATE_HZ, method=method)
    line, _ = fill_gaps(holed, rate=RATE_HZ, method="linear", linear_max_gap_s=None)
    rigid_error = np.abs(rigid[50:350, 0] - positions[50:350, 0]).max()
    line_error = np.abs(line[50:350, 0] - positions[50:350, 0]).max()
    assert rigid_error < 1e-9 < 1e-3 < line_error


@pytest.mark.parametrize("method", ["rigid3", "rigid_ls"])
def test_fewer_than_three_neighbours_leaves_the_gap_unfilled(method: str) -> None:
    rng = np.random.default_rng(3)
    positions, *_ = rigid_cluster(rng, 200, 4)
    holed = positions.copy()
    holed[60:90, 0] = np.nan
    holed[70:80, 1] = np.nan  # only two neighbours stay visible through the first gap
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method=method)
    assert (origin[60:90, 0] == ORIGIN_MISSING).all()
    assert np.isnan(filled[60:90, 0]).all()
    entry = next(g for g in report["gaps"] if g["marker"] == 0)
    assert entry["filled"] is False
    assert entry["reason"] == "fewer than three usable neighbours"
    assert_contract(holed, filled, origin)


def test_loosely_attached_neighbours_are_not_used() -> None:
    rng = np.random.default_rng(5)
    body = two_segment_body(rng, 300)
    holed = body[:, [0, 1, 5, 6, 7]].copy()  # marker 0 with one partner on its segment
    holed[100:150, 0] = np.nan
    _, origin, report = fill_gaps_with_report(
        holed, rate=RATE_HZ, method="rigid_ls", rigid_max_distance_std_m=0.005
    )
    assert (origin[100:150, 0] == ORIGIN_MISSING).all()
    assert report["gaps"][0]["reason"] == "fewer than three usable neighbours"


def test_linear_fill_known_values() -> None:
    positions = np.zeros((6, 1, 3))
    positions[:, 0, 0] = [0.0, 1.0, np.nan, np.nan, np.nan, 5.0]
    positions[:, 0, 1] = [2.0, 2.0, np.nan, np.nan, np.nan, -2.0]
    positions[2:5, 0, 2] = np.nan
    filled, origin = fill_gaps(positions, rate=RATE_HZ, method="linear")
    np.testing.assert_allclose(filled[:, 0, 0], [0, 1, 2, 3, 4, 5])
    np.testing.assert_allclose(filled[:, 0, 1], [2, 2, 1, 0, -1, -2])
    np.testing.assert_allclose(filled[:, 0, 2], 0.0)
    assert origin[:, 0].tolist() == [0, 0, ORIGIN_LINEAR, ORIGIN_LINEAR, ORIGIN_LINEAR, 0]


def test_spline_fill_recovers_a_smooth_path() -> None:
    t = np.arange(200) / RATE_HZ
    path = np.stack([np.sin(2 * t), np.cos(3 * t), 0.5 * t**2], axis=1)[:, None, :]
    holed = path.copy()
    holed[90:110] = np.nan
    filled, _ = fill_gaps(holed, rate=RATE_HZ, method="spline")
    linear, _ = fill_gaps(holed, rate=RATE_HZ, method="linear")
    spline_error = np.abs(filled - path)[90:110].max()
    assert spline_error < 1e-3
    assert spline_error < 0.05 * np.abs(linear - path)[90:110].max()


@pytest.mark.parametrize("method", ["linear", "spline"])
def test_interpolation_does_not_extrapolate_at_trial_ends(method: str) -> None:
    rng = np.random.default_rng(2)
    holed = two_segment_body(rng, 120)
    holed[:10, 0] = np.nan
    holed[-7:, 3] = np.nan
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method=method)
    assert (origin[:10, 0] == ORIGIN_MISSING).all() and (origin[-7:, 3] == ORIGIN_MISSING).all()
    assert {g["position"] for g in report["gaps"]} == {"leading", "trailing"}
    assert all("extrapolate" in g["reason"] for g in report["gaps"])
    assert_contract(holed, filled, origin)


def test_edge_gap_filled_by_tight_rigid_neighbours_and_refused_when_too_long() -> None:
    rng = np.random.default_rng(4)
    positions, *_ = rigid_cluster(rng, 300, 5)
    holed = positions.copy()
    holed[:20, 0] = np.nan  # 0.2 s at the start: short, filled
    holed[-100:, 1] = np.nan  # 1 s at the end: longer than the edge maximum
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="rigid_ls")
    assert (origin[:20, 0] == ORIGIN_RIGID_LS).all()
    np.testing.assert_allclose(filled[:20, 0], positions[:20, 0], atol=1e-9)
    assert (origin[-100:, 1] == ORIGIN_MISSING).all()
    trailing = next(g for g in report["gaps"] if g["position"] == "trailing")
    assert "longer than the edge maximum" in trailing["reason"]


def test_marker_never_measured_is_reported() -> None:
    rng = np.random.default_rng(8)
    holed = two_segment_body(rng, 80)
    holed[:, 9] = np.nan
    _, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="rigid_ls")
    assert (origin[:, 9] == ORIGIN_MISSING).all()
    assert report["gaps"][0]["position"] == "whole"
    assert report["gaps"][0]["reason"] == "marker never measured in the trial"


def test_report_is_json_serialisable_and_accounts_for_every_gap() -> None:
    rng = np.random.default_rng(9)
    truth = two_segment_body(rng, 200)
    holed = punch_gaps(rng, truth, n_gaps=10, max_length=40)
    _, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="rigid_ls")
    decoded = json.loads(json.dumps(report))
    assert decoded["algorithm_version"] == ALGORITHM_VERSION
    assert decoded["method"] == "rigid_ls"
    assert decoded["parameters"]["rigid_ls_max_neighbours"] == 6
    gaps = find_gaps(np.isnan(holed).any(axis=2))
    assert len(decoded["gaps"]) == len(gaps) == decoded["summary"]["gaps"]
    unfilled = decoded["summary"]["samples_unfilled"]
    assert unfilled == int(np.count_nonzero(origin == ORIGIN_MISSING))


def test_partly_nan_sample_is_missing_as_a_whole() -> None:
    rng = np.random.default_rng(10)
    holed = two_segment_body(rng, 100)
    holed[40, 2, 1] = np.nan
    filled, origin = fill_gaps(holed, rate=RATE_HZ, method="linear")
    assert origin[40, 2] == ORIGIN_LINEAR
    assert np.isfinite(filled[40, 2]).all()


def test_inputs_are_not_modified_and_bad_arguments_are_refused() -> None:
    rng = np.random.default_rng(12)
    holed = punch_gaps(rng, two_segment_body(rng, 100), n_gaps=4, max_length=20)
    before = holed.copy()
    fill_gaps(holed, rate=RATE_HZ, method="rigid_ls")
    assert np.array_equal(before, holed, equal_nan=True)
    with pytest.raises(ValueError, match="unknown gap-fill method"):
        fill_gaps(holed, rate=RATE_HZ, method="magic")
    with pytest.raises(TypeError, match="unknown gap-fill parameter"):
        fill_gaps(holed, rate=RATE_HZ, method="linear", not_a_parameter=1)
    with pytest.raises(ValueError, match="float64"):
        fill_gaps(holed.astype(np.float32), rate=RATE_HZ)
    with pytest.raises(ValueError, match="reference"):
        fill_gaps(holed, rate=RATE_HZ, reference=holed[:, :3])


def test_static_reference_is_accepted_and_measured_samples_hold() -> None:
    rng = np.random.default_rng(13)
    truth = two_segment_body(rng, 200)
    holed = punch_gaps(rng, truth, n_gaps=6, max_length=30)
    static = np.repeat(truth[:1], 50, axis=0)
    filled, origin = fill_gaps(holed, rate=RATE_HZ, reference=static, method="rigid3")
    assert_contract(holed, filled, origin)
    assert (origin == ORIGIN_RIGID3).any()


def test_rotation_helper_is_a_proper_rotation() -> None:
    rng = np.random.default_rng(14)
    rotations, _ = smooth_rigid_motion(rng, 10)
    assert isinstance(rotations, Rotation)
    np.testing.assert_allclose(np.linalg.det(rotations.as_matrix()), 1.0)


def test_pca_recovers_a_marker_that_is_a_combination_of_others() -> None:
    rng = np.random.default_rng(15)
    body = two_segment_body(rng, 400)
    midpoint = 0.5 * (body[:, 0] + body[:, 6])  # correlated with both segments, exactly
    positions = np.concatenate([body, midpoint[:, None, :]], axis=1)
    holed = positions.copy()
    holed[150:250, 10] = np.nan
    filled, origin = fill_gaps(holed, rate=RATE_HZ, method="pca")
    linear, _ = fill_gaps(holed, rate=RATE_HZ, method="linear", linear_max_gap_s=None)
    assert (origin[150:250, 10] == ORIGIN_PCA).all()
    error = np.linalg.norm(filled[150:250, 10] - positions[150:250, 10], axis=1)
    linear_error = np.linalg.norm(linear[150:250, 10] - positions[150:250, 10], axis=1)
    assert error.mean() < 0.01 and error.mean() < 0.1 * linear_error.mean()
    # Keeping every component makes the linear relation exact.
    exact, _ = fill_gaps(holed, rate=RATE_HZ, method="pca", pca_variance_kept=1.0 - 1e-9)
    assert np.linalg.norm(exact[150:250, 10] - positions[150:250, 10], axis=1).max() < 3e-3


def test_auto_fills_flicker_by_cubic_and_long_gaps_from_neighbours() -> None:
    rng = np.random.default_rng(16)
    positions, *_ = rigid_cluster(rng, 400, 6)
    holed = positions.copy()
    holed[100:102, 0] = np.nan  # flicker
    holed[200:320, 1] = np.nan  # 1.2 s
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="auto")
    assert_contract(holed, filled, origin)
    assert (origin[100:102, 0] == ORIGIN_SPLINE).all()
    assert set(np.unique(origin[200:320, 1]).tolist()) <= {ORIGIN_RIGID_LS, ORIGIN_COMBINED}
    np.testing.assert_allclose(filled[200:320, 1], positions[200:320, 1], atol=1e-6)
    long_gap = next(g for g in report["gaps"] if g["marker"] == 1)
    assert long_gap["method"] in {"rigid_ls", "rigid_pca", "combined"}


def sliding_marker_gap(seed: int, n_frames: int, step_m: float, start: int, stop: int) -> np.ndarray:
    """A six-marker rigid cluster whose marker 1 slides on the skin (a random walk of
    ``step_m`` per frame), missing over ``start:stop``."""
    rng = np.random.default_rng(seed)
    positions, *_ = rigid_cluster(rng, n_frames, 6)
    positions[:, 1] += np.cumsum(rng.normal(0.0, step_m, size=(n_frames, 3)), axis=0)
    holed = positions.copy()
    holed[start:stop, 1] = np.nan
    return holed


def test_auto_leaves_a_gap_unfilled_when_no_method_can_be_trusted() -> None:
    # Skin that slides a few millimetres at random: no method can be exact.
    holed = sliding_marker_gap(17, 400, 5e-4, 200, 260)
    filled, origin, report = fill_gaps_with_report(
        holed, rate=RATE_HZ, method="auto", auto_max_expected_error_m=1e-4
    )
    assert (origin[200:260, 1] == ORIGIN_MISSING).all()
    entry = report["gaps"][0]
    assert entry["filled"] is False and entry["reason"].startswith("no method expected within")
    assert entry["expected_error_m"]  # the evidence for refusing is in the record
    assert_contract(holed, filled, origin)


def test_auto_without_neighbours_falls_back_to_the_marker_s_own_path() -> None:
    t = np.arange(300) / RATE_HZ
    single = np.stack([np.sin(t), np.cos(t), 0.1 * t], axis=1)[:, None, :]
    holed = single.copy()
    holed[100:120] = np.nan
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="auto")
    assert (origin[100:120, 0] == ORIGIN_SPLINE).all()
    np.testing.assert_allclose(filled[100:120, 0], single[100:120, 0], atol=1e-3)
    assert report["gaps"][0]["method"] == "spline"


def test_auto_flicker_next_to_the_trial_start_is_a_straight_line() -> None:
    rng = np.random.default_rng(18)
    holed = two_segment_body(rng, 100)
    holed[1, 2] = np.nan  # one sample before it: no cubic
    holed[50, 2] = np.nan
    filled, origin = fill_gaps(holed, rate=RATE_HZ, method="auto")
    assert origin[1, 2] == ORIGIN_LINEAR and origin[50, 2] == ORIGIN_SPLINE
    np.testing.assert_allclose(filled[1, 2], 0.5 * (holed[0, 2] + holed[2, 2]))


def test_every_tunable_by_its_flat_name_sets_one_typed_setting() -> None:
    assert GapFillSettings().parameters() == DEFAULT_PARAMETERS
    for name in DEFAULT_PARAMETERS:
        marker = object()
        settings = GapFillSettings.from_parameters({name: marker})
        group, _, field = name.partition("_")
        assert getattr(getattr(settings, group), field) is marker
        changed = {k for k, v in settings.parameters().items() if v is not DEFAULT_PARAMETERS[k]}
        assert changed == {name}


def test_rigid_triplets_are_the_neighbours_the_dummy_marker_fill_uses() -> None:
    rng = np.random.default_rng(5)
    body = two_segment_body(rng, 300)
    holed = body.copy()
    holed[100:130, 0] = np.nan  # neighbours 1-4 seen throughout
    holed[200:240, 5] = np.nan
    holed[195:245, 6:9] = np.nan  # only one of marker 5's segment left
    measured = ~np.isnan(holed).any(axis=2)
    gaps = find_gaps(~measured)
    trios = rigid_triplets(holed, measured, gaps)
    _, _, record = fill_gaps_with_report(holed, rate=RATE_HZ, method="rigid3")
    by_marker = dict(zip([g.marker for g in gaps], trios, strict=True))
    assert set(by_marker[0]) <= {1, 2, 3, 4}
    assert by_marker[5] is None
    entry = next(e for e in record["gaps"] if e["marker"] == 0)
    assert tuple(entry["neighbours"]) == by_marker[0]
    assert not next(e for e in record["gaps"] if e["marker"] == 5)["filled"]


def test_distance_spread_is_small_within_a_rigid_segment_only() -> None:
    body = two_segment_body(np.random.default_rng(8), 400)
    spread = distance_spread(body)
    assert spread.shape == (10, 10)
    assert np.isinf(np.diag(spread)).all()
    within = spread[:5, :5][~np.eye(5, dtype=bool)]
    assert within.max() < 1e-9
    assert spread[:5, 5:].min() > 0.01
