"""Seeded fuzzing of ingest: truncated, byte-flipped and hostile-valued real files never
crash the caller and always get a verdict."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from flows.jobs import CaptureUnit
from flows.work import MAX_UNJUDGED_TRIES, archive_capture
from schemas.capture import Capture
from schemas.errors import C3DReadError
from tasks.c3d_header import ParameterRecord, parameter_records
from tasks.ingest import read_c3d
from tasks.validate import validate_capture
from tests.c3d_files import body_like, write_c3d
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
            for pos in rng.integers(0, min(len(data), 2048 if i % 3 == 1 else len(data)),
                                    size=int(rng.integers(1, 40))):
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


# --- hostile values through the whole pipeline ------------------------------------------
#
# Every variant goes through ``archive_capture`` as an ingest would run it: it must end
# archived or quarantined with a reason naming the file, never "failed" (a failure on
# our side is retried by every ingest, forever), and nothing may be written outside the
# archive root.

VERDICTS = {"archived", "quarantined"}


def _section(data: bytes) -> tuple[int, list[ParameterRecord]]:
    offset = (data[0] - 1) * 512
    return offset, parameter_records(data[offset:offset + data[offset + 2] * 512], "Intel", offset)


def _record(data: bytes, group: str, name: str) -> ParameterRecord:
    return next(r for r in _section(data)[1] if (r.group, r.name) == (group, name))


def _put(data: bytes, offset: int, raw: bytes) -> bytes:
    return data[:offset] + raw + data[offset + len(raw):]


def _header_float(word: int, value: float):
    return lambda data: _put(data, 2 * (word - 1), struct.pack("<f", value))


def _header_word(word: int, value: int):
    return lambda data: _put(data, 2 * (word - 1), struct.pack("<H", value & 0xFFFF))


def _param_float(group: str, name: str, value: float):
    return lambda data: _put(data, _record(data, group, name).data_offset, struct.pack("<f", value))


def _param_int16(group: str, name: str, value: int):
    return lambda data: _put(data, _record(data, group, name).data_offset, struct.pack("<h", value))


def _label(text: bytes, index: int = 0):
    def mutate(data: bytes) -> bytes:
        record = _record(data, "POINT", "LABELS")
        width = record.dims[0]
        return _put(data, record.data_offset + index * width, text[:width].ljust(width, b" "))
    return mutate


INF, NAN = float("inf"), float("nan")
# (name, source, mutation, text the refusal must contain; None: any verdict will do).
TARGETED = [
    *[(f"header-rate-{v}", "c3d-org/Eb015pi.c3d", _header_float(11, v), "point rate") for v in (INF, -INF, NAN)],
    ("header-rate-negative", "c3d-org/Eb015pi.c3d", _header_float(11, -50.0), "point rate"),
    ("header-rate-absurd", "c3d-org/Eb015pi.c3d", _header_float(11, 1e12), "point rate"),
    ("header-rate-zero", "c3d-org/Eb015pi.c3d", _header_float(11, 0.0), None),
    *[(f"point-rate-{v}", "c3d-org/Eb015pi.c3d", _param_float("POINT", "RATE", v), "POINT:RATE")
      for v in (INF, -INF, NAN, -50.0, 1e12)],
    ("point-rate-zero", "c3d-org/Eb015pi.c3d", _param_float("POINT", "RATE", 0.0), None),
    ("both-rates-zero", "c3d-org/Eb015pi.c3d",
     lambda d: _header_float(11, 0.0)(_param_float("POINT", "RATE", 0.0)(d)), "rate"),
    *[(f"analog-rate-{v}", "c3d-org/Eb015pi.c3d", _param_float("ANALOG", "RATE", v), "ANALOG:RATE")
      for v in (INF, NAN, -200.0, 1e15)],
    ("analog-rate-zero", "c3d-org/Eb015pi.c3d", _param_float("ANALOG", "RATE", 0.0), None),
    *[(f"point-scale-{v}", "c3d-org/Eb015pi.c3d", _param_float("POINT", "SCALE", v), "SCALE") for v in (NAN, INF)],
    ("header-scale-nan", "c3d-org/Eb015pi.c3d", _header_float(7, NAN), "scale"),
    ("point-scale-zero", "c3d-org/Eb015pi.c3d", _param_float("POINT", "SCALE", 0.0), None),
    *[(f"point-frames-{v}", "cmu/cmu_85_02.c3d", _param_int16("POINT", "FRAMES", v), None)
      for v in (0, -1, 1, 32767)],
    *[(f"header-first-frame-{v}", "cmu/cmu_85_02.c3d", _header_word(4, v), None) for v in (0, 811, 65535)],
    *[(f"header-last-frame-{v}", "cmu/cmu_85_02.c3d", _header_word(5, v), None) for v in (0, 1, 900, 65535)],
    *[(f"header-points-{v}", "cmu/cmu_85_02.c3d", _header_word(2, v), None) for v in (0, 1, 65535)],
    *[(f"point-used-{v}", "cmu/cmu_85_02.c3d", _param_int16("POINT", "USED", v), None) for v in (0, -1, 32767)],
    *[(f"header-data-start-{v}", "cmu/cmu_85_02.c3d", _header_word(9, v), "data block") for v in (1, 2)],
    *[(f"header-data-start-{v}", "cmu/cmu_85_02.c3d", _header_word(9, v), None) for v in (0, 18, 65535)],
    *[(f"param-data-start-{v}", "cmu/cmu_85_02.c3d", _param_int16("POINT", "DATA_START", v), None)
      for v in (0, -1, 32767)],
    ("label-dotdot", "cmu/cmu_85_02.c3d", _label(b"../../../../../../etc/passwd"), None),
    ("label-absolute", "cmu/cmu_85_02.c3d", _label(b"/tmp/escaped-label"), None),
    ("label-nul", "cmu/cmu_85_02.c3d", _label(b"LF\x00HD\x00../x"), None),
    ("label-all-nul", "cmu/cmu_85_02.c3d", _label(b"\x00" * 32, 3), None),
    ("label-high-bytes", "cmu/cmu_85_02.c3d", _label(bytes(range(200, 232)), 5), None),
]


def _written(path: Path, labels: list[str], **kwargs) -> bytes:
    write_c3d(path, body_like(n_frames=40, n_points=len(labels)), labels, **kwargs)
    return path.read_bytes()


WRITTEN = [
    ("labels-traversal", ["../../evil", "/abs/evil", "..", ".", "a/b\\c", "ok"], {}),
    ("labels-nul", ["a\x00b", "\x00", "c\x00../d", "e", "f", "g"], {}),
    ("labels-10kB", ["x" * 10_000, "y" * 10_000, "z", "../" * 3000, "w", "v"], {}),
    ("units-10kB", ["a", "b", "c", "d", "e", "f"], {"units": "m" * 10_000}),
    ("units-traversal", ["a", "b", "c", "d", "e", "f"], {"units": "../../etc"}),
]


def _outside_archive(tmp_path: Path, archive: Path) -> set[str]:
    return {str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")
            if not p.is_relative_to(archive) and not p.is_relative_to(tmp_path / "inbox")}


def _judged(tmp_path: Path, name: str, data: bytes) -> dict:
    inbox = tmp_path / "inbox"
    inbox.mkdir(exist_ok=True)
    archive = tmp_path / "archive"
    path = inbox / f"{name}.c3d"
    path.write_bytes(data)
    before = _outside_archive(tmp_path, archive)
    job = CaptureUnit(path=str(path), session={"kind": "loose"}, role="loose")
    result = archive_capture(job, str(archive))
    for _ in range(MAX_UNJUDGED_TRIES - 1):
        # A reader that never finishes this file is not judged on one try; it is on the
        # last of MAX_UNJUDGED_TRIES ingests in a row.
        if result["status"] != "failed" or "not judged" not in result["errors"][0]:
            break
        result = archive_capture(job, str(archive))
    assert result["status"] in VERDICTS, (name, result["status"], result["errors"])
    if result["status"] == "quarantined":
        assert result["errors"] and str(path) in result["errors"][0], result["errors"]
    else:
        package = archive / "captures" / result["capture_id"]
        provenance = next(package.glob("data/derived/*/provenance.json"))
        json.loads(provenance.read_text(), parse_constant=_refuse_constant)
    assert _outside_archive(tmp_path, archive) == before
    assert path.read_bytes() == data
    return result


def _refuse_constant(name: str):
    raise AssertionError(f"provenance holds {name}, not JSON")


@pytest.mark.parametrize("name,source,mutate,reason", TARGETED, ids=[t[0] for t in TARGETED])
def test_a_hostile_value_gets_a_verdict(tmp_path, name, source, mutate, reason):
    result = _judged(tmp_path, name, mutate((shared_c3d_dir() / source).read_bytes()))
    if reason is not None:
        assert result["status"] == "quarantined" and reason in result["errors"][0], result["errors"]


@pytest.mark.parametrize("name,labels,kwargs", WRITTEN, ids=[w[0] for w in WRITTEN])
def test_hostile_strings_get_a_verdict(tmp_path, name, labels, kwargs):
    data = _written(tmp_path / "source.c3d", labels, **kwargs)
    (tmp_path / "source.c3d").unlink()
    _judged(tmp_path, name, data)


# Seeded variants: numbers of the header and the declared parameters overwritten with
# hostile values, bytes flipped in the header and parameter section, files cut short.
SEEDED_SOURCES = ["c3d-org/Eb015pi.c3d", "hdm05/HDM_dg_06-03_03_120.c3d", "cmu/cmu_85_02.c3d",
                  "c3d-org/Dance1.c3d"]
SEEDS = range(10)
VARIANTS_PER_SEED = 50
_HOSTILE_FLOATS = (INF, -INF, NAN, 0.0, -1.0, -120.0, 1e-30, 1e30, 3.4e38)
_HOSTILE_INTS = (0, 1, -1, 2, 255, 32767, -32768, 65535)


def _seeded_variant(rng: np.random.Generator, data: bytes) -> bytes:
    _, records = _section(data)
    numeric = [r for r in records if r.kind in (2, 4) and r.group in ("POINT", "ANALOG", "TRIAL")]
    choice = int(rng.integers(5))
    if choice == 0 and numeric:
        record = numeric[int(rng.integers(len(numeric)))]
        if record.kind == 4:
            raw = struct.pack("<f", float(rng.choice(_HOSTILE_FLOATS)))
        else:
            raw = struct.pack("<h", int(np.int16(rng.choice(_HOSTILE_INTS))))
        return _put(data, record.data_offset, raw)
    if choice == 1:
        word = int(rng.choice([2, 3, 4, 5, 9, 10]))
        return _header_word(word, int(rng.choice(_HOSTILE_INTS)))(data)
    if choice == 2:
        return _header_float(int(rng.choice([7, 11])), float(rng.choice(_HOSTILE_FLOATS)))(data)
    if choice == 3:
        return data[: int(rng.integers(1, len(data)))]
    flipped = bytearray(data)
    offset, _ = _section(data)
    for pos in rng.integers(0, offset + 1024, size=int(rng.integers(1, 12))):
        flipped[pos] = int(rng.integers(256))
    return bytes(flipped)


# Some damage sends ezc3d into an endless loop; the bound that stops it is shortened
# here so that such a variant's tries cost seconds, not minutes.
SEEDED_TIMEOUT_S = 5.0


@pytest.mark.parametrize("seed", SEEDS)
def test_seeded_hostile_variants_get_a_verdict(tmp_path, monkeypatch, seed):
    monkeypatch.setattr("flows.stages.INGEST_TIMEOUT_S", SEEDED_TIMEOUT_S)
    rng = np.random.default_rng(1000 + seed)
    sources = {s: (shared_c3d_dir() / s).read_bytes() for s in SEEDED_SOURCES}
    statuses = []
    seen: set[bytes] = set()
    for i in range(VARIANTS_PER_SEED):
        source = SEEDED_SOURCES[i % len(SEEDED_SOURCES)]
        # Distinct variants only: a repeat would be a duplicate of its first verdict.
        variant = _seeded_variant(rng, sources[source])
        while variant in seen:
            variant = _seeded_variant(rng, sources[source])
        seen.add(variant)
        statuses.append(_judged(tmp_path, f"s{seed}-v{i}", variant)["status"])
    assert len(statuses) == VARIANTS_PER_SEED and set(statuses) <= VERDICTS
