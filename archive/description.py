"""A derived version's description of itself: ``README.md`` for people and
``schema.json`` for programs, built from the registry in :mod:`schemas.description`
and from the files as they lie in the directory.

Every file present is listed with its format, the step that wrote it and what it
holds; every column of a Parquet table (read from the file's own schema), every array
of a carrier's arrays file (read from its name, dtype and shape columns) and every
channel of the EXR image with its meaning, unit, frame, axes and type. Beside them: the origin codes, the capture's C3D
first frame and rate, the stage chain with each stage's version and parameters. A file
or column the registry does not know is listed under ``undescribed`` rather than left
out. Both files are written from what the directory holds, with nothing of one run
(no time, no host), so two runs of the same chain describe it with the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from archive.carriers import load_fields
from archive.store import atomic_path, write_json_atomic
from schemas.description import (
    CONVENTIONS,
    DESCRIPTION_VERSION,
    README_FILE,
    SCHEMA_FILE,
    FileEntry,
    file_entry,
    origin_code_table,
)

# Written by the package step after the description: described as present.
WRITTEN_AFTER = ("provenance.json",)


# Arrow's names of the float types, as numpy and most readers call them, and of the
# binary type of 64-bit offsets, which Parquet stores as any binary.
_ARROW_NAMES = {"halffloat": "float16", "float": "float32", "double": "float64", "large_binary": "binary"}


def arrow_type_text(data_type: pa.DataType) -> str:
    """A Parquet column's type as a reader needs it: floats by their width,
    dictionary-encoded names as strings, lists by their element type."""
    if pa.types.is_dictionary(data_type):
        return f"{arrow_type_text(data_type.value_type)} (dictionary-encoded)"
    if pa.types.is_list(data_type) or pa.types.is_large_list(data_type):
        return f"list of {arrow_type_text(data_type.value_type)}"
    return _ARROW_NAMES.get(str(data_type), str(data_type))


def _carrier_arrays(path: Path, entry: FileEntry) -> tuple[list[dict[str, Any]], list[str]]:
    """The arrays of a carrier's arrays file, described, and the names the registry
    lacks; only the name, dtype and shape columns are read, never the values."""
    table = pq.ParquetFile(path).read(columns=["name", "dtype", "shape"], use_threads=False)
    described, missing = [], []
    rows = table.to_pylist()
    for i, row in enumerate(rows):
        if i and row["name"] == rows[i - 1]["name"]:
            continue  # an array split over consecutive rows (format 3) is one array
        array = entry.array(row["name"])
        if array is None:
            missing.append(row["name"])
            continue
        record = {**array.as_dict(), "name": row["name"], "dtype": f"{row['dtype']} {tuple(row['shape'])}"}
        if record.pop("family", False):
            record["part_of"] = array.name
        described.append(record)
    return described, missing


def _columns(directory: Path, entry: FileEntry) -> tuple[list[dict[str, Any]], list[str]]:
    """The described columns of one file as present, and the names the registry lacks."""
    path = directory / entry.name
    if not entry.name.endswith(".parquet"):
        return [c.as_dict() for c in entry.columns], []
    present = [(f.name, arrow_type_text(f.type)) for f in pq.read_schema(path)]
    described, missing = [], []
    for name, dtype in present:
        column = entry.column(name)
        if column is None:
            missing.append(name)
            continue
        record = {**column.as_dict(), "name": name, "dtype": dtype}
        if record.pop("family", False):
            # One column per element of a per-frame array: which array, which element.
            record["element_of"] = column.name
        described.append(record)
    return described, missing


def describe_directory(directory: Path, provenance: dict[str, Any]) -> dict[str, Any]:
    """The ``schema.json`` content of the derived version in ``directory``.

    ``provenance`` is the version's provenance record (its ``chain`` gives the stages'
    versions and parameters); the capture's timing is read from its ingested capture.
    """
    directory = Path(directory)
    # Dot files are a writer's temporary names, never part of a version.
    present = {p.name for p in directory.iterdir() if p.is_file() and not p.name.startswith(".")}
    names = sorted(present | {README_FILE, SCHEMA_FILE} | set(WRITTEN_AFTER))
    files: dict[str, Any] = {}
    undescribed: dict[str, Any] = {}
    for name in names:
        entry = file_entry(name)
        if entry is None:
            undescribed[name] = "no registry entry (schemas/description.py)"
            continue
        record = {"format": entry.format, "media_type": entry.media_type, "written_by": entry.written_by,
                  "meaning": entry.meaning}
        if entry.rows:
            record["rows"] = entry.rows
        columns, arrays, missing = [c.as_dict() for c in entry.columns], [], {}
        if (directory / name).is_file():
            columns, missing_columns = _columns(directory, entry)
            if missing_columns:
                missing["columns"] = missing_columns
            if entry.arrays:
                arrays, missing_arrays = _carrier_arrays(directory / name, entry)
                if missing_arrays:
                    missing["arrays"] = missing_arrays
        if missing:
            undescribed[name] = missing
        if columns:
            record["columns"] = columns
        if arrays:
            record["arrays"] = arrays
        files[name] = record
    return {
        "description_version": DESCRIPTION_VERSION,
        "about": ("One derived version of one archived capture: every file here, its columns, the origin "
                  "codes and the stages that made it. Readable with any JSON, Parquet, glTF, EXR or BVH "
                  "reader; no program of the archive is needed."),
        "capture": _capture_facts(directory, provenance),
        "conventions": dict(CONVENTIONS),
        "origin_codes": origin_code_table(),
        "stages": [{"stage": s["stage"], "algorithm_version": s["algorithm_version"],
                    "parameters": s.get("parameters", {})} for s in provenance.get("chain", [])],
        "files": files,
        "undescribed": undescribed,
    }


def _capture_facts(directory: Path, provenance: dict[str, Any]) -> dict[str, Any]:
    source = provenance.get("source") or {}
    facts: dict[str, Any] = {
        "source_sha256": source.get("sha256"), "source_file": source.get("file"), "reader": source.get("reader"),
        "version_key": provenance.get("version_key"), "markerset": (provenance.get("markerset") or {}).get("name"),
    }
    if (directory / "capture.json").is_file():
        timing = load_fields(directory, "capture", ("first_frame", "rate"))
        facts["first_frame"] = int(timing["first_frame"])
        facts["first_frame_meaning"] = "the C3D frame number of frame 0 (C3D numbers frames from 1)"
        facts["rate_hz"] = float(timing["rate"])
    validation = directory / "validation.json"
    if validation.is_file():
        facts["frames"] = json.loads(validation.read_text()).get("frames")
    return facts


def _cell(value: Any) -> str:
    text = "" if value is None else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def readme_text(schema: dict[str, Any]) -> str:
    """``README.md`` from the ``schema.json`` content: the same facts, for a person."""
    capture = schema["capture"]
    lines = [
        f"# Derived version {capture.get('version_key')}",
        "",
        schema["about"],
        "",
        "## The capture",
        "",
        *(f"- **{k}**: {_cell(v)}" for k, v in capture.items()),
        "",
        "## Conventions",
        "",
        *(f"- **{k}**: {v}" for k, v in schema["conventions"].items()),
        "",
        "## Origin codes",
        "",
        "Columns marked `origin` say where each sample came from:",
        "",
        "| code | name | meaning |",
        "|---|---|---|",
        *(f"| {code} | {entry['name']} | {_cell(entry['meaning'])} |"
          for code, entry in schema["origin_codes"].items()),
        "",
        "## Stages",
        "",
        "| stage | version | parameters |",
        "|---|---|---|",
        *(f"| {s['stage']} | {s['algorithm_version']} | `{_cell(json.dumps(s['parameters'], sort_keys=True))}` |"
          for s in schema["stages"]),
        "",
        "## Files",
        "",
    ]
    for name, entry in schema["files"].items():
        lines += [f"### {name}", "", f"{entry['meaning']}.", "",
                  f"- format: {entry['format']} (`{entry['media_type']}`)", f"- written by: {entry['written_by']}"]
        if entry.get("rows"):
            lines.append(f"- rows: {entry['rows']}")
        lines.append("")
        if entry.get("columns"):
            lines += ["| column | type | unit | frame | axes | meaning |", "|---|---|---|---|---|---|"]
            for c in entry["columns"]:
                meaning = c["meaning"] + (f" ({c['index']})" if c.get("index") else "")
                meaning += " (origin codes above)" if c.get("codes") == "origin" else ""
                name_shown = f"{c['name']}[...]" if c.get("family") else c["name"]
                lines.append(f"| `{name_shown}` | {_cell(c['dtype'])} | {_cell(c['unit'] or '-')} | "
                             f"{_cell(c['frame'] or '-')} | {_cell(c['axes'] or '-')} | {_cell(meaning)} |")
            lines.append("")
        if entry.get("arrays"):
            lines += ["Arrays (one per row):", "", "| array | type | unit | frame | axes | meaning |",
                      "|---|---|---|---|---|---|"]
            for a in entry["arrays"]:
                meaning = a["meaning"] + (" (origin codes above)" if a.get("codes") == "origin" else "")
                lines.append(f"| `{a['name']}` | {_cell(a['dtype'])} | {_cell(a['unit'] or '-')} | "
                             f"{_cell(a['frame'] or '-')} | {_cell(a['axes'] or '-')} | {_cell(meaning)} |")
            lines.append("")
    if schema["undescribed"]:
        lines += ["## Not described", "", *(f"- {k}: {_cell(v)}" for k, v in schema["undescribed"].items()), ""]
    lines += [
        "## Reading without the archive's code",
        "",
        "```python",
        "import duckdb, json, numpy",
        "schema = json.load(open('schema.json'))",
        "duckdb.sql(\"SELECT joint, frame, x, y, z, origin FROM 'joints.parquet'\")",
        "duckdb.sql(\"SELECT key, value FROM parquet_kv_metadata('markers.parquet')\")",
        "# a carrier's array (one row; an array of more than 256 MiB: join its rows' values in order)",
        "(dtype, shape, values), = duckdb.sql(\"SELECT dtype, shape, values FROM 'motion.arrays.parquet' "
        "WHERE name = 'world_positions'\").fetchall()",
        "world_positions = numpy.frombuffer(values, numpy.dtype(dtype).newbyteorder('<')).reshape(shape)",
        "```",
        "",
    ]
    return "\n".join(lines)


def write_description(directory: Path, provenance: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``schema.json`` and ``README.md`` into ``directory``; their paths."""
    directory = Path(directory)
    schema = describe_directory(directory, provenance)
    write_json_atomic(directory / SCHEMA_FILE, schema)
    readme = directory / README_FILE
    with atomic_path(readme, ".md") as tmp:
        tmp.write_text(readme_text(schema), encoding="utf-8")
    return directory / SCHEMA_FILE, readme

