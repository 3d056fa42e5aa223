"""BagIt packages: made in staging, validated by bagit, updated by rename, hostile names."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
from pathlib import Path
from typing import Any

import bagit
import pytest

from archive import bagging
from archive.bagging import (
    BagUpdateError,
    add_derived_version,
    is_valid_bag,
    make_package_bag,
    recover_interrupted_updates,
)
from archive.store import ArchiveStore, write_json_atomic
from schemas.errors import UnsafeNameError

SESSION = {
    "kind": "session",
    "session_id": "s001",
    "performer": {"id": "dancer-7", "height_m": 1.62},
    "piece": "Giselle, Act II: variation",
    "date": "2008-08-24",
    "licence": "CC-BY-4.0",
    "marker_set": "dense72",
}


def derived_files(directory: Path, status: str = "ok", extra: bytes = b"") -> None:
    """A small derived version: validation and provenance reports and a data file."""
    directory.mkdir(parents=True, exist_ok=True)
    write_json_atomic(directory / "validation.json", {"status": status, "errors": [], "warnings": []})
    write_json_atomic(directory / "provenance.json", {"source": "test"})
    (directory / "markers.bin").write_bytes(b"\x00\x01derived" + extra)


def archive_capture(
    root: Path,
    name: str = "trial01",
    content: bytes = b"C3D bytes " * 50,
    session: dict[str, Any] | None = None,
    key: str = "v-0000000000000001",
) -> Path:
    """Archive one capture the way the ingest flow does: stage, derive, bag, commit."""
    store = ArchiveStore(root)
    source = root.parent / f"in-{hashlib.sha256(content).hexdigest()[:8]}" / f"{name}.c3d"
    source.parent.mkdir(parents=True, exist_ok=True)
    source.write_bytes(content)
    staged = store.stage_original(source)
    derived_files(staged.staging_dir / "data" / "derived" / key)
    record = {
        "capture_id": staged.capture_id,
        "sha256": staged.sha256,
        "original": f"data/original/{staged.original.name}",
        "source_path": str(source),
        "session": SESSION if session is None else session,
        "derived": {key: {"chain": [{"stage": "ingest", "algorithm_version": "1.0.0"}],
                          "created_utc": "2026-01-01T00:00:00Z"}},
        "validation_status": "ok",
    }
    make_package_bag(staged.staging_dir, record)
    return store.commit(staged, record)


def flip_byte(path: Path, offset: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


def all_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.rglob("*") if p.is_file())


def test_store_package_is_a_valid_bag_with_descriptive_fields(tmp_path):
    package = archive_capture(tmp_path / "arch")
    bag = bagit.Bag(str(package))
    bag.validate()
    assert (package / "bagit.txt").read_text().startswith("BagIt-Version: 1.0\n")
    assert bag.algorithms == ["sha256"]
    record = json.loads((package / "capture.json").read_text())
    assert bag.info["Original-SHA256"] == record["sha256"]
    assert bag.entries[record["original"]]["sha256"] == record["sha256"]
    assert bag.info["Performer"] == "dancer-7"
    assert bag.info["Piece"] == "Giselle, Act II: variation"
    assert bag.info["Capture-Date"] == "2008-08-24"
    assert bag.info["Licence"] == "CC-BY-4.0"
    assert bag.info["Bag-Group-Identifier"] == "s001"
    assert bag.info["Derived-Version"] == "v-0000000000000001"
    # The capture record is a tag file under the tagmanifest, not payload.
    assert "capture.json" in bag.tagfile_entries()
    assert sorted(bag.payload_entries()) == [
        "data/derived/v-0000000000000001/markers.bin",
        "data/derived/v-0000000000000001/provenance.json",
        "data/derived/v-0000000000000001/validation.json",
        record["original"],
    ]


def test_flipping_one_byte_of_any_file_fails_validation(tmp_path):
    package = archive_capture(tmp_path / "arch")
    files = [p.relative_to(package) for p in all_files(package)]
    assert len(files) == 9  # 4 payload files, 5 tag files
    for rel in files:
        copy = tmp_path / "copy"
        shutil.copytree(package, copy)
        flip_byte(copy / rel)
        assert not is_valid_bag(copy), f"a flipped byte in {rel} went unnoticed"
        shutil.rmtree(copy)
    assert is_valid_bag(package)


def test_adding_a_derived_version_keeps_earlier_ones_and_stays_valid(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    original_inode = (package / "data" / "original" / "trial01.c3d").stat().st_ino
    new_outputs = root / ".staging" / "work-new"
    derived_files(new_outputs, extra=b"second")
    target = add_derived_version(root, package.name, new_outputs, "v-0000000000000002",
                                 {"chain": [], "created_utc": "2026-02-01T00:00:00Z"})
    assert target == package / "data" / "derived" / "v-0000000000000002"
    assert not new_outputs.exists()
    bag = bagit.Bag(str(package))
    bag.validate()
    assert bag.info["Derived-Version"] == ["v-0000000000000001", "v-0000000000000002"]
    assert (package / "data" / "derived" / "v-0000000000000001" / "markers.bin").read_bytes() == b"\x00\x01derived"
    record = json.loads((package / "capture.json").read_text())
    assert sorted(record["derived"]) == ["v-0000000000000001", "v-0000000000000002"]
    # The original was never copied: the new bag holds the same file.
    assert (package / "data" / "original" / "trial01.c3d").stat().st_ino == original_inode
    assert list((root / ".staging").iterdir()) == []


def test_an_existing_version_is_never_overwritten(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    outputs = root / ".staging" / "again"
    derived_files(outputs, extra=b"different")
    with pytest.raises(FileExistsError):
        add_derived_version(root, package.name, outputs, "v-0000000000000001")
    assert outputs.is_dir()
    assert is_valid_bag(package)


def test_a_rotted_bag_is_not_blessed_by_an_update(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    flip_byte(package / "data" / "original" / "trial01.c3d")
    manifest_before = (package / "manifest-sha256.txt").read_bytes()
    outputs = root / ".staging" / "work-new"
    derived_files(outputs)
    with pytest.raises(BagUpdateError, match=r"data/original/trial01\.c3d"):
        add_derived_version(root, package.name, outputs, "v-0000000000000002")
    assert (package / "manifest-sha256.txt").read_bytes() == manifest_before
    assert not (package / "data" / "derived" / "v-0000000000000002").exists()
    assert outputs.is_dir(), "the caller's outputs are handed back"


def test_an_update_killed_before_the_swap_leaves_the_bag_as_it_was(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    before = {p: p.read_bytes() for p in all_files(package)}

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(bagging, "_swap_in", killed)
    outputs = root / ".staging" / "work-new"
    derived_files(outputs)
    with pytest.raises(KeyboardInterrupt):
        add_derived_version(root, package.name, outputs, "v-0000000000000002")
    assert {p: p.read_bytes() for p in all_files(package)} == before
    assert outputs.is_dir()
    assert is_valid_bag(package)


def cut_swap_between_its_two_renames(root: Path, package: Path, monkeypatch) -> None:
    """Add a derived version to ``package`` whose fallback swap is killed between its
    two renames: the clone never reaches ``captures/``."""
    real_rename = os.rename
    monkeypatch.setattr(bagging, "_exchange", lambda a, b: False)

    def rename_then_die(src, dst):
        if Path(dst) == package and Path(src).name == "bag":
            raise SystemExit("killed")
        real_rename(src, dst)

    monkeypatch.setattr(bagging.os, "rename", rename_then_die)
    outputs = root / ".staging" / "work-new"
    derived_files(outputs)
    with pytest.raises(SystemExit):
        add_derived_version(root, package.name, outputs, "v-0000000000000002")
    monkeypatch.setattr(bagging.os, "rename", real_rename)


def test_a_swap_cut_between_its_two_renames_is_completed_by_recovery(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    cut_swap_between_its_two_renames(root, package, monkeypatch)
    assert not package.exists()
    done = recover_interrupted_updates(root)
    assert any("completed" in line for line in done)
    assert is_valid_bag(package)
    assert (package / "data" / "derived" / "v-0000000000000002").is_dir()
    assert list((root / ".staging").iterdir()) == []


def test_the_fallback_swap_gives_the_same_bag(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    monkeypatch.setattr(bagging, "_exchange", lambda a, b: False)
    outputs = root / ".staging" / "work-new"
    derived_files(outputs)
    add_derived_version(root, package.name, outputs, "v-0000000000000002")
    assert is_valid_bag(package)
    assert (package / "data" / "derived" / "v-0000000000000002" / "validation.json").is_file()


def test_concurrent_updates_of_one_bag_are_serialised(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    keys = [f"v-00000000000000{i:02d}" for i in range(10, 16)]
    errors: list[BaseException] = []

    def add(key: str) -> None:
        outputs = root / ".staging" / f"work-{key}"
        derived_files(outputs, extra=key.encode())
        try:
            add_derived_version(root, package.name, outputs, key)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=add, args=(k,)) for k in keys]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    bag = bagit.Bag(str(package))
    bag.validate()
    assert sorted(bag.info["Derived-Version"]) == sorted(["v-0000000000000001", *keys])


HOSTILE = ["../../../escape", "/etc/passwd", "a\x00b", "x" * 5000, "line\nInjected-Field: yes", ".."]


@pytest.mark.parametrize("hostile", HOSTILE)
def test_hostile_session_fields_and_file_names_stay_inside_the_root(tmp_path, hostile):
    root = tmp_path / "arch"
    session = {key: hostile for key in ("session_id", "performer", "piece", "date", "licence", "marker_set")}
    # The source file must exist on disk, so its name is only as hostile as a file
    # system allows (no separator, no NUL, under 255 bytes).
    file_name = hostile.replace("/", "_").replace("\x00", "_")[:200]
    package = archive_capture(root, name=file_name, session=session)
    assert package.parent == (root / "captures").resolve()
    strays = [p for p in tmp_path.iterdir() if p != root and not p.name.startswith("in-")]
    assert strays == [], "nothing may be written beside the archive root"
    bag = bagit.Bag(str(package))
    bag.validate()
    info_lines = (package / "bag-info.txt").read_text().splitlines()
    assert not any(line.startswith("Injected-Field") for line in info_lines)
    assert all("\x00" not in line and len(line) < 1100 for line in info_lines)
    for bad_key in ("../../x", "/abs", "a\x00b", "k" * 300):
        with pytest.raises(UnsafeNameError):
            add_derived_version(root, package.name, root / ".staging", bad_key)
    # A hostile capture id resolves to a plain name under captures/, which is no bag.
    with pytest.raises(bagit.BagError):
        add_derived_version(root, hostile, root / ".staging" / "none", "v-1")
    assert is_valid_bag(package)


def test_only_a_staged_package_can_be_bagged(tmp_path):
    package = archive_capture(tmp_path / "arch")
    with pytest.raises(ValueError, match="already a bag"):
        make_package_bag(package, {})
    odd = tmp_path / "odd"
    (odd / "data" / "original").mkdir(parents=True)
    (odd / "stray.txt").write_text("x")
    with pytest.raises(ValueError, match="expected data/original"):
        make_package_bag(odd, {})


def test_the_stores_dot_files_stay_out_of_the_bag(tmp_path):
    staging = tmp_path / "pkg"
    (staging / "data" / "original").mkdir(parents=True)
    (staging / "data" / "original" / "t.c3d").write_bytes(b"bytes")
    (staging / ".owner").write_text("host 123\n")
    record = {"capture_id": "t", "sha256": hashlib.sha256(b"bytes").hexdigest(), "original": "data/original/t.c3d"}
    bag = make_package_bag(staging, record)
    assert (staging / ".owner").read_text() == "host 123\n"
    assert ".owner" not in bag.entries
    (staging / ".owner").unlink()  # as commit does before the rename
    assert is_valid_bag(staging)


KILLED_UPDATE = """
import sys, time
from pathlib import Path
from archive import bagging
root, capture_id, outputs, ready = sys.argv[1:5]

def hang(*args):
    Path(ready).write_text("built")
    time.sleep(120)

bagging._swap_in = hang
bagging.add_derived_version(root, capture_id, outputs, "v-0000000000000002")
"""


def test_an_update_killed_by_a_signal_leaves_the_archive_as_it_was(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    root = tmp_path / "arch"
    package = archive_capture(root)
    before = {p: p.read_bytes() for p in all_files(package)}
    outputs = root / ".staging" / "work-new"
    derived_files(outputs)
    ready = tmp_path / "ready"
    child = subprocess.Popen([sys.executable, "-c", KILLED_UPDATE, str(root), package.name, str(outputs), str(ready)])
    deadline = time.monotonic() + 60
    while not ready.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ready.exists(), "the update never reached its swap"
    child.send_signal(signal.SIGKILL)
    child.wait(10)
    assert {p: p.read_bytes() for p in all_files(package)} == before
    assert is_valid_bag(package)
    assert [p.name[:4] for p in (root / ".staging").iterdir()] == ["upd-"]
    # The killed writer's lock died with it; recovery clears its work and a new update runs.
    recover_interrupted_updates(root)
    assert list((root / ".staging").iterdir()) == []
    again = root / ".staging" / "again"
    derived_files(again)
    add_derived_version(root, package.name, again, "v-0000000000000002")
    assert is_valid_bag(package)


def _second_version(root: Path, package: Path, key: str = "v-0000000000000002", reuse: str | None = None) -> Path:
    """A new derived version; ``reuse`` names a file hard-linked from the first version,
    as a re-process links a reused stage's outputs."""
    outputs = root / ".staging" / f"work-{key}"
    derived_files(outputs, extra=key.encode())
    if reuse is not None:
        (outputs / reuse).unlink()
        os.link(package / "data" / "derived" / "v-0000000000000001" / reuse, outputs / reuse)
    return add_derived_version(root, package.name, outputs, key, {"chain": [], "created_utc": "2026-02-01T00:00:00Z"})


def test_an_update_hashes_the_original_and_the_new_version_only(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    _second_version(root, package)
    hashed: list[str] = []
    real = bagging.sha256_of_file
    monkeypatch.setattr(bagging, "sha256_of_file", lambda path: hashed.append(str(path)) or real(path))
    _second_version(root, package, key="v-0000000000000003")
    # Hashed before the clone is made: the new version where it was staged, the
    # original where it is archived.
    new_version = ".staging/work-v-0000000000000003"
    assert sorted(Path(p).relative_to(root).as_posix() for p in hashed) == sorted([
        f"{new_version}/markers.bin", f"{new_version}/provenance.json", f"{new_version}/validation.json",
        f"captures/{package.name}/data/original/trial01.c3d"])
    bag = bagit.Bag(str(package))
    bag.validate()
    payload = [p for p in (package / "data").rglob("*") if p.is_file()]
    assert len(payload) == 10 and bag.info["Payload-Oxum"] == f"{sum(p.stat().st_size for p in payload)}.10"


def test_a_rotted_earlier_version_keeps_its_recorded_hash_through_an_update(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    rotted = package / "data" / "derived" / "v-0000000000000001" / "validation.json"
    recorded = bagit.Bag(str(package)).entries["data/derived/v-0000000000000001/validation.json"]
    flip_byte(rotted)
    _second_version(root, package)
    bag = bagit.Bag(str(package))
    # Not blessed: the manifest still holds the hash of the file as archived ...
    assert bag.entries["data/derived/v-0000000000000001/validation.json"] == recorded
    # ... so the fixity audit finds it, and nothing else.
    with pytest.raises(bagit.BagValidationError) as found:
        bag.validate()
    assert [d.path for d in found.value.details] == ["data/derived/v-0000000000000001/validation.json"]


def test_a_version_made_from_a_rotted_archived_file_is_refused(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    flip_byte(package / "data" / "derived" / "v-0000000000000001" / "markers.bin")
    manifest_before = (package / "manifest-sha256.txt").read_bytes()
    with pytest.raises(BagUpdateError, match=r"data/derived/v-0000000000000001/markers\.bin"):
        _second_version(root, package, reuse="markers.bin")
    assert (package / "manifest-sha256.txt").read_bytes() == manifest_before
    assert not (package / "data" / "derived" / "v-0000000000000002").exists()


@pytest.mark.parametrize("rotted", [False, True])
def test_an_original_not_read_before_the_lock_is_read_under_it(tmp_path, monkeypatch, rotted):
    # As when the bag was being swapped by a writer without renameat2: the original
    # could not be read before the lock, so it is checked from the clone.
    root = tmp_path / "arch"
    package = archive_capture(root)
    real = bagging._hash_files

    def original_swapped_away(directory):
        if directory.name == "original":
            raise FileNotFoundError(2, "No such file or directory", str(directory))
        return real(directory)

    monkeypatch.setattr(bagging, "_hash_files", original_swapped_away)
    if rotted:
        flip_byte(package / "data" / "original" / "trial01.c3d")
        with pytest.raises(BagUpdateError, match=r"data/original/trial01\.c3d"):
            _second_version(root, package)
        assert not (package / "data" / "derived" / "v-0000000000000002").exists()
    else:
        _second_version(root, package)
        bagit.Bag(str(package)).validate()
        assert (package / "data" / "derived" / "v-0000000000000002").is_dir()
