"""BVH export: the solved skeleton and its motion as a Biovision hierarchy.

What the file holds
    * ``HIERARCHY``: one ``JOINT`` per skeleton joint, children in index order, with
      ``OFFSET`` = the rest offset calibrated on the static trial, in the export unit
      and axes; leaves end in an ``End Site`` a quarter of their own offset further on
      (a nominal length so viewers draw the last bone).
    * The root has ``OFFSET 0 0 0`` and ``Xposition Yposition Zposition`` channels
      holding ``root_translation``: every common reader (Blender, bvhio, pybvh) takes
      root position channels as absolute.
    * Joints whose local translation varies over the trial (the hips in their capsule,
      the shoulders) get position channels too. Their values are the full translation
      in the parent's frame, i.e. they *replace* ``OFFSET`` (which still shows the rest
      offset), as bvhio reads them (the tests check it). This is exact; a reader that
      instead adds the channels to ``OFFSET`` misplaces those joints by their rest
      offset (readers differ here; only the root's position channels are read the same
      way everywhere). Some readers (pybvh) refuse position channels below the root:
      for them, ``socket_translation="rest"`` holds those joints at their rest offset,
      an approximation whose largest error the metadata states.
    * Rotation channels in each joint's declared order, mapped onto the export axes (a
      rotation about lab ``z`` is a rotation about BVH ``Y``), in degrees, intrinsic
      (the rotation is the product of the channels in the order listed). Angles are
      made continuous: of the two Euler solutions of each rotation the one nearer the
      previous frame is kept, then whole turns are unwrapped.
    * ``Frame Time`` = 1 / rate; values ``%.6f``; ``\\n`` line endings.

Axes and unit
    The lab frame (Z up) is turned into BVH's Y up by :data:`LAB_TO_Y_UP`
    (``X = x, Y = z, Z = -y``), a proper rotation. Lengths are centimetres by default
    (``unit="m"`` or ``"mm"`` on request). Both are returned in :class:`BvhExport`
    metadata for the archive.

Samples BVH cannot carry
    BVH has no per-sample flags. Unsolved joint samples (non-finite rotation or
    translation) hold the last solved value (identity / rest offset before the first);
    the metadata lists, per joint, the frame runs that were held or filled, with their
    origin codes, so the archive says which BVH samples are not measurements.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.conventions import ORIGIN_FLAGGED, documented_origin_names
from schemas.motion import MotionResult, forward_kinematics
from tasks.decimal_text import FixedPointText
from tasks.unmeasured_samples import OriginRuns, hold_unsolved

ALGORITHM_VERSION: Final = "1.0.0"

UNIT_SCALE: Final[dict[str, float]] = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
DEFAULT_UNIT: Final = "cm"
# Lab (x forward, y left, z up) to Y up: X = x, Y = z, Z = -y. Rows are export axes.
LAB_TO_Y_UP: Final = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# A joint whose local translation leaves its rest offset by more than this (metres)
# in any frame is given position channels.
MOVING_JOINT_TOLERANCE: Final = 1e-9
SOCKET_CHANNELS: Final = "channels"
SOCKET_REST: Final = "rest"
_AXES = "XYZ"


@dataclass(frozen=True)
class BvhExport:
    """A BVH document and what the archive records about it.

    text: the whole file (``\\n`` endings); metadata: unit, axes, frame time, channels
    per joint, and the runs of samples that are not measurements.
    """

    text: str
    metadata: dict[str, Any]

    def encode(self) -> bytes:
        return self.text.encode("ascii")


def axis_mapping(lab_to_export: np.ndarray) -> tuple[list[int], np.ndarray]:
    """For a signed permutation matrix: export axis index and sign of each lab axis."""
    m = np.asarray(lab_to_export, dtype=np.float64)
    if m.shape != (3, 3) or not np.allclose(np.abs(m).sum(axis=0), 1) or not np.isclose(np.linalg.det(m), 1):
        raise ValueError("lab_to_export must be a rotation that maps each lab axis onto an export axis")
    target = [int(np.argmax(np.abs(m[:, a]))) for a in range(3)]
    sign = np.array([m[target[a], a] for a in range(3)])
    return target, sign


def export_rotation_order(order: str, lab_to_export: np.ndarray = LAB_TO_Y_UP) -> str:
    """The declared lab-axis order (e.g. ``"ZXY"``) spelt with the export axes."""
    target, _ = axis_mapping(lab_to_export)
    return "".join(_AXES[target[_AXES.index(c)]] for c in order)


def continuous_euler(rotations: Rotation, order: str, n_frames: int) -> np.ndarray:
    """Intrinsic Tait-Bryan angles ``(n_frames, n, 3)`` degrees, continuous over frames.

    ``rotations`` holds ``n_frames * n`` rotations, frame-major, all decomposed in
    ``order``. Each rotation has two solutions, ``(a, b, c)`` and
    ``(a + 180, 180 - b, c + 180)``; the branch nearer the previous frame is taken
    (the choice does not depend on the previous branch, so it is a running parity),
    then whole turns are unwrapped.
    """
    with warnings.catch_warnings():
        # At gimbal lock scipy sets the third angle to zero: still an exact decomposition.
        warnings.filterwarnings("ignore", "Gimbal lock detected", UserWarning)
        first = rotations.as_euler(order, degrees=True).reshape(n_frames, -1, 3)
    second = first * [1.0, -1.0, 1.0] + [180.0, 180.0, 180.0]
    if n_frames < 2:
        return first

    def wrapped_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.abs((a - b + 180.0) % 360.0 - 180.0).sum(axis=-1)

    same = wrapped_distance(first[1:], first[:-1])
    cross = wrapped_distance(first[1:], second[:-1])
    flip = np.concatenate([np.zeros((1, first.shape[1]), dtype=bool), cross < same])
    use_second = (np.cumsum(flip, axis=0) % 2).astype(bool)
    chosen = np.where(use_second[..., None], second, first)
    return unwrap_turns(chosen)


def unwrap_turns(angles: np.ndarray) -> np.ndarray:
    """``np.unwrap(angles, period=360.0, axis=0)`` (degrees), the same values, with the
    correction worked out only at the steps of half a turn or more (the others add 0)."""
    step = np.diff(angles, axis=0)
    large = ~(np.abs(step) < 180.0)
    jump = step[large]
    wrapped = np.mod(jump + 180.0, 360.0) - 180.0
    # A step of exactly half a turn keeps its sign, as numpy's unwrap keeps it.
    wrapped[(wrapped == -180.0) & (jump > 0)] = 180.0
    correction = np.zeros_like(step)
    correction[large] = wrapped - jump
    out = np.array(angles, dtype=np.float64)
    out[1:] = angles[1:] + correction.cumsum(axis=0)
    return out


def socket_joints(motion: MotionResult) -> list[int]:
    """The joints below the root whose local translation leaves their rest offset by
    more than :data:`MOVING_JOINT_TOLERANCE` (metres) in some frame (a NaN sample
    counts as none)."""
    if not motion.n_frames:
        return []
    offset = motion.local_translations - motion.skeleton.offsets
    # The largest |offset| per joint, without an array of absolute values.
    deviation = np.maximum(offset.max(axis=0), -offset.min(axis=0)).max(axis=1)
    return [j for j in range(1, motion.skeleton.n_joints) if deviation[j] > MOVING_JOINT_TOLERANCE]


def export_rotations(motion: MotionResult, lab_to_export: np.ndarray = LAB_TO_Y_UP) -> np.ndarray:
    """Every joint's local rotation in the export axes, ``(F, J, 4)`` float64 unit
    quaternions xyzw, an unsolved sample held at the last solved one (identity before
    the first): what the BVH and the glTF animate."""
    c = np.asarray(lab_to_export, dtype=np.float64)
    turned = np.empty((motion.n_frames, motion.skeleton.n_joints, 4))
    # Every joint's samples held at once: the same values as joint by joint.
    held = hold_unsolved(np.asarray(motion.local_rotations, dtype=np.float64), np.array([0.0, 0.0, 0.0, 1.0]))
    for j in range(motion.skeleton.n_joints):
        quats = np.ascontiguousarray(held[:, j])  # contiguous, as hold_unsolved's copies were
        # C R C^T for a proper rotation C: the same angle about the turned axis, q' = (C v, w).
        turned[:, j] = np.concatenate([quats[:, :3] @ c.T, quats[:, 3:]], axis=1)
    return turned


def _depth_first(parents: np.ndarray) -> list[int]:
    children: dict[int, list[int]] = {}
    for j in range(1, len(parents)):
        children.setdefault(int(parents[j]), []).append(j)
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children.get(j, [])))
    return order


class BvhChannels:
    """What the BVH variants of one motion share, computed once: the rest offsets, the
    joints that move in their socket, each joint's rotation angles and the translations
    of the root and of those joints (``unit``, ``lab_to_export`` axes), and the runs of
    samples that are not measurements. :meth:`document` makes one variant.

    ``rotations`` (``export_rotations(motion, lab_to_export)``) and ``joint_runs``
    (``OriginRuns.of(motion.joint_origin)``), when they are made already for the other
    exports of the motion."""

    def __init__(self, motion: MotionResult, unit: str = DEFAULT_UNIT,
                 lab_to_export: np.ndarray = LAB_TO_Y_UP, *, rotations: np.ndarray | None = None,
                 joint_runs: OriginRuns | None = None) -> None:
        if unit not in UNIT_SCALE:
            raise ValueError(f"unit must be one of {sorted(UNIT_SCALE)}, got {unit!r}")
        if not motion.rate > 0:
            raise ValueError("a BVH needs a positive frame rate")
        self.motion, self.unit = motion, unit
        self.scale = scale = UNIT_SCALE[unit]
        self.c = c = np.asarray(lab_to_export, dtype=np.float64)
        target, _ = axis_mapping(c)
        sk = motion.skeleton
        n_frames, n_joints = motion.n_frames, sk.n_joints
        self.offsets = sk.offsets @ c.T * scale
        local_t = motion.local_translations
        self.sockets = socket_joints(motion)
        self.translations: dict[int, np.ndarray] = {}
        for j in [0, *self.sockets]:
            source = motion.root_translation if j == 0 else local_t[:, j]
            self.translations[j] = hold_unsolved(np.asarray(source, dtype=np.float64), sk.offsets[j]) @ c.T * scale
        self.orders = ["".join(_AXES[target[_AXES.index(a)]] for a in sk.rotation_orders[j]) for j in range(n_joints)]
        turned = export_rotations(motion, c) if rotations is None else rotations
        self.angles = np.zeros((n_frames, n_joints, 3))
        if n_frames:
            # One decomposition for all the joints of one rotation order.
            for order in sorted(set(self.orders)):
                joints = [j for j in range(n_joints) if self.orders[j] == order]
                of_order = Rotation.from_quat(turned[:, joints].reshape(-1, 4))
                self.angles[:, joints] = continuous_euler(of_order, order, n_frames)
        found = OriginRuns.of(motion.joint_origin) if joint_runs is None else joint_runs
        self.not_measured = {
            joint: runs for joint, runs in zip(sk.joint_names, found.by_column, strict=True) if runs
        }
        # The motion section of the variant with every socket's channels; the others
        # are its rows without some columns. Per joint, where its columns start.
        blocks: list[np.ndarray] = []
        self.column_at: dict[tuple[str, int], int] = {}
        for j in _depth_first(sk.parents):
            if j in self.translations:
                self.column_at[("position", j)] = 3 * len(blocks)
                blocks.append(self.translations[j])
            self.column_at[("rotation", j)] = 3 * len(blocks)
            blocks.append(self.angles[:, j])
        self.motion_text = FixedPointText(np.concatenate(blocks, axis=1), 6)

    def document(self, socket_translation: str = SOCKET_CHANNELS) -> BvhExport:
        """The BVH file with ``socket_translation`` (:func:`bvh_document`)."""
        if socket_translation not in (SOCKET_CHANNELS, SOCKET_REST):
            raise ValueError(f"socket_translation must be {SOCKET_CHANNELS!r} or {SOCKET_REST!r}")
        motion, c, scale = self.motion, self.c, self.scale
        sk = motion.skeleton
        n_frames, n_joints = motion.n_frames, sk.n_joints
        offsets = self.offsets
        moving = self.sockets if socket_translation == SOCKET_CHANNELS else []
        columns: list[int] = []
        channels: dict[str, list[str]] = {}
        lines = ["HIERARCHY"]
        order = _depth_first(sk.parents)
        depth = {0: 0}
        children = {j: [k for k in range(n_joints) if sk.parents[k] == j] for j in range(n_joints)}
        for j in order:
            if j:
                depth[j] = depth[int(sk.parents[j])] + 1
            pad = "\t" * depth[j]
            lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {sk.joint_names[j]}")
            lines.append(f"{pad}{{")
            offset = np.zeros(3) if j == 0 else offsets[j]
            lines.append(f"{pad}\tOFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
            names: list[str] = []
            if j == 0 or j in moving:
                columns += range(self.column_at[("position", j)], self.column_at[("position", j)] + 3)
                names += ["Xposition", "Yposition", "Zposition"]
            columns += range(self.column_at[("rotation", j)], self.column_at[("rotation", j)] + 3)
            names += [f"{a}rotation" for a in self.orders[j]]
            channels[sk.joint_names[j]] = names
            lines.append(f"{pad}\tCHANNELS {len(names)} {' '.join(names)}")
            if not children[j]:
                own = offsets[j] if np.linalg.norm(offsets[j]) > 0 else np.array([0.0, 0.05 * scale, 0.0])
                end = 0.25 * own
                lines += [
                    f"{pad}\tEnd Site",
                    f"{pad}\t{{",
                    f"{pad}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}",
                    f"{pad}\t}}",
                ]
                # Close this joint and every ancestor whose last child this branch ends.
                k = j
                while True:
                    lines.append("\t" * depth[k] + "}")
                    parent = int(sk.parents[k])
                    if parent < 0 or children[parent][-1] != k:
                        break
                    k = parent
        lines += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {1.0 / motion.rate:.8f}"]
        rows = self.motion_text.rows(columns, separator=" ")
        text = "\n".join(lines) + "\n" + rows.decode("ascii")
        metadata = {
            "format": "bvh",
            "algorithm_version": ALGORITHM_VERSION,
            "unit": self.unit,
            "unit_per_metre": scale,
            "axes": ("Y up; X = lab x, Y = lab z, Z = -lab y" if np.array_equal(c, LAB_TO_Y_UP)
                     else "lab_to_export applied"),
            "lab_to_export": c.tolist(),
            "rotation": "intrinsic Euler angles in degrees, the channel order of each joint",
            "frame_time": 1.0 / motion.rate,
            "frames": n_frames,
            "channels": channels,
            "position_channel_joints": [sk.joint_names[j] for j in moving],
            "position_channels_replace_offset": True,
            "socket_translation": socket_translation,
            "socket_joints": [sk.joint_names[j] for j in self.sockets],
            "origin_codes": {str(k): v for k, v in documented_origin_names(
                bool((motion.joint_origin == ORIGIN_FLAGGED).any())).items()},
            "not_measured": self.not_measured,
        }
        if socket_translation == SOCKET_REST:
            metadata["rest_approximation_max_error_m"] = rest_approximation_error(motion)
        return BvhExport(text, metadata)


def bvh_document(
    motion: MotionResult,
    *,
    unit: str = DEFAULT_UNIT,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    socket_translation: str = SOCKET_CHANNELS,
) -> BvhExport:
    """The BVH file of ``motion`` (module docstring: what it holds, axes, unit).

    ``socket_translation``: ``"channels"`` (exact: position channels on joints that
    move in their socket) or ``"rest"`` (those joints held at their rest offset, for
    readers that take position channels on the root only; the metadata then gives the
    largest resulting joint position error, ``rest_approximation_max_error_m``).
    """
    if socket_translation not in (SOCKET_CHANNELS, SOCKET_REST):
        raise ValueError(f"socket_translation must be {SOCKET_CHANNELS!r} or {SOCKET_REST!r}")
    return BvhChannels(motion, unit, lab_to_export).document(socket_translation)


def rest_approximation_error(motion: MotionResult) -> float:
    """Largest joint position error (metres) when every joint keeps its rest offset."""
    if not motion.n_frames:
        return 0.0
    rest = np.broadcast_to(motion.skeleton.offsets, motion.local_translations.shape)
    quats = np.where(np.isfinite(motion.local_rotations), motion.local_rotations, [0.0, 0.0, 0.0, 1.0])
    positions, _ = forward_kinematics(motion.skeleton.parents, motion.root_translation, quats, rest)
    error = np.linalg.norm(positions - motion.world_positions, axis=2)
    return float(np.nanmax(error)) if np.isfinite(error).any() else 0.0


def write_bvh(motion: MotionResult, path: Path, **options: Any) -> dict[str, Any]:
    """Write :func:`bvh_document` to ``path`` (bytes as written, ``\\n`` endings);
    returns its metadata."""
    return write_document(bvh_document(motion, **options), path)


def write_document(document: BvhExport, path: Path) -> dict[str, Any]:
    """Write ``document`` to ``path`` (bytes as written); returns its metadata."""
    Path(path).write_bytes(document.encode())
    return document.metadata
