"""Ingest: read a C3D file into the canonical :class:`~schemas.capture.Capture`.

Readers run in a child process (``tasks.c3d_child``) under a time and memory bound, so
a reader crash, hang or refusal becomes a typed error naming the file. ezc3d is the
primary reader; the pure-Python ``c3d`` reader is the fallback where ezc3d refuses a
file or returns an empty one. What was read is then held against what the file itself
declares (``tasks.c3d_header``): a file cut short, or with a rate, scale or frame count
no capture could have, is refused with the numbers, before it can pass for a shorter or
stranger capture.

Samples the recorder flagged invalid (residual < 0) are missing. ezc3d writes NaN over
their coordinates; the ``c3d`` reader keeps them as stored. Where they matter (an ingest
told to admit them, ``--accept-flagged-samples``, or a capture with no measured marker
sample, whose refusal should say what the file holds) they are read with the ``c3d``
reader and sorted into plausible coordinates and sentinels (``classify_flagged``).
Admitted, the plausible ones are coded ``ORIGIN_FLAGGED``, never measured.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from schemas.capture import POINT_KIND_MARKER, Capture
from schemas.conventions import (
    ACCEPT_FLAGGED_OPTION,
    FLAGGED_LAB_HALF_EXTENT_M,
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    UNIT_TO_METRES,
)
from schemas.errors import (
    C3DBadValue,
    C3DReaderCrash,
    C3DReaderMemory,
    C3DReadError,
    C3DReaderTimeout,
    C3DReaderUnavailable,
    C3DTruncated,
)
from schemas.hashing import sha256_of_file
from tasks.c3d_child import ARRAY_FILES, ERROR_FILE, META_FILE, STDERR_FILE
from tasks.c3d_header import PROCESSOR_BY_CODE, C3DLayout, is_finite_number, read_layout

# 1.1.0: the carrier's source_path is the original's place in its package
# (data/original/<file>), no longer the staging folder it was read from.
# 1.2.0: a file holding fewer frames than it declares, or with a non-finite, negative
# or absurd rate, scale or frame count, is refused instead of read as it came.
ALGORITHM_VERSION = "1.2.0"

# Beyond any optical or analog acquisition system: a larger rate is damage, not data.
MAX_POINT_RATE_HZ = 100_000.0
MAX_ANALOG_RATE_HZ = 10_000_000.0
# The header's last frame is a 16-bit word: a longer capture cannot state its length
# there and POINT:FRAMES has to.
HEADER_MAX_FRAME = 65535

DEFAULT_TIMEOUT_S = 60.0
CHILD_MODULE = "tasks.c3d_child"
# The reader server (``python -m tasks.c3d_child --serve``) forks a child per read that
# runs CHILD_MODULE as ``python -m CHILD_MODULE`` would.
SERVER_MODULE = "tasks.c3d_child"
DEFAULT_MEMORY_BYTES = 4 * 1024**3
# A reader may need several times the file's size (float64 copies of float32 data).
MEMORY_BYTES_PER_FILE_BYTE = 40

# C3D POINT group parameters that list model outputs rather than markers.
_NON_MARKER_GROUPS = {
    "ANGLES": "angle",
    "FORCES": "force",
    "MOMENTS": "moment",
    "POWERS": "power",
    "SCALARS": "scalar",
    "REACTIONS": "reaction",
}


@dataclass(frozen=True)
class RawRead:
    """What one reader gave, before conversion to the project's conventions.

    points ``(n_frames, n_points, 3)`` float64 in the file's unit; residuals
    ``(n_frames, n_points)`` float32; analog ``(n_channels, n_samples)`` float64.
    """

    reader: str
    points: np.ndarray
    residuals: np.ndarray
    analog: np.ndarray
    rate: float
    first_frame: int
    analog_rate: float
    parameters: dict[str, Any]
    # Whether ``points`` holds the coordinates stored under a negative residual: the
    # c3d reader keeps them, ezc3d writes NaN over them.
    keeps_flagged: bool = False

    @property
    def is_empty(self) -> bool:
        return self.points.shape[0] == 0 or self.points.shape[1] == 0


def processor_type(path: str | Path) -> str:
    """Processor type (Intel, DEC, MIPS) from the parameter section's fourth byte.

    Read directly from the file: a few bytes, no reader needed. Returns ``"unknown"``
    when the file is too short or the code is not one C3D defines.
    """
    try:
        with open(path, "rb") as handle:
            header = handle.read(2)
            if len(header) < 2 or header[0] < 1:
                return "unknown"
            handle.seek((header[0] - 1) * 512 + 3)
            code = handle.read(1)
    except OSError:
        return "unknown"
    return PROCESSOR_BY_CODE.get(code[0], "unknown") if code else "unknown"


# Each read is a freshly forked child whose heap starts empty, so every page it touches
# is a page fault (over a microsecond each). With malloc asking for transparent huge
# pages (hugetlb) its heap grows in 2 MiB pages; with the mmap threshold fixed at its
# largest (32 MiB) the reader's arrays come from that heap too, rather than each from a
# mapping of its own faulted in 4 KiB at a time. A 12 s, 72-marker trial then takes about
# 1,600 faults in the child, 2,500 with hugetlb alone, 9,600 with neither (a no-op where
# the kernel has transparent huge pages off).
_MALLOC_TUNABLES = {"glibc.malloc.hugetlb": "1", "glibc.malloc.mmap_threshold": str(32 * 1024**2)}


def _reader_env() -> dict[str, str]:
    # A reader is one core's work: no BLAS or OpenMP pools of its own.
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    tunables = [t for t in env.get("GLIBC_TUNABLES", "").split(":") if t and t.split("=")[0] not in _MALLOC_TUNABLES]
    env["GLIBC_TUNABLES"] = ":".join([*tunables, *(f"{k}={v}" for k, v in _MALLOC_TUNABLES.items())])
    return env


class _ReaderServer:
    """One ``python -m tasks.c3d_child --serve`` process, used by one caller at a time.

    It keeps numpy and the readers imported and forks a fresh, bounded child per read,
    so a read pays a fork rather than a Python start and the readers' imports.
    """

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", SERVER_MODULE, "--serve"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=_reader_env(),
            cwd=str(Path(__file__).resolve().parent.parent),
        )

    def request(self, message: dict[str, Any], wait_s: float) -> dict[str, Any] | None:
        """Send one request and wait at most ``wait_s`` for the reply; None when the
        server is gone or silent (it is then stopped and must not be reused)."""
        try:
            self.proc.stdin.write((json.dumps(message) + "\n").encode())
            self.proc.stdin.flush()
            ready, _, _ = select.select([self.proc.stdout], [], [], wait_s)
            line = self.proc.stdout.readline() if ready else b""
            reply = json.loads(line) if line else None
        except (OSError, ValueError):
            reply = None
        if not isinstance(reply, dict):
            self.close(kill=True)
            return None
        return reply

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, kill: bool = False) -> None:
        if kill and self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.stdin.close()  # the server's loop ends on end of input
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


class _ServerPool:
    """Idle reader servers, one taken per read: threads read in parallel, each server
    serves one read at a time. A forked copy of the caller starts its own (the pipes
    it inherited belong to its parent's servers)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.idle: list[_ReaderServer] = []

    def take(self) -> _ReaderServer:
        with self.lock:
            while self.idle:
                server = self.idle.pop()
                if server.alive():
                    return server
                server.close()
        return _ReaderServer()

    def give_back(self, server: _ReaderServer) -> None:
        with self.lock:
            self.idle.append(server)

    def close(self) -> None:
        with self.lock:
            idle, self.idle = self.idle, []
        for server in idle:
            server.close()

    def forget(self) -> None:
        self.lock = threading.Lock()
        self.idle = []


_POOL = _ServerPool()
atexit.register(_POOL.close)
os.register_at_fork(after_in_child=_POOL.forget)
# How much longer than the read's own bound the caller waits for the server's reply.
_SERVER_GRACE_S = 10.0


def _run_child(reader: str, path: Path, out: Path, timeout_s: float, memory_bytes: int
               ) -> tuple[str, int | None]:
    """Run ``CHILD_MODULE`` on one file in a forked, bounded child of a reader server.

    Returns ``("exited", code)``, ``("signal", number)`` or ``("timeout", None)``. A
    server that died before answering (killed between reads) is replaced once.
    """
    message = {"module": CHILD_MODULE, "reader": reader, "path": str(path), "out_dir": str(out),
               "memory_bytes": memory_bytes, "timeout_s": timeout_s,
               "env": _reader_env()}
    for attempt in range(2):
        server = _POOL.take()
        reply = server.request(message, timeout_s + _SERVER_GRACE_S)
        if reply is not None:
            _POOL.give_back(server)
            return reply["status"], reply["code"]
        if attempt:
            # Our reader process is gone or silent: nothing was learnt about the file.
            raise C3DReaderUnavailable(path, f"{reader} reader server stopped without answering")
    raise AssertionError("unreachable")


def parse_isolated(
    path: str | Path,
    reader: str = "ezc3d",
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    memory_bytes: int | None = None,
) -> RawRead:
    """Parse ``path`` with ``reader`` in a child process under time and memory bounds.

    Raises :class:`C3DReadError` (refused), :class:`C3DReaderCrash` (killed by a
    signal), :class:`C3DReaderTimeout` or :class:`C3DReaderMemory`, each naming the file.
    """
    path = Path(path)
    if memory_bytes is None:
        memory_bytes = DEFAULT_MEMORY_BYTES + MEMORY_BYTES_PER_FILE_BYTE * path.stat().st_size
    with tempfile.TemporaryDirectory(prefix="mocap-c3d-") as tmp:
        out = Path(tmp)
        status, code = _run_child(reader, path.resolve(), out, timeout_s, memory_bytes)
        if status == "timeout":
            raise C3DReaderTimeout(path, f"{reader} did not finish within {timeout_s:g} s")
        if status == "signal":
            name = signal.Signals(code).name if code in signal.valid_signals() else str(code)
            # A reader dies by SIGSEGV or SIGABRT on what it reads; SIGKILL comes from
            # outside (the kernel short of memory, an operator): no verdict on the file.
            raise C3DReaderCrash(path, f"{reader} reader process killed by signal {name}",
                                 judges_file=code != signal.SIGKILL)
        rc = code
        detail = _child_json(out / ERROR_FILE)
        if rc == 3:
            raise C3DReaderMemory(
                path,
                f"{reader} exceeded its memory bound of {memory_bytes} bytes"
                + (f" ({detail.get('type')}: {detail.get('message')})" if detail else ""),
            )
        if rc != 0:
            if detail:
                raise C3DReadError(path, f"{reader} refused the file: {detail.get('type')}: {detail.get('message')}")
            tail = _stderr_tail(out)
            if any(s in tail[0] for s in ("MemoryError", "bad_alloc", "failed to map segment")):
                raise C3DReaderMemory(path, f"{reader} exceeded its memory bound: {tail[0]}")
            raise C3DReadError(path, f"{reader} reader process failed (exit {rc}): {tail[0]}")
        meta = _child_json(out / META_FILE)
        unreadable = f"{reader} reader process reported success but its output is unreadable"
        if meta is None:
            raise C3DReadError(path, unreadable)
        try:
            points, residuals, analog = (np.load(out / ARRAY_FILES[name], allow_pickle=False)
                                         for name in ("points", "residuals", "analog"))
        except (OSError, EOFError, ValueError) as exc:
            raise C3DReadError(path, f"{unreadable} ({exc})") from exc
    return RawRead(
        reader=meta["reader"],
        points=points,
        residuals=residuals,
        analog=analog,
        rate=meta["rate"],
        first_frame=meta["first_frame"],
        analog_rate=meta["analog_rate"],
        parameters=meta["parameters"],
        keeps_flagged=reader == "c3d",
    )


def _stderr_tail(out: Path) -> list[str]:
    """The last line the reader process wrote to stderr, as a one-item list."""
    try:
        text = (out / STDERR_FILE).read_bytes().decode("utf-8", "replace")
    except OSError:
        text = ""
    return text.strip().splitlines()[-1:] or [""]


def _child_json(path: Path) -> dict[str, Any] | None:
    """A JSON file the reader process wrote, or None when absent or cut short (a child
    out of memory may leave a half-written file)."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def read_with_fallback(
    path: str | Path, *, timeout_s: float = DEFAULT_TIMEOUT_S, tolerant: bool = False
) -> tuple[RawRead, list[str]]:
    """ezc3d first; the ``c3d`` reader where ezc3d refuses or reads nothing.

    Returns the read and the notes on readers that were tried and set aside.
    ``tolerant`` asks ezc3d to ignore bad formatting (unsafe in-process: it can crash).
    """
    notes: list[str] = []
    primary = "ezc3d-tolerant" if tolerant else "ezc3d"
    failure: C3DReadError | None = None
    try:
        raw = parse_isolated(path, primary, timeout_s=timeout_s)
        if not raw.is_empty:
            return raw, notes
        notes.append(f"{raw.reader} read 0 frames or 0 points; used the c3d reader instead")
    except C3DReadError as exc:
        failure = exc
        notes.append(f"{exc.reason}; used the c3d reader instead")
    try:
        raw = parse_isolated(path, "c3d", timeout_s=timeout_s)
    except C3DReadError as exc:
        first = failure.reason if failure else "ezc3d read no data"
        errors = [e for e in (failure, exc) if e is not None]
        # A reader stopped by the clock or lost leaves the file unjudged, whatever the
        # other reader said: the file is tried again. The memory bound is the same on
        # every try, so a memory stop with the other reader refusing the file is a
        # verdict; a memory stop alone is not.
        transient = [e for e in errors if isinstance(e, C3DReaderTimeout | C3DReaderUnavailable)
                     or (isinstance(e, C3DReaderCrash) and not e.judges_file)]
        memory = [e for e in errors if isinstance(e, C3DReaderMemory)]
        judged = [e for e in errors if e.judges_file]
        reason = f"no reader could parse the file: {first}; {exc.reason}"
        if transient:
            raise type(transient[0])(path, reason, judges_file=False) from exc
        if memory:
            raise C3DReaderMemory(path, reason, judges_file=bool(judged)) from exc
        raise type(failure or exc)(path, reason) from exc
    return raw, notes


# Two readers of the same float32 (or scaled int16) coordinates differ by float32
# rounding at most: a larger difference means they did not read the same data.
READERS_AGREE_RELATIVE = 1e-6


def recover_flagged_coordinates(path: str | Path, raw: RawRead, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                                strict: bool = True) -> tuple[RawRead, list[str]]:
    """The coordinates stored under negative residuals, which ezc3d reads as NaN.

    The file is read again with the ``c3d`` reader, which keeps them. Its coordinates
    replace those of the flagged samples only, and only when both readers read the
    same frames and points and agree on every sample neither flags. Returns the read
    (``keeps_flagged`` True) and a note; when the ``c3d`` reader refuses the file or
    disagrees, the read as given and a note saying why (the flagged samples then stay
    missing). With ``strict``, a reader stopped by our own bounds raises as the first
    read would (the file is not judged, it is tried again); otherwise that too is a note.
    """
    flagged = raw.residuals < 0
    what = f"the coordinates of the {int(flagged.sum())} samples flagged invalid by the recorder"
    try:
        other = parse_isolated(path, "c3d", timeout_s=timeout_s)
    except C3DReadError as exc:
        if strict and not exc.judges_file:
            raise
        return raw, [f"{what} could not be read: {exc.reason}; they stay missing"]
    if other.points.shape != raw.points.shape:
        return raw, [f"{what} could not be read: {other.reader} read {other.points.shape[:2]} frames and "
                     f"points where {raw.reader} read {raw.points.shape[:2]}; they stay missing"]
    both = (~flagged & ~(other.residuals < 0) & np.isfinite(raw.points).all(axis=2)
            & np.isfinite(other.points).all(axis=2))
    ours, theirs = raw.points[both], other.points[both]
    if ours.size:
        worst = float((np.abs(ours - theirs) / np.maximum(1.0, np.abs(ours))).max())
        if worst > READERS_AGREE_RELATIVE:
            return raw, [f"{what} could not be read: {other.reader} and {raw.reader} disagree on the samples "
                         f"neither flags (by up to {worst:.3g} relative); they stay missing"]
    points = raw.points.copy()
    points[flagged] = other.points[flagged]
    return replace(raw, points=points, keeps_flagged=True), [
        f"{what} were read with {other.reader} ({raw.reader} reads them as NaN)"]


def _number(value: Any) -> float | None:
    """A parameter's first value as a float (the readers write non-finite numbers as
    the strings ``"nan"``, ``"inf"``, ``"-inf"``); None when absent or not a number."""
    while isinstance(value, list):
        if not value:
            return None
        value = value[0]
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str) and value.strip().lower() in {"nan", "inf", "-inf", "infinity", "-infinity"}:
        return float(value)
    return None


def point_rate_of(raw: RawRead) -> float:
    """The point rate a capture gets, Hz: the reader's header rate, else POINT:RATE
    (0.0 when neither is a positive number; NaN and infinities are kept, to be judged)."""
    if raw.rate > 0 or not math.isfinite(raw.rate):
        return float(raw.rate)
    return _number(parameter_value(raw.parameters, "POINT", "RATE")) or 0.0


def _rate_problem(field: str, value: float | None, limit: float, *, zero_ok: bool) -> str | None:
    if value is None:
        return None
    if not math.isfinite(value):
        return f"{field} is {value!r}, not a finite number"
    if value < 0 or (value == 0 and not zero_ok):
        return f"{field} is {value:g} Hz, not positive"
    if value > limit:
        return f"{field} is {value:g} Hz, beyond any capture system ({limit:g} Hz)"
    return None


def stored_value_problems(layout: C3DLayout) -> list[str]:
    """Numbers of the header and declared parameters, as the file stores them, that no
    capture could have; each names its field. Checked before any reader runs, so the
    refusal names the field whatever a reader would have made of it."""
    stored = layout.parameters
    problems = [
        _rate_problem("the header's point rate", layout.rate, MAX_POINT_RATE_HZ, zero_ok=True),
        _rate_problem("POINT:RATE", stored.get("POINT:RATE"), MAX_POINT_RATE_HZ, zero_ok=True),
        _rate_problem("ANALOG:RATE", stored.get("ANALOG:RATE"), MAX_ANALOG_RATE_HZ, zero_ok=True),
    ]
    problems = [p for p in problems if p is not None]
    for field, value in (("the header's scale", layout.scale), ("POINT:SCALE", stored.get("POINT:SCALE"))):
        if value is not None and not math.isfinite(value):
            problems.append(f"{field} is {value!r}, not a finite number")
    # Against the records actually found, not the section's declared size: that byte is
    # wrong in some files whose data is intact.
    if 0 < layout.data_block and (layout.data_block <= layout.parameter_block
                                  or layout.data_offset <= layout.last_parameter_offset):
        problems.append(f"the header's data block {layout.data_block} starts inside the header or the parameter "
                        f"records (which reach byte {layout.last_parameter_offset})")
    return problems


def bad_value_problems(raw: RawRead) -> list[str]:
    """Rates, scale and frame numbers as the reader reported them that no capture could
    have, each naming its field (readers repair some stored values and derive others)."""
    problems = [
        _rate_problem("the header's point rate", raw.rate, MAX_POINT_RATE_HZ, zero_ok=True),
        _rate_problem("POINT:RATE", _number(parameter_value(raw.parameters, "POINT", "RATE")), MAX_POINT_RATE_HZ,
                      zero_ok=True),
        _rate_problem("ANALOG:RATE", _number(parameter_value(raw.parameters, "ANALOG", "RATE")), MAX_ANALOG_RATE_HZ,
                      zero_ok=True),
        _rate_problem("the analog rate", raw.analog_rate, MAX_ANALOG_RATE_HZ, zero_ok=True),
    ]
    problems = [p for p in problems if p is not None]
    if not problems:
        rate = point_rate_of(raw)
        if not (math.isfinite(rate) and rate > 0):
            problems.append(f"neither the header's point rate nor POINT:RATE is a positive rate ({rate!r})")
    scale = _number(parameter_value(raw.parameters, "POINT", "SCALE"))
    if scale is not None and not math.isfinite(scale):
        problems.append(f"POINT:SCALE is {scale!r}, not a finite number")
    frames = _number(parameter_value(raw.parameters, "POINT", "FRAMES"))
    if frames is not None and not (math.isfinite(frames) and frames >= 0):
        problems.append(f"POINT:FRAMES is {frames!r}, not a frame count")
    if raw.first_frame < 0:
        problems.append(f"the first frame is {raw.first_frame}, before the start of any capture")
    return problems


def declared_frames(layout: C3DLayout) -> tuple[int | None, str, list[str]]:
    """(frames the file declares, where that count comes from, notes on disagreements).

    The header's count (last - first + 1) rules where it can state the length; POINT:FRAMES
    where it cannot (a capture longer than the header's 16-bit last frame, or an unusable
    header). Some writers' POINT:FRAMES is one more than the header's: a note, not damage.
    """
    stored = layout.parameters.get("POINT:FRAMES")
    param = None
    if is_finite_number(stored) and stored == int(stored):
        param = int(stored) + (65536 if -32768 <= stored < 0 else 0)  # an int16 holding > 32767
    header = layout.header_frames if layout.first_frame >= 1 else 0
    notes: list[str] = []
    header_can_say = header > 0 and layout.last_frame < HEADER_MAX_FRAME
    if param is not None and param != header and header_can_say:
        notes.append(f"the header declares {header} frames and POINT:FRAMES {param}; the header's count is used")
    if header_can_say or (header > 0 and (param is None or param <= header)):
        return header, "the header", notes
    if param is not None and param > 0:
        return param, "POINT:FRAMES", notes
    return None, "", notes


def completeness_problems(raw: RawRead, layout: C3DLayout) -> tuple[list[str], list[str]]:
    """(why the file holds less than it declares, notes): frames read and the bytes the
    declared frames need, against the declared frame count."""
    expected, source, notes = declared_frames(layout)
    if expected is None:
        return [f"the header's frames {layout.first_frame}..{layout.last_frame} and POINT:FRAMES "
                f"{layout.parameters.get('POINT:FRAMES')!r} give no usable frame count"], notes
    problems: list[str] = []
    read = int(raw.points.shape[0])
    frame_bytes = layout.frame_bytes()
    if layout.data_block < 1:
        return [f"the header's data block is {layout.data_block}, not a block of the file"], notes
    if frame_bytes:
        needed = layout.data_offset + expected * frame_bytes
        if layout.file_bytes < needed:
            held = max(0, (layout.file_bytes - layout.data_offset) // frame_bytes)
            problems.append(
                f"truncated: {source} declares {expected} frames, {read} were read; the file has "
                f"{layout.file_bytes} bytes, the declared data needs {needed} (data for {held} frames)")
    if not problems and read < expected:
        problems.append(f"truncated: {source} declares {expected} frames, {read} were read")
    return problems, notes


def parameter_value(parameters: dict[str, Any], group: str, name: str) -> Any:
    """The value of C3D parameter GROUP:NAME, or None when absent."""
    return parameters.get(group, {}).get(name, {}).get("value")


def _strings(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    out: list[str] = []
    for v in value:
        out.extend(_strings(v) if isinstance(v, list) else [str(v)])
    return out


def raw_point_labels(parameters: dict[str, Any], n_points: int) -> list[str]:
    """POINT:LABELS, continued by LABELS2, LABELS3 ... (files with > 255 points)."""
    labels = _strings(parameter_value(parameters, "POINT", "LABELS"))
    k = 2
    while len(labels) < n_points and parameter_value(parameters, "POINT", f"LABELS{k}"):
        labels += _strings(parameter_value(parameters, "POINT", f"LABELS{k}"))
        k += 1
    labels = [label.strip() for label in labels[:n_points]]
    return labels + [""] * (n_points - len(labels))


def clean_labels(raw: Sequence[str]) -> tuple[list[str], list[str], list[str]]:
    """Cleaned labels, subjects and notes on what was changed.

    Strips whitespace, splits a ``Subject:`` prefix into the subject, names empty labels
    ``unlabelled_<n>`` (1-based point number) and makes duplicates unique with ``_2``,
    ``_3`` ... suffixes. Every renaming is reported in the notes.
    """
    labels: list[str] = []
    subjects: list[str] = []
    notes: list[str] = []
    for i, label in enumerate(raw):
        label = label.strip()
        subject = ""
        if ":" in label:
            subject, label = (part.strip() for part in label.split(":", 1))
        if not label:
            label = f"unlabelled_{i + 1}"
            notes.append(f"point {i + 1} has no label; named {label}")
        labels.append(label)
        subjects.append(subject)
    seen: dict[str, int] = {}
    taken = set(labels)
    for i, label in enumerate(labels):
        if label not in seen:
            seen[label] = 1
            continue
        n = seen[label]
        while True:
            n += 1
            candidate = f"{label}_{n}"
            if candidate not in taken:
                break
        seen[label] = n
        taken.add(candidate)
        labels[i] = candidate
        notes.append(f"duplicate label {label!r} at point {i + 1} renamed {candidate!r}")
    return labels, subjects, notes


def point_kinds_from_parameters(parameters: dict[str, Any], raw_labels: Sequence[str]) -> list[str]:
    """``"marker"`` or a model-output kind per point, from POINT:ANGLES, FORCES ..."""
    kind_of: dict[str, str] = {}
    for group_param, kind in _NON_MARKER_GROUPS.items():
        for label in _strings(parameter_value(parameters, "POINT", group_param)):
            if label.strip():
                kind_of[label.strip()] = kind
    return [kind_of.get(label.strip(), POINT_KIND_MARKER) for label in raw_labels]


def missing_mask(points: np.ndarray, residuals: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """Missing samples by the project's rule, and how many each rule caught.

    points ``(n_frames, n_points, 3)`` in any unit; residuals ``(n_frames, n_points)``.
    A sample is missing when any coordinate is not finite, its residual is negative, or
    it is exactly (0, 0, 0). Counts overlap when a sample matches several rules.
    """
    # Coordinate by coordinate: numpy's reductions over a trailing axis of three cost
    # several times these whole-array operations, for the same booleans.
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    nonfinite = ~(np.isfinite(x) & np.isfinite(y) & np.isfinite(z))
    negative = np.asarray(residuals < 0)
    zero = (x == 0.0) & (y == 0.0) & (z == 0.0)
    counts = {
        "nan": int(nonfinite.sum()),
        "negative_residual": int(negative.sum()),
        "exact_zero": int(zero.sum()),
    }
    missing = nonfinite | negative | zero
    counts["missing"] = int(missing.sum())
    return missing, counts


@dataclass(frozen=True)
class FlaggedSamples:
    """The samples a recorder flagged invalid (residual < 0), sorted by their coordinates.

    Every field is bool ``(n_frames, n_points)``. ``plausible``: finite, not (0, 0, 0),
    every coordinate within ``FLAGGED_LAB_HALF_EXTENT_M`` of the lab origin, and not
    the coordinates of another point of the same frame. The rest are sentinels, each
    counted under the first of ``zero``, ``nonfinite``, ``outside_lab``, ``shared``
    (two markers never occupy one point: a value written for several is a marker
    code, not a position) that applies.
    """

    flagged: np.ndarray
    plausible: np.ndarray
    zero: np.ndarray
    nonfinite: np.ndarray
    outside_lab: np.ndarray
    shared: np.ndarray

    def counts(self) -> dict[str, int]:
        """Per-class sample counts, keyed as in ``Capture.missing_rule_counts``."""
        return {"flagged": int(self.flagged.sum()), "flagged_plausible": int(self.plausible.sum()),
                "flagged_zero": int(self.zero.sum()), "flagged_nonfinite": int(self.nonfinite.sum()),
                "flagged_outside_lab": int(self.outside_lab.sum()), "flagged_shared": int(self.shared.sum())}


def classify_flagged(points: np.ndarray, residuals: np.ndarray) -> FlaggedSamples:
    """Sort the samples flagged by a negative residual into plausible and sentinel.

    points ``(n_frames, n_points, 3)`` metres, lab frame, as stored (the coordinates
    under a negative residual included, NaN where the file holds none); residuals
    ``(n_frames, n_points)``. See :class:`FlaggedSamples` for the rule.
    """
    flagged = np.asarray(residuals < 0)
    finite = np.isfinite(points).all(axis=2)
    zero = flagged & finite & (points == 0.0).all(axis=2)
    nonfinite = flagged & ~finite
    inside = finite & (np.abs(np.where(finite[..., None], points, 0.0)) <= FLAGGED_LAB_HALF_EXTENT_M).all(axis=2)
    outside_lab = flagged & finite & ~zero & ~inside
    # Whether another point of the frame (measured or flagged) has the very same
    # coordinates: a sort of (frame, x, y, z) rows finds the repeats.
    candidates = finite & ~(points == 0.0).all(axis=2)
    frames, columns = np.nonzero(candidates)
    repeated = np.zeros(flagged.shape, dtype=bool)
    if frames.size:
        rows = np.column_stack([frames.astype(np.float64), points[frames, columns]])
        _, inverse, counts = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
        repeated[frames, columns] = counts[inverse.reshape(-1)] > 1
    shared = flagged & inside & ~zero & repeated
    plausible = flagged & inside & ~zero & ~repeated
    return FlaggedSamples(flagged, plausible, zero, nonfinite, outside_lab, shared)


# Frames a scan for a measured sample looks at at once.
_FRAMES_PER_SCAN_BLOCK = 128


def flagged_wanted(raw: RawRead, accept_flagged_samples: bool) -> bool:
    """Whether ingest has to look at the coordinates under negative residuals: when
    told to admit them, or when no marker sample is measured (the refusal then says
    what the flagged samples hold). Only marker points count."""
    if raw.is_empty or not (raw.residuals < 0).any():
        return False
    labels_raw = raw_point_labels(raw.parameters, raw.points.shape[1])
    is_marker = np.array([k == POINT_KIND_MARKER for k in point_kinds_from_parameters(raw.parameters, labels_raw)],
                         dtype=bool)
    if not is_marker.any() or not (raw.residuals[:, is_marker] < 0).any():
        return False
    if accept_flagged_samples:
        return True
    # Block by block, stopping at the first measured sample: nearly every capture has
    # one in its first frames, and a mask of a whole 12 s trial costs about 2 ms.
    markers = slice(None) if is_marker.all() else is_marker
    for start in range(0, raw.points.shape[0], _FRAMES_PER_SCAN_BLOCK):
        frames = slice(start, start + _FRAMES_PER_SCAN_BLOCK)
        missing, _ = missing_mask(raw.points[frames, markers], raw.residuals[frames, markers])
        if not missing.all():
            return False
    return True


def _triple(values: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in values) + ")"


def describe_flagged(found: FlaggedSamples, stored: np.ndarray, unit: str, admitted: bool) -> str:
    """One sentence on the flagged samples for the capture's warnings: the counts, the
    most frequent sentinel values (``stored`` ``(n_frames, n_points, 3)`` in the file's
    ``unit``) and what became of the plausible ones."""
    c = found.counts()
    sentinel = found.flagged & ~found.plausible
    examples = ""
    if sentinel.any():
        values, counts = np.unique(stored[sentinel], axis=0, return_counts=True)
        order = np.argsort(-counts, kind="stable")[:3]
        examples = "; sentinel values: " + ", ".join(f"{_triple(values[k])} {unit} x {int(counts[k])}" for k in order)
    code = f"{ORIGIN_FLAGGED} {ORIGIN_NAMES[ORIGIN_FLAGGED]}"
    fate = (f"admitted by {ACCEPT_FLAGGED_OPTION} as {code}, never as measured" if admitted else
            f"left missing ({ACCEPT_FLAGGED_OPTION} would admit them as {code}, never as measured)")
    return (f"the recorder flagged {c['flagged']} marker samples invalid (residual < 0): "
            f"{c['flagged_plausible']} carry plausible coordinates (finite, within "
            f"{FLAGGED_LAB_HALF_EXTENT_M:g} m of the lab origin, no other point's), "
            f"{c['flagged'] - c['flagged_plausible']} sentinel values ({c['flagged_zero']} at (0, 0, 0), "
            f"{c['flagged_nonfinite']} not finite, {c['flagged_outside_lab']} outside the lab, "
            f"{c['flagged_shared']} another point's){examples}; the plausible ones are {fate}")


def infer_unit_scale(points: np.ndarray) -> tuple[str, float] | None:
    """Guess the unit of human-scale capture data from its spread.

    points ``(n_frames, n_points, 3)``, unit unknown, NaN where missing. The median over
    frames of the bounding-box diagonal of the visible points is a body size (and the
    capture volume for a still subject): a person spans 1-3 m. Returns (unit, factor to
    metres), or None when no frame has two visible points to measure.
    """
    visible = np.isfinite(points).all(axis=2) & ~(points == 0).all(axis=2)
    sizes = []
    for frame, ok in zip(points, visible, strict=True):
        if ok.sum() >= 2:
            seen = frame[ok]
            sizes.append(float(np.linalg.norm(seen.max(axis=0) - seen.min(axis=0))))
    if not sizes:
        return None
    size = float(np.median(sizes))
    # Thresholds near the geometric means of the spans a 1-3 m body gives in each unit
    # (m: 1-3, cm: 100-300, mm: 1000-3000). Data spanning under 0.5 m in mm (a hand
    # alone) would be taken for cm: such files must declare POINT:UNITS.
    if size > 500.0:
        return "mm", 1e-3
    if size > 30.0:
        return "cm", 1e-2
    return "m", 1.0


def unit_scale(parameters: dict[str, Any], points: np.ndarray) -> tuple[str | None, float, bool, str | None]:
    """(declared unit, factor to metres, inferred?, warning) for a file's POINT data.

    When POINT:UNITS is absent or unknown the unit is inferred from the data; with no
    data to measure, the C3D default (mm) is assumed. Either way a warning says so.
    """
    declared = _strings(parameter_value(parameters, "POINT", "UNITS"))
    unit = declared[0].strip() if declared else ""
    factor = UNIT_TO_METRES.get(unit.lower())
    if factor is not None:
        return unit, factor, False, None
    what = f"POINT:UNITS is {unit!r}, not a known unit" if unit else "POINT:UNITS is absent"
    guess = infer_unit_scale(points)
    if guess is None:
        return unit or None, 1e-3, True, f"{what} and no visible sample to infer from; assumed mm"
    return unit or None, guess[1], True, f"{what}; unit inferred as {guess[0]} from the spread of the data"


def manufacturer_of(parameters: dict[str, Any]) -> dict[str, str]:
    """MANUFACTURER group (company, software, version) as strings; empty when absent."""
    out = {}
    for key in ("COMPANY", "SOFTWARE", "VERSION_LABEL", "VERSION"):
        value = parameter_value(parameters, "MANUFACTURER", key)
        if value is not None:
            text = " ".join(_strings(value)) if not isinstance(value, int | float) else str(value)
            out[key.lower()] = text.strip()
    return out


def analog_labels_of(parameters: dict[str, Any], n_channels: int) -> list[str]:
    labels = [s.strip() for s in _strings(parameter_value(parameters, "ANALOG", "LABELS"))]
    labels = labels[:n_channels] + [f"analog_{i + 1}" for i in range(len(labels), n_channels)]
    cleaned, _, _ = clean_labels(labels)
    return cleaned


def capture_from_raw(raw: RawRead, *, source_path: str, source_sha256: str, processor: str, notes: Sequence[str] = (),
                     accept_flagged_samples: bool = False) -> Capture:
    """Convert a reader's output to the project's conventions (metres, NaN, labels).

    Samples flagged invalid (residual < 0) are missing. Where the read holds their
    coordinates and they matter (``flagged_wanted``), they are sorted
    (``classify_flagged``) and counted in ``missing_rule_counts``; with
    ``accept_flagged_samples`` the plausible ones of marker points keep their
    coordinates, coded ``ORIGIN_FLAGGED``.
    """
    n_points = raw.points.shape[1]
    labels_raw = raw_point_labels(raw.parameters, n_points)
    labels, subjects, label_notes = clean_labels(labels_raw)
    kinds = point_kinds_from_parameters(raw.parameters, labels_raw)
    missing, counts = missing_mask(raw.points, raw.residuals)
    is_marker = np.array([k == POINT_KIND_MARKER for k in kinds], dtype=bool)
    look_at_flagged = raw.keeps_flagged and flagged_wanted(raw, accept_flagged_samples)
    # Unit inference looks at every stored coordinate, residual aside: some systems
    # (SIMI) flag every sample with residual -1 yet store real coordinates.
    every_marker = bool(is_marker.all())
    stored = raw.points
    if look_at_flagged:
        # A flagged sentinel such as 1e9 would make the body look kilometres wide; a
        # value beyond the lab even in millimetres is no coordinate in any unit.
        far = (raw.residuals < 0) & (np.abs(np.nan_to_num(raw.points)) > FLAGGED_LAB_HALF_EXTENT_M * 1e3).any(axis=2)
        if far.any():
            stored = np.where(far[..., None], np.nan, raw.points)
    declared, factor, inferred, unit_warning = unit_scale(
        raw.parameters, stored if every_marker else stored[:, is_marker])
    positions = np.where(missing[..., None], np.nan, raw.points)
    if every_marker:
        positions *= factor  # the same products, without a copy out and back
    else:
        positions[:, is_marker] *= factor
    origin = np.where(missing, ORIGIN_MISSING, ORIGIN_MEASURED).astype(np.uint8)
    flagged_notes: list[str] = []
    if look_at_flagged:
        found = classify_flagged(raw.points[:, is_marker] * factor, raw.residuals[:, is_marker])
        counts.update(found.counts())
        if accept_flagged_samples:
            admit = np.zeros(missing.shape, dtype=bool)
            admit[:, is_marker] = found.plausible
            positions[admit] = raw.points[admit] * factor
            origin[admit] = ORIGIN_FLAGGED
            counts["flagged_admitted"] = int(admit.sum())
        flagged_notes.append(describe_flagged(found, raw.points[:, is_marker], declared or "file units",
                                              accept_flagged_samples))
    warnings = list(notes) + label_notes + ([unit_warning] if unit_warning else []) + flagged_notes
    analog = raw.analog if raw.analog.size else None
    rate = point_rate_of(raw)
    return Capture(
        positions=np.ascontiguousarray(positions, dtype=np.float64),
        origin=origin,
        residuals=np.ascontiguousarray(raw.residuals, dtype=np.float32),
        labels_raw=tuple(labels_raw),
        labels=tuple(labels),
        subjects=tuple(subjects),
        point_kinds=tuple(kinds),
        rate=float(rate),
        first_frame=int(raw.first_frame),
        source_path=source_path,
        source_sha256=source_sha256,
        reader=raw.reader,
        processor=processor,
        units_declared=declared,
        unit_scale=factor,
        units_inferred=inferred,
        manufacturer=manufacturer_of(raw.parameters),
        parameters=raw.parameters,
        analog=analog,
        analog_rate=raw.analog_rate if analog is not None else 0.0,
        analog_labels=tuple(analog_labels_of(raw.parameters, analog.shape[0])) if analog is not None else (),
        missing_rule_counts=counts,
        warnings=tuple(warnings),
    )


def check_declared(path: str | Path, raw: RawRead, layout: C3DLayout | None) -> list[str]:
    """Hold a read against what the file declares (``layout``, from :func:`read_layout`
    of the same file); returns notes for the warnings.

    Raises :class:`C3DBadValue` for a non-finite, negative or absurd header or parameter
    number, :class:`C3DTruncated` for a file holding fewer frames than it declares; each
    names the file and the numbers.
    """
    bad = bad_value_problems(raw)
    if bad:
        raise C3DBadValue(path, "; ".join(bad))
    if layout is None:
        return ["the header could not be read from the file's bytes; its completeness is unchecked"]
    problems, notes = completeness_problems(raw, layout)
    if problems:
        raise C3DTruncated(path, "; ".join(problems))
    return notes


def read_c3d(path: str | Path, *, timeout_s: float = DEFAULT_TIMEOUT_S, tolerant: bool = False,
             source_path: str | None = None, sha256: str | None = None,
             accept_flagged_samples: bool = False) -> Capture:
    """Read one C3D file into a :class:`Capture`, the reader isolated in a child process.

    ``source_path`` is what the carrier records as its source (default: ``path`` as
    given), e.g. where the original lies in its package rather than where it was read;
    ``sha256`` the file's, when the caller has just verified it (default: hashed here).
    ``accept_flagged_samples`` admits the plausible samples the recorder flagged
    invalid, coded ``ORIGIN_FLAGGED`` (see ``capture_from_raw``).
    Raises a :class:`~schemas.errors.C3DReadError` subclass naming the file when no
    reader can parse it.
    """
    path = Path(path)
    if not path.is_file():
        raise C3DReadError(path, "no such file")
    sha = sha256 or sha256_of_file(path)
    layout = read_layout(path)
    stored = stored_value_problems(layout) if layout is not None else []
    if stored:
        raise C3DBadValue(path, "; ".join(stored))
    raw, notes = read_with_fallback(path, timeout_s=timeout_s, tolerant=tolerant)
    notes = notes + check_declared(path, raw, layout)
    if not raw.keeps_flagged and flagged_wanted(raw, accept_flagged_samples):
        # Admitted samples must not depend on a reader stopped by the clock: strict then.
        raw, more = recover_flagged_coordinates(path, raw, timeout_s=timeout_s, strict=accept_flagged_samples)
        notes = notes + more
    return capture_from_raw(
        raw, source_path=str(path) if source_path is None else source_path, source_sha256=sha,
        processor=layout.processor if layout is not None else processor_type(path), notes=notes,
        accept_flagged_samples=accept_flagged_samples,
    )
