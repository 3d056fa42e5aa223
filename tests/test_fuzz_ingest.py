"""Seeded fuzzing of ingest: truncated and byte-flipped real files never crash the caller."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.capture import Capture
from schemas.errors import C3DReadError
from tasks.ingest import read_c3d
from tasks.validate import validate_capture
from tests.conftest import shared_c3d_dir

SOURCES = ["c3d-org/Eb015pi.c3d", "c3d-org/Dance1.c3d", "cmu/cmu_85_02.c3d", "c3d-org/sub_labels.c3d",
           "c3d-org/Eb015sr.c3d"]


def _mutations(seed: int, n: int):
    rng = np.random.default_rng(seed)
    for i in range(n):
        data = bytearray((shared_c3d_dir() / SOURCES[i % len(SOURCES)]).read_bytes())
        if i % 3 == 0:
            data = data[: int(rng.integers(1, len(data)))]
        else:
            for pos in rng.integers(0, min(len(data), 2048 if i % 3 == 1 else len(data)), size=int(rng.integers(1, 40))):
                data[pos] = int(rng.integers(256))
        yield i, bytes(data)


@pytest.mark.parametrize("seed", [1, 2])
def test_mutated_files_parse_or_fail_typed(tmp_path, seed):
    outcomes = {"parsed": 0, "refused": 0}
    for i, data in _mutations(seed, 15):
        path = tmp_path / f"m{i}.c3d"
        path.write_bytes(data)
        try:
            capture = read_c3d(path, timeout_s=30)
        except C3DReadError as exc:
            assert str(path) in str(exc)
            outcomes["refused"] += 1
            continue
        assert isinstance(capture, Capture)
        report = validate_capture(capture)
        assert report["status"] in {"ok", "error"}
        outcomes["parsed"] += 1
    assert sum(outcomes.values()) == 15
