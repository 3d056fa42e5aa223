"""The console script, run as archive staff run it: a real process, the embedded server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, manifest_entries, shared_c3d_dir

pytestmark = pytest.mark.flow


def run_cli(*args: str, home: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    script = Path(sys.executable).parent / "mocap-archive"
    return subprocess.run([str(script), *args], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)


def test_ingest_json_accounts_for_every_corpus_file(tmp_path):
    proc = run_cli("ingest", str(shared_c3d_dir()), "--archive", str(tmp_path / "arch"), "--json",
                   home=tmp_path / "prefect")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout)
    assert len(results) == len(manifest_entries())
    keys = {"path", "sha256", "status", "capture_id", "reader", "frames", "points", "rate", "errors", "warnings"}
    by_path = {Path(r["path"]).relative_to(shared_c3d_dir()).as_posix(): r for r in results}
    for entry in manifest_entries():
        r = by_path[entry["path"]]
        assert set(r) == keys
        assert r["sha256"] == entry["sha256"]
        assert r["status"] in {"archived", "quarantined"}
        if r["status"] == "quarantined":
            assert r["errors"], r
        else:
            facts = [entry[k] for k in ("ezc3d_1_7_2", "py_c3d_0_6_0") if entry[k].get("ok")]
            assert (r["frames"], r["points"]) in {(f["frames"], f["n_points"]) for f in facts}


def test_ingest_of_a_missing_path_fails_clearly(tmp_path):
    proc = run_cli("ingest", str(tmp_path / "nowhere"), "--archive", str(tmp_path / "arch"), home=tmp_path / "p")
    assert proc.returncode == 2
    assert "no such file or folder" in proc.stderr
