"""Inputs outside the inbox: links are followed only to regular files inside the folder
the user gave; every other one is refused with a reason in the run's results."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from flows import batches
from flows.ingest import discover_c3d_files, find_c3d_files
from flows.jobs import CaptureUnit
from flows.work import archive_capture
from tests.conftest import shared_c3d_dir

SMALL = "hdm05/HDM_dg_06-03_03_120.c3d"


@pytest.fixture
def inbox(tmp_path: Path) -> Path:
    """An inbox with one real trial, a link to it, and links that must be refused."""
    box = tmp_path / "inbox"
    (box / "day1").mkdir(parents=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.copyfile(shared_c3d_dir() / SMALL, box / "day1" / "trial.c3d")
    shutil.copyfile(shared_c3d_dir() / SMALL, outside / "private.c3d")
    (outside / "notes.c3d").write_text("not delivered")
    os.symlink("/etc/hostname", box / "link.c3d")
    os.symlink(outside / "private.c3d", box / "day1" / "out.C3D")
    os.symlink("day1/trial.c3d", box / "inside.c3d")
    os.symlink("no-such-file.c3d", box / "dangling.c3d")
    os.symlink(outside, box / "linked-folder")
    os.mkfifo(box / "pipe.c3d")
    return box


def test_discovery_refuses_links_out_of_the_inbox_and_reports_dangling_ones(inbox):
    accepted, refused = discover_c3d_files([inbox])
    assert sorted(p.name for p in accepted) == ["inside.c3d", "trial.c3d"]
    assert set(accepted.values()) == {str(inbox.resolve())}
    reasons = {Path(r["path"]).name: r["reason"] for r in refused}
    assert set(reasons) == {"link.c3d", "out.C3D", "dangling.c3d", "linked-folder", "pipe.c3d"}
    assert "outside the folder it was found in" in reasons["link.c3d"] and "/etc/hostname" in reasons["link.c3d"]
    assert "outside the folder" in reasons["out.C3D"]
    assert reasons["dangling.c3d"] == "dangling symbolic link to no-such-file.c3d"
    assert reasons["linked-folder"].startswith("linked folder not followed")
    assert reasons["pipe.c3d"] == "not a regular file"
    assert "private.c3d" not in {p.name for p in find_c3d_files([inbox])}


def test_a_file_given_by_name_may_not_link_out_of_its_folder(inbox):
    accepted, refused = discover_c3d_files([inbox / "link.c3d", inbox / "inside.c3d"])
    assert [p.name for p in accepted] == ["inside.c3d"]
    assert [Path(r["path"]).name for r in refused] == ["link.c3d"]


def test_refused_inputs_are_results_of_the_run_and_nothing_of_them_is_copied(inbox, tmp_path):
    root = tmp_path / "archive"
    folder, total = batches.plan_ingest([str(inbox)], root)
    units = list(batches.read_lines(folder / batches.INPUTS))
    assert total == len(units) == 7
    results = {Path(u["path"]).name: archive_capture(CaptureUnit.from_json(u), str(root)) for u in units}
    assert {n: r["status"] for n, r in results.items()} == {
        "link.c3d": "refused", "out.C3D": "refused", "dangling.c3d": "refused", "linked-folder": "refused",
        "pipe.c3d": "refused", "trial.c3d": "archived", "inside.c3d": "duplicate"}
    for name in ("link.c3d", "out.C3D", "dangling.c3d"):
        assert results[name]["errors"][0].startswith(str(inbox / name) if name != "out.C3D"
                                                     else str(inbox / "day1" / name))
    stored = [p for p in root.rglob("*") if p.is_file()]
    assert not any(p.read_bytes() == Path("/etc/hostname").read_bytes() for p in stored)
    assert not list((root / "quarantine").iterdir()) and not list((root / "failed").iterdir())


def test_a_link_swapped_after_planning_is_refused_when_it_runs(inbox, tmp_path):
    root = tmp_path / "archive"
    folder, _ = batches.plan_ingest([str(inbox / "inside.c3d")], root)
    (unit,) = batches.read_lines(folder / batches.INPUTS)
    (inbox / "inside.c3d").unlink()
    os.symlink(tmp_path / "elsewhere" / "private.c3d", inbox / "inside.c3d")
    result = archive_capture(CaptureUnit.from_json(unit), str(root))
    assert result["status"] == "refused" and "outside the folder" in result["errors"][0]
    assert not list((root / "captures").iterdir())
