"""Finding what to ingest: C3D files under the given paths, grouped into sessions."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

from archive.store import displayable, safe_component
from schemas.errors import InputFileError, SessionFileError
from schemas.session import MAX_SESSION_FILE_BYTES, SESSION_FILE, parse_session_yaml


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


def read_session_file(path: Path, roots: list[Path]) -> bytes:
    """The bytes of a ``session.yaml``, read within its bounds.

    Refused (:class:`SessionFileError`) when it is a link leading out of the folders
    given, not a regular file (a FIFO would hang the read), or larger than
    ``MAX_SESSION_FILE_BYTES``: the size is checked before anything is read, so a
    60 MB file costs nothing.
    """
    shown = displayable(str(path))
    allowed = [input_root(r) for r in roots]
    if path.is_symlink():
        try:
            target = path.resolve(strict=True)
        except (OSError, RuntimeError):
            raise SessionFileError(shown, "a dangling symbolic link") from None
        if not any(target.is_relative_to(a) for a in allowed):
            raise SessionFileError(shown, f"a symbolic link to {displayable(str(target))}, outside the folders given")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise SessionFileError(shown, f"unreadable: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SessionFileError(shown, "not a regular file")
        if info.st_size > MAX_SESSION_FILE_BYTES:
            raise SessionFileError(shown, f"{info.st_size} bytes, more than the {MAX_SESSION_FILE_BYTES} a session "
                                          "description may hold")
        with os.fdopen(os.dup(fd), "rb") as handle:
            # One byte more than allowed: a file that grew since fstat is still caught.
            return handle.read(MAX_SESSION_FILE_BYTES + 1)
    except OSError as exc:
        raise SessionFileError(shown, f"unreadable: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def session_folder_of(file: Path, roots: list[Path]) -> Path | None:
    """The nearest folder at or above ``file`` (up to the root it was found under)
    that holds a ``session.yaml``; None for a loose C3D."""
    here = file.resolve().parent
    stops = {r.resolve() for r in roots} | {r.resolve().parent for r in roots if r.is_file()}
    while True:
        if os.path.lexists(here / SESSION_FILE):
            return here
        if here in stops or here.parent == here:
            return None
        here = here.parent


def read_session(folder: Path, roots: list[Path]) -> dict[str, Any]:
    """The session of ``folder`` as units carry it.

    ``{"kind": "session", "folder", ...declared fields, "extra"}`` for a valid
    ``session.yaml`` (see ``schemas.session``); ``{"kind": "invalid", "folder",
    "file", "reason"}`` for one that is refused, whose trials are then quarantined
    with that reason. Names are :func:`displayable`: the folder is for reading only
    through the trials' own paths.
    """
    path = folder / SESSION_FILE
    place = {"folder": displayable(str(folder)), "file": displayable(str(path))}
    try:
        description = parse_session_yaml(read_session_file(path, roots), place["file"])
    except SessionFileError as exc:
        return {"kind": "invalid", **place, "reason": exc.reason}
    return {"kind": "session", "folder": place["folder"], **description.fields()}


def session_of(file: Path, roots: list[Path]) -> dict[str, Any]:
    """The session a file belongs to: the nearest ``session.yaml`` at or below a root
    (see :func:`read_session`); ``{"kind": "loose"}`` for a loose C3D, a session of
    one trial."""
    folder = session_folder_of(file, roots)
    return {"kind": "loose"} if folder is None else read_session(folder, roots)


def _static_of(session: dict[str, Any], folder: Path, files: list[Path]) -> tuple[str | None, str | None, list[str]]:
    """(static trial, reason the session is refused, warnings) of a valid session.

    ``static_trial`` names a file by its name or by its path inside the session
    folder. Naming none is allowed but said: every trial is then its own reference.
    Naming a file that is nowhere in the folder, or several, refuses the session: its
    dynamic trials would be calibrated on the wrong frames. A static trial on disk
    but not in this batch (a single trial given by name) is said too.
    """
    where = session.get("file") or displayable(str(folder / SESSION_FILE))
    name = session.get("static_trial")
    if name is None:
        return None, None, [f"{where}: no static_trial: each trial of the session is its own reference"]
    wanted = name.replace("\\", "/")
    by_path = "/" in wanted
    matches = []
    for f in files:
        resolved = f.resolve()
        if by_path:
            if resolved.is_relative_to(folder) and resolved.relative_to(folder).as_posix() == wanted:
                matches.append(f)
        elif f.name == wanted:
            matches.append(f)
    if len(matches) == 1:
        return str(matches[0]), None, []
    if len(matches) > 1:
        return None, (f"static_trial {name!r} matches {len(matches)} files of the session; name it by its path "
                      "inside the session folder"), []
    on_disk = (folder / wanted).is_file() or (not by_path and any(wanted in names for _, _, names in os.walk(folder)))
    if on_disk:
        return None, None, [f"{where}: static trial {name!r} is not in this batch: each trial given is its own "
                            "reference"]
    return None, f"static_trial {name!r} names no file in the session folder", []


def group_by_session(files: list[Path], roots: list[Path]) -> list[dict[str, Any]]:
    """Files grouped into sessions: ``{"session_id", "session", "folder", "static",
    "files", "warnings"}``.

    Files in a folder with a ``session.yaml`` form one session whose static trial (the
    ``static_trial`` field) runs first; the description is read once per folder. A
    session whose description is refused keeps its files together, with no static
    trial, its session ``{"kind": "invalid", ...}``. Loose files form one group in
    which each trial is its own reference.
    """
    sessions: dict[Path, dict[str, Any]] = {}
    loose: list[Path] = []
    for f in files:
        folder = session_folder_of(f, roots)
        if folder is None:
            loose.append(f)
            continue
        if folder not in sessions:
            sessions[folder] = {"session": read_session(folder, roots), "files": []}
        sessions[folder]["files"].append(f)
    groups = []
    for folder, group in sorted(sessions.items()):
        session, static, warnings = group["session"], None, []
        if session["kind"] == "session":
            static, reason, warnings = _static_of(session, folder, group["files"])
            if reason is not None:
                session = {"kind": "invalid", "folder": session["folder"],
                           "file": displayable(str(folder / SESSION_FILE)), "reason": reason}
        name = session.get("session_id") if session["kind"] == "session" else None
        groups.append({"session_id": safe_component(str(name or folder.name)), "session": session,
                       "folder": str(folder), "static": static, "files": [str(f) for f in group["files"]],
                       "warnings": warnings})
    if loose:
        groups.append({"session_id": "loose-trials", "session": {"kind": "loose"}, "folder": "", "static": None,
                       "files": [str(f) for f in loose], "warnings": []})
    return groups
