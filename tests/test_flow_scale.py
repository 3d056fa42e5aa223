"""A batch on several workers: one API, byte-identical output, an existing scheduler."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flows.pipeline import archive_paths
from synthetic.session import write_session
from tests.conftest import REPO

pytestmark = pytest.mark.flow

# Per-run fields of provenance.json: when and by which run and process, not what.
RUN_FIELDS = ("created_utc", "flow_run_id")
STAGE_RUN_FIELDS = ("seconds", "worker_pid", "worker_host")


@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("inbox")
    for seed in (31, 32):
        write_session(root, seed=seed, n_trials=2, trial_seconds=3.0, static_seconds=1.5)
    return root


def _derived_digests(results: list[dict]) -> dict[str, str]:
    digests = {}
    for r in results:
        assert r["status"] == "archived", r
        for path in sorted(Path(r["derived_dir"]).iterdir()):
            data = path.read_bytes()
            if path.name == "provenance.json":
                provenance = json.loads(data)
                for key in RUN_FIELDS:
                    assert provenance.pop(key, None) is not None, key
                for stage in provenance["stages"].values():
                    for key in STAGE_RUN_FIELDS:
                        stage.pop(key, None)
                data = json.dumps(provenance, sort_keys=True).encode()
            digests[f"{r['capture_id']}/{path.name}"] = hashlib.sha256(data).hexdigest()
    return digests


@pytest.fixture(scope="module")
def sequential(prefect_harness, inbox, tmp_path_factory):
    return archive_paths(paths=[str(inbox)], archive_root=str(tmp_path_factory.mktemp("seq")))


def test_parallel_and_sequential_runs_write_identical_derived_files(prefect_harness, inbox, sequential, tmp_path):
    parallel = archive_paths(paths=[str(inbox)], archive_root=str(tmp_path / "par"), dask_workers=2)
    assert [r["path"] for r in parallel] == [r["path"] for r in sequential]
    seq, par = _derived_digests(sequential), _derived_digests(parallel)
    assert len(seq) >= 6 * 15  # every file of six captures: tables, exports, carriers, page
    assert par == seq
    parent = os.getpid()
    pids = {r["worker"]["pid"] for r in parallel}
    assert parent not in pids and len(pids) == 2, pids
    assert {r["worker"]["pid"] for r in sequential} == {parent}


def test_each_session_static_goes_first_and_calibrates_its_own_dynamics(sequential):
    by_session: dict[str, list[dict]] = {}
    for r in sequential:
        by_session.setdefault(Path(r["path"]).parent.name, []).append(r)
    assert len(by_session) == 2
    for results in by_session.values():
        static = next(r for r in results if "static" in Path(r["path"]).name)
        for r in results:
            if r is static:
                continue
            record = json.loads((Path(r["package"]) / "capture.json").read_text())
            assert record["static_capture_id"] == static["capture_id"]
            assert r["stages"]["skeleton"]["summary"]["calibrated_on"] == "static trial"


def test_a_run_on_an_existing_scheduler_uses_its_workers_and_never_starts_a_server(prefect_harness, inbox,
                                                                                  sequential, tmp_path):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        worker_pids = set(client.run(os.getpid).values())
        results = archive_paths(paths=[str(inbox)], archive_root=str(tmp_path / "arch"),
                                dask_address=cluster.scheduler_address)
        # The workers ran Prefect-free units: no server module was ever imported there.
        imported = client.run(lambda: sorted(m for m in sys.modules if m.startswith("prefect.server")))
    assert all(modules == [] for modules in imported.values()), imported
    assert {r["worker"]["pid"] for r in results} == worker_pids
    assert _derived_digests(results) == _derived_digests(sequential)


def _cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    script = Path(sys.executable).parent / "mocap-archive"
    return subprocess.run([str(script), *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)


def test_a_two_worker_cli_run_reports_to_the_one_configured_api(prefect_harness, inbox, tmp_path):
    from prefect import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterName,
        LogFilter,
        LogFilterFlowRunId,
        TaskRunFilter,
    )
    from prefect.settings import PREFECT_API_URL

    api = PREFECT_API_URL.value()
    env = dict(os.environ, PREFECT_API_URL=api, PREFECT_HOME=str(tmp_path / "home"))
    done = _cli(["ingest", str(inbox), "--archive", str(tmp_path / "arch"), "--dask-workers", "2", "--json"], env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Starting temporary server" not in done.stderr
    results = json.loads(done.stdout)
    assert [r["status"] for r in results] == ["archived"] * 6
    (run,) = list((tmp_path / "arch" / "runs").iterdir())
    with get_client(sync_client=True) as client:
        flow_runs = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(name=FlowRunFilterName(any_=[f"batch-{run.name}"])))
        assert len(flow_runs) == 1 and flow_runs[0].state.is_completed()
        # The batch's flow parameters are a folder, not the files: they do not grow with it.
        assert len(json.dumps(flow_runs[0].parameters)) < 1000
        task_runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": [flow_runs[0].id]}),
                                          task_run_filter=TaskRunFilter())
        logs = client.read_logs(LogFilter(flow_run_id=LogFilterFlowRunId(any_=[flow_runs[0].id])))
    # Task runs are lanes of captures, each named by its first; every capture has its line.
    names = {Path(r["path"]).name for r in results}
    assert 1 <= len(task_runs) < len(results)
    assert all(t.name.startswith("captures-from-") and t.name[len("captures-from-"):] in names for t in task_runs)
    assert all(t.state.is_completed() for t in task_runs)
    lines = [log.message for log in logs if log.task_run_id is not None]
    assert sorted(m.split(":")[0] for m in lines if ": archived (" in m) == sorted(names)


def test_without_an_api_the_cli_starts_exactly_one_server_for_a_two_worker_run(inbox, tmp_path):
    env = dict(os.environ, PREFECT_HOME=str(tmp_path / "home"), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    session = next(p for p in inbox.iterdir() if p.is_dir())
    done = _cli(["ingest", str(session), "--archive", str(tmp_path / "arch"), "--dask-workers", "2", "--json"], env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert [r["status"] for r in json.loads(done.stdout)] == ["archived"] * 3
    assert done.stderr.count("Starting temporary server") == 1, done.stderr[-3000:]


@pytest.mark.parametrize("args", [["ingest", "{empty}", "--archive", "{arch}"],
                                  ["reprocess", "--archive", "{arch}", "--dry-run"],
                                  ["reprocess", "--archive", "{arch}"]])
def test_commands_with_nothing_to_run_answer_without_prefect(args, tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "arch" / "captures").mkdir(parents=True)
    argv = [a.format(empty=tmp_path / "empty", arch=tmp_path / "arch") for a in args]
    code = ("import sys, flows.cli\n"
            f"rc = flows.cli.main({argv!r})\n"
            "assert not [m for m in sys.modules if m == 'prefect' or m.startswith('prefect.')], 'prefect imported'\n"
            "sys.exit(rc)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
