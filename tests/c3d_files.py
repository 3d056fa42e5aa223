"""Small C3D files written with ezc3d for tests: known content, any unit."""

from __future__ import annotations

import struct
from pathlib import Path

import ezc3d
import numpy as np

from tasks.c3d_header import read_layout


def write_c3d(
    path: Path,
    positions: np.ndarray,
    labels: list[str],
    *,
    rate: float = 100.0,
    units: str | None = "mm",
    residuals: np.ndarray | None = None,
) -> Path:
    """Write ``positions`` ``(n_frames, n_points, 3)`` in ``units`` (NaN = missing)."""
    n_frames, n_points, _ = positions.shape
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [""] * n_points
    if units is not None:
        c.add_parameter("POINT", "UNITS", [units])
    points = np.ones((4, n_points, n_frames))
    points[:3] = positions.transpose(2, 1, 0)
    c["data"]["points"] = points
    if residuals is None:
        residuals = np.where(np.isnan(positions).any(axis=2), -1.0, 0.5)
    c["data"]["meta_points"]["residuals"] = residuals.T[None, :, :].astype(float)
    c["data"]["meta_points"]["camera_masks"] = np.zeros((7, n_points, n_frames), dtype=bool)
    c.write(str(path))
    return path


def body_like(n_frames: int = 50, n_points: int = 6, seed: int = 0, scale: float = 1000.0) -> np.ndarray:
    """Points spread like a standing person (about 1.7 m tall), moving smoothly.

    Returns ``(n_frames, n_points, 3)`` in units of ``1 / scale`` metres (1000: mm).
    """
    rng = np.random.default_rng(seed)
    base = rng.uniform([-0.25, -0.15, 0.0], [0.25, 0.15, 1.7], size=(n_points, 3))
    t = np.arange(n_frames)[:, None, None] / 100.0
    sway = 0.05 * np.sin(2 * np.pi * 0.5 * t + rng.uniform(0, 2 * np.pi, size=(1, n_points, 3)))
    return (base[None] + sway + [1.0, 2.0, 0.0]) * scale


def flag_invalid(path: Path, flagged: np.ndarray) -> Path:
    """Mark samples invalid (residual < 0) in place, keeping their stored coordinates, as
    some systems (SIMI) write them; ``path`` a float, Intel C3D as :func:`write_c3d`
    writes it, ``flagged`` bool ``(n_frames, n_points)``."""
    layout = read_layout(path)
    assert layout is not None and layout.scale < 0 and layout.processor == "Intel"
    data = bytearray(path.read_bytes())
    frame_bytes = layout.frame_bytes()
    for frame, point in zip(*np.nonzero(flagged), strict=True):
        # The fourth word of a float point: camera mask and residual, -1.0 marks invalid.
        at = layout.data_offset + int(frame) * frame_bytes + (int(point) * 4 + 3) * 4
        data[at:at + 4] = struct.pack("<f", -1.0)
    path.write_bytes(bytes(data))
    return path
