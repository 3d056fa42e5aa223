"""The archive as web pages: a catalogue of every session and capture, and a page per
archived capture with a 3-D player of its motion, its timeline, QC, provenance and files.

The same pages are served by ``mocap-archive browse`` and written by ``mocap-archive
site`` as a static, read-only site. Every page works from ``file://``: data travels as
``<script>`` files that set a global (browsers refuse ``fetch`` of local files), the glTF
as base64 text, and three.js as one classic-script bundle built from the pinned npm
package (``tools/three``). Nothing is loaded from the network.

Layout of a site (paths relative to its root)::

    index.html                          the catalogue
    catalogue-data.js                   its rows (window.MOCAP_CATALOGUE)
    captures/<capture_id>/index.html    a capture's page
    captures/<capture_id>/capture-data.js   its facts, markers and timeline (window.MOCAP_CAPTURE)
    captures/<capture_id>/motion-glb.js     its motion.glb, base64 (window.MOCAP_GLB)
    assets/...                          style, page scripts, the three.js bundle

Links to the archive's own files are made by a caller-given function, so a server can
route them through itself and a static site can point at the archive where it lies.
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow.parquet as pq

from archive import catalog
from archive.layout import derived_root
from archive.motion_parquet import read_markers
from archive.qc import column_codes
from archive.qc_verdict import fill_mask
from archive.store import read_json_object
from schemas.conventions import (
    ORIGIN_COLOURS,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    ORIGIN_UNKNOWN_COLOUR,
)

ASSETS_DIR: Final = Path(__file__).with_name("site_assets")
# Built by `make` from tools/three (npm ci, then esbuild): three.js, GLTFLoader and
# OrbitControls as one classic script.
THREE_BUNDLE: Final = Path(__file__).resolve().parents[1] / "tools" / "three" / "dist" / "mocap-three.js"
PAGE_ASSETS: Final = ("browse.css", "common.js", "catalogue.js", "capture.js")
# Gap-map columns sent to the page at most: a column summarises its frames the way the
# QC page's map does (the code that most has to be seen wins).
GAP_MAP_COLUMNS: Final = 1600
# Marker positions go to the page as int16 millimetres (a ±32 m range); NaN as this.
INT16_MISSING: Final = -32768
INT16_LIMIT_M: Final = 32.767

# An archive-relative POSIX path -> the href a page at site-relative path `page` uses.
FileHref = Callable[[str, str], str]


class SiteError(RuntimeError):
    """The site cannot be built: a missing asset, or a capture that is not archived."""


@dataclass(frozen=True)
class SiteFile:
    """One file of the site: its site-relative path and how to make its bytes."""

    path: str
    content: Callable[[], bytes]
    content_type: str


# -- small helpers -------------------------------------------------------------------

def _jsonable(value: Any) -> Any:
    """Catalog cells as JSON: NaN and infinities become None."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    return value


def _script(name: str, value: Any) -> bytes:
    """A classic script setting ``window[name]`` to ``value`` (JSON, safe inside HTML)."""
    text = json.dumps(value, separators=(",", ":"), allow_nan=False, default=str)
    # "</script>" inside a string would end an inline script; escaping "<" keeps it inert.
    text = text.replace("<", "\\u003c")
    return f"window.{name} = {text};\n".encode()


def relative_href(target: str, page: str) -> str:
    """The relative URL from site-relative ``page`` to site-relative ``target``."""
    from urllib.parse import quote

    rel = os.path.relpath(target, os.path.dirname(page) or ".")
    return quote(Path(rel).as_posix())


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mappings as ``{"a.b": leaf}``; lists and scalars are leaves."""
    if isinstance(value, Mapping) and value:
        out: dict[str, Any] = {}
        for key in sorted(value):
            out.update(flatten(value[key], f"{prefix}{key}."))
        return out
    return {prefix[:-1]: value} if prefix else {}


def chain_changes(before: list[dict[str, Any]], after: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What changed from one derived version's stage chain to the next's.

    One entry per stage that differs: ``{"stage", "version": [old, new] | None,
    "parameters": [{"name", "old", "new"}]}``; a stage present on one side only has
    None for the other's version.
    """
    old = {s.get("stage"): s for s in before if isinstance(s, dict)}
    new = {s.get("stage"): s for s in after if isinstance(s, dict)}
    order = [s.get("stage") for s in after if isinstance(s, dict)]
    order += [name for name in old if name not in new]
    changes = []
    for stage in order:
        a, b = old.get(stage), new.get(stage)
        va = a.get("algorithm_version") if a else None
        vb = b.get("algorithm_version") if b else None
        pa_ = flatten(a.get("parameters") or {}) if a else {}
        pb = flatten(b.get("parameters") or {}) if b else {}
        params = [{"name": k, "old": pa_.get(k), "new": pb.get(k)}
                  for k in sorted(set(pa_) | set(pb)) if pa_.get(k) != pb.get(k)]
        if va != vb or params:
            changes.append({"stage": stage, "version": [va, vb] if va != vb else None, "parameters": params})
    return changes


def longest_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The longest run of True in each column of ``mask`` ``(F, P)``: its length and
    first frame, each ``(P,)`` (length 0 and start 0 where a column has none; the
    earliest of equally long runs)."""
    m = np.asarray(mask, dtype=bool)
    n_frames, n_points = m.shape
    padded = np.zeros((n_frames + 2, n_points), dtype=np.int8)
    padded[1:-1] = m
    edges = np.diff(padded, axis=0)
    lengths, starts = np.zeros(n_points, dtype=np.int64), np.zeros(n_points, dtype=np.int64)
    for k in range(n_points):
        begin, end = np.flatnonzero(edges[:, k] == 1), np.flatnonzero(edges[:, k] == -1)
        if begin.size:
            best = int(np.argmax(end - begin))
            lengths[k], starts[k] = end[best] - begin[best], begin[best]
    return lengths, starts


def origin_legend() -> list[dict[str, Any]]:
    """Every origin code with its name and display colour, in code order."""
    return [{"code": code, "name": name, "colour": ORIGIN_COLOURS.get(code, ORIGIN_UNKNOWN_COLOUR)}
            for code, name in sorted(ORIGIN_NAMES.items())]


# -- the numbers a capture page shows --------------------------------------------------

def encode_positions(positions: np.ndarray) -> dict[str, Any]:
    """Positions ``(F, P, 3)`` metres as compact base64 for a page.

    int16 millimetres (NaN as :data:`INT16_MISSING`) when every coordinate fits in
    ±32.767 m, else float32 metres (NaN kept). Returns ``{"encoding", "scale", "data"}``:
    a page multiplies the decoded numbers by ``scale`` to get metres.
    """
    p = np.asarray(positions, dtype=np.float64)
    finite = np.isfinite(p)
    if not finite.any() or np.abs(p[finite]).max() <= INT16_LIMIT_M:
        mm = np.where(finite, np.round(np.where(finite, p, 0.0) * 1000.0), INT16_MISSING).astype("<i2")
        return {"encoding": "int16", "scale": 0.001, "missing": INT16_MISSING,
                "data": base64.b64encode(mm.tobytes()).decode("ascii")}
    return {"encoding": "float32", "scale": 1.0, "missing": None,
            "data": base64.b64encode(p.astype("<f4").tobytes()).decode("ascii")}


def sample_summary(origin: np.ndarray, labels: tuple[str, ...], rate: float) -> dict[str, Any]:
    """Shares of measured, filled and missing samples and the longest fill.

    origin uint8 ``(F, P)`` origin codes; rate Hz. Shares are fractions of all samples.
    """
    codes = np.asarray(origin)
    total = max(codes.size, 1)
    filled = fill_mask(codes)
    longest = {"frames": 0, "seconds": 0.0, "marker": None, "start_frame": None}
    lengths, starts = longest_runs(filled)
    if lengths.size and lengths.max() > 0:
        k = int(np.argmax(lengths))
        longest = {"frames": int(lengths[k]), "seconds": float(lengths[k] / rate), "marker": labels[k],
                   "start_frame": int(starts[k])}
    per_code = {ORIGIN_NAMES.get(int(c), str(int(c))): int(n) for c, n in zip(*np.unique(codes, return_counts=True),
                                                                               strict=True)}
    return {
        "share_measured": float((codes == ORIGIN_MEASURED).sum() / total),
        "share_filled": float(filled.sum() / total),
        "share_missing": float((codes == ORIGIN_MISSING).sum() / total),
        "samples_per_origin": per_code,
        "longest_fill": longest,
    }


def _column(table: Any, name: str) -> np.ndarray | None:
    if table is None or name not in table.column_names:
        return None
    return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)


def _series(values: np.ndarray | None) -> list[float | None] | None:
    """A per-frame series for the page, millimetres, 0.01 mm resolution; None for NaN."""
    if values is None:
        return None
    return [None if not np.isfinite(v) else round(float(v) * 1000.0, 2) for v in values]


def _stat_mm(values: np.ndarray | None, how: Callable[[np.ndarray], Any]) -> float | None:
    if values is None or not np.isfinite(values).any():
        return None
    return float(how(values[np.isfinite(values)])) * 1000.0


def quality_series(path: Path, n_frames: int) -> dict[str, Any]:
    """Hip displacement (left, right), marker RMS and bone-length deviation per frame
    from ``quality.parquet`` (metres there, millimetres here); empty when absent."""
    if not path.is_file():
        return {}
    table = pq.read_table(path)
    order = np.argsort(table.column("frame").to_numpy()) if "frame" in table.column_names else None
    out: dict[str, Any] = {}
    for key, name in (("hip_left_mm", "hip_displacement_left"), ("hip_right_mm", "hip_displacement_right"),
                      ("marker_rms_mm", "marker_rms"), ("bone_length_deviation_mm", "bone_length_deviation")):
        values = _column(table, name)
        if values is not None and order is not None and len(values) == n_frames:
            out[key] = values[order]
    return out


# -- catalogue -------------------------------------------------------------------------

CATALOGUE_PAGE: Final = "index.html"


def capture_page(capture_id: str) -> str:
    """The site-relative path of a capture's page."""
    return f"captures/{capture_id}/index.html"


def catalogue_data(root: Path, tables: Mapping[str, Any], file_href: FileHref) -> dict[str, Any]:
    """What the catalogue page shows: every captures row and every session.

    Captures carry every catalog column (a verdict column, when the catalog has one,
    included), a link to their page (archived) or to their report (quarantined, failed).
    """
    captures = [{k: _jsonable(v) for k, v in row.items()} for row in tables["captures"].to_pylist()]
    for row in captures:
        if row.get("status") == "archived" and row.get("capture_id"):
            row["href"] = relative_href(capture_page(row["capture_id"]), CATALOGUE_PAGE)
        elif row.get("location") and (root / row["location"] / "report.json").is_file():
            row["href"] = file_href(f"{row['location']}/report.json", CATALOGUE_PAGE)
    sessions = [{k: _jsonable(v) for k, v in row.items()} for row in tables["sessions"].to_pylist()]
    return {
        "archive": str(root),
        "columns": tables["captures"].column_names,
        "captures": captures,
        "sessions": sessions,
    }


# -- a capture -------------------------------------------------------------------------

def _versions(package: Path, record: dict[str, Any]) -> list[tuple[str, Path, dict[str, Any]]]:
    """Each derived version ``(key, folder, provenance)``, oldest first (in the order of
    the capture record's ``sequence``, as :func:`archive.store.latest_version_key`)."""
    derived = derived_root(package)
    entries = record.get("derived") if isinstance(record.get("derived"), dict) else {}
    versions = []
    for folder in sorted(p for p in derived.iterdir() if p.is_dir()) if derived.is_dir() else []:
        provenance = read_json_object(folder / "provenance.json")
        entry = entries.get(folder.name) or {}
        if "chain" not in provenance and "chain" in entry:
            provenance["chain"] = entry["chain"]
        provenance.setdefault("created_utc", entry.get("created_utc"))
        order = (entry.get("sequence", 0), str(provenance.get("created_utc") or ""), folder.name)
        versions.append((order, (folder.name, folder, provenance)))
    return [v for _, v in sorted(versions, key=lambda item: item[0])]


def _files(root: Path, folder: Path, page: str, file_href: FileHref) -> list[dict[str, Any]]:
    """Every file under ``folder`` (recursively), with its size and link."""
    files = sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []
    return [{"name": p.relative_to(folder).as_posix(), "bytes": p.stat().st_size,
             "href": file_href(p.relative_to(root).as_posix(), page)} for p in files]


def capture_data(root: Path, capture_id: str, row: Mapping[str, Any], file_href: FileHref) -> dict[str, Any]:
    """Everything a capture's page shows except the glTF itself.

    ``row`` is the capture's catalog row. The player's data (markers, gap map, series)
    come from the latest derived version.
    """
    package = root / "captures" / capture_id
    if not (package / "capture.json").is_file():
        raise SiteError(f"{package}: not an archived capture (no capture.json)")
    page = capture_page(capture_id)
    record = read_json_object(package / "capture.json")
    versions = _versions(package, record)
    listed = []
    previous: list[dict[str, Any]] | None = None
    for key, folder, provenance in versions:
        chain = provenance.get("chain") if isinstance(provenance.get("chain"), list) else []
        listed.append({
            "version_key": key,
            "created_utc": provenance.get("created_utc"),
            "chain": chain,
            "software": provenance.get("software"),
            "changes": None if previous is None else chain_changes(previous, chain),
            "files": _files(root, folder, page, file_href),
            "qc_href": file_href(f"captures/{capture_id}/data/derived/{key}/qc.html", page)
            if (folder / "qc.html").is_file() else None,
        })
        previous = chain
    latest_key, latest, provenance = versions[-1] if versions else (None, None, {})
    original = str(record.get("original") or "")
    source = provenance.get("source") if isinstance(provenance.get("source"), dict) else {}
    data: dict[str, Any] = {
        "capture_id": capture_id,
        "catalogue_href": relative_href(CATALOGUE_PAGE, page),
        "row": {k: _jsonable(v) for k, v in row.items()},
        "provenance": {
            "reader": record.get("reader") or source.get("reader"),
            "original_file": Path(original).name or source.get("file"),
            "original_sha256": record.get("sha256") or source.get("sha256"),
            "original_href": file_href(f"captures/{capture_id}/{original}", page)
            if original and (package / original).is_file() else None,
            "source_path": record.get("source_path"),
            "role": record.get("role"),
            "static_capture_id": record.get("static_capture_id"),
            "markerset": provenance.get("markerset") or record.get("markerset"),
            "session": record.get("session"),
            "latest_version": latest_key,
            "chain": provenance.get("chain") or [],
            "stages": provenance.get("stages") or {},
        },
        "versions": listed,
        "package_files": _files(root, package, page, file_href),
        "legend": origin_legend(),
        "unknown_colour": ORIGIN_UNKNOWN_COLOUR,
        "has_glb": latest is not None and (latest / "motion.glb").is_file(),
    }
    if latest is not None:
        data.update(_motion_data(latest))
    return data


def _motion_data(folder: Path) -> dict[str, Any]:
    """Markers, gap map, per-frame series and QC numbers of one derived version."""
    out: dict[str, Any] = {"validation": read_json_object(folder / "validation.json")}
    markers_path = folder / "markers.parquet"
    if not markers_path.is_file():
        out["markers"] = None
        return out
    m = read_markers(markers_path)
    n_frames, n_points = m.origin.shape
    width = max(1, min(n_frames, GAP_MAP_COLUMNS))
    codes = column_codes(m.origin, width).astype(np.uint8) if n_frames else np.zeros((0, n_points), np.uint8)
    out["markers"] = {
        "labels": list(m.labels),
        "n_frames": n_frames,
        "rate": m.rate,
        "first_frame": m.first_frame,
        "positions": encode_positions(m.positions),
        "origin": base64.b64encode(np.ascontiguousarray(m.origin, dtype=np.uint8).tobytes()).decode("ascii"),
    }
    out["gap_map"] = {"columns": int(codes.shape[0]), "rows": n_points,
                      "codes": base64.b64encode(np.ascontiguousarray(codes).tobytes()).decode("ascii")}
    series = quality_series(folder / "quality.parquet", n_frames)
    out["series"] = {k: _series(v) for k, v in series.items()}
    hips = [series.get("hip_left_mm"), series.get("hip_right_mm")]
    out["qc_numbers"] = {
        "frames": n_frames,
        "rate_hz": m.rate,
        "duration_s": n_frames / m.rate if m.rate else None,
        "markers": n_points,
        **sample_summary(m.origin, m.labels, m.rate),
        "marker_rms_median_mm": _stat_mm(series.get("marker_rms_mm"), np.median),
        "marker_rms_max_mm": _stat_mm(series.get("marker_rms_mm"), np.max),
        "bone_length_deviation_max_mm": _stat_mm(series.get("bone_length_deviation_mm"), lambda v: np.abs(v).max()),
        "hip_displacement_peak_mm": [_stat_mm(h, np.max) for h in hips],
    }
    return out


def glb_script(root: Path, capture_id: str) -> bytes:
    """The latest derived version's ``motion.glb`` as a script setting ``window.MOCAP_GLB``
    to its base64 text."""
    package = root / "captures" / capture_id
    versions = _versions(package, read_json_object(package / "capture.json"))
    if not versions or not (versions[-1][1] / "motion.glb").is_file():
        return b"window.MOCAP_GLB = null;\n"
    encoded = base64.b64encode((versions[-1][1] / "motion.glb").read_bytes()).decode("ascii")
    return f'window.MOCAP_GLB = "{encoded}";\n'.encode()


# -- pages -----------------------------------------------------------------------------

def _template(name: str, **values: str) -> bytes:
    text = (ASSETS_DIR / name).read_text()
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", value)
    return text.encode()


def _asset(name: str) -> bytes:
    if name == "mocap-three.js":
        if not THREE_BUNDLE.is_file():
            raise SiteError(f"{THREE_BUNDLE} is missing: build it with `make three` (npm ci in tools/three)")
        return THREE_BUNDLE.read_bytes()
    return (ASSETS_DIR / name).read_bytes()


_TYPES: Final = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8"}


def _file(path: str, content: Callable[[], bytes]) -> SiteFile:
    return SiteFile(path, content, _TYPES.get(Path(path).suffix, "application/octet-stream"))


def asset_files() -> dict[str, SiteFile]:
    """The pages' scripts and style sheet, the same for every archive (no catalog read)."""
    return {f"assets/{name}": _file(f"assets/{name}", lambda n=name: _asset(n))
            for name in (*PAGE_ASSETS, "mocap-three.js")}


def site_files(root: str | Path, file_href: FileHref) -> dict[str, SiteFile]:
    """Every file of the site, keyed by site-relative path; contents made on demand.

    Reads the catalog once (:func:`archive.catalog.load`); a capture's data is read
    when its files are asked for.
    """
    root = Path(root).resolve()
    tables = catalog.load(root)
    rows = {r["capture_id"]: r for r in tables["captures"].to_pylist()
            if r.get("status") == "archived" and r.get("capture_id")}
    files = asset_files()
    files["index.html"] = _file("index.html", lambda: _template(
        "catalogue.html", title=html.escape(f"Archive catalogue: {root.name}"), assets="assets/"))
    files["catalogue-data.js"] = _file("catalogue-data.js", lambda: _script(
        "MOCAP_CATALOGUE", catalogue_data(root, tables, file_href)))
    for capture_id, row in rows.items():
        base = f"captures/{capture_id}"
        files[f"{base}/index.html"] = _file(f"{base}/index.html", lambda c=capture_id: _template(
            "capture.html", title=html.escape(c), assets="../../assets/"))
        files[f"{base}/capture-data.js"] = _file(f"{base}/capture-data.js", lambda c=capture_id, r=row: _script(
            "MOCAP_CAPTURE", capture_data(root, c, r, file_href)))
        files[f"{base}/motion-glb.js"] = _file(f"{base}/motion-glb.js", lambda c=capture_id: glb_script(root, c))
    return files


def static_file_href(root: Path, out: Path) -> FileHref:
    """Links from a site written to ``out`` to the archive's files where they lie."""
    root, out = Path(root).resolve(), Path(out).resolve()

    def href(archive_path: str, page: str) -> str:
        from urllib.parse import quote

        rel = os.path.relpath(root / archive_path, (out / page).parent)
        return quote(Path(rel).as_posix())

    return href


def write_site(root: str | Path, out: str | Path) -> list[Path]:
    """Write the static site of archive ``root`` into folder ``out``; returns the files.

    ``out`` must be new or empty, or hold an earlier site (its ``index.html`` and
    ``assets/browse.css``), whose files are then written again; it may not lie inside
    the archive. Links to the archive's files are relative, so the site works from
    ``file://`` while the archive stays where it is.
    """
    root, out = Path(root).resolve(), Path(out).resolve()
    if not (root / "captures").is_dir() and not (root / catalog.CATALOG_FILE).is_file():
        raise SiteError(f"{root}: not an archive (no captures/ and no {catalog.CATALOG_FILE})")
    if out == root or root in out.parents:
        raise SiteError(f"{out}: the site may not be written inside the archive {root}")
    files = site_files(root, static_file_href(root, out))
    if out.exists():
        if not out.is_dir():
            raise SiteError(f"{out} is a file, not a folder")
        existing = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
        if existing and not ({"index.html", "assets/browse.css"} <= existing):
            raise SiteError(f"{out} is not empty and holds no earlier site; give --out a new or empty folder")
    written = []
    for rel, item in files.items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(item.content())
        written.append(path)
    return written
