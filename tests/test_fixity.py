"""Fixity audits: every changed, missing or extra file is named; audits reach the catalog."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import bagit
import pytest

from archive import anchors, catalog
from archive.bagging import make_package_bag
from archive.fixity import format_report, verify_archive
from archive.store import ArchiveStore
from flows.cli import main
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
    _, audits = catalog.query(archive, "SELECT audit_id, n_checked, n_problems, ok FROM audits "
                                       "ORDER BY started_utc, audit_id")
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
    catalog.record_quarantine(root, staged.sha256, failed=True)  # as the ingest does
    assert folder.parent.name == "failed"
    assert verify_archive(root, record=False).checked == [f"failed/{folder.name}"]
    flip_byte(folder / "retry.c3d")
    report = verify_archive(root, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"failed/{folder.name}/retry.c3d", "changed")]


# -- the anchor log: changes carried through new manifests, and the log itself --------

def remanifest(package: Path, *, performer: str | None = None, derived_file: str | None = None) -> None:
    """Change a bag the way a careful hand would: edit, then let bagit re-make its manifests."""
    bag = bagit.Bag(str(package))
    if performer is not None:
        bag.info["Performer"] = performer
    if derived_file is not None:
        (package / derived_file).write_bytes(b"a quietly different derived file")
    bag.save(manifests=derived_file is not None)
    bagit.Bag(str(package)).validate()  # the bag agrees with itself


def problems_of(report) -> set[tuple[str, str]]:
    return {(p.path, p.problem) for p in report.problems}


def test_an_edited_bag_info_re_manifested_and_rebuilt_into_the_catalog_is_caught(archive):
    package = sorted((archive / "captures").iterdir())[0]
    loc = f"captures/{package.name}"
    log_before = (archive / anchors.LOG_LOCATION).read_bytes()
    remanifest(package, performer="someone else")
    catalog.rebuild(archive)
    assert (archive / anchors.LOG_LOCATION).read_bytes() == log_before, "rebuild must never touch the log"
    report = verify_archive(archive, record=False)
    assert not report.ok
    assert (f"{loc}/bag-info.txt", "remanifested") in problems_of(report), format_report(report)
    # The rebuilt catalog took the bag's new tagmanifest: it disagrees with the log.
    assert (loc, "catalog") in problems_of(report)
    assert "laundered" in format_report(report)


def test_a_derived_file_changed_and_re_listed_is_caught(archive):
    package = sorted((archive / "captures").iterdir())[1]
    loc = f"captures/{package.name}"
    remanifest(package, derived_file="data/derived/v-0000000000000001/markers.bin")
    report = verify_archive(archive, record=False)
    assert (f"{loc}/manifest-sha256.txt", "remanifested") in problems_of(report), format_report(report)
    assert {p.location for p in report.problems} == {loc}


def test_a_deleted_tagmanifest_is_one_missing_file(archive):
    package = sorted((archive / "captures").iterdir())[0]
    loc = f"captures/{package.name}"
    (package / "tagmanifest-sha256.txt").unlink()
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"{loc}/tagmanifest-sha256.txt", "missing")]


def test_a_deleted_tagmanifest_does_not_hide_an_edited_tag_file(archive):
    package = sorted((archive / "captures").iterdir())[0]
    loc = f"captures/{package.name}"
    (package / "tagmanifest-sha256.txt").unlink()
    (package / "bag-info.txt").write_text((package / "bag-info.txt").read_text() + "Note: added by hand\n")
    report = verify_archive(archive, record=False)
    assert problems_of(report) == {(f"{loc}/tagmanifest-sha256.txt", "missing"), (f"{loc}/bag-info.txt", "changed")}


def log_lines(root: Path) -> list[bytes]:
    return (root / anchors.LOG_LOCATION).read_bytes().splitlines(keepends=True)


def test_every_commit_is_anchored_and_chained(archive):
    lines = log_lines(archive)
    entries = [json.loads(line) for line in lines]
    assert [e["event"] for e in entries] == ["archived", "archived"]
    assert entries[0]["prev_sha256"] == "0" * 64
    assert entries[1]["prev_sha256"] == hashlib.sha256(lines[0]).hexdigest()
    for entry in entries:
        package = archive / "captures" / entry["capture_id"]
        assert entry["tagmanifest_sha256"] == hashlib.sha256(
            (package / "tagmanifest-sha256.txt").read_bytes()).hexdigest()
        assert set(entry["tag_files"]) == {"bagit.txt", "bag-info.txt", "manifest-sha256.txt", "capture.json"}


def test_an_edited_line_breaks_the_chain(archive):
    lines = log_lines(archive)
    entry = json.loads(lines[0])
    entry["utc"] = "2020-01-01T00:00:00.000000Z"
    edited = json.dumps(entry, sort_keys=True, separators=(",", ":")).encode() + b"\n"
    (archive / anchors.LOG_LOCATION).write_bytes(edited + b"".join(lines[1:]))
    report = verify_archive(archive, record=False)
    assert (f"{anchors.LOG_LOCATION}:2", "chain") in problems_of(report), format_report(report)


def test_a_deleted_line_breaks_the_chain_and_unanchors_its_bag(archive):
    lines = log_lines(archive)
    (archive / anchors.LOG_LOCATION).write_bytes(b"".join(lines[1:]))
    report = verify_archive(archive, record=False)
    gone = json.loads(lines[0])["capture_id"]
    assert (f"{anchors.LOG_LOCATION}:1", "chain") in problems_of(report), format_report(report)
    assert (f"captures/{gone}", "unanchored") in problems_of(report)


def test_a_cut_tail_is_caught_against_the_last_recorded_audit(archive):
    assert verify_archive(archive).ok  # recorded: it saw two lines
    lines = log_lines(archive)
    (archive / anchors.LOG_LOCATION).write_bytes(lines[0])
    report = verify_archive(archive, record=False)
    dropped = json.loads(lines[1])["capture_id"]
    assert (anchors.LOG_LOCATION, "chain") in problems_of(report), format_report(report)
    assert (f"captures/{dropped}", "unanchored") in problems_of(report)


def test_a_deleted_audits_folder_is_audit_history_missing(archive):
    assert verify_archive(archive).ok
    shutil.rmtree(archive / "audits")
    catalog.rebuild(archive)
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(anchors.LOG_LOCATION, "missing")]
    assert "audit history missing" in format_report(report)


def test_an_archive_from_before_anchoring_is_anchored_on_request(archive, capsys):
    (archive / anchors.LOG_LOCATION).unlink()  # as an archive written before the log existed
    assert main(["verify", "--archive", str(archive), "--no-record"]) == 1
    assert "--anchor-existing" in capsys.readouterr().out
    assert main(["verify", "--archive", str(archive), "--no-record", "--anchor-existing"]) == 0
    out = capsys.readouterr().out
    assert "ANCHORED 2 bag(s)" in out
    assert [json.loads(line)["event"] for line in log_lines(archive)] == ["anchored-existing"] * 2
    assert main(["verify", "--archive", str(archive), "--no-record"]) == 0
    # From now on a laundered change is caught.
    remanifest(sorted((archive / "captures").iterdir())[0], performer="someone else")
    assert main(["verify", "--archive", str(archive), "--no-record"]) == 1
    assert "REMANIFESTED" in capsys.readouterr().out


def test_anchor_existing_does_not_anchor_a_bag_that_fails(archive):
    (archive / anchors.LOG_LOCATION).unlink()
    package = sorted((archive / "captures").iterdir())[0]
    flip_byte(package / "data" / "original" / "trial01.c3d")
    report = verify_archive(archive, record=False, anchor_existing=True)
    assert report.anchored == [f"captures/{sorted((archive / 'captures').iterdir())[1].name}"]
    assert (f"captures/{package.name}", "unanchored") in problems_of(report)


def test_a_bag_the_log_does_not_know_is_unanchored(archive):
    package = sorted((archive / "captures").iterdir())[0]
    lines = [line for line in log_lines(archive) if json.loads(line)["capture_id"] != package.name]
    # A log rewritten without the bag, its chain made whole again, as a careful hand would.
    entry = json.loads(lines[0])
    entry["prev_sha256"] = "0" * 64
    (archive / anchors.LOG_LOCATION).write_bytes(
        json.dumps(entry, sort_keys=True, separators=(",", ":")).encode() + b"\n")
    report = verify_archive(archive, record=False)
    assert problems_of(report) == {(f"captures/{package.name}", "unanchored")}


def test_an_anchored_bag_gone_from_disk_and_catalog_is_missing(archive):
    package = sorted((archive / "captures").iterdir())[0]
    shutil.rmtree(package)
    catalog.rebuild(archive)  # the catalog forgets it; the log does not
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"captures/{package.name}", "missing")]


# -- the catalog against the disk --------------------------------------------------------

def test_a_bag_without_a_catalog_row_fails_the_audit(archive):
    package = archive_capture(archive, "trial03", content=b"third trial" * 30)  # never catalogued
    report = verify_archive(archive, record=False)
    assert [(p.location, p.problem) for p in report.problems] == [(f"captures/{package.name}", "catalog")]
    assert "on disk that the catalog does not list" in format_report(report)


def test_a_catalog_row_without_its_quarantine_folder_is_named_once(archive):
    folder = next((archive / "quarantine").iterdir())
    shutil.rmtree(folder)
    report = verify_archive(archive, record=False)
    assert [(p.path, p.problem) for p in report.problems] == [(f"quarantine/{folder.name}", "missing")]


def test_an_archive_whose_catalog_is_gone_fails_the_audit(archive):
    for name in catalog.SCHEMAS:
        catalog.table_path(archive, name).unlink()
    report = verify_archive(archive, record=False)
    assert [(p.location, p.problem) for p in report.problems] == [(catalog.CATALOG_FILE, "catalog")]
    assert "missing, unreadable, of an older layout or torn" in format_report(report)
