"""A session on a local Dask cluster of real worker processes."""

from __future__ import annotations

import os

import dask
import distributed  # noqa: F401  (registers its settings' defaults with dask.config)
import pytest

from flows.executors import LOCAL_CLUSTER_CONFIG, open_executor
from flows.pipeline import archive_paths
from synthetic.session import write_session

pytestmark = pytest.mark.flow


def test_session_runs_on_dask_worker_processes(prefect_harness, tmp_path):
    session = write_session(tmp_path / "inbox", seed=8, n_trials=2, trial_seconds=3.0, static_seconds=1.5)
    results = archive_paths(paths=[str(session)], archive_root=str(tmp_path / "arch"), dask_workers=2)
    assert [r["status"] for r in results] == ["archived"] * 3
    for r in results:
        assert all(stage["status"] == "done" for stage in r["stages"].values()), r["stages"]
    pids = {r["stages"]["ingest"].get("worker_pid") for r in results}
    assert os.getpid() not in pids and len(pids - {None}) >= 1


def test_a_local_cluster_runs_its_workers_with_rare_housekeeping():
    # The settings reach the worker processes themselves, where the profiler's
    # 10 ms stack sampling would otherwise run beside every capture.
    before = {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG}
    with open_executor(workers=1) as executor:
        seen = {key: executor.submit(dask.config.get, key).result(timeout=120) for key in LOCAL_CLUSTER_CONFIG}
    assert seen == LOCAL_CLUSTER_CONFIG
    assert before != LOCAL_CLUSTER_CONFIG  # Dask's defaults differ: the settings did something
    assert {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG} == before  # this process: as it was
