"""The combined filler's machinery: batched rigid fits, fast rotations, trust and floors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_LINEAR, ORIGIN_MISSING
from tasks.gapfill import Gap, fill_gaps_with_report, find_gaps, spline
from tasks.gapfill.auto_decision import rigid_error_floor, rigid_error_floors, trust_limit_m
from tasks.gapfill.auto_validation import (
    MeasuredRuns,
    _artificial_gap,
    _training_share,
    _with_stand_in,
    artificial_rigid_fills,
    validation_plan,
    validation_rows,
)
from tasks.gapfill.context import FillContext
from tasks.gapfill.frames import _polar_rotations, _svd_rotations, best_rotations
from tasks.gapfill.linear import linear_fill, linear_fills
from tasks.gapfill.neighbours import pairwise_rigidity
from tasks.gapfill.pca import pca_recipe
from tasks.gapfill.rigid import fill_rigid3, fill_rigid_ls, fill_rigid_ls_many, rigid_values
from tasks.gapfill.rigid_pca import fill_rigid_pca
from tasks.gapfill.settings import GapFillSettings
from tasks.gapfill.spline import (
    _layout_weights,
    _spline_weights,
    _WeightsCache,
    interpolating_spline_fills,
    spline_fill,
)
from tasks.kinematics import cofactor_matrices
from tests.test_gapfill import (
    RATE_HZ,
    assert_contract,
    punch_gaps,
    rigid_cluster,
    sliding_marker_gap,
    two_segment_body,
)


def context(holed: np.ndarray, **params) -> FillContext:
    measured = ~np.isnan(holed).any(axis=2)
    return FillContext(holed, measured, RATE_HZ, None, GapFillSettings.from_parameters(params))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rigid_fits_in_one_batch_equal_one_gap_at_a_time(seed: int) -> None:
    rng = np.random.default_rng(seed)
    positions = two_segment_body(rng, 400)
    positions += rng.normal(0.0, 5e-4, positions.shape)  # not exactly rigid
    holed = punch_gaps(rng, positions, 25, 40)
    ctx = context(holed)
    gaps = find_gaps(~ctx.measured)
    batched = fill_rigid_ls_many(ctx, gaps)
    assert len(batched) == len(gaps)
    filled = 0
    for gap, outcome in zip(gaps, batched, strict=True):
        single = fill_rigid_ls(ctx, gap)
        assert (single.values is None) == (outcome.values is None)
        assert single.reason == outcome.reason
        if single.values is not None:
            np.testing.assert_allclose(outcome.values, single.values, rtol=0, atol=1e-12)
            assert outcome.details == single.details
            filled += 1
    assert filled > 10


def test_fast_rotations_equal_the_svd_and_are_proper() -> None:
    rng = np.random.default_rng(3)
    truth = Rotation.random(600, random_state=4).as_matrix()
    template = rng.normal(0.0, 0.1, size=(5, 3))
    frames = np.einsum("nij,kj->nki", truth, template) + rng.normal(0.0, 1e-3, (600, 5, 3))
    centred = frames - frames.mean(axis=1, keepdims=True)
    covariance = np.einsum("ki,nkj->nij", template - template.mean(axis=0), centred)
    # Matrices the iteration must hand to the SVD: a reflection fits best, and a
    # rank-one (collinear) cluster.
    covariance[0] = np.diag([1.0, 0.5, -0.2])
    covariance[1] = np.outer([1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    fast = best_rotations(covariance)
    np.testing.assert_allclose(fast, _svd_rotations(covariance), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(fast), 1.0, atol=1e-10)
    np.testing.assert_allclose(fast[2:] @ np.swapaxes(fast[2:], 1, 2), np.broadcast_to(np.eye(3), (598, 3, 3)),
                               atol=1e-10)
    # With little noise the fit finds the applied rotations.
    assert np.abs(fast[2:] - truth[2:]).max() < 0.05


def test_trust_limit_grows_with_gap_length_between_its_bounds() -> None:
    ctx = context(np.zeros((1000, 4, 3)))
    auto = ctx.settings.auto
    limits = [trust_limit_m(ctx, Gap(0, 100, 100 + n, 1000)) for n in (5, 50, 100, 200, 600)]
    assert limits == sorted(limits)
    assert limits[0] == pytest.approx(auto.min_expected_error_m)
    assert limits[-1] == pytest.approx(auto.max_expected_error_m)
    assert limits[2] == pytest.approx(auto.max_expected_error_per_s_m * 100 / RATE_HZ)


def test_rigid_error_floor_is_zero_for_the_truth_and_bounds_a_wrong_fill() -> None:
    rng = np.random.default_rng(5)
    positions, *_ = rigid_cluster(rng, 300, 6)
    holed = positions.copy()
    holed[100:160, 0] = np.nan
    ctx = context(holed)
    gap = Gap(0, 100, 160, 300)
    truth = positions[100:160, 0]
    assert rigid_error_floor(ctx, gap, truth) < 1e-9
    wrong = truth + np.array([0.05, 0.0, 0.0])
    floor = rigid_error_floor(ctx, gap, wrong)
    # A lower bound: never above the fill's real error, and most of it here.
    assert 0.02 < floor <= 0.05 + 1e-9


def test_a_gap_no_method_can_be_trusted_with_says_by_how_much() -> None:
    # The marker slides on the skin by centimetres: validation sees large errors.
    holed = sliding_marker_gap(6, 600, 3e-3, 300, 420)
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="auto")
    assert_contract(holed, filled, origin)
    entry = next(g for g in report["gaps"] if g["marker"] == 1)
    assert entry["filled"] is False and (origin[300:420, 1] == ORIGIN_MISSING).all()
    limit = trust_limit_m(context(holed), Gap(1, 300, 420, 600))
    assert f"{1000 * limit:.0f} mm (allowed for a gap of this length)" in entry["reason"]
    assert min(entry["expected_error_m"].values()) > limit


def test_generated_developpe_knee_markers_are_filled_close_or_left_with_a_reason() -> None:
    # Trial 1 of seed 20261212 ends in a developpe a la seconde to 176 degrees; the
    # simulated cameras lose LKNM and LKNF for about 1.8 s around its peak.
    from schemas.markerset import load_markerset
    from synthetic.session import generate_trial

    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=20261212, index=0)
    trial = generate_trial(ms, seed=20261212, index=1)
    filled, origin, report = fill_gaps_with_report(
        trial.markers_measured, rate=trial.rate, reference=static.markers_measured, method="auto"
    )
    assert_contract(trial.markers_measured, filled, origin)
    knee = {ms.labels.index("LKNM"), ms.labels.index("LKNF")}
    long_gaps = [g for g in report["gaps"] if g["marker"] in knee and g["length"] > trial.rate]
    assert long_gaps
    for entry in long_gaps:
        span = slice(entry["start"], entry["start"] + entry["length"])
        if entry["filled"]:
            error = np.linalg.norm(filled[span, entry["marker"]] - trial.markers_true[span, entry["marker"]], axis=1)
            assert error.mean() < 0.02 and error.max() < 0.04
        else:
            assert entry["reason"]


def one_gap(positions: np.ndarray, start: int, stop: int) -> tuple[FillContext, Gap]:
    """A context with marker 0 missing over ``start:stop``, and that gap."""
    holed = positions.copy()
    holed[start:stop, 0] = np.nan
    return context(holed), Gap(0, start, stop, positions.shape[0])


def test_training_share_is_small_only_where_the_trial_is_short_beside_the_gap() -> None:
    long_trial = two_segment_body(np.random.default_rng(5), 2000)
    ctx, gap = one_gap(long_trial, 1000, 1024)
    # An artificial gap of the same length just before loses only its own frames from
    # the one-second reach either side.
    reach = round(RATE_HZ)
    assert _training_share(ctx, gap, 970, 24) == pytest.approx((2 * reach - 24) / (2 * reach))
    assert _training_share(ctx, gap, 970, 24) > 0.5
    ctx, gap = one_gap(long_trial[:300], 100, 220)
    # 180 frames outside the real gap; an artificial 60-frame gap leaves 120 of them.
    assert _training_share(ctx, gap, 225, 60) == pytest.approx((180 - 60) / 180)
    assert _training_share(ctx, gap, 0, 96) < 0.5


def test_stand_in_context_holds_the_given_fill_and_keeps_the_artificial_gap_missing() -> None:
    positions = two_segment_body(np.random.default_rng(6), 300)
    ctx, gap = one_gap(positions, 100, 220)
    withheld = np.zeros(positions.shape[1], dtype=bool)
    values = positions[100:220, 0] + 0.01
    plain, trial_gap, truth = _artificial_gap(ctx, gap, 4, 90, withheld)
    stood = _with_stand_in(plain, trial_gap, gap, 4, values)
    lo = 4 - trial_gap.start  # the crop's first frame in the trial
    inside = slice(gap.start - lo, gap.stop - lo)
    np.testing.assert_array_equal(stood.positions[inside, 0], values)
    assert stood.measured[inside, 0].all()
    assert not stood.measured[trial_gap.frames, 0].any()
    np.testing.assert_array_equal(truth, positions[4:94, 0])
    # Everything else is the plain artificial context, sample for sample.
    other = np.ones(stood.measured.shape, dtype=bool)
    other[inside, 0] = False
    np.testing.assert_array_equal(stood.measured[other], plain.measured[other])
    np.testing.assert_array_equal(stood.positions[other], plain.positions[other])


def _fancy_cofactors(x: np.ndarray) -> np.ndarray:
    a, b = x[:, [1, 2, 0], :], x[:, [2, 0, 1], :]
    return a[:, :, [1, 2, 0]] * b[:, :, [2, 0, 1]] - a[:, :, [2, 0, 1]] * b[:, :, [1, 2, 0]]


def _polar_on_matrices(covariance: np.ndarray, max_iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The Newton iteration of ``_polar_rotations`` written on (n, 3, 3) arrays, with
    fancy-indexed cofactors and einsum determinants: the arithmetic the rotations'
    last bits were first fixed by."""
    norm = np.sqrt(np.einsum("nij,nij->n", covariance, covariance))
    x = np.swapaxes(covariance, 1, 2) / np.where(norm > 0, norm, 1.0)[:, None, None]
    usable = np.einsum("ij,ij->i", x[:, 0], _fancy_cofactors(x)[:, 0]) > 1e-9
    x[~usable] = np.eye(3)
    change = np.full(x.shape[0], np.inf)
    for _ in range(max_iterations):
        cofactors = _fancy_cofactors(x)
        det = np.einsum("ij,ij->i", x[:, 0], cofactors[:, 0])
        scale = np.abs(det) ** (-1.0 / 3.0)
        step = 0.5 * (scale[:, None, None] * x + cofactors / (scale * det)[:, None, None])
        change = np.abs(step - x).max(axis=(1, 2))
        x = step
        if change.max() < 1e-14:
            break
    return x, usable & (change < 1e-12)


def test_cofactors_of_matrices_frame_axis_last_match_the_fancy_indexed_formula() -> None:
    x = np.random.default_rng(3).normal(size=(257, 3, 3))
    found = cofactor_matrices(np.ascontiguousarray(x.transpose(1, 2, 0))).transpose(2, 0, 1)
    assert np.array_equal(found, _fancy_cofactors(x))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polar_rotations_frame_axis_last_keep_the_matrix_iteration_bit_for_bit(seed: int) -> None:
    # The iteration runs with the frame axis last for speed; the rotations, their strides
    # (which later products' summation order can follow) and the convergence flags
    # must be the matrix iteration's exactly, or the fills would move in the last bits.
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(600, random_state=seed).as_matrix()
    covariance = np.concatenate([
        rotations * rng.uniform(1e-6, 1.0, size=(600, 1, 3)) + 1e-4 * rng.normal(size=(600, 3, 3)),
        rng.normal(size=(300, 3, 3)),  # a third of these would fit better as reflections
        rng.normal(size=(50, 3, 1)) * rng.normal(size=(50, 1, 3)),  # rank one: degenerate
        np.zeros((10, 3, 3)),
    ])
    expected, expected_converged = _polar_on_matrices(covariance)
    found, converged = _polar_rotations(covariance)
    assert found.tobytes() == expected.tobytes()
    assert found.strides == expected.strides
    assert np.array_equal(converged, expected_converged)
    assert not converged.all() and converged[:600].all()


def _rigidity_by_pairs(positions: np.ndarray, reference: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``pairwise_rigidity``'s (distance_std, distance_mean) written plainly on the
    (frames, points, xyz) arrays as given: an einsum for the distances, sums over
    frames of the (frames, pairs) arrays. Their summation orders follow the memory
    layout, and fixed the statistics' last bits."""
    sample = positions[:: max(1, int(np.ceil(positions.shape[0] / 400)))]
    if reference is not None:
        sample = np.concatenate([sample, reference[:: max(1, int(np.ceil(reference.shape[0] / 100)))]])
    n_points = sample.shape[1]
    std, mean = np.full((n_points, n_points), np.inf), np.full((n_points, n_points), np.nan)
    for point in range(n_points - 1):
        offsets = sample[:, point + 1 :] - sample[:, point : point + 1]
        distances = np.sqrt(np.einsum("fpd,fpd->fp", offsets, offsets))
        seen = ~np.isnan(distances)
        shared = seen.sum(axis=0)
        enough = shared >= 10
        if not enough.any():
            continue
        average = np.where(seen, distances, 0.0).sum(axis=0)[enough] / shared[enough]
        spread = np.where(seen[:, enough], distances[:, enough] - average, 0.0)
        others = point + 1 + np.flatnonzero(enough)
        mean[point, others] = mean[others, point] = average
        std[point, others] = std[others, point] = np.sqrt((spread**2).sum(axis=0) / shared[enough])
    self_seen = np.flatnonzero((~np.isnan(sample).any(axis=2)).sum(axis=0) >= 10)
    mean[self_seen, self_seen] = 0.0
    np.fill_diagonal(std, np.inf)
    return std, mean


@pytest.mark.parametrize("layout", ["frames, points, xyz", "points, frames, xyz", "xyz, points, frames"])
@pytest.mark.parametrize("with_reference", [False, True])
def test_pairwise_rigidity_keeps_the_plain_computation_bit_for_bit(layout: str, with_reference: bool) -> None:
    # The statistics rank a gap's neighbours; they must be the plain computation's to
    # the last bit on every memory layout (a marker subset of a capture comes points
    # first), or fills would move.
    rng = np.random.default_rng(8)
    positions = rng.normal(size=(900, 23, 3)) * 0.3 + rng.normal(size=(1, 23, 3))
    positions[rng.random((900, 23)) < 0.3] = np.nan
    positions[:, 5] = np.nan  # never seen
    positions[rng.random(900) < 0.99, 6] = np.nan  # seen in too few frames
    order = {"frames, points, xyz": (0, 1, 2), "points, frames, xyz": (1, 0, 2), "xyz, points, frames": (2, 1, 0)}
    axes = order[layout]
    laid_out = np.ascontiguousarray(positions.transpose(axes)).transpose(np.argsort(axes))
    reference = rng.normal(size=(150, 23, 3)) if with_reference else None
    found = pairwise_rigidity(laid_out, reference)
    std, mean = _rigidity_by_pairs(laid_out, reference)
    assert found.distance_std.tobytes() == std.tobytes()
    assert found.distance_mean.tobytes() == mean.tobytes()


def test_spline_weights_of_a_layout_are_remembered_read_only() -> None:
    offsets = np.r_[-30:0, 12:42]
    first = _layout_weights(12, offsets.tobytes())
    assert _layout_weights(12, offsets.tobytes()) is first
    assert not first.flags.writeable
    assert np.array_equal(first, _spline_weights(12, offsets))


def _random_layout(rng: np.random.Generator) -> tuple[int, np.ndarray]:
    """A gap length and context offsets as ``interpolating_spline_fills`` makes them:
    up to ``n`` frames either side, the two edge frames always measured."""
    length = int(rng.integers(1, 60))
    n = int(rng.integers(3, 40))
    offsets = np.concatenate((np.arange(-n, 0), np.arange(length, length + n)))
    keep = rng.random(offsets.size) < 0.8
    keep[[0, 1, n - 1, n, -2, -1]] = True
    return length, offsets[keep].astype(np.int64)


def test_spline_weights_cache_keeps_within_its_byte_budget_and_changes_no_weight() -> None:
    rng = np.random.default_rng(17)
    budget = 300_000
    cache = _WeightsCache(budget)
    layouts = [_random_layout(rng) for _ in range(80)]
    largest = max(_spline_weights(length, offsets).nbytes for length, offsets in layouts)
    assert largest < budget < sum(_spline_weights(length, offsets).nbytes for length, offsets in layouts)
    for pick in rng.integers(0, len(layouts), 600):
        length, offsets = layouts[pick]
        found = cache.weights(length, offsets.tobytes())
        assert found.tobytes() == _spline_weights(length, offsets).tobytes()
        assert not found.flags.writeable
        kept = sum(w.nbytes + len(key[1]) for key, w in cache.entries.items())
        assert cache.nbytes == kept <= budget
        # The one just asked for is the most recently used: kept, and evicted last.
        assert next(reversed(cache.entries)) == (length, offsets.tobytes())
    assert len(cache.entries) < len(layouts)  # the budget did evict


def test_spline_weights_larger_than_the_budget_are_given_but_not_kept() -> None:
    length, offsets = 12, np.r_[-30:0, 12:42].astype(np.int64)
    cache = _WeightsCache(_spline_weights(length, offsets).nbytes - 1)
    assert cache.weights(length, offsets.tobytes()).tobytes() == _spline_weights(length, offsets).tobytes()
    assert not cache.entries and cache.nbytes == 0


def test_interpolating_splines_are_the_same_with_and_without_remembered_weights(monkeypatch) -> None:
    rng = np.random.default_rng(23)
    positions = two_segment_body(rng, 600) + rng.normal(0.0, 5e-4, (600, 10, 3))
    holed = punch_gaps(rng, positions, 60, 45)
    measured = ~np.isnan(holed).any(axis=2)
    gaps = [g for g in find_gaps(~measured) if g.is_interior]
    remembered = spline._LAYOUT_WEIGHTS
    for _ in range(2):  # the second pass reads every layout back from the cache
        cached = interpolating_spline_fills(holed, measured, gaps, rate=RATE_HZ, context_s=0.25)
    assert remembered.entries
    monkeypatch.setattr(spline, "_LAYOUT_WEIGHTS", _WeightsCache(0))
    uncached = interpolating_spline_fills(holed, measured, gaps, rate=RATE_HZ, context_s=0.25)
    assert not spline._LAYOUT_WEIGHTS.entries
    assert sum(values is not None for values in cached) > 30
    for with_cache, without in zip(cached, uncached, strict=True):
        assert (with_cache is None) == (without is None)
        if with_cache is not None:
            assert with_cache.tobytes() == without.tobytes()


def test_local_frame_pca_maps_the_gap_back_with_the_gap_frames_own_rigid_fits() -> None:
    # The local-frame PCA fits the neighbours' frame only where it reads local
    # coordinates, so frames before the gap where the marker or a neighbour is missing
    # are left out; the gap's rows must still be mapped back with their own frames.
    # On a rigid cluster the marker's local coordinates are constant, so the fill is
    # the truth.
    rng = np.random.default_rng(11)
    positions, *_ = rigid_cluster(rng, 600, 8)
    holed = positions.copy()
    holed[200:260, 0] = np.nan  # the gap
    holed[110:150, 0] = np.nan  # the marker missing within the training reach before it
    holed[160:175, 3] = np.nan  # a neighbour missing there too
    holed[300:330, 5] = np.nan
    ctx = context(holed)
    gap = next(g for g in find_gaps(~ctx.measured) if g.marker == 0 and g.start == 200)
    outcome = fill_rigid_pca(ctx, gap, pca_recipe(ctx, 1.0, 16, 40.0))
    assert outcome.values is not None
    np.testing.assert_allclose(outcome.values, positions[200:260, 0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [11, 12])
def test_local_frame_pca_is_not_thrown_by_rounding_on_a_rigid_cluster(seed: int) -> None:
    # On a rigid cluster with measurement noise the local coordinates are noise, every
    # component is kept and the marker's rows of the basis leave nothing for the
    # predictors to determine; a change of 1e-13 m in the input must not move the fill
    # by more than a few times that.
    rng = np.random.default_rng(seed)
    positions, *_ = rigid_cluster(rng, 600, 8)
    positions = positions + rng.normal(0.0, 1e-4, positions.shape)
    holed = positions.copy()
    holed[200:260, 0] = np.nan
    fills = []
    for shift in (0.0, 1e-13):
        ctx = context(holed + shift * rng.standard_normal(holed.shape))
        gap = next(g for g in find_gaps(~ctx.measured) if g.marker == 0 and g.start == 200)
        outcome = fill_rigid_pca(ctx, gap, pca_recipe(ctx, 1.0, 16, 40.0))
        assert outcome.values is not None
        fills.append(outcome.values)
    assert np.abs(fills[1] - fills[0]).max() < 1e-11
    assert np.abs(fills[0] - positions[200:260, 0]).max() < 1e-3


@pytest.mark.parametrize("name", ["rigid_ls", "rigid3"])
def test_artificial_rigid_fills_in_one_batch_equal_the_cropped_trials_fills(name: str) -> None:
    # Marker 0 (an eight-marker segment) has its real gap at 200:230. Neighbour 1 is
    # missing during it, so it is withheld everywhere; neighbour 2 is missing at the
    # artificial gap before it only, so only that one goes without it.
    rng = np.random.default_rng(7)
    segments = [rigid_cluster(rng, 500, n)[0] for n in (8, 5)]
    positions = np.concatenate(segments, axis=1) + rng.normal(0.0, 5e-4, (500, 13, 3))
    holed = positions.copy()
    holed[200:230, 0] = np.nan
    holed[210:215, 1] = np.nan
    holed[180:185, 2] = np.nan
    ctx = context(holed)
    gap = Gap(0, 200, 230, 500)
    trials = [(0, Gap(0, start, start + 30, 500)) for start in (166, 235)]
    batched = artificial_rigid_fills(ctx, [gap], trials, name, MeasuredRuns(ctx.measured))
    single_fill = {"rigid_ls": fill_rigid_ls, "rigid3": fill_rigid3}[name]
    withheld = ~ctx.measured[199:231].all(axis=0)
    withheld[0] = False
    assert withheld[1] and not withheld[2]
    for (_, trial), outcome in zip(trials, batched, strict=True):
        cropped, trial_gap, _ = _artificial_gap(ctx, gap, trial.start, trial.length, withheld)
        single = single_fill(cropped, trial_gap)
        assert single.values is not None and outcome.values is not None
        assert outcome.method == single.method and outcome.origin == single.origin
        # The batch fills only the frames where validation measures errors.
        rows = outcome.details.pop("rows")
        np.testing.assert_array_equal(rows, validation_rows(30, ctx.settings.auto.validation_rows))
        assert rows.size < trial.length
        assert outcome.details == single.details
        np.testing.assert_allclose(outcome.values, single.values[rows], rtol=0, atol=1e-12)
    assert 1 not in batched[0].details["neighbours"] and 2 not in batched[0].details["neighbours"]
    if name == "rigid_ls":  # all usable neighbours, not only a triplet
        assert 2 in batched[1].details["neighbours"]


def test_interpolating_splines_in_one_batch_equal_one_gap_at_a_time() -> None:
    rng = np.random.default_rng(5)
    positions = two_segment_body(rng, 600) + rng.normal(0.0, 5e-4, (600, 10, 3))
    # Gaps of many lengths, some with other holes in their spline context.
    holed = punch_gaps(rng, positions, 60, 45)
    measured = ~np.isnan(holed).any(axis=2)
    gaps = [g for g in find_gaps(~measured) if g.is_interior]
    batched = interpolating_spline_fills(holed, measured, gaps, rate=RATE_HZ, context_s=0.25)
    compared = 0
    for gap, values in zip(gaps, batched, strict=True):
        single = spline_fill(
            holed[:, gap.marker], measured[:, gap.marker], gap, rate=RATE_HZ, context_s=0.25, smoothing=0
        )
        assert (single is None) == (values is None)
        if single is not None:
            np.testing.assert_allclose(values, single, rtol=0, atol=1e-12)
            compared += 1
    assert compared > 30


def test_rigid_fits_at_chosen_frames_equal_the_whole_fill_there() -> None:
    rng = np.random.default_rng(8)
    positions = two_segment_body(rng, 400) + rng.normal(0.0, 5e-4, (400, 10, 3))
    holed = positions.copy()
    for marker, start, stop in ((0, 100, 130), (6, 200, 207), (3, 250, 290)):
        holed[start:stop, marker] = np.nan
    ctx = context(holed)
    gaps = find_gaps(~ctx.measured)
    neighbours = [np.array([1, 2, 3, 4]), np.array([5, 7, 8, 9]), np.array([0, 1, 2, 4])]
    whole = rigid_values(ctx, gaps, neighbours)
    at = [validation_rows(g.length, 4) for g in gaps]
    sampled = rigid_values(ctx, gaps, neighbours, at=at)
    for full, part, rows in zip(whole, sampled, at, strict=True):
        assert part.shape == (rows.size, 3)
        np.testing.assert_allclose(part, full[rows], rtol=0, atol=1e-12)


def test_validation_rows_are_the_middles_of_equal_parts() -> None:
    np.testing.assert_array_equal(validation_rows(12, 4), [1, 4, 7, 10])
    np.testing.assert_array_equal(validation_rows(40, 4), [5, 15, 25, 35])
    np.testing.assert_array_equal(validation_rows(3, 4), [0, 1, 2])
    np.testing.assert_array_equal(validation_rows(7, 4), np.arange(7))  # the middle kept
    with pytest.raises(ValueError, match="auto_validation_rows"):
        validation_rows(12, 0)


def test_rigid_error_floors_in_one_batch_equal_one_gap_at_a_time() -> None:
    rng = np.random.default_rng(9)
    positions = two_segment_body(rng, 400)
    holed = positions.copy()
    holed[100:130, 0] = np.nan
    holed[200:240, 7] = np.nan
    ctx = context(holed)
    gaps = find_gaps(~ctx.measured)
    fills = [positions[g.frames, g.marker] + [0.0, 0.02 * k, 0.0] for k, g in enumerate(gaps)]
    batched = rigid_error_floors(ctx, gaps, fills)
    singles = [rigid_error_floor(ctx, g, f) for g, f in zip(gaps, fills, strict=True)]
    np.testing.assert_allclose(batched, singles, rtol=0, atol=1e-15)
    assert batched[0] == 0.0 and batched[1] > 0.01


def agreed_gap_case(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A six-marker cluster with marker 1 missing over 200:212 (0.12 s), where the
    interpolating spline and the rigid fit agree within 2 mm but one is far better:
    ``"smooth"``: the marker moves smoothly and the neighbours carry 0.3 mm of noise
    (the spline wins); ``"wiggle"``: the exactly rigid cluster shakes at 8 Hz by
    0.6 mm (the rigid fit wins). Returns the truth and the holed positions, metres."""
    rng = np.random.default_rng(21)
    positions, *_ = rigid_cluster(rng, 500, 6)
    if kind == "smooth":
        noise = rng.normal(0.0, 3e-4, positions.shape)
        noise[:, 1] = 0.0
        positions = positions + noise
    else:
        t = np.arange(500) / RATE_HZ
        positions = positions + 6e-4 * np.sin(2 * np.pi * 8.0 * t)[:, None, None]
    holed = positions.copy()
    holed[200:212, 1] = np.nan
    return positions, holed


@pytest.mark.parametrize("kind", ["smooth", "wiggle"])
def test_agreed_gap_takes_the_validated_better_of_spline_and_rigid_fit(kind: str) -> None:
    truth, holed = agreed_gap_case(kind)
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="auto")
    assert_contract(holed, filled, origin)
    entry = report["gaps"][0]
    assert entry["agreement"] == "spline and rigid_ls agree: only spline, rigid_ls, linear weighed"
    assert set(entry["expected_error_m"]) == {"spline", "rigid_ls", "linear"}
    ctx = context(holed)
    gap = find_gaps(~ctx.measured)[0]
    spline = spline_fill(holed[:, 1], ctx.measured[:, 1], gap, rate=RATE_HZ, context_s=0.25, smoothing=0)
    rigid = fill_rigid_ls(ctx, gap).values

    def error(values: np.ndarray) -> float:
        return float(np.linalg.norm(values - truth[200:212, 1], axis=1).mean())

    better, worse = (spline, rigid) if kind == "smooth" else (rigid, spline)
    assert error(better) < 0.2 * error(worse)  # the case is what it says
    assert error(filled[200:212, 1]) <= 1.2 * error(better)
    assert error(filled[200:212, 1]) < 0.5 * error(0.5 * (spline + rigid))


def test_interpolating_spline_refuses_a_gap_whose_edge_sample_is_missing() -> None:
    rng = np.random.default_rng(12)
    positions = two_segment_body(rng, 200)
    measured = np.ones((200, 10), dtype=bool)
    measured[20:30, 0] = False
    gaps = [Gap(0, 22, 30, 200), Gap(0, 20, 30, 200)]  # the first starts inside the hole
    fills = interpolating_spline_fills(positions, measured, gaps, rate=RATE_HZ, context_s=0.25)
    assert fills[0] is None and fills[1] is not None


def test_validation_plan_takes_the_nearest_measured_stretches_either_side() -> None:
    # Marker 0 measured but for 10:12 and the gap 40:50; artificial gaps need four
    # measured frames either side, and a third one keeps a gap's span from the others.
    holed = np.zeros((100, 1, 3))
    holed[10:12, 0] = np.nan
    holed[40:50, 0] = np.nan
    gap = Gap(0, 40, 50, 100)
    runs = MeasuredRuns(~np.isnan(holed).any(axis=2))
    assert validation_plan(context(holed), gap, runs) == (10, [25, 55])
    assert validation_plan(context(holed, auto_validation_windows=3), gap, runs) == (10, [25, 55, 73])
    # Too little room for the gap's length either side: half of it.
    holed[60:100, 0] = np.nan
    holed[0:25, 0] = np.nan
    short = Gap(0, 40, 50, 100)
    runs = MeasuredRuns(~np.isnan(holed).any(axis=2))
    assert validation_plan(context(holed), short, runs) == (5, [30])


def test_linear_fills_in_one_batch_equal_one_gap_at_a_time() -> None:
    rng = np.random.default_rng(13)
    positions = two_segment_body(rng, 300)
    gaps = [Gap(0, 10, 20, 300), Gap(4, 100, 101, 300), Gap(9, 250, 290, 300)]
    for gap, values in zip(gaps, linear_fills(positions, gaps), strict=True):
        np.testing.assert_array_equal(values, linear_fill(positions[:, gap.marker], gap))


def test_a_noisy_still_marker_takes_the_straight_line() -> None:
    # A subject standing still, every marker with 1 mm of noise: a spline through the
    # samples around a 0.1 s gap follows their noise, the straight line does not.
    rng = np.random.default_rng(2)
    positions, *_ = rigid_cluster(rng, 500, 6)
    truth = positions[:1] + 0.02 * (positions - positions[:1])
    holed = truth + rng.normal(0.0, 1e-3, truth.shape)
    holed[200:210, 1] = np.nan
    filled, origin, report = fill_gaps_with_report(holed, rate=RATE_HZ, method="auto")
    assert_contract(holed, filled, origin)
    entry = report["gaps"][0]
    assert entry["method"] == "linear" and (origin[200:210, 1] == ORIGIN_LINEAR).all()
    gap = find_gaps(np.isnan(holed).any(axis=2))[0]
    spline = spline_fill(holed[:, 1], ~np.isnan(holed[:, 1, 0]), gap, rate=RATE_HZ, context_s=0.25, smoothing=0)

    def error(values: np.ndarray) -> float:
        return float(np.linalg.norm(values - truth[200:210, 1], axis=1).mean())

    assert error(filled[200:210, 1]) < 0.5 * error(spline)
