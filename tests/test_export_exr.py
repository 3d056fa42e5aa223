"""OpenEXR motion texture, read back through the OpenEXR bindings directly."""

from __future__ import annotations

import json

import numpy as np
import OpenEXR
import pytest

from schemas.conventions import ORIGIN_MISSING
from schemas.tables import MarkerSamples
from tasks.export_bvh import LAB_TO_Y_UP
from tasks.export_exr import motion_texture, read_texture, write_exr
from tests.test_export_fixtures import make_markers, make_motion


def read_raw(path) -> tuple[np.ndarray, dict]:
    """RGBA and the ``origin`` channel ``(F, N, 5)`` float32 and the header, with
    nothing of ours in between."""
    with OpenEXR.File(str(path)) as exr:
        header = dict(exr.header())
        channels = exr.channels()
        assert set(channels) == {"RGBA", "origin"}
        rgba = np.array(channels["RGBA"].pixels)
        origin = np.array(channels["origin"].pixels)
    return np.concatenate([rgba, origin[..., None]], axis=2), header


def expected_rgba(motion, markers) -> np.ndarray:
    """R, G, B, A = 1, origin: what the file's five channels hold."""
    xyz = np.concatenate([motion.world_positions, markers.positions], axis=1) @ LAB_TO_Y_UP.T
    origin = np.concatenate([motion.joint_origin, markers.origin], axis=1)
    return np.concatenate([xyz.astype(np.float32), np.ones((*origin.shape, 1), dtype=np.float32),
                           origin[..., None].astype(np.float32)], axis=2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pixels_are_bit_exact_float32_and_attributes_equal(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n_frames = int(rng.integers(1, 200))
    motion = make_motion(seed=seed, n_frames=n_frames, unsolved=min(5, n_frames))
    markers = make_markers(seed=seed, n_frames=n_frames, n_points=int(rng.integers(1, 80)))
    prov = {"source": {"sha256": "ab" * 32}, "chain": [{"stage": "export_exr"}]}
    path = tmp_path / "motion.exr"
    meta = write_exr(motion, path, markers=markers, provenance=prov)
    rgba, header = read_raw(path)
    expected = expected_rgba(motion, markers)
    assert rgba.dtype == np.float32 and rgba.shape == (n_frames, motion.skeleton.n_joints + markers.n_points, 5)
    np.testing.assert_array_equal(rgba.view(np.uint32), expected.view(np.uint32))
    points = list(motion.skeleton.joint_names) + list(markers.labels)
    assert header["mocap/points"] == points
    assert header["mocap/point_kinds"] == ["joint"] * motion.skeleton.n_joints + ["marker"] * markers.n_points
    assert header["mocap/frames"] == n_frames and header["mocap/first_frame"] == 1
    assert header["mocap/rate"] == np.float32(motion.rate)
    assert header["mocap/length_unit"] == "m" and "Y up" in header["mocap/axes"]
    assert json.loads(header["mocap/provenance"]) == prov
    exact = json.loads(header["mocap/metadata"])
    assert exact == meta and exact["rate"] == motion.rate and exact["points"] == points
    assert header["compression"] == OpenEXR.ZIP_COMPRESSION


def test_missing_samples_are_nan_with_origin_255(tmp_path):
    markers = make_markers(seed=3, n_frames=60, n_points=20)
    path = tmp_path / "markers.exr"
    write_exr(None, path, markers=markers)
    rgba, _ = read_raw(path)
    missing = markers.origin == ORIGIN_MISSING
    assert missing.any()
    assert np.isnan(rgba[missing][:, :3]).all() and (rgba[missing][:, 4] == 255).all()
    assert np.isfinite(rgba[~missing]).all()
    np.testing.assert_array_equal(rgba[..., 4], markers.origin.astype(np.float32))
    # Measured, filled and missing texels alike are opaque.
    np.testing.assert_array_equal(rgba[..., 3], np.ones(markers.origin.shape, dtype=np.float32))


def test_strided_inputs_are_written_correctly(tmp_path):
    # Positions held frame-last in memory and viewed time-first: a non-contiguous array.
    rng = np.random.default_rng(4)
    stored = rng.normal(size=(7, 3, 33))
    positions = stored.transpose(2, 0, 1)
    assert not positions.flags.c_contiguous
    markers = MarkerSamples(
        tuple(f"P{i}" for i in range(7)), positions, np.zeros((33, 7), dtype=np.uint8),
        np.zeros((33, 7), dtype=np.float32), rate=100.0,
    )
    path = tmp_path / "strided.exr"
    write_exr(None, path, markers=markers, lab_to_export=np.eye(3))
    rgba, header = read_raw(path)
    np.testing.assert_array_equal(rgba[..., :3], positions.astype(np.float32))
    assert json.loads(header["mocap/metadata"])["lab_to_export"] == np.eye(3).tolist()


def test_known_values_of_one_joint_frame(tmp_path):
    motion = make_motion(seed=5, n_frames=2)
    path = tmp_path / "one.exr"
    write_exr(motion, path, lab_to_export=LAB_TO_Y_UP)
    rgba, _ = read_raw(path)
    x, y, z = motion.world_positions[1, 0]
    # lab (x, y, z) -> Y up (x, z, -y)
    np.testing.assert_array_equal(rgba[1, 0, :3], np.float32([x, z, -y]))


def test_our_reader_returns_what_was_written(tmp_path):
    motion = make_motion(seed=6, n_frames=30, unsolved=4)
    markers = make_markers(seed=6, n_frames=30, n_points=9)
    path = tmp_path / "motion.exr"
    write_exr(motion, path, markers=markers, provenance={"k": "v"})
    texture = read_texture(path)
    expected = motion_texture(motion, markers, provenance={"k": "v"})
    np.testing.assert_array_equal(texture.xyz.view(np.uint32), expected.xyz.view(np.uint32))
    np.testing.assert_array_equal(texture.origin, expected.origin)
    assert texture.names == expected.names and texture.kinds == expected.kinds
    assert texture.attributes == {k: (np.float32(v) if k == "rate" else v) for k, v in expected.attributes.items()}


def test_mismatched_or_empty_inputs_are_refused():
    with pytest.raises(ValueError):
        motion_texture(None, None)
    with pytest.raises(ValueError):
        motion_texture(make_motion(n_frames=10), make_markers(n_frames=11))
