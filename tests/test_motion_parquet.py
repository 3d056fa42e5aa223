"""The Parquet motion archive: round trips, an independent reader (DuckDB), the contract."""

from __future__ import annotations

import json

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from archive.motion_parquet import (
    FILE_NAMES,
    jsonable,
    per_frame_parameters,
    read_file_metadata,
    read_markers,
    read_motion,
    read_motion_archive,
    write_motion_archive,
)
from schemas.conventions import ORIGIN_MISSING
from schemas.provenance import build_provenance, stage_record
from schemas.tables import METADATA_KEYS, SCHEMA_VERSION, TABLES, MarkerSamples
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


def assert_same_markers(a: MarkerSamples, b: MarkerSamples) -> None:
    assert a.labels == b.labels and a.rate == b.rate and a.first_frame == b.first_frame
    np.testing.assert_array_equal(a.positions, b.positions)  # NaN where NaN, bit for bit otherwise
    np.testing.assert_array_equal(a.origin, b.origin)
    np.testing.assert_array_equal(a.residuals, b.residuals)
    assert a.residuals.dtype == np.float32 and a.origin.dtype == np.uint8


def assert_same_motion(a, b) -> None:
    sk_a, sk_b = a.skeleton, b.skeleton
    assert sk_a.joint_names == sk_b.joint_names and sk_a.rotation_orders == sk_b.rotation_orders
    assert sk_a.markerset == sk_b.markerset
    np.testing.assert_array_equal(sk_a.parents, sk_b.parents)
    np.testing.assert_array_equal(sk_a.offsets, sk_b.offsets)
    np.testing.assert_array_equal(sk_a.segment_lengths, sk_b.segment_lengths)
    assert a.rate == b.rate and a.first_frame == b.first_frame
    per_frame = per_frame_parameters(a)
    assert set(a.parameters) == set(b.parameters)
    for key, value in a.parameters.items():
        if key in per_frame:
            np.testing.assert_array_equal(value, b.parameters[key], err_msg=key)
            assert value.dtype == b.parameters[key].dtype
        else:
            assert jsonable(value) == b.parameters[key], key
    for name in MOTION_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype == getattr(b, name).dtype, name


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
        f"SELECT x, y, z, residual, time FROM read_parquet('{paths['markers']}') WHERE point = 'M{p:02d}' AND frame = {f}"
    ).fetchone()
    expected = markers.positions[f, p]
    if np.isnan(expected).any():
        assert x is None or np.isnan(x)
    else:
        assert (x, y, z) == tuple(expected.tolist())
    assert np.float32(residual) == markers.residuals[f, p]
    assert time == f / markers.rate
    hip = motion.skeleton.index("hip_r")
    rows = con.execute(
        f"SELECT frame, tx, ty, tz FROM read_parquet('{paths['joints']}') WHERE joint = 'hip_r' ORDER BY frame"
    ).fetchall()
    np.testing.assert_array_equal(np.array([r[1:] for r in rows]), motion.local_translations[:, hip])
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
                    assert "RLE_DICTIONARY" in column.encodings or "PLAIN_DICTIONARY" in column.encodings, (table, column)
        schema = pq.read_schema(path).remove_metadata()
        assert pa.schema(list(schema)[: len(TABLES[table])]).equals(TABLES[table])


def test_known_values_of_a_tiny_archive(tmp_path):
    positions = np.array([[[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan]], [[1.5, 2.5, 3.5], [0.1, 0.2, 0.3]]])
    origin = np.array([[0, 255], [0, 2]], dtype=np.uint8)
    residuals = np.array([[0.5, -1.0], [0.25, np.nan]], dtype=np.float32)
    markers = MarkerSamples(("LKNE", "LANK"), positions, origin, residuals, rate=100.0, first_frame=11)
    paths = write_motion_archive(tmp_path, provenance={"k": "v"}, markers=markers)
    table = pq.read_table(paths["markers"])
    assert table.column("frame").to_pylist() == [0, 0, 1, 1]
    assert table.column("time").to_pylist() == [0.0, 0.0, 0.01, 0.01]
    assert table.column("point").to_pylist() == ["LKNE", "LANK", "LKNE", "LANK"]
    assert table.column("origin").to_pylist() == [0, 255, 0, 2]
    assert table.column("z").to_pylist()[2:] == [3.5, 0.3]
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
    np.testing.assert_array_equal([r[0] for r in rows], vectors[:, 1, 2])
    meta = read_file_metadata(paths["joints"])
    assert "hip_displacement_vectors" not in json.loads(meta["motion_parameters"])


def test_zero_frames_round_trip(tmp_path):
    markers = make_markers(seed=9, n_frames=0, n_points=5)
    motion = make_motion(seed=9, n_frames=0)
    write_motion_archive(tmp_path, provenance={}, markers=markers, motion=motion)
    back = read_motion_archive(tmp_path)
    assert back.markers.positions.shape == (0, 5, 3) and back.markers.labels == markers.labels
    assert_same_motion(motion, back.motion)
