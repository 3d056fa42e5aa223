"""A generated session through the whole pipeline, re-ingest, and re-processing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from archive.bagging import is_valid_bag
from archive.store import latest_version_key
from flows import stages
from flows.pipeline import archive_paths
from flows.reprocess import plan_archive, reprocess
from synthetic.session import write_session

pytestmark = pytest.mark.flow


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> Path:
    inbox = tmp_path_factory.mktemp("inbox")
    return write_session(inbox, seed=11, n_trials=2, trial_seconds=4.0, static_seconds=2.0)


@pytest.fixture(scope="module")
def archived(prefect_harness, session_dir, tmp_path_factory):
    archive = tmp_path_factory.mktemp("archive")
    results = archive_paths(paths=[str(session_dir.parent)], archive_root=str(archive))
    return archive, results


def test_generated_session_is_archived_end_to_end(archived, session_dir):
    archive, results = archived
    assert len(results) == 3 and all(r["status"] == "archived" for r in results)
    for r in results:
        assert {k: v["status"] for k, v in r["stages"].items()} == dict.fromkeys(stages.STAGE_NAMES, "done"), r
        derived = Path(r["derived_dir"])
        for name in ("markers.parquet", "joints.parquet", "motion.bvh", "motion.glb", "motion.exr",
                     "provenance.json", "validation.json", "qc.html"):
            assert (derived / name).stat().st_size > 0, name
        assert is_valid_bag(archive / "captures" / r["capture_id"])
        record = json.loads((archive / "captures" / r["capture_id"] / "capture.json").read_text())
        assert record["session"]["session_id"] == session_dir.name
        assert record["markerset"] == "dense72"
    static = next(r for r in results if "static" in r["path"])
    dynamic = [r for r in results if r is not static]
    for r in dynamic:
        assert r["stages"]["skeleton"]["summary"]["calibrated_on"] == "static trial"
        assert r["stages"]["gapfill"]["summary"]["reference"] == "static trial"
        record = json.loads((archive / "captures" / r["capture_id"] / "capture.json").read_text())
        assert record["static_capture_id"] == static["capture_id"]


def test_filled_samples_are_labelled_and_measured_ones_untouched(archived):
    from archive.carriers import load_capture, load_carrier

    _, results = archived
    for r in results:
        derived = Path(r["derived_dir"])
        capture = load_capture(derived)
        filled = load_carrier(derived, "gapfill")
        measured = np.asarray(capture.origin)[:, capture.marker_indices] == 0
        assert np.array_equal(filled["origin"] == 0, measured)
        before = np.asarray(capture.positions)[:, capture.marker_indices]
        assert np.array_equal(filled["positions"][measured], before[measured])


def test_second_ingest_archives_nothing_twice(archived, session_dir):
    archive, _ = archived
    def stored():  # runs/ is the log of each run: a second run adds its own record
        return sorted(p.relative_to(archive) for p in archive.rglob("*") if p.relative_to(archive).parts[0] != "runs")

    before = stored()
    runs_before = set((archive / "runs").iterdir())
    again = archive_paths(paths=[str(session_dir)], archive_root=str(archive))
    assert [r["status"] for r in again] == ["duplicate"] * 3
    assert stored() == before
    (new_run,) = set((archive / "runs").iterdir()) - runs_before
    assert sorted(json.loads(line)["status"] for line in (new_run / "results.jsonl").read_text().splitlines()) \
        == ["duplicate"] * 3


def test_nothing_is_stale_right_after_archiving(archived):
    archive, _ = archived
    assert not any(p["stale"] for p in plan_archive(str(archive)))


def test_a_new_stage_version_redoes_that_stage_and_later_ones_only(archived, monkeypatch):
    archive, results = archived
    bumped = tuple(
        stages.StageSpec(s.name, s.version + "+test", s.outputs) if s.name == "motion" else s for s in stages.STAGES
    )
    monkeypatch.setattr(stages, "STAGES", bumped)
    monkeypatch.setattr(stages, "STAGE_BY_NAME", {s.name: s for s in bumped})
    plans = plan_archive(str(archive))
    assert all(p["stale"] and p["rerun"] == ["motion", "export", "report"] for p in plans)
    listed = reprocess(archive_root=str(archive), dry_run=True)
    assert {r["capture_id"] for r in listed if r["stale"]} == {r["capture_id"] for r in results}
    assert all((Path(r["derived_dir"])).is_dir() for r in results)  # a dry run changes nothing
    done = reprocess(archive_root=str(archive))
    assert len(done) == 3
    for entry in done:
        assert {k: v["status"] for k, v in entry["stages"].items()} == {
            "ingest": "reused", "validate": "reused", "gapfill": "reused", "skeleton": "reused",
            "motion": "done", "export": "done", "report": "done"}
        package = archive / "captures" / entry["capture_id"]
        old, new = package / "data/derived" / entry["previous"], package / "data/derived" / entry["version_key"]
        assert old.is_dir() and new.is_dir() and old != new
        # Reused outputs are the very same files, not recomputed copies.
        assert os.stat(old / "gapfill.arrays.parquet").st_ino == os.stat(new / "gapfill.arrays.parquet").st_ino
        assert (new / "motion.bvh").stat().st_size > 0
        provenance = json.loads((new / "provenance.json").read_text())
        motion = next(c for c in provenance["chain"] if c["stage"] == "motion")
        assert motion["algorithm_version"].endswith("+test")
        record = json.loads((package / "capture.json").read_text())
        assert latest_version_key(record) == entry["version_key"] and entry["previous"] in record["derived"]
        assert is_valid_bag(package)
    assert not any(p["stale"] for p in plan_archive(str(archive)))
    assert not any((archive / ".staging").iterdir())
