"""The ground-truth table of a trial, written as Parquet.

One row per (frame, kind, name), ordered by kind, then frame, then name. Columns:
``frame`` int32 (0-based, the C3D frame minus its first frame), ``time`` float64 s,
``kind`` and ``name`` dictionary-encoded strings, ``x, y, z`` float64 metres in the lab
frame, ``qx, qy, qz, qw`` float64 (scalar-last quaternion, NaN where the kind has no
rotation), ``visible`` bool (marker rows: whether the C3D holds the sample; null
otherwise). Kinds:

``marker``
    name = marker label; the true marker position before occlusion and measurement
    noise (it includes the skin-motion artefact: that is where the marker really is).
``joint``
    name = joint name as the marker-set definition names it; x, y, z = the true joint
    centre (for a hip: the femoral head, capsule point plus displacement); q = the
    rotation of the joint's segment relative to its parent segment (the root's
    relative to the lab).
``segment_rotation``
    name = segment name; x, y, z = the origin of the segment frame (its proximal joint);
    q = segment frame to lab. Frames are x forward, y left, z up in the rest pose.
``hip_capsule``
    name = ``left`` / ``right``; the capsule point, fixed in the pelvis.
``hip_displacement``
    name = ``left`` / ``right``; the vector femoral head minus capsule point, metres,
    lab frame.

File metadata: ``schema_version``, ``seed`` and ``generator`` (JSON: generator name and
version, seed, trial, marker set and its sha256, rate, performer height, options,
each marker's segment and nominal offset in that segment's frame, the joint hierarchy,
and the steps with their start times).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

TRUTH_SCHEMA_VERSION = "1"

TRUTH_SCHEMA = pa.schema(
    [
        ("frame", pa.int32()),
        ("time", pa.float64()),
        ("kind", pa.dictionary(pa.int8(), pa.string())),
        ("name", pa.dictionary(pa.int16(), pa.string())),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("z", pa.float64()),
        ("qx", pa.float64()),
        ("qy", pa.float64()),
        ("qz", pa.float64()),
        ("qw", pa.float64()),
        ("visible", pa.bool_()),
    ]
)


def _block(
    kind: str,
    names: list[str],
    times: np.ndarray,
    xyz: np.ndarray,
    quat: np.ndarray | None = None,
    visible: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Rows for one kind: ``xyz`` ``(n_frames, n_names, 3)``, ``quat`` ``(..., 4)``."""
    n_frames, n_names = xyz.shape[:2]
    frames = np.repeat(np.arange(n_frames, dtype=np.int32), n_names)
    q = np.full((n_frames * n_names, 4), np.nan) if quat is None else quat.reshape(-1, 4)
    return {
        "frame": frames,
        "time": times[frames],
        "kind": np.full(n_frames * n_names, kind, dtype=object),
        "name": np.tile(np.asarray(names, dtype=object), n_frames),
        "xyz": xyz.reshape(-1, 3),
        "q": q,
        "visible": None if visible is None else visible.reshape(-1),
    }


def _dictionary(values: np.ndarray, arrow_type: pa.DataType) -> pa.DictionaryArray:
    """Dictionary-encode strings with the dictionary in order of first appearance."""
    uniques, first, codes = np.unique(values.astype(str), return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return pa.DictionaryArray.from_arrays(
        pa.array(rank[codes].astype(np.int64)).cast(arrow_type.index_type),
        pa.array(uniques[order].tolist(), pa.string()),
    )


def truth_table(blocks: list[dict[str, np.ndarray]]) -> pa.Table:
    """Concatenate row blocks into a table with ``TRUTH_SCHEMA``."""
    xyz = np.concatenate([b["xyz"] for b in blocks])
    q = np.concatenate([b["q"] for b in blocks])
    visible = np.concatenate(
        [np.zeros(len(b["frame"]), bool) if b["visible"] is None else b["visible"] for b in blocks]
    )
    no_visibility = np.concatenate([np.full(len(b["frame"]), b["visible"] is None) for b in blocks])
    kinds = np.concatenate([b["kind"] for b in blocks])
    names = np.concatenate([b["name"] for b in blocks])
    columns = [
        pa.array(np.concatenate([b["frame"] for b in blocks]), pa.int32()),
        pa.array(np.concatenate([b["time"] for b in blocks]), pa.float64()),
        _dictionary(kinds, TRUTH_SCHEMA.field("kind").type),
        _dictionary(names, TRUTH_SCHEMA.field("name").type),
        *(pa.array(xyz[:, i]) for i in range(3)),
        *(pa.array(q[:, i]) for i in range(4)),
        pa.array(visible, pa.bool_(), mask=no_visibility),
    ]
    return pa.Table.from_arrays(columns, schema=TRUTH_SCHEMA)


def write_truth(path: Path, table: pa.Table, seed: int, generator: dict[str, Any]) -> None:
    """Write the table with the seed and the generator description as file metadata."""
    metadata = {
        b"schema_version": TRUTH_SCHEMA_VERSION.encode(),
        b"seed": str(seed).encode(),
        b"generator": json.dumps(generator, sort_keys=True, separators=(",", ":")).encode(),
    }
    pq.write_table(table.replace_schema_metadata(metadata), path, compression="zstd")


def read_truth_metadata(path: Path) -> dict[str, Any]:
    """The ``generator`` metadata of a truth file, parsed."""
    meta = pq.read_schema(path).metadata
    return json.loads(meta[b"generator"])
