"""Archive store: safe names, verified copies, atomic commit, quarantine, duplicates."""

from __future__ import annotations

import hashlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from archive.store import ArchiveStore, capture_id_for, contained_path, safe_component
from schemas.errors import ChecksumMismatch, UnsafeNameError
from schemas.provenance import stage_record, version_key


@given(name=st.text(max_size=300))
@settings(max_examples=300, deadline=None)
def test_safe_component_never_leaves_a_folder(name, tmp_path_factory):
    root = tmp_path_factory.getbasetemp()
    part = safe_component(name)
    assert part and "/" not in part and "\x00" not in part and not part.startswith(".")
    assert len(part) <= 80
    assert contained_path(root, part).parent == root.resolve()


@pytest.mark.parametrize("name", ["../../etc/passwd", "/etc/passwd", "a\x00b", "..", "." * 5, "x" * 5000])
def test_hostile_names_become_safe(name, tmp_path):
    part = safe_component(name)
    assert contained_path(tmp_path, part).is_relative_to(tmp_path.resolve())


def test_contained_path_refuses_escape_and_nul(tmp_path):
    with pytest.raises(UnsafeNameError):
        contained_path(tmp_path, "..", "x")
    with pytest.raises(UnsafeNameError):
        contained_path(tmp_path, "/etc")
    with pytest.raises(UnsafeNameError):
        contained_path(tmp_path, "a\x00b")


def test_capture_id_is_readable_and_keyed_by_hash():
    sha = "ab" * 32
    assert capture_id_for("../Trial 01.C3D", sha) == "Trial_01-abababababab"


def test_stage_commit_and_find(tmp_path):
    src = tmp_path / "in.c3d"
    src.write_bytes(b"C3D-ish bytes" * 100)
    sha = hashlib.sha256(src.read_bytes()).hexdigest()
    store = ArchiveStore(tmp_path / "arch")
    staged = store.stage_original(src)
    assert staged.sha256 == sha and staged.original.read_bytes() == src.read_bytes()
    assert store.find_sha256(sha) is None
    package = store.commit(staged, {"sha256": sha})
    assert (package / "data" / "original" / "in.c3d").read_bytes() == src.read_bytes()
    assert store.find_sha256(sha) == ("archived", staged.capture_id)
    assert list(store.staging.iterdir()) == []
    again = store.stage_original(src)
    with pytest.raises(FileExistsError):
        store.commit(again, {"sha256": sha})


def test_stage_refuses_a_wrong_hash(tmp_path):
    src = tmp_path / "in.c3d"
    src.write_bytes(b"x" * 10)
    store = ArchiveStore(tmp_path / "arch")
    with pytest.raises(ChecksumMismatch):
        store.stage_original(src, expected_sha256="0" * 64)
    assert list(store.staging.iterdir()) == []


def test_quarantine_keeps_the_original_and_report(tmp_path):
    src = tmp_path / "bad.c3d"
    src.write_bytes(b"garbage")
    store = ArchiveStore(tmp_path / "arch")
    staged = store.stage_original(src)
    where = store.quarantine_staged(staged, {"errors": ["bad"]})
    assert (where / "bad.c3d").read_bytes() == b"garbage"
    assert (where / "report.json").exists()
    assert store.find_sha256(staged.sha256) == ("quarantined", staged.sha256)


def test_version_key_changes_with_any_stage_version_or_parameter():
    base = [stage_record("ingest", "1.0.0", {"a": 1}), stage_record("validate", "1.0.0")]
    key = version_key("f" * 64, base)
    assert key == version_key("f" * 64, [dict(r) for r in base])
    assert key != version_key("f" * 64, [stage_record("ingest", "1.0.1", {"a": 1}), base[1]])
    assert key != version_key("f" * 64, [stage_record("ingest", "1.0.0", {"a": 2}), base[1]])
    assert key != version_key("e" * 64, base)
