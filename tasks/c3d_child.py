"""Parse one C3D file in this process and write the result for the parent.

Run as ``python -m tasks.c3d_child READER C3D_PATH OUT_DIR``. It exists so that
readers run in a child process: a reader that crashes (ezc3d in tolerant mode dies by
signal 11 on some malformed files), hangs or exhausts memory takes only this process
down, never the caller. The parent (``tasks.ingest``) turns every outcome into data or a
typed error.

Run as ``python -m tasks.c3d_child --serve`` it is a reader server instead: it imports
numpy and the readers once, then for each request on stdin forks a fresh child that
sets its own time and memory bounds and runs one read as above, and reports on stdout
how that child ended (exit code, signal or timeout). A Python start and the readers'
imports cost several times a whole read of a typical trial; a fork of a process that
has them loaded costs a few milliseconds, and the child is as disposable as before.
The server is single-threaded, so forking it is safe (the caller, with Prefect's or
Dask's threads, never forks a reader itself).

Output in OUT_DIR: one ``.npy`` file per array (``ARRAY_FILES``: points ``(n_frames,
n_points, 3)`` float64 in the file's unit, residuals ``(n_frames, n_points)`` float32,
analog ``(n_channels, n_samples)`` float64) and ``meta.json``; or ``error.json`` with the
reader's refusal. Exit codes: 0 parsed, 2 refused by the reader, 3 out of memory.
"""

from __future__ import annotations

import json
import math
import os
import resource
import runpy
import select
import signal
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

EXIT_OK = 0
EXIT_REFUSED = 2
EXIT_MEMORY = 3

READERS = ("ezc3d", "ezc3d-tolerant", "c3d")

# Plain .npy rather than one .npz: an .npz costs a zip layer on both sides, and in a
# forked child the import of zipfile (with zlib, bz2, lzma) that the server never made,
# together three quarters of the time spent handing a typical trial's arrays back.
ARRAY_FILES = {"points": "points.npy", "residuals": "residuals.npy", "analog": "analog.npy"}
META_FILE = "meta.json"
ERROR_FILE = "error.json"


def _json_safe(value: Any) -> Any:
    """Turn reader values into JSON: arrays to lists, non-finite floats to strings."""
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)  # "nan", "inf", "-inf": JSON has no such numbers
    if isinstance(value, bytes):
        return value.decode("latin-1")
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def _read_ezc3d(path: str, tolerant: bool) -> tuple[dict, dict[str, np.ndarray], Any]:
    """The file's metadata and arrays, and ezc3d's object for them (see ``run``)."""
    import ezc3d

    c = ezc3d.c3d(path, ignore_bad_formatting=tolerant)
    header = c["header"]
    points4 = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, P, F)
    residuals = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float32)
    points = np.ascontiguousarray(points4[:3].transpose(2, 1, 0))
    if residuals.size:
        residuals = np.ascontiguousarray(residuals[0].T)
    else:
        residuals = np.full(points.shape[:2], np.nan, dtype=np.float32)
    analogs = np.asarray(c["data"]["analogs"], dtype=np.float64)
    analog = analogs[0] if analogs.ndim == 3 and analogs.size else np.zeros((0, 0))

    parameters: dict[str, Any] = {}
    for group_name, group in c["parameters"].items():
        if group_name == "__METADATA__":
            continue
        g: dict[str, Any] = {}
        for param_name, param in group.items():
            if param_name == "__METADATA__":
                continue
            g[param_name] = {
                "type": int(param.get("type", 0)),
                "description": str(param.get("description", "")),
                "value": _json_safe(param.get("value")),
            }
        parameters[group_name] = g
    meta = {
        "reader": f"ezc3d {ezc3d.__version__}" + (" (tolerant)" if tolerant else ""),
        "rate": float(header["points"]["frame_rate"]),
        # ezc3d reports first_frame 0-based; C3D stores it 1-based.
        "first_frame": int(header["points"]["first_frame"]) + 1,
        "analog_rate": float(header["analogs"]["frame_rate"]),
        "parameters": parameters,
    }
    return meta, {"points": points, "residuals": residuals, "analog": analog}, c


def _py_c3d_param_value(param: Any) -> Any:
    dims = list(param.dimensions)
    if param.bytes_per_element == -1:
        return param.string_array.tolist() if len(dims) > 1 else param.string_value
    dtype = {1: "int8_array", 2: "int16_array", 4: "float32_array"}.get(
        param.bytes_per_element
    )
    scalar = {1: "int8_value", 2: "int16_value", 4: "float_value"}.get(
        param.bytes_per_element
    )
    if dtype is None:
        return param.bytes.hex()
    if not dims:
        return getattr(param, scalar)
    return getattr(param, dtype).tolist()


def _read_py_c3d(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    import c3d

    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = c3d.Reader(handle)
        frames_points = []
        frames_analog = []
        for _, pts, analog in reader.read_frames(copy=True):
            frames_points.append(np.asarray(pts, dtype=np.float64))
            frames_analog.append(np.asarray(analog, dtype=np.float64))
        n_points = int(reader.point_used)
        if frames_points:
            stacked = np.stack(frames_points)  # (F, P, 5): x y z residual cameras
            points = np.ascontiguousarray(stacked[:, :, :3])
            residuals = stacked[:, :, 3].astype(np.float32)
        else:
            points = np.zeros((0, n_points, 3))
            residuals = np.zeros((0, n_points), dtype=np.float32)
        if frames_analog and frames_analog[0].size:
            analog = np.ascontiguousarray(np.concatenate(frames_analog, axis=1))
        else:
            analog = np.zeros((0, 0))
        parameters: dict[str, Any] = {}
        for group_name, group in reader.group_items():
            g: dict[str, Any] = {}
            for param_name, param in group.param_items():
                try:
                    value = _py_c3d_param_value(param)
                except Exception:  # a malformed parameter is kept as raw bytes
                    value = param.bytes.hex()
                g[param_name] = {
                    "type": int(param.bytes_per_element),
                    "description": str(param.desc),
                    "value": _json_safe(value),
                }
            parameters[str(group_name)] = g
        meta = {
            "reader": f"c3d {getattr(c3d, '__version__', '0.6')}",
            "rate": float(reader.point_rate),
            "first_frame": int(reader.first_frame),
            "analog_rate": float(reader.analog_rate) if reader.analog_used else 0.0,
            "parameters": parameters,
        }
    return meta, {"points": points, "residuals": residuals, "analog": analog}


def run(reader: str, path: str, out_dir: Path, held: list[Any] | None = None) -> int:
    """Read ``path`` with ``reader`` and write the outcome into ``out_dir``; the exit code.

    ``held``, when given, receives ezc3d's object of the read, for a process that exits
    without freeing it: its C++ destructor (an object per point and frame) costs about a
    sixth of the read, the process's exit next to nothing.
    """
    try:
        if reader == "c3d":
            meta, arrays = _read_py_c3d(path)
        else:
            meta, arrays, source = _read_ezc3d(path, tolerant=reader == "ezc3d-tolerant")
            if held is not None:
                held.append(source)
    except Exception as exc:  # the reader's refusal, reported as data to the parent
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        (out_dir / ERROR_FILE).write_text(
            json.dumps({"type": type(exc).__name__, "message": message[:2000]})
        )
        # A C++ std::bad_alloc or a shared library that cannot be mapped means the
        # memory bound was hit, not that the file was judged malformed.
        out_of_memory = isinstance(exc, MemoryError) or any(
            s in message for s in ("bad_alloc", "failed to map segment", "Cannot allocate memory")
        )
        return EXIT_MEMORY if out_of_memory else EXIT_REFUSED
    for name, array in arrays.items():
        np.save(out_dir / ARRAY_FILES[name], array, allow_pickle=False)
    (out_dir / META_FILE).write_text(json.dumps(meta))
    return EXIT_OK


# --- the reader server ------------------------------------------------------------------

EXIT_CHILD_FAILED = 1
STDERR_FILE = "stderr.txt"
# What a forked child's read leaves to be freed by its exit (``os._exit``): empty in the
# server, which never reads, so every child starts with it empty.
_HELD_UNTIL_EXIT: list[Any] = []


def _child(request: dict[str, Any]) -> int:
    """In the forked child: bounds, output redirected to a file, one read; exit code.

    The stderr file lets the parent see an interpreter error (a MemoryError raised
    before the reader could report it) as the command-line child's stderr showed it.
    """
    out_dir = Path(request["out_dir"])
    log = os.open(out_dir / STDERR_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(log, 1)
    os.dup2(log, 2)
    sys.stdout = sys.stderr = open(2, "w", closefd=False)
    env = request["env"]
    # Mostly the environment the server started with: rebuilding it (an unsetenv and a
    # putenv per variable) costs far more than seeing that it is the same.
    if dict(os.environ) != env:
        os.environ.clear()
        os.environ.update(env)
    memory = int(request["memory_bytes"])
    resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    module, reader, path = request["module"], request["reader"], request["path"]
    if module == __spec__.name:
        return run(reader, path, out_dir, _HELD_UNTIL_EXIT)
    # Another module (a test's stand-in reader) runs as ``python -m module`` would.
    sys.argv = [module, reader, path, str(out_dir)]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_CHILD_FAILED)
    return EXIT_OK


def _wait(pid: int, timeout_s: float) -> tuple[int, bool]:
    """Wait for child ``pid`` at most ``timeout_s``; kill it when over. Returns its
    wait status and whether it was killed for the time bound."""
    deadline = time.monotonic() + timeout_s
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
    try:
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                return status, False
            left = deadline - time.monotonic()
            if left <= 0:
                os.kill(pid, signal.SIGKILL)
                return os.waitpid(pid, 0)[1], True
            if fd is not None:
                select.select([fd], [], [], left)
            else:
                time.sleep(min(left, 0.002))
    finally:
        if fd is not None:
            os.close(fd)


def _reply(message: dict[str, Any]) -> None:
    # Unbuffered, so that a forked child never flushes half a reply a second time.
    os.write(1, (json.dumps(message) + "\n").encode())


def serve() -> int:
    """Answer read requests (one JSON object per line on stdin) until stdin closes.

    A request holds ``module``, ``reader``, ``path``, ``out_dir``, ``memory_bytes``,
    ``timeout_s`` and ``env``; the reply ``{"pid", "status": "exited"|"signal"|
    "timeout", "code"}``.
    """
    # Loaded once here, inherited by every forked reader.
    import c3d  # noqa: F401
    import ezc3d  # noqa: F401

    stdin = sys.stdin.buffer
    while True:
        line = stdin.readline()
        if not line:
            return 0
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            code = EXIT_CHILD_FAILED
            try:
                code = _child(request)
            except BaseException:  # the parent reads the traceback in stderr.txt
                import traceback

                traceback.print_exc()
                sys.stderr.flush()
            finally:
                os._exit(code)
        status, timed_out = _wait(pid, float(request["timeout_s"]))
        if timed_out:
            _reply({"pid": pid, "status": "timeout", "code": None})
        elif os.WIFSIGNALED(status):
            _reply({"pid": pid, "status": "signal", "code": os.WTERMSIG(status)})
        else:
            _reply({"pid": pid, "status": "exited", "code": os.waitstatus_to_exitcode(status)})


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        sys.exit(serve())
    sys.exit(run(sys.argv[1], sys.argv[2], Path(sys.argv[3])))
