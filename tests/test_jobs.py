"""The typed jobs at the task boundary: records of inputs.jsonl round-trip, a record of
other code is refused by name, a job is never changed in place, a bad record is a
failed result of a real run and the rest of the batch goes on."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from flows import batches, work
from flows.jobs import CaptureJob, CaptureUnit, JobRecordError, ReprocessPlan
from flows.reprocess import reprocess_units
from tests.c3d_files import body_like, write_c3d


def _inbox(tmp_path: Path) -> Path:
    inbox = tmp_path / "inbox"
    (inbox / "s1").mkdir(parents=True)
    (inbox / "s1" / "session.yaml").write_text("performer: P01\nstatic_trial: static.c3d\n")
    for i, name in enumerate(("s1/static.c3d", "s1/trial01.c3d", "s1/trial02.c3d", "loose.c3d")):
        write_c3d(inbox / name, body_like(n_frames=20 + i, seed=i), list("ABCDEF"))
    (inbox / "s2").mkdir()
    (inbox / "s2" / "session.yaml").write_text("performer: [unclosed\n")  # refused when the trials run
    write_c3d(inbox / "s2" / "trial01.c3d", body_like(n_frames=25, seed=9), list("ABCDEF"))
    (inbox / "outside.c3d").symlink_to(tmp_path)  # a link out of the inbox: refused
    return inbox


def _assert_holds(job, record: dict) -> None:
    """Every field of the record is in the job as it was written (arrays as tuples)."""
    for name, value in record.items():
        got = getattr(job, name)
        assert (list(got) if isinstance(got, tuple) else got) == value, name


def test_every_record_a_batch_writes_round_trips_through_its_unit(tmp_path):
    records = list(batches.ingest_units([str(_inbox(tmp_path))]))
    assert {r.get("role") for r in records} >= {"static", "dynamic", "loose"}
    assert any(r.get("refused") for r in records) and any(r.get("session_warnings") is None for r in records)
    for record in records:
        unit = CaptureUnit.from_json(json.loads(json.dumps(record)))
        assert CaptureUnit.from_json(unit.to_json()) == unit
        _assert_holds(unit, record)
        assert isinstance(unit.session_warnings, tuple)
        assert pickle.loads(pickle.dumps(unit)) == unit  # how it crosses to a Dask worker


def test_reprocess_plans_round_trip_over_seeded_cases():
    rng = np.random.default_rng(3)
    stages = ["ingest", "validate", "gapfill", "skeleton", "motion", "export", "report"]
    for case in range(40):
        cut = int(rng.integers(0, len(stages) + 1))
        plans = []
        for i in range(int(rng.integers(1, 6))):
            chain = [{"stage": s, "algorithm_version": f"{rng.integers(1, 4)}.0.0", "parameters": {"k": i}}
                     for s in stages]
            plans.append({"capture_id": f"c{case}-{i}", "package": f"/a/captures/c{case}-{i}",
                          "role": "static" if i == 0 else "dynamic", "bytes": int(rng.integers(0, 10**6)),
                          "static_capture_id": f"c{case}-0" if i else None, "latest": "v1", "new_key": "v2",
                          "stale": bool(rng.random() < 0.8), "reuse": stages[:cut], "rerun": stages[cut:],
                          "parameters": {"motion": {"k": float(rng.random())}}, "chain": chain})
        for record in reprocess_units(plans):
            plan = ReprocessPlan.from_json(json.loads(json.dumps(record)))
            assert ReprocessPlan.from_json(plan.to_json()) == plan
            _assert_holds(plan, record)


def test_a_record_of_other_code_is_refused_naming_the_field():
    with pytest.raises(JobRecordError, match=r"unknown fields \['colour'\]"):
        CaptureUnit.from_json({"path": "/in/a.c3d", "colour": "red"})
    with pytest.raises(JobRecordError, match="path"):
        CaptureUnit.from_json({"index": 3})
    with pytest.raises(JobRecordError, match="capture_id"):
        ReprocessPlan.from_json({"package": "/a/captures/x"})


def test_a_step_returns_a_new_job_and_leaves_the_one_it_was_given():
    unit = CaptureUnit(path="/in/s/trial.c3d", session={"kind": "invalid", "file": "/in/s/session.yaml",
                                                         "reason": "not YAML"}, role="dynamic")
    job = CaptureJob.of(unit)
    assert {f.name: getattr(job, f.name) for f in dataclasses.fields(CaptureUnit)} == dataclasses.asdict(unit)
    refused = work.check_session(job)
    assert refused.passing and "was refused: not YAML" in refused.error["message"]
    assert job.error is None and not job.passing
    with pytest.raises(dataclasses.FrozenInstanceError):
        job.sha256 = "0" * 64  # type: ignore[misc]


def test_a_bad_record_is_a_failed_result_and_the_rest_of_the_batch_is_archived(prefect_harness, tmp_path):
    from flows.pipeline import archive_batch

    inbox = tmp_path / "inbox"
    inbox.mkdir()
    for i in range(2):
        write_c3d(inbox / f"t{i}.c3d", body_like(n_frames=30, seed=20 + i), list("ABCDEF"))
    archive = tmp_path / "archive"
    folder, count = batches.plan_ingest([str(inbox)], archive)
    assert count == 2
    lines = (folder / batches.INPUTS).read_text().splitlines()
    bad = {**json.loads(lines[0]), "written_by": "another version"}
    (folder / batches.INPUTS).write_text("\n".join([json.dumps(bad), lines[1]]) + "\n")
    summary = archive_batch(run_folder=str(folder), archive_root=str(archive), run_name=folder.name)
    results = batches.read_results(folder)
    assert summary["counts"] == {"failed": 1, "archived": 1}
    failed = next(r for r in results if r["status"] == "failed")
    assert failed["path"] == bad["path"]
    assert "inputs.jsonl: record 0" in failed["errors"][0] and "written_by" in failed["errors"][0]
    assert Path(bad["path"]).is_file()  # nothing of it was touched
