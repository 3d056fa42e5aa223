"""Progress of a long run, shown on stderr by the CLI while the flow works.

Tasks running in this process (Prefect's default thread pool) report each finished
capture here; the CLI draws a bar from it. Runs on other processes (Dask workers)
report through Prefect's logs instead.
"""

from __future__ import annotations

import sys
import threading
from collections import Counter
from typing import TextIO

_lock = threading.Lock()
_done: Counter[str] = Counter()


def capture_finished(status: str) -> None:
    with _lock:
        _done[status] += 1


def snapshot() -> Counter[str]:
    with _lock:
        return Counter(_done)


def reset() -> None:
    with _lock:
        _done.clear()


def format_bar(done: Counter[str], total: int, width: int = 30) -> str:
    """``[#####-----] 5/10 files (4 archived, 1 quarantined)``."""
    n = sum(done.values())
    filled = round(width * n / total) if total else width
    parts = ", ".join(f"{v} {k}" for k, v in sorted(done.items()))
    return f"[{'#' * filled}{'-' * (width - filled)}] {n}/{total} files" + (f" ({parts})" if parts else "")


class ProgressBar:
    """Redraws the bar every ``interval`` seconds in a thread until stopped."""

    def __init__(self, total: int, out: TextIO = sys.stderr, interval: float = 0.5) -> None:
        self.total, self.out, self.interval = total, out, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._tty = out.isatty()
        self._last = ""

    def _draw(self) -> None:
        line = format_bar(snapshot(), self.total)
        if line == self._last:
            return
        self._last = line
        # On a terminal the bar is redrawn in place; in a log file one line per change.
        self.out.write(("\r" + line) if self._tty else (line + "\n"))
        self.out.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._draw()

    def __enter__(self) -> ProgressBar:
        reset()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._draw()
        if self._tty:
            self.out.write("\n")
