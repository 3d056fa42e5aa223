"""The ingest flow under a real Prefect run: every file accounted for, nothing lost."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from archive.carriers import load_capture
from flows.pipeline import archive_paths
from flows.stages import STAGE_BY_NAME, STAGE_NAMES
from tests.c3d_files import body_like, write_c3d
from tests.conftest import manifest_entries, shared_c3d_dir

pytestmark = pytest.mark.flow


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def corpus_copy(tmp_path_factory) -> Path:
    copy = tmp_path_factory.mktemp("inbox") / "c3d"
    shutil.copytree(shared_c3d_dir(), copy)
    return copy


@pytest.fixture(scope="module")
def corpus_ingested(prefect_harness, corpus_copy, tmp_path_factory):
    archive = tmp_path_factory.mktemp("archive")
    results = archive_paths(paths=[str(corpus_copy)], archive_root=str(archive))
    return archive, results


def test_every_corpus_file_is_archived_or_quarantined(corpus_ingested, corpus_copy):
    archive, results = corpus_ingested
    inputs = sorted(str(p) for p in corpus_copy.rglob("*.c3d"))
    assert sorted(r["path"] for r in results) == inputs
    assert len(inputs) == len(manifest_entries())
    by_status = {s: [r for r in results if r["status"] == s] for s in ("archived", "quarantined", "duplicate")}
    assert len(by_status["archived"]) + len(by_status["quarantined"]) == len(inputs)
    expected_refused = {"optitrack_mocap36.c3d", "bad_parameter_section.c3d", "giant.c3d"}
    assert {Path(r["path"]).name for r in by_status["quarantined"]} == expected_refused
    for r in by_status["quarantined"]:
        assert r["errors"] and r["path"] in r["errors"][0]
        q = archive / "quarantine" / r["sha256"]
        original = next(q.glob("*.c3d"))
        assert _sha(original) == r["sha256"] == _sha(Path(r["path"]))
        assert json.loads((q / "report.json").read_text())["errors"]
    assert not any((archive / ".staging").iterdir())


def test_archived_packages_hold_the_original_and_derived_carrier(corpus_ingested):
    archive, results = corpus_ingested
    for r in results:
        if r["status"] != "archived":
            continue
        package = archive / "captures" / r["capture_id"]
        record = json.loads((package / "capture.json").read_text())
        assert record["sha256"] == r["sha256"]
        assert _sha(package / record["original"]) == r["sha256"]
        derived = package / "data" / "derived" / r["version_key"]
        provenance = json.loads((derived / "provenance.json").read_text())
        assert provenance["source"]["sha256"] == r["sha256"]
        assert provenance["version_key"] == r["version_key"]
        assert provenance["flow_run_id"]
        assert [s["stage"] for s in provenance["chain"]] == list(STAGE_NAMES)
        assert set(provenance["stages"]) <= set(STAGE_NAMES)
        validation = json.loads((derived / "validation.json").read_text())
        assert validation["frames"] == r["frames"]
        for stage, outcome in r["stages"].items():
            if outcome["status"] == "done":
                for name in STAGE_BY_NAME[stage].outputs:
                    optional = name in {"motion.bvh", "motion.glb", "joints.parquet", "skeleton.parquet",
                                        "quality.parquet", "motion.mot", "motion_root_only.bvh", "markers.c3d"}
                    assert optional or (derived / name).is_file(), (r["path"], stage, name)
    cmu = next(r for r in results if r["path"].endswith("cmu_85_02.c3d"))
    derived = archive / "captures" / cmu["capture_id"] / "data" / "derived" / cmu["version_key"]
    capture = load_capture(derived)
    assert capture.positions.shape == (810, 41, 3)
    # The CMU file is recognised as the cmu41 set and goes through every stage.
    assert {k: v["status"] for k, v in cmu["stages"].items()} == dict.fromkeys(STAGE_NAMES, "done")
    for name in ("motion.bvh", "motion.glb", "motion.exr", "joints.parquet", "markers.parquet"):
        assert (derived / name).stat().st_size > 0


def test_second_ingest_reports_duplicates_and_writes_nothing(corpus_ingested, corpus_copy):
    archive, _ = corpus_ingested
    def stored():  # runs/ is the log of each run: a second run adds its own record
        return sorted(p.relative_to(archive) for p in archive.rglob("*") if p.relative_to(archive).parts[0] != "runs")

    before = stored()
    results = archive_paths(paths=[str(corpus_copy / "cmu"), str(corpus_copy / "c3d-org" / "giant.c3d")],
                           archive_root=str(archive))
    assert [r["status"] for r in results] == ["duplicate", "duplicate"]
    assert stored() == before


def test_session_yaml_travels_with_its_trials(prefect_harness, tmp_path):
    session = tmp_path / "inbox" / "s1"
    session.mkdir(parents=True)
    (session / "session.yaml").write_text("performer: P01\npiece: Giselle, Act II\nstatic: static.c3d\n")
    write_c3d(session / "static.c3d", body_like(seed=1), list("ABCDEF"))
    write_c3d(session / "trial1.C3D", body_like(seed=2), list("ABCDEF"))
    results = archive_paths(paths=[str(tmp_path / "inbox")], archive_root=str(tmp_path / "arch"))
    assert [r["status"] for r in results] == ["archived", "archived"]
    for r in results:
        record = json.loads((tmp_path / "arch" / "captures" / r["capture_id"] / "capture.json").read_text())
        assert record["session"]["performer"] == "P01" and record["session"]["kind"] == "session"


def _fuzzed(data: bytes, rng: np.random.Generator) -> bytes:
    buf = bytearray(data)
    kind = rng.integers(3)
    if kind == 0:  # truncated
        return bytes(buf[: int(rng.integers(1, len(buf)))])
    n_flips = int(rng.integers(1, 64))
    # Headers and parameters sit in the first blocks: flip there most often.
    limit = len(buf) if kind == 1 else min(len(buf), 4096)
    for pos in rng.integers(0, limit, size=n_flips):
        buf[pos] ^= 1 << int(rng.integers(8))
    return bytes(buf)


def test_fuzzed_real_files_are_always_accounted_for(prefect_harness, tmp_path):
    rng = np.random.default_rng(20261212)
    sources = ["cmu/cmu_85_02.c3d", "c3d-org/Eb015pi.c3d", "c3d-org/Eb015vr.c3d", "hdm05/HDM_dg_06-03_03_120.c3d",
               "c3d-org/mac_jump2.c3d", "c3d-org/phasespace_sample.c3d"]
    inbox = tmp_path / "fuzz"
    inbox.mkdir()
    for i in range(24):
        data = (shared_c3d_dir() / sources[i % len(sources)]).read_bytes()
        (inbox / f"fuzz_{i:02d}.c3d").write_bytes(_fuzzed(data, rng))
    results = archive_paths(paths=[str(inbox)], archive_root=str(tmp_path / "arch"))
    assert len(results) == 24
    for r in results:
        assert r["status"] in {"archived", "quarantined", "duplicate"}, r
        if r["status"] == "quarantined":
            assert r["errors"] and r["path"] in r["errors"][0], r
            assert (tmp_path / "arch" / "quarantine" / r["sha256"] / "report.json").exists()
        if r["status"] == "archived":
            assert (tmp_path / "arch" / "captures" / r["capture_id"] / "capture.json").exists()
    assert not any("internal error" in e for r in results for e in r["errors"]), results
    assert any(r["status"] == "quarantined" for r in results)
