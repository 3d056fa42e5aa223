"""OpenSim TRC and MOT, read back by OpenSim 4.6 (PyPI ``opensim``).

Markers are compared with the archive's (``markers.parquet``) within 0.01 mm, joint
angles with the motion within 0.001 degrees; the angles are also turned back into
rotations in each joint's declared order and compared with the solved ones.
"""

from __future__ import annotations

import numpy as np
import opensim
import pytest
from scipy.spatial.transform import Rotation

from archive.carriers import load_carrier
from schemas.conventions import ORIGIN_FLAGGED, ORIGIN_MISSING
from tasks.export_bvh import LAB_TO_Y_UP
from tasks.export_opensim import mot_columns, write_mot, write_trc
from tests.exported import EXPORT_SET, REAL_FILES, export_named
from tests.test_export_fixtures import make_markers, make_motion

# OpenSim logs into ./opensim.log by default: keep its messages on the console only.
opensim.Logger.removeFileSink()

TOLERANCE_MM = 0.01
TOLERANCE_DEG = 0.001


@pytest.fixture(scope="module", params=EXPORT_SET)
def exported(request, tmp_path_factory):
    return export_named(request.param, tmp_path_factory.mktemp("opensim-export"))


def opensim_markers(path) -> tuple[np.ndarray, list[str], dict[str, str], np.ndarray]:
    """``(F, P, 3)`` as OpenSim reads a TRC, its marker names, header keys and times."""
    table = opensim.TimeSeriesTableVec3(str(path))
    names = list(table.getColumnLabels())
    meta = {k: table.getTableMetaDataAsString(k) for k in table.getTableMetaDataKeys()}
    # The flattened table must outlive its matrix view (a temporary one is freed under it).
    flattened = table.flatten()
    flat = flattened.getMatrix().to_numpy()
    return flat.reshape(table.getNumRows(), len(names), 3), names, meta, np.array(table.getIndependentColumn())


def opensim_storage(path) -> tuple[list[str], np.ndarray, bool]:
    """Columns (``time`` first), values ``(F, 1 + C)`` and inDegrees as OpenSim's
    Storage (the reader of its GUI and tools) reads a MOT."""
    storage = opensim.Storage(str(path))
    names = storage.getColumnLabels()
    labels = [names.get(k) for k in range(names.getSize())]
    rows = []
    for i in range(storage.getSize()):
        state = storage.getStateVector(i)
        data = state.getData()
        rows.append([state.getTime()] + [data.get(k) for k in range(data.getSize())])
    return labels, np.array(rows), storage.isInDegrees()


def check_trc(path, markers) -> None:
    xyz, names, meta, times = opensim_markers(path)
    assert names == list(markers.labels)
    assert meta["Units"] == "mm" and int(meta["NumFrames"]) == markers.n_frames
    assert int(meta["OrigDataStartFrame"]) == markers.first_frame
    assert float(meta["DataRate"]) == pytest.approx(markers.rate, rel=1e-6)
    np.testing.assert_allclose(times, np.arange(markers.n_frames) / markers.rate, atol=1e-7)
    expected = markers.positions @ LAB_TO_Y_UP.T * 1000.0
    gap = np.isin(markers.origin, (ORIGIN_MISSING, ORIGIN_FLAGGED))
    assert np.isnan(xyz[gap]).all()
    assert np.isfinite(xyz[~gap]).all()
    assert np.abs(xyz[~gap] - expected[~gap]).max() <= TOLERANCE_MM


def check_mot(path, motion) -> None:
    labels, values, in_degrees = opensim_storage(path)
    assert in_degrees and labels == ["time", *mot_columns(motion)]
    table = opensim.TimeSeriesTable(str(path))
    assert list(table.getColumnLabels()) == labels[1:]
    np.testing.assert_allclose(values[:, 0], motion.times, atol=1e-7)
    from_table = table.getMatrix().to_numpy()
    assert values.shape == (motion.n_frames, len(labels)) and np.isfinite(values).all()
    np.testing.assert_array_equal(from_table, values[:, 1:])
    solved = motion.joint_origin != ORIGIN_MISSING
    angles = values[:, 4:].reshape(motion.n_frames, motion.skeleton.n_joints, 3)
    assert np.abs(angles[solved] - motion.euler_deg[solved]).max() <= TOLERANCE_DEG
    # An unsolved sample holds the joint's previous value (zeros at the start).
    for f, j in zip(*np.nonzero(~solved), strict=True):
        np.testing.assert_array_equal(angles[f, j], angles[f - 1, j] if f else np.zeros(3))
    root_ok = solved[:, 0]
    assert np.abs(values[root_ok, 1:4] - motion.root_translation[root_ok]).max() <= 1e-5
    # The columns of a joint, taken in its declared order, give back its rotation.
    for j, order in enumerate(motion.skeleton.rotation_orders):
        ok = solved[:, j]
        if not ok.any():
            continue
        back = Rotation.from_euler(order, angles[ok, j], degrees=True)
        solved_rotation = Rotation.from_quat(motion.local_rotations[ok, j])
        assert (back.inv() * solved_rotation).magnitude().max() < np.radians(2 * TOLERANCE_DEG)


def test_opensim_reads_the_trc_as_the_archive_markers(exported):
    check_trc(exported.work / "markers.trc", exported.markers)


def test_opensim_reads_the_mot_as_the_solved_angles(exported):
    if exported.markerset is None:
        assert not (exported.work / "motion.mot").exists() and "mot" not in exported.exports
        return
    check_mot(exported.work / "motion.mot", load_carrier(exported.work, "motion"))
    assert exported.exports["mot"]["columns"][0] == "time"


def test_the_set_solves_some_skeletons():
    names = [e for e in REAL_FILES if e.startswith(("pycgm/", "cmu/"))]
    assert len(names) == 2  # these two carry known marker sets: the MOT check runs on them


def test_gaps_read_as_nan_and_unsolved_joints_are_held_and_listed(tmp_path):
    markers = make_markers(seed=3, n_frames=60, n_points=12)
    assert (markers.origin == ORIGIN_MISSING).any()
    write_trc(markers, tmp_path / "m.trc")
    check_trc(tmp_path / "m.trc", markers)
    motion = make_motion(seed=2, n_frames=40, unsolved=5)
    assert (motion.joint_origin == ORIGIN_MISSING).any()
    meta = write_mot(motion, tmp_path / "m.mot")
    check_mot(tmp_path / "m.mot", motion)
    listed = {(name, start, length) for name, runs in meta["not_measured"].items()
              for start, length, code in runs if code == ORIGIN_MISSING}
    names = motion.skeleton.joint_names
    held = {(names[j], int(f)) for f, j in zip(*np.nonzero(motion.joint_origin == ORIGIN_MISSING), strict=True)}
    assert held == {(name, f) for name, start, length in listed for f in range(start, start + length)}


def test_mot_columns_follow_each_declared_order():
    motion = make_motion(seed=1, n_frames=3)
    columns = mot_columns(motion)
    sk = motion.skeleton
    assert columns[:3] == [f"{sk.joint_names[0]}_tx", f"{sk.joint_names[0]}_ty", f"{sk.joint_names[0]}_tz"]
    for j, order in enumerate(sk.rotation_orders):
        assert columns[3 + 3 * j : 6 + 3 * j] == [f"{sk.joint_names[j]}_{a.lower()}" for a in order]


def test_names_with_tabs_are_refused(tmp_path):
    markers = make_markers(seed=3, n_frames=5, n_points=2)
    bad = type(markers)(("a\tb", "c"), markers.positions, markers.origin, markers.residuals, markers.rate)
    with pytest.raises(ValueError, match="tab"):
        write_trc(bad, tmp_path / "bad.trc")
