"""The CLI never deletes or overwrites what it did not write, and refuses bad input in one line."""

from __future__ import annotations

from pathlib import Path

from flows.cli import main
from flows.demo import DEMO_MARKER, DemoFolderError, prepare_demo_folder


def test_demo_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    precious = out / "thesis.txt"
    precious.write_text("four years of work")
    assert main(["demo", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out) in err and "not written by the demo" in err
    assert precious.read_text() == "four years of work"
    assert sorted(p.name for p in out.iterdir()) == ["thesis.txt"]


def test_demo_refuses_a_file_as_its_folder(tmp_path, capsys):
    out = tmp_path / "a-file"
    out.write_text("keep")
    assert main(["demo", "--out", str(out)]) == 2
    assert out.read_text() == "keep"


def test_demo_replaces_only_its_own_folders(tmp_path):
    out = tmp_path / "demo"
    prepare_demo_folder(out)
    assert (out / DEMO_MARKER).is_file()
    (out / "inbox" / "s").mkdir(parents=True)
    (out / "inbox" / "s" / "old.c3d").write_bytes(b"old")
    (out / "archive").mkdir()
    (out / "notes.txt").write_text("mine")
    prepare_demo_folder(out)
    assert sorted(p.name for p in out.iterdir()) == [DEMO_MARKER, "notes.txt"]
    assert (out / "notes.txt").read_text() == "mine"


def test_demo_keeps_a_file_where_its_folder_would_go(tmp_path):
    out = tmp_path / "demo"
    prepare_demo_folder(out)
    (out / "archive").write_text("not the demo's")
    try:
        prepare_demo_folder(out)
    except DemoFolderError as exc:
        assert "archive" in str(exc)
    else:
        raise AssertionError("a file named archive was replaced")
    assert (out / "archive").read_text() == "not the demo's"


def test_generate_refuses_an_existing_session_folder(tmp_path, capsys):
    folder = tmp_path / "synthetic_s5"
    folder.mkdir()
    (folder / "synthetic_s5_trial01.c3d").write_bytes(b"someone's take")
    assert main(["generate", "--out", str(tmp_path), "--seed", "5", "--trials", "1"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (folder / "synthetic_s5_trial01.c3d").read_bytes() == b"someone's take"


def test_compare_refuses_a_folder_with_other_files(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "compare.html").write_text("someone's page")
    static = dynamic = Path("unused.c3d")
    assert main(["compare", str(static), str(dynamic), "--out", str(out)]) == 2
    assert "holds no earlier comparison" in capsys.readouterr().err
    assert (out / "compare.html").read_text() == "someone's page"
