"""Write a trial as a real C3D file with ezc3d."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np

from synthetic import GENERATOR_NAME, GENERATOR_VERSION


def write_c3d(
    path: Path,
    positions: np.ndarray,
    missing: np.ndarray,
    labels: list[str],
    descriptions: list[str],
    rate: float,
    subject: str,
    markerset: str,
    is_static: bool,
) -> None:
    """Write ``positions`` ``(n_frames, n_markers, 3)`` metres (lab frame) as a float C3D
    in millimetres. Samples where ``missing`` ``(n_frames, n_markers)`` is True are
    written as NaN, which ezc3d stores with residual -1 (the C3D "invalid" flag)."""
    mm = positions * 1000.0
    mm[missing] = np.nan
    n_frames, n_markers, _ = mm.shape
    c3d = ezc3d.c3d()
    point = c3d["parameters"]["POINT"]
    point["RATE"]["value"] = np.array([float(rate)])
    point["LABELS"]["value"] = list(labels)
    point["DESCRIPTIONS"]["value"] = list(descriptions)
    point["UNITS"]["value"] = ["mm"]
    data = np.ones((4, n_markers, n_frames))
    data[:3] = mm.transpose(2, 1, 0)
    c3d["data"]["points"] = data
    # Residual 0 (valid, no residual computed) or -1 (invalid); ezc3d does not derive
    # the flag from NaN by itself, and positive residuals do not survive its encoding.
    residuals = np.where(missing.T, -1.0, 0.0)[None, :, :]
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d.add_parameter("SUBJECTS", "USED", [1])
    c3d.add_parameter("SUBJECTS", "NAMES", [subject])
    c3d.add_parameter("SUBJECTS", "MARKER_SETS", [markerset])
    c3d.add_parameter("SUBJECTS", "LABEL_PREFIXES", [""])
    c3d.add_parameter("SUBJECTS", "IS_STATIC", [1 if is_static else 0])
    c3d.add_parameter("MANUFACTURER", "COMPANY", ["mocap-archive"])
    c3d.add_parameter("MANUFACTURER", "SOFTWARE", [GENERATOR_NAME])
    c3d.add_parameter("MANUFACTURER", "VERSION_LABEL", [GENERATOR_VERSION])
    c3d.write(str(path))
