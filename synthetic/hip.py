"""The hip inside its capsule: a small translation of the femoral head under extreme
flexion or abduction (measured 0.93 to 6.35 mm in dancers)."""

from __future__ import annotations

import numpy as np

from synthetic.kinematics import euler_rotation
from synthetic.smooth import smoothstep5

# Thigh elevation (degrees from hanging straight down, in the pelvis frame) where the
# head starts to move, and where it reaches the performer's maximum.
ONSET_ELEVATION_DEG = 70.0
FULL_ELEVATION_DEG = 170.0
# Flexion or abduction (degrees) at which that component fully sets the direction.
_WEIGHT_SPAN_DEG = 30.0


def thigh_elevation_deg(hip_angles_deg: np.ndarray, rotation_order: str) -> np.ndarray:
    """``(n_frames,)`` degrees: angle of the thigh's long axis from the pelvis's -z."""
    axis = euler_rotation(rotation_order, hip_angles_deg).apply(np.array([0.0, 0.0, -1.0]))
    return np.degrees(np.arccos(np.clip(-axis[:, 2], -1.0, 1.0)))


def hip_displacement(
    hip_angles_deg: np.ndarray, rotation_order: str, side: int, max_displacement: float
) -> np.ndarray:
    """Femoral head minus capsule point, ``(n_frames, 3)`` metres, pelvis frame.

    ``hip_angles_deg`` ``(n_frames, 3)`` are the hip's angles about the pelvis x, y, z;
    ``side`` is +1 for the left hip and -1 for the right. The magnitude grows smoothly
    (C2) with thigh elevation from ``ONSET_ELEVATION_DEG`` to ``max_displacement`` at
    ``FULL_ELEVATION_DEG``. In flexion the head levers posteriorly and down (anterior
    impingement), in abduction laterally and down (lateral subluxation in the splits).
    """
    elevation = thigh_elevation_deg(hip_angles_deg, rotation_order)
    ramp = smoothstep5((elevation - ONSET_ELEVATION_DEG) / (FULL_ELEVATION_DEG - ONSET_ELEVATION_DEG))
    # Smooth (C2) weights, so the direction never kinks as an angle crosses zero.
    flexion = smoothstep5(-hip_angles_deg[:, 1] / _WEIGHT_SPAN_DEG)
    abduction = smoothstep5(side * hip_angles_deg[:, 0] / _WEIGHT_SPAN_DEG)
    posterior = np.array([-1.0, 0.0, -1.0]) / np.sqrt(2.0)
    lateral = np.array([0.0, side * 1.0, -0.5]) / np.sqrt(1.25)
    direction = (
        flexion[:, None] * posterior[None, :]
        + abduction[:, None] * lateral[None, :]
        + 1e-3 * lateral[None, :]
    )
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * (max_displacement * ramp)[:, None]
