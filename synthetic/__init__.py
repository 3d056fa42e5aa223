"""Synthetic ballet sessions with exact ground truth.

A body model (``body``: pelvis root, a four-segment spine, neck, head, clavicles, arms,
legs, scaled from height, markers at fixed offsets on segments), parameterised ballet
steps (``motion``: plie, tendu, developpe, arabesque, port de bras, releve, pirouette,
saute, linked into enchainements and blended C2-smoothly), the hip's translation in
its capsule (``hip``), a smooth skin artefact and measurement noise (``artefact``), a
camera model of occlusion (``occlusion``), and writers for C3D (``c3dfile``) and the
ground-truth Parquet table (``truth``, which documents its columns and kinds).

``session.write_session(out_dir, seed=..., n_trials=...)`` writes a whole session
folder; ``session.generate_trial`` gives one trial in memory for tests. The package
depends on ``schemas`` only; the pipeline never imports it.
"""

from __future__ import annotations

GENERATOR_NAME = "mocap-archive-synthetic"
GENERATOR_VERSION = "1.0.0"
