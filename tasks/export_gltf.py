"""glTF 2.0 export: the skeleton as skinned nodes, its motion as one animation.

What the file holds (``.glb`` by default, ``.gltf`` with the buffer embedded on request)
    * One node per joint, parented as in the skeleton; at rest a node has the joint's
      rest offset as translation and no rotation (the bind pose is the calibrated rest
      pose; the root sits at the origin).
    * A skin over those nodes with inverse bind matrices, and a skinned mesh on a node
      of its own at the scene root (a skin needs a mesh): an octagonal tube per bone,
      with end caps. A bone runs from a joint to its child (leaves: a nominal quarter
      of their own offset further on) and is moved by that joint; the rings near each
      end are weighted half and half with the joint across the boundary, so adjacent
      tubes deform together and show no seam.
    * One animation, ``motion``: per joint a rotation channel (unit quaternions, signs
      kept continuous from frame to frame) and, for the root and joints whose local
      translation varies (the hips in their capsule), a translation channel; LINEAR,
      one shared time accessor (seconds from the first frame, with min and max).
    * Optionally, markers as animated nodes ``marker:<label>`` at the scene root, each
      showing a small octahedron; a missing sample keeps the last position and scales
      the node to 0 (a STEP scale channel), so a gap is never drawn as a measurement.
    * ``extras``: the provenance JSON and origin codes on the asset; on every joint and
      marker node, the frame runs of samples that are not measurements
      (``[start_frame, length, origin_code]``).

Axes and units: +Y up, metres, right-handed (``tasks.export_bvh.LAB_TO_Y_UP``: X = lab
x, Y = lab z, Z = -lab y). Unsolved joint samples hold the last solved value, as in the
BVH export; their runs are in the node extras.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MISSING, documented_origin_names
from schemas.motion import MotionResult
from schemas.tables import MarkerSamples
from tasks.export_bvh import LAB_TO_Y_UP, export_rotations, socket_joints
from tasks.unmeasured_samples import OriginRuns, hold_unsolved

ALGORITHM_VERSION: Final = "1.0.0"

TUBE_SIDES: Final = 8
# Ring positions along a bone (fraction from the joint that moves it to its child).
RING_FRACTIONS: Final = (0.0, 0.15, 0.5, 0.85, 1.0)
# Rings within this fraction of either end blend towards the joint across that end.
BLEND_SPAN: Final = 0.3
MARKER_SIZE_M: Final = 0.01

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


@dataclass(frozen=True)
class GltfAsset:
    """A glTF document: its JSON (buffer 0 without a ``uri``) and the binary buffer."""

    document: dict[str, Any]
    binary: bytes

    def glb(self) -> bytes:
        """The binary container: header, JSON chunk (space padded), BIN chunk."""
        text = json.dumps(self.document, separators=(",", ":"), allow_nan=False).encode()
        text += b" " * (-len(text) % 4)
        binary = self.binary + b"\0" * (-len(self.binary) % 4)
        total = 12 + 8 + len(text) + 8 + len(binary)
        return b"".join(
            [
                struct.pack("<III", _GLB_MAGIC, 2, total),
                struct.pack("<II", len(text), _GLB_JSON), text,
                struct.pack("<II", len(binary), _GLB_BIN), binary,
            ]
        )

    def gltf(self) -> bytes:
        """The JSON form with the buffer embedded as a base64 data URI."""
        document = json.loads(json.dumps(self.document))
        encoded = base64.b64encode(self.binary).decode("ascii")
        document["buffers"][0]["uri"] = "data:application/octet-stream;base64," + encoded
        return json.dumps(document, indent=1, allow_nan=False).encode()


class _Builder:
    """Accumulates buffer views and accessors into one little-endian buffer."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, data: np.ndarray, kind: str, *, target: int | None = None, bounds: bool = False) -> int:
        data = np.ascontiguousarray(data)
        component = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint8): _UBYTE,
                     np.dtype(np.uint16): _USHORT, np.dtype(np.uint32): _UINT}[data.dtype]
        raw = data.astype(data.dtype.newbyteorder("<"), copy=False).tobytes()
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self.size, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self.chunks.append(raw + b"\0" * (-len(raw) % 4))
        self.size += len(raw) + (-len(raw) % 4)
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[kind]
        accessor: dict[str, Any] = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": int(data.size // width),
            "type": kind,
        }
        if bounds:
            flat = data.reshape(-1, width)
            accessor["min"] = [float(v) for v in flat.min(axis=0)]
            accessor["max"] = [float(v) for v in flat.max(axis=0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def buffer(self) -> bytes:
        return b"".join(self.chunks)


def continuous_quaternions(quats: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(F, 4)`` with each sign chosen nearest the previous frame."""
    q = quats / np.linalg.norm(quats, axis=-1, keepdims=True)
    if len(q) > 1:
        flips = np.einsum("fi,fi->f", q[1:], q[:-1]) < 0
        sign = np.where(np.concatenate([[False], np.cumsum(flips) % 2 == 1]), -1.0, 1.0)
        q = q * sign[:, None]
    return q


def bone_segments(motion: MotionResult, rest_world: np.ndarray,
                  c: np.ndarray) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Bones as ``(owner, child_or_-1, start, end)`` in the export frame at rest."""
    sk = motion.skeleton
    has_child = np.zeros(sk.n_joints, dtype=bool)
    bones = []
    for j in range(1, sk.n_joints):
        p = int(sk.parents[j])
        has_child[p] = True
        if np.linalg.norm(sk.offsets[j]) > 0:
            bones.append((p, j, rest_world[p], rest_world[j]))
    for j in range(sk.n_joints):
        if not has_child[j] and np.linalg.norm(sk.offsets[j]) > 0:
            bones.append((j, -1, rest_world[j], rest_world[j] + 0.25 * (c @ sk.offsets[j])))
    return bones


def tube_mesh(
    bones: list[tuple[int, int, np.ndarray, np.ndarray]], parents: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Skinned tubes: positions ``(V, 3)`` float32 metres, joints ``(V, 4)`` uint16,
    weights ``(V, 4)`` float32 (rows sum to 1), triangle indices ``(T*3,)`` uint32."""
    positions, joints, weights, triangles = [], [], [], []
    angle = 2 * np.pi * np.arange(TUBE_SIDES) / TUBE_SIDES
    for owner, child, start, end in bones:
        axis = end - start
        length = float(np.linalg.norm(axis))
        direction = axis / length
        helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(direction, helper)
        u /= np.linalg.norm(u)
        v = np.cross(direction, u)
        radius = float(np.clip(0.15 * length, 0.012, 0.06))
        grandparent = int(parents[owner])
        base = sum(len(p) for p in positions)
        ring_points, ring_joints, ring_weights = [], [], []
        for s in RING_FRACTIONS:
            centre = start + s * axis
            ring = centre + radius * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v)
            ring_points.append(ring)
            toward_previous = 0.5 * max(0.0, 1.0 - s / BLEND_SPAN) if grandparent >= 0 else 0.0
            toward_child = 0.5 * max(0.0, 1.0 - (1.0 - s) / BLEND_SPAN) if child >= 0 else 0.0
            slots = [(owner, 1.0 - toward_previous - toward_child)]
            if toward_previous:
                slots.append((grandparent, toward_previous))
            if toward_child:
                slots.append((child, toward_child))
            j_row = [s_[0] for s_ in slots] + [0] * (4 - len(slots))
            w_row = [s_[1] for s_ in slots] + [0.0] * (4 - len(slots))
            ring_joints.append(j_row)
            ring_weights.append(w_row)
        # Each cap centre shares the weights of the ring it closes.
        positions.append(np.concatenate([*ring_points, start[None], end[None]]))
        joint_rows = [*ring_joints, ring_joints[0], ring_joints[-1]]
        weight_rows = [*ring_weights, ring_weights[0], ring_weights[-1]]
        counts = [TUBE_SIDES] * len(RING_FRACTIONS) + [1, 1]
        joints.append(np.repeat(np.array(joint_rows), counts, axis=0))
        weights.append(np.repeat(np.array(weight_rows), counts, axis=0))
        n_rings = len(RING_FRACTIONS)
        k = np.arange(TUBE_SIDES)
        k_next = (k + 1) % TUBE_SIDES
        for r in range(n_rings - 1):
            a, b = base + r * TUBE_SIDES + k, base + r * TUBE_SIDES + k_next
            a2, b2 = a + TUBE_SIDES, b + TUBE_SIDES
            triangles += [np.stack([a, b, b2], axis=1), np.stack([a, b2, a2], axis=1)]
        start_cap, end_cap = base + n_rings * TUBE_SIDES, base + n_rings * TUBE_SIDES + 1
        first, last = base + k, base + (n_rings - 1) * TUBE_SIDES + k
        last_next = base + (n_rings - 1) * TUBE_SIDES + k_next
        triangles += [
            np.stack([np.full(TUBE_SIDES, start_cap), base + k_next, first], axis=1),
            np.stack([np.full(TUBE_SIDES, end_cap), last, last_next], axis=1),
        ]
    return (
        np.concatenate(positions).astype(np.float32),
        np.concatenate(joints).astype(np.uint16),
        np.concatenate(weights).astype(np.float32),
        np.concatenate(triangles).reshape(-1).astype(np.uint32),
    )


def octahedron(size: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(6, 3)`` float32 and indices ``(24,)`` uint16 of a small octahedron."""
    vertices = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float32
    ) * np.float32(size / 2)
    faces = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    return vertices, np.array(faces, dtype=np.uint16).reshape(-1)


def axes_description(lab_to_export: np.ndarray) -> str:
    """Words for the export frame recorded in the file and the archive metadata."""
    if np.array_equal(lab_to_export, LAB_TO_Y_UP):
        return "+Y up, metres; X = lab x, Y = lab z, Z = -lab y"
    return "metres; export = lab_to_export @ lab (a rotation given by the caller)"


def gltf_asset(
    motion: MotionResult,
    *,
    markers: MarkerSamples | None = None,
    provenance: dict[str, Any] | None = None,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    rotations: np.ndarray | None = None,
    joint_runs: OriginRuns | None = None,
    marker_runs: OriginRuns | None = None,
) -> GltfAsset:
    """The glTF document of ``motion`` (and ``markers``); module docstring: contents.

    ``rotations`` (``export_rotations(motion, lab_to_export)``), ``joint_runs``
    (``OriginRuns.of(motion.joint_origin)``) and ``marker_runs``
    (``OriginRuns.of(markers.origin)``): when they are made already for the other
    exports of the capture."""
    if not motion.rate > 0:
        raise ValueError("an animation needs a positive frame rate")
    if motion.n_frames < 1:
        raise ValueError("an animation needs at least one frame")
    c = np.asarray(lab_to_export, dtype=np.float64)
    if c.shape != (3, 3) or not np.allclose(c @ c.T, np.eye(3)) or not np.isclose(np.linalg.det(c), 1.0):
        raise ValueError("lab_to_export must be a proper rotation (glTF frames are right-handed)")
    sk = motion.skeleton
    n_frames, n_joints = motion.n_frames, sk.n_joints
    builder = _Builder()
    rest_offsets = sk.offsets @ c.T
    rest_offsets[0] = 0.0
    rest_world = np.zeros((n_joints, 3))
    for j in range(1, n_joints):
        rest_world[j] = rest_world[int(sk.parents[j])] + rest_offsets[j]

    nodes: list[dict[str, Any]] = []
    joint_not_measured = (OriginRuns.of(motion.joint_origin) if joint_runs is None else joint_runs).by_column
    for j, name in enumerate(sk.joint_names):
        node: dict[str, Any] = {"name": name}
        if np.any(rest_offsets[j]):
            node["translation"] = [float(x) for x in rest_offsets[j]]
        children = [k for k in range(n_joints) if sk.parents[k] == j]
        if children:
            node["children"] = children
        if joint_not_measured[j]:
            node["extras"] = {"not_measured": joint_not_measured[j]}
        nodes.append(node)

    # Skinned mesh in the bind (rest) pose, export frame.
    positions, joints, weights, indices = tube_mesh(bone_segments(motion, rest_world, c), sk.parents)
    ibm = np.tile(np.eye(4, dtype=np.float32), (n_joints, 1, 1))
    ibm[:, :3, 3] = -rest_world
    mesh_attributes = {
        "POSITION": builder.add(positions, "VEC3", target=_ARRAY_BUFFER, bounds=True),
        "JOINTS_0": builder.add(joints, "VEC4", target=_ARRAY_BUFFER),
        "WEIGHTS_0": builder.add(weights, "VEC4", target=_ARRAY_BUFFER),
    }
    index_accessor = builder.add(indices, "SCALAR", target=_ELEMENT_ARRAY_BUFFER)
    ibm_accessor = builder.add(np.ascontiguousarray(ibm.transpose(0, 2, 1)), "MAT4")  # column-major
    meshes = [
        {
            "name": "skeleton_tubes",
            "primitives": [{"attributes": mesh_attributes, "indices": index_accessor, "material": 0}],
        }
    ]
    mesh_node = len(nodes)
    nodes.append({"name": "skin_mesh", "mesh": 0, "skin": 0})

    # Animation.
    times = (np.arange(n_frames) / motion.rate).astype(np.float32)
    time_accessor = builder.add(times, "SCALAR", bounds=True)
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []

    def animate(node: int, path: str, values: np.ndarray, interpolation: str = "LINEAR") -> None:
        kind = "VEC4" if path == "rotation" else "VEC3"
        samplers.append({"input": time_accessor, "output": builder.add(values.astype(np.float32), kind),
                         "interpolation": interpolation})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    sockets = set(socket_joints(motion))
    turned = export_rotations(motion, c) if rotations is None else rotations
    for j in range(n_joints):
        animate(j, "rotation", continuous_quaternions(np.ascontiguousarray(turned[:, j])))
        if j == 0 or j in sockets:
            source = motion.root_translation if j == 0 else motion.local_translations[:, j]
            animate(j, "translation", hold_unsolved(np.asarray(source, dtype=np.float64), sk.offsets[j]) @ c.T)

    scene_nodes = [0, mesh_node]
    if markers is not None:
        if markers.n_frames != n_frames:
            raise ValueError("markers and motion must have the same frames")
        vertices, faces = octahedron(MARKER_SIZE_M)
        meshes.append(
            {
                "name": "marker",
                "primitives": [
                    {
                        "attributes": {"POSITION": builder.add(vertices, "VEC3", target=_ARRAY_BUFFER, bounds=True)},
                        "indices": builder.add(faces, "SCALAR", target=_ELEMENT_ARRAY_BUFFER),
                        "material": 1,
                    }
                ],
            }
        )
        tracks = hold_unsolved(markers.positions, np.zeros(3)) @ c.T
        marker_not_measured = (OriginRuns.of(markers.origin) if marker_runs is None else marker_runs).by_column
        # A flagged sample is hidden like a missing one: it is no measurement.
        present = ~np.isin(markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
        hidden = ~present.all(axis=0)
        for p, label in enumerate(markers.labels):
            node_index = len(nodes)
            node = {"name": f"marker:{label}", "mesh": 1}
            if marker_not_measured[p]:
                node["extras"] = {"not_measured": marker_not_measured[p]}
            nodes.append(node)
            scene_nodes.append(node_index)
            animate(node_index, "translation", tracks[:, p])
            if hidden[p]:
                scale = present[:, p].astype(np.float64)
                animate(node_index, "scale", np.repeat(scale[:, None], 3, axis=1), "STEP")

    document: dict[str, Any] = {
        "asset": {
            "version": "2.0",
            "generator": f"mocap-archive export_gltf {ALGORITHM_VERSION}",
            "extras": {
                "provenance": provenance or {},
                "origin_codes": {str(k): v for k, v in documented_origin_names(
                    markers is not None and bool((markers.origin == ORIGIN_FLAGGED).any())).items()},
                "axes": axes_description(c),
                "lab_to_export": c.tolist(),
                "rate": motion.rate,
                "first_frame": motion.first_frame,
            },
        },
        "scene": 0,
        "scenes": [{"nodes": scene_nodes}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": [
            {"name": "body", "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.75, 0.7, 1.0], "metallicFactor": 0.0}},
            {"name": "marker",
             "pbrMetallicRoughness": {"baseColorFactor": [0.9, 0.2, 0.1, 1.0], "metallicFactor": 0.0}},
        ],
        "skins": [{"name": "skeleton", "inverseBindMatrices": ibm_accessor, "skeleton": 0,
                   "joints": list(range(n_joints))}],
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
        "accessors": builder.accessors,
        "bufferViews": builder.views,
        "buffers": [{"byteLength": builder.size}],
    }
    if markers is None:
        document["materials"] = document["materials"][:1]
    return GltfAsset(document, builder.buffer())


def write_gltf(
    motion: MotionResult,
    path: Path,
    *,
    markers: MarkerSamples | None = None,
    provenance: dict[str, Any] | None = None,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    rotations: np.ndarray | None = None,
    joint_runs: OriginRuns | None = None,
    marker_runs: OriginRuns | None = None,
) -> dict[str, Any]:
    """Write ``.glb`` (or ``.gltf``, chosen by the suffix) and return its metadata;
    ``rotations``, ``joint_runs``, ``marker_runs``: as :func:`gltf_asset` takes them."""
    asset = gltf_asset(motion, markers=markers, provenance=provenance, lab_to_export=lab_to_export,
                       rotations=rotations, joint_runs=joint_runs, marker_runs=marker_runs)
    path = Path(path)
    binary = path.suffix.lower() != ".gltf"
    path.write_bytes(asset.glb() if binary else asset.gltf())
    return {
        "format": "glb" if binary else "gltf",
        "algorithm_version": ALGORITHM_VERSION,
        "unit": "m",
        "axes": axes_description(np.asarray(lab_to_export, dtype=float)),
        "lab_to_export": np.asarray(lab_to_export, dtype=float).tolist(),
        "frames": motion.n_frames,
        "rate": motion.rate,
        "markers": markers is not None,
    }
