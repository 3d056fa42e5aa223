"""Interrupted and concurrent runs: nothing half-written, nothing archived twice."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from archive.bagging import is_valid_bag
from archive.store import latest_version_key
from flows import stages
from flows.pipeline import archive_paths
from synthetic.session import write_session
from tests.conftest import REPO

pytestmark = pytest.mark.flow


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("inbox"), seed=5, n_trials=3, trial_seconds=4.0,
                         static_seconds=2.0)


def _cli(args: list[str], home: Path) -> subprocess.Popen:
    env = dict(os.environ, PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    script = Path(sys.executable).parent / "mocap-archive"
    return subprocess.Popen([str(script), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=REPO, start_new_session=True)


def _packages_are_whole(archive: Path) -> list[str]:
    ids = []
    for package in (archive / "captures").iterdir():
        record = json.loads((package / "capture.json").read_text())
        assert (package / record["original"]).is_file()
        assert (package / "data" / "derived" / latest_version_key(record) / "provenance.json").is_file()
        assert is_valid_bag(package)
        ids.append(package.name)
    return ids


def test_a_task_raising_keeps_the_original_and_the_rerun_finishes(prefect_harness, session_dir, tmp_path,
                                                                  monkeypatch):
    real = stages.run_motion

    def breaks_on_trial02(work, markerset, parameters):
        if "trial02" in (work / "capture.json").read_text():
            raise RuntimeError("simulated failure on our side")
        return real(work, markerset, parameters)

    monkeypatch.setattr(stages, "run_motion", breaks_on_trial02)
    archive = tmp_path / "arch"
    first = archive_paths(paths=[str(session_dir)], archive_root=str(archive))
    statuses = {Path(r["path"]).stem.rsplit("_", 1)[-1]: r["status"] for r in first}
    assert statuses == {"static": "archived", "trial01": "archived", "trial02": "failed", "trial03": "archived"}
    failed = next(r for r in first if r["status"] == "failed")
    assert "simulated failure" in failed["errors"][0]
    assert (archive / "failed" / failed["sha256"] / "report.json").is_file()
    monkeypatch.setattr(stages, "run_motion", real)
    second = archive_paths(paths=[str(session_dir)], archive_root=str(archive))
    again = {Path(r["path"]).stem.rsplit("_", 1)[-1]: r["status"] for r in second}
    assert again == {"static": "duplicate", "trial01": "duplicate", "trial02": "archived", "trial03": "duplicate"}
    assert not (archive / "failed" / failed["sha256"]).exists()
    assert len(_packages_are_whole(archive)) == 4


def test_a_killed_run_leaves_no_partial_package_and_the_rerun_finishes(session_dir, tmp_path):
    archive = tmp_path / "arch"
    proc = _cli(["ingest", str(session_dir), "--archive", str(archive), "--json"], tmp_path / "p1")
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if (archive / "captures").is_dir() and any((archive / "captures").iterdir()):
            break
        time.sleep(0.02)
    if proc.poll() is not None:
        pytest.fail(f"the run ended before it could be interrupted: {proc.stderr.read()[-3000:]}")
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    archived_before = _packages_are_whole(archive)
    assert 1 <= len(archived_before) < 4
    rerun = _cli(["ingest", str(session_dir), "--archive", str(archive), "--json"], tmp_path / "p2")
    out, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err[-3000:]
    results = json.loads(out)
    assert sum(r["status"] == "duplicate" for r in results) == len(archived_before)
    assert sum(r["status"] == "archived" for r in results) == 4 - len(archived_before)
    assert sorted(_packages_are_whole(archive)) == sorted({r["capture_id"] for r in results})
    assert not any((archive / ".staging").iterdir())


def test_two_ingests_at_once_archive_each_capture_once(session_dir, tmp_path):
    archive = tmp_path / "arch"
    procs = [_cli(["ingest", str(session_dir), "--archive", str(archive), "--json"], tmp_path / f"p{i}")
             for i in range(2)]
    outputs = []
    for proc in procs:
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        outputs.append(json.loads(out))
    by_sha: dict[str, list[str]] = {}
    for results in outputs:
        for r in results:
            by_sha.setdefault(r["sha256"], []).append(r["status"])
    assert len(by_sha) == 4
    for statuses in by_sha.values():
        assert sorted(statuses) == ["archived", "duplicate"], by_sha
    assert len(_packages_are_whole(archive)) == 4
