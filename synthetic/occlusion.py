"""Which markers the cameras lose, and when.

A ring of cameras faces the capture volume. A marker is reconstructed when at least
``min_cameras`` see it: a camera sees it when the skin under the marker faces the
camera (markers on the far side of the body are lost) and no body segment, modelled as
a capsule, lies on the line of sight (arms across the chest in port de bras, the trunk
folded over the pelvis, the working leg in front of the supporting foot in a turn).
On top of that come short spurious gaps, the loss of brief flickers of visibility, and
optional drop-outs (a marker lost for the rest of the trial).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from synthetic.body import JOINTS, SEGMENT_NAMES, Body
from synthetic.kinematics import PoseSequence


@dataclass(frozen=True)
class CameraRig:
    """Camera centres on an arc around the origin, lab frame, metres."""

    n_cameras: int = 8
    radius: float = 4.5
    # alternate high and low mounts, as studios do to see both heads and feet
    heights: tuple[float, float] = (2.6, 0.9)
    # The studio wall behind the performer carries fewer cameras: the arc spans the
    # front and sides, so the back of a performer facing +x is seen by few of them.
    arc_deg: float = 300.0

    def positions(self) -> np.ndarray:
        """``(n_cameras, 3)`` metres, lab frame."""
        half = np.radians(self.arc_deg) / 2.0
        az = np.linspace(-half, half, self.n_cameras)
        # mirror-image cameras share a mount height, so neither side is favoured
        k = np.minimum(np.arange(self.n_cameras), self.n_cameras - 1 - np.arange(self.n_cameras))
        height = np.where(k % 2 == 0, self.heights[0], self.heights[1])
        return np.stack([self.radius * np.cos(az), self.radius * np.sin(az), height], axis=1)


@dataclass(frozen=True)
class OcclusionOptions:
    min_cameras: int = 2
    # cosine of the widest angle between skin normal and line of sight that still shows
    # the marker (a sphere standing off the skin is seen a little past the tangent)
    facing_cos: float = -0.03
    min_visible_run: int = 3
    spurious_gaps_per_minute: float = 3.0
    spurious_gap_frames: tuple[int, int] = (2, 20)
    dropout_probability: float = 0.005


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", u, v)


def _segment_distance(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Shortest distance between segments p1-q1 and p2-q2 (broadcast ``(..., 3)``)."""
    d1, d2 = q1 - p1, q2 - p2
    r = p1 - p2
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    c = _dot(d1, r)
    b = _dot(d1, d2)
    denom = a * e - b * b
    parallel = denom <= 1e-12 * a * e
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    t = (b * s + f) / e
    s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    gap = r + d1 * s[..., None] - d2 * t[..., None]
    return np.sqrt(_dot(gap, gap))


def _neighbour_mask(marker_segments: np.ndarray) -> np.ndarray:
    """``(n_markers, n_segments)`` True where the segment may hide the marker (not the
    marker's own segment, its parent or its children)."""
    parent_segment = {
        j.segment: (SEGMENT_NAMES[[k.name for k in JOINTS].index(j.parent)] if j.parent else None)
        for j in JOINTS
    }
    mask = np.ones((len(marker_segments), len(SEGMENT_NAMES)), dtype=bool)
    for m, si in enumerate(marker_segments):
        own = SEGMENT_NAMES[si]
        for sj, other in enumerate(SEGMENT_NAMES):
            if other == own or parent_segment[own] == other or parent_segment[other] == own:
                mask[m, sj] = False
    return mask


# Thin or small segments hide little; leaving them out keeps the test affordable.
OCCLUDING_SEGMENTS: tuple[str, ...] = tuple(
    name for name in SEGMENT_NAMES if not name.startswith(("hand_", "foot_", "clavicle_"))
)


def camera_visibility(
    body: Body,
    pose: PoseSequence,
    markers: np.ndarray,
    marker_segments: np.ndarray,
    rig: CameraRig,
    options: OcclusionOptions,
    frame_step: int = 2,
    chunk: int = 64,
) -> np.ndarray:
    """Number of cameras that see each marker, ``(n_frames, n_markers)`` int.

    ``markers`` ``(n_frames, n_markers, 3)`` metres, lab frame; ``marker_segments``
    ``(n_markers,)`` indices into ``SEGMENT_NAMES``. Sight lines are tested every
    ``frame_step`` frames and held in between (body parts move little in 1/60 s).
    """
    cams = rig.positions()
    n_frames = markers.shape[0]
    sampled = np.arange(0, n_frames, frame_step)
    starts = pose.joint_positions[sampled]
    ends = np.empty_like(starts)
    end_offsets = body.segment_end_offsets()
    for i in range(len(SEGMENT_NAMES)):
        rot = Rotation.from_quat(pose.segment_rotations[sampled, i])
        ends[:, i] = starts[:, i] + rot.apply(end_offsets[i])
    occluders = np.array([SEGMENT_NAMES.index(n) for n in OCCLUDING_SEGMENTS])
    radii = body.capsule_radii()[occluders]
    may_hide = _neighbour_mask(marker_segments)[:, occluders]
    m_all = markers[sampled]
    counts = np.zeros((len(sampled), markers.shape[1]), dtype=np.int64)
    for lo in range(0, len(sampled), chunk):
        hi = min(len(sampled), lo + chunk)
        m = m_all[lo:hi]
        a = starts[lo:hi][:, marker_segments]
        b = ends[lo:hi][:, marker_segments]
        axis = b - a
        u = np.clip(np.sum((m - a) * axis, -1) / np.sum(axis * axis, -1), 0.0, 1.0)
        normal = m - (a + axis * u[..., None])
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12
        sight = cams[None, None, :, :] - m[:, :, None, :]
        sight_unit = sight / np.linalg.norm(sight, axis=-1, keepdims=True)
        facing = np.sum(sight_unit * normal[:, :, None, :], -1) > options.facing_cos
        # Only lines of sight that pass the facing test need the obstacle test.
        f_idx, m_idx, c_idx = np.nonzero(facing)
        # Start 1 cm off the skin so the marker's own neighbourhood is no obstacle.
        p1 = m[f_idx, m_idx] + 0.01 * sight_unit[f_idx, m_idx, c_idx]
        q1 = cams[c_idx]
        seg_a = starts[lo:hi][:, occluders]
        seg_b = ends[lo:hi][:, occluders]
        # Cheap first pass: the capsule's bounding sphere against the line of sight.
        centre = 0.5 * (seg_a + seg_b)[f_idx]
        reach = 0.5 * np.linalg.norm(seg_b - seg_a, axis=-1)[f_idx] + radii[None, :]
        ray = (q1 - p1)[:, None, :]
        w = centre - p1[:, None, :]
        along = np.clip(_dot(w, ray) / _dot(ray, ray), 0.0, 1.0)
        off = w - ray * along[..., None]
        near = (_dot(off, off) < reach * reach) & may_hide[m_idx]
        pair, occ = np.nonzero(near)
        dist = _segment_distance(
            p1[pair], q1[pair], seg_a[f_idx[pair], occ], seg_b[f_idx[pair], occ]
        )
        hit = np.zeros(len(f_idx), dtype=bool)
        np.logical_or.at(hit, pair[dist < radii[occ]], True)
        blocked = hit
        seen = np.zeros(facing.shape, dtype=bool)
        seen[f_idx, m_idx, c_idx] = ~blocked
        counts[lo:hi] = seen.sum(axis=-1)
    return np.repeat(counts, frame_step, axis=0)[:n_frames]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a 1-D boolean array."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def occlusion_mask(
    rng: np.random.Generator, camera_counts: np.ndarray, rate: float, options: OcclusionOptions
) -> np.ndarray:
    """``(n_frames, n_markers)`` True where the marker is missing."""
    n_frames, n_markers = camera_counts.shape
    missing = camera_counts < options.min_cameras
    for k in range(n_markers):
        col = missing[:, k]
        # Brief reappearances between gaps are not labelled by a tracker.
        for start, stop in _runs(~col):
            if stop - start < options.min_visible_run and start > 0 and stop < n_frames:
                col[start:stop] = True
        expected = options.spurious_gaps_per_minute * n_frames / rate / 60.0
        for _ in range(int(rng.poisson(expected))):
            length = int(rng.integers(options.spurious_gap_frames[0], options.spurious_gap_frames[1] + 1))
            start = int(rng.integers(0, max(1, n_frames - length)))
            col[start : start + length] = True
        if rng.random() < options.dropout_probability:
            col[int(rng.integers(n_frames // 2, n_frames)) :] = True
        missing[:, k] = col
    return missing


def gap_lengths(missing: np.ndarray) -> np.ndarray:
    """Lengths (frames) of every run of missing samples, all markers together."""
    out = [stop - start for k in range(missing.shape[1]) for start, stop in _runs(missing[:, k])]
    return np.asarray(out, dtype=np.int64)
