"""The work queue of a batch: order, dependencies, bounded reading; the batch on disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flows import batches


def _release(unit: dict, prior: dict) -> dict:
    return {**unit, "released_by": prior.get("key")}


def _session(name: str, start: int, sizes: list[int]) -> list[dict]:
    """A static (size 10) and dynamics of the given sizes, the dynamics following it."""
    units = [{"index": start, "key": f"s:{name}", "leads": True, "bytes": 10, "name": f"{name}-static"}]
    for i, size in enumerate(sizes, 1):
        units.append({"index": start + i, "key": f"f:{name}{i}", "after": f"s:{name}", "bytes": size,
                      "name": f"{name}-{i}"})
    return units


def _drain(queue: batches.WorkQueue, slots: int) -> list[str]:
    """Run the queue as a pool of ``slots`` that finishes units in the order started."""
    started, running = [], []
    while True:
        while len(running) < slots and (unit := queue.next_ready()) is not None:
            started.append(unit["name"])
            running.append(unit)
        if not running:
            return started
        done = running.pop(0)
        queue.done(done, {"key": done["key"]})


def test_statics_go_first_and_release_only_their_own_trials():
    units = _session("a", 0, [5, 50]) + _session("b", 3, [40, 7]) + [
        {"index": 6, "key": "f:loose", "bytes": 1000, "name": "loose"}]
    queue = batches.WorkQueue(iter(units), _release)
    first = [queue.next_ready()["name"] for _ in range(3)]
    # Statics unlock work, so they lead; then the largest ready unit.
    assert first == ["a-static", "b-static", "loose"]
    assert queue.next_ready() is None  # the dynamics wait for their statics
    queue.done(units[3], {"key": "s:b"})
    released = [queue.next_ready() for _ in range(2)]
    assert [u["name"] for u in released] == ["b-1", "b-2"]  # largest first
    assert {u["released_by"] for u in released} == {"s:b"}
    assert queue.next_ready() is None and not queue.empty
    queue.done(units[0], {"key": "s:a"})
    assert [queue.next_ready()["name"] for _ in range(2)] == ["a-2", "a-1"]
    assert queue.next_ready() is None and queue.empty


def test_every_unit_runs_once_after_its_predecessor_over_random_batches():
    rng = np.random.default_rng(20261218)
    for _ in range(50):
        units, index = [], 0
        for s in range(int(rng.integers(1, 6))):
            sizes = [int(x) for x in rng.integers(1, 100, size=int(rng.integers(0, 5)))]
            units += _session(f"s{s}", index, sizes)
            index = len(units)
        for _ in range(int(rng.integers(0, 5))):
            units.append({"index": index, "key": f"l:{index}", "bytes": int(rng.integers(1, 100)),
                          "name": f"loose{index}"})
            index += 1
        order = _drain(batches.WorkQueue(iter(units), _release, lookahead=int(rng.integers(1, 8))),
                       slots=int(rng.integers(1, 4)))
        assert sorted(order) == sorted(u["name"] for u in units)
        for u in units:
            if u.get("after"):
                static = u["after"].split(":")[1] + "-static"
                assert order.index(static) < order.index(u["name"])


def test_the_queue_reads_a_batch_of_loose_files_lazily_and_keeps_no_results():
    read = []

    def units():
        for i in range(100_000):
            read.append(i)
            yield {"index": i, "key": f"l:{i}", "bytes": 1, "name": str(i)}

    queue = batches.WorkQueue(units(), _release, lookahead=16)
    for _ in range(40):
        unit = queue.next_ready()
        queue.done(unit, {"key": unit["key"], "big": "x" * 1000})
    assert len(read) <= 40 + 16
    assert queue._finished == {}  # only a unit others follow keeps its result


def test_an_orphan_runs_as_if_its_predecessor_had_failed():
    units = [{"index": 0, "key": "f:1", "after": "s:gone", "bytes": 1, "name": "orphan"}]
    queue = batches.WorkQueue(iter(units), _release)
    assert queue.next_ready() is None
    assert queue.release_orphans() == 1
    unit = queue.next_ready()
    assert unit["name"] == "orphan" and unit["released_by"] is None


def test_a_batch_on_disk_lists_each_session_static_first(tmp_path: Path):
    from synthetic.session import write_session

    inbox = tmp_path / "inbox"
    session = write_session(inbox, seed=4, n_trials=2, trial_seconds=1.0, static_seconds=0.5)
    (inbox / "loose").mkdir()
    (inbox / "loose" / "x.c3d").write_bytes((session / next(session.glob("*trial01.c3d")).name).read_bytes())
    folder = batches.new_run_folder(tmp_path / "arch", "ingest")
    assert batches.write_inputs(folder, batches.ingest_units([str(inbox)])) == 4
    rows = [json.loads(line) for line in (folder / batches.INPUTS).read_text().splitlines()]
    assert [r["index"] for r in rows] == [0, 1, 2, 3]
    static = next(r for r in rows if r["role"] == "static")
    assert static["leads"] and "static" in Path(static["path"]).name
    assert all(r["after"] == static["key"] for r in rows if r["role"] == "dynamic")
    assert [r["role"] for r in rows].count("dynamic") == 2 and [r["role"] for r in rows].count("loose") == 1
    assert all(r["bytes"] == Path(r["path"]).stat().st_size for r in rows)


def test_the_run_digest_names_only_a_capture_with_samples_still_missing():
    from flows.pipeline import RunDigest

    def result(path: str, before: int, after: int) -> dict:
        gapfill = {"status": "done", "seconds": 0.1, "note": f"{before - after} of {before} missing samples filled",
                   "summary": {"missing_before": before, "missing_after": after}}
        return {"status": "archived", "path": path, "stages": {"gapfill": gapfill}}

    digest = RunDigest()
    digest.add(result("all_filled.c3d", 5, 0))
    digest.add(result("nothing_missing.c3d", 0, 0))
    assert digest.worst_gap is None
    digest.add(result("some_left.c3d", 9, 4))
    digest.add(result("fewer_left.c3d", 9, 1))
    assert digest.worst_gap == (4, "some_left.c3d", "5 of 9 missing samples filled")
