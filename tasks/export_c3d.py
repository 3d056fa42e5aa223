"""Gap-filled C3D export: the archived markers as a C3D that biomechanics tools open.

What the file holds
    * ``POINT``: the archive's markers (gap-filled, lab frame as recorded), in the
      original's unit (``POINT:UNITS`` as the original declared it, or the unit ingest
      inferred), float format (``POINT:SCALE`` -1), at the original's rate, with the
      original's first frame in the header. Model outputs of the original (angles,
      forces, ...) are not markers and are not written.
    * Residuals follow Vicon's convention: a filled sample has residual 0, a measured
      one keeps the residual the original stored (ezc3d writes it in whole units of
      ``POINT:UNITS``: a residual below half a unit is written 0), a missing sample is
      invalid (residual -1, coordinates 0, which ezc3d reads back as NaN). A sample the
      recorder flagged invalid (origin code 254) stays invalid here too. Residual 0
      alone does not tell a fill from a measurement: the ``ORIGIN`` group does.
    * ``ORIGIN``: the per-sample origin codes of ``schemas.conventions``.
      ``CODES`` and ``NAMES`` (CHAR) are the code table; every sample not in a run is
      ``DEFAULT`` (0, measured). ``RUNS``, ``RUNS2``, ``RUNS3`` ... (``(4, n)`` with
      n <= 255, the ``LABELS2`` way of passing C3D's 255-per-dimension limit) list the
      runs of samples that are not measured, one column each: point (1-based index
      into ``POINT:LABELS``), first frame (the C3D frame number, as the header counts),
      number of frames, origin code; ``RUN_ROWS`` names those rows. ``RUN_COUNT`` says
      how many columns there are in all. Numbers are REAL (ezc3d's type for numbers
      from Python; exact for integers up to 2**24, so for any frame number), and each
      parameter's description says what it holds.

Readers
    ezc3d and py-c3d agree on the coordinates, on residual 0 and on invalid samples.
    They read the fourth word of a float-format point differently: ezc3d writes the
    residual as a 16-bit integer in its upper half and reads it back so; py-c3d
    decodes the word as the float of an integer and reads every valid residual ezc3d
    wrote as 0. The ``ORIGIN`` group is the record of which sample is which.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import ezc3d
import numpy as np

from schemas.conventions import (
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    UNIT_TO_METRES,
    documented_origin_names,
)
from schemas.tables import MarkerSamples

ALGORITHM_VERSION: Final = "1.0.0"
ORIGIN_GROUP: Final = "ORIGIN"
# C3D stores each parameter dimension in one byte.
MAX_DIMENSION: Final = 255
# The parameter section's length is one byte of 512-byte blocks in its own header;
# py-c3d stops reading past it. The ORIGIN runs get what is left after a reserve for
# everything else (POINT with 255 labels of 20 characters, the code table, ezc3d's
# defaults take under 8 kB; 16 blocks leave room for longer labels).
PARAMETER_SECTION_BYTES: Final = 255 * 512
OTHER_PARAMETERS_RESERVE_BYTES: Final = 16 * 512
RUN_BYTES: Final = 4 * 4  # one column of four REALs
# A parameter's own record: name, offsets, type, dimensions and description.
PARAMETER_RECORD_BYTES: Final = 80
CANONICAL_UNITS: Final[dict[float, str]] = {1e-3: "mm", 1e-2: "cm", 1.0: "m"}


class C3dExportError(ValueError):
    """The archive's markers cannot be written as a C3D (the message says why)."""


@dataclass(frozen=True)
class C3dUnit:
    """The length unit of the exported points: its ``POINT:UNITS`` spelling and its
    size in metres."""

    name: str
    metres: float


def original_unit(units_declared: str | None, unit_scale: float) -> C3dUnit:
    """The original's unit: the declared spelling when ingest knew it, else the name of
    the unit ingest inferred (``unit_scale``: metres per original unit)."""
    if units_declared and UNIT_TO_METRES.get(units_declared.strip().lower()) == unit_scale:
        return C3dUnit(units_declared.strip(), float(unit_scale))
    for metres, name in CANONICAL_UNITS.items():
        if np.isclose(unit_scale, metres, rtol=1e-9, atol=0.0):
            return C3dUnit(name, metres)
    raise C3dExportError(f"no C3D unit is {unit_scale} m")


def origin_runs(origin: np.ndarray, first_frame: int) -> np.ndarray:
    """The runs of samples that are not measured, float64 ``(4, n_runs)``: point
    (1-based), first frame (C3D numbering, ``first_frame`` for row 0), frames, code.

    origin ``(n_frames, n_points)`` uint8 codes. Points in order, runs in time.
    """
    columns: list[tuple[int, int, int, int]] = []
    for p in range(origin.shape[1]):
        codes = origin[:, p].astype(np.int16)
        change = np.flatnonzero(np.diff(codes, prepend=-1, append=-1))
        for start, stop in itertools.pairwise(change):
            code = int(codes[start])
            if code != ORIGIN_MEASURED:
                columns.append((p + 1, first_frame + int(start), int(stop - start), code))
    return np.array(columns, dtype=np.float64).reshape(-1, 4).T


def run_parameter_names(n_runs: int) -> list[str]:
    """``RUNS``, ``RUNS2``, ... enough for ``n_runs`` columns of 255."""
    n = max(1, -(-n_runs // MAX_DIMENSION))
    return ["RUNS"] + [f"RUNS{k}" for k in range(2, n + 1)]


def written_residuals(markers: MarkerSamples) -> np.ndarray:
    """Residual per sample ``(n_frames, n_points)`` float64, in the original's unit:
    the stored one for a measured sample (0 when the original had none), 0 for a
    filled one, -1 for a missing or flagged one."""
    stored = np.nan_to_num(np.asarray(markers.residuals, dtype=np.float64), nan=0.0)
    measured = markers.origin == ORIGIN_MEASURED
    invalid = np.isin(markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    # ezc3d truncates residual / |scale| to an integer; rounding first keeps the nearest unit.
    kept = np.round(np.maximum(stored, 0.0))
    return np.where(invalid, -1.0, np.where(measured, kept, 0.0))


def c3d_document(
    markers: MarkerSamples,
    unit: C3dUnit,
    *,
    path_for_errors: str = "the C3D export",
) -> ezc3d.c3d:
    """The ezc3d object of ``markers`` (module docstring: what it holds).

    markers: positions ``(F, P, 3)`` metres, lab frame; written in ``unit``.
    """
    if not markers.rate > 0:
        raise C3dExportError(f"{path_for_errors}: a C3D needs a positive frame rate, got {markers.rate}")
    if markers.first_frame < 1:
        raise C3dExportError(f"{path_for_errors}: C3D frames count from 1, got first frame {markers.first_frame}")
    runs = origin_runs(markers.origin, markers.first_frame)
    names = run_parameter_names(runs.shape[1])
    room = PARAMETER_SECTION_BYTES - OTHER_PARAMETERS_RESERVE_BYTES
    needed = runs.shape[1] * RUN_BYTES + len(names) * PARAMETER_RECORD_BYTES
    if needed > room:
        raise C3dExportError(
            f"{path_for_errors}: {runs.shape[1]} runs of filled or missing samples need {needed} bytes of "
            f"C3D parameters, more than the {room} a parameter section holds")
    invalid = np.isin(markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    xyz = np.where(invalid[..., None], np.nan, markers.positions) / unit.metres
    points = np.ones((4, markers.n_points, markers.n_frames))
    points[:3] = np.transpose(xyz, (2, 1, 0))

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = np.array([markers.rate])
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(markers.labels)
    c3d["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [""] * markers.n_points
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [unit.name]
    c3d["parameters"]["POINT"]["SCALE"]["value"] = np.array([-1.0])
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"] = {
        "residuals": written_residuals(markers).T[None],
        "camera_masks": np.zeros((7, markers.n_points, markers.n_frames), dtype=bool),
    }
    # ezc3d counts header frames from 0; the C3D stores them from 1.
    c3d["header"]["points"]["first_frame"] = markers.first_frame - 1

    table = documented_origin_names(bool((markers.origin == ORIGIN_FLAGGED).any()))
    add = c3d.add_parameter
    add(ORIGIN_GROUP, "CODES", np.array([float(k) for k in table]), "origin codes, named in NAMES")
    add(ORIGIN_GROUP, "NAMES", list(table.values()), "meaning of each code in CODES")
    add(ORIGIN_GROUP, "DEFAULT", np.array([float(ORIGIN_MEASURED)]), "code of every sample in no run")
    add(ORIGIN_GROUP, "RUN_COUNT", np.array([float(runs.shape[1])]), "columns of RUNS, RUNS2, ... in all")
    for k, name in enumerate(names):
        block = runs[:, k * MAX_DIMENSION : (k + 1) * MAX_DIMENSION]
        # A parameter needs one element at least: no runs is one zero column (RUN_COUNT 0).
        add(ORIGIN_GROUP, name, block if block.shape[1] else np.zeros((4, 1)),
            "runs of samples not measured: point, first frame, frames, code")
    add(ORIGIN_GROUP, "RUN_ROWS", ["point", "first_frame", "frames", "code"], "rows of RUNS")
    return c3d


def write_c3d(
    markers: MarkerSamples,
    path: Path,
    *,
    units_declared: str | None,
    unit_scale: float,
) -> dict[str, Any]:
    """Write the gap-filled C3D of ``markers`` to ``path`` in the original's unit
    (``units_declared`` and ``unit_scale`` as ingest recorded them); returns what the
    archive records of it."""
    unit = original_unit(units_declared, unit_scale)
    document = c3d_document(markers, unit, path_for_errors=str(path))
    document.write(str(path))
    runs = origin_runs(markers.origin, markers.first_frame)
    return {
        "format": "c3d",
        "algorithm_version": ALGORITHM_VERSION,
        "writer": f"ezc3d {ezc3d.__version__}",
        "unit": unit.name,
        "frame": "lab frame as recorded",
        "rate": float(markers.rate),
        "first_frame": int(markers.first_frame),
        "frames": markers.n_frames,
        "points": list(markers.labels),
        "residuals": "0 filled; measured as stored (whole units); -1 missing or flagged invalid",
        "origin_group": {
            "group": ORIGIN_GROUP,
            "runs": int(runs.shape[1]),
            "run_rows": ["point (1-based)", "first_frame (C3D number)", "frames", "code"],
            "default": ORIGIN_MEASURED,
        },
        "origin_codes": {str(k): v for k, v in documented_origin_names(
            bool((markers.origin == ORIGIN_FLAGGED).any())).items()},
    }
