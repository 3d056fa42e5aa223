"""Every export of a motion solved by the pipeline's own skeleton stage.

A generated dense-72 session (static trial and one dynamic trial, markers with
occlusion gaps, hips moving in their capsule) is calibrated and solved by
``tasks.skeleton`` / ``tasks.ik``; each export is then read back by its independent
reader, as for the constructed motions of the other export tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from archive.motion_parquet import (
    marker_samples_from_capture,
    read_motion_archive,
    write_motion_archive,
)
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import load_markerset
from schemas.motion import forward_kinematics
from schemas.tables import RESOLUTION, MarkerSamples
from synthetic.c3dfile import write_c3d
from synthetic.session import SessionOptions, generate_trial
from tasks.export_bvh import write_bvh
from tasks.export_exr import motion_texture, read_texture, write_exr
from tasks.export_gltf import write_gltf
from tasks.ik import solve_capture, solve_motion
from tasks.ingest import read_c3d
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


def test_exr_reads_back_exactly_and_parquet_within_its_resolution(solved, tmp_path):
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


def test_fk_of_the_archived_solved_motion_is_within_microns(solved, tmp_path):
    motion, markers = solved
    write_motion_archive(tmp_path, provenance={}, markers=markers, motion=motion)
    back = read_motion_archive(tmp_path).motion
    solved_cells = np.isfinite(motion.world_positions).all(axis=2)
    fk, _ = forward_kinematics(motion.skeleton.parents, motion.root_translation, motion.local_rotations,
                               motion.local_translations)
    stored = np.abs(back.world_positions - fk)[solved_cells].max()
    assert stored <= RESOLUTION["position_m"] / 2 + 1e-12, f"{stored * 1e6:.3f} um"  # the float64 FK, rounded
    refk, _ = forward_kinematics(back.skeleton.parents, back.root_translation, back.local_rotations,
                                 back.local_translations)
    again = np.abs(refk - fk)[solved_cells].max()
    assert again < 5e-6, f"{again * 1e6:.3f} um"  # FK of the stored rotations and translations


def test_bvh_and_gltf_of_the_re_read_archive_pose_as_the_solved_fk(solved, tmp_path):
    motion, markers = solved
    write_motion_archive(tmp_path, provenance={}, markers=markers, motion=motion)
    back = read_motion_archive(tmp_path)
    solved_cells = np.isfinite(motion.world_positions).all(axis=2)
    # Joints fixed at their rest offset read back exactly, so the BVH of the re-read
    # archive has position channels where the solved one has them, and only there.
    sockets = write_bvh(motion, tmp_path / "original.bvh")["position_channel_joints"]
    assert write_bvh(back.motion, tmp_path / "motion.bvh")["position_channel_joints"] == sockets
    fixed = [j for j in range(motion.skeleton.n_joints) if motion.skeleton.joint_names[j] not in sockets]
    np.testing.assert_array_equal(back.motion.local_translations[:, fixed], motion.local_translations[:, fixed])
    positions = bvhio_world_positions(tmp_path / "motion.bvh", motion.skeleton.joint_names, motion.n_frames)
    error = np.abs(positions[solved_cells] - motion.world_positions[solved_cells]).max()
    assert error < TOLERANCE_M, f"bvh {error * 1000:.4f} mm"
    write_gltf(back.motion, tmp_path / "motion.glb", markers=back.markers, provenance=back.provenance)
    assert_valid(tmp_path / "motion.glb")
    positions = joint_world_positions(tmp_path / "motion.glb", back.motion)
    error = np.abs(positions[solved_cells] - motion.world_positions[solved_cells]).max()
    assert error < TOLERANCE_M, f"glb {error * 1000:.4f} mm"


@pytest.fixture(scope="module", params=[12.0, 60.0], ids=["demo-12s", "dense72-60s"])
def generated_capture(request, tmp_path_factory):
    """A generated dense-72 trial as the pipeline sees it: written as a C3D (the demo
    session's trial length, and a 60 s one), ingested, and solved."""
    ms = load_markerset("dense72")
    options = SessionOptions(trial_seconds=request.param)
    static = generate_trial(ms, seed=3, index=0, options=options)
    trial = generate_trial(ms, seed=3, index=1, options=options)
    path = tmp_path_factory.mktemp("generated") / "trial.c3d"
    write_c3d(path, trial.markers_measured, trial.missing, list(trial.labels), [""] * len(trial.labels),
              trial.rate, "test", "dense72", False)
    capture = read_c3d(path)
    motion = solve_capture(capture, calibrate_skeleton(static.markers_measured, static.labels, ms))
    return path, capture, motion


def test_the_archive_of_a_generated_capture_is_smaller_than_its_c3d(generated_capture, tmp_path):
    path, capture, motion = generated_capture
    markers = marker_samples_from_capture(capture)
    written = write_motion_archive(tmp_path, provenance={"test": "size"}, markers=markers, motion=motion)
    sizes = {table: p.stat().st_size for table, p in written.items()}
    assert set(sizes) == {"markers", "joints", "skeleton", "quality"}
    assert sum(sizes.values()) < path.stat().st_size, f"{sizes} against C3D {path.stat().st_size} B"
