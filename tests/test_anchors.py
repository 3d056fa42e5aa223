"""The anchor log: written with every bag the pipeline commits or changes, never half."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
from pathlib import Path

import pytest

from archive import anchors, bagging, catalog
from archive.bagging import (
    add_derived_version,
    is_valid_bag,
    make_package_bag,
    recover_interrupted_updates,
)
from archive.fixity import format_report, verify_archive
from archive.store import ArchiveStore
from tests.test_bagging import (
    all_files,
    archive_capture,
    cut_swap_between_its_two_renames,
    derived_files,
)

README = Path(__file__).resolve().parents[1] / "README.md"


def entries(root: Path) -> list[dict]:
    return [json.loads(line) for line in (root / anchors.LOG_LOCATION).read_text().splitlines()]


def tagmanifest_sha256(package: Path) -> str:
    return hashlib.sha256((package / "tagmanifest-sha256.txt").read_bytes()).hexdigest()


def staged_bag(root: Path, name: str = "trial02", content: bytes = b"another trial" * 20):
    store = ArchiveStore(root)
    source = root.parent / f"src-{name}" / f"{name}.c3d"
    source.parent.mkdir(parents=True, exist_ok=True)
    source.write_bytes(content)
    staged = store.stage_original(source)
    derived_files(staged.staging_dir / "data" / "derived" / "v-0000000000000001")
    record = {"capture_id": staged.capture_id, "sha256": staged.sha256,
              "original": f"data/original/{staged.original.name}", "session": {"kind": "loose"}}
    make_package_bag(staged.staging_dir, record)
    return store, staged, record


def no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_requeued_capture_is_anchored_as_such(tmp_path):
    root = tmp_path / "arch"
    store, staged, record = staged_bag(root)
    package = store.commit(staged, record, event="requeued")
    assert [(e["capture_id"], e["event"]) for e in entries(root)] == [(package.name, "requeued")]
    assert entries(root)[0]["tagmanifest_sha256"] == tagmanifest_sha256(package)


def test_a_bag_whose_anchor_cannot_be_written_goes_back_to_staging(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    archive_capture(root)
    before = (root / anchors.LOG_LOCATION).read_bytes()
    store, staged, record = staged_bag(root)
    monkeypatch.setattr(anchors.AnchorWriter, "append", no_space)
    with pytest.raises(OSError, match="No space left"):
        store.commit(staged, record)
    assert not store.capture_dir(staged.capture_id).exists(), "no bag may stand in captures/ unanchored"
    assert is_valid_bag(staged.staging_dir) and staged.original.is_file()
    assert (root / anchors.LOG_LOCATION).read_bytes() == before


def test_a_write_cut_short_leaves_the_log_as_it_was(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    before = (root / anchors.LOG_LOCATION).read_bytes()
    real_write = os.write

    def half_then_full(fd: int, data: bytes) -> int:
        real_write(fd, data[: len(data) // 2])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with anchors.appending(root) as log, monkeypatch.context() as patch:
        patch.setattr(anchors.os, "write", half_then_full)
        with pytest.raises(OSError, match="cannot append to the anchor log"):
            log.append(package.name, package, "archived")
    assert (root / anchors.LOG_LOCATION).read_bytes() == before
    # ... so the next append chains on as if nothing had happened.
    with anchors.appending(root) as log:
        log.append(package.name, package, "anchored-existing")
    assert anchors.AnchorLog.read(root).all_problems() == []


def test_a_log_ending_in_half_a_line_refuses_appends_and_is_named(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    with open(root / anchors.LOG_LOCATION, "ab") as handle:
        handle.write(b'{"capture_id":"cut')
    with pytest.raises(anchors.AnchorLogError, match="cut short"), anchors.appending(root):
        pass
    report = verify_archive(root, record=False)
    assert (f"{anchors.LOG_LOCATION}:2", "invalid") in {(p.path, p.problem) for p in report.problems}
    assert is_valid_bag(package)


def test_a_derived_version_is_anchored_with_the_swap(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    outputs = root / ".staging" / "work-new"
    derived_files(outputs, extra=b"second")
    add_derived_version(root, package.name, outputs, "v-0000000000000002")
    assert [e["event"] for e in entries(root)] == ["archived", "derived-version-added"]
    assert entries(root)[-1]["tagmanifest_sha256"] == tagmanifest_sha256(package)
    catalog.rebuild(root)
    report = verify_archive(root, record=False)
    assert report.ok, format_report(report)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "two-renames"])
def test_a_derived_version_whose_anchor_fails_is_swapped_back(tmp_path, monkeypatch, exchange):
    root = tmp_path / "arch"
    package = archive_capture(root)
    before = {p: p.read_bytes() for p in all_files(package)}
    if not exchange:
        monkeypatch.setattr(bagging, "_exchange", lambda a, b: False)
    outputs = root / ".staging" / "work-new"
    derived_files(outputs, extra=b"second")
    monkeypatch.setattr(anchors.AnchorWriter, "append", no_space)
    with pytest.raises(OSError, match="No space left"):
        add_derived_version(root, package.name, outputs, "v-0000000000000002")
    assert {p: p.read_bytes() for p in all_files(package)} == before
    assert (outputs / "markers.bin").read_bytes().endswith(b"second"), "the new outputs are handed back"
    assert [e["event"] for e in entries(root)] == ["archived"]


def test_a_swap_completed_by_recovery_is_anchored(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    package = archive_capture(root)
    cut_swap_between_its_two_renames(root, package, monkeypatch)
    done = recover_interrupted_updates(root)
    assert any("anchored" in line for line in done), done
    assert entries(root)[-1]["tagmanifest_sha256"] == tagmanifest_sha256(package)
    catalog.rebuild(root)
    report = verify_archive(root, record=False)
    assert report.ok, format_report(report)


def test_the_readme_s_hand_check_agrees_with_the_log(tmp_path):
    root = tmp_path / "arch"
    package = archive_capture(root)
    archive_capture(root, "trial02", content=b"second trial" * 40)
    text = README.read_text()
    script = text[text.index("cd ARCHIVE/audits"):]
    script = script[: script.index("```")].replace("ARCHIVE", str(root)).replace("CAPTURE_ID", package.name)

    def run() -> list[str]:
        done = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    out = run()
    assert out == [tagmanifest_sha256(package), tagmanifest_sha256(package), "../captures/" + package.name +
                   "/tagmanifest-sha256.txt"]
    lines = (root / anchors.LOG_LOCATION).read_text().splitlines(keepends=True)
    (root / anchors.LOG_LOCATION).write_text(lines[0].replace('"archived"', '"archivad"') + "".join(lines[1:]))
    assert "broken" in " ".join(run())
