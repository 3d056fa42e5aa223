"""Carriers in documented formats: exact round trips, no Python class path or .npz in a
derived version, readable with pyarrow and DuckDB alone, and carriers of format 1
(.npz and class paths) still read, and upgraded by a re-process."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from archive import carriers
from archive.bagging import is_valid_bag
from archive.carriers import CarrierError, load_capture, load_carrier, load_fields, save_carrier
from flows import stages
from flows.pipeline import archive_paths
from flows.reprocess import plan_archive, reprocess
from schemas.calibration import SkeletonCalibration
from schemas.motion import MotionResult
from synthetic.session import write_session
from tasks.ingest import read_c3d
from tests.conftest import REPO
from tests.generated import calibrated_pair
from tests.legacy_carriers import LEGACY_OUTPUTS, save_capture_v1, save_carrier_v1

CLASS_PATH_WORDS = ("__dataclass__", "schemas.", "tasks.", "flows.", "archive.")


def _same(a, b) -> None:
    """Equal carriers: same structure, arrays equal bit for bit (NaN where NaN), same dtype."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    elif hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b)
        for name in a.__dataclass_fields__:
            _same(getattr(a, name), getattr(b, name))
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b)
    else:
        assert a == b


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A capture read from a generated C3D and a calibration of the same marker set."""
    session = write_session(tmp_path_factory.mktemp("pair"), seed=5, n_trials=1, trial_seconds=1.0,
                            static_seconds=0.5)
    capture = read_c3d(next(session.glob("*static*.c3d")))
    return capture, calibrated_pair("dense72", seed=5, trial=1, trial_seconds=1.0)[-1]


def test_every_carrier_type_round_trips_exactly(pair, tmp_path):
    static, calibration = pair[0], pair[-1]
    assert isinstance(calibration, SkeletonCalibration)
    rng = np.random.default_rng(3)
    mapping = {"positions": rng.normal(size=(7, 4, 3)), "origin": rng.integers(0, 9, (7, 4)).astype(np.uint8),
               "flags": rng.random((7,)) > 0.5, "empty": np.zeros((0, 3)), "nan": float("nan"),
               "nested": {"tuple": (1, "a", np.float32(2.5)), "inf": float("-inf")}}
    mapping["positions"][2, 1] = np.nan
    for name, carrier in [("capture", static), ("calibration", calibration), ("mapping", mapping)]:
        save_carrier(carrier, tmp_path, name)
        _same(carrier if name != "mapping" else {**mapping, "nested": {"tuple": (1, "a", 2.5), "inf": float("-inf")}},
              load_carrier(tmp_path, name))
    fields = load_fields(tmp_path, "capture", ("rate", "positions"))
    assert fields["rate"] == static.rate and np.array_equal(fields["positions"], static.positions, equal_nan=True)


def test_a_carrier_names_no_python_class_and_holds_no_npz(pair, tmp_path):
    save_carrier(pair[-1], tmp_path, "calibration")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.arrays.parquet", "calibration.json"]
    text = (tmp_path / "calibration.json").read_text()
    assert not [w for w in CLASS_PATH_WORDS if w in text]
    stored = json.loads(text)
    assert stored["carrier_format"] == 2 and stored["content"]["__type__"] == "SkeletonCalibration"


def test_the_arrays_are_read_with_pyarrow_and_duckdb_alone(pair, tmp_path):
    """In a process that imports nothing of this project: the format as documented in
    archive/carriers.py is enough to rebuild an array."""
    static = pair[0]
    save_carrier(static, tmp_path, "capture")
    script = f"""
import json, sys
import duckdb, numpy as np, pyarrow.parquet as pq
folder = {str(tmp_path)!r}
stored = json.load(open(folder + "/capture.json"))
assert stored["content"]["fields"]["positions"] == {{"__array__": "positions"}}
(row,) = duckdb.connect().execute(f"SELECT dtype, shape, values_float64 FROM '{{folder}}/capture.arrays.parquet' "
                                  "WHERE name = 'positions'").fetchall()
positions = np.array(row[2], dtype=row[0]).reshape(row[1])
table = pq.read_table(folder + "/capture.arrays.parquet").to_pylist()
origin = next(r for r in table if r["name"] == "origin")
origin = np.array(origin["values_" + origin["dtype"]], dtype=origin["dtype"]).reshape(origin["shape"])
assert not [m for m in sys.modules if m.split(".")[0] in ("schemas", "tasks", "flows", "archive")]
np.save(folder + "/positions.npy", positions)
np.save(folder + "/origin.npy", origin)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert np.array_equal(np.load(tmp_path / "positions.npy"), static.positions, equal_nan=True)
    assert np.array_equal(np.load(tmp_path / "origin.npy"), static.origin)


def test_format_1_carriers_are_read_without_importing_by_class_path(pair, tmp_path, monkeypatch):
    static, calibration = pair[0], pair[-1]
    save_capture_v1(static, tmp_path)
    save_carrier_v1(calibration, tmp_path, "calibration")
    assert "tasks.skeleton.SkeletonCalibration" in (tmp_path / "calibration.json").read_text()

    def no_import(name, *args, **kwargs):
        raise AssertionError(f"imported {name} to read a carrier")

    monkeypatch.setattr(importlib, "import_module", no_import)
    _same(static, load_capture(tmp_path))
    _same(calibration, load_carrier(tmp_path, "calibration"))
    assert load_fields(tmp_path, "calibration", ("segments",))["segments"] == calibration.segments


def test_an_unknown_class_path_or_format_is_refused_by_name(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"__dataclass__": "os.system", "fields": {}}))
    np.savez(tmp_path / "x.npz")
    with pytest.raises(CarrierError, match=r"x\.json.*'os\.system'"):
        load_carrier(tmp_path, "x")
    (tmp_path / "y.json").write_text(json.dumps({"carrier_format": 99, "content": {}}))
    with pytest.raises(CarrierError, match=r"y\.json: carrier format 99"):
        load_carrier(tmp_path, "y")


# -- a bag written in format 1, as main wrote them before the carrier type names -----


def _legacy_stages() -> tuple[stages.StageSpec, ...]:
    suffix = f"+carrier-{carriers.CARRIER_FORMAT}"
    out = []
    for s in stages.STAGES:
        outputs = tuple(LEGACY_OUTPUTS.get(o.removesuffix(carriers.ARRAYS_SUFFIX), o) for o in s.outputs)
        out.append(stages.StageSpec(s.name, s.version.removesuffix(suffix), outputs))
    return tuple(out)


@pytest.fixture(scope="module")
def legacy_archive(prefect_harness, tmp_path_factory):
    """A session archived with the format-1 writer and the stage versions it went with."""
    inbox = tmp_path_factory.mktemp("inbox")
    session = write_session(inbox, seed=21, n_trials=1, trial_seconds=2.0, static_seconds=1.0)
    archive = tmp_path_factory.mktemp("archive")
    patch = pytest.MonkeyPatch()
    legacy = _legacy_stages()
    patch.setattr(stages, "STAGES", legacy)
    patch.setattr(stages, "STAGE_BY_NAME", {s.name: s for s in legacy})
    patch.setattr(stages, "save_carrier", save_carrier_v1)
    patch.setattr(stages, "save_capture", save_capture_v1)
    try:
        results = archive_paths(paths=[str(session)], archive_root=str(archive))
    finally:
        patch.undo()
    assert [r["status"] for r in results] == ["archived", "archived"], results
    return archive, results


def _class_paths_in(folder: Path) -> list[str]:
    found = []
    for path in folder.rglob("*.json"):
        text = path.read_text()
        found += [f"{path.name}: {w}" for w in CLASS_PATH_WORDS if w in text]
    return found


def test_a_format_1_bag_is_read_and_upgraded_by_a_reprocess(legacy_archive):
    archive, results = legacy_archive
    old_dirs = {r["capture_id"]: Path(r["derived_dir"]) for r in results}
    for old in old_dirs.values():
        assert (old / "capture.npz").is_file() and (old / "motion.npz").is_file()
        assert any("__dataclass__" in f for f in _class_paths_in(old))
    plans = plan_archive(str(archive))
    assert all(p["stale"] and p["rerun"][0] == "ingest" for p in plans), plans
    done = reprocess(archive_root=str(archive))
    assert sorted(d["status"] for d in done) == ["reprocessed", "reprocessed"], done
    for entry in done:
        package = archive / "captures" / entry["capture_id"]
        old, new = old_dirs[entry["capture_id"]], package / "data" / "derived" / entry["version_key"]
        assert old.is_dir() and new.is_dir() and old != new  # the old version is kept
        assert not list(new.glob("*.npz")) and not _class_paths_in(new)
        assert (new / "motion.arrays.parquet").is_file()
        assert is_valid_bag(package)
        # The same algorithms on the same original: the carriers and tables are equal.
        for name in ("capture", "gapfill", "calibration", "motion"):
            if (old / f"{name}.json").exists():
                _same(load_carrier(old, name), load_carrier(new, name))
        for table in ("markers.parquet", "joints.parquet", "quality.parquet"):
            assert pq.read_table(old / table).replace_schema_metadata(None).equals(
                pq.read_table(new / table).replace_schema_metadata(None)), table
        motion = load_carrier(new, "motion")
        assert isinstance(motion, MotionResult)
    assert not any(p["stale"] for p in plan_archive(str(archive)))


def test_nothing_in_the_pipeline_imports_by_class_path():
    """The carriers' reader maps type names; no module of the project builds classes
    from names stored in files."""
    for package in ("archive", "flows", "schemas", "tasks"):
        for path in (REPO / package).rglob("*.py"):
            assert "import_module(" not in path.read_text(), path.relative_to(REPO)
