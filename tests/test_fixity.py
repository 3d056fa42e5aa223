"""Fixity audits: every changed, missing or extra file is named; audits reach the catalog."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from archive import catalog
from archive.bagging import make_package_bag
from archive.fixity import format_report, verify_archive
from archive.store import ArchiveStore
from tests.test_bagging import all_files, archive_capture, flip_byte


def quarantine_one(root: Path, content: bytes = b"refused bytes" * 10) -> Path:
    store = ArchiveStore(root)
    source = root.parent / "refused" / "bad.c3d"
    source.parent.mkdir(parents=True, exist_ok=True)
    source.write_bytes(content)
    staged = store.stage_original(source)
    return store.quarantine_staged(staged, {"status": "error", "path": str(source),
                                            "errors": [{"message": "no frames"}]})


@pytest.fixture()
def archive(tmp_path) -> Path:
    root = tmp_path / "arch"
    archive_capture(root, "trial01")
    archive_capture(root, "trial02", content=b"second trial" * 40)
    quarantine_one(root)
    catalog.rebuild(root)
    return root


def named(report) -> set[str]:
    return {p.path for p in report.problems}


def test_an_intact_archive_verifies(archive):
    report = verify_archive(archive, record=False)
    assert report.ok, format_report(report)
    assert len(report.checked) == 3
    assert report.n_files == 2 * 8 + 1  # 4 payload + 4 tag entries per bag, 1 quarantined original
    assert report.n_bytes > 0


def test_a_flipped_byte_in_any_file_of_a_bag_is_named(archive):
    package = next((archive / "captures").iterdir())
    for path in all_files(package):
        rel = f"captures/{package.name}/{path.relative_to(package).as_posix()}"
        flip_byte(path)
        report = verify_archive(archive, record=False)
        flip_byte(path)
        assert not report.ok
        assert rel in named(report), f"{rel} not named in:\n{format_report(report)}"
        assert {p.location for p in report.problems} == {f"captures/{package.name}"}
    assert verify_archive(archive, record=False).ok


def test_missing_and_extra_files_are_named(archive):
    package = sorted((archive / "captures").iterdir())[0]
    loc = f"captures/{package.name}"
    (package / "data" / "derived" / "v-0000000000000001" / "markers.bin").unlink()
    (package / "data" / "stray.bin").write_bytes(b"x")
    (package / "notes.txt").write_text("not in the tagmanifest")
    report = verify_archive(archive, record=False)
    problems = {(p.path, p.problem) for p in report.problems}
    assert (f"{loc}/data/derived/v-0000000000000001/markers.bin", "missing") in problems
    assert (f"{loc}/data/stray.bin", "extra") in problems
    assert (f"{loc}/notes.txt", "extra") in problems


def test_a_package_the_catalog_lists_but_the_disk_lacks_is_missing(archive):
    package = sorted((archive / "captures").iterdir())[1]
    shutil.rmtree(package)
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"captures/{package.name}", "missing")]


def test_quarantined_originals_are_checked_against_their_folder_name(archive):
    folder = next((archive / "quarantine").iterdir())
    original = folder / "bad.c3d"
    flip_byte(original)
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"quarantine/{folder.name}/bad.c3d", "changed")]
    assert report.problems[0].expected == f"sha256:{folder.name}"
    original.unlink()
    report = verify_archive(archive, record=False)
    assert [p.problem for p in report.problems] == ["missing"]


def test_the_audit_is_recorded_in_the_catalog(archive):
    first = verify_archive(archive)
    assert first.ok
    package = sorted((archive / "captures").iterdir())[0]
    flip_byte(package / "data" / "original" / "trial01.c3d")
    second = verify_archive(archive)
    assert not second.ok
    assert (archive / "audits" / f"{second.audit_id}.json").is_file()
    _, audits = catalog.query(archive, "SELECT audit_id, n_checked, n_problems, ok FROM audits ORDER BY started_utc, audit_id")
    assert sorted(audits) == sorted([(first.audit_id, 3, 0, True), (second.audit_id, 3, 1, False)])
    _, problems = catalog.query(archive, "SELECT audit_id, path, problem FROM fixity_problems")
    assert problems == [(second.audit_id, f"captures/{package.name}/data/original/trial01.c3d", "changed")]
    _, status = catalog.query(archive, "SELECT location, fixity_status FROM captures ORDER BY location")
    assert dict(status)[f"captures/{package.name}"] == "failed"
    assert sorted(s for loc, s in status if loc != f"captures/{package.name}") == ["ok", "ok"]
    # The audit record on disk lets a rebuilt catalog keep the fixity history.
    before = catalog.load(archive)
    (archive / catalog.CATALOG_FILE).unlink()
    after = catalog.rebuild(archive)
    assert all(before[name].equals(after[name]) for name in catalog.SCHEMAS)


def test_a_real_c3d_is_bagged_and_its_corruption_named(tmp_path, shared_c3d):
    source = shared_c3d / "btk" / "optitrack_mocap36.c3d"
    assert source.is_file(), f"missing corpus file {source}"
    root = tmp_path / "arch"
    store = ArchiveStore(root)
    staged = store.stage_original(source)
    record = {"capture_id": staged.capture_id, "sha256": staged.sha256,
              "original": f"data/original/{staged.original.name}", "session": {"kind": "loose"}}
    make_package_bag(staged.staging_dir, record)
    package = store.commit(staged, record)
    catalog.record_capture(root, package.name)
    started = time.perf_counter()
    report = verify_archive(root, record=False)
    assert report.ok and report.n_bytes >= source.stat().st_size
    assert time.perf_counter() - started < 5
    flip_byte(package / "data" / "original" / staged.original.name, offset=4096)
    report = verify_archive(root, record=False)
    assert named(report) == {f"captures/{package.name}/data/original/{staged.original.name}"}


def test_originals_kept_for_a_retry_are_checked_too(tmp_path):
    root = tmp_path / "arch"
    store = ArchiveStore(root)
    source = tmp_path / "retry.c3d"
    source.write_bytes(b"processing broke on this one" * 5)
    staged = store.stage_original(source)
    folder = store.quarantine_staged(staged, {"status": "error", "errors": ["internal"]}, failed=True)
    assert folder.parent.name == "failed"
    assert verify_archive(root, record=False).checked == [f"failed/{folder.name}"]
    flip_byte(folder / "retry.c3d")
    report = verify_archive(root, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"failed/{folder.name}/retry.c3d", "changed")]
