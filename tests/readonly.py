"""A real read-only view of a folder, as an archive on a read-only mount is seen.

The tests run as root, for whom permission bits do not stop a write; a read-only bind
mount does. Without the mechanism the test fails (never skips): CI runs as root on a
machine that allows it.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=60)


@contextmanager
def read_only_view(source: Path, mountpoint: Path) -> Iterator[Path]:
    """``source`` seen at ``mountpoint`` through a read-only bind mount."""
    mountpoint.mkdir(parents=True, exist_ok=True)
    bind = _run("mount", "--bind", str(source), str(mountpoint))
    if bind.returncode != 0:
        pytest.fail(f"cannot bind-mount {source} (a read-only mount is needed): {bind.stderr.strip()}",
                    pytrace=False)
    try:
        remount = _run("mount", "-o", "remount,ro,bind", str(mountpoint))
        if remount.returncode != 0:
            pytest.fail(f"cannot remount {mountpoint} read-only: {remount.stderr.strip()}", pytrace=False)
        probe = mountpoint / ".write-probe"
        try:
            probe.write_text("x")
        except OSError:
            pass
        else:
            probe.unlink()
            pytest.fail(f"{mountpoint} is still writable after a read-only remount", pytrace=False)
        yield mountpoint
    finally:
        if _run("umount", str(mountpoint)).returncode != 0:
            _run("umount", "-l", str(mountpoint))
