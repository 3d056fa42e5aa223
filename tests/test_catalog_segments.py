"""Catalog segments: a fold appends its own rows without reading or rewriting the
tables, readers apply the segments in order, and the tables are written afresh once the
segments hold a quarter of their rows; whatever happens, the catalog equals a rebuild."""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from archive import catalog
from archive.catalog import CatalogError
from tests.test_bagging import archive_capture
from tests.test_fixity import quarantine_one


def _archive_with(root: Path, n: int) -> list[str]:
    """An archive of ``n`` captures with a catalog written once, at the end."""
    names = [archive_capture(root, f"t{i:02d}", content=bytes([65 + i]) * 300).name for i in range(n)]
    catalog.rebuild(root)
    return names


def _add_and_fold(root: Path, i: int) -> str:
    package = archive_capture(root, f"new{i:02d}", content=bytes([97 + i]) * 301)
    catalog.journal_capture(root, package.name)
    assert catalog.apply_journal(root) == 1
    return package.name


def _segments(root: Path) -> list[Path]:
    return [path for path, _ in catalog._segment_files(root)]


def _sorted(table):
    return table.sort_by([(k, "ascending") for k in table.column_names if k not in ("fixity_checked_utc",)])


def _assert_equals_rebuild(root: Path) -> None:
    loaded, built = catalog.load(root), catalog.build(root)
    for name in catalog.SCHEMAS:
        assert _sorted(loaded[name]).equals(_sorted(built[name])), name


def test_a_fold_appends_a_segment_and_leaves_the_tables_alone(tmp_path):
    root = tmp_path / "arch"
    _archive_with(root, 3)
    before = {name: catalog.table_path(root, name).read_bytes() for name in catalog.SCHEMAS}
    new = _add_and_fold(root, 0)
    assert {name: catalog.table_path(root, name).read_bytes() for name in catalog.SCHEMAS} == before
    (segment,) = _segments(root)
    assert segment.name.split("-")[1] == "1"  # its row count, in its name
    _, rows = catalog.query(root, "SELECT capture_id FROM captures ORDER BY capture_id")
    assert new in {r[0] for r in rows} and len(rows) == 4
    _assert_equals_rebuild(root)


def test_a_fold_reads_no_row_of_the_tables(tmp_path, monkeypatch):
    """What makes an append cost the same at any archive size: the fold touches only
    the tables' footers (their generation tag and row count), never their rows."""
    root = tmp_path / "arch"
    _archive_with(root, 3)

    def no_rows(*args, **kwargs):
        raise AssertionError("a fold read the catalog's rows")

    monkeypatch.setattr(pq, "ParquetFile", no_rows)
    monkeypatch.setattr(pq, "read_table", no_rows)
    _add_and_fold(root, 0)
    _add_and_fold(root, 1)
    monkeypatch.undo()
    assert len(_segments(root)) == 2
    _assert_equals_rebuild(root)


def test_the_tables_are_written_afresh_once_segments_hold_a_quarter_of_their_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(catalog, "COMPACT_MIN_ROWS", 2)
    root = tmp_path / "arch"
    _archive_with(root, 8)
    first = catalog.table_path(root, "captures").read_bytes()
    _add_and_fold(root, 0)  # 1 row in segments: not yet
    assert catalog.table_path(root, "captures").read_bytes() == first
    _add_and_fold(root, 1)  # 2 rows = a quarter of 8: the tables are rewritten
    assert not _segments(root)
    assert pq.read_metadata(catalog.table_path(root, "captures")).num_rows == 10
    _assert_equals_rebuild(root)


def test_the_running_count_decides_the_rewrite_and_is_recounted_when_lost(tmp_path, monkeypatch):
    monkeypatch.setattr(catalog, "COMPACT_MIN_ROWS", 3)
    root = tmp_path / "arch"
    _archive_with(root, 4)
    _add_and_fold(root, 0)
    count = catalog.segments_path(root) / catalog.SEGMENT_COUNT_FILE
    assert json.loads(count.read_text())["rows"] == 1
    _add_and_fold(root, 1)
    assert json.loads(count.read_text())["rows"] == 2
    count.unlink()  # lost: the next fold counts the segments' names instead
    _add_and_fold(root, 2)
    assert not _segments(root) and not count.exists()
    assert pq.read_metadata(catalog.table_path(root, "captures")).num_rows == 7
    _assert_equals_rebuild(root)


def test_segments_left_by_a_writer_killed_after_rewriting_the_tables_are_ignored(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    _archive_with(root, 2)
    _add_and_fold(root, 0)
    _add_and_fold(root, 1)

    def killed(root, segments):
        raise KeyboardInterrupt("killed between the new tables and the removal of the segments")

    monkeypatch.setattr(catalog, "_remove_segments", killed)
    with pytest.raises(KeyboardInterrupt):
        catalog.compact(root)
    monkeypatch.undo()
    stale = _segments(root)
    assert len(stale) == 2
    # The rewritten tables hold their rows; the segments name the older generation,
    # so no reader applies them again.
    assert catalog._segment_ops(root, catalog._stored_generation(root)) == []
    assert catalog.load(root)["captures"].num_rows == 4
    _assert_equals_rebuild(root)
    catalog.rebuild(root)
    assert not _segments(root)


def test_a_quarantined_original_and_its_later_archive_are_folded_in_order(tmp_path):
    root = tmp_path / "arch"
    _archive_with(root, 1)
    folder = quarantine_one(root)
    catalog.journal_quarantine(root, folder.name)
    catalog.apply_journal(root)
    assert ("quarantined", f"quarantine/{folder.name}") in catalog.query(
        root, "SELECT status, location FROM captures")[1]
    # The quarantine folder goes (requeued and archived elsewhere, say): its row goes.
    shutil.rmtree(folder)
    catalog.journal_quarantine(root, folder.name)
    catalog.apply_journal(root)
    assert len(_segments(root)) == 2
    _assert_equals_rebuild(root)


def test_an_unreadable_segment_is_named(tmp_path):
    root = tmp_path / "arch"
    _archive_with(root, 1)
    _add_and_fold(root, 0)
    (segment,) = _segments(root)
    segment.write_text("{ not json")
    with pytest.raises(CatalogError, match=segment.name):
        catalog.load(root)


def _one_by_one(captures, derived, ops):
    """The reference: each op applied to the whole list in turn."""
    for op in ops:
        ids, shas, locations = set(op["drop_capture_ids"]), set(op["drop_sha256"]), set(op["drop_locations"])
        captures = [r for r in captures if not (r["capture_id"] in ids or r["sha256"] in shas
                                                or r["location"] in locations)] + op["captures"]
        derived = [r for r in derived if r["capture_id"] not in ids] + op["derived"]
    return captures, derived


@pytest.mark.parametrize("seed", range(40))
def test_resolving_all_ops_at_once_equals_applying_them_one_by_one(seed):
    rng = random.Random(seed)
    ids, shas = [f"c{i}" for i in range(6)], [f"{i:064x}" for i in range(6)]

    def capture_row():
        kind = rng.choice(["captures", "quarantine", "failed"])
        sha = rng.choice(shas)
        capture_id = rng.choice(ids) if kind == "captures" else None
        return {"capture_id": capture_id, "sha256": sha,
                "location": f"captures/{capture_id}" if capture_id else f"{kind}/{sha}", "n": rng.random()}

    def op():
        rows = [capture_row() for _ in range(rng.randint(0, 2))]
        return {"drop_capture_ids": rng.sample(ids, rng.randint(0, 2)),
                "drop_sha256": rng.sample(shas, rng.randint(0, 1)),
                "drop_locations": ([r["location"] for r in rows]
                                   + [f"quarantine/{rng.choice(shas)}"] * rng.randint(0, 1)),
                "captures": rows,
                "derived": [{"capture_id": r["capture_id"], "v": rng.random()} for r in rows if r["capture_id"]]}

    base = [capture_row() for _ in range(8)]
    base_derived = [{"capture_id": rng.choice(ids), "v": rng.random()} for _ in range(8)]
    ops = [op() for _ in range(rng.randint(1, 12))]
    got = catalog._resolve(base, base_derived, ops)
    want = _one_by_one(base, base_derived, ops)

    def key(rows):
        return sorted(map(repr, rows))

    assert key(got[0]) == key(want[0]) and key(got[1]) == key(want[1])


def test_tables_of_an_older_layout_are_rebuilt_with_todays_columns(tmp_path):
    """A catalog written before a column was added (here: without qc_verdict) is not
    read as it is: a query naming the new column would fail on it."""
    root = tmp_path / "arch"
    _archive_with(root, 2)
    path = catalog.table_path(root, "captures")
    old = pq.read_table(path)
    pq.write_table(old.drop_columns(["qc_verdict"]).replace_schema_metadata(old.schema.metadata), path)
    assert catalog._stored_generation(root) is None
    columns, rows = catalog.query(root, "SELECT capture_id, qc_verdict FROM captures")
    assert columns == ["capture_id", "qc_verdict"] and len(rows) == 2
    assert "qc_verdict" in pq.read_schema(path).names


def test_catalog_compact_leaves_a_table_file_complete_on_its_own(tmp_path, capsys):
    from flows.cli import main

    root = tmp_path / "arch"
    _archive_with(root, 3)
    added = {_add_and_fold(root, i) for i in range(2)}
    on_its_own = pq.read_table(catalog.table_path(root, "captures")).column("capture_id").to_pylist()
    assert not added & set(on_its_own)  # behind, until the segments are folded into it
    assert main(["catalog", "--archive", str(root), "--compact"]) == 0
    assert "2 segments folded in" in capsys.readouterr().out
    assert not _segments(root)
    on_its_own = pq.read_table(catalog.table_path(root, "captures")).column("capture_id").to_pylist()
    assert added <= set(on_its_own) and len(on_its_own) == 5
    _assert_equals_rebuild(root)
    with pytest.raises(SystemExit) as both:  # one or the other
        main(["catalog", "--archive", str(root), "--compact", "--rebuild"])
    assert both.value.code == 2


def test_compact_lists_the_segments_folder_once(tmp_path, monkeypatch):
    root = tmp_path / "arch"
    _archive_with(root, 3)
    for i in range(2):
        _add_and_fold(root, i)
    listings = []
    listed = catalog._segment_files

    def counted(root):
        listings.append(root)
        return listed(root)

    monkeypatch.setattr(catalog, "_segment_files", counted)
    assert catalog.compact(root) == 2
    assert len(listings) == 1
    monkeypatch.undo()
    assert not _segments(root)
    _assert_equals_rebuild(root)
