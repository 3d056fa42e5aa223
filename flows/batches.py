"""A batch of work on disk: its inputs, its results, and the queue that orders it.

A run's work is written to a run folder under the archive, ``runs/<run_name>/``, and
passed to the flow by that folder's path, so no flow parameter or task result grows
with the batch (3,000 or 30,000 files):

    runs/<run_name>/inputs.jsonl    one unit of work per line (a capture to archive, or
                                    a re-processing plan), in the order given
    runs/<run_name>/results.jsonl   one result per line, appended as each unit ends
    runs/<run_name>/summary.json    counts and timings, written when the run ends

A unit may name another it must follow (``after``: a dynamic trial follows its
session's static trial, whose calibration it uses). :class:`WorkQueue` reads the
inputs lazily and hands out units whose predecessor is done, so workers never wait
for another session's static trial. Nothing here imports Prefect.
"""

from __future__ import annotations

import heapq
import itertools
import json
import os
import uuid
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from flows.ingest import discover_c3d_files, group_by_session

RUNS_DIR = "runs"
INPUTS = "inputs.jsonl"
RESULTS = "results.jsonl"
SUMMARY = "summary.json"


def new_run_folder(archive_root: str | Path, kind: str) -> Path:
    """A new, empty ``runs/<utc time>-<kind>-<random>`` folder under the archive."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    folder = Path(archive_root).resolve() / RUNS_DIR / f"{stamp}-{kind}-{uuid.uuid4().hex[:8]}"
    folder.mkdir(parents=True)
    return folder


def _write_lines(path: Path, rows: Iterator[dict[str, Any]]) -> int:
    n = 0
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as out:
        for row in rows:
            out.write(json.dumps(row, sort_keys=True, default=str) + "\n")
            n += 1
    os.replace(tmp, path)
    return n


def read_lines(path: Path) -> Iterator[dict[str, Any]]:
    """The rows of a JSON-lines file, one at a time (a torn last line is skipped)."""
    if not path.is_file():
        return
    with path.open() as lines:
        for line in lines:
            if line.endswith("\n"):
                yield json.loads(line)


def _size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:  # gone or unreadable: its unit will say so when it runs
        return 0


def ingest_units(paths: list[str | Path]) -> Iterator[dict[str, Any]]:
    """The captures under ``paths`` as units of work, each session's static trial
    ahead of its dynamic trials, which follow it (``after``)."""
    roots, refused = discover_c3d_files(paths)
    files = list(roots)
    index = 0
    for entry in refused:
        # Recorded as a result of the run, never copied: the unit only says why.
        yield {"index": index, "key": f"file:{index}", "path": entry["path"], "refused": entry["reason"],
               "inbox": entry["root"], "session": {"kind": "loose"}, "role": "loose",
               "session_id": "refused", "bytes": 0}
        index += 1
    for group in group_by_session(files, [Path(p) for p in paths]):
        static = group["static"]
        # The real folder, not the session's displayable one: two folders must never share a key.
        session_key = f"session:{group['session_id']}:{group['folder']}"
        common = {"session": group["session"], "session_id": group["session_id"]}
        if group["warnings"]:
            common["session_warnings"] = group["warnings"]
        if static is not None:
            yield {"index": index, "key": session_key, "path": static, **common, "role": "static", "leads": True,
                   "bytes": _size(static), "inbox": roots[Path(static)]}
            index += 1
        for path in group["files"]:
            if path == static:
                continue
            unit = {"index": index, "key": f"file:{index}", "path": path, **common,
                    "role": "dynamic" if static else "loose", "bytes": _size(path), "inbox": roots[Path(path)]}
            if static is not None:
                unit["after"] = session_key
            yield unit
            index += 1


def write_inputs(folder: Path, units: Iterator[dict[str, Any]]) -> int:
    """Write the units of a batch to ``folder/inputs.jsonl``; returns how many."""
    return _write_lines(folder / INPUTS, units)


def plan_batch(archive_root: str | Path, kind: str, units: Iterator[dict[str, Any]]) -> tuple[Path | None, int]:
    """Write ``units`` to a new run folder of ``kind``; (folder, count). No folder is
    made when there are none, so a command with nothing to do leaves no trace."""
    units = iter(units)
    first = next(units, None)
    if first is None:
        return None, 0
    folder = new_run_folder(archive_root, kind)
    return folder, write_inputs(folder, itertools.chain([first], units))


def plan_ingest(paths: list[str], archive_root: str | Path) -> tuple[Path | None, int]:
    """The batch of captures under ``paths`` in a new run folder; (folder, count)."""
    return plan_batch(archive_root, "ingest", ingest_units(paths))


class ResultLog:
    """Appends each result to ``results.jsonl`` as it comes (flushed, so a killed run
    keeps what it finished) and counts statuses."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / RESULTS
        self.counts: dict[str, int] = {}
        self._out = self.path.open("a")

    def append(self, result: dict[str, Any]) -> None:
        self._out.write(json.dumps(result, sort_keys=True, default=str) + "\n")
        self._out.flush()
        status = str(result.get("status"))
        self.counts[status] = self.counts.get(status, 0) + 1

    def close(self) -> None:
        self._out.close()


def read_results(folder: str | Path) -> list[dict[str, Any]]:
    """A run's results in the order of its inputs."""
    return sorted(read_lines(Path(folder) / RESULTS), key=lambda r: r.get("index", 0))


class WorkQueue:
    """Units of a batch, each released only once the unit it follows is done.

    ``release(unit, result_of_predecessor)`` fills in what a unit takes from the unit
    it follows (a static trial's calibration). Units are read lazily from the inputs,
    at most ``lookahead`` ahead, so memory holds what is ready or parked, not the
    whole batch. Among ready units, those that others follow go first (they unlock
    work), then the largest (``bytes``, a proxy for its duration): long trials first
    leaves short ones to fill the workers at the end, instead of one long trial
    running alone while the other workers idle.
    """

    def __init__(self, units: Iterator[dict[str, Any]],
                 release: Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]], lookahead: int = 256) -> None:
        self._units = iter(units)
        self._release = release
        self._lookahead = lookahead
        self._ready: list[tuple[tuple[int, int, int], dict[str, Any]]] = []
        self._parked: dict[str, list[dict[str, Any]]] = {}
        self._finished: dict[str, dict[str, Any]] = {}
        self._exhausted = False

    def _make_ready(self, unit: dict[str, Any]) -> None:
        key = (0 if unit.get("leads") else 1, -int(unit.get("bytes") or 0), int(unit.get("index", 0)))
        heapq.heappush(self._ready, (key, unit))

    def _read_one(self) -> bool:
        try:
            unit = next(self._units)
        except StopIteration:
            self._exhausted = True
            return False
        after = unit.get("after")
        if after is None:
            self._make_ready(unit)
        elif after in self._finished:
            self._make_ready(self._release(unit, self._finished[after]))
        else:
            self._parked.setdefault(after, []).append(unit)
        return True

    def next_ready(self) -> dict[str, Any] | None:
        """The next unit that can run now, or None (none ready yet, or none left)."""
        while not self._exhausted and (not self._ready or len(self._ready) < self._lookahead):
            self._read_one()
        return heapq.heappop(self._ready)[1] if self._ready else None

    def done(self, unit: dict[str, Any], result: dict[str, Any]) -> None:
        """Record a finished unit; the units that follow it become ready."""
        key = unit["key"]
        if unit.get("leads"):
            # Kept for followers not read yet; a batch of loose files keeps nothing.
            self._finished[key] = result
        for follower in self._parked.pop(key, []):
            self._make_ready(self._release(follower, result))

    def release_orphans(self) -> int:
        """Make ready the parked units whose predecessor is not in the batch (never
        expected; they then run as if it had failed). Returns how many."""
        orphans = [u for units in self._parked.values() for u in units]
        self._parked.clear()
        for unit in orphans:
            self._make_ready(self._release(unit, {}))
        return len(orphans)

    @property
    def empty(self) -> bool:
        return self._exhausted and not self._ready and not self._parked
