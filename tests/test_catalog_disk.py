"""The catalog against the archive on disk: nothing moved in goes unlisted, whatever
instant a writer is killed at, and the differences are named."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from archive import catalog
from archive.bagging import make_package_bag
from archive.store import ArchiveStore
from flows import work
from flows.jobs import CaptureUnit
from tests.c3d_files import body_like, write_c3d
from tests.conftest import REPO
from tests.kill_after_move_child import KILLED_EXIT
from tests.test_bagging import archive_capture, derived_files
from tests.test_fixity import quarantine_one


def _kill_after_move(source: Path, archive: Path, where: str) -> None:
    """Archive ``source`` in a child process killed right after its move into ``where``.

    The archive has a catalog already, as any archive in use has: a reader finding
    none would rebuild it from the bags and hide what a kill loses."""
    ArchiveStore(archive)
    catalog.rebuild(archive)
    proc = subprocess.run([sys.executable, "-m", "tests.kill_after_move_child", str(source), str(archive), where],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == KILLED_EXIT, proc.stderr[-3000:]


def _locations(root: Path) -> list[tuple[str, str]]:
    return catalog.query(root, "SELECT status, location FROM captures ORDER BY location")[1]


def test_a_writer_killed_right_after_the_move_into_captures_loses_no_catalog_row(tmp_path):
    (tmp_path / "in").mkdir()
    source = write_c3d(tmp_path / "in" / "trial.c3d", body_like(n_frames=30, seed=3), list("ABCDEF"))
    archive = tmp_path / "archive"
    _kill_after_move(source, archive, "captures")
    (package,) = (archive / "captures").iterdir()
    assert (package / "bagit.txt").is_file()
    assert _locations(archive) == [("archived", f"captures/{package.name}")]
    assert catalog.disk_catalog_differences(archive) == []
    assert not catalog.has_pending(archive)
    # Ingesting the file again finds it archived, listed once.
    result = work.archive_capture(CaptureUnit(path=str(source), session={"kind": "loose"}, role="loose"),
                                  str(archive))
    assert result["status"] == "duplicate" and result["capture_id"] == package.name
    assert not any("listed again" in w for w in result["warnings"])


def test_a_writer_killed_right_after_the_move_into_quarantine_loses_no_catalog_row(tmp_path):
    (tmp_path / "in").mkdir()
    source = tmp_path / "in" / "refused.c3d"
    source.write_bytes(b"not a C3D file at all " * 40)
    archive = tmp_path / "archive"
    _kill_after_move(source, archive, "quarantine")
    (folder,) = (archive / "quarantine").iterdir()
    assert _locations(archive) == [("quarantined", f"quarantine/{folder.name}")]
    assert catalog.disk_catalog_differences(archive) == []


def _forget(root: Path, location: str) -> None:
    """The catalog as a writer killed before its journal entry (an earlier version
    wrote it after the move) left it: the location on disk, its row gone."""
    catalog.forget_location(root, location)
    assert location not in {loc for _, loc in _locations(root)}


@pytest.mark.parametrize("kind", ["archived", "quarantined"])
def test_ingest_lists_again_a_duplicate_the_catalog_lost(kind, tmp_path):
    (tmp_path / "in").mkdir()
    source = tmp_path / "in" / "trial.c3d"
    if kind == "archived":
        write_c3d(source, body_like(n_frames=30, seed=4), list("ABCDEF"))
    else:
        source.write_bytes(b"refused bytes " * 40)
    archive = tmp_path / "archive"
    job = CaptureUnit(path=str(source), session={"kind": "loose"}, role="loose")
    first = work.archive_capture(job, str(archive))
    assert first["status"] == kind
    catalog.apply_journal(archive)
    location = f"captures/{first['capture_id']}" if kind == "archived" else f"quarantine/{first['sha256']}"
    _forget(archive, location)
    assert catalog.disk_catalog_differences(archive) == [
        f"{location}: {'a bag' if kind == 'archived' else 'a folder'} on disk that the catalog does not list"]

    again = work.archive_capture(job, str(archive))
    assert again["status"] == "duplicate"
    assert f"{location} was missing from the catalog: listed again" in again["warnings"]
    assert (kind, location) in _locations(archive)
    assert catalog.disk_catalog_differences(archive) == []
    # Listed now: a third ingest has nothing to restore.
    third = work.archive_capture(job, str(archive))
    assert not any("listed again" in w for w in third["warnings"])
    assert not catalog.has_pending(archive)


def test_an_entry_written_before_the_move_waits_for_it(tmp_path):
    root = tmp_path / "archive"
    store = ArchiveStore(root)
    source = tmp_path / "in" / "trial.c3d"
    source.parent.mkdir()
    source.write_bytes(b"capture bytes " * 30)
    catalog.rebuild(root)

    staged = store.stage_original(source)
    derived_files(staged.staging_dir / "data" / "derived" / "v-0000000000000001")
    record = {"capture_id": staged.capture_id, "sha256": staged.sha256,
              "original": f"data/original/{staged.original.name}", "session": {"kind": "loose"},
              "derived": {"v-0000000000000001": {"chain": [], "created_utc": "2026-01-01T00:00:00Z"}}}
    make_package_bag(staged.staging_dir, record)
    entry = catalog.journal_capture(root, staged.capture_id, staging=staged.staging_dir)
    # Still in staging: a fold (another writer's, the flow's) must not drop the entry.
    assert catalog.apply_journal(root) == 0 and entry.exists()
    store.commit(staged, record)
    assert catalog.apply_journal(root) == 1 and not entry.exists()
    assert _locations(root) == [("archived", f"captures/{staged.capture_id}")]

    # A package discarded in staging (its move never made) leaves no entry behind.
    other = store.stage_original(tmp_path / "in" / "trial.c3d")
    entry = catalog.journal_capture(root, "never-moved-0123456789ab", staging=other.staging_dir)
    store.discard(other)
    catalog.apply_journal(root)
    assert not entry.exists() and not catalog.has_pending(root)
    # A rebuild drops only the entries it covers.
    waiting = store.stage_original(tmp_path / "in" / "trial.c3d")
    entry = catalog.journal_capture(root, "still-staged-0123456789ab", staging=waiting.staging_dir)
    catalog.rebuild(root)
    assert entry.exists()


def test_disk_catalog_differences_names_each_disagreement(tmp_path):
    root = tmp_path / "archive"
    first = archive_capture(root, "trial01")
    second = archive_capture(root, "trial02", content=b"second trial" * 40)
    refused = quarantine_one(root)
    for package in (first, second):
        catalog.record_capture(root, package.name)
    catalog.record_quarantine(root, refused.name)
    assert catalog.disk_catalog_differences(root) == []

    unlisted = archive_capture(root, "trial03", content=b"third trial" * 40)
    shutil.rmtree(first)
    (second / "bagit.txt").unlink()
    shutil.rmtree(refused)
    store = ArchiveStore(root)
    source = tmp_path / "failing" / "broke.c3d"
    source.parent.mkdir()
    source.write_bytes(b"broke on our side " * 20)
    failed = store.quarantine_staged(store.stage_original(source), {"status": "error", "errors": ["internal"]},
                                     failed=True)
    tables = sorted(p for p in root.rglob("*.parquet"))
    stamps = {p: p.stat().st_mtime_ns for p in tables}

    assert catalog.disk_catalog_differences(root) == [
        f"captures/{first.name}: listed in the catalog (archived) but not on disk",
        f"captures/{second.name}: listed in the catalog but not a bag (no bagit.txt)",
        f"captures/{unlisted.name}: a bag on disk that the catalog does not list",
        f"failed/{failed.name}: a folder on disk that the catalog does not list",
        f"quarantine/{refused.name}: listed in the catalog (quarantined) but not on disk",
    ]
    # It only reads: no table rewritten, no journal entry written.
    assert {p: p.stat().st_mtime_ns for p in tables} == stamps
    assert not catalog.has_pending(root)

    # A capture with a pending journal entry is as good as listed.
    catalog.journal_capture(root, unlisted.name)
    assert not any(unlisted.name in line for line in catalog.disk_catalog_differences(root))


def test_disk_catalog_differences_without_a_catalog(tmp_path):
    root = tmp_path / "archive"
    ArchiveStore(root)
    assert catalog.disk_catalog_differences(root) == []
    archive_capture(root, "trial01")
    (line,) = catalog.disk_catalog_differences(root)
    assert line.startswith("catalog.parquet: missing")


def test_an_entry_waits_for_a_staging_folder_whose_name_ends_in_an_underscore(tmp_path):
    """mkdtemp draws names from letters, digits and "_": one in 37 ends in "_", which a
    cleaned-up name would drop, making the package look gone before its move."""
    root = tmp_path / "archive"
    ArchiveStore(root)
    catalog.rebuild(root)
    staging = root / ".staging" / "pkg-abc123_"
    staging.mkdir(parents=True)
    entry = catalog.journal_capture(root, "trial-0123456789ab", staging=staging)
    assert catalog.apply_journal(root) == 0 and entry.exists()
    shutil.rmtree(staging)  # discarded: the move will never be
    assert catalog.apply_journal(root) == 1 and not entry.exists()
