"""session.yaml: read once per session, within bounds, against its declared schema.

A description that cannot be read quarantines its own session's trials, each with the
reason and its original kept; the other sessions of the batch are archived.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from archive import catalog
from archive.store import displayable
from flows import work
from flows.batches import ingest_units
from flows.ingest import read_session, read_session_file
from flows.jobs import CaptureUnit
from schemas.errors import SessionFileError
from schemas.session import MAX_SESSION_FILE_BYTES, parse_session_yaml
from tests.c3d_files import body_like, write_c3d

GOOD_YAML = ("session_id: good-session\nperformer: {id: P01, height_m: 1.62}\npiece: Giselle, Act II\n"
             # Unquoted: YAML reads a date, which JSON cannot hold.
             "date: 2003-06-15\n"
             "static_trial: static.c3d\nlicence: CC-BY-4.0\n"
             # Keys the pipeline sets itself: kept aside, never taken as its own.
             "kind: loose\nfolder: /etc\n")


def alias_bomb(levels: int = 9) -> bytes:
    """The "billion laughs": each level a list of nine aliases to the level below."""
    lines = ['l0: &l0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ",".join([f"*l{i - 1}"] * 9) + "]")
    return ("\n".join(lines) + "\n").encode()


def _write(data: bytes | Callable[[Path], None]) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        if callable(data):
            data(path)
        else:
            path.write_bytes(data)
    return write


def _sixty_mb(path: Path) -> None:
    with path.open("wb") as out:
        out.write(b"piece: ")
        out.truncate(60 * 1024 * 1024)


def _eleven_mb_field(path: Path) -> None:
    path.write_bytes(b"piece: " + b"x" * (11 * 1024 * 1024) + b"\n")


def _link_out(path: Path) -> None:
    outside = path.parents[2] / "elsewhere.yaml"
    outside.write_text("performer: someone else\n")
    path.symlink_to(outside)


# name -> (how the session.yaml is written, a fragment the reason must hold)
BAD_SESSIONS: dict[str, tuple[Callable[[Path], None], str]] = {
    "too_large": (_write(b"# padding\n" * 60_100 + b"performer: P\n"), "more than the 65536"),
    "eleven_mb_field": (_eleven_mb_field, "more than the 65536"),
    "sixty_mb": (_sixty_mb, "more than the 65536"),
    "alias_bomb": (_write(alias_bomb(9)), "anchors and aliases are not allowed"),
    "deep_brackets": (_write(b"piece: " + b"[" * 50_000), "nested more than"),
    "not_utf8": (_write("performer: Ana Mar\xeda\n".encode("latin-1")), "not UTF-8"),
    "not_a_mapping": (_write(b"- static.c3d\n- trial.c3d\n"), "not a mapping"),
    "static_not_text": (_write(b"static_trial: [a.c3d, b.c3d]\n"), "static_trial: must be text"),
    "static_not_there": (_write(b"static_trial: nowhere.c3d\n"), "names no file in the session folder"),
    "unknown_marker_set": (_write(b"marker_set: dense27\n"), "unknown marker set 'dense27'"),
    "python_tag": (_write(b"piece: !!python/object/apply:os.system ['true']\n"), "only plain text"),
    "not_a_date": (_write(b"date: spring 2003\n"), "not an ISO 8601 date"),
    "duplicate_key": (_write(b"performer: A\nperformer: B\n"), "given twice"),
    "link_out": (_link_out, "outside the folders given"),
}


def _trial(path: Path, seed: int) -> Path:
    # Written under a plain name and renamed: the C3D writer takes UTF-8 names only.
    plain = write_c3d(path.parent.parent / f".writing-{seed}.c3d", body_like(n_frames=30, seed=seed), list("ABCDEF"))
    os.rename(plain, path)
    return path


def _inbox(root: Path, bad: list[str]) -> Path:
    inbox = root / "inbox"
    good = inbox / "good"
    good.mkdir(parents=True)
    (good / "session.yaml").write_text(GOOD_YAML)
    _trial(good / "static.c3d", 1)
    _trial(good / "trial01.c3d", 2)
    for i, name in enumerate(bad):
        folder = inbox / name
        folder.mkdir()
        BAD_SESSIONS[name][0](folder / "session.yaml")
        _trial(folder / "static.c3d", 100 + i)
    return inbox


def _strict_json(value: Any) -> Any:
    """``value`` through JSON as a strict reader would take it: UTF-8, no NaN."""
    text = json.dumps(value, allow_nan=False, ensure_ascii=False)
    return json.loads(text.encode("utf-8"))


# -- the description on its own ---------------------------------------------------

def test_a_good_description_keeps_its_fields_and_sets_extra_keys_aside():
    description = parse_session_yaml(GOOD_YAML.encode(), "good/session.yaml")
    fields = description.fields()
    assert fields["date"] == "2003-06-15" and isinstance(fields["date"], str)
    assert fields["performer"] == {"id": "P01", "height_m": 1.62}
    assert fields["static_trial"] == "static.c3d" and fields["licence"] == "CC-BY-4.0"
    assert fields["extra"] == {"kind": "loose", "folder": "/etc"}
    assert "kind" not in fields and "folder" not in fields
    _strict_json(fields)


@pytest.mark.parametrize("text, expected", [
    ("static: s.c3d\nlicense: CC0-1.0\n", {"static_trial": "s.c3d", "licence": "CC0-1.0"}),
    ("date: 2003\n", {"date": "2003"}),
    ("date: 2003-06\n", {"date": "2003-06"}),
    ("date: 2003-06-15 18:30:00\n", {"date": "2003-06-15 18:30:00"}),
    ("", {}),
])
def test_other_names_and_dates_are_read_as_declared(text, expected):
    assert parse_session_yaml(text.encode(), "s/session.yaml").fields() == expected


@pytest.mark.parametrize("text, fragment", [
    ("static_trial: 3\n", "static_trial: must be text"),
    ("static_trial: ''\n", "static_trial: is empty"),
    ("static_trial: ../other/static.c3d\n", "inside the session folder"),
    ("static: a.c3d\nstatic_trial: b.c3d\n", "are the same field"),
    ("performer: {height_m: 1.7}\n", "needs an 'id'"),
    ("session_id: 012\n", "session_id: must be text"),
    ("date: 2003-02-30\n", "not an ISO 8601 date"),
    ("rate: .nan\n", "is not finite"),
    ("notes: !!binary aGVsbG8=\n", "only plain text"),
    ('notes: "\\ud800"\n', "not valid Unicode"),
    ("1: one\n", "is not text"),
    ("a: 1\n---\nb: 2\n", "single document"),
    ("x: " + "9" * 5000 + "\n", "not a session description"),
])
def test_bad_fields_are_refused_naming_the_file_and_the_field(text, fragment):
    with pytest.raises(SessionFileError) as caught:
        parse_session_yaml(text.encode(), "/inbox/s/session.yaml")
    assert fragment in caught.value.reason
    assert str(caught.value).startswith("/inbox/s/session.yaml: ")


@pytest.mark.parametrize("name", sorted(BAD_SESSIONS))
def test_each_bad_description_is_refused_quickly(name, tmp_path):
    folder = tmp_path / "inbox" / "s"
    folder.mkdir(parents=True)
    BAD_SESSIONS[name][0](folder / "session.yaml")
    started = time.perf_counter()
    session = read_session(folder, [tmp_path / "inbox"])
    if name == "static_not_there":  # the file is fine; the batch finds the static missing
        assert session["kind"] == "session"
        return
    assert time.perf_counter() - started < 5.0
    assert session["kind"] == "invalid", session
    assert BAD_SESSIONS[name][1] in session["reason"]
    assert session["file"] == str(folder / "session.yaml")


def test_the_file_is_refused_by_its_size_before_it_is_read(tmp_path):
    path = tmp_path / "session.yaml"
    _sixty_mb(path)
    with pytest.raises(SessionFileError, match="more than the"):
        read_session_file(path, [tmp_path])
    path.unlink()
    os.mkfifo(path)  # a plain read would wait forever for a writer
    with pytest.raises(SessionFileError, match="not a regular file"):
        read_session_file(path, [tmp_path])
    assert MAX_SESSION_FILE_BYTES == 64 * 1024


# -- a batch: the good session archived, each bad one quarantined with its reason ---

def _run_batch(inbox: Path, archive: Path) -> list[dict[str, Any]]:
    """Every unit of the batch through ``work.archive_capture`` in this process, each
    dynamic trial given its static trial's calibration (as the flow does)."""
    units = list(ingest_units([str(inbox)]))
    done: dict[str, dict[str, Any]] = {}
    results = []
    for unit in sorted(units, key=lambda u: (not u.get("leads"), u["index"])):
        if unit.get("after") in done:
            prior = done[unit["after"]]
            unit = {**unit, "static_work": work.static_work_of(prior, str(archive)),
                    "static_sha256": prior.get("sha256"), "static_capture_id": prior.get("capture_id")}
        result = work.archive_capture(CaptureUnit.from_json(unit), str(archive))
        if unit.get("leads"):
            done[unit["key"]] = result
        results.append(result)
    catalog.apply_journal(archive)
    return results


@pytest.mark.parametrize("name", sorted(BAD_SESSIONS))
def test_a_bad_session_is_quarantined_and_the_good_one_archived(name, tmp_path):
    inbox = _inbox(tmp_path, [name])
    archive = tmp_path / "archive"
    planned = list(ingest_units([str(inbox)]))
    _strict_json(planned[0]["session"])
    results = _run_batch(inbox, archive)
    by_folder = {Path(r["path"]).parent.name: [] for r in results}
    for r in results:
        by_folder[Path(r["path"]).parent.name].append(r)
    assert [r["status"] for r in by_folder["good"]] == ["archived", "archived"]
    for r in by_folder["good"]:
        record = json.loads((archive / "captures" / r["capture_id"] / "capture.json").read_text())
        assert record["session"]["kind"] == "session"
        # Relative to the inbox root: no machine path goes into a bag.
        assert record["session"]["folder"] == "good"
        assert record["session"]["date"] == "2003-06-15"
        assert record["session"]["extra"] == {"kind": "loose", "folder": "/etc"}
    (bad,) = by_folder[name]
    assert bad["status"] == "quarantined", bad
    assert str(inbox / name / "session.yaml") in bad["errors"][0]
    assert BAD_SESSIONS[name][1] in bad["errors"][0]
    kept = archive / "quarantine" / bad["sha256"]
    assert hashlib.sha256((kept / "static.c3d").read_bytes()).hexdigest() == bad["sha256"]
    report = json.loads((kept / "report.json").read_text())
    assert report["session"]["kind"] == "invalid" and BAD_SESSIONS[name][1] in report["session"]["reason"]
    _, rows = catalog.query(archive, "SELECT status, quarantine_reason FROM captures WHERE status = 'quarantined'")
    assert len(rows) == 1 and BAD_SESSIONS[name][1] in rows[0][1]
    _strict_json(results)


def test_a_session_without_a_static_trial_or_whose_static_is_not_in_the_batch_says_so(tmp_path):
    inbox = tmp_path / "inbox"
    (inbox / "no_static").mkdir(parents=True)
    (inbox / "no_static" / "session.yaml").write_text("performer: P02\n")
    _trial(inbox / "no_static" / "trial01.c3d", 5)
    (inbox / "partial").mkdir()
    (inbox / "partial" / "session.yaml").write_text("performer: P03\nstatic_trial: static.c3d\n")
    _trial(inbox / "partial" / "static.c3d", 6)
    _trial(inbox / "partial" / "trial01.c3d", 7)
    units = {Path(u["path"]).parent.name: u
             for u in ingest_units([str(inbox / "no_static"), str(inbox / "partial" / "trial01.c3d")])}
    assert units["no_static"]["role"] == "loose"
    assert "no static_trial" in units["no_static"]["session_warnings"][0]
    assert units["partial"]["role"] == "loose"
    assert "is not in this batch" in units["partial"]["session_warnings"][0]
    result = work.archive_capture(CaptureUnit.from_json(units["no_static"]), str(tmp_path / "archive"))
    assert result["status"] == "archived"
    assert any("no static_trial" in w for w in result["warnings"])


def test_names_that_are_not_utf8_are_read_as_they_are_and_shown_escaped(tmp_path):
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    folder = os.fsencode(inbox) + b"/caf\xe9"
    os.mkdir(folder)
    with open(folder + b"/session.yaml", "wb") as out:
        out.write(b"performer: P04\n")
    trial = os.fsdecode(folder + b"/\xff-trial.c3d")
    _trial(Path(trial), 8)
    results = _run_batch(inbox, tmp_path / "archive")
    (result,) = results
    assert result["status"] == "archived", result
    assert result["path"] == displayable(trial) and "\\xff-trial.c3d" in result["path"]
    assert "caf\\xe9" in result["path"]
    _strict_json(results)
    _, rows = catalog.query(tmp_path / "archive", "SELECT source_path FROM captures")
    assert rows == [("caf\\xe9/\\xff-trial.c3d",)]
    record = json.loads((tmp_path / "archive" / "captures" / result["capture_id"] / "capture.json").read_text())
    assert record["session"]["folder"] == "caf\\xe9"


@pytest.mark.flow
def test_the_command_archives_the_good_session_and_reports_every_bad_one_in_json(tmp_path):
    from tests.test_cli import run_cli

    inbox = _inbox(tmp_path, sorted(BAD_SESSIONS))
    weird = os.fsencode(inbox) + b"/caf\xe9"
    os.mkdir(weird)
    with open(weird + b"/session.yaml", "wb") as out:
        out.write(b"performer: P05\n")
    _trial(Path(os.fsdecode(weird + b"/\xff-trial.c3d")), 9)
    archive = tmp_path / "archive"
    started = time.monotonic()
    proc = run_cli("ingest", str(inbox), "--archive", str(archive), "--json", home=tmp_path / "prefect")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert time.monotonic() - started < 400
    results = _strict_json(json.loads(proc.stdout))
    assert len(results) == 2 + len(BAD_SESSIONS) + 1
    by_folder = {}
    for r in results:
        by_folder.setdefault(Path(r["path"]).parent.name, []).append(r)
    assert [r["status"] for r in by_folder["good"]] == ["archived", "archived"]
    assert [r["status"] for r in by_folder["caf\\xe9"]] == ["archived"]
    for name, (_, fragment) in BAD_SESSIONS.items():
        (r,) = by_folder[name]
        assert r["status"] == "quarantined", r
        assert f"{inbox / name / 'session.yaml'}" in r["errors"][0] and fragment in r["errors"][0], r
        assert (archive / "quarantine" / r["sha256"] / "static.c3d").is_file()
    _, rows = catalog.query(archive, "SELECT capture_date FROM captures WHERE session_id = 'good-session'")
    assert rows == [("2003-06-15",), ("2003-06-15",)]
    assert catalog.disk_catalog_differences(archive) == []


def test_requeue_reads_a_refused_description_again_from_the_inbox_it_is_given(tmp_path):
    from flows.requeue import requeue

    inbox = _inbox(tmp_path, ["unknown_marker_set"])
    archive = tmp_path / "archive"
    (refused,) = [r for r in _run_batch(inbox, archive) if r["status"] == "quarantined"]
    # The report names no path of this machine: the inbox is not recorded.
    report_text = (archive / "quarantine" / refused["sha256"] / "report.json").read_text()
    assert str(tmp_path) not in report_text
    report = json.loads(report_text)
    assert report["path"] == "unknown_marker_set/static.c3d" and report["session"]["folder"] == "unknown_marker_set"
    assert "inbox" not in report and report["source_host"]
    assert report["errors"][0]["message"].startswith("unknown_marker_set/static.c3d: ")
    # Without the inbox the description cannot be read again: refused as recorded, saying so.
    (inbox / "unknown_marker_set" / "session.yaml").write_text("performer: P06\n")
    _, (blind,) = requeue(archive, [refused["sha256"]])
    assert blind["status"] == "quarantined" and "unknown marker set" in blind["errors"][0]
    assert any("give --inbox DIR" in w for w in blind["warnings"]), blind["warnings"]
    (inbox / "unknown_marker_set" / "session.yaml").write_text("performer: P06\nmarker_set: nonsense\n")
    _, (again,) = requeue(archive, [refused["sha256"]], inbox=inbox)
    assert again["status"] == "quarantined" and "unknown marker set" in again["errors"][0]
    assert str(tmp_path) not in (archive / "quarantine" / refused["sha256"] / "report.json").read_text()
    (inbox / "unknown_marker_set" / "session.yaml").write_text("performer: P06\n")
    _, (fixed,) = requeue(archive, [refused["sha256"]], inbox=inbox)
    assert fixed["status"] == "archived", fixed
    record = json.loads((archive / "captures" / fixed["capture_id"] / "capture.json").read_text())
    assert record["session"]["kind"] == "session" and record["session"]["performer"] == "P06"
    assert record["session"]["folder"] == "unknown_marker_set"
    assert record["source_path"] == "unknown_marker_set/static.c3d"
    assert catalog.disk_catalog_differences(archive) == []


def test_requeue_with_the_inbox_keeps_a_nested_session_folder_relative(tmp_path):
    from flows.requeue import requeue

    inbox = _inbox(tmp_path, [])
    (inbox / "lab" / "a").mkdir(parents=True)
    (inbox / "good").rename(inbox / "lab" / "a" / "good")
    broken = inbox / "lab" / "a" / "good" / "trial01.c3d"
    broken.write_bytes(broken.read_bytes()[:700])  # a valid session, an unreadable trial
    archive = tmp_path / "archive"
    (refused,) = [r for r in _run_batch(inbox, archive) if r["status"] == "quarantined"]
    report_path = archive / "quarantine" / refused["sha256"] / "report.json"
    assert json.loads(report_path.read_text())["session"]["folder"] == "lab/a/good"
    _, (again,) = requeue(archive, [refused["sha256"]], inbox=inbox)
    assert again["status"] == "quarantined", again
    report = json.loads(report_path.read_text())
    assert report["session"]["folder"] == "lab/a/good" and report["path"] == "lab/a/good/trial01.c3d"
    assert str(tmp_path) not in report_path.read_text()
