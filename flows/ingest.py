"""Finding what to ingest: C3D files under the given paths, grouped into sessions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from archive.store import safe_component
from schemas.errors import InputFileError


def retry_on_io(task, task_run, state) -> bool:
    """Retry a task only when it failed on I/O (disk, network filesystem)."""
    try:
        state.result()
    except InputFileError:
        return False
    except OSError:
        return True
    except Exception:
        return False
    return False


def find_c3d_files(paths: list[str | Path]) -> list[Path]:
    """Every ``.c3d`` (any case) under the given files and folders, sorted, unique."""
    found: set[Path] = set()
    for p in map(Path, paths):
        if p.is_dir():
            found.update(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() == ".c3d")
        else:
            found.add(p)
    return sorted(found)


def session_of(file: Path, roots: list[Path]) -> dict[str, Any]:
    """The session a file belongs to: the nearest ``session.yaml`` at or below a root.

    A loose C3D (no ``session.yaml`` between it and the root it was found under) is a
    session of one trial. An unreadable ``session.yaml`` leaves the file loose, with a
    warning that names it.
    """
    here = file.resolve().parent
    stops = {r.resolve() for r in roots} | {r.resolve().parent for r in roots if r.is_file()}
    while True:
        candidate = here / "session.yaml"
        if candidate.is_file():
            try:
                fields = yaml.safe_load(candidate.read_text()) or {}
                if not isinstance(fields, dict):
                    raise ValueError("not a mapping")
            except (yaml.YAMLError, ValueError, UnicodeDecodeError) as exc:
                return {"kind": "loose", "warning": f"{candidate}: unreadable session.yaml ({exc})"}
            return {"kind": "session", "folder": str(here), **{str(k): v for k, v in fields.items()}}
        if here in stops or here.parent == here:
            return {"kind": "loose"}
        here = here.parent


def _static_of(session: dict[str, Any], files: list[Path]) -> str | None:
    name = session.get("static_trial") or session.get("static")
    if not isinstance(name, str):
        return None
    for f in files:
        if f.name == Path(name).name:
            return str(f)
    return None


def group_by_session(files: list[Path], roots: list[Path]) -> list[dict[str, Any]]:
    """Files grouped into sessions: ``{"session_id", "session", "static", "files"}``.

    Files in a folder with a ``session.yaml`` form one session whose static trial (the
    ``static_trial`` field) runs first. Loose files form one group in which each trial is
    its own reference.
    """
    sessions: dict[str, dict[str, Any]] = {}
    loose: list[Path] = []
    loose_sessions: dict[str, dict[str, Any]] = {}
    for f in files:
        session = session_of(f, roots)
        if session["kind"] != "session":
            loose.append(f)
            loose_sessions[str(f)] = session
            continue
        group = sessions.setdefault(session["folder"], {"session": session, "files": []})
        group["files"].append(f)
    groups = []
    for folder, group in sorted(sessions.items()):
        session = group["session"]
        session_id = safe_component(str(session.get("session_id") or Path(folder).name))
        groups.append({"session_id": session_id, "session": session,
                       "static": _static_of(session, group["files"]),
                       "files": [str(f) for f in group["files"]]})
    if loose:
        groups.append({"session_id": "loose-trials", "session": {"kind": "loose"}, "static": None,
                       "files": [str(f) for f in loose],
                       "file_sessions": loose_sessions})
    return groups
