"""Parse one C3D file in this process and write the result for the parent.

Run as ``python -m tasks.c3d_child READER C3D_PATH OUT_DIR``. It exists so that
readers run in a child process: a reader that crashes (ezc3d in tolerant mode dies by
signal 11 on some malformed files), hangs or exhausts memory takes only this process
down, never the caller. The parent (``tasks.ingest``) turns every outcome into data or a
typed error.

Output in OUT_DIR: ``arrays.npz`` (points ``(n_frames, n_points, 3)`` float64 in the
file's unit, residuals ``(n_frames, n_points)`` float32, analog ``(n_channels,
n_samples)`` float64) and ``meta.json``; or ``error.json`` with the reader's refusal.
Exit codes: 0 parsed, 2 refused by the reader, 3 out of memory.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

EXIT_OK = 0
EXIT_REFUSED = 2
EXIT_MEMORY = 3

READERS = ("ezc3d", "ezc3d-tolerant", "c3d")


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


def _read_ezc3d(path: str, tolerant: bool) -> tuple[dict, dict[str, np.ndarray]]:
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
    return meta, {"points": points, "residuals": residuals, "analog": analog}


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


def run(reader: str, path: str, out_dir: Path) -> int:
    try:
        if reader == "c3d":
            meta, arrays = _read_py_c3d(path)
        else:
            meta, arrays = _read_ezc3d(path, tolerant=reader == "ezc3d-tolerant")
    except Exception as exc:  # the reader's refusal, reported as data to the parent
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        (out_dir / "error.json").write_text(
            json.dumps({"type": type(exc).__name__, "message": message[:2000]})
        )
        # A C++ std::bad_alloc or a shared library that cannot be mapped means the
        # memory bound was hit, not that the file was judged malformed.
        out_of_memory = isinstance(exc, MemoryError) or any(
            s in message for s in ("bad_alloc", "failed to map segment", "Cannot allocate memory")
        )
        return EXIT_MEMORY if out_of_memory else EXIT_REFUSED
    np.savez(out_dir / "arrays.npz", **arrays)
    (out_dir / "meta.json").write_text(json.dumps(meta))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run(sys.argv[1], sys.argv[2], Path(sys.argv[3])))
