"""Carriers in documented formats: exact round trips, no Python class path or .npz in a
derived version, readable with pyarrow and DuckDB alone, damaged files refused by name,
and carriers of format 2 (list columns) and format 1 (.npz and class paths) still read,
format 1 upgraded by a re-process."""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from archive import carriers
from archive.bagging import is_valid_bag
from archive.carriers import CarrierError, load_capture, load_carrier, load_fields, save_carrier
from flows import stages
from flows.pipeline import archive_paths
from flows.reprocess import plan_archive, reprocess
from schemas.calibration import SkeletonCalibration
from schemas.capture import Capture
from schemas.description import CARRIER_DTYPES
from schemas.motion import MotionResult
from synthetic.session import write_session
from tasks.ingest import read_c3d
from tests.conftest import REPO
from tests.generated import calibrated_pair
from tests.legacy_carriers import LEGACY_OUTPUTS, save_capture_v1, save_carrier_v1

CLASS_PATH_WORDS = ("__dataclass__", "schemas.", "tasks.", "flows.", "archive.")
# Carriers written by the format-2 writer (main at 0345a7d), kept as written: "arrays",
# the mapping _format_2_arrays() gives, and "capture", the static trial (0.1 s) of
# write_session(seed=5) as read_c3d read it.
FORMAT_2 = REPO / "tests" / "data" / "carrier_format_2"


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
    assert stored["carrier_format"] == carriers.CARRIER_FORMAT == 3
    assert stored["content"]["__type__"] == "SkeletonCalibration"


def test_the_arrays_are_read_with_pyarrow_and_duckdb_alone(pair, tmp_path, monkeypatch):
    """In a process that imports nothing of this project: the format as documented in
    archive/carriers.py (and in the file's footer) is enough to rebuild an array, one
    split over several rows included."""
    static = pair[0]
    monkeypatch.setattr(carriers, "PART_BYTES", 4096)
    save_carrier(static, tmp_path, "capture")
    assert pq.read_table(tmp_path / "capture.arrays.parquet", columns=["name"]).num_rows > 3
    script = f"""
import json, sys
import duckdb, numpy as np, pyarrow.parquet as pq
folder = {str(tmp_path)!r}
path = folder + "/capture.arrays.parquet"
stored = json.load(open(folder + "/capture.json"))
assert stored["content"]["fields"]["positions"] == {{"__array__": "positions"}}
db = duckdb.connect()
footer = dict(db.execute(f"SELECT key, value FROM parquet_kv_metadata('{{path}}')").fetchall())
assert footer[b"byte_order"] == b"little" and footer[b"value_order"] == b"row-major (C)", footer
rows = db.execute(f"SELECT dtype, shape, values FROM read_parquet('{{path}}', file_row_number = true) "
                  "WHERE name = 'positions' ORDER BY file_row_number").fetchall()
dtype = np.dtype(rows[0][0]).newbyteorder("<")
positions = np.frombuffer(b"".join(r[2] for r in rows), dtype=dtype).reshape(rows[0][1])
table = pq.read_table(path).to_pylist()
parts = [r for r in table if r["name"] == "origin"]
origin = np.frombuffer(b"".join(r["values"] for r in parts), dtype=parts[0]["dtype"]).reshape(parts[0]["shape"])
assert not [m for m in sys.modules if m.split(".")[0] in ("schemas", "tasks", "flows", "archive")]
np.save(folder + "/positions.npy", positions)
np.save(folder + "/origin.npy", origin)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert np.array_equal(np.load(tmp_path / "positions.npy"), static.positions, equal_nan=True)
    assert np.array_equal(np.load(tmp_path / "origin.npy"), static.origin)


# -- exact round trips over seeded random arrays ------------------------------------


def _bits(a: np.ndarray) -> tuple[str, tuple[int, ...], bytes]:
    return a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()


def _random_array(rng: np.random.Generator, dtype_name: str) -> np.ndarray:
    """An array of ``dtype_name`` of 0 to 3 dimensions (sizes 0 to 4) holding random bit
    patterns (NaN payloads, -0.0, subnormals and infinities among the floats), at times
    not contiguous."""
    dtype = np.dtype(dtype_name)
    shape = tuple(int(n) for n in rng.integers(0, 5, int(rng.integers(0, 4))))
    size = int(np.prod(shape))
    if dtype.kind == "b":
        array = (rng.random(size) < 0.5).reshape(shape)
    else:
        array = rng.integers(0, 256, size * dtype.itemsize, dtype=np.uint8).view(dtype).reshape(shape)
    if array.ndim >= 2 and rng.random() < 0.3:
        array = array.T  # written in row-major order all the same
    return array


def _special_floats() -> dict[str, np.ndarray]:
    out = {}
    for name in ("float16", "float32", "float64"):
        dtype = np.dtype(name)
        info = np.finfo(dtype)
        bits = np.dtype(f"uint{8 * dtype.itemsize}")
        quiet_payload = np.array([np.nan], dtype).view(bits) | bits.type(1)
        out[name] = np.array([np.nan, -np.nan, -0.0, 0.0, np.inf, -np.inf, info.smallest_subnormal, info.max,
                              info.tiny], dtype)
        out[f"{name}_payload"] = quiet_payload.view(dtype)
    return out


@pytest.mark.parametrize("seed", range(12))
def test_seeded_random_arrays_round_trip_bit_for_bit(seed, tmp_path, monkeypatch):
    rng = np.random.default_rng(seed)
    if seed % 3 == 1:  # arrays split over rows at bytes that are not element boundaries
        monkeypatch.setattr(carriers, "PART_BYTES", int(rng.integers(1, 13)))
    if seed % 3 == 2:  # many row groups
        monkeypatch.setattr(carriers, "ROW_GROUP_BYTES", int(rng.integers(1, 64)))
    arrays = {f"a{i}": _random_array(rng, str(rng.choice(CARRIER_DTYPES))) for i in range(int(rng.integers(1, 10)))}
    carrier = {"top": arrays, "list": [arrays["a0"], {"inner": (arrays["a0"], 1.5)}], "special": _special_floats(),
               "zero_d": np.array(rng.integers(-9, 9)), "empty": np.zeros((0, 2, 0), dtype=np.float32)}
    save_carrier(carrier, tmp_path, "random")
    loaded = load_carrier(tmp_path, "random")
    for name, array in arrays.items():
        assert _bits(loaded["top"][name]) == _bits(array), name
        assert loaded["top"][name].flags.writeable and loaded["top"][name].flags.c_contiguous
    assert _bits(loaded["list"][1]["inner"][0]) == _bits(arrays["a0"])
    for name, array in _special_floats().items():
        assert _bits(loaded["special"][name]) == _bits(array), name
    assert loaded["zero_d"].shape == () and loaded["zero_d"] == carrier["zero_d"]
    assert _bits(loaded["empty"]) == _bits(carrier["empty"])


def test_every_dtype_the_writer_takes_and_big_shapes_round_trip(pair, tmp_path, monkeypatch):
    big = {"long": np.arange(1 << 21, dtype=np.float64) * np.pi, "wide": np.ones((3, 700_001), dtype=np.uint8),
           "deep": np.arange(2 ** 10, dtype=np.int16).reshape((2,) * 10),
           **{d: np.arange(6).astype(d).reshape(2, 3) for d in CARRIER_DTYPES}}
    save_carrier(big, tmp_path, "big")
    loaded = load_carrier(tmp_path, "big")
    assert all(_bits(loaded[k]) == _bits(v) for k, v in big.items())
    metadata = pq.read_metadata(tmp_path / "big.arrays.parquet")
    # The large array alone in its row group: a reader of it reads only its bytes.
    assert metadata.row_group(0).num_rows == 1 and metadata.num_row_groups >= 3
    with pytest.raises(TypeError, match="complex128"):
        save_carrier({"z": np.zeros(2, complex)}, tmp_path, "complex")
    with pytest.raises(TypeError, match=">f8"):
        save_carrier({"z": np.zeros(2, ">f8")}, tmp_path, "big_endian")
    # A capture's fields one by one, each read from its own rows and row groups.
    static = pair[0]
    monkeypatch.setattr(carriers, "PART_BYTES", 1000)
    monkeypatch.setattr(carriers, "ROW_GROUP_BYTES", 3000)
    save_carrier(static, tmp_path, "capture")
    for field in ("positions", "origin", "residuals"):
        assert _bits(load_fields(tmp_path, "capture", (field,))[field]) == _bits(getattr(static, field))
    _same(static, load_carrier(tmp_path, "capture"))


# -- carriers of format 2, as the format-2 writer wrote them --------------------------


def _format_2_arrays() -> dict:
    """The arrays of tests/data/carrier_format_2/arrays: one of each dtype the writer
    takes, from arithmetic alone (no random generator), NaN, -0.0 and inf included."""
    floats = np.arange(24, dtype=np.float64).reshape(2, 3, 4) / 7 - 1
    floats[0, 1, 2], floats[1, 0, 0], floats[1, 2, 3], floats[0, 0, 1] = np.nan, -0.0, np.inf, -np.inf
    out = {"float64": floats, "float32": floats.astype(np.float32), "float16": floats[0].astype(np.float16),
           "bool": np.arange(10) % 3 == 0, "empty": np.zeros((0, 3)), "scalar": np.array(2.5),
           "nested": {"origin": (np.arange(12, dtype=np.uint8) * 23).reshape(3, 4)}}
    for kind in ("int", "uint"):
        for bits in (8, 16, 32, 64):
            dtype = np.dtype(f"{kind}{bits}")
            info = np.iinfo(dtype)
            out[dtype.name] = np.array([info.min, info.max, 0, 1, info.max // 3], dtype=dtype)
    return out


def test_format_2_carriers_are_still_read():
    assert json.loads((FORMAT_2 / "arrays.json").read_text())["carrier_format"] == 2
    assert "values_float64" in pq.read_schema(FORMAT_2 / "arrays.arrays.parquet").names
    expected = _format_2_arrays()
    loaded = load_carrier(FORMAT_2, "arrays")
    assert loaded.keys() == expected.keys()
    for name, array in expected.items():
        if name == "nested":
            assert _bits(loaded[name]["origin"]) == _bits(array["origin"])
        else:
            assert _bits(loaded[name]) == _bits(array), name
    capture = load_capture(FORMAT_2)
    assert isinstance(capture, Capture) and capture.positions.shape == (12, len(capture.labels), 3)
    assert np.isnan(capture.positions[capture.origin == 255]).all()
    fields = load_fields(FORMAT_2, "capture", ("origin", "rate"))
    assert _bits(fields["origin"]) == _bits(capture.origin) and fields["rate"] == capture.rate


# -- damaged files -----------------------------------------------------------------


def _damaged_copies(source: Path, name: str, tmp_path: Path) -> list[Path]:
    """Folders holding the carrier ``name`` of ``source`` with its arrays file cut short
    (empty, half, all but its last bytes) or with its footer overwritten."""
    arrays_file = carriers.carrier_files(name)[0]
    data = (source / arrays_file).read_bytes()
    damaged = {"empty": b"", "half": data[: len(data) // 2], "short": data[:-7],
               "footer": data[:-40] + bytes(range(32)) + data[-8:]}
    folders = []
    for label, content in damaged.items():
        folder = tmp_path / f"{source.name}-{label}"
        folder.mkdir()
        shutil.copy(source / f"{name}.json", folder)
        (folder / arrays_file).write_bytes(content)
        folders.append(folder)
    return folders


def test_a_damaged_arrays_file_is_refused_by_name(pair, tmp_path):
    written = tmp_path / "written"
    save_carrier(pair[0], written, "capture")
    for source in (written, FORMAT_2):
        for folder in _damaged_copies(source, "capture", tmp_path):
            for read in (lambda f: load_carrier(f, "capture"), lambda f: load_fields(f, "capture", ("origin",))):
                with pytest.raises(CarrierError, match=rf"{folder.name}/capture\.arrays\.parquet"):
                    read(folder)


def test_values_that_disagree_with_their_shape_or_dtype_are_refused(tmp_path):
    save_carrier({"a": np.zeros(3)}, tmp_path, "x")
    for dtype, shape, values, error in [("float64", [4], bytes(24), "holds 24 bytes, not the 32"),
                                        ("object", [3], bytes(24), "'object'"),
                                        ("float64", [-1, -3], bytes(24), "shape")]:
        table = pa.Table.from_arrays([pa.array(["a"]), pa.array([dtype]), pa.array([shape], pa.list_(pa.int64())),
                                      pa.array([values], pa.large_binary())], schema=carriers.ARRAYS_SCHEMA)
        pq.write_table(table, tmp_path / "x.arrays.parquet")
        with pytest.raises(CarrierError, match=rf"x\.arrays\.parquet: array 'a' .*{error}"):
            load_carrier(tmp_path, "x")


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
