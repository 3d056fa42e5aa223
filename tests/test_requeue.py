"""A reader stopped by our bounds is not a verdict; requeue judges quarantined files again."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from archive import catalog
from flows.cli import main
from flows.jobs import CaptureUnit
from flows.requeue import requeue
from flows.work import MAX_UNJUDGED_TRIES, archive_capture
from schemas.errors import C3DReaderTimeout
from tasks.ingest import parse_isolated, read_with_fallback
from tests.conftest import shared_c3d_dir

SMALL = "hdm05/HDM_dg_06-03_03_120.c3d"
STALL_TIMEOUT_S = 1.0


def _inbox_copy(tmp_path: Path, source: str = SMALL) -> Path:
    inbox = tmp_path / "inbox"
    inbox.mkdir(exist_ok=True)
    path = inbox / Path(source).name
    shutil.copyfile(shared_c3d_dir() / source, path)
    return path


def _job(path: Path) -> CaptureUnit:
    return CaptureUnit(path=str(path), session={"kind": "loose"}, role="loose")


@pytest.fixture
def stalled_reader(monkeypatch):
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.stalling_child")
    monkeypatch.setattr("flows.stages.INGEST_TIMEOUT_S", STALL_TIMEOUT_S)
    return monkeypatch


def test_a_stalled_reader_is_a_timeout_that_does_not_judge_the_file(stalled_reader):
    path = shared_c3d_dir() / SMALL
    with pytest.raises(C3DReaderTimeout, match="did not finish within 1 s") as info:
        parse_isolated(path, "ezc3d", timeout_s=STALL_TIMEOUT_S)
    assert not info.value.judges_file
    with pytest.raises(C3DReaderTimeout) as both:
        read_with_fallback(path, timeout_s=STALL_TIMEOUT_S)
    assert not both.value.judges_file and str(path) in str(both.value)


def test_a_stalled_reader_sends_the_file_to_failed_and_the_next_ingest_archives_it(stalled_reader, tmp_path):
    path = _inbox_copy(tmp_path)
    root = tmp_path / "archive"
    first = archive_capture(_job(path), str(root))
    assert first["status"] == "failed"
    assert "not judged" in first["errors"][0] and "did not finish within 1 s" in first["errors"][0]
    assert (root / "failed" / first["sha256"] / path.name).is_file()
    assert not (root / "quarantine" / first["sha256"]).exists()
    # Kept without this machine's paths: the message and traceback name the file as delivered.
    report_text = (root / "failed" / first["sha256"] / "report.json").read_text()
    assert str(tmp_path) not in report_text and json.loads(report_text)["path"] == path.name
    assert json.loads(report_text)["errors"][0]["message"].startswith(f"{path.name}: not judged")
    stalled_reader.undo()
    second = archive_capture(_job(path), str(root))
    assert second["status"] == "archived", second["errors"]
    assert not (root / "failed" / first["sha256"]).exists()


def test_a_reader_stalled_on_every_try_is_quarantined_then_requeue_archives_it(stalled_reader, tmp_path):
    path = _inbox_copy(tmp_path)
    root = tmp_path / "archive"
    statuses = [archive_capture(_job(path), str(root)) for _ in range(MAX_UNJUDGED_TRIES)]
    assert [r["status"] for r in statuses] == ["failed"] * (MAX_UNJUDGED_TRIES - 1) + ["quarantined"]
    last = statuses[-1]
    assert f"on {MAX_UNJUDGED_TRIES} ingests in a row" in last["errors"][0] and str(path) in last["errors"][0]
    assert not (root / "failed" / last["sha256"]).exists()
    assert (root / "quarantine" / last["sha256"] / path.name).is_file()
    stalled_reader.undo()
    _, results = requeue(root, all_quarantined=True)
    assert [r["status"] for r in results] == ["archived"]
    assert not (root / "quarantine" / last["sha256"]).exists()


def test_a_reader_killed_from_outside_sends_the_file_to_failed(monkeypatch, tmp_path):
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.killed_child")
    path = _inbox_copy(tmp_path)
    result = archive_capture(_job(path), str(tmp_path / "archive"))
    assert result["status"] == "failed" and "SIGKILL" in result["errors"][0]
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.crashing_child")
    crashed = archive_capture(_job(_inbox_copy(tmp_path, "c3d-org/Eb015pi.c3d")), str(tmp_path / "archive"))
    assert crashed["status"] == "quarantined" and "SIGSEGV" in crashed["errors"][0]


def _quarantined_by_an_older_reader(monkeypatch, tmp_path: Path) -> tuple[Path, dict]:
    """An original refused by a reader since replaced: quarantined, as it was then."""
    path = _inbox_copy(tmp_path)
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.refusing_child")
    result = archive_capture(_job(path), str(tmp_path / "archive"))
    monkeypatch.undo()
    assert result["status"] == "quarantined"
    return tmp_path / "archive", result


def test_requeue_archives_a_file_todays_code_accepts_and_records_the_run(monkeypatch, tmp_path):
    root, quarantined = _quarantined_by_an_older_reader(monkeypatch, tmp_path)
    sha = quarantined["sha256"]
    folder, results = requeue(root, [sha])
    assert [r["status"] for r in results] == ["archived"]
    assert "not supported" in results[0]["previous_reason"]
    assert not (root / "quarantine" / sha).exists()
    package = root / "captures" / results[0]["capture_id"]
    record = json.loads((package / "capture.json").read_text())
    # The source as delivered, relative to its inbox root (never the machine's path).
    assert Path(quarantined["path"]).is_absolute()
    assert record["sha256"] == sha and record["source_path"] == Path(quarantined["path"]).name
    recorded = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert recorded[0]["status"] == "archived" and recorded[0]["previous_status"] == "quarantined"
    assert json.loads((folder / "summary.json").read_text())["counts"] == {"archived": 1}
    rows = {r["sha256"]: r for r in catalog.load(root)["captures"].to_pylist()}
    assert rows[sha]["status"] == "archived"
    assert not list((root / ".staging").iterdir())
    # The anchor log says how the bag came to be: quarantined first, archived by a requeue.
    last = json.loads((root / "audits" / "anchors.jsonl").read_text().splitlines()[-1])
    assert (last["capture_id"], last["event"]) == (package.name, "requeued")


def test_requeue_keeps_a_still_refused_file_quarantined_with_the_new_reason(monkeypatch, tmp_path):
    root = tmp_path / "archive"
    cut = tmp_path / "inbox" / "cut.c3d"
    cut.parent.mkdir()
    cut.write_bytes((shared_c3d_dir() / SMALL).read_bytes()[:60_000])
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.refusing_child")
    sha = archive_capture(_job(cut), str(root))["sha256"]
    monkeypatch.undo()
    folder, results = requeue(root, all_quarantined=True)
    assert [r["status"] for r in results] == ["quarantined"]
    assert "truncated" in results[0]["errors"][0]
    report = json.loads((root / "quarantine" / sha / "report.json").read_text())
    assert "truncated" in report["errors"][0]["message"]
    assert report["requeued"][0]["run"] == folder.name
    assert "not supported" in report["requeued"][0]["previous_reason"]
    assert (root / "quarantine" / sha / "cut.c3d").is_file()


def test_requeue_on_the_command_line(monkeypatch, tmp_path, capsys):
    root, quarantined = _quarantined_by_an_older_reader(monkeypatch, tmp_path)
    assert main(["requeue", "--archive", str(root), "--json", quarantined["sha256"]]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(r["sha256"], r["status"]) for r in out] == [(quarantined["sha256"], "archived")]
    assert main(["requeue", "--archive", str(root), "0" * 64]) == 2
    assert "no quarantined original" in capsys.readouterr().out
    assert main(["requeue", "--archive", str(root)]) == 2


def test_a_killed_requeue_leaves_the_original_to_be_put_back(monkeypatch, tmp_path):
    root, quarantined = _quarantined_by_an_older_reader(monkeypatch, tmp_path)
    sha = quarantined["sha256"]
    holding = root / ".staging" / f"requeue-{sha}"
    holding.mkdir()
    (root / "quarantine" / sha).rename(holding / "held")
    monkeypatch.setattr("tasks.ingest.CHILD_MODULE", "tests.refusing_child")
    _, results = requeue(root, [sha])
    assert [r["status"] for r in results] == ["quarantined"]
    assert (root / "quarantine" / sha / "report.json").is_file()
    assert not holding.exists()
