"""The CLI on mistakes and corners: one clear line, the right exit, nothing silent."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest

from archive import catalog
from flows.cli import build_parser, main
from flows.pipeline import archive_paths
from tests.conftest import REPO, shared_c3d_dir


@pytest.fixture(scope="module")
def refused(prefect_harness, tmp_path_factory) -> tuple[Path, dict]:
    """An archive holding one quarantined file, and ingest's result for it."""
    inbox = tmp_path_factory.mktemp("inbox")
    (inbox / "broken_take.c3d").write_bytes(b"this is not a C3D file at all" * 20)
    root = tmp_path_factory.mktemp("archive")
    [result] = archive_paths(paths=[str(inbox)], archive_root=str(root))
    assert result["status"] == "quarantined" and result["capture_id"]
    return root, result


def _one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def test_an_archive_that_is_a_file_is_refused_before_prefect(tmp_path):
    a_file = tmp_path / "archive.txt"
    a_file.write_text("not a folder")
    code = ("import sys; from flows.cli import main; "
            f"rc = main(['ingest', {str(tmp_path)!r}, '--archive', {str(a_file)!r}]); "
            "sys.exit(rc if 'prefect' not in sys.modules else 99)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = _one_line(proc.stderr)
    assert str(a_file) in line and "is a file, not a folder" in line
    for command in (["verify"], ["query", "SELECT 1"], ["catalog"], ["reprocess"], ["report", "x"]):
        proc = subprocess.run([sys.executable, "-m", "flows.cli", command[0], "--archive", str(a_file), *command[1:]],
                              capture_output=True, text=True, cwd=REPO, timeout=120)
        assert proc.returncode == 2 and str(a_file) in _one_line(proc.stderr), (command, proc.stderr)


def test_compare_of_plug_in_gait_files_says_why_in_one_line(tmp_path, capsys):
    corpus = shared_c3d_dir()
    static, dynamic = corpus / "pycgm" / "Static_trial.c3d", corpus / "pycgm" / "Movement_trial.c3d"
    assert main(["compare", str(static), str(dynamic), "--out", str(tmp_path / "cmp")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(static) in line and "dense72" in line and "labels" in line
    assert not (tmp_path / "cmp" / "compare.html").exists()
    assert main(["compare", str(static), str(dynamic), "--out", str(tmp_path / "cmp"), "--full", "nope"]) == 2
    assert "unknown marker set 'nope'" in _one_line(capsys.readouterr().err)


def test_report_of_a_quarantined_capture_points_at_its_report(refused, capsys):
    root, result = refused
    for name in (result["capture_id"], result["sha256"]):
        assert main(["report", "--archive", str(root), name]) == 0
        captured = capsys.readouterr()
        path = Path(captured.out.strip())
        assert path == root / "quarantine" / result["sha256"] / "report.json"
        assert json.loads(path.read_text())["sha256"] == result["sha256"]
        assert "was quarantined, not archived" in _one_line(captured.err)
    assert main(["report", "--archive", str(root), "other-" + result["sha256"][:12]]) == 2


def test_report_open_without_a_display_says_where_the_file_is(refused, capsys, monkeypatch):
    import webbrowser

    root, result = refused
    for key in ("DISPLAY", "WAYLAND_DISPLAY", "BROWSER"):
        monkeypatch.delenv(key, raising=False)
    opened = []
    monkeypatch.setattr(webbrowser, "open", lambda url, *a, **k: opened.append(url) or False)
    assert main(["report", "--archive", str(root), result["capture_id"], "--open"]) == 0
    captured = capsys.readouterr()
    path = captured.out.strip()
    assert "no browser or display available" in captured.err and path in captured.err.splitlines()[-1]
    assert opened == []
    # With a display but no browser that works: said too.
    monkeypatch.setenv("DISPLAY", ":0")
    assert main(["report", "--archive", str(root), result["capture_id"], "--open"]) == 0
    assert opened and "no browser or display available" in capsys.readouterr().err


def test_plain_catalog_folds_pending_entries_and_summarises(refused, capsys):
    root, result = refused
    catalog.journal_quarantine(root, result["sha256"])
    assert catalog.has_pending(root)
    assert main(["catalog", "--archive", str(root)]) == 0
    out = capsys.readouterr().out
    assert "status: 1 quarantined" in out and "1 pending journal entry folded in" in out
    assert not catalog.has_pending(root)


def test_query_refuses_statements_that_do_not_read(refused, capsys):
    root, _ = refused
    assert main(["query", "--archive", str(root), "DELETE FROM captures"]) == 2
    assert "only reading statements" in _one_line(capsys.readouterr().err)
    assert main(["query", "--archive", str(root), "SELECT 1; DROP TABLE captures"]) == 2
    capsys.readouterr()
    assert main(["query", "--archive", str(root), "COPY captures TO 'x.csv'"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--csv OUT" in line and "--parquet OUT" in line
    assert not (REPO / "x.csv").exists()


def test_query_writes_csv_and_parquet_never_over_a_file(refused, tmp_path, capsys):
    root, result = refused
    sql = "SELECT sha256, status, payload_files FROM captures"
    csv_out, parquet_out = tmp_path / "rows.csv", tmp_path / "rows.parquet"
    assert main(["query", "--archive", str(root), "--csv", str(csv_out), sql]) == 0
    assert main(["query", "--archive", str(root), "--parquet", str(parquet_out), sql]) == 0
    assert "1 row written to" in capsys.readouterr().err
    from_csv = duckdb.connect().execute(f"SELECT * FROM read_csv('{csv_out}', header=true)").fetchall()
    assert [(r[0], r[1]) for r in from_csv] == [(result["sha256"], "quarantined")]
    table = pq.read_table(parquet_out)
    assert table.column_names == ["sha256", "status", "payload_files"]
    assert table.to_pylist()[0]["status"] == "quarantined"
    before = csv_out.read_bytes()
    assert main(["query", "--archive", str(root), "--csv", str(csv_out), sql]) == 2
    assert "already exists" in capsys.readouterr().err
    assert csv_out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.csv", "rows.parquet"]


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                yield from _parsers(child)


def test_every_option_has_help_and_the_description_is_plain(capsys):
    parser = build_parser()
    lacking = [f"{p.prog} {a.dest}" for p in _parsers(parser) for a in p._actions
               if not isinstance(a, argparse._SubParsersAction) and (not a.help or a.help == argparse.SUPPRESS)]
    assert lacking == []
    text = parser.format_help()
    assert "``" not in text and "COMMAND" in text
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"mocap-archive {version('mocap-archive')}\n") and "stages: ingest " in out


def test_make_says_what_it_installs():
    proc = subprocess.run(["make", "-n", "-B", ".venv/.installed", "tools/gltf-validator/node_modules/.installed"],
                          capture_output=True, text=True, cwd=REPO, timeout=60)
    lines = proc.stdout.splitlines()
    pip = next(i for i, line in enumerate(lines) if "pip install" in line)
    npm = next(i for i, line in enumerate(lines) if line.startswith("npm ci"))
    assert any(line.startswith("echo") for line in lines[:pip])
    assert lines[npm - 1].startswith("echo")
