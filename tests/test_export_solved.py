"""Every export of a motion solved by the pipeline's own skeleton stage.

A generated dense-72 session (static trial and one dynamic trial, markers with
occlusion gaps, hips moving in their capsule) is calibrated and solved by
``tasks.skeleton`` / ``tasks.ik``; each export is then read back by its independent
reader, as for the constructed motions of the other export tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from archive.motion_parquet import read_motion_archive, write_motion_archive
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import load_markerset
from schemas.tables import MarkerSamples
from synthetic.session import generate_trial
from tasks.export_bvh import write_bvh
from tasks.export_exr import motion_texture, read_texture, write_exr
from tasks.export_gltf import write_gltf
from tasks.ik import solve_motion
from tasks.skeleton import calibrate_skeleton
from tests.test_export_bvh import TOLERANCE_M, bvhio_world_positions
from tests.test_export_gltf import assert_valid, joint_world_positions
from tests.test_motion_parquet import assert_same_markers, assert_same_motion

N_FRAMES = 240


@pytest.fixture(scope="module")
def solved():
    ms = load_markerset("dense72")
    static = generate_trial(ms, seed=11, index=0)
    trial = generate_trial(ms, seed=11, index=1)
    calibration = calibrate_skeleton(static.markers_measured, static.labels, ms)
    positions = np.ascontiguousarray(trial.markers_measured[:N_FRAMES])
    origin = np.where(np.isnan(positions).any(axis=2), ORIGIN_MISSING, ORIGIN_MEASURED).astype(np.uint8)
    motion = solve_motion(positions, trial.labels, calibration, rate=trial.rate, origin=origin)
    markers = MarkerSamples(
        trial.labels, positions, origin, np.full(origin.shape, 0.5, dtype=np.float32), trial.rate, 1
    )
    return motion, markers


def test_the_solved_motion_exercises_gaps_and_sockets(solved):
    motion, markers = solved
    assert (markers.origin == ORIGIN_MISSING).any()
    socket = motion.skeleton.index("hip_l")
    assert np.ptp(motion.local_translations[:, socket], axis=0).max() > 1e-6


def test_bvh_of_a_solved_motion_poses_as_our_fk_in_bvhio(solved, tmp_path):
    motion, _ = solved
    path = tmp_path / "motion.bvh"
    meta = write_bvh(motion, path)
    assert {"hip_l", "hip_r"} <= set(meta["position_channel_joints"])
    positions = bvhio_world_positions(path, motion.skeleton.joint_names, motion.n_frames)
    solved_cells = np.isfinite(motion.world_positions).all(axis=2)
    error = np.abs(positions[solved_cells] - motion.world_positions[solved_cells]).max()
    assert error < TOLERANCE_M, f"{error * 1000:.4f} mm"


def test_gltf_of_a_solved_motion_is_valid_and_poses_as_our_fk(solved, tmp_path):
    motion, markers = solved
    path = tmp_path / "motion.glb"
    write_gltf(motion, path, markers=markers, provenance={"test": "solved"})
    assert_valid(path)
    positions = joint_world_positions(path, motion)
    solved_cells = np.isfinite(motion.world_positions).all(axis=2)
    error = np.abs(positions[solved_cells] - motion.world_positions[solved_cells]).max()
    assert error < TOLERANCE_M, f"{error * 1000:.4f} mm"


def test_exr_and_parquet_of_a_solved_motion_read_back_exactly(solved, tmp_path):
    motion, markers = solved
    write_exr(motion, tmp_path / "motion.exr", markers=markers)
    texture = read_texture(tmp_path / "motion.exr")
    expected = motion_texture(motion, markers)
    np.testing.assert_array_equal(texture.xyz.view(np.uint32), expected.xyz.view(np.uint32))
    np.testing.assert_array_equal(texture.origin, expected.origin)
    write_motion_archive(tmp_path, provenance={"test": "solved"}, markers=markers, motion=motion)
    back = read_motion_archive(tmp_path)
    assert_same_markers(markers, back.markers)
    assert_same_motion(motion, back.motion)
