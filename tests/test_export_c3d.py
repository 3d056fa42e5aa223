"""The gap-filled C3D, read back by ezc3d and by py-c3d (PyPI ``c3d``).

Each capture goes through the pipeline's stages; the C3D is compared with the
archive's markers (``markers.parquet``), sample by sample, in the original's unit.
"""

from __future__ import annotations

import warnings

import c3d
import ezc3d
import numpy as np
import pytest

from schemas.conventions import (
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    ORIGIN_RIGID3,
)
from schemas.tables import MarkerSamples
from tasks.export_c3d import (
    C3dExportError,
    c3d_document,
    origin_runs,
    original_unit,
    point_records,
    write_c3d,
    written_residuals,
)
from tests.exported import EXPORT_SET, export_named

TOLERANCE_M = 1e-5  # 0.01 mm


@pytest.fixture(scope="module", params=EXPORT_SET)
def exported(request, tmp_path_factory):
    return export_named(request.param, tmp_path_factory.mktemp("c3d-export"))


def decode_runs(runs: np.ndarray, n_frames: int, n_points: int, first_frame: int) -> np.ndarray:
    """origin ``(n_frames, n_points)`` from run columns (point, first frame, frames, code)."""
    origin = np.full((n_frames, n_points), ORIGIN_MEASURED, dtype=np.uint8)
    for point, first, frames, code in np.asarray(runs, dtype=np.int64).T:
        start = first - first_frame
        origin[start : start + frames, point - 1] = code
    return origin


def ezc3d_runs(parameters: dict) -> np.ndarray:
    group = parameters["ORIGIN"]
    count = int(group["RUN_COUNT"]["value"][0])
    names = ["RUNS"] + [f"RUNS{k}" for k in range(2, 2 + count // 255)]
    return np.concatenate([np.asarray(group[n]["value"], dtype=np.float64).reshape(4, -1) for n in names],
                          axis=1)[:, :count]


def expected_metres_valid(e) -> tuple[np.ndarray, np.ndarray]:
    """The archive's markers and which samples the C3D holds as valid."""
    valid = ~np.isin(e.markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    return e.markers.positions, valid


# Captures whose real (or generated) gaps the filler closes: the residual and origin
# checks below meet filled samples there.
WITH_FILLS = ("ezc3d/vicon_upper_limb.c3d", "c3d-org/codamotion_gaitwands.c3d", "generated seed 5")


def test_the_c3d_is_written_and_the_set_holds_fills(exported):
    assert (exported.work / "markers.c3d").is_file(), exported.exports.get("c3d")
    assert exported.exports["c3d"]["origin_group"]["group"] == "ORIGIN"
    filled = ~np.isin(exported.markers.origin, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED))
    if exported.name in WITH_FILLS:
        assert filled.sum() > 10


def test_ezc3d_reads_the_archive_markers_in_the_original_unit(exported):
    e = exported
    read = ezc3d.c3d(str(e.work / "markers.c3d"))
    point = read["parameters"]["POINT"]
    assert point["UNITS"]["value"] == [e.capture.units_declared or "mm"]
    assert point["LABELS"]["value"] == list(e.markers.labels)
    assert float(point["RATE"]["value"][0]) == pytest.approx(e.capture.rate, rel=1e-6)
    assert read["header"]["points"]["first_frame"] + 1 == e.capture.first_frame
    xyz = np.transpose(read["data"]["points"][:3], (2, 1, 0)) * e.capture.unit_scale
    expected, valid = expected_metres_valid(e)
    assert xyz.shape == expected.shape
    assert np.abs(xyz[valid] - expected[valid]).max() <= TOLERANCE_M
    assert np.isnan(xyz[~valid]).all()

    residuals = read["data"]["meta_points"]["residuals"][0].T
    filled = ~np.isin(e.markers.origin, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED))
    measured = e.markers.origin == ORIGIN_MEASURED
    assert (residuals[filled] == 0).all()
    assert (residuals[~valid] == -1).all()
    stored = np.round(np.nan_to_num(e.markers.residuals.astype(np.float64), nan=0.0).clip(min=0))
    np.testing.assert_array_equal(residuals[measured], stored[measured])

    origin = decode_runs(ezc3d_runs(read["parameters"]), e.markers.n_frames, e.markers.n_points,
                         e.capture.first_frame)
    np.testing.assert_array_equal(origin, e.markers.origin)
    table = read["parameters"]["ORIGIN"]
    assert dict(zip(table["CODES"]["value"], table["NAMES"]["value"], strict=True)).items() <= ORIGIN_NAMES.items()


def test_py_c3d_reads_the_same_points_gaps_and_origin_group(exported):
    e = exported
    with open(e.work / "markers.c3d", "rb") as handle, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "No analog data found in file.")
        reader = c3d.Reader(handle)
        assert reader.first_frame == e.capture.first_frame
        assert reader.point_rate == pytest.approx(e.capture.rate, rel=1e-6)
        assert reader.get("POINT:UNITS").string_array.tolist() == [e.capture.units_declared or "mm"]
        assert [s.strip() for s in reader.point_labels] == list(e.markers.labels)
        count = int(reader.get("ORIGIN:RUN_COUNT").float_value)
        names = ["RUNS"] + [f"RUNS{k}" for k in range(2, 2 + count // 255)]
        runs = np.concatenate([reader.get(f"ORIGIN:{n}").float_array.reshape(-1, 4) for n in names])[:count].T
        codes = reader.get("ORIGIN:CODES").float_array.astype(int).tolist()
        frames = np.stack([points for _, points, _ in reader.read_frames()])
    assert set(codes) <= set(ORIGIN_NAMES) and ORIGIN_MISSING in codes
    np.testing.assert_array_equal(
        decode_runs(runs, e.markers.n_frames, e.markers.n_points, e.capture.first_frame), e.markers.origin)
    expected, valid = expected_metres_valid(e)
    xyz = frames[..., :3] * e.capture.unit_scale
    assert np.abs(xyz[valid] - expected[valid]).max() <= TOLERANCE_M
    residual = frames[..., 3]
    assert (residual[~valid] == -1).all() and (residual[valid] >= 0).all()
    filled = ~np.isin(e.markers.origin, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED))
    assert (residual[filled] == 0).all()


def markers_with_gaps(n_frames: int = 50, n_points: int = 4, first_frame: int = 11) -> MarkerSamples:
    rng = np.random.default_rng(9)
    positions = rng.normal(size=(n_frames, n_points, 3))
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    origin[5:9, 1] = ORIGIN_RIGID3
    origin[20:22, 2] = ORIGIN_MISSING
    positions[20:22, 2] = np.nan
    residuals = np.full((n_frames, n_points), 2.4, dtype=np.float32)
    return MarkerSamples(tuple(f"M{i}" for i in range(n_points)), positions, origin, residuals, 100.0, first_frame)


@pytest.mark.parametrize(("declared", "scale", "per_metre"), [("cm", 0.01, 100.0), ("m", 1.0, 1.0),
                                                               ("millimetres", 0.001, 1000.0), (None, 0.001, 1000.0)])
def test_the_original_unit_is_kept(tmp_path, declared, scale, per_metre):
    markers = markers_with_gaps()
    meta = write_c3d(markers, tmp_path / "m.c3d", units_declared=declared, unit_scale=scale)
    read = ezc3d.c3d(str(tmp_path / "m.c3d"))
    assert read["parameters"]["POINT"]["UNITS"]["value"] == [declared or "mm"] == [meta["unit"]]
    xyz = np.transpose(read["data"]["points"][:3], (2, 1, 0))
    ok = markers.origin != ORIGIN_MISSING
    np.testing.assert_allclose(xyz[ok], markers.positions[ok] * per_metre, rtol=1e-6, atol=1e-6 * per_metre)


def test_known_runs_and_residuals(tmp_path):
    markers = markers_with_gaps()
    np.testing.assert_array_equal(origin_runs(markers.origin, 11), [[2, 3], [16, 31], [4, 2], [3, 255]])
    write_c3d(markers, tmp_path / "m.c3d", units_declared="mm", unit_scale=0.001)
    read = ezc3d.c3d(str(tmp_path / "m.c3d"))
    residuals = read["data"]["meta_points"]["residuals"][0]
    assert residuals[1, 5:9].tolist() == [0.0] * 4 and residuals[2, 20:22].tolist() == [-1.0] * 2
    assert residuals[0, 0] == 2.0  # measured: as stored, in whole millimetres


def test_a_capture_without_fills_has_no_runs(tmp_path):
    markers = markers_with_gaps()
    plain = MarkerSamples(markers.labels, np.nan_to_num(markers.positions), np.zeros_like(markers.origin),
                          markers.residuals, markers.rate, 1)
    write_c3d(plain, tmp_path / "m.c3d", units_declared="mm", unit_scale=0.001)
    read = ezc3d.c3d(str(tmp_path / "m.c3d"))
    assert read["parameters"]["ORIGIN"]["RUN_COUNT"]["value"][0] == 0
    assert (read["data"]["meta_points"]["residuals"] == 2.0).all()


def test_more_runs_than_a_parameter_section_holds_are_refused():
    n_frames, n_points = 400, 60
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    origin[::2] = ORIGIN_RIGID3  # a run at every other frame of every point: 12,000 runs
    markers = MarkerSamples(tuple(f"M{i}" for i in range(n_points)), np.zeros((n_frames, n_points, 3)), origin,
                            np.zeros((n_frames, n_points), dtype=np.float32), 100.0, 1)
    with pytest.raises(C3dExportError, match="12000 runs"):
        c3d_document(markers, original_unit("mm", 0.001))


def test_an_unknown_unit_is_refused():
    with pytest.raises(C3dExportError, match="no C3D unit"):
        original_unit(None, 0.0254)


def test_runs_near_the_bound_are_read_back_by_py_c3d(tmp_path):
    # 7,400 runs over 255 points with long labels: near the most the writer accepts.
    n_points, n_frames = 255, 61
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    origin[1::2] = ORIGIN_RIGID3
    origin[-2, 5:] = ORIGIN_MEASURED
    labels = tuple(f"LongMarkerLabel_{i:03d}" for i in range(n_points))
    markers = MarkerSamples(labels, np.zeros((n_frames, n_points, 3)), origin,
                            np.zeros((n_frames, n_points), dtype=np.float32), 100.0, 1)
    assert origin_runs(origin, 1).shape[1] == 7400
    write_c3d(markers, tmp_path / "m.c3d", units_declared="mm", unit_scale=0.001)
    with open(tmp_path / "m.c3d", "rb") as handle, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "No analog data found in file.")
        reader = c3d.Reader(handle)
        names = ["RUNS"] + [f"RUNS{k}" for k in range(2, 2 + 7400 // 255)]
        runs = np.concatenate([reader.get(f"ORIGIN:{n}").float_array.reshape(-1, 4) for n in names])[:7400].T
        assert sum(1 for _ in reader.read_frames()) == n_frames
    np.testing.assert_array_equal(decode_runs(runs, n_frames, n_points, 1), origin)


def varied_markers(n_frames: int, n_points: int, first_frame: int, seed: int) -> MarkerSamples:
    """Markers with every kind of sample the writer meets: measured with small and
    large residuals (past a byte, past 16 bits, none stored), filled, flagged (with the
    recorder's coordinates) and missing, and measured ones at exactly (0, 0, 0)."""
    rng = np.random.default_rng(seed)
    positions = rng.normal(0.0, 1.5, (n_frames, n_points, 3))
    origin = np.zeros((n_frames, n_points), dtype=np.uint8)
    origin[rng.random(origin.shape) < 0.08] = ORIGIN_RIGID3
    origin[rng.random(origin.shape) < 0.05] = ORIGIN_FLAGGED
    origin[rng.random(origin.shape) < 0.08] = ORIGIN_MISSING
    positions[origin == ORIGIN_MISSING] = np.nan
    positions[(rng.random(origin.shape) < 0.03) & (origin == ORIGIN_MEASURED)] = 0.0
    residuals = rng.uniform(0.0, 4.0, origin.shape).astype(np.float32)
    residuals[rng.random(origin.shape) < 0.03] = 300.0
    residuals[rng.random(origin.shape) < 0.03] = 40000.0
    residuals[rng.random(origin.shape) < 0.03] = np.nan
    labels = tuple(f"Marker_{i:03d}" for i in range(n_points))
    return MarkerSamples(labels, positions, origin, residuals, 120.0, first_frame)


@pytest.mark.parametrize(("n_frames", "n_points", "first_frame"), [
    (1, 3, 1), (32, 8, 7), (300, 40, 1), (64, 16, 65000),  # 32 x 8 records end on a block boundary
    (100, 4, 65500),  # a last frame past 65535: written by ezc3d whole
])
@pytest.mark.parametrize(("declared", "scale"), [("mm", 0.001), ("m", 1.0)])
def test_the_file_is_the_bytes_ezc3d_writes(tmp_path, n_frames, n_points, first_frame, declared, scale):
    markers = varied_markers(n_frames, n_points, first_frame, seed=n_frames + n_points)
    write_c3d(markers, tmp_path / "written.c3d", units_declared=declared, unit_scale=scale)
    c3d_document(markers, original_unit(declared, scale)).write(str(tmp_path / "ezc3d.c3d"))
    expected = (tmp_path / "ezc3d.c3d").read_bytes()
    assert (tmp_path / "written.c3d").read_bytes() == expected
    # The point records numpy makes are ezc3d's data section.
    records = point_records(markers, original_unit(declared, scale), written_residuals(markers)).tobytes()
    data_start = (int.from_bytes(expected[16:18], "little") - 1) * 512
    assert expected[data_start:data_start + len(records)] == records
