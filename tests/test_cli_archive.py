"""The archive subcommands as staff run them: verify, query, catalog, report, reprocess."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flows.cli import main
from flows.pipeline import archive_paths
from synthetic.session import write_session

pytestmark = pytest.mark.flow


@pytest.fixture(scope="module")
def archive(prefect_harness, tmp_path_factory) -> Path:
    session = write_session(tmp_path_factory.mktemp("inbox"), seed=3, n_trials=1, trial_seconds=3.0,
                            static_seconds=1.5)
    root = tmp_path_factory.mktemp("archive")
    results = archive_paths(paths=[str(session)], archive_root=str(root))
    assert [r["status"] for r in results] == ["archived", "archived"]
    return root


def test_verify_passes_then_names_a_flipped_byte(archive, capsys, tmp_path):
    assert main(["verify", "--archive", str(archive)]) == 0
    assert "OK" in capsys.readouterr().out
    victim = next((archive / "captures").glob("*/data/derived/*/motion.bvh"))
    original = victim.read_bytes()
    flipped = bytearray(original)
    flipped[len(flipped) // 2] ^= 0x01
    victim.write_bytes(bytes(flipped))
    try:
        assert main(["verify", "--archive", str(archive)]) == 1
        out = capsys.readouterr().out
        assert str(victim.relative_to(archive / "captures" / victim.parts[-5])) in out or victim.name in out
        assert "FAILED" in out
    finally:
        victim.write_bytes(original)
    assert main(["verify", "--archive", str(archive)]) == 0


def test_query_prints_the_catalog(archive, capsys):
    assert main(["query", "--archive", str(archive), "--json",
                 "SELECT capture_id, status FROM captures ORDER BY capture_id"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["status"] for r in rows] == ["archived", "archived"]
    assert main(["query", "--archive", str(archive), "SELEC nonsense"]) == 2


def test_catalog_rebuild_gives_the_same_answers(archive, capsys):
    sql = "SELECT capture_id, sha256, status, n_derived FROM captures ORDER BY capture_id"
    assert main(["query", "--archive", str(archive), "--json", sql]) == 0
    before = json.loads(capsys.readouterr().out)
    assert main(["catalog", "--archive", str(archive), "--rebuild"]) == 0
    capsys.readouterr()
    assert main(["query", "--archive", str(archive), "--json", sql]) == 0
    assert json.loads(capsys.readouterr().out) == before


def test_report_prints_the_qc_page(archive, capsys):
    capture_id = sorted(p.name for p in (archive / "captures").iterdir())[0]
    assert main(["report", "--archive", str(archive), capture_id]) == 0
    path = Path(capsys.readouterr().out.strip())
    assert path.name == "qc.html" and "<img" in path.read_text()
    assert main(["report", "--archive", str(archive), "no-such-capture"]) == 2


def test_reprocess_dry_run_lists_nothing_when_up_to_date(archive, capsys):
    assert main(["reprocess", "--archive", str(archive), "--dry-run"]) == 0
    assert "0 of 2 captures stale" in capsys.readouterr().out


def test_commands_refuse_a_folder_that_is_not_an_archive(tmp_path, capsys):
    for command in (["verify"], ["query", "SELECT 1"], ["reprocess"], ["catalog", "--rebuild"]):
        assert main([command[0], "--archive", str(tmp_path), *command[1:]]) == 2
    assert "is not an archive" in capsys.readouterr().err
