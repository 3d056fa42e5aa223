"""Read one derived version of an archived capture with DuckDB, pyarrow and ``json``
alone, from the version's own description (``schema.json``), as a reader without the
archive's code would; print what was read as one JSON object.

Run as a script (``python -I independent_reader.py DERIVED_DIR``): it imports nothing
of the archive, and says so by listing the archive's modules it finds loaded (none).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import duckdb
import pyarrow.parquet as pq

ARCHIVE_PACKAGES = ("schemas", "tasks", "archive", "flows", "synthetic", "tests", "bench")


def units_of_every_column(derived: Path, schema: dict) -> dict[str, dict[str, str | None]]:
    """Per Parquet file, each of its columns (as the file has them) and the unit the
    description gives; a column the description leaves out raises KeyError."""
    out = {}
    for name, entry in schema["files"].items():
        if not name.endswith(".parquet") or not (derived / name).is_file():
            continue
        described = {c["name"]: c for c in entry["columns"] if not c.get("family")}
        families = [c for c in entry["columns"] if c.get("family")]
        units = {}
        for column in pq.read_schema(derived / name).names:
            match = described.get(column) or next(
                (f for f in families if column.startswith(f["name"] + "[") and column.endswith("]")), None)
            if match is None:
                raise KeyError(f"{name}: column {column} is not described")
            units[column] = match["unit"]
        out[name] = units
    return out


def grid(derived: Path, table: str, name_column: str, order: list[str], codes: dict) -> dict:
    """``table``'s positions as ``[frame][name] -> [x, y, z]`` (names in ``order``),
    its origin codes by name, and its C3D frame numbers."""
    path = str(derived / table)
    rows = duckdb.execute(
        f"SELECT {name_column}, frame, x, y, z, origin FROM read_parquet(?) ORDER BY frame", [path]).fetchall()
    n_frames = 1 + max(r[1] for r in rows)
    index = {n: i for i, n in enumerate(order)}
    positions = [[None] * len(order) for _ in range(n_frames)]
    origin = [[None] * len(order) for _ in range(n_frames)]
    for name, frame, x, y, z, code in rows:
        positions[frame][index[name]] = [x, y, z]
        origin[frame][index[name]] = codes[str(code)]["name"]
    kv = dict(duckdb.execute("SELECT decode(key), decode(value) FROM parquet_kv_metadata(?)", [path]).fetchall())
    return {"names": order, "positions": positions, "origin": origin, "kv_first_frame": int(kv["first_frame"])}


def main(derived: Path) -> dict:
    schema = json.loads((derived / "schema.json").read_text())
    codes = schema["origin_codes"]
    first_frame = schema["capture"]["first_frame"]
    # The skeleton's rows are in joint index order (schema.json: files.skeleton.parquet.rows).
    joints_order = [str(j) for j in pq.read_table(derived / "skeleton.parquet").column("joint").to_pylist()]
    joints = grid(derived, "joints.parquet", "joint", joints_order, codes)
    marker_names = json.loads(dict(duckdb.execute(
        "SELECT decode(key), decode(value) FROM parquet_kv_metadata(?)",
        [str(derived / "markers.parquet")]).fetchall())["names"])
    markers = grid(derived, "markers.parquet", "point", marker_names, codes)
    c3d_frames = [f + first_frame for f in range(len(joints["positions"]))]
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ARCHIVE_PACKAGES)
    return {"joints": joints, "markers": markers, "first_frame": first_frame, "c3d_frames": c3d_frames,
            "units": units_of_every_column(derived, schema), "archive_modules_loaded": loaded,
            "stages": {s["stage"]: s["algorithm_version"] for s in schema["stages"]}}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
