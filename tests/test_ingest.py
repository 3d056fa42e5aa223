"""Ingest: pure conversions with known values, files we write, and the real corpus."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.errors import C3DReaderCrash, C3DReaderMemory, C3DReadError, C3DReaderTimeout
from tasks.ingest import (
    clean_labels,
    infer_unit_scale,
    missing_mask,
    parse_isolated,
    processor_type,
    read_c3d,
)
from tests.c3d_files import body_like, write_c3d
from tests.conftest import manifest_entries, shared_c3d_dir


@functools.cache
def read_corpus_file(relative: str):
    """Each corpus file is parsed once per test session (captures are immutable)."""
    return read_c3d(shared_c3d_dir() / relative)

# --- pure functions -------------------------------------------------------------


def test_clean_labels_splits_subject_names_empty_and_dedupes():
    labels, subjects, notes = clean_labels(["Daniel:LFHD", " RFHD ", "", "RFHD", "RFHD_2", "RFHD"])
    assert labels == ["LFHD", "RFHD", "unlabelled_3", "RFHD_3", "RFHD_2", "RFHD_4"]
    assert subjects == ["Daniel", "", "", "", "", ""]
    assert len(set(labels)) == len(labels)
    assert any("point 3 has no label" in n for n in notes)
    assert sum("duplicate label" in n for n in notes) == 2


def test_missing_mask_applies_each_rule_and_counts_it():
    points = np.array([[[1.0, 2.0, 3.0], [np.nan, 1.0, 1.0], [0.0, 0.0, 0.0], [4.0, 5.0, 6.0]]])
    residuals = np.array([[0.1, 0.2, 0.3, -1.0]], dtype=np.float32)
    missing, counts = missing_mask(points, residuals)
    assert missing.tolist() == [[False, True, True, True]]
    assert counts == {"nan": 1, "negative_residual": 1, "exact_zero": 1, "missing": 3}


def test_missing_mask_keeps_a_real_zero_coordinate():
    points = np.array([[[0.0, 0.0, 1.0]]])
    missing, _ = missing_mask(points, np.zeros((1, 1), np.float32))
    assert not missing.any()


@pytest.mark.parametrize(("scale", "unit"), [(1000.0, "mm"), (100.0, "cm"), (1.0, "m")])
def test_infer_unit_scale_from_body_size(scale, unit):
    guess = infer_unit_scale(body_like(scale=scale))
    assert guess is not None and guess[0] == unit


def test_infer_unit_scale_without_data_is_none():
    assert infer_unit_scale(np.full((3, 2, 3), np.nan)) is None


# --- files written here ------------------------------------------------------------


@pytest.mark.parametrize(("units", "factor"), [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
def test_read_converts_declared_units_to_metres(tmp_path, units, factor):
    metres = body_like(scale=1.0, seed=3)
    path = write_c3d(tmp_path / "t.c3d", metres / factor, list("ABCDEF"), units=units)
    capture = read_c3d(path)
    assert capture.units_declared == units and not capture.units_inferred
    np.testing.assert_allclose(capture.positions, metres, rtol=1e-6, atol=1e-6)


def test_read_without_units_infers_and_warns(tmp_path):
    path = write_c3d(tmp_path / "t.c3d", body_like(), list("ABCDEF"), units=None)
    capture = read_c3d(path)
    assert capture.units_inferred and capture.unit_scale == 1e-3
    assert any("POINT:UNITS is absent" in w and "mm" in w for w in capture.warnings)


def test_read_marks_gaps_missing_as_nan_and_keeps_the_rest(tmp_path):
    mm = body_like()
    mm[10:20, 2] = np.nan
    mm[30, 4] = 0.0
    capture = read_c3d(write_c3d(tmp_path / "t.c3d", mm, list("ABCDEF")))
    expected_missing = np.isnan(mm).any(axis=2) | (mm == 0).all(axis=2)
    assert np.array_equal(capture.origin == ORIGIN_MISSING, expected_missing)
    assert (capture.origin[~expected_missing] == ORIGIN_MEASURED).all()
    assert np.isnan(capture.positions[expected_missing]).all()
    np.testing.assert_allclose(capture.positions[~expected_missing], mm[~expected_missing] / 1000, rtol=1e-6)
    assert capture.missing_rule_counts["exact_zero"] == 1


def test_read_records_hash_reader_and_processor(tmp_path):
    import hashlib

    path = write_c3d(tmp_path / "t.c3d", body_like(), list("ABCDEF"))
    capture = read_c3d(path)
    assert capture.source_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert capture.reader.startswith("ezc3d")
    assert capture.processor == "Intel" == processor_type(path)


def test_missing_file_is_a_typed_error(tmp_path):
    with pytest.raises(C3DReadError, match="no such file"):
        read_c3d(tmp_path / "absent.c3d")


def test_not_a_c3d_is_a_typed_error_naming_the_file(tmp_path):
    path = tmp_path / "notes.c3d"
    path.write_text("this is not a C3D file\n" * 40)
    with pytest.raises(C3DReadError) as info:
        read_c3d(path)
    assert str(path) in str(info.value)


# --- child-process bounds --------------------------------------------------------------


def test_reader_killed_by_a_signal_is_a_typed_error(monkeypatch):
    """A reader process that dies by SIGSEGV becomes a typed error; the caller survives."""
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.crashing_child")
    path = shared_c3d_dir() / "cmu" / "cmu_85_02.c3d"
    with pytest.raises(C3DReaderCrash, match="SIGSEGV") as info:
        parse_isolated(path, "ezc3d")
    assert str(path) in str(info.value)


def test_tolerant_ezc3d_on_a_corrupt_parameter_section_is_stopped_by_the_memory_bound():
    """Unbounded, ezc3d's tolerant mode fills about 12 GB and dies by SIGSEGV on this
    file; under the default bound it is refused with a typed memory error within seconds."""
    bad = shared_c3d_dir() / "c3d-org" / "bad_parameter_section.c3d"
    with pytest.raises(C3DReaderMemory, match="bad_alloc") as info:
        parse_isolated(bad, "ezc3d-tolerant")
    assert str(bad) in str(info.value)
    with pytest.raises(C3DReaderMemory):
        read_c3d(bad, tolerant=True)


def test_reader_timeout_is_a_typed_error():
    with pytest.raises(C3DReaderTimeout, match="did not finish"):
        parse_isolated(shared_c3d_dir() / "cmu" / "cmu_85_02.c3d", "ezc3d", timeout_s=0.01)


def test_reader_memory_bound_is_a_typed_error():
    with pytest.raises(C3DReaderMemory, match="memory bound"):
        parse_isolated(shared_c3d_dir() / "cmu" / "cmu_85_02.c3d", "ezc3d", memory_bytes=100 * 1024**2)



def test_a_reader_server_killed_between_reads_is_replaced():
    """Readers are forked from a long-lived server; one that died while idle (killed,
    out of memory) is not an error for the next read."""
    import signal as _signal

    from tasks import ingest

    path = shared_c3d_dir() / "cmu" / "cmu_85_02.c3d"
    first = parse_isolated(path, "ezc3d")
    for server in list(ingest._POOL.idle):
        server.proc.send_signal(_signal.SIGKILL)
        server.proc.wait()
    again = parse_isolated(path, "ezc3d")
    assert np.array_equal(first.points, again.points, equal_nan=True)


def test_reads_from_several_threads_at_once_each_get_their_own_file(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    paths = [write_c3d(tmp_path / f"t{k}.c3d", body_like() + k, list("ABCDEF")) for k in range(4)]
    with ThreadPoolExecutor(4) as pool:
        captures = list(pool.map(read_c3d, paths * 2))
    for k, capture in enumerate(captures):
        assert capture.source_path == str(paths[k % 4])
        np.testing.assert_allclose(capture.positions, read_c3d(paths[k % 4]).positions)


def test_a_forked_caller_reads_through_its_own_server(tmp_path):
    """The pipes to a server belong to the process that started it: a fork of the
    caller (a worker process) must not share them."""
    import os

    path = write_c3d(tmp_path / "t.c3d", body_like(), list("ABCDEF"))
    expected = read_c3d(path).positions
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            code = 0 if np.array_equal(read_c3d(path).positions, expected, equal_nan=True) else 1
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert np.array_equal(read_c3d(path).positions, expected, equal_nan=True)

# --- the real corpus ---------------------------------------------------------------------


def _reader_facts(entry: dict) -> list[dict]:
    facts = []
    for key in ("ezc3d_1_7_2", "py_c3d_0_6_0"):
        f = entry.get(key, {})
        if f.get("ok") and f.get("frames") and f.get("n_points"):
            facts.append(f)
    return facts


@pytest.mark.parametrize("entry", manifest_entries(), ids=lambda e: e["path"])
def test_every_corpus_file_ingests_as_a_reader_saw_it_or_fails_typed(entry):
    path = shared_c3d_dir() / entry["path"]
    facts = _reader_facts(entry)
    if not facts:
        with pytest.raises(C3DReadError) as info:
            read_c3d(path)
        assert str(path) in str(info.value)
        return
    capture = read_corpus_file(entry["path"])
    seen = (capture.n_frames, capture.n_points, round(capture.rate, 3))
    assert seen in {(f["frames"], f["n_points"], round(f["rate"], 3)) for f in facts}
    assert capture.source_sha256 == entry["sha256"]
    assert capture.processor == entry["processor"]


@pytest.mark.parametrize(
    "entry",
    [e for e in manifest_entries() if e.get("ezc3d_1_7_2", {}).get("ok") and e["ezc3d_1_7_2"].get("frames")],
    ids=lambda e: e["path"],
)
def test_positions_equal_ezc3d_to_float32_precision(entry):
    path = shared_c3d_dir() / entry["path"]
    capture = read_corpus_file(entry["path"])
    # These files are known to parse in-process without harm (MANIFEST: ezc3d ok).
    c = ezc3d.c3d(str(path))
    ez = np.asarray(c["data"]["points"][:3]).transpose(2, 1, 0)
    markers = capture.marker_indices
    measured = capture.origin[:, markers] == ORIGIN_MEASURED
    ours = capture.positions[:, markers][measured]
    theirs = ez[:, markers][measured] * capture.unit_scale
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-9)
    assert list(capture.labels_raw) == [
        s.strip() for s in (c["parameters"]["POINT"]["LABELS"]["value"]
                            + c["parameters"]["POINT"].get("LABELS2", {}).get("value", []))
    ][: capture.n_points]


def test_missing_counts_match_the_manifest():
    for entry in manifest_entries():
        ez = entry.get("ezc3d_1_7_2", {})
        if not (ez.get("ok") and ez.get("frames")):
            continue
        capture = read_corpus_file(entry["path"])
        counts = capture.missing_rule_counts
        assert counts["missing"] == ez["missing_nan_or_negresidual"] + ez["exact_zero_not_flagged"], entry["path"]


def test_fallback_reader_is_recorded_for_files_ezc3d_cannot_read():
    for name in ("Eb015sr.c3d", "Dance.c3d", "phasespace_sample.c3d"):
        capture = read_corpus_file(f"c3d-org/{name}")
        assert capture.reader.startswith("c3d "), name
        assert any("used the c3d reader instead" in w for w in capture.warnings), name


def test_subject_prefix_split_on_real_file():
    capture = read_corpus_file("hdm05/HDM_dg_06-03_03_120.c3d")
    assert "LFHD" in capture.labels and "Daniel" in capture.subjects


def test_plugin_gait_model_outputs_are_not_markers():
    capture = read_corpus_file("pycgm/Movement_trial.c3d")
    kinds = dict(zip(capture.labels, capture.point_kinds, strict=True))
    assert kinds["LHipAngles"] == "angle" and kinds["LHipForce"] == "force"
    assert kinds["LASI"] == "marker"
    # Angles keep degrees: not scaled like the markers.
    raw = ezc3d.c3d(str(shared_c3d_dir() / "pycgm" / "Movement_trial.c3d"))["data"]["points"]
    i = capture.labels.index("LHipAngles")
    ok = capture.origin[:, i] == ORIGIN_MEASURED
    np.testing.assert_allclose(capture.positions[ok, i], raw[:3, i, :].T[ok], rtol=1e-6)


def test_analog_channels_are_kept():
    capture = read_corpus_file("ezc3d/vicon_upper_limb.c3d")
    assert capture.analog is not None and capture.analog.shape[0] == len(capture.analog_labels) > 0
    assert capture.analog_rate > capture.rate


def test_parameters_are_preserved_as_json():
    import json

    capture = read_corpus_file("pycgm/Static_trial.c3d")
    text = json.dumps(capture.parameters, allow_nan=False)
    assert "PROCESSING" in capture.parameters and "Bodymass" in capture.parameters["PROCESSING"]
    assert json.loads(text) == capture.parameters


def test_corpus_is_present_and_complete():
    corpus = shared_c3d_dir()
    files = sorted(str(p.relative_to(corpus)) for p in Path(corpus).rglob("*.c3d"))
    assert files == sorted(e["path"] for e in manifest_entries())


@pytest.mark.parametrize(("half_write", "error", "reason"), [
    ("error:3", C3DReaderMemory, "exceeded its memory bound"), ("error:2", C3DReadError, "failed (exit 2)"),
    ("meta:0", C3DReadError, "output is unreadable"), ("points:0", C3DReadError, "output is unreadable")])
def test_half_written_reader_output_is_a_typed_error(monkeypatch, half_write, error, reason):
    """A reader that runs out of memory can leave its report or its arrays cut short:
    still typed."""
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.half_writing_child")
    monkeypatch.setenv("HALF_WRITE", half_write)
    path = shared_c3d_dir() / "cmu" / "cmu_85_02.c3d"
    with pytest.raises(error, match=re.escape(reason)) as info:
        parse_isolated(path, "ezc3d")
    assert str(path) in str(info.value)
