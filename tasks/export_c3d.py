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

Writing
    The bytes are ezc3d's (``c3d_document(...).write``), without the object ezc3d makes
    of every sample before it writes: ezc3d writes a probe file of the same points and
    parameters with three frames, whose header and parameter section are kept with the
    three numbers that count frames set for the trial (header last frame,
    ``POINT:FRAMES``, ``ROTATION:DATA_START``), and the point records are made with numpy
    in ezc3d's layout, checked against the probe's own. A file outside what is checked
    (more than 32767 frames, a last frame past 65535, a sample ezc3d's writing is not
    known for) is written by ezc3d whole.

Readers
    ezc3d and py-c3d agree on the coordinates, on residual 0 and on invalid samples.
    They read the fourth word of a float-format point differently: ezc3d writes the
    residual as a 16-bit integer in its upper half and reads it back so; py-c3d
    decodes the word as the float of an integer and reads every valid residual ezc3d
    wrote as 0. The ``ORIGIN`` group is the record of which sample is which.
"""

from __future__ import annotations

import struct
import tempfile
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
from tasks.c3d_header import parameter_records
from tasks.unmeasured_samples import OriginRuns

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


def origin_runs(origin: np.ndarray, first_frame: int, found: OriginRuns | None = None) -> np.ndarray:
    """The runs of samples that are not measured, float64 ``(4, n_runs)``: point
    (1-based), first frame (C3D numbering, ``first_frame`` for row 0), frames, code.

    origin ``(n_frames, n_points)`` uint8 codes. Points in order, runs in time.
    ``found``: ``OriginRuns.of(origin)`` when it is made already.
    """
    runs = OriginRuns.of(origin) if found is None else found
    return np.stack([runs.column + 1, first_frame + runs.start, runs.length, runs.code]).astype(np.float64)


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


def checked_runs(markers: MarkerSamples, path_for_errors: str = "the C3D export",
                 marker_runs: OriginRuns | None = None) -> np.ndarray:
    """:func:`origin_runs` of ``markers``, after the checks that the C3D can hold them
    (a positive rate, frames from 1, room in the parameter section). ``marker_runs``:
    ``OriginRuns.of(markers.origin)`` when it is made already."""
    if not markers.rate > 0:
        raise C3dExportError(f"{path_for_errors}: a C3D needs a positive frame rate, got {markers.rate}")
    if markers.first_frame < 1:
        raise C3dExportError(f"{path_for_errors}: C3D frames count from 1, got first frame {markers.first_frame}")
    runs = origin_runs(markers.origin, markers.first_frame, marker_runs)
    names = run_parameter_names(runs.shape[1])
    room = PARAMETER_SECTION_BYTES - OTHER_PARAMETERS_RESERVE_BYTES
    needed = runs.shape[1] * RUN_BYTES + len(names) * PARAMETER_RECORD_BYTES
    if needed > room:
        raise C3dExportError(
            f"{path_for_errors}: {runs.shape[1]} runs of filled or missing samples need {needed} bytes of "
            f"C3D parameters, more than the {room} a parameter section holds")
    return runs


def c3d_document(
    markers: MarkerSamples,
    unit: C3dUnit,
    *,
    path_for_errors: str = "the C3D export",
) -> ezc3d.c3d:
    """The ezc3d object of ``markers`` (module docstring: what it holds).

    markers: positions ``(F, P, 3)`` metres, lab frame; written in ``unit``.
    """
    return _document(markers, unit, checked_runs(markers, path_for_errors))


def _document(markers: MarkerSamples, unit: C3dUnit, runs: np.ndarray, frames: np.ndarray | None = None,
              residuals: np.ndarray | None = None) -> ezc3d.c3d:
    """:func:`c3d_document` of every frame, or with ``frames`` ``(K, P)`` (frame index
    per record and point) of K frames made of those samples; the parameters (``runs``,
    the code table) are those of all the frames. ``residuals``: the
    :func:`written_residuals` of ``markers``, when they are known."""
    residuals = written_residuals(markers) if residuals is None else residuals
    positions, origin = markers.positions, markers.origin
    if frames is not None:
        positions = np.take_along_axis(positions, frames[..., None], axis=0)
        origin = np.take_along_axis(origin, frames, axis=0)
        residuals = np.take_along_axis(residuals, frames, axis=0)
    n_frames = len(origin)
    invalid = np.isin(origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    xyz = np.where(invalid[..., None], np.nan, positions) / unit.metres
    points = np.ones((4, markers.n_points, n_frames))
    points[:3] = np.transpose(xyz, (2, 1, 0))

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = np.array([markers.rate])
    c3d["parameters"]["POINT"]["LABELS"]["value"] = list(markers.labels)
    c3d["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [""] * markers.n_points
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [unit.name]
    c3d["parameters"]["POINT"]["SCALE"]["value"] = np.array([-1.0])
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"] = {
        "residuals": residuals.T[None],
        "camera_masks": np.zeros((7, markers.n_points, n_frames), dtype=bool),
    }
    # ezc3d counts header frames from 0; the C3D stores them from 1.
    c3d["header"]["points"]["first_frame"] = markers.first_frame - 1

    table = documented_origin_names(bool((markers.origin == ORIGIN_FLAGGED).any()))
    names = run_parameter_names(runs.shape[1])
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


# -- the file, ezc3d's bytes without ezc3d's per-sample objects -----------------------
# ezc3d builds one object per sample before it writes (most of a trial's export time).
# The header and parameters are taken from ezc3d's file of a few probe frames (same
# points and parameters), with the three numbers that count frames set for all of
# them; the point records are made with numpy as ezc3d writes them (float format,
# Intel byte order), and the probe's records, ezc3d's own, are the check that they
# are. Where anything is not as expected the whole file is left to ezc3d.
BLOCK_BYTES: Final = 512
RECORD_BYTES: Final = 16  # x, y, z, then camera mask and residual, each a float32
# The fourth word of a missing sample: the float -1.0.
MISSING_WORD: Final = -1.0
_INT16_MAX: Final = 32767


def point_records(markers: MarkerSamples, unit: C3dUnit, residuals: np.ndarray) -> np.ndarray | None:
    """The C3D point records of ``markers`` as ezc3d writes them, float32 ``(F, P, 4)``,
    or None where its writing is not known here (a valid sample with a coordinate that
    is not a finite float32, a residual past 31 bits). ``residuals``:
    :func:`written_residuals`."""
    invalid = residuals < 0
    if (residuals >= 2**31).any():
        return None
    records = np.empty((markers.n_frames, markers.n_points, 4), dtype="<f4")
    # The coordinates ezc3d is given (NaN where invalid), divided alike.
    records[..., :3] = markers.positions / unit.metres
    records[invalid, :3] = 0.0
    if not np.isfinite(records[..., :3]).all():
        return None
    # ezc3d's fourth word: the float of (residual / |scale| as an integer, its low byte)
    # * 256 + camera mask (none here); scale is -1.
    records[..., 3] = (residuals.astype(np.int64) & 0xFF) * 256
    records[invalid, 3] = MISSING_WORD
    return records


def probe_frames(residuals: np.ndarray) -> np.ndarray:
    """The samples of the probe file, frame indices ``(3, P)``: per point its first
    sample, the one of its largest written residual, and a missing or flagged one (its
    smallest residual when it has none). ``residuals``: :func:`written_residuals`."""
    return np.stack([np.zeros(residuals.shape[1], dtype=np.int64), np.argmax(residuals, axis=0),
                     np.argmin(residuals, axis=0)])


def _int16_parameters(section: bytes, names: list[tuple[str, str]]) -> dict[tuple[str, str], int | None]:
    """Per ``(group, name)`` of ``names``, the offset in ``section`` (a C3D parameter
    section, Intel) of the value of that scalar int16 parameter: its first record's,
    None when that is not a scalar int16 or there is none."""
    offsets: dict[tuple[str, str], int | None] = {}
    wanted = set(names)
    for record in parameter_records(section, "Intel"):
        key = (record.group, record.name)
        if key in wanted and key not in offsets:
            offsets[key] = record.data_offset if record.kind == 2 and record.dims == () else None
    return {key: offsets.get(key) for key in names}


def data_blocks(data_bytes: int) -> int:
    """The 512-byte blocks ezc3d gives a data section of ``data_bytes``: it pads to the
    start of the next block, a whole block when the data end on a boundary."""
    return data_bytes // BLOCK_BYTES + 1


def _file_head(probe: bytes, n_probe_frames: int, n_points: int, n_frames: int, first_frame: int) -> bytes | None:
    """The header and parameter section of the C3D of ``n_frames`` frames, from
    ``probe``, ezc3d's file of the same points and parameters with ``n_probe_frames``;
    None when ``probe`` is not laid out as expected or a count does not fit its field."""
    if len(probe) < BLOCK_BYTES:
        return None
    (parameters_block,) = struct.unpack_from("<B", probe, 0)
    (data_start,) = struct.unpack_from("<H", probe, 16)
    parameters_start = (parameters_block - 1) * BLOCK_BYTES
    head_bytes = (data_start - 1) * BLOCK_BYTES
    probe_blocks = data_blocks(n_probe_frames * n_points * RECORD_BYTES)
    blocks = data_blocks(n_frames * n_points * RECORD_BYTES)
    last_frame = first_frame + n_frames - 1
    if (len(probe) != head_bytes + probe_blocks * BLOCK_BYTES or not 0 < parameters_start < head_bytes
            or struct.unpack_from("<H", probe, 8)[0] != first_frame + n_probe_frames - 1
            or last_frame > 0xFFFF or n_frames > _INT16_MAX or data_start + blocks > _INT16_MAX):
        return None
    head = bytearray(probe[:head_bytes])
    section = bytes(head[parameters_start:])
    counts = {("POINT", "FRAMES"): (n_probe_frames, n_frames),
              ("ROTATION", "DATA_START"): (data_start + probe_blocks, data_start + blocks)}
    offsets = _int16_parameters(section, list(counts))
    for key, (in_probe, value) in counts.items():
        at = offsets[key]
        if at is None or struct.unpack_from("<h", section, at)[0] != in_probe:
            return None
        struct.pack_into("<h", head, parameters_start + at, value)
    struct.pack_into("<H", head, 8, last_frame)
    return bytes(head)


def write_c3d_file(markers: MarkerSamples, unit: C3dUnit, runs: np.ndarray, path: Path) -> None:
    """Write the C3D of ``markers`` (``runs`` from :func:`checked_runs`) to ``path``:
    the bytes ``c3d_document(...).write`` writes."""
    path = Path(path)
    residuals = written_residuals(markers)
    records = point_records(markers, unit, residuals) if markers.n_frames else None
    head = None
    if records is not None:
        frames = probe_frames(residuals)
        # In the system's temporary folder: never a stray file in the archive's.
        with tempfile.NamedTemporaryFile(prefix="c3d-probe-", suffix=".c3d") as probe_file:
            _document(markers, unit, runs, frames, residuals).write(probe_file.name)
            probe = Path(probe_file.name).read_bytes()
        head = _file_head(probe, len(frames), markers.n_points, markers.n_frames, markers.first_frame)
        expected = np.take_along_axis(records, frames[..., None], axis=0).tobytes()
        if head is not None and probe[len(head):len(head) + len(expected)] != expected:
            head = None
    if head is None:
        _document(markers, unit, runs, residuals=residuals).write(str(path))
        return
    with open(path, "wb") as handle:
        handle.write(head)
        handle.write(records.tobytes())
        handle.write(b"\0" * (data_blocks(records.nbytes) * BLOCK_BYTES - records.nbytes))


def write_c3d(
    markers: MarkerSamples,
    path: Path,
    *,
    units_declared: str | None,
    unit_scale: float,
    marker_runs: OriginRuns | None = None,
) -> dict[str, Any]:
    """Write the gap-filled C3D of ``markers`` to ``path`` in the original's unit
    (``units_declared`` and ``unit_scale`` as ingest recorded them); returns what the
    archive records of it. ``marker_runs``: ``OriginRuns.of(markers.origin)`` when it
    is made already."""
    unit = original_unit(units_declared, unit_scale)
    runs = checked_runs(markers, str(path), marker_runs)
    write_c3d_file(markers, unit, runs, path)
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
