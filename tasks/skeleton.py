"""Skeleton build: calibrate a marker set's joint tree on a static trial.

From the static trial and a marker-set definition this stage computes, once per session:

- joint centres by the definition's formulas (midpoints, the midpoint of the lateral /
  medial midpoint and the front marker, weighted means, points fixed in a segment frame)
  and every segment's local frame from three or more markers;
- each joint's rest offset in its parent's frame and the segment lengths (the bones);
- every marker's coordinates in its segment's frame, relative to the joint that moves
  the segment: these make each segment a rigid marker cluster, so a joint centre whose
  formula needs a marker that later comes off (a medial marker) is still tracked from
  the cluster, and the solved skeleton can predict every marker;
- the socket points: each hip's joint-capsule point in the pelvis frame relative to the
  root, and each shoulder's in its parent's frame.

A marker that ``follows`` a joint (the acromion markers of Plug-in Gait and CMU, on the
shoulder girdle) is carried by that joint's centre and turned by its own segment, so it
is neither part of the thorax cluster nor of the upper arm's.

``fit_calibration`` refits the constants (bone offsets, marker coordinates) to a solved
trial by least squares; ``tasks.ik.calibrate_on_trial`` alternates it with the solve
(the calibration on the trial itself, for sets with nominal joint centres).

Per trial, ``track_clusters`` poses the clusters (gap-filled samples weighted far below
measured ones, ``sample_weights``), ``measured_clusters`` says where measured markers
alone pose a segment, and ``complete_markers`` predicts the missing markers, and there
the filled ones too, from the cluster.

Sets without medial markers (Plug-in Gait, CMU) carry nominal segment-frame offsets in
their definitions. Where the C3D holds the subject's measurements (Plug-in Gait writes
knee, ankle, elbow and wrist widths to the PROCESSING group) ``subject_measurements``
reads them and ``calibrate_skeleton`` moves those joint centres medially from the
lateral marker by half the width plus the marker radius; otherwise the definition's
offsets are the documented default.

Everything is metres, lab frame; pure numpy, no I/O.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from schemas.calibration import SkeletonCalibration
from schemas.capture import flagged_as_missing
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_RIGID_LS
from schemas.markerset import (
    InFrame,
    MarkerSet,
    Mean,
    Midpoint,
    Weighted,
    evaluate_markerset,
    markerset_sha256,
)
from schemas.motion import Skeleton
from tasks.kinematics import finite_rows, nan_rows, rigid_fit

ALGORITHM_VERSION = "1.2.0"

# Fewest markers that make a segment a rigid cluster (a pose needs three points).
MIN_CLUSTER_MARKERS = 3

# Metres: the RMS distance from their best-fit line that a frame's measured markers on a
# segment need before they fix its pose alone; nearer a line they leave the turn about
# it free, and the filled samples stay in the fit. The femoral head sits 8-10 cm off
# the line of the lateral thigh markers (trochanter, thigh, knee: 7 mm spread in
# dense72), so at 5 mm such a triple posed the thigh and a millimetre of skin motion
# turned the head by a centimetre; every other triple of a dense72 limb spreads 15 mm
# or more.
MIN_CLUSTER_SPREAD = 0.010

# Weight of a gap-filled sample (origin 1-6) against a measured one in a fit: a filler's
# error of centimetres moves what the measured samples fix by hundredths of a
# millimetre, yet the fit is still posed where they leave a direction free.
FILLED_WEIGHT = 1e-3

# Marker diameter assumed when the C3D does not state one (the paper's 14.5 mm markers).
DEFAULT_MARKER_DIAMETER = 0.0145

# Plug-in Gait PROCESSING widths (mm) and the joint each one places from its lateral marker.
_WIDTH_PARAMETERS = {
    "knee_l": "LKneeWidth",
    "knee_r": "RKneeWidth",
    "ankle_l": "LAnkleWidth",
    "ankle_r": "RAnkleWidth",
    "elbow_l": "LElbowWidth",
    "elbow_r": "RElbowWidth",
    "wrist_l": "LWristWidth",
    "wrist_r": "RWristWidth",
}


# ---------------------------------------------------------------- markers and formulas


def select_markers(
    positions: np.ndarray,
    labels: tuple[str, ...] | list[str],
    wanted: tuple[str, ...],
    origin: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``wanted`` markers from a trial, in that order.

    positions ``(F, P, 3)`` metres; labels ``(P,)``; origin ``(F, P)`` uint8 or None
    (then NaN means missing, anything else measured). Returns ``(F, M, 3)`` with NaN
    columns for labels the trial lacks, and ``(F, M)`` uint8 origin codes.
    """
    index = {label: i for i, label in enumerate(labels)}
    n_frames = positions.shape[0]
    found = [(m, index[label]) for m, label in enumerate(wanted) if label in index]
    columns = np.array([m for m, _ in found], dtype=np.intp)
    source = np.array([i for _, i in found], dtype=np.intp)
    # With every label present, one gather of all the wanted columns is the result (the
    # same values as a copy per marker, in a tenth of the time); otherwise the columns
    # are copied one by one, so that no trial-sized temporary is made beside it.
    if len(found) == len(wanted):
        # np.take keeps the frame axis outermost (C order), as positions[:, source] does not.
        out = np.take(positions, source, axis=1).astype(np.float64, copy=False)
    else:
        out = np.full((n_frames, len(wanted), 3), np.nan)
        for m, i in found:
            out[:, m] = positions[:, i]
    if origin is None:
        codes = np.full((n_frames, len(wanted)), ORIGIN_MEASURED, dtype=np.uint8)
    else:
        codes = np.full((n_frames, len(wanted)), ORIGIN_MISSING, dtype=np.uint8)
        codes[:, columns] = origin[:, source]
    codes[nan_rows(out)] = ORIGIN_MISSING
    return out, codes


def sample_weights(codes: np.ndarray) -> np.ndarray:
    """``(F, M)`` fit weights from origin codes: 1 measured, ``FILLED_WEIGHT`` filled or
    predicted, 0 missing."""
    return np.where(
        codes == ORIGIN_MEASURED, 1.0, np.where(codes == ORIGIN_MISSING, 0.0, FILLED_WEIGHT)
    )


def joint_order(ms: MarkerSet) -> tuple[str, ...]:
    """The set's joints with every parent before its children (root first)."""
    remaining = list(ms.joints)
    placed: list[str] = []
    while remaining:
        progressed = False
        for j in list(remaining):
            if j.parent is None or j.parent in placed:
                placed.append(j.name)
                remaining.remove(j)
                progressed = True
        if not progressed:
            raise ValueError(f"joint tree of {ms.name} has a cycle")
    return tuple(placed)


def _expr_refs(expr: Any) -> tuple[set[str], set[str]]:
    """Point names and segment names an expression refers to directly."""
    if isinstance(expr, str):
        return {expr}, set()
    points: set[str] = set()
    frames: set[str] = set()
    children: list[Any] = []
    if isinstance(expr, Midpoint):
        children = list(expr.midpoint)
    elif isinstance(expr, Mean):
        children = list(expr.mean)
    elif isinstance(expr, Weighted):
        children = [e for e, _ in expr.weighted]
    elif isinstance(expr, InFrame):
        frames.add(expr.in_frame)
        children = ([expr.at] if expr.at is not None else []) + (list(expr.scale) if expr.scale else [])
    for child in children:
        p, f = _expr_refs(child)
        points |= p
        frames |= f
    return points, frames


def formula_dependencies(ms: MarkerSet) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """Marker labels behind each joint's centre formula (joint name -> labels) and
    behind each segment's frame (segment name -> labels), through nested formulas."""
    joints = {j.name: j for j in ms.joints}
    labels = set(ms.labels)
    memo_point: dict[str, set[str]] = {}
    memo_frame: dict[str, set[str]] = {}

    def of_expr(expr: Any) -> set[str]:
        points, frames = _expr_refs(expr)
        out = {p for p in points if p in labels}
        for p in points:
            if p in joints:
                out |= of_joint_centre(p)
        for f in frames:
            out |= of_frame(f)
        return out

    def of_joint_centre(name: str) -> set[str]:
        if name not in memo_point:
            memo_point[name] = set()
            memo_point[name] = of_expr(joints[name].centre)
        return memo_point[name]

    def of_frame(segment: str) -> set[str]:
        if segment not in memo_frame:
            memo_frame[segment] = set()
            fd = ms.segments[segment]
            out = of_expr(fd.origin)
            for ax in (fd.primary, fd.secondary):
                if ax.along is not None:
                    out |= of_frame(ax.along[0])
                else:
                    out |= of_expr(ax.from_) | of_expr(ax.to)
            memo_frame[segment] = out
        return memo_frame[segment]

    centres = {j.name: of_joint_centre(j.name) for j in ms.joints}
    frames = {seg: of_frame(seg) for seg in ms.segments}
    return centres, frames


def marker_dependencies(ms: MarkerSet) -> dict[str, set[str]]:
    """Per joint, every marker label its centre and its segment frame depend on."""
    centres, frames = formula_dependencies(ms)
    return {j.name: centres[j.name] | frames[j.segment] for j in ms.joints}


def measured_centres(
    ms: MarkerSet,
    markers: np.ndarray,
    centre_adjust: dict[str, np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Joint centres and segment rotations from markers, by the definition's formulas.

    markers ``(F, M, 3)`` metres, lab frame, in ``ms.labels`` order (NaN propagates).
    Returns joint name -> centre ``(F, 3)`` and segment name -> rotation ``(F, 3, 3)``
    (columns: the segment's axes in the lab). ``centre_adjust`` shifts named joint
    centres by a vector in the joint's own segment frame.
    """
    points = {label: markers[:, m] for m, label in enumerate(ms.labels)}
    centres, frames = evaluate_markerset(ms, points)
    rotations = {seg: rot for seg, (_, rot) in frames.items()}
    if centre_adjust:
        seg_of = {j.name: j.segment for j in ms.joints}
        for name, shift in centre_adjust.items():
            centres[name] = centres[name] + rotations[seg_of[name]] @ shift
    return centres, rotations


def subject_measurements(parameters: dict[str, Any]) -> dict[str, float]:
    """Plug-in Gait subject measurements from C3D parameters, metres.

    Reads the PROCESSING group (``{group: {param: {"value": [...]}}}`` as ingest keeps
    it): the knee, ankle, elbow and wrist widths keyed by joint name, and
    ``marker_diameter``. Absent or non-positive values are left out.
    """
    group = parameters.get("PROCESSING", {}) if isinstance(parameters, dict) else {}
    out: dict[str, float] = {}

    def value(name: str) -> float | None:
        entry = group.get(name)
        if not isinstance(entry, dict):
            return None
        v = entry.get("value")
        if isinstance(v, list) and v and isinstance(v[0], int | float):
            return float(v[0])
        return None

    for joint, name in _WIDTH_PARAMETERS.items():
        v = value(name)
        if v is not None and v > 0:
            out[joint] = v * 1e-3
    diameter = value("MarkerDiameter")
    if diameter is not None and diameter > 0:
        out["marker_diameter"] = diameter * 1e-3
    return out


def _lateral_marker(ms: MarkerSet, joint: str) -> str | None:
    """The marker a joint centre is placed from (its formula's ``at``), if a plain label."""
    centre = ms.joint(joint).centre
    if isinstance(centre, InFrame) and isinstance(centre.at, str) and centre.at in ms.labels:
        return centre.at
    return None


def _width_adjustments(
    ms: MarkerSet,
    centres: dict[str, np.ndarray],
    rotations: dict[str, np.ndarray],
    markers: np.ndarray,
    measurements: dict[str, float],
) -> dict[str, np.ndarray]:
    """Shifts (joint frame) that put a joint centre half a measured width plus a marker
    radius medially from its lateral marker, keeping the formula's other components."""
    radius = 0.5 * measurements.get("marker_diameter", DEFAULT_MARKER_DIAMETER)
    index = {label: m for m, label in enumerate(ms.labels)}
    out: dict[str, np.ndarray] = {}
    for joint, width in measurements.items():
        if joint not in _WIDTH_PARAMETERS or joint not in ms.joint_names:
            continue
        lateral = _lateral_marker(ms, joint)
        if lateral is None:
            continue
        rot = rotations[ms.joint(joint).segment]
        rel = np.einsum("fji,fj->fi", rot, markers[:, index[lateral]] - centres[joint])
        rel = np.nanmean(rel, axis=0)
        if not np.isfinite(rel).all():
            continue
        # The y axis points left in every segment frame, so medial is toward -y on the
        # left and +y on the right: the lateral marker's y says which way that is.
        # The centre goes straight medial of the lateral marker (the frame's y axis) by
        # half the width plus the marker radius, as the vendor's model places it.
        out[joint] = rel - np.array([0.0, np.sign(rel[1]) * (0.5 * width + radius), 0.0])
    return out


def _frame_mean(values: np.ndarray) -> np.ndarray:
    """Mean over frames (axis 0) of the finite entries; NaN where none are finite."""
    finite = finite_rows(values)
    count = finite.sum(axis=0)
    total = np.where(finite[..., None], values, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count[..., None]


# ---------------------------------------------------------------- calibration


def calibrate_skeleton(
    static_positions: np.ndarray,
    labels: tuple[str, ...] | list[str],
    ms: MarkerSet,
    *,
    static_origin: np.ndarray | None = None,
    measurements: dict[str, float] | None = None,
) -> SkeletonCalibration:
    """Calibrate ``ms`` on a static trial.

    static_positions ``(F, P, 3)`` metres, lab frame, NaN where missing; labels
    ``(P,)``; static_origin ``(F, P)`` uint8 or None (samples coded 254, flagged
    invalid by the recorder, are missing to the calibration). ``measurements`` (from
    ``subject_measurements``) move width-defined joint centres; None uses the
    definition's offsets. Offsets and marker coordinates are averaged in the segment
    frames over every frame where they are defined, so a little postural sway does not
    bias them. A loose dynamic trial may stand in for the static trial (its own frames
    are the reference pose). Raises ``ValueError`` when a joint or its frame is never
    defined (for example, the trial lacks the set's markers).
    """
    if static_origin is not None:
        static_positions, static_origin = flagged_as_missing(static_positions, np.asarray(static_origin))
    markers, _ = select_markers(static_positions, tuple(labels), ms.labels, static_origin)
    centres, rotations = measured_centres(ms, markers)
    adjust: dict[str, np.ndarray] = {}
    if measurements:
        adjust = _width_adjustments(ms, centres, rotations, markers, measurements)
        if adjust:
            centres, rotations = measured_centres(ms, markers, adjust)

    names = joint_order(ms)
    defs = {j.name: j for j in ms.joints}
    parents = np.array([-1 if defs[n].parent is None else names.index(defs[n].parent) for n in names])
    segments = tuple(defs[n].segment for n in names)

    offsets = np.zeros((len(names), 3))
    for j, name in enumerate(names):
        if parents[j] < 0:
            continue
        parent = names[parents[j]]
        rot = rotations[segments[parents[j]]]
        rel = np.einsum("fji,fj->fi", rot, centres[name] - centres[parent])
        offsets[j] = _frame_mean(rel)
        if not np.isfinite(offsets[j]).all():
            raise ValueError(f"{ms.name}: joint {name} is never defined in the static trial")
    lengths = np.linalg.norm(offsets, axis=1)

    segment_joint = {seg: j for j, seg in enumerate(segments)}
    marker_joint = np.array([segment_joint.get(m.segment, -1) for m in ms.markers], dtype=np.int64)
    marker_anchor = np.array(
        [names.index(m.follows) if m.follows is not None else marker_joint[k] for k, m in enumerate(ms.markers)],
        dtype=np.int64,
    )
    marker_local = np.full((len(ms.labels), 3), np.nan)
    for m in range(len(ms.labels)):
        j = marker_joint[m]
        if j < 0:
            continue
        rot = rotations[segments[j]]
        rel = np.einsum("fji,fj->fi", rot, markers[:, m] - centres[names[marker_anchor[m]]])
        marker_local[m] = _frame_mean(rel)

    deps = marker_dependencies(ms)
    label_index = {label: m for m, label in enumerate(ms.labels)}
    joint_markers = tuple(tuple(sorted(label_index[lab] for lab in deps[n])) for n in names)

    skeleton = Skeleton(
        joint_names=names,
        parents=parents.astype(np.int64),
        rotation_orders=tuple(defs[n].rotation_order for n in names),
        offsets=offsets,
        segment_lengths=lengths,
        markerset=ms.name,
    )
    static_frames = int(finite_rows(markers, 2).sum())
    return SkeletonCalibration(
        skeleton=skeleton,
        segments=segments,
        marker_labels=ms.labels,
        marker_joint=marker_joint,
        marker_local=marker_local,
        joint_markers=joint_markers,
        centre_adjust=adjust,
        marker_anchor=marker_anchor,
        markerset_sha256=markerset_sha256(ms.name),
        parameters={
            "static_frames": int(markers.shape[0]),
            "static_frames_complete": static_frames,
            "markers_absent": [lab for m, lab in enumerate(ms.labels) if np.isnan(marker_local[m]).any()],
            "subject_measurements": dict(measurements or {}),
        },
    )


# ---------------------------------------------------------------- cluster tracking


def track_clusters(
    calibration: SkeletonCalibration, markers: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid pose of every segment that carries enough markers, frame by frame.

    markers ``(F, M, 3)`` metres in ``calibration.marker_labels`` order; weights ``(F, M)``
    (0 where a marker is missing; ``sample_weights`` gives filled samples a small one, so
    they only settle what the measured markers leave free). Returns rotations
    ``(F, J, 3, 3)`` (segment to lab) and joint centres ``(F, J, 3)`` as the cluster puts
    them: the calibrated local coordinates are relative to the joint, so the fit's
    translation is the joint centre. NaN for segments with fewer than
    ``MIN_CLUSTER_MARKERS`` calibrated markers or, per frame, fewer weighted.
    """
    n_frames, n_joints = markers.shape[0], calibration.skeleton.n_joints
    rotations = np.full((n_frames, n_joints, 3, 3), np.nan)
    origins = np.full((n_frames, n_joints, 3), np.nan)
    for j in range(n_joints):
        members = calibration.cluster_markers(j)
        members = members[np.isfinite(calibration.marker_local[members]).all(axis=1)]
        if len(members) < MIN_CLUSTER_MARKERS:
            continue
        rot, t = rigid_fit(calibration.marker_local[members], markers[:, members], weights[:, members])
        rotations[:, j] = rot
        origins[:, j] = t
    return rotations, origins


def measured_clusters(calibration: SkeletonCalibration, markers: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``(F, J)`` bool: segments whose measured markers alone fix their pose in a frame.

    markers ``(F, M, 3)``, origin ``(F, M)`` uint8, in ``calibration.marker_labels``
    order. True where at least ``MIN_CLUSTER_MARKERS`` calibrated markers of the segment
    are measured and their static-trial coordinates lie at least ``MIN_CLUSTER_SPREAD``
    (RMS) off their best-fit line; filled samples never count.
    """
    n_frames, n_joints = markers.shape[0], calibration.skeleton.n_joints
    out = np.zeros((n_frames, n_joints), dtype=bool)
    measured = (origin == ORIGIN_MEASURED) & finite_rows(markers)
    for j in range(n_joints):
        members = calibration.cluster_markers(j)
        members = members[np.isfinite(calibration.marker_local[members]).all(axis=1)]
        if len(members) < MIN_CLUSTER_MARKERS:
            continue
        # The answer depends only on which markers are measured, and a trial shows few
        # such patterns: each is judged once.
        codes = measured[:, members] @ (1 << np.arange(len(members), dtype=np.int64))
        unique_codes, inverse = np.unique(codes, return_inverse=True)
        w = ((unique_codes[:, None] >> np.arange(len(members))) & 1).astype(np.float64)
        count = w.sum(axis=1)
        local = calibration.marker_local[members]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (w @ local) / count[:, None]
        centred = local[None, :, :] - mean[:, None, :]
        cov = np.einsum("fm,fmi,fmj->fij", w, centred, centred)
        with np.errstate(invalid="ignore", divide="ignore"):
            cov = cov / count[:, None, None]
        ok = count >= MIN_CLUSTER_MARKERS
        # The two smaller principal variances are the mean square distance off the line.
        spread = np.zeros(len(unique_codes))
        if ok.any():
            spread[ok] = np.sqrt(np.clip(np.linalg.eigvalsh(cov[ok])[:, :2].sum(axis=1), 0.0, None))
        out[:, j] = (ok & (spread >= MIN_CLUSTER_SPREAD))[inverse.reshape(-1)]
    return out


def per_marker(calibration: SkeletonCalibration, per_joint: np.ndarray) -> np.ndarray:
    """``(F, M)`` bool: ``per_joint`` ``(F, J)`` bool read at each marker's segment
    (False for markers on no segment)."""
    joint = np.maximum(calibration.marker_joint, 0)
    return (calibration.marker_joint >= 0)[None, :] & per_joint[:, joint]


def complete_markers(
    calibration: SkeletonCalibration,
    markers: np.ndarray,
    origin: np.ndarray,
    cluster_rotations: np.ndarray,
    cluster_origins: np.ndarray,
    *,
    measured: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Missing markers predicted from their segment's cluster pose.

    markers ``(F, M, 3)``, origin ``(F, M)`` uint8; cluster poses from
    ``track_clusters``. ``measured`` ``(F, J)`` bool (from ``measured_clusters``): where
    a segment's pose rests on measured markers alone, its gap-filled samples are
    replaced by the prediction as well, so no formula reads a filler's guess where
    measurements place the marker. Returns the completed markers and origins, the
    predicted samples coded ``ORIGIN_RIGID_LS`` (a least-squares rigid prediction, never
    a measurement).
    """
    out = markers.copy()
    codes = origin.copy()
    replace = nan_rows(markers)
    if measured is not None:
        filled = (origin != ORIGIN_MEASURED) & (origin != ORIGIN_MISSING)
        replace |= filled & per_marker(calibration, measured)
    for m in range(markers.shape[1]):
        j = calibration.marker_joint[m]
        if j < 0 or calibration.marker_anchor[m] != j:
            continue
        if not replace[:, m].any() or not np.isfinite(calibration.marker_local[m]).all():
            continue
        frames = np.flatnonzero(replace[:, m])
        predicted = cluster_origins[frames, j] + cluster_rotations[frames, j] @ calibration.marker_local[m]
        ok = np.isfinite(predicted).all(axis=1)
        out[frames[ok], m] = predicted[ok]
        codes[frames[ok], m] = ORIGIN_RIGID_LS
    return out, codes


# ---------------------------------------------------------------- calibration on a trial

# Weight of the static calibration as a prior when a trial refits it, in marker samples
# per parameter (one second of one marker at 120 Hz): the trial's thousands of samples
# decide wherever its motion shows a parameter, and the static value stays where the
# motion leaves one unseen (a joint centre along a hinge that never turns about anything
# else, the slide of a joint centre that its segment's markers would follow).
TRIAL_PRIOR_SAMPLES = 120.0

# Coordinate-descent passes over the parameters per call of ``fit_calibration``.
TRIAL_FIT_PASSES = 3


def fit_calibration(
    calibration: SkeletonCalibration,
    world_p: np.ndarray,
    world_r: np.ndarray,
    markers: np.ndarray,
    weights: np.ndarray,
    *,
    fixed: set[int] | frozenset[int] = frozenset(),
    fixed_offsets: set[int] | frozenset[int] = frozenset(),
    prior_samples: float = TRIAL_PRIOR_SAMPLES,
    passes: int = TRIAL_FIT_PASSES,
) -> SkeletonCalibration:
    """The calibration's constants refitted to a solved trial by least squares.

    Given the solved segment rotations ``world_r`` ``(F, J, 3, 3)`` (segment to lab)
    and joint centres ``world_p`` ``(F, J, 3)`` metres, lab frame, this minimises the
    squared distance between the measured markers ``markers`` ``(F, M, 3)`` (in
    ``calibration.marker_labels`` order; weights ``(F, M)``, 0 drops a sample) and the
    markers the skeleton predicts, over three blocks in turn (``passes`` rounds of
    block coordinate descent, each block solved exactly with the others held):

    - every marker's coordinates in its segment frame (about its anchor joint), except
      on the segment of a joint in ``fixed``;
    - every bone's offset in its parent's frame, which moves the joint's whole subtree,
      except for the joints in ``fixed`` (the sockets, whose rest point is the static
      trial's capsule point and whose per-frame translation is the solver's; the root
      has no offset, and fixing it keeps its markers, the reference frame) and in
      ``fixed_offsets`` (offset kept, the segment's markers still refitted);
    - the root's position in each frame (a nuisance: only the constants are kept).

    Each constant is pulled toward its current value with the weight of
    ``prior_samples`` marker samples, so what the motion does not show stays as it was.
    The rotations stay as solved (the caller alternates this with the solve), and a
    marker sample takes part where its segment and the joint it is placed from are
    solved, with every joint above them. Returns a new calibration whose
    ``parameters["trial_fit"]`` records the fit and the largest changes it made.
    """
    sk = calibration.skeleton
    n_joints = world_p.shape[1]
    joint = np.maximum(calibration.marker_joint, 0)
    anchor = np.maximum(calibration.marker_anchor, 0)
    # Per frame and joint: the joint and every joint above it solved. A limb unsolved in
    # every frame (a marker lost for the whole trial) then leaves only its own markers
    # out, not every frame of the body.
    solved = finite_rows(world_p) & finite_rows(world_r, 2)
    for k in range(1, n_joints):
        solved[:, k] &= solved[:, int(sk.parents[k])]
    usable = finite_rows(markers) & (calibration.marker_joint >= 0)[None, :]
    usable &= solved[:, joint] & solved[:, anchor]
    usable &= np.isfinite(calibration.marker_local).all(axis=1)[None, :]
    w = np.where(usable, weights, 0.0)
    x = np.where(w[..., None] > 0, markers, 0.0)
    p = np.where(solved[..., None], world_p, 0.0)
    r = np.where(solved[..., None, None], world_r, 0.0)
    r_marker = r[:, joint]
    local0 = np.where(np.isfinite(calibration.marker_local), calibration.marker_local, 0.0)
    local = local0.copy()
    offsets0 = np.array(sk.offsets, dtype=np.float64)
    offsets = offsets0.copy()
    parents = sk.parents
    subtree = _subtrees(parents)
    # Markers on a fixed joint's segment keep their coordinates: no samples and no pull.
    keep = np.isin(calibration.marker_joint, sorted(fixed)) & (calibration.marker_anchor == calibration.marker_joint)
    w_local = np.where(keep[None, :], 0.0, w)
    count = w.sum(axis=0)
    movable = [k for k in range(1, n_joints) if k not in fixed and k not in fixed_offsets]
    # Markers a bone's offset moves: on its subtree's segments and placed from it.
    moved_by = {
        k: np.flatnonzero(np.isin(joint, subtree[k]) & np.isin(anchor, subtree[k]) & (count > 0)) for k in movable
    }
    for _ in range(passes):
        # Markers: each one's weighted mean position in its segment frame.
        rel = np.einsum("fmji,fmj->fmi", r_marker, x - p[:, anchor])
        count_local = w_local.sum(axis=0)
        local = ((np.einsum("fm,fmi->mi", w_local, rel) + prior_samples * local0)
                 / (count_local + prior_samples)[:, None])
        resid = (x - p[:, anchor] - np.einsum("fmij,mj->fmi", r_marker, local)) * w[..., None]
        for k in movable:
            members = moved_by[k]
            total = w[:, members].sum()
            if not len(members) or total <= 0:
                continue
            parent_r = r[:, parents[k]]
            pull = np.einsum("fji,fj->i", parent_r, resid[:, members].sum(axis=1))
            step = (pull + prior_samples * (offsets0[k] - offsets[k])) / (total + prior_samples)
            offsets[k] += step
            shift = parent_r @ step
            p[:, subtree[k]] += shift[:, None, :]
            resid[:, members] -= shift[:, None, :] * w[:, members, None]
        # The root: each frame's weighted mean residual.
        frame_total = w.sum(axis=1)
        root_shift = resid.sum(axis=1) / np.maximum(frame_total, 1e-12)[:, None]
        p += np.where(frame_total[:, None] > 0, root_shift, 0.0)[:, None, :]

    marker_local = np.where(np.isfinite(calibration.marker_local), local, np.nan)
    skeleton = dataclasses.replace(sk, offsets=offsets, segment_lengths=np.linalg.norm(offsets, axis=1))
    moved = np.linalg.norm(offsets - offsets0, axis=1)
    marker_moved = np.linalg.norm(np.nan_to_num(marker_local - calibration.marker_local), axis=1)
    parameters = dict(calibration.parameters)
    parameters["trial_fit"] = {
        # Frames and marker samples that took part in the fit.
        "frames": int((w > 0).any(axis=1).sum()),
        "samples": int((w > 0).sum()),
        "prior_samples": float(prior_samples),
        "passes": int(passes),
        "offset_change_max_m": float(moved.max()) if len(moved) else 0.0,
        "marker_change_max_m": float(marker_moved.max()) if len(marker_moved) else 0.0,
    }
    return dataclasses.replace(calibration, skeleton=skeleton, marker_local=marker_local, parameters=parameters)


def _subtrees(parents: np.ndarray) -> list[list[int]]:
    """Per joint, itself and every joint below it."""
    out: list[list[int]] = [[j] for j in range(len(parents))]
    for j in reversed(range(1, len(parents))):
        out[int(parents[j])] += out[j]
    return out
