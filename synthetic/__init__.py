"""Synthetic ballet sessions with exact ground truth.

A body model (segment tree scaled from height, markers at fixed offsets), parameterised
ballet steps, a camera-based occlusion model and a writer that produces a session folder
of real C3D files plus a ground-truth Parquet file per trial. Depends on ``schemas`` only.
"""

from __future__ import annotations

GENERATOR_NAME = "mocap-archive-synthetic"
GENERATOR_VERSION = "1.0.0"
