"""The export stage's new files: named in its outputs and in ``exports.json``, made
for a solved capture and for markers alone, and the root-only BVH read by pybvh."""

from __future__ import annotations

import numpy as np
import pybvh
import pytest

from archive.carriers import load_carrier
from flows import stages
from schemas.conventions import ORIGIN_RIGID3
from schemas.motion import forward_kinematics
from schemas.tables import MarkerSamples
from tasks.export_bvh import LAB_TO_Y_UP
from tests.exported import export_generated, export_real
from tests.test_export_bvh import TOLERANCE_M

NEW_FILES = (stages.C3D_FILE, stages.TRC_FILE, stages.MOT_FILE, stages.BVH_ROOT_ONLY_FILE)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    return export_generated(tmp_path_factory.mktemp("stage-files"))


def test_the_stage_declares_the_new_files_and_versions_them():
    spec = stages.STAGE_BY_NAME["export"]
    assert set(NEW_FILES) <= set(spec.outputs)
    for part in ("c3d-", "opensim-", "bvh-root-only-"):
        assert part in spec.version


def test_a_solved_capture_gets_every_file_listed_in_exports_json(generated):
    for name in NEW_FILES:
        assert (generated.work / name).stat().st_size > 0, name
    exports = generated.exports
    assert {"c3d", "trc", "mot", "bvh_root_only"} <= set(exports)
    assert exports["c3d"]["unit"] == "mm" and exports["trc"]["unit"] == "mm"
    assert exports["bvh_root_only"]["file"] == stages.BVH_ROOT_ONLY_FILE
    assert "hip and shoulder displacement" in exports["bvh_root_only"]["drops"]
    assert exports["bvh_root_only"]["position_channel_joints"] == []


def test_markers_alone_get_the_c3d_and_the_trc_only(tmp_path):
    # The Vicon upper-limb file matches no shipped marker set: no skeleton, no motion.
    exported = export_real("ezc3d/vicon_upper_limb.c3d", tmp_path)
    assert exported.markerset is None
    assert (exported.work / stages.C3D_FILE).is_file() and (exported.work / stages.TRC_FILE).is_file()
    assert not (exported.work / stages.MOT_FILE).exists() and not (exported.work / stages.BVH_ROOT_ONLY_FILE).exists()
    assert {"c3d", "trc"} <= set(exported.exports) and not {"mot", "bvh_root_only"} & set(exported.exports)


def test_pybvh_refuses_motion_bvh_and_reads_the_root_only_variant(generated):
    with pytest.raises(ValueError, match="position channels"):
        pybvh.read_bvh_file(str(generated.work / "motion.bvh"), world_up="+y")
    motion = load_carrier(generated.work, "motion")
    bvh = pybvh.read_bvh_file(str(generated.work / stages.BVH_ROOT_ONLY_FILE), world_up="+y")
    nodes = [node.name for node in bvh.nodes]
    posed = pybvh.frames_to_node_positions(bvh) / 100.0 @ LAB_TO_Y_UP
    positions = posed[:, [nodes.index(name) for name in motion.skeleton.joint_names]]
    rest = np.broadcast_to(motion.skeleton.offsets, motion.local_translations.shape)
    quats = np.where(np.isfinite(motion.local_rotations), motion.local_rotations, [0.0, 0.0, 0.0, 1.0])
    expected, _ = forward_kinematics(motion.skeleton.parents, motion.root_translation, quats, rest)
    solved = np.isfinite(expected).all(axis=2)
    assert np.abs(positions[solved] - expected[solved]).max() < TOLERANCE_M
    # What it drops, as stated: the joints' displacement in their sockets.
    stated = generated.exports["bvh_root_only"]["rest_approximation_max_error_m"]
    error = np.linalg.norm(positions - motion.world_positions, axis=2)
    assert np.nanmax(error) == pytest.approx(stated, abs=TOLERANCE_M)
    assert stated > 0.001


def test_a_c3d_that_cannot_hold_its_runs_is_recorded_and_the_rest_written(tmp_path):
    n_frames, n_points = 400, 60
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    origin[::2] = ORIGIN_RIGID3
    markers = MarkerSamples(tuple(f"M{i}" for i in range(n_points)), np.zeros((n_frames, n_points, 3)), origin,
                            np.zeros((n_frames, n_points), dtype=np.float32), 100.0, 1)
    meta: dict = {}
    written = stages.write_biomechanics_exports(tmp_path, markers, None, {"units_declared": "mm", "unit_scale": 0.001},
                                                meta)
    assert written == [stages.TRC_FILE] and (tmp_path / stages.TRC_FILE).is_file()
    assert not (tmp_path / stages.C3D_FILE).exists()
    assert "12000 runs" in meta["c3d"]["not_written"]
