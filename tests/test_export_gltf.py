"""glTF export: the Khronos validator, and poses recomputed from the file by pygltflib
reading and transforms composed here (not by the writer)."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_MISSING
from schemas.motion import MotionResult, forward_kinematics
from tasks.export_bvh import LAB_TO_Y_UP
from tasks.export_gltf import TUBE_SIDES, continuous_quaternions, gltf_asset, write_gltf
from tests.conftest import REPO
from tests.test_export_fixtures import make_markers, make_motion

VALIDATOR_DIR = REPO / "tools" / "gltf-validator"
INSTALL_HINT = "install the Khronos glTF validator: npm ci --prefix tools/gltf-validator (needs Node 20 and npm)"
TOLERANCE_M = 1e-4
C = LAB_TO_Y_UP


def validate(path) -> dict:
    """The Khronos validator's report on ``path``; fails (never skips) when it is absent."""
    node = shutil.which("node")
    if node is None:
        pytest.fail(f"node is not on PATH; {INSTALL_HINT}", pytrace=False)
    if not (VALIDATOR_DIR / "node_modules" / "gltf-validator" / "package.json").is_file():
        pytest.fail(f"gltf-validator is not installed in {VALIDATOR_DIR}; {INSTALL_HINT}", pytrace=False)
    run = subprocess.run([node, str(VALIDATOR_DIR / "validate.js"), str(path)], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def assert_valid(path) -> None:
    issues = validate(path)["issues"]
    problems = [m for m in issues["messages"] if m["severity"] <= 1]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, problems


# -- an independent reading of the file ----------------------------------------------
_DTYPES = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def accessor(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    data = (gltf.binary_blob() if gltf.buffers[view.buffer].uri is None
            else gltf.get_data_from_buffer_uri(gltf.buffers[view.buffer].uri))
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    width = _WIDTH[acc.type]
    values = np.frombuffer(data, dtype=np.dtype(_DTYPES[acc.componentType]).newbyteorder("<"),
                           count=acc.count * width, offset=start)
    return values.reshape(acc.count, width) if width > 1 else values


def load(path) -> pygltflib.GLTF2:
    return pygltflib.GLTF2().load(str(path))


def node_tracks(gltf) -> dict[tuple[int, str], np.ndarray]:
    anim = gltf.animations[0]
    return {
        (ch.target.node, ch.target.path): accessor(gltf, anim.samplers[ch.sampler].output).astype(np.float64)
        for ch in anim.channels
    }


def world_matrices(gltf, frame: int, tracks) -> dict[int, np.ndarray]:
    """4x4 world matrix of every node at keyframe ``frame`` (export frame)."""
    out: dict[int, np.ndarray] = {}

    def local(i: int) -> np.ndarray:
        node = gltf.nodes[i]
        t = tracks.get((i, "translation"), None)
        r = tracks.get((i, "rotation"), None)
        s = tracks.get((i, "scale"), None)
        translation = t[frame] if t is not None else np.array(node.translation or [0, 0, 0], float)
        rotation = r[frame] if r is not None else np.array(node.rotation or [0, 0, 0, 1], float)
        scale = s[frame] if s is not None else np.array(node.scale or [1, 1, 1], float)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(rotation).as_matrix() * scale
        m[:3, 3] = translation
        return m

    def visit(i: int, parent: np.ndarray) -> None:
        out[i] = parent @ local(i)
        for k in gltf.nodes[i].children or []:
            visit(k, out[i])

    for root in gltf.scenes[gltf.scene].nodes:
        visit(root, np.eye(4))
    return out


def joint_world_positions(path, motion: MotionResult) -> np.ndarray:
    gltf = load(path)
    tracks = node_tracks(gltf)
    names = [n.name for n in gltf.nodes]
    index = [names.index(j) for j in motion.skeleton.joint_names]
    out = np.empty((motion.n_frames, len(index), 3))
    for f in range(motion.n_frames):
        world = world_matrices(gltf, f, tracks)
        out[f] = [world[i][:3, 3] for i in index]
    return out @ C  # back to the lab frame


# -- tests ---------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_validator_reports_no_errors_and_no_warnings(tmp_path, suffix):
    motion = make_motion(seed=0, n_frames=120, unsolved=10)
    path = tmp_path / f"motion{suffix}"
    write_gltf(motion, path, markers=make_markers(seed=0, n_frames=120, n_points=12), provenance={"k": 1})
    assert_valid(path)


@pytest.mark.parametrize("seed,n_frames", [(1, 1), (2, 2), (3, 47)])
def test_validator_accepts_seeded_random_motions(tmp_path, seed, n_frames):
    motion = make_motion(seed=seed, n_frames=n_frames, amplitude_deg=170.0)
    path = tmp_path / "motion.glb"
    write_gltf(motion, path)
    assert_valid(path)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_joint_world_positions_from_the_file_equal_our_fk(tmp_path, suffix):
    motion = make_motion(seed=4, n_frames=60, amplitude_deg=90.0)
    path = tmp_path / f"motion{suffix}"
    write_gltf(motion, path)
    error = np.abs(joint_world_positions(path, motion) - motion.world_positions).max()
    assert error < TOLERANCE_M, f"max deviation {error * 1000:.4f} mm"


def test_skinned_vertices_follow_their_bones(tmp_path):
    motion = make_motion(seed=5, n_frames=30, amplitude_deg=90.0)
    path = tmp_path / "motion.glb"
    write_gltf(motion, path)
    gltf = load(path)
    tracks = node_tracks(gltf)
    prim = gltf.meshes[0].primitives[0]
    vertices = accessor(gltf, prim.attributes.POSITION).astype(np.float64)
    joints = accessor(gltf, prim.attributes.JOINTS_0).astype(int)
    weights = accessor(gltf, prim.attributes.WEIGHTS_0).astype(np.float64)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6)
    skin = gltf.skins[0]
    ibm = accessor(gltf, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)
    # What our own FK says each joint does: rest (bind) pose from the skeleton offsets.
    sk = motion.skeleton
    rest = np.zeros((sk.n_joints, 3))
    for j in range(1, sk.n_joints):
        rest[j] = rest[sk.parents[j]] + C @ sk.offsets[j]
    fk_p, fk_r = forward_kinematics(sk.parents, motion.root_translation, motion.local_rotations,
                                    motion.local_translations)
    homogeneous = np.concatenate([vertices, np.ones((len(vertices), 1))], axis=1)
    for f in range(0, motion.n_frames, 7):
        world = world_matrices(gltf, f, tracks)
        from_file = np.zeros((len(vertices), 3))
        from_fk = np.zeros((len(vertices), 3))
        for slot in range(4):
            jm = np.stack([world[skin.joints[j]] @ ibm[j] for j in range(len(skin.joints))])
            from_file += weights[:, slot, None] * np.einsum("vij,vj->vi", jm[joints[:, slot]], homogeneous)[:, :3]
            r = C @ fk_r[f, joints[:, slot]] @ C.T
            moved = fk_p[f, joints[:, slot]] @ C.T + np.einsum("vij,vj->vi", r, vertices - rest[joints[:, slot]])
            from_fk += weights[:, slot, None] * moved
        error = np.abs(from_file - from_fk).max()
        assert error < TOLERANCE_M, f"frame {f}: skinned vertices {error * 1000:.4f} mm off"


def test_tubes_meet_at_every_joint_without_a_seam(tmp_path):
    motion = make_motion(seed=6, n_frames=20, amplitude_deg=120.0)
    path = tmp_path / "motion.glb"
    write_gltf(motion, path)
    gltf = load(path)
    prim = gltf.meshes[0].primitives[0]
    vertices = accessor(gltf, prim.attributes.POSITION)
    joints = accessor(gltf, prim.attributes.JOINTS_0)
    weights = accessor(gltf, prim.attributes.WEIGHTS_0)
    # Where two tubes meet at a joint, both boundary rings carry the joint and its parent
    # half and half: the same bind-pose points with the same weights deform identically,
    # so the tubes stay joined there whatever the two joints do.
    sk = motion.skeleton
    rest = np.zeros((sk.n_joints, 3))
    for j in range(1, sk.n_joints):
        rest[j] = rest[sk.parents[j]] + C @ sk.offsets[j]
    half = np.isclose(weights, 0.5)
    blended = np.flatnonzero(half.sum(axis=1) == 2)
    assert len(blended) > 0
    by_pair: dict[tuple[int, int], list[int]] = {}
    for v in blended:
        a, b = sorted(int(x) for x in joints[v][half[v]])
        by_pair.setdefault((a, b), []).append(int(v))
    for (a, b), members in by_pair.items():
        assert sk.parents[b] == a, "blends only across a joint, between the joint and its parent"
        assert np.linalg.norm(vertices[members] - rest[b], axis=1).max() <= 0.0601
    for j in range(1, sk.n_joints):
        parent = int(sk.parents[j])
        n_out = int((sk.parents == j).sum())
        if sk.parents[parent] >= 0 and n_out:
            # the tube arriving at j and every tube leaving it: rings of TUBE_SIDES, plus caps
            assert len(by_pair[(parent, j)]) >= TUBE_SIDES * (1 + n_out), sk.joint_names[j]


def test_animation_tracks_unit_continuous_quaternions_and_times(tmp_path):
    motion = make_motion(seed=7, n_frames=100, amplitude_deg=175.0)
    path = tmp_path / "motion.glb"
    write_gltf(motion, path)
    gltf = load(path)
    anim = gltf.animations[0]
    assert len(gltf.animations) == 1
    times = accessor(gltf, anim.samplers[0].input)
    np.testing.assert_array_equal(times, (np.arange(100) / motion.rate).astype(np.float32))
    acc = gltf.accessors[anim.samplers[0].input]
    assert acc.min == [float(times[0])] and acc.max == [float(times[-1])]
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        assert sampler.interpolation == "LINEAR" and sampler.input == anim.samplers[0].input
        if ch.target.path == "rotation":
            q = accessor(gltf, sampler.output).astype(np.float64)
            np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
            assert (np.einsum("fi,fi->f", q[1:], q[:-1]) >= 0).all()
    translated = {gltf.nodes[ch.target.node].name for ch in anim.channels if ch.target.path == "translation"}
    assert translated == {"root", "hip_l", "hip_r", "shoulder_l", "shoulder_r"}


def test_markers_are_animated_nodes_hidden_where_missing(tmp_path):
    motion = make_motion(seed=8, n_frames=80)
    markers = make_markers(seed=8, n_frames=80, n_points=16)
    path = tmp_path / "motion.glb"
    write_gltf(motion, path, markers=markers, provenance={"source": "x"})
    gltf = load(path)
    tracks = node_tracks(gltf)
    names = [n.name for n in gltf.nodes]
    for p, label in enumerate(markers.labels):
        i = names.index(f"marker:{label}")
        assert i in gltf.scenes[0].nodes
        translation = tracks[(i, "translation")] @ C
        present = markers.origin[:, p] != ORIGIN_MISSING
        np.testing.assert_allclose(translation[present], markers.positions[present, p], atol=1e-6)
        assert np.isfinite(translation).all()
        if not present.all():
            np.testing.assert_array_equal(tracks[(i, "scale")][:, 0], present.astype(float))
        runs = (gltf.nodes[i].extras or {}).get("not_measured", [])
        codes = np.zeros(markers.n_frames, dtype=np.uint8)
        for start, length, code in runs:
            codes[start : start + length] = code
        np.testing.assert_array_equal(codes, markers.origin[:, p])
    assert gltf.asset.extras["provenance"] == {"source": "x"}


def test_unsolved_joints_hold_and_are_listed_in_extras(tmp_path):
    motion = make_motion(seed=9, n_frames=40, unsolved=25)
    rotations = np.array(motion.local_rotations)
    rotations[motion.joint_origin == ORIGIN_MISSING] = np.nan
    motion = MotionResult(**{**motion.__dict__, "local_rotations": rotations})
    path = tmp_path / "motion.glb"
    write_gltf(motion, path)
    assert_valid(path)
    gltf = load(path)
    for j, name in enumerate(motion.skeleton.joint_names):
        node = next(n for n in gltf.nodes if n.name == name)
        codes = np.zeros(motion.n_frames, dtype=np.uint8)
        for start, length, code in (node.extras or {}).get("not_measured", []):
            codes[start : start + length] = code
        np.testing.assert_array_equal(codes, motion.joint_origin[:, j])


def test_continuous_quaternions_known_values():
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0, -1.0], [0, 0, 0.6, -0.8], [0, 0, 0, 2.0]])
    out = continuous_quaternions(q)
    np.testing.assert_allclose(out, [[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, -0.6, 0.8], [0, 0, 0, 1]])


def test_an_empty_motion_or_a_mirroring_frame_is_refused():
    with pytest.raises(ValueError):
        gltf_asset(make_motion(seed=0, n_frames=0))
    with pytest.raises(ValueError):
        gltf_asset(make_motion(seed=0, n_frames=3), lab_to_export=np.diag([1.0, 1.0, -1.0]))


def test_any_proper_rotation_to_the_export_frame_keeps_the_poses(tmp_path):
    motion = make_motion(seed=10, n_frames=20)
    turn = Rotation.from_euler("xyz", [-90.0, 30.0, 10.0], degrees=True).as_matrix()
    path = tmp_path / "turned.glb"
    write_gltf(motion, path, lab_to_export=turn)
    assert_valid(path)
    gltf = load(path)
    tracks = node_tracks(gltf)
    names = [n.name for n in gltf.nodes]
    world = np.array([[world_matrices(gltf, f, tracks)[names.index(j)][:3, 3] for j in motion.skeleton.joint_names]
                      for f in range(20)])
    assert np.abs(world @ turn - motion.world_positions).max() < TOLERANCE_M
    assert np.allclose(gltf.asset.extras["lab_to_export"], turn)
