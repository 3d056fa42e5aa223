"""A whole synthetic session on disk: ``session.yaml``, C3D trials, truth tables."""

from __future__ import annotations

import datetime as dt
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from schemas.markerset import MarkerSet, load_markerset, markerset_sha256
from synthetic import GENERATOR_NAME, GENERATOR_VERSION
from synthetic.artefact import marker_paths, measurement_noise, skin_artefact
from synthetic.body import JOINT_NAMES, JOINTS, SEGMENT_NAMES, Body, landmark_for_label
from synthetic.c3dfile import write_c3d
from synthetic.kinematics import PoseSequence
from synthetic.motion import enchainement, realise, static_pose
from synthetic.occlusion import CameraRig, OcclusionOptions, camera_visibility, occlusion_mask
from synthetic.truth import _block, truth_table, write_truth

# Random streams per trial, so that changing one part of the model leaves the others'
# draws unchanged.
_STREAM_PERFORMER, _STREAM_MOTION, _STREAM_ARTEFACT, _STREAM_NOISE, _STREAM_OCCLUSION = range(5)


@dataclass(frozen=True)
class SessionOptions:
    """What a session may vary. Lengths in metres, durations in seconds."""

    trial_seconds: float = 12.0
    static_seconds: float = 3.0
    skin_artefact: float = 0.002
    noise_sigma: float = 0.0003
    occlusion: bool = True
    occlude_static: bool = False
    dropout_probability: float = 0.005
    spurious_gaps_per_minute: float = 3.0
    height: float | None = None
    max_hip_displacement: float | None = None
    date: str | None = None
    performer: str | None = None


@dataclass(frozen=True)
class Trial:
    """One generated trial in memory.

    ``markers_true`` ``(n_frames, n_markers, 3)`` metres, lab frame, before occlusion
    and noise; ``markers_measured`` the same plus noise, NaN where ``missing``;
    ``artefact`` the skin-motion displacement in each marker's segment frame;
    ``marker_segments`` indices into ``SEGMENT_NAMES``; ``marker_offsets``
    ``(n_markers, 3)`` metres, nominal, in the segment frame.
    """

    name: str
    is_static: bool
    rate: float
    times: np.ndarray
    labels: tuple[str, ...]
    markers_true: np.ndarray
    markers_measured: np.ndarray
    missing: np.ndarray
    artefact: np.ndarray
    marker_segments: np.ndarray
    marker_offsets: np.ndarray
    pose: PoseSequence
    steps: list[tuple[float, str]]


def _rng(seed: int, trial: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, trial, stream])


def performer_body(seed: int, options: SessionOptions) -> tuple[Body, tuple[float, float]]:
    """The session's performer (height) and maximum hip translations (left, right), m."""
    rng = _rng(seed, 0, _STREAM_PERFORMER)
    height = float(rng.uniform(1.55, 1.78))
    hips = (float(rng.uniform(0.002, 0.006)), float(rng.uniform(0.002, 0.006)))
    if options.height is not None:
        height = options.height
    if options.max_hip_displacement is not None:
        hips = (options.max_hip_displacement, options.max_hip_displacement)
    return Body(height), hips


def generate_trial(
    markerset: MarkerSet,
    *,
    seed: int,
    index: int,
    rate: float = 120.0,
    options: SessionOptions | None = None,
    name: str | None = None,
) -> Trial:
    """Generate trial ``index`` of a session (0 is the static trial)."""
    options = options or SessionOptions()
    body, hips = performer_body(seed, options)
    is_static = index == 0
    if is_static:
        realised = realise(body, static_pose(), rate, options.static_seconds, hips, sway=(0.4, 0.25))
    else:
        timeline = enchainement(_rng(seed, index, _STREAM_MOTION), options.trial_seconds, index - 1)
        realised = realise(body, timeline, rate, None, hips)
    landmarks = [landmark_for_label(label, markerset.name) for label in markerset.labels]
    n_frames, n_markers = len(realised.times), len(landmarks)
    artefact = skin_artefact(_rng(seed, index, _STREAM_ARTEFACT), n_frames, n_markers, rate, options.skin_artefact)
    true = marker_paths(body, realised.pose, landmarks, artefact)
    noisy = true + measurement_noise(_rng(seed, index, _STREAM_NOISE), true.shape, options.noise_sigma)
    seg_index, offsets = body.marker_offsets(landmarks)
    if options.occlusion and (options.occlude_static or not is_static):
        occ = OcclusionOptions(
            dropout_probability=options.dropout_probability,
            spurious_gaps_per_minute=options.spurious_gaps_per_minute,
        )
        counts = camera_visibility(body, realised.pose, true, seg_index, CameraRig(), occ)
        missing = occlusion_mask(_rng(seed, index, _STREAM_OCCLUSION), counts, rate, occ)
    else:
        missing = np.zeros((n_frames, n_markers), dtype=bool)
    measured = noisy.copy()
    measured[missing] = np.nan
    return Trial(
        name=name or ("static" if is_static else f"trial{index:02d}"),
        is_static=is_static,
        rate=rate,
        times=realised.times,
        labels=markerset.labels,
        markers_true=true,
        markers_measured=measured,
        missing=missing,
        artefact=artefact,
        marker_segments=seg_index,
        marker_offsets=offsets,
        pose=realised.pose,
        steps=realised.labels,
    )


def trial_truth_blocks(trial: Trial) -> list[dict[str, np.ndarray]]:
    """Row blocks of the truth table (see ``synthetic.truth``)."""
    pose, t = trial.pose, trial.times
    return [
        _block("marker", list(trial.labels), t, trial.markers_true, visible=~trial.missing),
        _block("joint", list(JOINT_NAMES), t, pose.joint_positions, pose.local_rotations),
        _block("segment_rotation", list(SEGMENT_NAMES), t, pose.joint_positions, pose.segment_rotations),
        _block("hip_capsule", ["left", "right"], t, pose.hip_capsules),
        _block("hip_displacement", ["left", "right"], t, pose.hip_displacements),
    ]


def _session_date(seed: int, options: SessionOptions) -> str:
    if options.date is not None:
        return options.date
    # A fixed date derived from the seed keeps files byte-identical across runs.
    return (dt.date(2003, 3, 1) + dt.timedelta(days=seed % 3650)).isoformat()


def session_folder(out_dir: Path, seed: int) -> Path:
    """Where :func:`write_session` puts the session of ``seed`` under ``out_dir``."""
    return Path(out_dir) / f"synthetic_s{seed}"


def write_session(
    out_dir: Path,
    *,
    seed: int,
    n_trials: int,
    rate: float = 120.0,
    markerset: str = "dense72",
    **options: Any,
) -> Path:
    """Write one session folder ``out_dir/synthetic_s<seed>`` and return its path.

    It holds ``session.yaml``, a static trial and ``n_trials`` dynamic trials as C3D
    (mm, residual -1 where missing), and ``truth/<trial stem>.parquet`` per trial.
    ``options`` are the fields of ``SessionOptions``. The same arguments give
    byte-identical files.
    """
    known = {f.name for f in fields(SessionOptions)}
    unknown = set(options) - known
    if unknown:
        raise TypeError(f"unknown session options: {sorted(unknown)}")
    opts = SessionOptions(**options)
    ms = load_markerset(markerset)
    folder = session_folder(out_dir, seed)
    session_id = folder.name
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    # A rewrite with fewer trials must not leave trials of an earlier run behind.
    for stale in [*folder.glob(f"{session_id}_*.c3d"), *(folder / "truth").glob(f"{session_id}_*.parquet")]:
        stale.unlink()
    body, hips = performer_body(seed, opts)
    performer = opts.performer or f"synthetic-performer-{seed}"
    descriptions = [m.description for m in ms.markers]
    trials_meta = []
    for index in range(n_trials + 1):
        stem = f"{session_id}_{'static' if index == 0 else f'trial{index:02d}'}"
        trial = generate_trial(ms, seed=seed, index=index, rate=rate, options=opts, name=stem)
        write_c3d(
            folder / f"{stem}.c3d", trial.markers_measured, trial.missing, list(ms.labels), descriptions,
            rate, performer, markerset, trial.is_static,
        )
        generator = {
            "name": GENERATOR_NAME,
            "version": GENERATOR_VERSION,
            "seed": seed,
            "session": session_id,
            "trial": stem,
            "trial_index": index,
            "static": trial.is_static,
            "markerset": markerset,
            "markerset_sha256": markerset_sha256(markerset),
            "rate": rate,
            "n_frames": len(trial.times),
            "performer_height_m": body.height,
            "max_hip_displacement_m": {"left": hips[0], "right": hips[1]},
            "options": asdict(opts),
            "marker_segments": {
                label: SEGMENT_NAMES[s] for label, s in zip(ms.labels, trial.marker_segments, strict=True)
            },
            "marker_offsets_m": {
                label: [round(float(v), 9) for v in off]
                for label, off in zip(ms.labels, trial.marker_offsets, strict=True)
            },
            "joints": [
                {"name": j.name, "parent": j.parent, "segment": j.segment, "rotation_order": j.rotation_order}
                for j in JOINTS
            ],
            "steps": [{"start_s": round(t, 6), "step": s} for t, s in trial.steps],
        }
        write_truth(folder / "truth" / f"{stem}.parquet", truth_table(trial_truth_blocks(trial)), seed, generator)
        trials_meta.append(
            {
                "file": f"{stem}.c3d",
                "truth": f"truth/{stem}.parquet",
                "static": trial.is_static,
                "frames": len(trial.times),
                "duration_s": round(len(trial.times) / rate, 6),
                "steps": [s for _, s in trial.steps],
                "missing_fraction": round(float(trial.missing.mean()), 6),
            }
        )
    session = {
        "session_id": session_id,
        "performer": {"id": performer, "height_m": round(body.height, 4), "synthetic": True},
        "piece": "Synthetic enchainements: class steps (plie, tendu, developpe, port de bras, "
        "arabesque, releve, pirouette, saute)",
        "date": _session_date(seed, opts),
        "static_trial": trials_meta[0]["file"],
        "trials": trials_meta,
        "marker_set": markerset,
        "rate_hz": rate,
        "units": {"c3d": "mm", "truth": "m"},
        "lab_frame": "Z up; the performer starts facing +X",
        "consent": "not applicable: the performer is synthetic",
        "licence": "CC0-1.0",
        "generator": {"name": GENERATOR_NAME, "version": GENERATOR_VERSION, "seed": seed},
        "options": asdict(opts),
    }
    (folder / "session.yaml").write_text(yaml.safe_dump(session, sort_keys=False), encoding="utf-8")
    return folder
