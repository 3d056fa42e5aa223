"""The QC verdict: its measures from known arrays, its levels at the thresholds' edges,
generated sessions clean and badly gapped, and where it is recorded (qc.json, the page,
the catalog)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from archive import catalog
from archive.bagging import add_derived_version
from archive.qc import QC_FILE, QC_RECORD_FILE, QCInputs, qc_record, render_qc_html
from archive.qc_verdict import (
    bone_length_swing,
    capture_measures,
    fill_mask,
    judge,
    longest_run,
    measure_level,
)
from archive.store import write_json_atomic
from flows import stages
from schemas.conventions import (
    ORIGIN_COMBINED,
    ORIGIN_FLAGGED,
    ORIGIN_LINEAR,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
)
from schemas.qc_thresholds import QC_THRESHOLDS, QCThreshold
from tasks.gapfill import fill_gaps
from tasks.ik import solve_motion
from tests.conftest import REPO
from tests.generated import calibrated_pair
from tests.test_bagging import archive_capture, derived_files

RATE = 100.0


def test_fill_mask_counts_the_filler_s_codes_only():
    origin = np.array([[ORIGIN_MEASURED, ORIGIN_LINEAR, ORIGIN_MISSING, ORIGIN_FLAGGED, ORIGIN_COMBINED]], np.uint8)
    np.testing.assert_array_equal(fill_mask(origin), [[False, True, False, False, True]])


def test_longest_run_is_the_longest_stretch_down_any_column():
    mask = np.zeros((10, 3), bool)
    mask[1:4, 0] = True      # 3
    mask[2:7, 1] = True      # 5
    mask[8:10, 1] = True     # 2, after a break
    mask[9, 2] = True        # 1 at the end
    assert longest_run(mask) == 5
    assert longest_run(np.zeros((4, 2), bool)) == 0
    assert longest_run(np.zeros((0, 2), bool)) == 0


def test_bone_length_swing_is_the_largest_range_of_one_bone():
    # A root, a rigid child 0.3 m away, and a grandchild whose distance goes 0.10..0.13 m.
    n = 5
    p = np.zeros((n, 3, 3))
    p[:, 1, 2] = 0.3
    p[:, 2, 2] = 0.3 + np.array([0.10, 0.12, 0.13, 0.11, 0.10])
    p[2, 0] = np.nan  # an unsolved root in one frame leaves the other frames to judge
    assert bone_length_swing(p, [-1, 0, 1]) == pytest.approx(0.03)
    assert math.isnan(bone_length_swing(np.full((3, 2, 3), np.nan), [-1, 0]))
    assert math.isnan(bone_length_swing(p, [-1, -1, -1]))


def test_capture_measures_in_the_thresholds_units_and_of_body_markers_only():
    origin = np.zeros((200, 4), np.uint8)
    origin[10:60, 0] = ORIGIN_LINEAR    # 50 filled frames: 0.5 s at 100 Hz
    origin[0:20, 1] = ORIGIN_MISSING    # 20 left open
    origin[:, 3] = ORIGIN_LINEAR        # an unlabelled trajectory: not counted
    marker_rms = np.array([0.001, 0.002, np.nan, 0.004])
    measures = capture_measures(rate=RATE, filled_origin=origin, body_markers=np.array([True, True, True, False]),
                                marker_rms=marker_rms)
    assert measures["filled_percent"] == pytest.approx(100 * 50 / 600)
    assert measures["unfilled_percent"] == pytest.approx(100 * 20 / 600)
    assert measures["longest_fill_s"] == pytest.approx(0.5)
    assert measures["marker_rms_median_mm"] == pytest.approx(2.0)
    assert measures["bone_length_swing_mm"] is None  # no solved motion given
    assert set(measures) == {t.measure for t in QC_THRESHOLDS}
    everything = capture_measures(rate=RATE, filled_origin=origin)
    assert everything["longest_fill_s"] == pytest.approx(2.0)  # the trajectory's 200 frames
    assert capture_measures(rate=RATE) == dict.fromkeys(measures)


@pytest.mark.parametrize("threshold", QC_THRESHOLDS, ids=lambda t: t.measure)
def test_each_measure_passes_at_its_warn_limit_and_warns_at_its_fail_limit(threshold):
    step = 1e-9 * max(1.0, threshold.fail_above)
    assert measure_level(0.0, threshold) == "pass"
    assert measure_level(threshold.warn_above, threshold) == "pass"
    assert measure_level(threshold.warn_above + step, threshold) == "warn"
    assert measure_level(threshold.fail_above, threshold) == "warn"
    assert measure_level(threshold.fail_above + step, threshold) == "fail"
    assert measure_level(None, threshold) is None
    assert measure_level(float("nan"), threshold) is None


def test_the_verdict_is_the_worst_level_with_its_reasons_worst_first():
    limits = (QCThreshold("a", "measure a", "mm", 1.0, 2.0), QCThreshold("b", "measure b", "s", 10.0, 20.0))
    verdict = judge({"a": 1.5, "b": 25.0}, limits)
    assert verdict.verdict == "fail"
    assert verdict.levels == {"a": "warn", "b": "fail"}
    assert verdict.reasons == ("measure b 25 s: above 20 s (fail)", "measure a 1.5 mm: above 1 mm (warn)")
    verdict = judge({"a": 0.5, "b": None}, limits)
    assert verdict.verdict == "pass"
    assert verdict.reasons == ("measure a 0.5 mm: within 1 mm", "measure b: not measured")
    nothing = judge({}, limits)
    assert nothing.verdict is None and nothing.reasons == ("measure a: not measured", "measure b: not measured")


def test_a_threshold_must_warn_before_it_fails():
    with pytest.raises(ValueError, match="warn_above"):
        QCThreshold("x", "x", "mm", 5.0, 5.0)


def _solved(holes: list[tuple[int, int, int]] | None = None) -> tuple[QCInputs, dict]:
    """A generated dense72 trial (no occlusion) with ``holes`` (marker, start, stop)
    cut out, gap-filled and solved; its QC inputs and record."""
    ms, static, dynamic, calibration = calibrated_pair("dense72", seed=11, trial=1)
    positions = dynamic.markers_measured.copy()
    for marker, start, stop in holes or []:
        positions[start:stop, marker] = np.nan
    origin_in = np.where(np.isnan(positions).any(axis=2), ORIGIN_MISSING, ORIGIN_MEASURED).astype(np.uint8)
    filled, origin = fill_gaps(positions, rate=dynamic.rate, reference=static.markers_measured)
    motion = solve_motion(filled, dynamic.labels, calibration, rate=dynamic.rate, origin=origin, markerset=ms)
    q = QCInputs(tuple(dynamic.labels), dynamic.rate, positions, origin_in, filled, origin, motion)
    return q, qc_record(q)


def test_a_clean_generated_trial_passes():
    _, record = _solved()
    assert record["verdict"] == "pass", record["reasons"]
    measures = {k: m["value"] for k, m in record["measures"].items()}
    assert measures["filled_percent"] == 0.0 and measures["unfilled_percent"] == 0.0
    # The solve of clean generated markers: about a millimetre off, sockets a few mm.
    assert 0.1 < measures["marker_rms_median_mm"] < 3.0
    assert 0.5 < measures["bone_length_swing_mm"] < 15.0


def test_a_badly_gapped_generated_trial_warns_or_fails_and_says_why():
    q, record = _solved()
    n_frames = q.positions.shape[0]
    # A quarter of the markers each lose 40 % of the trial in one stretch.
    holes = [(m, n_frames // 4, n_frames // 4 + int(0.4 * n_frames)) for m in range(0, 72, 4)]
    _, record = _solved(holes)
    assert record["verdict"] in ("warn", "fail")
    levels = {k: m["level"] for k, m in record["measures"].items()}
    assert levels["longest_fill_s"] in ("warn", "fail")
    assert record["measures"]["longest_fill_s"]["value"] >= 0.4 * n_frames / q.rate - 1 / q.rate
    assert any("longest filled run" in r and "above" in r for r in record["reasons"])
    assert record["reasons"][0].endswith(f"({record['verdict']})")


def test_the_page_opens_with_the_verdict():
    q, record = _solved()
    page = render_qc_html(q, title="t", facts={"capture id": "x"}, record=record)
    verdict_at = page.index("<div id='qc-verdict' class='verdict verdict-pass'>")
    assert verdict_at < page.index("<table class='facts'>") < page.index("<section id='gap-map'>")
    for threshold in QC_THRESHOLDS:
        assert f"<td>{threshold.label}</td>" in page
    assert page == render_qc_html(q, title="t", facts={"capture id": "x"})  # the record is qc_record's


def test_the_catalog_lists_the_latest_version_s_verdict(tmp_path):
    root = tmp_path / "arch"
    unknown = archive_capture(root, "old", content=b"o" * 300)
    judged = archive_capture(root, "judged", content=b"j" * 300)
    catalog.record_capture(root, unknown.name)
    outputs = root / ".staging" / "work-v2"
    derived_files(outputs)
    write_json_atomic(outputs / QC_RECORD_FILE, {"verdict": "warn", "reasons": ["longest filled run ..."]})
    add_derived_version(root, judged.name, outputs, "v-0000000000000002",
                        {"chain": [{"stage": "report", "algorithm_version": "1.4.0"}],
                         "created_utc": "2026-03-01T00:00:00Z"})
    catalog.record_capture(root, judged.name)
    _, rows = catalog.query(root, "SELECT capture_id, latest_version_key, qc_verdict FROM captures "
                                  "ORDER BY capture_id")
    assert rows == sorted([(unknown.name, "v-0000000000000001", None), (judged.name, "v-0000000000000002", "warn")])
    assert catalog.rebuild(root)["captures"].equals(catalog.load(root)["captures"])


def test_an_ingest_only_capture_is_judged_on_its_samples_alone():
    origin = np.zeros((300, 2), np.uint8)
    origin[:90, 1] = ORIGIN_MISSING  # 15 % left open, nothing filled
    record = qc_record(QCInputs(("a", "b"), RATE, origin=origin))
    assert record["verdict"] == "warn"
    assert record["measures"]["unfilled_percent"]["value"] == pytest.approx(15.0)
    assert record["measures"]["marker_rms_median_mm"] == {**record["measures"]["marker_rms_median_mm"],
                                                          "value": None, "level": None}
    assert "median marker RMS: not measured" in record["reasons"]
    json.dumps(record, allow_nan=False)  # qc.json holds no NaN


def test_the_thresholds_are_the_ones_the_readme_lists():
    readme = (REPO / "README.md").read_text()
    for t in QC_THRESHOLDS:
        assert f"| {t.label} ({t.unit}) | {t.warn_above:g} | {t.fail_above:g} |" in readme, t.measure


def _through_the_stages(path: Path, work: Path) -> tuple[dict, str, stages.StageOutcome]:
    """A real C3D taken through the file-to-file stages as the pipeline runs them, no
    static trial; its qc.json, its page and the report stage's outcome."""
    work.mkdir()
    capture, ingested = stages.run_ingest(path, work, stages.INGEST_TIMEOUT_S)
    markerset = stages.detect_markerset(capture.labels)
    outcomes = {"ingest": ingested, "validate": stages.run_validate(work)[1],
                "gapfill": stages.run_gapfill(work, None, stages.GAPFILL_PARAMETERS),
                "skeleton": stages.run_skeleton(work, None, markerset),
                "motion": stages.run_motion(work, markerset, stages.MOTION_PARAMETERS),
                "export": stages.run_export(work, {"version_key": "v-test"})}
    log = {name: {"status": o.status, "note": o.note} for name, o in outcomes.items()}
    report = stages.run_report(work, stage_log=log)
    return json.loads((work / QC_RECORD_FILE).read_text()), (work / QC_FILE).read_text(), report


def test_a_real_plug_in_gait_take_is_judged_on_its_body_markers(shared_c3d, tmp_path):
    record, page, report = _through_the_stages(shared_c3d / "pycgm" / "Movement_trial.c3d", tmp_path / "work")
    assert report.status == "done" and report.summary == {"qc_verdict": record["verdict"]}
    measures = {k: m["value"] for k, m in record["measures"].items()}
    # Its fills and holes are on unlabelled trajectories only; its 39 markers are all measured.
    assert measures["filled_percent"] == 0.0 and measures["unfilled_percent"] == 0.0
    assert 1.0 < measures["marker_rms_median_mm"] < 10.0
    assert 2.0 < measures["bone_length_swing_mm"] < 20.0
    assert record["verdict"] == "pass", record["reasons"]
    assert "Rows in groups: markers: 39; unlabelled trajectories (no marker name): 42; virtual points " \
           "computed by a modelling package (not measured): 78" in page
    assert "<div id='qc-verdict' class='verdict verdict-pass'>" in page


def test_a_take_of_no_known_marker_set_says_why_it_has_no_skeleton(shared_c3d, tmp_path):
    record, page, _ = _through_the_stages(shared_c3d / "c3d-org" / "bigparlove.c3d", tmp_path / "work")
    assert "(the skeleton stage was skipped: labels match no known marker set)" in page
    assert record["measures"]["marker_rms_median_mm"]["value"] is None
    assert "median marker RMS: not measured" in record["reasons"]
    # Judged on its samples alone: its 31 markers are measured throughout.
    assert record["measures"]["unfilled_percent"]["value"] == 0.0
    assert record["verdict"] == "pass", record["reasons"]
