"""Captures run in lanes, each a Prefect task run of a few captures: what one lane
takes, and what is left when a lane's task run breaks."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import pytest

from flows import batches, pipeline
from flows.executors import Executor
from tests.c3d_files import body_like, write_c3d

pytestmark = pytest.mark.flow


def _loose_inbox(folder: Path, n: int) -> Path:
    folder.mkdir()
    for i in range(n):
        write_c3d(folder / f"t{i}.c3d", body_like(n_frames=30, seed=40 + i), list("ABCDEF"))
    return folder


def _ingest(inbox: Path, archive: Path) -> tuple[Path, dict]:
    folder, count = batches.plan_ingest([str(inbox)], archive)
    assert count == len(list(inbox.glob("*.c3d")))
    return folder, pipeline.archive_batch(run_folder=str(folder), archive_root=str(archive), run_name=folder.name)


def _task_runs(flow_run_id: str) -> list:
    from prefect import get_client
    from prefect.client.schemas.filters import FlowRunFilter, TaskRunFilter

    with get_client(sync_client=True) as client:
        return client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": [flow_run_id]}),
                                     task_run_filter=TaskRunFilter())


def test_a_lane_takes_at_most_its_share_of_captures(prefect_harness, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "CAPTURES_PER_TASK_RUN", 2)
    _folder, summary = _ingest(_loose_inbox(tmp_path / "inbox", 5), tmp_path / "archive")
    assert summary["counts"] == {"archived": 5}
    task_runs = _task_runs(summary["flow_run_id"])
    # One capture at a time in this process: lanes of 2, 2 and 1.
    assert len(task_runs) == 3
    firsts = sorted(t.name.removeprefix("captures-from-") for t in task_runs)
    assert set(firsts) <= {f"t{i}.c3d" for i in range(5)} and len(set(firsts)) == 3
    assert all(t.state.is_completed() for t in task_runs)


def test_a_lane_whose_task_run_breaks_leaves_its_capture_failed_and_kept(prefect_harness, tmp_path, monkeypatch):
    real = pipeline._LaneRun.run_lane

    def breaks_on_t1(self, lane, first, logger, log_result):
        if Path(first["path"]).name == "t1.c3d":
            raise RuntimeError("the task run broke before its body")
        return real(self, lane, first, logger, log_result)

    monkeypatch.setattr(pipeline._LaneRun, "run_lane", breaks_on_t1)
    monkeypatch.setattr(pipeline, "CAPTURES_PER_TASK_RUN", 1)
    inbox = _loose_inbox(tmp_path / "inbox", 3)
    folder, summary = _ingest(inbox, tmp_path / "archive")
    results = {Path(r["path"]).name: r for r in batches.read_results(folder)}
    assert summary["units"] == 3 and summary["counts"] == {"archived": 2, "failed": 1}
    assert results["t1.c3d"]["status"] == "failed"
    assert "internal error: RuntimeError: the task run broke" in results["t1.c3d"]["errors"][0]
    assert (inbox / "t1.c3d").is_file()  # the original is where it was delivered
    assert {results[f"t{i}.c3d"]["status"] for i in (0, 2)} == {"archived"}


def test_each_worker_slot_has_a_capture_waiting_behind_the_one_it_runs(prefect_harness, tmp_path, monkeypatch):
    """Two slots: four captures in flight, never more, so no slot waits for a hand-over."""
    in_flight, most = [0], [0]
    changed = threading.Condition()
    all_lanes_up = threading.Event()
    pool = ThreadPoolExecutor(max_workers=1)  # the units themselves run one at a time

    def submit(fn, *args):
        with changed:
            in_flight[0] += 1
            most[0] = max(most[0], in_flight[0])
            if in_flight[0] == pipeline.UNITS_PER_SLOT * 2:
                all_lanes_up.set()

        def run():
            # The first unit waits until every lane has handed in one; after 30 s the
            # rest go on at once, and the count below tells.
            if not all_lanes_up.wait(timeout=30):
                all_lanes_up.set()
            try:
                return fn(*args)
            finally:
                with changed:
                    in_flight[0] -= 1
        return pool.submit(run)

    @contextmanager
    def two_slots(workers=0, address=None):
        yield Executor("local-dask", 2, submit, "two slots of a test")

    monkeypatch.setattr(pipeline, "open_executor", two_slots)
    _folder, summary = _ingest(_loose_inbox(tmp_path / "inbox", 6), tmp_path / "archive")
    pool.shutdown()
    assert summary["counts"] == {"archived": 6}
    assert most[0] == pipeline.UNITS_PER_SLOT * 2 == 4
