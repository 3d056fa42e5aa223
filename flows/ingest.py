"""Finding what to ingest: C3D files under the given paths, grouped into sessions."""

from __future__ import annotations

import os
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


def _is_c3d_name(name: str) -> bool:
    return name.lower().endswith(".c3d")


def input_root(path: str | Path) -> Path:
    """The folder an input given by the user must stay inside: the folder itself, or a
    file's own folder; resolved, so a root reached through a link is fine."""
    path = Path(path).absolute()
    return (path if path.is_dir() else path.parent).resolve()


def refusal_reason(file: Path, root: Path) -> str | None:
    """Why ``file``, found under ``root``, must not be ingested; None when it may be.

    A symbolic link is followed only to a regular file inside ``root``: a link out of
    the inbox would copy whatever it names (any file this process can read) into the
    archive as if it had been delivered.
    """
    try:
        target = file.resolve(strict=True)
    except (FileNotFoundError, RuntimeError):  # RuntimeError: a loop of links
        return f"dangling symbolic link to {os.readlink(file)}" if file.is_symlink() else "no such file"
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    if file.is_symlink() and not target.is_relative_to(root):
        return f"symbolic link to {target}, outside the folder it was found in ({root})"
    if not target.is_file():
        return "not a regular file"
    return None


def discover_c3d_files(paths: list[str | Path]) -> tuple[dict[Path, str], list[dict[str, str]]]:
    """Every ``.c3d`` (any case) under the given files and folders, and those refused.

    Returns the files to ingest, each with the folder it must stay inside (see
    :func:`input_root`), and, for every other ``.c3d`` name met, ``{"path", "root",
    "reason"}``: dangling links, links whose target leaves the folder the user gave,
    what is not a regular file (a FIFO would hang the copy). Linked folders are not
    descended into (their files inside the folder given are found where they are);
    one pointing out of it is refused too.
    """
    found: dict[Path, str] = {}
    refused: dict[Path, dict[str, str]] = {}

    def consider(file: Path, root: Path) -> None:
        reason = refusal_reason(file, root)
        if reason is None:
            found.setdefault(file, str(root))
        else:
            refused[file] = {"path": str(file), "root": str(root), "reason": reason}

    for given in map(Path, paths):
        root = input_root(given)
        if not given.is_dir():
            consider(given, root)
            continue
        for folder, dirs, files in os.walk(given, followlinks=False):
            for name in dirs:
                linked = Path(folder) / name
                if linked.is_symlink():
                    reason = refusal_reason(linked, root)
                    if reason is not None and reason != "not a regular file":
                        refused[linked] = {"path": str(linked), "root": str(root),
                                           "reason": f"linked folder not followed: {reason}"}
            for name in files:
                if _is_c3d_name(name):
                    consider(Path(folder) / name, root)
    return dict(sorted(found.items())), [refused[k] for k in sorted(refused)]


def find_c3d_files(paths: list[str | Path]) -> list[Path]:
    """Every ``.c3d`` (any case) under the given files and folders that may be
    ingested, sorted, unique (see :func:`discover_c3d_files` for those refused)."""
    return list(discover_c3d_files(paths)[0])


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
