"""Auditing an archive on a full disk: the result is reported even when nothing can be written.

The disk is a real one filled up: a small tmpfs mounted for the test (the tests run as
root). Without the mount the test fails, never skips.
"""

from __future__ import annotations

import errno
import itertools
import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from archive import anchors, catalog
from archive.fixity import format_report, verify_archive
from flows.cli import EXIT_RECORD_NOT_WRITTEN, main
from tests.test_bagging import archive_capture
from tests.test_fixity import quarantine_one


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=60)


@contextmanager
def small_filesystem(mountpoint: Path, size: str = "4m") -> Iterator[Path]:
    mountpoint.mkdir(parents=True, exist_ok=True)
    mounted = _run("mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mountpoint))
    if mounted.returncode != 0:
        pytest.fail(f"cannot mount a tmpfs at {mountpoint} (a filesystem to fill is needed): "
                    f"{mounted.stderr.strip()}", pytrace=False)
    try:
        yield mountpoint
    finally:
        if _run("umount", str(mountpoint)).returncode != 0:
            _run("umount", "-l", str(mountpoint))


def fill(folder: Path, name: str = "filler") -> Path:
    """Write a file into ``folder`` until the filesystem has no byte left."""
    filler = folder / name
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for size in (1 << 16, 1 << 12, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
    finally:
        os.close(fd)
    return filler


@pytest.fixture
def full_archive(tmp_path) -> Iterator[Path]:
    """An archive of two bags and a quarantined original, one bag just committed and not
    yet folded into the catalog (its journal entry pending), on a disk now full."""
    with small_filesystem(tmp_path / "disk") as disk:
        root = disk / "arch"
        archive_capture(root, "trial01")
        quarantine_one(root)
        catalog.rebuild(root)
        late = archive_capture(root, "trial02", content=b"second trial" * 40)
        catalog.journal_capture(root, late.name)
        fill(disk)
        yield root


def test_verify_on_a_full_disk_reports_its_result_and_exits_3(full_archive, capsys):
    assert main(["verify", "--archive", str(full_archive)]) == EXIT_RECORD_NOT_WRITTEN
    captured = capsys.readouterr()
    assert "OK: 3 packages" in captured.out, captured.out
    (note,) = [line for line in captured.out.splitlines() if line.startswith("NOT WRITTEN")]
    assert note.startswith("NOT WRITTEN the catalog was not brought up to date on disk") and "No space left" in note
    assert "audit record could not be written" in captured.err and "No space left on device" in captured.err
    assert "Traceback" not in captured.err
    # Nothing was lost: the catalog's pending entry waits for a disk with room.
    assert catalog.has_pending(full_archive)


def test_verify_on_a_full_disk_names_what_changed_and_exits_1(full_archive, capsys):
    package = next(p for p in (full_archive / "captures").iterdir())
    original = next((package / "data" / "original").iterdir())
    data = bytearray(original.read_bytes())
    data[0] ^= 0x01
    original.write_bytes(bytes(data))  # same size: fits on the full disk
    assert main(["verify", "--archive", str(full_archive), "--no-record"]) == 1
    assert f"CHANGED  captures/{package.name}/data/original/{original.name}" in capsys.readouterr().out


def test_the_scheduled_audit_on_a_full_disk_returns_its_result(full_archive):
    report = verify_archive(full_archive)  # record=True, as the weekly deployment runs it
    assert report.ok, format_report(report)
    assert any(what.startswith("the audit record under") and "No space left on device" in what
               for what in report.not_written), report.not_written
    assert not list((full_archive / "audits").glob("*.json"))


def test_anchoring_an_old_archive_on_a_full_disk_says_what_was_not_written(full_archive, capsys):
    log = full_archive / anchors.LOG_LOCATION
    log.unlink()
    fill(full_archive.parent, "more")  # the log's pages freed above are taken again
    code = main(["verify", "--archive", str(full_archive), "--no-record", "--anchor-existing"])
    out = capsys.readouterr().out
    assert code == EXIT_RECORD_NOT_WRITTEN, out
    assert "NOT WRITTEN anchors of 2 bag(s)" in out


def test_a_record_that_cannot_be_filed_does_not_stop_the_audit(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    archive_capture(root)
    catalog.rebuild(root)

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(catalog, "record_audit", no_space)
    report = verify_archive(root)
    assert report.ok and report.not_written == [
        f"the audit record under {root.resolve() / 'audits'}: No space left on device"]


def test_an_archive_without_its_lock_file_on_a_disk_with_no_inode_left_is_audited(tmp_path, capsys):
    """A copy made without its dotfiles onto a full disk: the lock file cannot be made,
    and none exists, so no writer uses the root; the audit reads it unlocked."""
    source = tmp_path / "source"
    archive_capture(source, "trial01")
    catalog.rebuild(source)
    mountpoint = tmp_path / "disk"
    mountpoint.mkdir()
    mounted = _run("mount", "-t", "tmpfs", "-o", "size=8m,nr_inodes=200", "tmpfs", str(mountpoint))
    if mounted.returncode != 0:
        pytest.fail(f"cannot mount a tmpfs at {mountpoint}: {mounted.stderr.strip()}", pytrace=False)
    try:
        root = mountpoint / "arch"
        shutil.copytree(source, root, ignore=shutil.ignore_patterns(catalog.LOCK_NAME))
        for i in itertools.count():  # take every inode left
            try:
                (mountpoint / f"f{i}").touch()
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
        assert main(["verify", "--archive", str(root), "--no-record"]) == 0
        captured = capsys.readouterr()
        assert "OK: 1 package" in captured.out, captured.out + captured.err
        assert not (root / catalog.LOCK_NAME).exists()
    finally:
        if _run("umount", str(mountpoint)).returncode != 0:
            _run("umount", "-l", str(mountpoint))
