"""The Parquet motion archive: round trips, an independent reader (DuckDB), the contract."""

from __future__ import annotations

import json
from decimal import Decimal

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from archive.motion_parquet import (
    FILE_NAMES,
    METRE_PARAMETERS,
    jsonable,
    on_grid,
    other_parameters,
    per_frame_parameters,
    read_file_metadata,
    read_markers,
    read_motion,
    read_motion_archive,
    rest_offsets_restored,
    write_motion_archive,
    write_parquet,
)
from schemas.conventions import ORIGIN_MISSING
from schemas.motion import forward_kinematics
from schemas.provenance import build_provenance, stage_record
from schemas.tables import METADATA_KEYS, RESOLUTION, SCHEMA_VERSION, TABLES, MarkerSamples
from tests.test_export_fixtures import make_markers, make_motion

MOTION_FIELDS = (
    "root_translation", "local_rotations", "local_translations", "world_positions", "euler_deg", "euler_singular",
    "joint_origin", "hip_displacement", "shoulder_displacement", "marker_rms", "bone_length_deviation",
)


def provenance() -> dict:
    return build_provenance(
        source_sha256="ab" * 32,
        source_name="ballet_01.c3d",
        chain=[stage_record("ingest", "1.0.0"), stage_record("export", "1.0.0", {"unit": "cm"})],
        markerset={"name": "dense72", "sha256": "cd" * 32},
        flow_run_id="run-1",
    )


def grid_bound(values: np.ndarray, step: float) -> np.ndarray:
    """How far a value on a ``step`` grid stored as float32 may be from ``values``."""
    return np.maximum(step / 2, np.spacing(np.abs(values).astype(np.float32)).astype(np.float64) / 2)


def assert_within(actual: np.ndarray, expected: np.ndarray, bound: np.ndarray | float, what: str) -> None:
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape and actual.dtype == expected.dtype, what
    np.testing.assert_array_equal(np.isnan(actual), np.isnan(expected), err_msg=what)
    finite = ~np.isnan(expected)
    error = np.abs(actual - expected)
    assert (error[finite] <= np.broadcast_to(bound, expected.shape)[finite]).all(), (
        f"{what}: max error {error[finite].max() if finite.any() else 0:.3g}"
    )


def assert_same_markers(a: MarkerSamples, b: MarkerSamples) -> None:
    """``b`` is ``a`` as archived: positions the nearest float32 (half a float32 step,
    6e-8 relative), everything else bit for bit."""
    assert a.labels == b.labels and a.rate == b.rate and a.first_frame == b.first_frame
    np.testing.assert_array_equal(b.positions, a.positions.astype(np.float32).astype(np.float64))
    assert_within(b.positions, a.positions, np.abs(a.positions) * 2.0**-24, "positions")
    np.testing.assert_array_equal(a.origin, b.origin)
    np.testing.assert_array_equal(a.residuals, b.residuals)
    assert b.positions.dtype == np.float64 and b.residuals.dtype == np.float32 and b.origin.dtype == np.uint8


def assert_same_motion(a, b) -> None:
    """``b`` is ``a`` as archived: the skeleton, flags and origins bit for bit; positions,
    rotations, angles and quality within half a step of their ``RESOLUTION`` grid."""
    sk_a, sk_b = a.skeleton, b.skeleton
    assert sk_a.joint_names == sk_b.joint_names and sk_a.rotation_orders == sk_b.rotation_orders
    assert sk_a.markerset == sk_b.markerset
    np.testing.assert_array_equal(sk_a.parents, sk_b.parents)
    np.testing.assert_array_equal(sk_a.offsets, sk_b.offsets)
    np.testing.assert_array_equal(sk_a.segment_lengths, sk_b.segment_lengths)
    assert a.rate == b.rate and a.first_frame == b.first_frame
    per_frame = per_frame_parameters(a)
    assert set(a.parameters) == set(b.parameters)
    position = RESOLUTION["position_m"]
    for key, value in a.parameters.items():
        if key in per_frame:
            if np.issubdtype(value.dtype, np.floating):
                bound = grid_bound(value, position) if key in METRE_PARAMETERS else np.abs(value) * 2.0**-24
                assert_within(b.parameters[key], value, bound, key)
            else:
                np.testing.assert_array_equal(value, b.parameters[key], err_msg=key)
            assert value.dtype == b.parameters[key].dtype
        else:
            assert jsonable(value) == b.parameters[key], key
    steps = {
        "root_translation": position, "local_translations": position, "world_positions": position,
        "hip_displacement": position, "shoulder_displacement": position, "marker_rms": position,
        "bone_length_deviation": position, "local_rotations": RESOLUTION["quaternion"],
        "euler_deg": RESOLUTION["euler_deg"],
    }
    for name in MOTION_FIELDS:
        expected, actual = getattr(a, name), getattr(b, name)
        if name in steps:
            assert_within(actual, expected, grid_bound(expected, steps[name]), name)
        else:
            np.testing.assert_array_equal(actual, expected, err_msg=name)
            assert actual.dtype == expected.dtype, name


@pytest.fixture(scope="module")
def archive_dir(tmp_path_factory):
    directory = tmp_path_factory.mktemp("archive")
    markers = make_markers(seed=1, n_frames=300, n_points=72)
    motion = make_motion(seed=2, n_frames=300, unsolved=40)
    prov = provenance()
    paths = write_motion_archive(directory, provenance=prov, markers=markers, motion=motion)
    return directory, paths, markers, motion, prov


def test_round_trip_returns_the_same_carriers(archive_dir):
    directory, _, markers, motion, prov = archive_dir
    back = read_motion_archive(directory)
    assert_same_markers(markers, back.markers)
    assert_same_motion(motion, back.motion)
    assert back.provenance == prov
    assert back.schema_version == SCHEMA_VERSION


@pytest.mark.parametrize("seed", range(4))
def test_round_trip_over_seeded_random_cases(tmp_path, seed):
    rng = np.random.default_rng(seed)
    markers = make_markers(seed=seed, n_frames=int(rng.integers(1, 80)), n_points=int(rng.integers(1, 20)))
    motion = make_motion(seed=seed, n_frames=int(rng.integers(1, 80)), unsolved=int(rng.integers(0, 5)))
    write_motion_archive(tmp_path, provenance={"seed": seed}, markers=markers, motion=motion)
    assert_same_markers(markers, read_markers(tmp_path / FILE_NAMES["markers"]))
    assert_same_motion(motion, read_motion(tmp_path))


def test_duckdb_sees_the_rows_columns_and_metadata(archive_dir):
    _, paths, markers, motion, prov = archive_dir
    con = duckdb.connect()
    expected_rows = {
        "markers": markers.n_frames * markers.n_points,
        "joints": motion.n_frames * motion.skeleton.n_joints,
        "skeleton": motion.skeleton.n_joints,
        "quality": motion.n_frames,
    }
    for table, path in paths.items():
        (rows,) = con.execute(f"SELECT count(*) FROM read_parquet('{path}')").fetchone()
        assert rows == expected_rows[table]
        columns = [r[0] for r in con.execute(f"DESCRIBE SELECT * FROM read_parquet('{path}')").fetchall()]
        assert columns[: len(TABLES[table])] == TABLES[table].names
        kv = {
            k.decode(): v.decode()
            for k, v in con.execute(f"SELECT key, value FROM parquet_kv_metadata('{path}')").fetchall()
        }
        assert set(METADATA_KEYS) <= set(kv)
        assert json.loads(kv["provenance"]) == prov
        assert kv["schema_version"] == SCHEMA_VERSION and kv["table"] == table
        assert float(kv["rate"]) == motion.rate if table != "markers" else float(kv["rate"]) == markers.rate
        assert kv["length_unit"] == "m" and kv["quaternion_order"] == "xyzw"


def test_duckdb_values_equal_the_carriers(archive_dir):
    _, paths, markers, motion, _ = archive_dir
    con = duckdb.connect()
    origin_counts = dict(
        con.execute(f"SELECT origin, count(*) FROM read_parquet('{paths['markers']}') GROUP BY origin").fetchall()
    )
    codes, counts = np.unique(markers.origin, return_counts=True)
    assert origin_counts == dict(zip(codes.tolist(), counts.tolist(), strict=True))
    p = 5
    f = 17
    x, y, z, residual, time = con.execute(
        f"SELECT x, y, z, residual, time FROM read_parquet('{paths['markers']}') "
        f"WHERE point = 'M{p:02d}' AND frame = {f}"
    ).fetchone()
    expected = markers.positions[f, p].astype(np.float32)
    if np.isnan(expected).any():
        assert x is None or np.isnan(x)
    else:
        assert (x, y, z) == tuple(expected.astype(np.float64).tolist())
    assert np.float32(residual) == markers.residuals[f, p]
    assert time == f / markers.rate
    hip = motion.skeleton.index("hip_r")
    rows = con.execute(
        f"SELECT frame, tx, ty, tz FROM read_parquet('{paths['joints']}') WHERE joint = 'hip_r' ORDER BY frame"
    ).fetchall()
    expected = on_grid(motion.local_translations[:, hip], RESOLUTION["position_m"]).astype(np.float64)
    np.testing.assert_array_equal(np.array([r[1:] for r in rows]), expected)
    assert [r[0] for r in rows] == list(range(motion.n_frames))
    (unsolved,) = con.execute(
        f"SELECT count(*) FROM read_parquet('{paths['joints']}') WHERE origin = {ORIGIN_MISSING}"
    ).fetchone()
    assert unsolved == int((motion.joint_origin == ORIGIN_MISSING).sum()) == 40
    parents = dict(con.execute(f"SELECT joint, parent FROM read_parquet('{paths['skeleton']}')").fetchall())
    assert parents["root"] is None and parents["knee_l"] == "hip_l"
    orders = dict(con.execute(f"SELECT joint, rotation_order FROM read_parquet('{paths['skeleton']}')").fetchall())
    assert orders == dict(zip(motion.skeleton.joint_names, motion.skeleton.rotation_orders, strict=True))


def test_files_are_zstd_with_dictionary_names(archive_dir):
    _, paths, _, _, _ = archive_dir
    for table, path in paths.items():
        meta = pq.ParquetFile(path).metadata
        for rg in range(meta.num_row_groups):
            for c in range(meta.num_columns):
                column = meta.row_group(rg).column(c)
                assert column.compression == "ZSTD"
                if column.path_in_schema in ("point", "joint", "parent", "rotation_order"):
                    assert ("RLE_DICTIONARY" in column.encodings
                            or "PLAIN_DICTIONARY" in column.encodings), (table, column)
        schema = pq.read_schema(path).remove_metadata()
        assert pa.schema(list(schema)[: len(TABLES[table])]).equals(TABLES[table])


def test_known_values_of_a_tiny_archive(tmp_path):
    positions = np.array([[[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]], [[1.5, 2.5, 3.5], [0.1, 0.2, 0.3]]])
    origin = np.array([[0, 255], [0, 2]], dtype=np.uint8)
    residuals = np.array([[0.5, -1.0], [0.25, np.nan]], dtype=np.float32)
    markers = MarkerSamples(("LKNE", "LANK"), positions, origin, residuals, rate=100.0, first_frame=11)
    paths = write_motion_archive(tmp_path, provenance={"k": "v"}, markers=markers)
    table = pq.read_table(paths["markers"])
    # Point-major: both frames of LKNE, then both of LANK.
    assert table.column("frame").to_pylist() == [0, 1, 0, 1]
    assert table.column("time").to_pylist() == [0.0, 0.01, 0.0, 0.01]
    assert table.column("point").to_pylist() == ["LKNE", "LKNE", "LANK", "LANK"]
    assert table.column("origin").to_pylist() == [0, 0, 255, 2]
    assert table.column("z").type == pa.float32()
    z = table.column("z").to_pylist()
    assert z[:2] == [3.0, 3.5] and np.isnan(z[2]) and z[3] == float(np.float32(0.3))
    meta = read_file_metadata(paths["markers"])
    assert meta["first_frame"] == "11" and json.loads(meta["provenance"]) == {"k": "v"}
    assert list(tmp_path.iterdir()) == [paths["markers"]]  # no temporary file left behind


def test_a_directory_without_tables_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_motion_archive(tmp_path)


def test_per_frame_parameters_become_quality_columns(archive_dir):
    _, paths, _, motion, _ = archive_dir
    vectors = motion.parameters["hip_displacement_vectors"]
    con = duckdb.connect()
    rows = con.execute(
        f'SELECT "hip_displacement_vectors[1,2]" FROM read_parquet(\'{paths["quality"]}\') ORDER BY frame'
    ).fetchall()
    expected = on_grid(vectors[:, 1, 2], RESOLUTION["position_m"]).astype(np.float64)
    np.testing.assert_array_equal([r[0] for r in rows], expected)
    meta = read_file_metadata(paths["joints"])
    assert "hip_displacement_vectors" not in json.loads(meta["motion_parameters"])


def test_zero_frames_round_trip(tmp_path):
    markers = make_markers(seed=9, n_frames=0, n_points=5)
    motion = make_motion(seed=9, n_frames=0)
    write_motion_archive(tmp_path, provenance={}, markers=markers, motion=motion)
    back = read_motion_archive(tmp_path)
    assert back.markers.positions.shape == (0, 5, 3) and back.markers.labels == markers.labels
    assert_same_motion(motion, back.motion)


def test_floats_are_byte_stream_split_and_frame_delta_coded(archive_dir):
    _, paths, _, _, _ = archive_dir
    for table, path in paths.items():
        meta = pq.ParquetFile(path).metadata
        schema = pq.read_schema(path)
        for c in range(meta.num_columns):
            column = meta.row_group(0).column(c)
            if pa.types.is_floating(schema.field(column.path_in_schema).type):
                assert "BYTE_STREAM_SPLIT" in column.encodings, (table, column.path_in_schema)
            if column.path_in_schema == "frame":
                assert "DELTA_BINARY_PACKED" in column.encodings, table


def test_rows_run_one_point_or_joint_at_a_time(archive_dir):
    _, paths, markers, motion, _ = archive_dir
    for table, name, n in (("markers", "point", markers.n_frames), ("joints", "joint", motion.n_frames)):
        t = pq.read_table(paths[table], columns=["frame", name])
        assert t.column("frame").to_pylist()[: n + 1] == [*range(n), 0]
        assert len(set(t.column(name).to_pylist()[:n])) == 1


def test_provenance_is_stored_once_per_file(archive_dir):
    _, paths, _, _, prov = archive_dir
    text = json.dumps(prov, sort_keys=True, allow_nan=False).encode()
    for path in paths.values():
        assert path.read_bytes().count(text) == 1, path.name


def test_archiving_what_was_read_back_changes_nothing(archive_dir, tmp_path):
    directory, paths, _, _, prov = archive_dir
    back = read_motion_archive(directory)
    again = write_motion_archive(tmp_path, provenance=prov, markers=back.markers, motion=back.motion)
    for table, path in paths.items():
        first, second = pq.read_table(path), pq.read_table(again[table])
        assert first.schema.equals(second.schema), table
        for name in first.column_names:  # NaN equal to NaN, values bit for bit
            np.testing.assert_array_equal(first.column(name).to_numpy(), second.column(name).to_numpy(), err_msg=name)


def test_fk_of_the_archived_local_values_stays_within_microns(archive_dir):
    directory, _, _, motion, _ = archive_dir
    back = read_motion_archive(directory).motion
    world, _ = forward_kinematics(back.skeleton.parents, back.root_translation, back.local_rotations,
                                  back.local_translations)
    solved = np.isfinite(motion.world_positions).all(axis=2)
    # Stored world positions: the float64 FK rounded to the 0.95 um grid.
    assert np.abs(back.world_positions - motion.world_positions)[solved].max() <= RESOLUTION["position_m"] / 2
    # FK of the stored rotations and translations: the rounding summed down each chain.
    assert np.abs(world - motion.world_positions)[solved].max() < 5e-6


# -- the 1.0.0 archives written before float32 -----------------------------------------
V1_NAME = pa.dictionary(pa.int32(), pa.string())
V1_COLUMNS = {
    "markers": [("frame", pa.int32()), ("time", pa.float64()), ("point", V1_NAME)]
    + [(c, pa.float64()) for c in "xyz"] + [("residual", pa.float32()), ("origin", pa.uint8())],
    "joints": [("frame", pa.int32()), ("time", pa.float64()), ("joint", V1_NAME)]
    + [(c, pa.float64()) for c in ("x", "y", "z", "qx", "qy", "qz", "qw", "e1", "e2", "e3", "tx", "ty", "tz")]
    + [("euler_singular", pa.bool_()), ("origin", pa.uint8())],
}


def write_v1_archive(directory, markers: MarkerSamples, motion, prov: dict) -> None:
    """The four tables as the 1.0.0 writer laid them out: frame-major float64 rows,
    metadata on the Arrow schema; built here with pyarrow alone."""

    def meta(table: str, rate: float, first_frame: int, **extra: str) -> dict[str, str]:
        return {"provenance": json.dumps(prov, sort_keys=True), "schema_version": "1.0.0", "table": table,
                "rate": repr(float(rate)), "first_frame": str(first_frame), "length_unit": "m",
                "time_unit": "s", "frame": "lab", "quaternion_order": "xyzw", **extra}

    def names(labels, n_frames):
        return pa.DictionaryArray.from_arrays(
            np.tile(np.arange(len(labels), dtype=np.int32), n_frames), pa.array(list(labels)))

    def write(table: str, columns: list, fields: list, metadata: dict[str, str]) -> None:
        pq.write_table(pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=metadata)),
                       directory / FILE_NAMES[table], compression="zstd")

    f, p = markers.n_frames, markers.n_points
    frame = np.repeat(np.arange(f, dtype=np.int32), p)
    xyz = markers.positions.reshape(-1, 3)
    write("markers", [frame, frame / markers.rate, names(markers.labels, f), xyz[:, 0], xyz[:, 1], xyz[:, 2],
                      markers.residuals.reshape(-1), markers.origin.reshape(-1)], V1_COLUMNS["markers"],
          meta("markers", markers.rate, markers.first_frame, names=json.dumps(list(markers.labels))))
    f, j = motion.n_frames, motion.skeleton.n_joints
    frame = np.repeat(np.arange(f, dtype=np.int32), j)
    values = np.concatenate([motion.world_positions, motion.local_rotations, motion.euler_deg,
                             motion.local_translations], axis=2).reshape(f * j, 13)
    write("joints", [frame, frame / motion.rate, names(motion.skeleton.joint_names, f)]
          + [values[:, k] for k in range(13)] + [motion.euler_singular.reshape(-1), motion.joint_origin.reshape(-1)],
          V1_COLUMNS["joints"], meta("joints", motion.rate, motion.first_frame,
                                     names=json.dumps(list(motion.skeleton.joint_names)),
                                     motion_parameters=json.dumps(jsonable(other_parameters(motion)))))
    sk = motion.skeleton
    joint_names = pa.array(list(sk.joint_names))
    write("skeleton", [
        pa.DictionaryArray.from_arrays(pa.array(np.arange(sk.n_joints, dtype=np.int32)), joint_names),
        pa.DictionaryArray.from_arrays(pa.array([int(i) if i >= 0 else None for i in sk.parents], pa.int32()),
                                       joint_names),
        sk.offsets[:, 0], sk.offsets[:, 1], sk.offsets[:, 2],
        pa.array(list(sk.rotation_orders)).dictionary_encode(), np.asarray(sk.segment_lengths)],
        [("joint", V1_NAME), ("parent", V1_NAME), ("offset_x", pa.float64()), ("offset_y", pa.float64()),
         ("offset_z", pa.float64()), ("rotation_order", V1_NAME), ("segment_length", pa.float64())],
        meta("skeleton", motion.rate, motion.first_frame, markerset=sk.markerset))
    frame = np.arange(f, dtype=np.int32)
    hip, shoulder = motion.hip_displacement, motion.shoulder_displacement
    columns = [frame, frame / motion.rate, motion.marker_rms, motion.bone_length_deviation,
               hip[:, 0], hip[:, 1], shoulder[:, 0], shoulder[:, 1]]
    fields = [("frame", pa.int32()), ("time", pa.float64())] + [(c, pa.float64()) for c in (
        "marker_rms", "bone_length_deviation", "hip_displacement_left", "hip_displacement_right",
        "shoulder_displacement_left", "shoulder_displacement_right")]
    layout = {}
    for name, array in per_frame_parameters(motion).items():
        flat = array.reshape(f, -1)
        cols = [f"{name}[{','.join(map(str, i))}]" for i in np.ndindex(*array.shape[1:])]
        layout[name] = {"shape": list(array.shape[1:]), "dtype": array.dtype.str, "columns": cols}
        columns += [np.ascontiguousarray(flat[:, k]) for k in range(len(cols))]
        fields += [(c, pa.from_numpy_dtype(array.dtype)) for c in cols]
    write("quality", columns, fields, meta("quality", motion.rate, motion.first_frame,
                                           per_frame_parameters=json.dumps(layout)))


def test_a_1_0_0_archive_reads_back_bit_for_bit(tmp_path):
    markers = make_markers(seed=5, n_frames=50, n_points=9)
    motion = make_motion(seed=6, n_frames=50, unsolved=6)
    write_v1_archive(tmp_path, markers, motion, {"old": True})
    back = read_motion_archive(tmp_path)
    assert back.schema_version == "1.0.0" and back.provenance == {"old": True}
    assert markers.labels == back.markers.labels and markers.first_frame == back.markers.first_frame
    np.testing.assert_array_equal(back.markers.positions, markers.positions)  # float64 stays float64
    np.testing.assert_array_equal(back.markers.origin, markers.origin)
    np.testing.assert_array_equal(back.markers.residuals, markers.residuals)
    for name in MOTION_FIELDS:
        np.testing.assert_array_equal(getattr(back.motion, name), getattr(motion, name), err_msg=name)
        assert getattr(back.motion, name).dtype == getattr(motion, name).dtype, name
    for key, value in per_frame_parameters(motion).items():
        np.testing.assert_array_equal(back.motion.parameters[key], value, err_msg=key)
    assert back.motion.skeleton.joint_names == motion.skeleton.joint_names


def test_an_unknown_major_version_is_refused(tmp_path):
    markers = make_markers(seed=1, n_frames=5, n_points=2)
    path = write_motion_archive(tmp_path, provenance={}, markers=markers)["markers"]
    table = pq.read_table(path)
    meta = read_file_metadata(path) | {"schema_version": "3.0.0"}
    pq.write_table(table.replace_schema_metadata(meta), path)
    with pytest.raises(ValueError, match=r"3\.0\.0"):
        read_markers(path)


def test_fixed_joints_get_their_rest_offsets_back_and_moving_ones_keep_theirs():
    offsets = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3000001], [0.0, -0.4, 0.0]])
    stored = np.broadcast_to(on_grid(offsets, RESOLUTION["position_m"]).astype(np.float64), (4, 3, 3)).copy()
    stored[2, 2, 1] += 1e-3  # joint 2 moves in its socket in one frame
    stored[1, 1] = np.nan  # joint 1 unsolved in one frame
    back = rest_offsets_restored(stored, offsets)
    np.testing.assert_array_equal(back[[0, 2, 3], 1], np.broadcast_to(offsets[1], (3, 3)))
    assert np.isnan(back[1, 1]).all()
    np.testing.assert_array_equal(back[:, 2], stored[:, 2])
    np.testing.assert_array_equal(back[:, 0], np.zeros((4, 3)))


@pytest.mark.parametrize("step", [RESOLUTION["position_m"], RESOLUTION["euler_deg"], RESOLUTION["quaternion"]])
def test_on_grid_keeps_its_bound_beyond_float32s_exact_range(step):
    # Unwrapped Euler angles of 32 fouettes reach 11520 degrees; a root may travel past 16 m.
    rng = np.random.default_rng(7)
    limit = 2.0**24 * step
    values = np.concatenate([rng.uniform(-limit, limit, 2000),
                             rng.uniform(0.9, 8.0, 2000) * limit * rng.choice([-1, 1], 2000)])
    stored = on_grid(values, step).astype(np.float64)
    assert_within(stored, values, grid_bound(values, step), f"step {step}")
    inside = np.abs(values) < limit
    np.testing.assert_array_equal(np.round(stored[inside] / step) * step, stored[inside])


def test_resolution_is_declared_only_where_values_lie_on_the_grids(archive_dir):
    _, paths, _, _, _ = archive_dir
    for name, path in paths.items():
        meta = read_file_metadata(path)
        assert ("resolution" in meta) == (name in ("joints", "quality")), name
        if "resolution" in meta:
            assert json.loads(meta["resolution"]) == RESOLUTION


def test_tables_of_two_schema_versions_are_refused_together(archive_dir, tmp_path):
    _, paths, _, _, _ = archive_dir
    for path in paths.values():
        (tmp_path / path.name).write_bytes(path.read_bytes())
    quality = tmp_path / FILE_NAMES["quality"]
    table = pq.read_table(quality)
    pq.write_table(table.replace_schema_metadata(read_file_metadata(quality) | {"schema_version": "1.0.0"}), quality)
    with pytest.raises(ValueError, match="not from one export"):
        read_motion(tmp_path)


def test_the_bench_can_measure_delta_coded_decimals_and_footers_without_the_arrow_schema(tmp_path):
    # write_parquet's measuring keywords (bench/bench_exports.py): a DECIMAL column goes
    # as delta-coded INT32, which DuckDB reads as the exact decimal and pandas as Decimal.
    units = np.array([1234567, -5, 0, 999999999], dtype=np.int64)
    raw = np.stack([units, units >> 63], axis=1)
    x = pa.Array.from_buffers(pa.decimal128(9, 6), 4, [None, pa.py_buffer(raw)])
    table = pa.table({"frame": np.arange(4, dtype=np.int32), "x": x}).replace_schema_metadata({"table": "t"})
    path = tmp_path / "t.parquet"
    write_parquet(table, path, store_schema=False)
    meta = pq.ParquetFile(path).metadata
    column = meta.row_group(0).column(1)
    assert column.physical_type == "INT32" and "DELTA_BINARY_PACKED" in column.encodings
    assert set(meta.metadata) == {b"table"}  # no ARROW:schema
    rows = duckdb.connect().execute(f"SELECT x, typeof(x) FROM read_parquet('{path}') ORDER BY frame").fetchall()
    assert rows == [(Decimal(int(u)).scaleb(-6), "DECIMAL(9,6)") for u in units]
    import pandas as pd

    assert pd.read_parquet(path)["x"].tolist() == [r[0] for r in rows]
    write_parquet(table, path)  # the archive's default keeps the Arrow schema
    assert b"ARROW:schema" in pq.ParquetFile(path).metadata.metadata


def test_rows_in_any_order_read_back_as_in_the_writers_order(archive_dir, tmp_path):
    directory, paths, _, _, _ = archive_dir
    ordered = read_motion_archive(directory)
    for name in ("markers", "joints", "skeleton", "quality"):
        table = pq.read_table(paths[name]).replace_schema_metadata(read_file_metadata(paths[name]))
        if name in ("markers", "joints"):
            table = table.take(np.random.default_rng(3).permutation(table.num_rows))
        pq.write_table(table, tmp_path / FILE_NAMES[name])
    shuffled = read_motion_archive(tmp_path)
    for field in ("positions", "origin", "residuals"):
        np.testing.assert_array_equal(getattr(shuffled.markers, field), getattr(ordered.markers, field))
    for field in MOTION_FIELDS:
        np.testing.assert_array_equal(getattr(shuffled.motion, field), getattr(ordered.motion, field))


@pytest.mark.parametrize("change", ["duplicate", "frame_out_of_range"])
def test_a_table_without_exactly_one_row_per_cell_is_refused(tmp_path, change):
    markers = make_markers(seed=1, n_frames=6, n_points=3)
    path = write_motion_archive(tmp_path, provenance={}, markers=markers)["markers"]
    table = pq.read_table(path).replace_schema_metadata(read_file_metadata(path))
    if change == "duplicate":
        table = pa.concat_tables([table.slice(0, 1), table.slice(0, table.num_rows - 1)])
    else:
        frames = table.column("frame").to_numpy().copy()
        frames[0] = -1
        table = table.set_column(0, "frame", pa.array(frames))
    pq.write_table(table, path)
    with pytest.raises(ValueError, match="one row per frame and name"):
        read_markers(path)
