"""Provenance: what every derived file says about where it came from."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import socket
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path, PurePosixPath
from typing import Any

PROVENANCE_VERSION = "1"
# Names the machine an original was delivered on, where a host name says too much or
# too little (a cluster node's name); else the host name.
HOST_LABEL_ENV = "MOCAP_ARCHIVE_HOST_LABEL"
_LIBRARIES = ("mocap-archive", "numpy", "scipy", "ezc3d", "c3d", "pyarrow", "prefect", "openexr")


def library_versions() -> dict[str, str]:
    """Installed versions of the project and the libraries its numbers depend on."""
    return dict(_installed_versions())


@functools.lru_cache(maxsize=1)
def _installed_versions() -> tuple[tuple[str, str], ...]:
    # Looked up once per process (a few ms each time, for every capture otherwise): a
    # process does not change its own libraries while it runs.
    out = [("python", platform.python_version())]
    for name in _LIBRARIES:
        try:
            out.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            out.append((name, "not installed"))
    return tuple(out)


def stage_record(stage: str, version: str, parameters: dict[str, Any] | None = None) -> dict[str, Any]:
    """One link of the derivation chain: a stage, its ALGORITHM_VERSION and parameters."""
    return {"stage": stage, "algorithm_version": version, "parameters": dict(parameters or {})}


def version_key(source_sha256: str, chain: list[dict[str, Any]]) -> str:
    """Key of a derived output: the input's hash and the chain of stage versions.

    Stable across runs and machines (canonical JSON); any change in a stage's version or
    parameters gives a new key, so outputs made by older stages are never overwritten.
    """
    canonical = json.dumps({"input": source_sha256, "chain": chain}, sort_keys=True, separators=(",", ":"))
    return "v-" + hashlib.sha256(canonical.encode()).hexdigest()[:16]


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def build_provenance(
    *,
    source_sha256: str,
    source_name: str,
    chain: list[dict[str, Any]],
    reader: str | None = None,
    markerset: dict[str, str] | None = None,
    flow_run_id: str | None = None,
    session: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance record written beside (and inside) every derived file."""
    return {
        "provenance_version": PROVENANCE_VERSION,
        "source": {"sha256": source_sha256, "file": source_name, "reader": reader},
        "markerset": markerset,
        "chain": chain,
        "version_key": version_key(source_sha256, chain),
        "software": library_versions(),
        "flow_run_id": flow_run_id,
        "session": session or {},
        "created_utc": utc_now(),
    }


def host_label() -> str:
    """The label of this host as the archive records it: ``$MOCAP_ARCHIVE_HOST_LABEL``,
    else the host name."""
    return os.environ.get(HOST_LABEL_ENV) or socket.gethostname()


def inbox_relative(path: str | Path, inbox: str | Path | None) -> str:
    """``path`` as the archive records it: relative to the inbox root it was delivered
    under (``/`` separators), never a machine's absolute path.

    A path not under ``inbox`` (or with no inbox known) keeps only its file name; a
    relative path is taken from the working directory, as the command line took it.
    """
    given = Path(path)
    if inbox is not None:
        root = Path(inbox)
        for candidate in (Path(os.path.abspath(given)), given.resolve()):
            for base in (root, root.resolve()):
                if candidate.is_relative_to(base):
                    return PurePosixPath(*candidate.relative_to(base).parts).as_posix() or "."
    return given.name or "."


def portable_session(session: dict[str, Any] | None, inbox: str | Path | None) -> dict[str, Any]:
    """A session's fields with its folder and description file (``folder``, ``file``)
    relative to the inbox root (:func:`inbox_relative`)."""
    out = dict(session or {})
    for key in ("folder", "file"):
        if isinstance(out.get(key), str):
            out[key] = inbox_relative(out[key], inbox)
    return out
