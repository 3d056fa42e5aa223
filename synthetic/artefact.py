"""Marker paths: landmarks on segments, a smooth skin-motion artefact, and noise."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from synthetic.body import Body
from synthetic.kinematics import PoseSequence

# Frequencies (Hz) of the sinusoids that make up the artefact: slower than the motion
# itself, as soft tissue follows muscle activity and joint angle.
_ARTEFACT_FREQUENCIES = (0.15, 0.6)
_ARTEFACT_TERMS = 3


def skin_artefact(
    rng: np.random.Generator, n_frames: int, n_markers: int, rate: float, amplitude: float
) -> np.ndarray:
    """Smooth displacement of each marker in its segment's frame, ``(n_frames,
    n_markers, 3)`` metres, with Euclidean norm at most ``amplitude`` at every frame
    (each axis is a weighted sum of sinusoids whose weights sum to 1/sqrt(3))."""
    times = np.arange(n_frames) / rate
    freq = rng.uniform(*_ARTEFACT_FREQUENCIES, size=(_ARTEFACT_TERMS, n_markers, 3))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(_ARTEFACT_TERMS, n_markers, 3))
    weight = rng.dirichlet(np.ones(_ARTEFACT_TERMS), size=(n_markers, 3)).transpose(2, 0, 1)
    out = np.zeros((n_frames, n_markers, 3))
    for k in range(_ARTEFACT_TERMS):
        out += weight[k] * np.sin(2.0 * np.pi * freq[k] * times[:, None, None] + phase[k])
    return out * (amplitude / np.sqrt(3.0))


def marker_paths(
    body: Body, pose: PoseSequence, landmarks: list[str], artefact: np.ndarray
) -> np.ndarray:
    """True marker positions ``(n_frames, n_markers, 3)`` metres, lab frame: each
    landmark's fixed offset plus ``artefact`` (segment frame), carried by its segment."""
    seg_index, offsets = body.marker_offsets(landmarks)
    out = np.empty(artefact.shape)
    for k in range(len(landmarks)):
        i = seg_index[k]
        rot = Rotation.from_quat(pose.segment_rotations[:, i])
        out[:, k] = pose.joint_positions[:, i] + rot.apply(offsets[k] + artefact[:, k])
    return out


def measurement_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    """Reconstruction noise, metres: Gaussian with ``sigma``, clipped at 3 sigma."""
    return np.clip(rng.normal(0.0, sigma, size=shape), -3.0 * sigma, 3.0 * sigma)
