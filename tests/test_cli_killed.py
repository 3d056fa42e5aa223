"""A CLI ingest killed outright (SIGKILL) leaves no process of its own behind."""

from __future__ import annotations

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


def test_sigkill_of_an_ingest_leaves_no_process_behind(tmp_path):
    # Work enough (about 8 s of captures) that the run is still going when it is killed.
    session = write_session(tmp_path / "inbox", seed=11, n_trials=8, trial_seconds=12.0, static_seconds=1.5)
    tag = uuid.uuid4().hex
    env = dict(os.environ, PREFECT_HOME=str(tmp_path / "prefect"), **{TAG: tag})
    env.pop("PREFECT_API_URL", None)
    script = Path(sys.executable).parent / "mocap-archive"
    log = (tmp_path / "stderr.txt").open("w")
    proc = subprocess.Popen([str(script), "ingest", str(session), "--archive", str(tmp_path / "arch")],
                            stdout=subprocess.DEVNULL, stderr=log, env=env, cwd=REPO)
    try:
        # Killed once its server is up and the first capture is under way.
        deadline = time.monotonic() + 300
        while "Prefect API" not in (tmp_path / "stderr.txt").read_text():
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-3000:]
            assert time.monotonic() < deadline, "the ingest never started its run"
            time.sleep(0.2)
        time.sleep(2)
        assert proc.poll() is None, "the ingest ended before it could be killed; give it more work"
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
        log.close()
