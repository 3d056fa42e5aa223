"""C2-continuous interpolation between key states."""

from __future__ import annotations

import numpy as np


def smoothstep5(u: np.ndarray) -> np.ndarray:
    """Quintic smoothstep on [0, 1]: value, slope and curvature are 0 and 1 at the ends
    with zero first and second derivatives there, so chained pieces are C2."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def bump3(u: np.ndarray) -> np.ndarray:
    """C2 bump on [0, 1]: ``64 u^3 (1 - u)^3``, 0 at both ends, 1 at ``u = 0.5``."""
    u = np.clip(u, 0.0, 1.0)
    return 64.0 * u**3 * (1.0 - u) ** 3


def interpolate_keys(times: np.ndarray, key_times: np.ndarray, key_values: np.ndarray) -> np.ndarray:
    """Blend ``key_values`` ``(n_keys, ...)`` at ``key_times`` (s, non-decreasing) with a
    quintic smoothstep between neighbours; constant before the first and after the last
    key. Returns ``(len(times), ...)``. Every key is reached with zero velocity and
    acceleration, which makes the whole path C2."""
    key_times = np.asarray(key_times, dtype=np.float64)
    key_values = np.asarray(key_values, dtype=np.float64)
    idx = np.clip(np.searchsorted(key_times, times, side="right") - 1, 0, len(key_times) - 1)
    nxt = np.minimum(idx + 1, len(key_times) - 1)
    span = key_times[nxt] - key_times[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(span > 0, (times - key_times[idx]) / np.where(span > 0, span, 1.0), 0.0)
    w = smoothstep5(u).reshape((-1,) + (1,) * (key_values.ndim - 1))
    return key_values[idx] * (1.0 - w) + key_values[nxt] * w
