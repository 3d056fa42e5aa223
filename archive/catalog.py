"""The archive catalog: Parquet tables indexing the bags, queried with DuckDB.

Also the archive-wide writer lock that every writer of one archive root takes.
"""

from __future__ import annotations

import fcntl
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".archive.lock"

# Per-thread lock state, keyed by archive root: (fd, depth, mode). A thread that
# already holds the lock re-enters without blocking on itself, because flock locks
# belong to the open file and a second open in the same thread would deadlock.
_held = threading.local()


@contextmanager
def archive_lock(root: str | Path, *, shared: bool = False) -> Iterator[None]:
    """Hold the archive's lock (``<root>/.archive.lock``) for the ``with`` block.

    Writers take it exclusive (the default); readers that need a consistent view take
    it ``shared``. Processes and threads are serialised (``fcntl.flock`` on a file of
    its own per holder). Re-entrant within one thread; asking for exclusive while
    holding shared raises ``RuntimeError`` (an upgrade would not be atomic).
    """
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    table: dict[Path, list] = getattr(_held, "table", None) or {}
    _held.table = table
    entry = table.get(root)
    if entry is not None:
        if entry[2] == "shared" and not shared:
            raise RuntimeError(f"cannot upgrade a shared archive lock on {root} to exclusive")
        entry[1] += 1
        try:
            yield
        finally:
            entry[1] -= 1
        return
    fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        table[root] = [fd, 1, "shared" if shared else "exclusive"]
        try:
            yield
        finally:
            del table[root]
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
