"""The synthetic session generator: files, readers, truth, determinism, kinematics."""

from __future__ import annotations

import warnings
from pathlib import Path

import c3d as pyc3d
import ezc3d
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from scipy.spatial.transform import Rotation

from schemas.markerset import evaluate_markerset, load_markerset
from synthetic import GENERATOR_NAME, GENERATOR_VERSION
from synthetic.body import JOINT_INDEX, JOINT_NAMES, Body
from synthetic.kinematics import contact_landmarks, landmark_positions
from synthetic.motion import Timeline, developpe, first_position, realise
from synthetic.session import SessionOptions, generate_trial, write_session
from synthetic.smooth import bump3, smoothstep5
from synthetic.truth import read_truth_metadata

SEED = 11
SHORT = {"trial_seconds": 5.0, "static_seconds": 1.0}


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_session(tmp_path_factory.mktemp("a"), seed=SEED, n_trials=2, **SHORT)


def _c3d_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.c3d"))


def _truth(folder: Path, stem: str, kind: str) -> dict[str, np.ndarray]:
    t = pq.read_table(folder / "truth" / f"{stem}.parquet")
    kinds = np.asarray(t.column("kind").to_pylist())
    keep = kinds == kind
    out = {c: np.asarray(t.column(c).to_pylist(), dtype=object)[keep] for c in ("name", "visible")}
    for c in ("frame", "x", "y", "z", "qx", "qy", "qz", "qw"):
        out[c] = t.column(c).to_numpy()[keep]
    return out


def _by_name(rows: dict[str, np.ndarray], names: list[str], columns: tuple[str, ...]) -> np.ndarray:
    """``(n_frames, len(names), len(columns))`` from long rows ordered frame, name."""
    n_frames = int(rows["frame"].max()) + 1
    index = {n: i for i, n in enumerate(rows["name"][: len(set(rows["name"]))])}
    values = np.stack([rows[c] for c in columns], axis=1).reshape(n_frames, len(index), len(columns))
    return values[:, [index[n] for n in names]]


def test_session_folder_and_yaml(session: Path) -> None:
    meta = yaml.safe_load((session / "session.yaml").read_text())
    assert meta["static_trial"] == f"synthetic_s{SEED}_static.c3d"
    assert meta["generator"] == {"name": GENERATOR_NAME, "version": GENERATOR_VERSION, "seed": SEED}
    assert meta["marker_set"] == "dense72" and meta["licence"] == "CC0-1.0"
    for key in ("performer", "piece", "date", "consent"):
        assert meta[key]
    files = [t["file"] for t in meta["trials"]]
    assert files == [p.name for p in _c3d_files(session)] and len(files) == 3
    assert [t["static"] for t in meta["trials"]] == [True, False, False]
    for t in meta["trials"]:
        assert (session / t["truth"]).is_file()


def test_c3d_parameters(session: Path) -> None:
    ms = load_markerset("dense72")
    for path in _c3d_files(session):
        c = ezc3d.c3d(str(path))
        p = c["parameters"]
        assert list(p["POINT"]["LABELS"]["value"]) == list(ms.labels)
        assert p["POINT"]["UNITS"]["value"] == ["mm"]
        assert p["POINT"]["RATE"]["value"][0] == 120.0
        assert p["SUBJECTS"]["NAMES"]["value"] == [f"synthetic-performer-{SEED}"]
        assert p["MANUFACTURER"]["SOFTWARE"]["value"] == [GENERATOR_NAME]
        assert p["MANUFACTURER"]["VERSION_LABEL"]["value"] == [GENERATOR_VERSION]
        assert p["MANUFACTURER"]["COMPANY"]["value"] == ["mocap-archive"]
        points = c["data"]["points"][:3]
        residual = c["data"]["meta_points"]["residuals"][0]
        np.testing.assert_array_equal(np.isnan(points).any(axis=0), residual < 0)
        assert (residual[residual < 0] == -1).all()


def test_ezc3d_and_py_c3d_agree(session: Path) -> None:
    for path in _c3d_files(session):
        e = ezc3d.c3d(str(path))
        e_points = e["data"]["points"][:3].transpose(2, 1, 0)  # (frames, points, 3)
        with path.open("rb") as handle, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no analog channels in these files
            reader = pyc3d.Reader(handle)
            labels = [label.strip() for label in reader.point_labels]
            frames = np.stack([pts for _, pts, _ in reader.read_frames()])
        assert labels == [str(x) for x in e["parameters"]["POINT"]["LABELS"]["value"]]
        missing = np.isnan(e_points).any(axis=2)
        assert missing.any() == (path.stem.endswith("static") is False)
        np.testing.assert_array_equal(frames[:, :, 3] < 0, missing)
        visible = ~missing
        np.testing.assert_array_equal(
            frames[:, :, :3][visible].astype(np.float32), e_points[visible].astype(np.float32)
        )


def test_truth_matches_c3d_where_visible(session: Path) -> None:
    ms = load_markerset("dense72")
    sigma = SessionOptions().noise_sigma
    for path in _c3d_files(session):
        e = ezc3d.c3d(str(path))
        measured = e["data"]["points"][:3].transpose(2, 1, 0) / 1000.0
        rows = _truth(session, path.stem, "marker")
        true = _by_name(rows, list(ms.labels), ("x", "y", "z"))
        visible = _by_name(rows, list(ms.labels), ("visible",))[..., 0].astype(bool)
        np.testing.assert_array_equal(visible, ~np.isnan(measured).any(axis=2))
        error = np.abs(measured[visible] - true[visible])
        assert error.max() <= 3.0 * sigma + 1e-6  # noise is clipped at 3 sigma; float32 in mm
        assert error.max() > 0.0


def test_same_seed_same_bytes_and_other_seed_differs(session: Path, tmp_path: Path) -> None:
    again = write_session(tmp_path / "b", seed=SEED, n_trials=2, **SHORT)
    names = sorted(p.relative_to(session) for p in session.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for name in names:
        assert (session / name).read_bytes() == (again / name).read_bytes(), name
    other = write_session(tmp_path / "c", seed=SEED + 1, n_trials=0, **SHORT)
    assert (other / f"synthetic_s{SEED + 1}_static.c3d").read_bytes() != (
        session / f"synthetic_s{SEED}_static.c3d"
    ).read_bytes()
    assert read_truth_metadata(session / "truth" / f"synthetic_s{SEED}_trial01.parquet")["seed"] == SEED
    assert pq.read_schema(session / "truth" / f"synthetic_s{SEED}_trial01.parquet").metadata[b"seed"] == b"11"


def test_markers_keep_their_offsets_in_segment_frames(session: Path) -> None:
    stem = f"synthetic_s{SEED}_trial01"
    meta = read_truth_metadata(session / "truth" / f"{stem}.parquet")
    amplitude = meta["options"]["skin_artefact"]
    labels = list(meta["marker_segments"])
    segments = sorted(set(meta["marker_segments"].values()))
    markers = _by_name(_truth(session, stem, "marker"), labels, ("x", "y", "z"))
    seg_rows = _truth(session, stem, "segment_rotation")
    origins = _by_name(seg_rows, segments, ("x", "y", "z"))
    quats = _by_name(seg_rows, segments, ("qx", "qy", "qz", "qw"))
    worst = 0.0
    for k, label in enumerate(labels):
        s = segments.index(meta["marker_segments"][label])
        local = Rotation.from_quat(quats[:, s]).inv().apply(markers[:, k] - origins[:, s])
        deviation = np.linalg.norm(local - np.asarray(meta["marker_offsets_m"][label]), axis=1)
        worst = max(worst, float(deviation.max()))
    assert worst <= amplitude + 1e-9
    assert worst > 0.5 * amplitude  # the artefact is really there


def test_no_artefact_means_rigid_markers_and_exact_dense72_joint_centres() -> None:
    ms = load_markerset("dense72")
    options = SessionOptions(trial_seconds=6.0, skin_artefact=0.0, occlusion=False)
    trial = generate_trial(ms, seed=3, index=1, options=options)
    points = {label: trial.markers_true[:, k] for k, label in enumerate(ms.labels)}
    centres, frames = evaluate_markerset(ms, points)
    pose = trial.pose
    for name in ms.joint_names:
        truth = pose.joint_positions[:, JOINT_INDEX[name]]
        if name.startswith("hip_"):
            truth = pose.hip_capsules[:, 0 if name == "hip_l" else 1]
        assert np.abs(centres[name] - truth).max() < 1e-5, name
    # With the artefact gone, every segment frame turns exactly with the truth segment;
    # not the thighs, whose axis runs to the capsule point, not to the displaced head.
    for segment, (_, rotation) in frames.items():
        if segment.startswith("thigh_"):
            continue
        truth_rot = pose.segment_rotation(segment).as_matrix()
        relative = np.einsum("nji,njk->nik", truth_rot, rotation)
        assert np.abs(relative - relative[:1]).max() < 1e-6, segment


@pytest.mark.parametrize("name", ["core30", "plugin_gait_fullbody", "cmu41"])
def test_sparse_sets_locate_joints_on_the_static_trial(name: str) -> None:
    ms = load_markerset(name)
    trial = generate_trial(ms, seed=3, index=0, options=SessionOptions(static_seconds=0.5, skin_artefact=0.0))
    points = {label: trial.markers_true[:, k] for k, label in enumerate(ms.labels)}
    centres, _ = evaluate_markerset(ms, points)
    for joint in ms.joint_names:
        truth = trial.pose.joint_positions[:, JOINT_INDEX[joint]]
        if joint.startswith("hip_"):
            truth = trial.pose.hip_capsules[:, 0 if joint == "hip_l" else 1]
        assert np.linalg.norm(centres[joint] - truth, axis=1).max() < 0.02, joint


@pytest.mark.parametrize("direction", ["devant", "seconde"])
@pytest.mark.parametrize("angle", [90.0, 135.0, 180.0])
def test_developpe_reaches_its_stated_angle(direction: str, angle: float) -> None:
    tl = Timeline()
    tl.key(0.0, first_position())
    reached = developpe(tl, "l", direction, angle)
    tl.hold(0.2)
    result = realise(Body(1.65), tl, 120.0)
    pose = result.pose
    thigh_down = pose.segment_rotation("thigh_l").apply([0.0, 0.0, -1.0])
    elevation = np.degrees(np.arccos(np.clip(-thigh_down[:, 2], -1.0, 1.0)))
    frame = round(reached * 120.0)
    assert elevation[frame] == pytest.approx(angle, abs=0.05)
    assert elevation.max() == pytest.approx(angle, abs=0.05)
    leg = pose.joint_positions[:, JOINT_INDEX["ankle_l"]] - pose.joint_positions[:, JOINT_INDEX["hip_l"]]
    leg_elevation = np.degrees(np.arccos(np.clip(-leg[:, 2] / np.linalg.norm(leg, axis=1), -1.0, 1.0)))
    assert leg_elevation[frame] == pytest.approx(angle, abs=1.0)
    # the supporting foot stays pinned to the floor throughout
    contact = landmark_positions(Body(1.65), pose, [contact_landmarks()[1]])[:, 0]
    assert np.ptp(contact, axis=0).max() < 1e-9
    # the hip moves in its capsule only in the measured range, and more at 180 degrees
    shift = np.linalg.norm(pose.hip_displacements[:, 0], axis=1)
    assert shift.max() <= 0.00635
    if angle == 180.0:
        assert shift.max() > 0.00093


def test_truth_hip_is_capsule_plus_displacement(session: Path) -> None:
    stem = f"synthetic_s{SEED}_trial02"
    joints = _by_name(_truth(session, stem, "joint"), ["hip_l", "hip_r"], ("x", "y", "z"))
    capsule = _by_name(_truth(session, stem, "hip_capsule"), ["left", "right"], ("x", "y", "z"))
    shift = _by_name(_truth(session, stem, "hip_displacement"), ["left", "right"], ("x", "y", "z"))
    np.testing.assert_allclose(joints, capsule + shift, atol=1e-12)
    assert set(_truth(session, stem, "joint")["name"]) == set(JOINT_NAMES)


def test_occlusion_gaps_and_dropouts() -> None:
    ms = load_markerset("dense72")
    trial = generate_trial(ms, seed=5, index=1, options=SessionOptions(trial_seconds=5.0))
    fraction = trial.missing.mean()
    assert 0.002 < fraction < 0.3
    static = generate_trial(ms, seed=5, index=0, options=SessionOptions(static_seconds=1.0))
    assert not static.missing.any()
    lost = generate_trial(ms, seed=5, index=1, options=SessionOptions(trial_seconds=4.0, dropout_probability=1.0))
    assert lost.missing[-1].all()
    clean = generate_trial(ms, seed=5, index=1, options=SessionOptions(trial_seconds=4.0, occlusion=False))
    assert not clean.missing.any()


def test_other_marker_sets_and_unknown_options(tmp_path: Path) -> None:
    folder = write_session(tmp_path, seed=1, n_trials=0, markerset="cmu41", static_seconds=0.5)
    c = ezc3d.c3d(str(folder / "synthetic_s1_static.c3d"))
    assert list(c["parameters"]["POINT"]["LABELS"]["value"]) == list(load_markerset("cmu41").labels)
    with pytest.raises(TypeError):
        write_session(tmp_path, seed=1, n_trials=0, colour="blue")


def test_smooth_blend_known_values() -> None:
    u = np.array([0.0, 0.5, 1.0])
    np.testing.assert_allclose(smoothstep5(u), [0.0, 0.5, 1.0])
    np.testing.assert_allclose(bump3(u), [0.0, 1.0, 0.0])
    h = 1e-4
    # zero slope and curvature at the ends: what makes chained keys C2
    for end in (0.0, 1.0):
        slope = (smoothstep5(np.array([end + h])) - smoothstep5(np.array([end - h]))) / (2 * h)
        assert abs(slope[0]) < 1e-6
    curvature = (smoothstep5(np.array([2 * h])) - 2 * smoothstep5(np.array([h])) + smoothstep5(np.array([0.0]))) / h**2
    assert abs(curvature[0]) < 1e-2


def test_pirouette_turns_once_on_a_pinned_foot_above_the_floor() -> None:
    from synthetic.motion import pirouette

    body = Body(1.65)
    tl = Timeline()
    tl.key(0.0, first_position())
    pirouette(tl, "l")
    tl.hold(0.2)
    pose = realise(body, tl, 120.0).pose
    forward = pose.segment_rotation("pelvis").apply([1.0, 0.0, 0.0])
    heading = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.degrees(heading[-1] - heading[0]) == pytest.approx(360.0, abs=1e-6)
    # the head spots: it turns more slowly than the body early in the turn
    face = pose.segment_rotation("head").apply([1.0, 0.0, 0.0])
    head_heading = np.unwrap(np.arctan2(face[:, 1], face[:, 0]))
    quarter = int(np.argmax(np.degrees(heading - heading[0]) > 45.0))
    assert head_heading[quarter] - head_heading[0] < 0.5 * (heading[quarter] - heading[0])
    feet = landmark_positions(body, pose, ["LHEE", "RHEE", "LTOE", "RTOE"])
    assert feet[..., 2].min() > 0.0
    # Pinned exactly on one foot; on two feet the keyed angles are blended component by
    # component, which lets each foot drift by a fraction of a millimetre.
    support = landmark_positions(body, pose, ["RTOE"])[:, 0]
    assert np.ptp(support, axis=0).max() < 0.0005


def test_rewriting_a_session_with_fewer_trials_leaves_no_stale_trials(tmp_path: Path) -> None:
    options = {"trial_seconds": 2.5, "static_seconds": 0.5, "occlusion": False}
    write_session(tmp_path, seed=4, n_trials=2, **options)
    folder = write_session(tmp_path, seed=4, n_trials=1, **options)
    assert sorted(p.name for p in folder.glob("*.c3d")) == ["synthetic_s4_static.c3d", "synthetic_s4_trial01.c3d"]
    assert len(list((folder / "truth").glob("*.parquet"))) == 2


def test_enchainement_is_c2() -> None:
    """Jerk estimated by third differences stays put when the sampling is refined; a
    jump in acceleration anywhere would make it grow with the rate."""
    from synthetic.motion import enchainement

    body = Body(1.65)
    peaks = []
    for rate in (120.0, 960.0):
        tl = enchainement(np.random.default_rng(8), 20.0, first_step=0)
        positions = realise(body, tl, rate).pose.joint_positions
        jerk = np.diff(positions, n=3, axis=0) * rate**3
        peaks.append(np.abs(jerk).max())
    assert peaks[1] < 1.5 * peaks[0]
