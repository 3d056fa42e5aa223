"""The catalog: incremental updates equal a rebuild from the bags, SQL queries, the lock."""

from __future__ import annotations

import json
import multiprocessing
import shutil
import time
from pathlib import Path

import bagit
import pyarrow.parquet as pq
import pytest

from archive import catalog
from archive.bagging import add_derived_version
from archive.catalog import CatalogError, archive_lock, format_json, format_table, query
from archive.fixity import verify_archive
from tests.test_bagging import SESSION, archive_capture, derived_files
from tests.test_fixity import quarantine_one

OTHER_SESSION = {**SESSION, "session_id": "s002", "performer": "dancer-9", "piece": "Swan Lake: coda",
                 "date": "2009-03-01"}


def populate(root: Path) -> dict[str, Path]:
    """An archive with two sessions, a loose capture, a quarantined file, two derived
    versions of one capture and one audit, the catalog updated after each step."""
    packages = {}
    for name, content, session in [
        ("s1_trial01", b"a" * 300, SESSION),
        ("s1_trial02", b"b" * 300, SESSION),
        ("s2_trial01", b"c" * 300, OTHER_SESSION),
        ("loose", b"d" * 300, {"kind": "loose"}),
    ]:
        packages[name] = archive_capture(root, name, content=content, session=session)
        catalog.record_capture(root, packages[name].name)
    folder = quarantine_one(root)
    catalog.record_quarantine(root, folder.name)
    outputs = root / ".staging" / "work-v2"
    derived_files(outputs, status="warnings")
    add_derived_version(root, packages["s1_trial01"].name, outputs, "v-0000000000000002",
                        {"chain": [{"stage": "gapfill", "algorithm_version": "2.0.0"}],
                         "created_utc": "2026-03-01T00:00:00Z"})
    catalog.record_capture(root, packages["s1_trial01"].name)
    assert verify_archive(root).ok
    # One failed audit, then the damage repaired and audited again.
    original = folder / "bad.c3d"
    data = original.read_bytes()
    original.write_bytes(b"X" + data[1:])
    assert not verify_archive(root).ok
    original.write_bytes(data)
    assert verify_archive(root).ok
    return packages


@pytest.fixture(scope="module")
def populated(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    root = tmp_path_factory.mktemp("populated") / "arch"
    packages = populate(root)
    return root, {k: p.name for k, p in packages.items()}


@pytest.fixture()
def archive(populated, tmp_path) -> tuple[Path, dict[str, str]]:
    """A private copy of the populated archive (tests may change it)."""
    root, names = populated
    copy = tmp_path / "arch"
    shutil.copytree(root, copy)
    return copy, names


def test_the_catalog_rebuilt_from_the_bags_equals_the_original(archive):
    root, _ = archive
    original = catalog.load(root)
    assert original["captures"].num_rows == 5
    assert original["derived"].num_rows == 5
    shutil.rmtree(root / catalog.TABLES_DIR)
    (root / catalog.CATALOG_FILE).unlink()
    rebuilt = catalog.rebuild(root)
    for name in catalog.SCHEMAS:
        assert rebuilt[name].equals(original[name]), name
        assert rebuilt[name].num_rows > 0, f"{name} should not be empty in this archive"
    assert catalog.load(root)["captures"].equals(original["captures"])


def test_catalog_contents_and_queries(archive):
    root, packages = archive
    cols, rows = query(root, "SELECT session_id, performer, piece, n_captures FROM sessions ORDER BY session_id")
    assert cols == ["session_id", "performer", "piece", "n_captures"]
    assert rows == [
        (packages["loose"], None, None, 1),
        ("s001", "dancer-7", "Giselle, Act II: variation", 2),
        ("s002", "dancer-9", "Swan Lake: coda", 1),
    ]
    _, rows = query(root, "SELECT performer, n_sessions, n_captures FROM performers ORDER BY performer")
    assert rows == [("dancer-7", 1, 2), ("dancer-9", 1, 1)]
    _, rows = query(root, "SELECT piece, n_captures FROM pieces ORDER BY piece")
    assert rows == [("Giselle, Act II: variation", 2), ("Swan Lake: coda", 1)]
    _, rows = query(root, f"SELECT version_key, stages, validation_status FROM derived "
                          f"WHERE capture_id = '{packages['s1_trial01']}' ORDER BY version_key")
    assert rows == [("v-0000000000000001", "ingest@1.0.0", "ok"), ("v-0000000000000002", "gapfill@2.0.0", "warnings")]
    _, rows = query(root, "SELECT status, count(*), min(fixity_status), max(fixity_status) FROM catalog "
                          "GROUP BY status ORDER BY status")
    assert rows == [("archived", 4, "ok", "ok"), ("quarantined", 1, "ok", "ok")]
    _, rows = query(root, "SELECT count(*), sum(n_problems), count(*) FILTER (WHERE ok) FROM audits")
    assert rows == [(3, 1, 2)]
    _, rows = query(root, "SELECT problem, path LIKE 'quarantine/%/bad.c3d' FROM fixity_problems")
    assert rows == [("changed", True)]
    _, rows = query(root, "SELECT n_derived, latest_version_key FROM captures WHERE capture_id = "
                          f"'{packages['s1_trial01']}'")
    assert rows == [(2, "v-0000000000000002")]
    _, rows = query(root, "SELECT quarantine_reason, original_file FROM captures WHERE status = 'quarantined'")
    assert rows == [("no frames", "bad.c3d")]


def test_formatters_print_a_table_and_json(archive):
    root, _ = archive
    cols, rows = query(root, "SELECT capture_id, performer, n_derived FROM captures WHERE status = 'archived' "
                             "ORDER BY capture_id")
    text = format_table(cols, rows)
    lines = text.splitlines()
    assert lines[0].split() == ["capture_id", "performer", "n_derived"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    assert lines[-1] == "(4 rows)"
    assert "dancer-7" in text
    data = json.loads(format_json(cols, rows))
    assert len(data) == 4 and set(data[0]) == {"capture_id", "performer", "n_derived"}


def test_queries_cannot_reach_files_and_bad_sql_is_reported(archive, tmp_path):
    root, _ = archive
    with pytest.raises(CatalogError):
        query(root, "SELECT * FROM read_csv('/etc/passwd')")
    with pytest.raises(CatalogError):
        query(root, f"COPY captures TO '{tmp_path / 'leak.csv'}'")
    assert not (tmp_path / "leak.csv").exists()
    with pytest.raises(CatalogError, match="query failed"):
        query(root, "SELEKT 1")
    # A statement that would change the catalog is refused, not run on a copy in silence.
    before = (root / catalog.CATALOG_FILE).read_bytes()
    with pytest.raises(catalog.QueryRefused, match="only reading statements"):
        query(root, "DELETE FROM captures")
    assert (root / catalog.CATALOG_FILE).read_bytes() == before


def test_a_catalog_mixed_from_two_writes_is_rebuilt_not_read(tmp_path):
    root = tmp_path / "arch"
    archive_capture(root, "one")
    catalog.rebuild(root)
    stale = (root / catalog.TABLES_DIR / "derived.parquet").read_bytes()
    second = archive_capture(root, "two", content=b"another" * 20)
    catalog.record_capture(root, second.name)
    # A writer killed after replacing only some tables leaves one from the last write.
    (root / catalog.TABLES_DIR / "derived.parquet").write_bytes(stale)
    tables = catalog.load(root)
    assert tables["derived"].num_rows == 2
    generations = {pq.read_metadata(catalog.table_path(root, n)).metadata[b"catalog_generation"]
                   for n in catalog.SCHEMAS}
    assert len(generations) == 1


def test_hostile_names_never_leave_the_root(tmp_path):
    root = tmp_path / "arch"
    hostile = {"session_id": "../../../x", "performer": "/etc/passwd", "piece": "a\x00b", "date": "y" * 5000,
               "licence": "..", "marker_set": "\n"}
    package = archive_capture(root, "hostile", session=hostile)
    catalog.record_capture(root, package.name)
    for bad in ("../../etc", "/etc/passwd", "a\x00b", "z" * 5000):
        with pytest.raises(FileNotFoundError):
            catalog.record_capture(root, bad)
        with pytest.raises(FileNotFoundError):
            catalog.record_quarantine(root, bad)
    written = catalog.record_audit(root, {"audit_id": "../../escape\x00", "checked": [], "problems": []})
    assert written.parent == (root / catalog.AUDITS_DIR).resolve()
    strays = [p.name for p in tmp_path.iterdir() if p.name != "arch" and not p.name.startswith("in-")]
    assert strays == [], "nothing may be written beside the archive root"
    _, rows = query(root, "SELECT session_id, performer, piece FROM captures WHERE status = 'archived'")
    assert rows == [("../../../x", "/etc/passwd", "a\x00b")]


def _locked_worker(root: str, log: str, rounds: int) -> None:
    import os

    for _ in range(rounds):
        with archive_lock(root):
            with open(log, "a") as handle:
                handle.write(f"start {os.getpid()}\n")
                handle.flush()
                time.sleep(0.005)
                handle.write(f"end {os.getpid()}\n")


def test_concurrent_processes_are_serialised_by_the_lock(tmp_path):
    root, log = tmp_path / "arch", tmp_path / "log.txt"
    ctx = multiprocessing.get_context("fork")
    workers = [ctx.Process(target=_locked_worker, args=(str(root), str(log), 10)) for _ in range(4)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(30)
    assert [w.exitcode for w in workers] == [0, 0, 0, 0]
    lines = log.read_text().splitlines()
    assert len(lines) == 80
    for start, end in zip(lines[::2], lines[1::2], strict=True):
        assert start.startswith("start ") and end == "end " + start.split()[1], "two holders overlapped"


def _ingest_worker(root: str, index: int) -> None:
    package = archive_capture(Path(root), f"par{index:02d}", content=f"capture {index}".encode() * 30)
    catalog.record_capture(root, package.name)


def test_concurrent_catalog_writers_lose_no_update(tmp_path):
    root = tmp_path / "arch"
    ctx = multiprocessing.get_context("fork")
    workers = [ctx.Process(target=_ingest_worker, args=(str(root), i)) for i in range(6)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(60)
    assert [w.exitcode for w in workers] == [0] * 6
    _, rows = query(root, "SELECT count(*) FROM captures")
    assert rows == [(6,)]
    assert catalog.load(root)["captures"].equals(catalog.build(root)["captures"])


def test_the_lock_is_reentrant_and_refuses_an_upgrade(tmp_path):
    with archive_lock(tmp_path), archive_lock(tmp_path), archive_lock(tmp_path, shared=True):
        assert (tmp_path / catalog.LOCK_NAME).exists()
    with archive_lock(tmp_path, shared=True), pytest.raises(RuntimeError, match="upgrade"):
        with archive_lock(tmp_path):
            pass


def test_a_failed_original_is_listed_until_its_retry_is_archived(tmp_path):
    from archive.store import ArchiveStore

    root = tmp_path / "arch"
    store = ArchiveStore(root)
    content = b"retried capture" * 20
    source = tmp_path / "in-retry" / "retry.c3d"
    source.parent.mkdir()
    source.write_bytes(content)
    folder = store.quarantine_staged(store.stage_original(source), {"status": "error", "errors": ["internal"]},
                                     failed=True)
    catalog.record_quarantine(root, folder.name, failed=True)
    _, rows = query(root, "SELECT status, location FROM captures")
    assert rows == [("failed", f"failed/{folder.name}")]
    store.clear_failed(folder.name)
    package = archive_capture(root, "retry", content=content)
    catalog.record_capture(root, package.name)
    _, rows = query(root, "SELECT status, capture_id FROM captures")
    assert rows == [("archived", package.name)]
    assert catalog.load(root)["captures"].equals(catalog.build(root)["captures"])


def test_bag_info_reads_the_tags_bagit_reads_and_nothing_from_a_non_bag(tmp_path):
    package = archive_capture(tmp_path / "arch")
    # A tag given twice is kept as a list, as bagit keeps it.
    with open(package / "bag-info.txt", "a", encoding="utf-8") as info:
        info.write("Internal-Sender-Identifier: first\nInternal-Sender-Identifier: second\n")
    expected = dict(bagit.Bag(str(package)).info)
    assert expected["Internal-Sender-Identifier"] == ["first", "second"]
    assert catalog._bag_info(package) == expected and expected["Payload-Oxum"]

    assert catalog._bag_info(tmp_path / "not-a-bag") == {}
    undeclared = tmp_path / "undeclared"
    undeclared.mkdir()
    (undeclared / "bagit.txt").write_text("BagIt-Version: 1.0\n", encoding="utf-8")
    (undeclared / "bag-info.txt").write_text("Payload-Oxum: 1.1\n", encoding="utf-8")
    assert catalog._bag_info(undeclared) == {}
