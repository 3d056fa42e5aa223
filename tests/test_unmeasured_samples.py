"""The runs of samples that are not measurements and the holding of unsolved samples,
shared by every writer."""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_MISSING, ORIGIN_RIGID3
from tasks.unmeasured_samples import hold_unsolved, origin_runs, origin_runs_by_column


def test_origin_runs_known_values():
    origin = np.array([0, 0, 3, 3, 0, 255, 255, 255, 0], dtype=np.uint8)
    assert origin_runs(origin) == [[2, 2, ORIGIN_RIGID3], [5, 3, ORIGIN_MISSING]]
    assert origin_runs(np.zeros(4, dtype=np.uint8)) == []


def test_hold_unsolved_known_values():
    nan = [np.nan] * 3
    track = np.array([nan, [1.0, 2, 3], nan, [4.0, 5, 6]])
    np.testing.assert_array_equal(
        hold_unsolved(track, np.array([9.0, 9, 9])), [[9, 9, 9], [1, 2, 3], [1, 2, 3], [4, 5, 6]]
    )
    two = np.stack([track, track[::-1]], axis=1)
    np.testing.assert_array_equal(hold_unsolved(two, np.zeros(3))[:, 1], [[4, 5, 6], [4, 5, 6], [1, 2, 3], [1, 2, 3]])


def test_the_runs_of_every_column_at_once_are_each_column_s_runs():
    rng = np.random.default_rng(8)
    for n_frames in (0, 1, 2, 37):
        origin = rng.choice(np.array([0, 0, 0, 3, ORIGIN_MISSING], dtype=np.uint8), (n_frames, 6))
        assert origin_runs_by_column(origin) == [origin_runs(origin[:, k]) for k in range(6)]


def test_holding_many_columns_at_once_holds_each_column():
    rng = np.random.default_rng(9)
    values = rng.normal(size=(40, 5, 3))
    values[rng.random((40, 5)) < 0.2] = np.nan
    values[:, 2] = rng.normal(size=(40, 3))  # a column without gaps
    fallback = np.array([7.0, 8.0, 9.0])
    held = hold_unsolved(values, fallback)
    for k in range(5):
        assert held[:, k].tobytes() == hold_unsolved(values[:, k], fallback).tobytes()
