"""OpenSim exports: markers as a TRC file, joint angles as a MOT file.

TRC (``markers.trc``, OpenSim's marker file, tab separated, ``\\n`` endings)
    Header rows: ``PathFileType 4 (X/Y/Z) <name>``; the keys ``DataRate CameraRate
    NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames`` and
    their values (``Units`` the export unit, millimetres by default;
    ``OrigDataStartFrame`` the C3D number of the first frame); ``Frame# Time`` and the
    marker names, each over its three columns; ``X1 Y1 Z1 X2 ...``; then one row per
    frame: the C3D frame number, the time in seconds from the first frame, and each
    marker's coordinates. Coordinates are in OpenSim's ground frame, Y up
    (:data:`tasks.export_bvh.LAB_TO_Y_UP`: X = lab x, Y = lab z, Z = -lab y). The
    samples are the archive's gap-filled markers; a missing sample (origin 255, or a
    flagged one left unfilled, 254) is ``NaN`` (not an empty field: OpenSim's reader
    drops empty fields at the end of a row and then refuses it). TRC
    has no per-sample flags: which samples are filled is in ``markers.parquet`` and in
    the metadata this module returns (the runs of each marker's non-measured frames).
MOT (``motion.mot``, OpenSim's storage file, tab separated)
    Header ``<name>``, ``version=1``, ``nRows``, ``nColumns``, ``inDegrees=yes``,
    ``endheader``; then the column names and one row per frame. Columns: ``time``
    (seconds from the first frame), the root's translation ``<root>_tx, _ty, _tz``
    (metres, lab frame: OpenSim's convention keeps translations in metres in a file
    in degrees), then for every joint its three Euler angles in degrees, named
    ``<joint>_<axis>`` and listed in the joint's declared rotation order
    (``Skeleton.rotation_orders``, scipy's intrinsic sequences: for ``"ZXY"`` the
    columns are ``_z, _x, _y`` and the joint's rotation relative to its parent is
    ``Rz(z) Rx(x) Ry(y)`` about the axes of the parent segment's frame, as
    ``schemas.motion`` defines them). Angles are ``MotionResult.euler_deg``: continuous
    over frames (not wrapped to +-180). OpenSim's ``Storage`` (the reader of its GUI
    and of most tools) stops reading a row at ``NaN`` and drops the rows after it, so
    an unsolved joint sample (origin 255) holds the joint's last solved value (zero
    angles, and the root at the lab origin, before the first), as in the BVH; the
    metadata lists those runs per joint (``not_measured``), so the archive says which
    MOT values are no solution.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MISSING, documented_origin_names
from schemas.motion import MotionResult
from schemas.tables import MarkerSamples
from tasks.decimal_text import fixed_point_rows
from tasks.export_bvh import LAB_TO_Y_UP
from tasks.unmeasured_samples import OriginRuns, hold_unsolved

ALGORITHM_VERSION: Final = "1.0.0"
UNIT_PER_METRE: Final[dict[str, float]] = {"mm": 1000.0, "cm": 100.0, "m": 1.0}
DEFAULT_TRC_UNIT: Final = "mm"
TRC_KEYS: Final = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                   "OrigDataStartFrame", "OrigNumFrames")
AXES_Y_UP: Final = "Y up; X = lab x, Y = lab z, Z = -lab y"


@dataclass(frozen=True)
class TextExport:
    """A text file and what the archive records about it."""

    text: str
    metadata: dict[str, Any]

    def encode(self) -> bytes:
        return self.text.encode("utf-8")


def _check_names(names: tuple[str, ...] | list[str], what: str) -> None:
    bad = [n for n in names if not n or any(c in n for c in "\t\r\n")]
    if bad:
        raise ValueError(f"{what} names must be non-empty and hold no tab or line break: {bad[:3]}")


# What TRC and MOT write for a value that is not finite (OpenSim reads ``NaN``).
NON_FINITE_TEXT: Final = ("NaN", "NaN", "NaN")


def trc_document(
    markers: MarkerSamples,
    *,
    name: str = "markers.trc",
    unit: str = DEFAULT_TRC_UNIT,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    marker_runs: OriginRuns | None = None,
) -> TextExport:
    """The TRC file of ``markers`` (positions ``(F, P, 3)`` metres, lab frame),
    written in ``unit`` and the ``lab_to_export`` frame (module docstring).
    ``marker_runs``: ``OriginRuns.of(markers.origin)`` when it is made already."""
    header, rows, metadata = trc_parts(markers, name=name, unit=unit, lab_to_export=lab_to_export,
                                       marker_runs=marker_runs)
    return TextExport(header + b"".join(rows).decode("ascii"), metadata)


# Frames formatted at a time when a TRC is written out: its text is never held whole.
TRC_ROWS_PER_CHUNK: Final = 512


def trc_parts(
    markers: MarkerSamples,
    *,
    name: str = "markers.trc",
    unit: str = DEFAULT_TRC_UNIT,
    lab_to_export: np.ndarray = LAB_TO_Y_UP,
    marker_runs: OriginRuns | None = None,
) -> tuple[str, Iterator[bytes], dict[str, Any]]:
    """:func:`trc_document`'s header (its lines up to the data, each ended by ``\\n``),
    its data rows as ASCII chunks of :data:`TRC_ROWS_PER_CHUNK` frames, made as they are
    read, and its metadata."""
    if unit not in UNIT_PER_METRE:
        raise ValueError(f"unit must be one of {sorted(UNIT_PER_METRE)}, got {unit!r}")
    if not markers.rate > 0:
        raise ValueError("a TRC needs a positive frame rate")
    _check_names(markers.labels, "marker")
    c = np.asarray(lab_to_export, dtype=np.float64)
    invalid = np.isin(markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    xyz = np.where(invalid[..., None], np.nan, markers.positions) @ c.T * UNIT_PER_METRE[unit]
    n_frames, n_points = markers.n_frames, markers.n_points
    rate = f"{markers.rate:.6f}"
    values = (rate, rate, str(n_frames), str(n_points), unit, rate, str(markers.first_frame), str(n_frames))
    header = [
        f"PathFileType\t4\t(X/Y/Z)\t{name}",
        "\t".join(TRC_KEYS),
        "\t".join(values),
        "\t".join(["Frame#", "Time"] + [f"{label}\t\t" for label in markers.labels]).rstrip("\t"),
        "\t".join(["", ""] + [f"X{k}\tY{k}\tZ{k}" for k in range(1, n_points + 1)]),
        "",
    ]
    flat = xyz.reshape(n_frames, -1)
    # The frame number (C3D numbering), the time from the first frame, the coordinates.
    decimals = [0, 8] + [6] * flat.shape[1]

    def rows() -> Iterator[bytes]:
        for start in range(0, n_frames, TRC_ROWS_PER_CHUNK):
            chunk = flat[start:start + TRC_ROWS_PER_CHUNK]
            frames = np.arange(start, start + len(chunk), dtype=np.float64)
            table = np.concatenate([(markers.first_frame + frames)[:, None], (frames / markers.rate)[:, None],
                                    chunk], axis=1)
            yield fixed_point_rows(table, decimals, non_finite=NON_FINITE_TEXT)

    found = OriginRuns.of(markers.origin) if marker_runs is None else marker_runs
    metadata = {
        "format": "trc",
        "algorithm_version": ALGORITHM_VERSION,
        "unit": unit,
        "unit_per_metre": UNIT_PER_METRE[unit],
        "axes": AXES_Y_UP if np.array_equal(c, LAB_TO_Y_UP) else "lab_to_export applied",
        "lab_to_export": c.tolist(),
        "rate": float(markers.rate),
        "first_frame": int(markers.first_frame),
        "frames": n_frames,
        "columns": "Frame# (C3D number), Time (s from the first frame), X Y Z per marker",
        "missing": "NaN (origin 255, or 254 left unfilled)",
        "origin_codes": {str(k): v for k, v in
                         documented_origin_names(bool((markers.origin == ORIGIN_FLAGGED).any())).items()},
        "not_measured": {label: runs for label, runs in
                         zip(markers.labels, found.by_column, strict=True) if runs},
    }
    return "\n".join(header) + "\n", rows(), metadata


def mot_columns(motion: MotionResult) -> list[str]:
    """The MOT's column names after ``time``: the root's translation, then each joint's
    angles in its declared order."""
    sk = motion.skeleton
    _check_names(sk.joint_names, "joint")
    root = sk.joint_names[0]
    columns = [f"{root}_tx", f"{root}_ty", f"{root}_tz"]
    for name, order in zip(sk.joint_names, sk.rotation_orders, strict=True):
        columns += [f"{name}_{axis.lower()}" for axis in order]
    return columns


def mot_values(motion: MotionResult) -> np.ndarray:
    """``(F, 3 + 3 J)`` float64: root translation (metres, lab frame), then every
    joint's Euler angles (degrees, declared order); an unsolved sample holds the last
    solved one (zeros before the first)."""
    unsolved = motion.joint_origin == ORIGIN_MISSING
    angles = hold_unsolved(np.where(unsolved[..., None], np.nan, motion.euler_deg), np.zeros(3))
    root = hold_unsolved(np.where(unsolved[:, :1], np.nan, motion.root_translation), np.zeros(3))
    return np.concatenate([root, angles.reshape(motion.n_frames, -1)], axis=1)


def mot_document(motion: MotionResult, *, name: str = "motion.mot", joint_runs: OriginRuns | None = None) -> TextExport:
    """The MOT file of ``motion`` (module docstring: its columns and their meaning).
    ``joint_runs``: ``OriginRuns.of(motion.joint_origin)`` when it is made already."""
    if not motion.rate > 0:
        raise ValueError("a MOT needs a positive frame rate")
    columns = ["time", *mot_columns(motion)]
    data = np.concatenate([motion.times[:, None], mot_values(motion)], axis=1)
    lines = [name, "version=1", f"nRows={motion.n_frames}", f"nColumns={len(columns)}", "inDegrees=yes",
             "endheader", "\t".join(columns)]
    # The times (frame / rate, a positive rate) are finite: NaN text is for the values.
    rows = fixed_point_rows(data, [8] + [6] * (data.shape[1] - 1), non_finite=NON_FINITE_TEXT)
    sk = motion.skeleton
    found = OriginRuns.of(motion.joint_origin) if joint_runs is None else joint_runs
    metadata = {
        "format": "mot",
        "algorithm_version": ALGORITHM_VERSION,
        "columns": columns,
        "time": "seconds from the first frame",
        "first_frame": int(motion.first_frame),
        "translation": f"{sk.joint_names[0]}_tx/_ty/_tz: root translation, metres, lab frame",
        "rotation": ("intrinsic Euler angles in degrees, columns <joint>_<axis> in the joint's declared order; "
                     "the joint's rotation relative to its parent is the product in that order"),
        "rotation_orders": dict(zip(sk.joint_names, sk.rotation_orders, strict=True)),
        "continuous": "angles unwrapped over frames, not wrapped to +-180",
        "unsolved": "holds the joint's last solved value (zeros before the first); runs in not_measured",
        "origin_codes": {str(k): v for k, v in documented_origin_names(
            bool((motion.joint_origin == ORIGIN_FLAGGED).any())).items()},
        "not_measured": {
            joint: runs for joint, runs in zip(sk.joint_names, found.by_column, strict=True) if runs
        },
    }
    return TextExport("\n".join(lines) + "\n" + rows.decode("ascii"), metadata)


def write_trc(markers: MarkerSamples, path: Path, **options: Any) -> dict[str, Any]:
    """Write :func:`trc_document` to ``path``, a chunk of frames at a time; returns its
    metadata."""
    header, rows, metadata = trc_parts(markers, name=Path(path).name, **options)
    with open(path, "wb") as handle:
        handle.write(header.encode("utf-8"))
        for chunk in rows:
            handle.write(chunk)
    return metadata


def write_mot(motion: MotionResult, path: Path, *, joint_runs: OriginRuns | None = None) -> dict[str, Any]:
    """Write :func:`mot_document` to ``path``; returns its metadata."""
    document = mot_document(motion, name=Path(path).name, joint_runs=joint_runs)
    Path(path).write_bytes(document.encode())
    return document.metadata
