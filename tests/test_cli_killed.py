"""A CLI ingest killed outright (SIGKILL) leaves no process of its own behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from synthetic.session import write_session
from tests.conftest import REPO

pytestmark = pytest.mark.flow

TAG = "MOCAP_ARCHIVE_TEST_TAG"


def _tagged(tag: str) -> list[int]:
    """Processes whose environment carries ``tag``: the CLI and everything it started."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue  # gone meanwhile, or not ours to read
        if f"{TAG}={tag}".encode() in environ.split(b"\0"):
            found.append(int(entry.name))
    return found


def _describe(pids: list[int]) -> str:
    lines = []
    for pid in pids:
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")[:200].decode()
            lines.append(f"{pid}: {command}")
        except OSError:
            lines.append(f"{pid}: (gone)")
    return "\n".join(lines)


@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    # Work enough (about 8 s of captures) that the run is still going when it is killed.
    return write_session(tmp_path_factory.mktemp("inbox"), seed=11, n_trials=8, trial_seconds=12.0,
                         static_seconds=1.5)


def _ingest(session: Path, archive: Path, home: Path, tag: str, log: Path, *, json_out: bool = False
            ) -> subprocess.Popen:
    env = dict(os.environ, PREFECT_HOME=str(home), **{TAG: tag})
    env.pop("PREFECT_API_URL", None)
    script = Path(sys.executable).parent / "mocap-archive"
    return subprocess.Popen([str(script), "ingest", str(session), "--archive", str(archive),
                             *(["--json"] if json_out else [])],
                            stdout=subprocess.PIPE if json_out else subprocess.DEVNULL, stderr=log.open("w"),
                            env=env, cwd=REPO, text=True)


def _archived(archive: Path) -> int:
    captures = archive / "captures"
    return sum(1 for _ in captures.iterdir()) if captures.is_dir() else 0


# Where the run is killed: once its API is up (no capture yet), after its first
# package, and half-way through the session.
KILL_POINTS = {"api up": 0, "first package": 1, "half-way": 5}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_sigkill_of_an_ingest_leaves_no_process_behind_and_the_rerun_finishes(point, inbox, tmp_path):
    tag = uuid.uuid4().hex
    archive = tmp_path / "arch"
    log = tmp_path / "stderr.txt"
    proc = _ingest(inbox, archive, tmp_path / "prefect", tag, log)
    try:
        deadline = time.monotonic() + 300
        while "Prefect API" not in log.read_text() or _archived(archive) < KILL_POINTS[point]:
            assert proc.poll() is None, "the ingest ended before it could be killed:\n" + log.read_text()[-3000:]
            assert time.monotonic() < deadline, "the ingest never reached the point to kill it at"
            time.sleep(0.05)
        children = [p for p in _tagged(tag) if p != proc.pid]
        assert children, "the ingest started no process: nothing to check"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while (left := _tagged(tag)) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert left == [], "left alive after the CLI was killed:\n" + _describe(left)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        # Nothing may outlive the test, whatever it found: these are the test's own.
        for pid in _tagged(tag):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    before = _archived(archive)
    rerun = _ingest(inbox, archive, tmp_path / "prefect", uuid.uuid4().hex, tmp_path / "rerun.txt", json_out=True)
    out, _ = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, (tmp_path / "rerun.txt").read_text()[-3000:]
    statuses = [r["status"] for r in json.loads(out)]
    assert len(statuses) == 9
    # What was packaged before the kill is a duplicate now; every other capture is archived.
    assert statuses.count("duplicate") == before
    assert statuses.count("archived") == 9 - before
    assert _archived(archive) == 9
