"""A worker keeps the memory numpy frees for its next arrays, whoever started it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Page faults taken by freeing and allocating again, 200 times, an array of 2 MB that
# is written in full: what numpy does with a trial's arrays, stage after stage.
_FAULTS = """
import json, resource, sys
import numpy as np
sys.path.insert(0, {repo!r})
from flows.allocator import keep_freed_memory_for_reuse

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(200):
        a = np.ones(262_144)
        del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

pinned = faults()
applied = keep_freed_memory_for_reuse()
print(json.dumps({{"pinned": pinned, "applied": applied, "kept": faults(),
                   "again": keep_freed_memory_for_reuse()}}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_freed_arrays_are_reused_in_a_process_started_as_dask_starts_workers():
    # Dask's nanny starts every worker with this setting, which makes glibc map and
    # unmap each array above 128 KiB: 512 faults per 2 MB array.
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", _FAULTS.format(repo=str(REPO))], env=env, check=True,
                         capture_output=True, text=True, timeout=120)
    seen = json.loads(out.stdout)
    assert seen["applied"] is True and seen["again"] is True
    assert seen["pinned"] > 200 * 400  # the pinned threshold: a fresh mapping each time
    assert seen["kept"] < seen["pinned"] / 20  # reused: the pages stay mapped


def test_a_capture_sets_its_process_allocator(tmp_path):
    from flows import allocator, work
    from flows.jobs import CaptureUnit

    allocator._applied = None
    result = work.archive_capture(CaptureUnit(path=str(tmp_path / "absent.c3d"), role="loose"),
                                  str(tmp_path / "archive"))
    assert result["status"] in ("quarantined", "refused", "failed")
    assert allocator._applied is sys.platform.startswith("linux")
