"""Staging packages nobody owns any more are swept; nothing else is touched."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from archive.store import ORPHAN_GRACE_S, OWNER_FILE, UNOWNED_GRACE_S, ArchiveStore, owner_line

HOST = socket.gethostname()


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _package(store: ArchiveStore, name: str, owner: str | bytes | None, *, age_s: float = 0.0) -> Path:
    folder = store.staging / name
    (folder / "data" / "original").mkdir(parents=True)
    (folder / "data" / "original" / "trial.c3d").write_bytes(b"staged copy")
    if owner is not None:
        owner_path = folder / OWNER_FILE
        owner_path.write_bytes(owner if isinstance(owner, bytes) else owner.encode())
    if age_s:
        then = time.time() - age_s
        for path in (folder, folder / OWNER_FILE):
            if os.path.lexists(path):
                os.utime(path, (then, then), follow_symlinks=False)
    return folder


def test_packages_of_dead_or_unknown_owners_are_swept_and_live_ones_kept(tmp_path):
    store = ArchiveStore(tmp_path / "arch")
    old = ORPHAN_GRACE_S + 60
    dead = _dead_pid()
    swept = {
        "pkg-empty-owner": _package(store, "pkg-empty-owner", "", age_s=old),
        "pkg-blank-owner": _package(store, "pkg-blank-owner", " \n", age_s=old),
        "pkg-garbled-owner": _package(store, "pkg-garbled-owner", b"\xff\xfe not an owner line", age_s=old),
        "pkg-no-pid": _package(store, "pkg-no-pid", f"{HOST} not-a-pid\n", age_s=old),
        "pkg-dead-owner": _package(store, "pkg-dead-owner", f"{HOST} {dead}\n"),
        "pkg-dead-owner-new-format": _package(store, "pkg-dead-owner-new-format", f"{HOST} {dead} 12345\n"),
        # Our own pid, but a start time that is not ours: the writer is gone and its
        # pid was given to a later process.
        "pkg-reused-pid": _package(store, "pkg-reused-pid", f"{HOST} {os.getpid()} 1\n"),
        "pkg-no-owner-file": _package(store, "pkg-no-owner-file", None, age_s=UNOWNED_GRACE_S + 60),
    }
    unreadable = _package(store, "pkg-owner-is-a-folder", None, age_s=old)
    (unreadable / OWNER_FILE).mkdir()
    for path in (unreadable / OWNER_FILE, unreadable):
        os.utime(path, (time.time() - old,) * 2)
    swept["pkg-owner-is-a-folder"] = unreadable

    kept = {
        "pkg-live-owner": _package(store, "pkg-live-owner", owner_line()),
        "pkg-live-owner-old-format": _package(store, "pkg-live-owner-old-format", f"{HOST} {os.getpid()}\n"),
        "pkg-other-host": _package(store, "pkg-other-host", f"another-{HOST} {dead}\n"),
        # Being written: a writer fills its owner file right after making the folder,
        # and takes it out for a while when it makes the bag.
        "pkg-empty-owner-just-made": _package(store, "pkg-empty-owner-just-made", ""),
        "pkg-no-owner-file-recent": _package(store, "pkg-no-owner-file-recent", None, age_s=old),
        # Other kinds of staging work have their own recovery.
        "requeue-0123": _package(store, "requeue-0123", "", age_s=UNOWNED_GRACE_S + 60),
        "upd-abcd": _package(store, "upd-abcd", None, age_s=UNOWNED_GRACE_S + 60),
        "reprocess-abcd": _package(store, "reprocess-abcd", "", age_s=UNOWNED_GRACE_S + 60),
    }
    removed = store.sweep_staging()
    assert sorted(removed) == sorted(swept)
    for folder in swept.values():
        assert not os.path.lexists(folder), folder
    for folder in kept.values():
        assert (folder / "data" / "original" / "trial.c3d").read_bytes() == b"staged copy", folder
    # A second sweep finds nothing more to do.
    assert store.sweep_staging() == []


def test_a_stage_original_owner_file_is_complete_and_kept_by_the_sweep(tmp_path):
    store = ArchiveStore(tmp_path / "arch")
    source = tmp_path / "in" / "trial.c3d"
    source.parent.mkdir()
    source.write_bytes(b"some capture")
    staged = store.stage_original(source)
    host, pid, started = (staged.staging_dir / OWNER_FILE).read_text().split()
    assert (host, int(pid)) == (HOST, os.getpid()) and started.isdigit()
    assert not list(staged.staging_dir.glob(f"{OWNER_FILE}*.tmp"))
    assert store.sweep_staging(now=time.time() + UNOWNED_GRACE_S + 60) == []
    assert staged.original.read_bytes() == b"some capture"


def test_the_sweep_never_reaches_outside_staging(tmp_path):
    store = ArchiveStore(tmp_path / "arch")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.c3d").write_bytes(b"not the archive's")
    fifo = tmp_path / "a-fifo"
    os.mkfifo(fifo)
    old = ORPHAN_GRACE_S + 60

    # A link named like a package, to a folder elsewhere: left alone, as is its target.
    (store.staging / "pkg-link-out").symlink_to(outside, target_is_directory=True)
    # A package holding links out: the package goes, what the links name stays.
    holder = _package(store, "pkg-holds-links", "", age_s=old)
    (holder / "data" / "link-to-folder").symlink_to(outside, target_is_directory=True)
    (holder / "data" / "link-to-file").symlink_to(outside / "precious.c3d")
    # An owner file that is a link to a FIFO would block a plain read forever.
    fifo_owner = _package(store, "pkg-owner-links-to-fifo", None, age_s=old)
    (fifo_owner / OWNER_FILE).symlink_to(fifo)
    os.utime(fifo_owner / OWNER_FILE, (time.time() - old,) * 2, follow_symlinks=False)
    os.utime(fifo_owner, (time.time() - old,) * 2)
    # A plain file named like a package is not a package.
    (store.staging / "pkg-a-file").write_bytes(b"x")
    # The rest of the archive is not staging.
    captured = store.captures / "pkg-not-in-staging"
    captured.mkdir()
    (captured / OWNER_FILE).write_text("")

    removed = store.sweep_staging()
    assert sorted(removed) == ["pkg-holds-links", "pkg-owner-links-to-fifo"]
    assert (outside / "precious.c3d").read_bytes() == b"not the archive's"
    assert (store.staging / "pkg-link-out").is_symlink()
    assert (store.staging / "pkg-a-file").read_bytes() == b"x"
    assert captured.is_dir() and fifo.exists()
