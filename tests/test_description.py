"""Every derived version describes itself (README.md, schema.json, the Parquet files'
own metadata), a reader without this code reads it from that description, and no
machine path enters a bag."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from archive import catalog
from archive.carriers import load_fields
from archive.motion_parquet import read_file_metadata, read_markers, read_motion
from flows import batches, work
from flows.jobs import CaptureUnit, ReprocessPlan
from schemas.conventions import ORIGIN_NAMES
from schemas.description import FILES, README_FILE, SCHEMA_FILE, file_entry
from schemas.provenance import inbox_relative, portable_session
from synthetic.session import write_session

HERE = Path(__file__).resolve().parent


def archive_batch(paths: list[Path], root: Path) -> list[dict]:
    """Every capture under ``paths`` archived into ``root`` through every stage, each
    session's dynamic trials calibrated on its static one (what the flow does, without
    Prefect)."""
    results, statics = [], {}
    for unit in batches.ingest_units([str(p) for p in paths]):
        lead = statics.get(unit.get("after"))
        if lead is not None:
            unit = {**unit, "static_work": lead["derived_dir"], "static_sha256": lead["sha256"],
                    "static_capture_id": lead["capture_id"]}
        result = work.archive_capture(CaptureUnit.from_json(unit), str(root))
        assert result["status"] == "archived", result
        if unit.get("leads"):
            statics[unit["key"]] = result
        results.append(result)
    return results


@pytest.fixture(scope="module")
def archived(tmp_path_factory) -> dict:
    """A session (static + one dynamic trial) and a loose trial, archived."""
    inbox = tmp_path_factory.mktemp("inbox")
    write_session(inbox / "sessions", seed=5, n_trials=1, trial_seconds=2.0, static_seconds=0.5)
    loose_inbox = inbox / "loose"
    loose_inbox.mkdir()
    # A trial of another session, delivered alone: no session.yaml names its marker set.
    write_session(inbox / "other", seed=6, n_trials=1, trial_seconds=1.0, static_seconds=0.5)
    shutil.copy(inbox / "other" / "synthetic_s6" / "synthetic_s6_trial01.c3d", loose_inbox / "alone.c3d")
    root = tmp_path_factory.mktemp("archive")
    results = archive_batch([inbox / "sessions", loose_inbox], root)
    return {"inbox": inbox, "root": root, "results": results}


def derived_dirs(root: Path) -> list[Path]:
    found = sorted(root.glob("captures/*/data/derived/*"))
    assert found, f"no derived versions under {root}"
    return found


def test_every_file_and_column_of_a_derived_version_is_described(archived):
    for derived in derived_dirs(archived["root"]):
        schema = json.loads((derived / SCHEMA_FILE).read_text())
        present = {p.name for p in derived.iterdir() if p.is_file()}
        assert set(schema["files"]) == present, derived
        assert schema["undescribed"] == {}
        for name in present:
            entry = file_entry(name)
            assert entry is not None, f"{name} has no entry in schemas/description.py"
            if name.endswith(".parquet"):
                described = [c["name"] for c in schema["files"][name]["columns"]]
                assert described == pq.read_schema(derived / name).names
            if name.endswith(".arrays.parquet"):
                stored = list(dict.fromkeys(pq.read_table(derived / name, columns=["name"]).column("name").to_pylist()))
                assert [a["name"] for a in schema["files"][name]["arrays"]] == stored
                assert all(a["meaning"] and "unit" in a for a in schema["files"][name]["arrays"])
        for name, entry in schema["files"].items():
            for column in entry.get("columns", []):
                assert column["meaning"] and "unit" in column and column["dtype"], (name, column)


def test_real_captures_are_described_in_full(shared_c3d, tmp_path):
    # CMU's 41 markers (a set refitted on the trial) and Plug-in Gait with model
    # outputs, analog channels and subject measurements that shift joint centres.
    originals = [shared_c3d / "cmu" / "cmu_85_02.c3d", shared_c3d / "pycgm" / "Movement_trial.c3d"]
    root = tmp_path / "archive"
    archive_batch(originals, root)
    for derived in derived_dirs(root):
        schema = json.loads((derived / SCHEMA_FILE).read_text())
        assert schema["undescribed"] == {}, derived.parent.parent.parent.name
        assert set(schema["files"]) == {p.name for p in derived.iterdir() if p.is_file()}
        for path in derived.parent.parent.parent.rglob("*"):
            if path.is_file() and path.parent.name != "original":
                assert str(shared_c3d).encode() not in _texts_inside(path), path


def test_an_undescribed_file_or_column_is_named(archived, tmp_path):
    from archive.description import describe_directory

    derived = tmp_path / "v"
    shutil.copytree(derived_dirs(archived["root"])[0], derived)
    (derived / "extra.csv").write_text("a\n1\n")
    table = pq.read_table(derived / "quality.parquet")
    pq.write_table(table.append_column("mystery", pa.array(np.zeros(table.num_rows))), derived / "quality.parquet")
    provenance = json.loads((derived / "provenance.json").read_text())
    schema = describe_directory(derived, provenance)
    assert schema["undescribed"] == {"extra.csv": "no registry entry (schemas/description.py)",
                                     "quality.parquet": {"columns": ["mystery"]}}


def test_the_description_gives_timing_origin_codes_and_the_stage_chain(archived):
    for derived in derived_dirs(archived["root"]):
        schema = json.loads((derived / SCHEMA_FILE).read_text())
        provenance = json.loads((derived / "provenance.json").read_text())
        capture = load_fields(derived, "capture", ("first_frame", "rate"))
        assert schema["capture"]["first_frame"] == capture["first_frame"]
        assert schema["capture"]["rate_hz"] == capture["rate"]
        assert {int(k): v["name"] for k, v in schema["origin_codes"].items()} == ORIGIN_NAMES
        assert [(s["stage"], s["algorithm_version"], s["parameters"]) for s in schema["stages"]] == [
            (s["stage"], s["algorithm_version"], s["parameters"]) for s in provenance["chain"]]
        readme = (derived / README_FILE).read_text()
        for name in schema["files"]:
            assert f"### {name}" in readme
        for code, entry in schema["origin_codes"].items():
            assert f"| {code} | {entry['name']} |" in readme
        joints = schema["files"]["joints.parquet"]["columns"]
        assert {c["name"]: c["unit"] for c in joints if c["name"] in ("x", "time", "e1", "qw")} == {
            "x": "m", "time": "s", "e1": "deg", "qw": "1"}


def test_each_parquet_file_shows_its_description_to_arrow_and_pandas(archived):
    derived = next(d for d in derived_dirs(archived["root"]) if (d / "joints.parquet").is_file())
    for name in ("markers.parquet", "joints.parquet", "skeleton.parquet", "quality.parquet"):
        path = derived / name
        arrow = {k.decode(): v.decode() for k, v in pq.read_table(path).schema.metadata.items()}
        footer = read_file_metadata(path)
        # The Arrow schema holds the footer's keys but the solver's bulky parameters.
        assert {k: v for k, v in footer.items() if k not in ("ARROW:schema", "motion_parameters")} == arrow
        columns = json.loads(arrow["columns"])
        assert sorted(columns) == sorted(pq.read_schema(path).names)
        attrs = pd.read_parquet(path).attrs
        assert attrs["columns"] == columns
        assert attrs["provenance"] == json.loads(footer["provenance"])
        assert attrs["description"] == file_entry(name).meaning
        assert attrs["first_frame"] == int(footer["first_frame"])
        for column, field in zip(pq.read_schema(path).names, pq.read_schema(path), strict=True):
            if pa.types.is_floating(field.type):
                assert columns[column]["unit"], (name, column)
    markers = pd.read_parquet(derived / "markers.parquet")
    assert markers.attrs["columns"]["x"]["unit"] == "m" and "origin_codes" in markers.attrs


def test_a_reader_without_this_code_reproduces_joints_and_origin_codes(archived):
    derived = next(d for d in derived_dirs(archived["root"]) if (d / "joints.parquet").is_file())
    run = subprocess.run([sys.executable, "-I", str(HERE / "independent_reader.py"), str(derived)],
                         capture_output=True, text=True, timeout=300, cwd=derived)
    assert run.returncode == 0, run.stderr
    read = json.loads(run.stdout)
    assert read["archive_modules_loaded"] == []

    motion = read_motion(derived)
    assert read["joints"]["names"] == list(motion.skeleton.joint_names)
    positions = np.array([[[math.nan if v is None else v for v in p] for p in frame]
                          for frame in read["joints"]["positions"]], dtype=np.float64)
    np.testing.assert_array_equal(positions, motion.world_positions)
    assert read["joints"]["origin"] == [[ORIGIN_NAMES[int(c)] for c in row] for row in motion.joint_origin]

    markers = read_markers(derived / "markers.parquet")
    marker_positions = np.array(read["markers"]["positions"], dtype=np.float64)
    np.testing.assert_array_equal(marker_positions, markers.positions)
    assert read["markers"]["origin"] == [[ORIGIN_NAMES[int(c)] for c in row] for row in markers.origin]

    first_frame = load_fields(derived, "capture", ("first_frame",))["first_frame"]
    assert read["first_frame"] == read["joints"]["kv_first_frame"] == first_frame
    assert read["c3d_frames"][0] == first_frame and len(read["c3d_frames"]) == motion.n_frames
    for name, units in read["units"].items():
        assert list(units) == pq.read_schema(derived / name).names
    assert read["units"]["joints.parquet"]["x"] == "m" and read["units"]["quality.parquet"]["time"] == "s"
    provenance = json.loads((derived / "provenance.json").read_text())
    assert read["stages"] == {s["stage"]: s["algorithm_version"] for s in provenance["chain"]}


def _texts_inside(path: Path) -> bytes:
    """A file's bytes, and for a Parquet file also its metadata as the Arrow schema
    holds it (serialised in base64 in the footer, where a byte search cannot see it)."""
    data = path.read_bytes()
    if path.suffix == ".parquet":
        meta = pq.read_table(path).schema.metadata or {}
        data += b"".join(k + v for k, v in meta.items())
    return data


def test_no_machine_path_enters_a_bag(archived):
    root, inbox = archived["root"], archived["inbox"]
    needles = {str(root), str(root.resolve()), str(inbox), str(inbox.resolve()), str(Path.home())}
    bags = sorted((root / "captures").iterdir())
    assert len(bags) == 3
    for bag in bags:
        for path in sorted(p for p in bag.rglob("*") if p.is_file() and "original" not in p.relative_to(bag).parts):
            data = _texts_inside(path)
            for needle in needles:
                assert needle.encode() not in data, f"{path.relative_to(root)} holds {needle}"


def test_provenance_records_the_inbox_relative_source_and_the_host(archived):
    by_name = {Path(r["path"]).name: r for r in archived["results"]}
    result = by_name["synthetic_s5_trial01.c3d"]
    derived = Path(result["derived_dir"])
    provenance = json.loads((derived / "provenance.json").read_text())
    assert provenance["delivery"]["path"] == "synthetic_s5/synthetic_s5_trial01.c3d"
    assert provenance["delivery"]["host"]
    assert provenance["session"]["folder"] == "synthetic_s5"
    record = json.loads((Path(result["package"]) / "capture.json").read_text())
    assert record["source_path"] == "synthetic_s5/synthetic_s5_trial01.c3d"
    assert record["source_host"] == provenance["delivery"]["host"]
    loose = json.loads((Path(by_name["alone.c3d"]["package"]) / "capture.json").read_text())
    assert loose["source_path"] == "alone.c3d"


def test_the_catalog_names_the_marker_set_the_skeleton_stage_used(archived):
    loose = next(r for r in archived["results"] if Path(r["path"]).name == "alone.c3d")
    row, _ = catalog.capture_rows(Path(loose["package"]))
    assert row["marker_set"] == "dense72"
    assert row["source_path"] == "alone.c3d"


def test_inbox_relative_paths(tmp_path):
    inbox = tmp_path / "inbox"
    (inbox / "s1").mkdir(parents=True)
    assert inbox_relative(inbox / "s1" / "t.c3d", inbox) == "s1/t.c3d"
    assert inbox_relative(inbox, inbox) == "."
    # Outside the inbox, or with none known: the name alone, never the machine's path.
    assert inbox_relative(tmp_path / "elsewhere" / "t.c3d", inbox) == "t.c3d"
    assert inbox_relative("/data/x/t.c3d", None) == "t.c3d"
    session = portable_session({"kind": "session", "folder": str(inbox / "s1"),
                                "file": str(inbox / "s1" / "session.yaml"), "piece": "Giselle"}, inbox)
    assert session == {"kind": "session", "folder": "s1", "file": "s1/session.yaml", "piece": "Giselle"}


def test_the_registry_names_each_file_once():
    names = [f.name for f in FILES]
    assert len(names) == len(set(names))
    for entry in FILES:
        families = [c.name for c in entry.columns if c.family]
        exact = [c.name for c in entry.columns if not c.family]
        assert len(exact) == len(set(exact)) and len(families) == len(set(families)), entry.name


def test_the_description_is_in_the_bag_manifest(archived):
    for bag in sorted((archived["root"] / "captures").iterdir()):
        listed = {line.split(maxsplit=1)[1] for line in (bag / "manifest-sha256.txt").read_text().splitlines()}
        for derived in bag.glob("data/derived/*"):
            for name in (README_FILE, SCHEMA_FILE):
                assert f"data/derived/{derived.name}/{name}" in listed


def test_a_reprocessed_version_describes_itself_with_its_own_chain(archived, tmp_path, monkeypatch):
    from dataclasses import replace

    from flows import reprocess, stages

    root = tmp_path / "archive"
    shutil.copytree(archived["root"], root)
    loose = next(r for r in archived["results"] if Path(r["path"]).name == "alone.c3d")
    # A new report version: only the report stage reruns, every other file is reused.
    monkeypatch.setattr(stages, "STAGES", tuple(
        replace(s, version=s.version + "-next") if s.name == "report" else s for s in stages.STAGES))
    plan = reprocess.plan_capture(root / "captures" / loose["capture_id"])
    assert plan["rerun"] == ["report"]
    work.reprocess_capture(ReprocessPlan.from_json(plan), str(root))
    derived = root / "captures" / loose["capture_id"] / "data" / "derived" / plan["new_key"]
    schema = json.loads((derived / SCHEMA_FILE).read_text())
    assert set(schema["files"]) == {p.name for p in derived.iterdir() if p.is_file()}
    assert schema["undescribed"] == {}
    assert schema["capture"]["version_key"] == plan["new_key"]
    assert [s["algorithm_version"] for s in schema["stages"]] == [s["algorithm_version"] for s in plan["chain"]]
    assert schema["stages"][-1]["algorithm_version"].endswith("-next")
