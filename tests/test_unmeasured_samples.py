"""The runs of samples that are not measurements and the holding of unsolved samples,
shared by every writer."""

from __future__ import annotations

import numpy as np

from schemas.conventions import ORIGIN_MISSING, ORIGIN_RIGID3
from tasks import export_bvh, export_c3d, export_gltf, export_opensim
from tasks.unmeasured_samples import OriginRuns, column_runs, hold_unsolved, origin_runs, origin_runs_by_column
from tests.test_export_fixtures import make_markers, make_motion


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


def test_runs_found_once_are_the_runs_of_every_column():
    rng = np.random.default_rng(11)
    for n_frames in (0, 1, 29):
        origin = rng.choice(np.array([0, 0, 3, ORIGIN_MISSING], dtype=np.uint8), (n_frames, 5))
        found = OriginRuns.of(origin)
        assert found.by_column == [origin_runs(origin[:, k]) for k in range(5)]
        for mine, alone in zip((found.column, found.start, found.length, found.code), column_runs(origin), strict=True):
            np.testing.assert_array_equal(mine, alone)


def test_writers_given_the_shared_runs_and_rotations_write_what_they_write_alone(tmp_path):
    motion = make_motion(seed=4, n_frames=90, unsolved=12)
    markers = make_markers(seed=4, n_frames=90, n_points=10)
    joint_runs, marker_runs = OriginRuns.of(motion.joint_origin), OriginRuns.of(markers.origin)
    rotations = export_bvh.export_rotations(motion)
    shared = {"rotations": rotations, "joint_runs": joint_runs, "marker_runs": marker_runs}
    for given, folder in ((shared, tmp_path / "shared"), ({}, tmp_path / "alone")):
        folder.mkdir()
        channels = export_bvh.BvhChannels(motion, rotations=given.get("rotations"), joint_runs=given.get("joint_runs"))
        for choice in (export_bvh.SOCKET_CHANNELS, export_bvh.SOCKET_REST):
            export_bvh.write_document(channels.document(choice), folder / f"{choice}.bvh")
        export_gltf.write_gltf(motion, folder / "motion.glb", markers=markers, **given)
        export_opensim.write_mot(motion, folder / "motion.mot", joint_runs=given.get("joint_runs"))
        export_opensim.write_trc(markers, folder / "markers.trc", marker_runs=given.get("marker_runs"))
        export_c3d.write_c3d(markers, folder / "markers.c3d", units_declared="mm", unit_scale=1e-3,
                             marker_runs=given.get("marker_runs"))
    names = sorted(p.name for p in (tmp_path / "alone").iterdir())
    assert names == ["channels.bvh", "markers.c3d", "markers.trc", "motion.glb", "motion.mot", "rest.bvh"]
    for name in names:
        assert (tmp_path / "shared" / name).read_bytes() == (tmp_path / "alone" / name).read_bytes(), name
