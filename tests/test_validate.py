"""Validation: known gaps, jumps and frozen markers in small captures; real files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from schemas.capture import Capture
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from tasks.ingest import read_c3d
from tasks.validate import gap_position, gaps_of, runs_of_equal, validate_capture
from tests.c3d_files import body_like
from tests.conftest import shared_c3d_dir


def make_capture(positions: np.ndarray, labels: list[str] | None = None, rate: float = 100.0) -> Capture:
    n_frames, n_points, _ = positions.shape
    labels = labels or [f"M{i}" for i in range(n_points)]
    missing = np.isnan(positions).any(axis=2)
    positions = np.where(missing[..., None], np.nan, positions)
    return Capture(
        positions=positions,
        origin=np.where(missing, ORIGIN_MISSING, ORIGIN_MEASURED).astype(np.uint8),
        residuals=np.zeros((n_frames, n_points), np.float32),
        labels_raw=tuple(labels), labels=tuple(labels), subjects=("",) * n_points,
        point_kinds=("marker",) * n_points, rate=rate, first_frame=1,
        source_path="mem.c3d", source_sha256="0" * 64, reader="test", processor="Intel",
        units_declared="m", unit_scale=1.0, units_inferred=False,
        missing_rule_counts={"nan": int(missing.sum()), "missing": int(missing.sum())},
    )


def test_gaps_of_known_runs():
    mask = np.array([1, 1, 0, 0, 1, 0, 1, 1, 1], dtype=bool)
    assert gaps_of(mask) == [(0, 2), (4, 1), (6, 3)]
    assert gaps_of(np.zeros(4, bool)) == []


def test_gap_position():
    assert gap_position(0, 3, 10) == "start"
    assert gap_position(7, 3, 10) == "end"
    assert gap_position(2, 3, 10) == "interior"
    assert gap_position(0, 10, 10) == "whole"


def test_runs_of_equal():
    v = np.array([[0, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 1], [2, 2, 2], [2, 2, 2]], float)
    assert runs_of_equal(v) == [(1, 3), (4, 2)]


def test_report_counts_gaps_and_longest():
    p = body_like(n_frames=100, scale=1.0)
    p[10:25, 1] = np.nan
    p[0:3, 2] = np.nan
    p[97:, 3] = np.nan
    report = validate_capture(make_capture(p))
    json.dumps(report, allow_nan=False)
    assert report["status"] == "ok"
    per = report["missing"]["per_marker"]
    assert per["M1"]["gaps"] == [{"start": 10, "length": 15, "where": "interior"}]
    assert per["M2"]["gaps"][0]["where"] == "start"
    assert per["M3"]["gaps"][0]["where"] == "end"
    assert report["missing"]["longest_gap"] == {"marker": "M1", "start": 10, "length": 15, "seconds": 0.15}
    assert report["missing"]["samples"] == 15 + 3 + 3
    assert report["duration_s"] == pytest.approx(1.0)


def test_label_swap_shows_as_a_jump():
    p = body_like(n_frames=60, scale=1.0)
    p[30:, [0, 1]] = p[30:, [1, 0]]
    report = validate_capture(make_capture(p))
    jumping = {j["marker"] for j in report["jumps"]}
    assert jumping == {"M0", "M1"} and all(j["frame"] == 30 for j in report["jumps"])
    assert any(w["code"] == "suspicious-jumps" for w in report["warnings"])


def test_smooth_motion_has_no_jumps_or_frozen_markers():
    report = validate_capture(make_capture(body_like(n_frames=80, scale=1.0)))
    assert report["jumps"] == [] and report["frozen"] == []


def test_frozen_marker_is_reported():
    p = body_like(n_frames=100, scale=1.0)
    p[20:80, 4] = p[20, 4]
    report = validate_capture(make_capture(p))
    assert report["frozen"] == [{"marker": "M4", "start": 20, "length": 60}]


def test_expected_labels_missing_and_extra():
    report = validate_capture(make_capture(body_like(n_points=3, scale=1.0), ["A", "B", "C"]),
                              expected_labels=["A", "B", "D"])
    assert report["labels"]["missing"] == ["D"] and report["labels"]["extra"] == ["C"]
    assert any(w["code"] == "expected-markers-absent" for w in report["warnings"])


def test_all_missing_is_an_error():
    report = validate_capture(make_capture(np.full((10, 3, 3), np.nan)))
    assert report["status"] == "error"
    assert [e["code"] for e in report["errors"]] == ["no-measured-samples"]


def test_real_file_with_every_residual_negative_is_refused():
    capture = read_c3d(shared_c3d_dir() / "c3d-org" / "giant.c3d")
    report = validate_capture(capture)
    assert report["status"] == "error" and "residual < 0: 10295" in report["errors"][0]["message"]


def test_real_gaps_are_found_in_vicon_upper_limb():
    capture = read_c3d(shared_c3d_dir() / "ezc3d" / "vicon_upper_limb.c3d")
    report = validate_capture(capture)
    assert report["status"] == "ok"
    assert report["missing"]["samples"] == 305
    assert report["missing"]["longest_gap"]["length"] == 71
    assert any(g["where"] == "interior" for m in report["missing"]["per_marker"].values() for g in m["gaps"])
