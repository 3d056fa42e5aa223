"""Shared fixtures: the real C3D corpus beside the project, and one Prefect harness."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
# The harness's server logs cancelled bookkeeping flushes when it stops; not ours.
os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
# As the CLI does: a first start of the embedded server on a loaded machine can take
# longer than Prefect's default 20 s.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

REPO = Path(__file__).resolve().parents[1]
SHARED_C3D = REPO.parent / "shared" / "data" / "c3d"


def shared_c3d_dir() -> Path:
    """The shared corpus; a missing corpus is a failure, never a skip."""
    if not (SHARED_C3D / "MANIFEST.json").is_file():
        pytest.fail(f"the real C3D corpus is missing: expected {SHARED_C3D}/MANIFEST.json", pytrace=False)
    return SHARED_C3D


def manifest_entries() -> list[dict]:
    """MANIFEST.json's file entries (an empty list when absent: tests then fail)."""
    path = SHARED_C3D / "MANIFEST.json"
    if not path.is_file():
        return [{"path": "<corpus missing>"}]
    return json.loads(path.read_text())["files"]


@pytest.fixture(scope="session")
def shared_c3d() -> Path:
    return shared_c3d_dir()


@pytest.fixture(scope="session")
def prefect_harness():
    """One Prefect test harness per test session: it takes seconds to start."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield
