"""Auditing an archive on a read-only mount: readers need no write access."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from archive import catalog
from flows.cli import EXIT_RECORD_NOT_WRITTEN, main
from flows.pipeline import archive_paths
from synthetic.session import write_session
from tests.readonly import read_only_view

pytestmark = pytest.mark.flow

SQL = "SELECT capture_id, status FROM captures ORDER BY capture_id"


@pytest.fixture(scope="module")
def archive(prefect_harness, tmp_path_factory) -> Path:
    session = write_session(tmp_path_factory.mktemp("inbox"), seed=4, n_trials=1, trial_seconds=2.0,
                            static_seconds=1.0)
    root = tmp_path_factory.mktemp("archive")
    results = archive_paths(paths=[str(session)], archive_root=str(root))
    assert [r["status"] for r in results] == ["archived", "archived"]
    return root


@pytest.fixture
def read_only(archive, tmp_path) -> Path:
    with read_only_view(archive, tmp_path / "ro") as root:
        yield root


def test_verify_without_a_record_passes_on_a_read_only_root(read_only, capsys):
    assert main(["verify", "--archive", str(read_only), "--no-record"]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("OK: 2 packages")
    assert "Traceback" not in captured.err


def test_verify_says_the_record_could_not_be_written(read_only, capsys):
    assert main(["verify", "--archive", str(read_only)]) == EXIT_RECORD_NOT_WRITTEN
    captured = capsys.readouterr()
    assert captured.out.startswith("OK: 2 packages")
    assert "audit record could not be written" in captured.err and "Read-only file system" in captured.err


def test_verify_records_elsewhere(read_only, tmp_path, capsys):
    record = tmp_path / "audit.json"
    assert main(["verify", "--archive", str(read_only), "--record-to", str(record), "--json"]) == 0
    written = json.loads(record.read_text())
    assert written["ok"] is True and len(written["checked"]) == 2
    assert json.loads(capsys.readouterr().out)["audit_id"] == written["audit_id"]
    # An existing file is never overwritten.
    assert main(["verify", "--archive", str(read_only), "--record-to", str(record)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert json.loads(record.read_text()) == written


def test_query_reads_a_read_only_root(read_only, capsys):
    assert main(["query", "--archive", str(read_only), "--json", SQL]) == 0
    assert [r["status"] for r in json.loads(capsys.readouterr().out)] == ["archived", "archived"]


def test_query_without_lock_file_or_tables_builds_in_memory(archive, tmp_path, capsys, caplog):
    # A copy as it might come off another machine: no lock file, no catalog tables,
    # one capture still pending in the journal.
    copy = tmp_path / "copy"
    shutil.copytree(archive, copy)
    tables = catalog.load(copy)
    (copy / catalog.LOCK_NAME).unlink()
    for name in catalog.SCHEMAS:
        catalog.table_path(copy, name).unlink()
    with read_only_view(copy, tmp_path / "ro") as root:
        assert main(["query", "--archive", str(root), "--json", SQL]) == 0
        rows = json.loads(capsys.readouterr().out)
        assert [r["capture_id"] for r in rows] == sorted(tables["captures"].column("capture_id").to_pylist())
        assert catalog.load(root)["captures"].num_rows == 2
    assert "reading it without the archive lock" in caplog.text
    assert not (copy / catalog.LOCK_NAME).exists()


def test_query_folds_pending_entries_in_memory(archive, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(archive, copy)
    victim = sorted(p.name for p in (copy / "captures").iterdir())[0]
    # The catalog as a writer killed before folding its last capture left it.
    tables = catalog.load(copy)
    captures = tables["captures"].to_pylist()
    tables = catalog.assemble([r for r in captures if r["capture_id"] != victim],
                              [r for r in tables["derived"].to_pylist() if r["capture_id"] != victim],
                              catalog.read_audits(copy))
    catalog._write_tables(copy, tables)
    catalog.journal_capture(copy, victim)
    with read_only_view(copy, tmp_path / "ro") as root:
        assert main(["query", "--archive", str(root), "--json", SQL]) == 0
        assert victim in [r["capture_id"] for r in json.loads(capsys.readouterr().out)]
    assert catalog.has_pending(copy)
