"""Nominal offsets of the marker sets' in-frame joint centres, from the body model.

Joints inside the body (hips, spine, and in sparse sets knees, ankles, elbows, wrists,
shoulders) are written in the marker-set files as points fixed in a segment frame. Their
offsets are the ones that put each joint on the body model's joint centre with the
reference performer at rest; this module computes them, so the shipped files can be
checked against the model (``python -m synthetic.markerset_offsets``).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from schemas.markerset import (
    MarkerSet,
    available_markersets,
    evaluate_expression,
    evaluate_markerset,
    load_markerset,
)
from synthetic.body import JOINT_NAMES, LANDMARKS, REFERENCE_HEIGHT, Body, landmark_for_label


def _rest_points(ms: MarkerSet) -> dict[str, np.ndarray]:
    """Each marker at rest, ``(1, 3)`` metres, reference height."""
    return {
        label: np.asarray(LANDMARKS[landmark_for_label(label, ms.name)][1], dtype=np.float64)[None, :]
        for label in ms.labels
    }


def calibrated_offsets(ms: MarkerSet, iterations: int = 16) -> dict[str, np.ndarray]:
    """Joint name -> offset ``(3,)`` (metres, or a ratio when the expression has
    ``scale``) of every top-level in-frame joint centre of ``ms``, such that the formula
    reproduces the body model's rest joint centre. Offsets depend on other joints
    through the frames, so they are refined until they stop changing."""
    rest = dict(zip(JOINT_NAMES, Body(REFERENCE_HEIGHT).joint_rest_positions(), strict=True))
    points = _rest_points(ms)
    doc: dict[str, Any] = ms.model_dump(by_alias=True)
    targets = [j for j in doc["joints"] if isinstance(j["centre"], dict) and "in_frame" in j["centre"]]
    for _ in range(iterations):
        current = MarkerSet.model_validate(doc)
        _, frames = evaluate_markerset(current, points)
        change = 0.0
        for joint in targets:
            expr = current.joint(joint["name"]).centre
            origin, rotation = frames[expr.in_frame]
            base = origin[0] if expr.at is None else evaluate_expression(current, points, expr.at)[0]
            scale = 1.0
            if expr.scale is not None:
                a, b = (evaluate_expression(current, points, e)[0] for e in expr.scale)
                scale = float(np.linalg.norm(a - b))
            offset = rotation[0].T @ (rest[joint["name"]] - base) / scale
            change = max(change, float(np.abs(offset - np.asarray(joint["centre"]["offset"])).max()))
            joint["centre"]["offset"] = [float(v) for v in offset]
        if change < 1e-12:
            break
    return {j["name"]: np.asarray(j["centre"]["offset"]) for j in targets}


def offset_drift(name: str) -> dict[str, float]:
    """Joint name -> largest difference between the shipped and the calibrated offset."""
    ms = load_markerset(name)
    return {
        joint: float(np.abs(np.asarray(ms.joint(joint).centre.offset) - offset).max())
        for joint, offset in calibrated_offsets(ms).items()
    }


def main() -> int:
    worst = 0.0
    for name in available_markersets():
        ms = load_markerset(name)
        for joint, offset in calibrated_offsets(ms).items():
            shipped = np.asarray(ms.joint(joint).centre.offset)
            drift = float(np.abs(shipped - offset).max())
            worst = max(worst, drift)
            flag = "  <- differs" if drift > 1e-4 else ""
            print(f"{name:22s} {joint:20s} {np.round(offset, 5).tolist()}{flag}")
    return 1 if worst > 1e-4 else 0


if __name__ == "__main__":
    sys.exit(main())
