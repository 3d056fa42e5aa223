"""Inverse kinematics for legs and arms, and the whole-body solve of one trial.

Legs (arms): a two-bone chain rooted at the ankle (wrist) with the hip (shoulder) as
end effector, bone lengths from the static trial. The end effector is aimed at a target
between two points: the femoral head as the thigh's marker cluster carries it (the point
calibrated in the static trial, where it sits at the capsule) and the capsule point,
fixed in the pelvis and following it. ``capsule_pull`` in [0, 1] says how far the
capsule draws the target (its restoring force); 0 (the default) trusts the thigh's
markers fully. With a thigh cluster posed by measured markers the hip is that target
(the head as the cluster carries it), and the chain (``aimed_chain``) only gives the knee
its target on its measured direction from the ankle. Where the thigh has fewer than
three measured markers (sets without thigh or medial markers, markers lost or only
gap-filled) nothing measures the head, and the
plain method applies: the law-of-cosines IK (``two_bone_ik``) aimed at the set's own
joint centre, which for a hip is the capsule point (so the hip leaves it only when the
leg cannot reach) and for a shoulder defined from the acromion marker follows the
shoulder girdle. The distance from the solved hip to its capsule point is the hip
displacement, per frame; the same for the shoulders. ``hip_reach_residual`` always
reports what the plain method would say.

Two things sharpen the femoral head a thigh cluster carries. Where the trial shows the
knee turning about one axis (``_hinge_knees``), the thigh and shank clusters are posed
together through that hinge, so the shank's markers also fix the thigh's turn about the
two other axes. And the head's coordinates in the thigh frame are calibrated again on
the trial's frames with the thigh hanging within ``QUIET_ELEVATION_DEG`` of the
pelvis's down axis (``_head_at_capsule``), where the head is taken to sit at its
capsule as the static trial takes it. Before any of it the measured marker paths are
low-passed at ``MARKER_LOWPASS_HZ`` (``lowpass_measured``), which removes the cameras'
white noise and none of the movement.

``solve_motion`` turns one trial's markers into a ``MotionResult``. For sets that ask for
it (``trial_calibration``: Plug-in Gait, CMU) it first refits the static calibration's
constants to the trial (``calibrate_on_trial``: bone offsets and marker coordinates by
least squares to the measured markers, alternating with the solve, sockets and pelvis
held), because nominal joint-centre offsets and a static pose miss a performer in
motion by 1-2 cm. Then: joint centres and
segment frames by the marker set's formulas (missing markers predicted from their
segment's cluster; each centre averaged with where its segment's own markers put it),
forward kinematics from the root with the calibrated offsets (constant bone lengths),
each segment's rotation a least-squares fit about its placed joint of its measured
frame, its markers and its children's measured or IK-solved centres, the sockets by the
IK above, Euler angles per joint, and per-frame quality. Metres, seconds, lab frame;
pure numpy.

Gap-filled samples (origin 1-6) are guesses and never outweigh a measurement. A
segment whose measured markers pose it (three or more, not on a line) ignores its
filled samples: its cluster is fitted to the measured ones and predicts the rest, which
the formulas then read. Elsewhere filled samples enter every fit at ``FILLED_WEIGHT``
(they settle only what the measurements leave free); a formula's trust is the product
of its samples' (each guess lowers it), and a joint centre is placed by its most
trusted votes alone. Only a cluster posed by measured markers measures a femoral head
(or humeral head): otherwise the plain method applies, as when the markers are
missing. A joint that read a filled sample keeps its code in ``joint_origin`` (the
highest, if several), or rigid-ls where the sample was replaced by its cluster's
prediction.

Samples the recorder flagged invalid (origin 254, ``ORIGIN_FLAGGED``: coordinates as
stored, admitted at ingest) are missing to the solver: they are set to NaN before
anything reads them, as if the marker had not been seen.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from schemas.calibration import HIP_CHAINS, SHOULDER_CHAINS, SOCKET_CHAINS, SkeletonCalibration
from schemas.capture import Capture, flagged_as_missing
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_RIGID_LS
from schemas.markerset import MarkerSet, load_markerset
from schemas.motion import MotionResult
from tasks.kinematics import ALGORITHM_VERSION as KINEMATICS_VERSION
from tasks.kinematics import (
    aim_segment,
    axis_angle_matrix,
    compose_rotations,
    euler_angles,
    finite_rows,
    fit_rotation,
    hinge_axis,
    hinged_pair_fit,
    matrices_to_quaternions,
    quaternions_to_matrices,
    relative_rotations,
    rows_times,
    squared_norms,
    vector_norms,
)
from tasks.skeleton import (
    ALGORITHM_VERSION as SKELETON_VERSION,
)
from tasks.skeleton import (
    FILLED_WEIGHT,
    TRIAL_PRIOR_SAMPLES,
    complete_markers,
    fit_calibration,
    formula_dependencies,
    measured_centres,
    measured_clusters,
    per_marker,
    sample_weights,
    select_markers,
    track_clusters,
)

ALGORITHM_VERSION = "1.4.0"

# Knees as hinges (``_hinge_knees``): the thigh and shank clusters are posed together,
# the shank turning about one axis of the thigh, where the trial shows the knee moving
# so: the two clusters' relative rotation stays within this RMS (degrees) of one axis
# (the generated sessions' hinged knees, measured through skin motion, 0.3-0.9; a
# knee that visibly twists or tilts in the trial keeps its free clusters), over at
# least HINGE_MIN_FRAMES frames where both are posed by measured markers.
HINGE_MAX_OFF_AXIS_DEG = 2.0
HINGE_MIN_FRAMES = 10

# Hz: zero-phase low-pass (2nd-order Butterworth, run forward and back) of every
# measured marker path before the solve. The cameras' reconstruction noise is white
# while segments move below about 10 Hz even in jumps and battements; on the generated
# sessions it lowers the hip displacement p95 by 0.15-0.25 mm and the joint-centre
# median by 0.05 mm (bench/results_kinematics.md). Stretches of measured samples
# shorter than MIN_LOWPASS_RUN frames, and trials sampled at less than
# MIN_RATE_PER_CUTOFF times the cutoff, are left as they are.
MARKER_LOWPASS_HZ = 12.0
MIN_LOWPASS_RUN = 12
MIN_RATE_PER_CUTOFF = 4.0

# Degrees: below this elevation of the thigh from the pelvis's down axis the femoral
# head is taken to sit at its capsule, as the static trial takes it. The translations
# measured in dancers belong to extreme flexion and abduction (docs/BALLET.md), so
# such frames of the trial itself calibrate the head further (``_head_at_capsule``):
# the static trial's seconds do not average out a skin motion of a few tenths of a
# hertz, and every quiet frame of the trial averages more of it out.
QUIET_ELEVATION_DEG = 45.0

# Rounds of calibration on the trial itself before the solve (``calibrate_on_trial``),
# and the most frames each round solves: the constants need the trial's range of
# motion, not every frame of it.
TRIAL_ROUNDS = 8
TRIAL_FRAMES = 300
# Metres: the rounds stop once no offset and no marker coordinate moved by more than
# this in the last one (the constants have settled; on a set whose static trial already
# measures its joint centres that is the second round).
TRIAL_SETTLED = 0.0005

# A child joint closer than this to its parent does not define a bone direction.
MIN_BONE_LENGTH = 0.01
# Weights of the rotation fit per segment (see ``_segment_rotation``): the measured
# frame's axes enter as vectors of FRAME_PRIOR_LENGTH metres, markers with weight 1,
# child joints with CHILD_WEIGHT (bones are longer and more trusted than skin markers).
FRAME_PRIOR_LENGTH = 0.1
FRAME_PRIOR_WEIGHT = 1.0
CHILD_WEIGHT = 0.25


def two_bone_ik(
    root: np.ndarray,
    target: np.ndarray,
    pole: np.ndarray,
    root_length: float,
    end_length: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Analytic two-bone IK, frame by frame.

    root ``(F, 3)`` the chain's fixed root (ankle); target ``(F, 3)`` where the end
    effector (hip) should go; pole ``(F, 3)`` a point the middle joint (knee) bends
    toward; root_length, end_length metres (root to middle, middle to end). Lab frame.
    Returns middle ``(F, 3)``, end ``(F, 3)`` and the residual ``(F,)`` metres, the
    distance by which the end effector misses the target (0 where it is reachable).
    The bones keep their lengths exactly; the end lies on the line from the root to the
    target, at the target's distance clamped to what the chain can reach.
    """
    root = np.asarray(root, dtype=np.float64)
    to_target = np.asarray(target, dtype=np.float64) - root
    distance = vector_norms(to_target)
    shortest = abs(root_length - end_length)
    longest = root_length + end_length
    reach = np.clip(distance, shortest, longest)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = to_target / distance[..., None]
    end = root + u * reach[..., None]
    # Law of cosines: the middle joint's projection on the root-end line and its height.
    with np.errstate(invalid="ignore", divide="ignore"):
        along = (root_length**2 - end_length**2 + reach**2) / (2.0 * reach)
    height = np.sqrt(np.clip(root_length**2 - along**2, 0.0, None))
    to_pole = np.asarray(pole, dtype=np.float64) - root
    side = to_pole - np.sum(to_pole * u, axis=-1, keepdims=True) * u
    side_norm = vector_norms(side)
    # A pole on the root-end line gives no bending plane: any perpendicular will do.
    not_parallel = np.where(np.abs(u[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    fallback = np.cross(u, not_parallel)
    side = np.where((side_norm < 1e-9)[..., None], fallback, side)
    with np.errstate(invalid="ignore", divide="ignore"):
        side = side / vector_norms(side)[..., None]
    middle = root + u * along[..., None] + side * height[..., None]
    residual = vector_norms(end - (root + to_target))
    return middle, end, residual


def aimed_chain(
    root: np.ndarray,
    middle: np.ndarray,
    target: np.ndarray,
    root_length: float,
    end_length: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two-bone chain rooted at ``root``: the first bone along the measured middle
    joint, the second aimed at the target, both at their calibrated lengths.

    root, middle, target ``(F, 3)`` metres, lab frame (ankle, measured knee, where the
    hip should go). Returns middle ``(F, 3)``, end ``(F, 3)`` and the residual ``(F,)``,
    the distance by which the end misses the target (the target's distance from the
    solved middle joint less the end bone's length, in absolute value). Unlike
    ``two_bone_ik`` the knee never leaves its measured direction, which keeps a nearly
    straight leg straight: near full extension the law-of-cosines knee swings by
    centimetres for a millimetre of change in the root-to-target distance.
    """
    root = np.asarray(root, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        first = middle - root
        first = first / vector_norms(first)[..., None]
        solved_middle = root + root_length * first
        second = target - solved_middle
        second = second / vector_norms(second)[..., None]
    end = solved_middle + end_length * second
    return solved_middle, end, vector_norms(end - target)


def _children(parents: np.ndarray) -> list[list[int]]:
    out: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            out[int(p)].append(j)
    return out


def _joint_origin(
    calibration: SkeletonCalibration,
    codes: np.ndarray,
    positions: np.ndarray,
    extra: dict[int, set[int]],
) -> np.ndarray:
    """``(F, J)`` uint8: measured when every marker behind a joint (its own formulas,
    its chain's and its ancestors') was measured, else the highest fill code used; a
    marker still missing means the joint leaned on its segment's cluster."""
    sk = calibration.skeleton
    deps: list[set[int]] = []
    for j in range(sk.n_joints):
        own = set(calibration.joint_markers[j]) | extra.get(j, set())
        parent = int(sk.parents[j])
        deps.append(own | (deps[parent] if parent >= 0 else set()))
    used = np.where(codes == ORIGIN_MISSING, ORIGIN_RIGID_LS, codes).astype(np.uint8)
    out = np.zeros((codes.shape[0], sk.n_joints), dtype=np.uint8)
    for j, d in enumerate(deps):
        if d:
            out[:, j] = used[:, sorted(d)].max(axis=1)
    out[~finite_rows(positions)] = ORIGIN_MISSING
    return out


def solve_motion(
    positions: np.ndarray,
    labels: tuple[str, ...] | list[str],
    calibration: SkeletonCalibration,
    *,
    rate: float,
    origin: np.ndarray | None = None,
    first_frame: int = 0,
    capsule_pull: float = 0.0,
    markerset: MarkerSet | None = None,
    prefer_clusters: bool = True,
    exact_bones: bool = False,
    refine_sweeps: int = 0,
    trial_rounds: int | None = None,
    trial_frames: int = TRIAL_FRAMES,
    lowpass_hz: float | None = MARKER_LOWPASS_HZ,
) -> MotionResult:
    """Solve one trial's skeleton motion.

    positions ``(F, P, 3)`` metres, lab frame, NaN where missing (gap-filled or not);
    labels ``(P,)``; origin ``(F, P)`` uint8 per-sample codes (None: NaN is missing,
    the rest measured; filled samples are trusted as the module docstring says; flagged
    samples, code 254, are missing: pass ``origin`` whenever ``positions`` may hold
    them); rate Hz; capsule_pull in [0, 1] (see the module docstring).
    ``markerset`` defaults to the shipped definition the calibration names.
    ``prefer_clusters``: a segment with three or more visible markers takes its frame's
    rotation from their rigid fit rather than the formula (less noise, same axes).
    ``exact_bones``: after the fit, turn each single-bone segment so its child lies
    exactly on the child's measured or solved direction (closer joint centres, larger
    marker residuals on skin markers). ``refine_sweeps``: rounds of block coordinate
    descent on the marker residual (each joint's rotation re-fitted to every marker of
    its subtree); each round costs about as much as the rest of the solve and lowers
    the marker error on real captures by a tenth or so (see ``bench/results_kinematics.md``).
    ``trial_rounds``, ``trial_frames``: first refit the calibration's bones and marker
    coordinates to this trial's own measured motion (``calibrate_on_trial``; 0 solves
    with the static calibration as given; None, the default, refits with
    ``TRIAL_ROUNDS`` where the marker set asks for it, ``trial_calibration: true``). The
    result's ``skeleton`` is then the refitted one, constant over the trial, and every
    predicted marker (``marker_rms``) comes from it; ``parameters["trial_calibration"]``
    records what was derived, the refitted calibration included.
    ``lowpass_hz``: the measured marker paths are low-passed before the solve
    (``lowpass_measured``; None or 0 solves the samples as given); ``marker_rms`` is
    always against the samples as given.

    Every field of ``MotionResult`` is filled. ``parameters`` adds: the stage versions
    and options, ``hip_displacement_vectors`` and ``shoulder_displacement_vectors``
    ``(F, 2, 3)`` metres (solved joint minus capsule point, lab frame),
    ``hip_reach_residual`` ``(F, 2)`` metres (the displacement the plain capsule-aimed
    IK would report), ``hip_target_from_capsule`` ``(2,)`` the fraction of frames without
    a thigh cluster posed by measured markers, whose target is the set's own hip centre
    (the capsule point), ``euler_paper_gap_deg`` per joint, and
    ``markers_predicted`` the number of marker samples predicted from clusters.
    """
    if not 0.0 <= capsule_pull <= 1.0:
        raise ValueError("capsule_pull must be in [0, 1]")
    if origin is not None:
        positions, origin = flagged_as_missing(positions, np.asarray(origin))
    ms = markerset or load_markerset(calibration.skeleton.markerset)
    static_calibration = calibration
    if trial_rounds is None:
        trial_rounds = TRIAL_ROUNDS if ms.trial_calibration else 0
    calibration, refit_rounds = _refit_on_trial(
        positions, labels, calibration, ms, origin, trial_rounds=trial_rounds, trial_frames=trial_frames,
        capsule_pull=capsule_pull, prefer_clusters=prefer_clusters,
    )
    wanted = calibration.marker_labels
    given, raw_codes = select_markers(positions, tuple(labels), wanted, origin)
    raw = lowpass_measured(given, raw_codes, rate, lowpass_hz)
    # Selected again (a copy) for the marker error at the end, rather than held
    # through the whole solve.
    del given
    tracked = _track_markers(calibration, raw, raw_codes)
    del raw
    calibration = tracked.calibration
    measured_p, measured_r, centre_trust, rotation_trust = _joint_targets(
        ms, calibration, tracked, prefer_clusters=prefer_clusters)
    tracked.cluster_rot = None  # spent: the largest array of the trial but one
    tree = _solve_tree(calibration, tracked, measured_p, measured_r, centre_trust, rotation_trust,
                       capsule_pull=capsule_pull, exact_bones=exact_bones, refine_sweeps=refine_sweeps)
    del measured_r, measured_p, centre_trust, rotation_trust
    # What the result needs of the tracking; the trial-sized rest is dropped here.
    codes, predicted = tracked.codes, tracked.predicted
    knee_hinges, head_calibration = tracked.knee_hinges, tracked.head_calibration
    del tracked
    return _motion_result(
        calibration, static_calibration, tree, positions, labels, wanted, origin, raw_codes, codes, predicted,
        knee_hinges, head_calibration, rate=rate, first_frame=first_frame, capsule_pull=capsule_pull,
        lowpass_hz=lowpass_hz, refit_rounds=refit_rounds,
    )


def _refit_on_trial(
    positions: np.ndarray, labels: tuple[str, ...] | list[str], calibration: SkeletonCalibration, ms: MarkerSet,
    origin: np.ndarray | None, *, trial_rounds: int, trial_frames: int, capsule_pull: float, prefer_clusters: bool,
) -> tuple[SkeletonCalibration, int]:
    """Step 1 of :func:`solve_motion`: the calibration refitted to the trial (the static
    one when ``trial_rounds`` is 0), and the rounds actually run."""
    if trial_rounds <= 0:
        return calibration, 0
    refitted = calibrate_on_trial(
        positions, labels, calibration, rounds=trial_rounds, max_frames=trial_frames, origin=origin,
        markerset=ms, capsule_pull=capsule_pull, prefer_clusters=prefer_clusters,
    )
    # The rounds actually run: none when the trial gave nothing to refit from (the
    # static calibration comes back as it was).
    if refitted is calibration:
        return refitted, 0
    return refitted, int(refitted.parameters["trial_fit"]["rounds"])


@dataclass
class _TrackedMarkers:
    """Step 2 of :func:`solve_motion`: the segment clusters posed over the trial and the
    markers completed from them (``(F, M, 3)`` metres, lab frame, and their codes)."""

    calibration: SkeletonCalibration  # with the hip heads placed at the capsules
    head_calibration: dict[str, Any]
    pose_measured: np.ndarray  # (F, J) bool: measured markers alone pose the segment
    cluster_rot: np.ndarray | None  # (F, J, 3, 3), dropped once the targets are set
    cluster_origin: np.ndarray  # (F, J, 3) metres
    cluster_trust: np.ndarray  # (F, J)
    knee_hinges: dict[str, Any]
    markers: np.ndarray  # (F, M, 3) metres, completed
    codes: np.ndarray  # (F, M) uint8 origin codes of ``markers``
    predicted: np.ndarray  # (F, M) bool: predicted from a cluster
    trust: np.ndarray  # (F, M) per-sample trust


def _track_markers(calibration: SkeletonCalibration, raw: np.ndarray, raw_codes: np.ndarray) -> _TrackedMarkers:
    # A segment its measured markers pose ignores its filled samples and has them
    # predicted instead; elsewhere filled samples settle only what the measured leave
    # free, and a pose that needs them is trusted no more than they are.
    pose_measured = measured_clusters(calibration, raw, raw_codes)
    on_measured = per_marker(calibration, pose_measured)
    filled = (raw_codes != ORIGIN_MEASURED) & (raw_codes != ORIGIN_MISSING)
    fit_weights = np.where(filled & on_measured, 0.0, sample_weights(raw_codes))
    cluster_rot, cluster_origin = track_clusters(calibration, raw, fit_weights)
    knee_hinges = _hinge_knees(calibration, raw, fit_weights, pose_measured, cluster_rot, cluster_origin)
    calibration, head_calibration = _head_at_capsule(calibration, pose_measured, cluster_rot, cluster_origin)
    cluster_trust = np.where(pose_measured, 1.0, FILLED_WEIGHT)
    markers, codes = complete_markers(
        calibration, raw, raw_codes, cluster_rot, cluster_origin, measured=pose_measured
    )
    predicted = (codes == ORIGIN_RIGID_LS) & ((raw_codes == ORIGIN_MISSING) | (filled & on_measured))
    trust = _marker_trust(markers, codes, predicted & on_measured)
    return _TrackedMarkers(calibration, head_calibration, pose_measured, cluster_rot, cluster_origin, cluster_trust,
                           knee_hinges, markers, codes, predicted, trust)


def _joint_targets(
    ms: MarkerSet, calibration: SkeletonCalibration, tracked: _TrackedMarkers, *, prefer_clusters: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 3 of :func:`solve_motion`: each joint's measured centre ``(F, J, 3)`` metres
    and segment rotation ``(F, J, 3, 3)``, lab frame, from the set's formulas or the
    segment's cluster, whichever is better trusted; and the trust of each."""
    sk = calibration.skeleton
    markers, trust = tracked.markers, tracked.trust
    cluster_rot, cluster_origin, cluster_trust = tracked.cluster_rot, tracked.cluster_origin, tracked.cluster_trust
    centres_by_name, rotations_by_segment = measured_centres(ms, markers, calibration.centre_adjust)
    centre_trust, frame_trust = _formula_trust(ms, calibration, trust)
    measured_p = np.stack([centres_by_name[n] for n in sk.joint_names], axis=1)
    measured_r = np.stack([rotations_by_segment[s] for s in calibration.segments], axis=1)
    del centres_by_name, rotations_by_segment
    # Where a formula is undefined, or rests on filled markers while the segment's
    # cluster is posed by measured ones, use the cluster.
    has_cluster_p = finite_rows(cluster_origin)
    use_p = has_cluster_p & (~finite_rows(measured_p) | (cluster_trust > centre_trust))
    measured_p[use_p] = cluster_origin[use_p]
    centre_trust = np.where(use_p, cluster_trust, centre_trust)
    has_cluster_r = finite_rows(cluster_rot, 2)
    bad_r = ~finite_rows(measured_r, 2)
    use_r = has_cluster_r & (bad_r | (cluster_trust > frame_trust))
    if prefer_clusters:
        use_r |= has_cluster_r & (cluster_trust >= frame_trust)
    measured_r[use_r] = cluster_rot[use_r]
    rotation_trust = np.where(use_r, cluster_trust, frame_trust)
    measured_p, centre_trust = _marker_implied_centres(
        calibration, measured_p, measured_r, markers, centre_trust, rotation_trust, trust
    )
    return measured_p, measured_r, centre_trust, rotation_trust


@dataclass
class _SolvedTree:
    """Step 4 of :func:`solve_motion`: the joint tree solved parent before child."""

    world_p: np.ndarray  # (F, J, 3) metres, lab frame
    world_r: np.ndarray  # (F, J, 3, 3) segment rotations, lab frame
    local_t: np.ndarray  # (F, J, 3) metres, in the parent's frame
    capsules: np.ndarray  # (F, J, 3) metres: each socket joint's capsule point
    reach_residual: dict[int, np.ndarray]  # socket joint -> (F,) metres
    fallback_fraction: dict[int, float]  # socket joint -> share of frames aimed at the set's centre
    extra_deps: dict[int, set[int]]  # joint -> markers a solved socket chain rests on


def _solve_tree(
    calibration: SkeletonCalibration, tracked: _TrackedMarkers, measured_p: np.ndarray, measured_r: np.ndarray,
    centre_trust: np.ndarray, rotation_trust: np.ndarray, *, capsule_pull: float, exact_bones: bool,
    refine_sweeps: int,
) -> _SolvedTree:
    sk = calibration.skeleton
    n_frames, n_joints = measured_p.shape[0], sk.n_joints
    index = {n: j for j, n in enumerate(sk.joint_names)}
    markers, trust = tracked.markers, tracked.trust
    children = _children(sk.parents)
    sockets = {index[name]: chain for name, chain in SOCKET_CHAINS.items() if all(c in index for c in chain)}
    socket_set = set(sockets)

    world_p = np.full((n_frames, n_joints, 3), np.nan)
    world_r = np.full((n_frames, n_joints, 3, 3), np.nan)
    local_t = np.zeros((n_frames, n_joints, 3))
    target_p = measured_p.copy()
    tree = _SolvedTree(world_p, world_r, local_t, np.full((n_frames, n_joints, 3), np.nan), {}, {}, {})

    world_p[:, 0] = measured_p[:, 0]
    for j in range(n_joints):
        parent = int(sk.parents[j])
        if parent >= 0:
            if j in sockets:
                end = _aim_socket(calibration, tracked, tree, target_p, measured_p, j, parent, sockets[j], index,
                                  capsule_pull=capsule_pull)
                local_t[:, j] = np.einsum("fji,fj->fi", world_r[:, parent], end - world_p[:, parent])
            else:
                local_t[:, j] = sk.offsets[j]
            world_p[:, j] = world_p[:, parent] + np.einsum("fij,fj->fi", world_r[:, parent], local_t[:, j])
        world_r[:, j] = _segment_rotation(
            j, calibration, measured_r[:, j], world_p[:, j], target_p, markers, children[j], socket_set,
            exact_bones, trust, rotation_trust[:, j], centre_trust,
        )
        # Order matters: a limb's middle and root targets are set while its socket
        # joint (an ancestor) is solved, before the loop reaches them.

    for _ in range(refine_sweeps):
        _refine_subtrees(calibration, world_p, world_r, markers, target_p, children, trust, centre_trust)
    return tree


def _aim_socket(
    calibration: SkeletonCalibration, tracked: _TrackedMarkers, tree: _SolvedTree, target_p: np.ndarray,
    measured_p: np.ndarray, j: int, parent: int, chain: tuple[str, str, str], index: dict[str, int], *,
    capsule_pull: float,
) -> np.ndarray:
    """Solve socket joint ``j`` (a hip or a shoulder) and its limb's two-bone chain:
    sets the chain's targets in ``target_p`` and the socket's records in ``tree``;
    returns the joint's solved centre ``(F, 3)`` metres, lab frame."""
    sk = calibration.skeleton
    root_name, middle_name, _ = chain
    r, m = index[root_name], index[middle_name]
    parent_r = tree.world_r[:, parent]
    capsule = tree.world_p[:, parent] + parent_r @ sk.offsets[j]
    # Only measured markers measure the head: a cluster that needs filled
    # samples to be posed counts as none.
    no_cluster = ~(tracked.pose_measured[:, j] & np.isfinite(tracked.cluster_origin[:, j]).all(axis=1))
    head = np.where(no_cluster[:, None], np.nan, tracked.cluster_origin[:, j])
    # No cluster: the set's own centre (the capsule for a hip, a point
    # carried by the acromion marker for most shoulders).
    fallback = np.where(np.isfinite(measured_p[:, j]), measured_p[:, j], capsule)
    head = np.where(no_cluster[:, None], fallback, head)
    target = head + capsule_pull * (capsule - head)
    lengths = (sk.segment_lengths[r], sk.segment_lengths[m])
    # A measured head is the hip itself: aiming the chain from the ankle at
    # it would add the shank's and the knee's errors along the thigh (the
    # bench measured the head taken as it is better on every figure); the
    # chain still gives the knee its target.
    middle, _, _ = aimed_chain(measured_p[:, r], measured_p[:, m], target, *lengths)
    end = target
    # Without a cluster on the limb's upper segment the law-of-cosines IK
    # takes the target (the capsule, or the set's own formula where that
    # follows a marker on the joint, as an acromion marker does).
    plain_middle, plain_end, _ = two_bone_ik(measured_p[:, r], target, measured_p[:, m], *lengths)
    middle = np.where(no_cluster[:, None], plain_middle, middle)
    end = np.where(no_cluster[:, None], plain_end, end)
    _, _, reach = two_bone_ik(measured_p[:, r], capsule, measured_p[:, m], *lengths)
    tree.capsules[:, j] = capsule
    tree.reach_residual[j] = reach
    tree.fallback_fraction[j] = float(no_cluster.mean()) if len(no_cluster) else 0.0
    target_p[:, j] = end
    target_p[:, m] = middle
    target_p[:, r] = measured_p[:, r]
    chain_markers = set(calibration.cluster_markers(j).tolist())
    for name in (root_name, middle_name):
        chain_markers |= set(calibration.joint_markers[index[name]])
    for k in (j, m, r):
        tree.extra_deps[k] = chain_markers
    return end


def _motion_result(
    calibration: SkeletonCalibration, static_calibration: SkeletonCalibration, tree: _SolvedTree,
    positions: np.ndarray, labels: tuple[str, ...] | list[str], wanted: tuple[str, ...], origin: np.ndarray | None,
    raw_codes: np.ndarray, codes: np.ndarray, predicted: np.ndarray, knee_hinges: dict[str, Any],
    head_calibration: dict[str, Any], *, rate: float, first_frame: int, capsule_pull: float,
    lowpass_hz: float | None, refit_rounds: int,
) -> MotionResult:
    """Step 5 of :func:`solve_motion`: rotations and angles from the solved tree, the
    quality measures and the provenance, as one :class:`MotionResult`."""
    sk = calibration.skeleton
    index = {n: j for j, n in enumerate(sk.joint_names)}
    world_p, world_r, local_t = tree.world_p, tree.world_r, tree.local_t
    n_frames = world_p.shape[0]
    socket_set = {index[name] for name, chain in SOCKET_CHAINS.items() if all(c in index for c in chain)}
    local_r = relative_rotations(world_r, sk.parents)
    quaternions = matrices_to_quaternions(local_r)
    euler_deg, singular, paper_gap = euler_angles(local_r, sk.rotation_orders)
    del local_r
    bad = ~(finite_rows(world_p) & finite_rows(quaternions))
    world_p[bad] = np.nan
    local_t[:, 0] = 0.0

    hip_vec = _socket_vectors(HIP_CHAINS, index, world_p, tree.capsules)
    shoulder_vec = _socket_vectors(SHOULDER_CHAINS, index, world_p, tree.capsules)
    reach = np.full((n_frames, 2), np.nan)
    for side, name in enumerate(HIP_CHAINS):
        if index.get(name) in tree.reach_residual:
            reach[:, side] = tree.reach_residual[index[name]]

    given = select_markers(positions, tuple(labels), wanted, origin)[0]
    marker_rms = marker_reconstruction_rms(calibration, world_p, world_r, given, raw_codes)
    del given
    bone_dev = bone_length_deviation(sk.parents, sk.segment_lengths, world_p, socket_set)
    joint_origin = _joint_origin(calibration, codes, world_p, tree.extra_deps)

    parameters: dict[str, Any] = {
        "ik_version": ALGORITHM_VERSION,
        "kinematics_version": KINEMATICS_VERSION,
        "skeleton_version": SKELETON_VERSION,
        "capsule_pull": capsule_pull,
        "marker_lowpass_hz": float(lowpass_hz) if lowpass_hz and rate > MIN_RATE_PER_CUTOFF * lowpass_hz else None,
        "markerset": sk.markerset,
        "markerset_sha256": calibration.markerset_sha256,
        "hip_displacement_vectors": hip_vec,
        "shoulder_displacement_vectors": shoulder_vec,
        "hip_reach_residual": reach,
        "hip_target_from_capsule": [tree.fallback_fraction.get(index.get(n, -1), float("nan")) for n in HIP_CHAINS],
        "euler_paper_gap_deg": {n: float(g) for n, g in zip(sk.joint_names, paper_gap, strict=True)},
        "markers_predicted": int(predicted.sum()),
        "knee_hinges": knee_hinges,
        "hip_head_calibration": head_calibration,
        "trial_calibration": _trial_provenance(static_calibration, calibration, refit_rounds, head_calibration),
    }
    return MotionResult(
        skeleton=sk,
        rate=float(rate),
        first_frame=int(first_frame),
        root_translation=world_p[:, 0].copy(),
        local_rotations=quaternions,
        local_translations=local_t,
        world_positions=world_p,
        euler_deg=euler_deg,
        euler_singular=singular,
        joint_origin=joint_origin,
        hip_displacement=vector_norms(hip_vec),
        shoulder_displacement=vector_norms(shoulder_vec),
        marker_rms=marker_rms,
        bone_length_deviation=bone_dev,
        parameters=parameters,
    )


def calibrate_on_trial(
    positions: np.ndarray,
    labels: tuple[str, ...] | list[str],
    calibration: SkeletonCalibration,
    *,
    rounds: int = TRIAL_ROUNDS,
    max_frames: int = TRIAL_FRAMES,
    origin: np.ndarray | None = None,
    markerset: MarkerSet | None = None,
    capsule_pull: float = 0.0,
    prefer_clusters: bool = True,
    prior_samples: float = TRIAL_PRIOR_SAMPLES,
) -> SkeletonCalibration:
    """The static calibration refitted to one trial's own motion.

    positions ``(F, P, 3)`` metres, lab frame; labels ``(P,)``; origin ``(F, P)`` uint8
    or None, as for ``solve_motion``. On at most ``max_frames`` frames spread evenly over
    the trial, ``rounds`` times: solve the motion with the current calibration, then
    refit its constants (bone offsets, marker coordinates in their segments) by least
    squares to the measured markers with the solved rotations held
    (``fit_calibration``). This is a functional calibration: a joint centre
    settles where the trial's motion of the two segments about it best explains their
    markers, and a marker where it sat on the skin during this trial rather than during
    the static one. The sockets (hips, shoulders) keep the static trial's capsule
    points, so displacements stay measured from the rest pose, and the root's markers
    keep theirs, so the pelvis stays the reference the static trial measured. Only
    measured samples count (filled ones are dropped before the rounds). The bones stay
    constant over the trial. The rounds end after ``rounds`` or once the constants
    settle (``TRIAL_SETTLED``); the returned calibration records the last round in
    ``parameters["trial_fit"]``.
    """
    ms = markerset or load_markerset(calibration.skeleton.markerset)
    n_frames = positions.shape[0]
    frames = np.unique(np.linspace(0, n_frames - 1, min(n_frames, max_frames)).round().astype(np.int64))
    sub_positions = np.array(positions, dtype=np.float64)[frames]
    if origin is not None:
        # Measured samples alone: a filler's guesses never shape the skeleton, and the
        # calibration comes out the same whether or not a trial was gap-filled.
        sub_positions[np.asarray(origin)[frames] != ORIGIN_MEASURED] = np.nan
    raw, codes = select_markers(sub_positions, tuple(labels), calibration.marker_labels)
    weights = (codes == ORIGIN_MEASURED).astype(np.float64)
    index = {n: j for j, n in enumerate(calibration.skeleton.joint_names)}
    fixed = frozenset({0} | {index[name] for name in SOCKET_CHAINS if name in index})
    fixed_offsets = frozenset(index[j.name] for j in ms.joints if not j.trial_refit and j.name in index)
    static = calibration
    done = 0
    while done < rounds:
        done += 1
        result = solve_motion(
            sub_positions, labels, calibration, rate=1.0, markerset=ms,
            capsule_pull=capsule_pull, prefer_clusters=prefer_clusters, trial_rounds=0,
        )
        world_r = compose_rotations(quaternions_to_matrices(result.local_rotations), result.skeleton.parents)
        calibration = fit_calibration(
            calibration, np.asarray(result.world_positions), world_r, raw, weights, fixed=fixed,
            fixed_offsets=fixed_offsets, prior_samples=prior_samples,
        )
        fit = calibration.parameters["trial_fit"]
        if fit["samples"] == 0:
            # Nothing measured where the skeleton was solved: there is nothing to refit
            # from, and the record must not claim a refit happened.
            warnings.warn(
                "calibration on the trial skipped: no measured marker sample where the skeleton was solved",
                RuntimeWarning, stacklevel=2,
            )
            return static
        if fit["offset_change_max_m"] < TRIAL_SETTLED and fit["marker_change_max_m"] < TRIAL_SETTLED:
            break
    if done:
        calibration.parameters["trial_fit"].update(rounds=int(done), frames_of_trial=int(n_frames))
    return calibration


def lowpass_measured(
    markers: np.ndarray, codes: np.ndarray, rate: float, cutoff_hz: float | None
) -> np.ndarray:
    """Measured marker paths low-passed, ``(F, M, 3)`` metres (a new array).

    markers ``(F, M, 3)``, codes ``(F, M)`` uint8 origin codes; rate and cutoff_hz Hz.
    Each unbroken stretch of measured samples of a marker is filtered on its own
    (zero-phase 2nd-order Butterworth), so no gap, filled sample or missing sample
    leaks into it; stretches shorter than ``MIN_LOWPASS_RUN`` frames and every other
    sample are returned as given. None or 0, or a rate below ``MIN_RATE_PER_CUTOFF``
    times the cutoff, returns a copy unchanged.
    """
    out = np.array(markers, dtype=np.float64, copy=True)
    if not cutoff_hz or rate <= MIN_RATE_PER_CUTOFF * cutoff_hz or out.shape[0] < MIN_LOWPASS_RUN:
        return out
    # Imported here: scipy.signal takes half a second to import, and planning a
    # re-process (which imports this module for its version) should answer at once.
    from scipy.signal import butter, lfilter_zi

    b, a = butter(2, cutoff_hz / (0.5 * rate))
    # The filter's step-response state, once: scipy's filtfilt recomputes it per call,
    # two fifths of a call on a stretch of a few hundred frames.
    zi = lfilter_zi(b, a)
    pad = 3 * max(len(a), len(b))
    measured = (codes == ORIGIN_MEASURED) & finite_rows(out)
    whole = measured.all(axis=0)
    if whole.any():
        out[:, whole] = filtfilt_odd(b, a, zi, out[:, whole], pad)
    for m in np.flatnonzero(~whole & measured.any(axis=0)):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], measured[:, m].astype(np.int8), [0]])))
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            if stop - start >= MIN_LOWPASS_RUN:
                out[start:stop, m] = filtfilt_odd(b, a, zi, out[start:stop, m], min(pad, stop - start - 1))
    return out


def filtfilt_odd(b: np.ndarray, a: np.ndarray, zi: np.ndarray, x: np.ndarray, padlen: int) -> np.ndarray:
    """Zero-phase filtering of ``x`` ``(n, ...)`` along its first axis: what
    ``scipy.signal.filtfilt(b, a, x, axis=0, padlen=padlen)`` returns, bit for bit (odd
    extension of ``padlen`` samples at each end, the forward and backward passes
    started from ``zi`` = ``lfilter_zi(b, a)`` scaled by the first sample), with
    ``zi`` given rather than recomputed. ``0 < padlen < n``; a new array."""
    from scipy.signal import lfilter

    ext = np.concatenate((2 * x[:1] - x[padlen:0:-1], x, 2 * x[-1:] - x[-2:-(padlen + 2):-1]), axis=0)
    zi = zi.reshape((-1,) + (1,) * (x.ndim - 1))
    y, _ = lfilter(b, a, ext, axis=0, zi=zi * ext[:1])
    y, _ = lfilter(b, a, y[::-1], axis=0, zi=zi * y[-1:])
    return y[::-1][padlen:-padlen]


def _hinge_knees(
    calibration: SkeletonCalibration,
    markers: np.ndarray,
    weights: np.ndarray,
    pose_measured: np.ndarray,
    cluster_rot: np.ndarray,
    cluster_origin: np.ndarray,
) -> dict[str, dict[str, Any]]:
    """Pose each leg's thigh and shank clusters together through a hinged knee, in place.

    markers ``(F, M, 3)`` metres and weights ``(F, M)`` as ``track_clusters`` took them;
    pose_measured ``(F, J)``; cluster_rot ``(F, J, 3, 3)`` and cluster_origin ``(F, J, 3)``
    are overwritten for the thigh and shank in the frames where measured markers pose
    both. Why: a thigh cluster's markers sit near the knee and along the bone, so its
    skin motion turns the femoral head by a millimetre or more; a hinge lets the shank's
    markers fix the thigh's turn about every axis but the hinge's, independently of the
    thigh's own markers. The axis and the knee's reference rotation are fitted to the
    trial (``hinge_axis``); a knee whose relative rotation leaves that axis by more than
    ``HINGE_MAX_OFF_AXIS_DEG`` (RMS) is left free. Returns per knee what was measured:
    frames used, the axis (thigh frame), the flexion range and the off-axis RMS
    (degrees), and whether the hinge was applied.
    """
    sk = calibration.skeleton
    index = {n: j for j, n in enumerate(sk.joint_names)}
    out: dict[str, dict[str, Any]] = {}
    for _, knee_name, hip_name in HIP_CHAINS.values():
        if knee_name not in index or hip_name not in index:
            continue
        thigh, shank = index[hip_name], index[knee_name]
        upper = calibration.cluster_markers(thigh)
        lower = calibration.cluster_markers(shank)
        upper = upper[np.isfinite(calibration.marker_local[upper]).all(axis=1)]
        lower = lower[np.isfinite(calibration.marker_local[lower]).all(axis=1)]
        both = (
            pose_measured[:, thigh] & pose_measured[:, shank]
            & finite_rows(cluster_rot[:, thigh], 2) & finite_rows(cluster_rot[:, shank], 2)
        )
        frames = np.flatnonzero(both)
        record: dict[str, Any] = {"frames": len(frames), "applied": False}
        out[knee_name] = record
        if len(frames) < HINGE_MIN_FRAMES or len(upper) < 3 or len(lower) < 3:
            continue
        rot_t, rot_s = cluster_rot[frames, thigh], cluster_rot[frames, shank]
        axis, reference, angle, off_axis = hinge_axis(np.swapaxes(rot_t, 1, 2) @ rot_s)
        record.update(
            axis=[float(v) for v in axis], range_deg=float(np.degrees(np.ptp(angle))),
            off_axis_deg=float(np.degrees(off_axis)),
        )
        if np.degrees(off_axis) > HINGE_MAX_OFF_AXIS_DEG:
            continue
        rot, origin, angle = hinged_pair_fit(
            rot_t, cluster_origin[frames, thigh], angle,
            calibration.marker_local[upper], markers[np.ix_(frames, upper)], weights[np.ix_(frames, upper)],
            calibration.marker_local[lower], markers[np.ix_(frames, lower)], weights[np.ix_(frames, lower)],
            sk.offsets[shank], axis, reference,
        )
        cluster_rot[frames, thigh] = rot
        cluster_origin[frames, thigh] = origin
        turn = np.broadcast_to(axis, (len(frames), 3))
        cluster_rot[frames, shank] = rot @ (axis_angle_matrix(turn, angle) @ reference)
        cluster_origin[frames, shank] = origin + rot @ sk.offsets[shank]
        record["applied"] = True
    return out


def _head_at_capsule(
    calibration: SkeletonCalibration,
    pose_measured: np.ndarray,
    cluster_rot: np.ndarray,
    cluster_origin: np.ndarray,
) -> tuple[SkeletonCalibration, dict[str, dict[str, Any]]]:
    """Calibrate each femoral head in its thigh's frame on the trial's quiet frames.

    The static trial puts the head where the pelvis's capsule point is and the thigh
    cluster carries it there. Frames of the trial whose thigh cluster is posed by
    measured markers and hangs less than ``QUIET_ELEVATION_DEG`` from the pelvis's down
    axis make the same statement; the head's coordinates become the mean over the
    static trial's complete frames and these of the capsule point in the thigh frame
    (each frame counting once). The pelvis is posed by its cluster (``cluster_rot``
    ``(F, J, 3, 3)``, ``cluster_origin`` ``(F, J, 3)``), the thigh by its (hinged) cluster.
    Returns the calibration with the thigh's marker coordinates and the knee's offset
    moved by the head's change ``d`` (thigh frame; the knee and the markers stay where
    they were relative to each other, the thigh's length changes by at most ``|d|``),
    and per hip the change in metres and the frames used. ``cluster_origin`` of the
    thighs is moved in place to the recalibrated head.
    """
    sk = calibration.skeleton
    index = {n: j for j, n in enumerate(sk.joint_names)}
    static_frames = int(calibration.parameters.get("static_frames_complete", 0))
    offsets = np.array(sk.offsets, dtype=np.float64)
    marker_local = calibration.marker_local.copy()
    record: dict[str, dict[str, Any]] = {}
    pelvis_r, pelvis_t = cluster_rot[:, 0], cluster_origin[:, 0]
    for hip_name, (_, knee_name, _) in HIP_CHAINS.items():
        if hip_name not in index or knee_name not in index:
            continue
        hip, knee = index[hip_name], index[knee_name]
        if sk.parents[hip] != 0:
            continue
        thigh_r, head = cluster_rot[:, hip], cluster_origin[:, hip]
        ok = pose_measured[:, hip] & finite_rows(head) & finite_rows(pelvis_r, 2)
        ok &= finite_rows(pelvis_t)
        frames = np.flatnonzero(ok)
        if not len(frames):
            continue
        # The thigh's long axis (toward the knee) in the pelvis frame; 0 degrees hangs down.
        down = np.einsum("fji,fj->fi", pelvis_r[frames], thigh_r[frames] @ offsets[knee])
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = -down[:, 2] / vector_norms(down)
        quiet = frames[np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < QUIET_ELEVATION_DEG]
        record[hip_name] = {"quiet_frames": len(quiet), "static_frames": static_frames, "change_m": [0.0, 0.0, 0.0]}
        if not len(quiet):
            continue
        capsule = pelvis_t[quiet] + pelvis_r[quiet] @ offsets[hip]
        in_thigh = np.einsum("fji,fj->fi", thigh_r[quiet], capsule - head[quiet])
        change = in_thigh.sum(axis=0) / (len(quiet) + static_frames)
        members = calibration.cluster_markers(hip)
        marker_local[members] -= change
        offsets[knee] -= change
        cluster_origin[frames, hip] += thigh_r[frames] @ change
        record[hip_name]["change_m"] = [float(v) for v in change]
    if not any(np.any(r["change_m"]) for r in record.values()):
        return calibration, record
    skeleton = replace(sk, offsets=offsets, segment_lengths=np.linalg.norm(offsets, axis=1))
    return replace(calibration, skeleton=skeleton, marker_local=marker_local), record


def _trial_provenance(
    static: SkeletonCalibration,
    fitted: SkeletonCalibration,
    rounds: int,
    head_calibration: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """What the calibration on the trial derived, against the static calibration."""
    if rounds <= 0:
        if fitted is static:
            return {"rounds": 0}
        # Only the femoral heads moved: the result's markers are carried by this one.
        return {"rounds": 0, "hip_heads": head_calibration or {},
                "calibration": fitted.to_dict(algorithm_version=SKELETON_VERSION)}
    offsets = np.asarray(fitted.skeleton.offsets) - np.asarray(static.skeleton.offsets)
    markers = fitted.marker_local - static.marker_local
    return {
        **fitted.parameters.get("trial_fit", {}),
        "offset_change_m": {n: [float(v) for v in d]
                            for n, d in zip(fitted.skeleton.joint_names, offsets, strict=True)},
        "marker_change_rms_m": float(np.sqrt(np.nanmean(np.sum(markers**2, axis=1)))),
        "static_segment_lengths_m": [float(v) for v in static.skeleton.segment_lengths],
        # The refitted calibration itself: what predicts this result's markers
        # (``SkeletonCalibration.from_dict``), where the static one no longer does.
        "calibration": fitted.to_dict(algorithm_version=SKELETON_VERSION),
    }


def solve_capture(
    capture: Capture, calibration: SkeletonCalibration, *, capsule_pull: float = 0.0
) -> MotionResult:
    """``solve_motion`` on an ingested capture (its own origin codes and rate)."""
    return solve_motion(
        np.asarray(capture.positions),
        capture.labels,
        calibration,
        rate=capture.rate,
        origin=np.asarray(capture.origin),
        first_frame=capture.first_frame,
        capsule_pull=capsule_pull,
    )


def _marker_trust(markers: np.ndarray, codes: np.ndarray, from_measured: np.ndarray) -> np.ndarray:
    """``(F, M)`` weight of each completed marker sample in the fits: 1 measured or
    predicted from a cluster its measured markers pose (``from_measured``),
    ``FILLED_WEIGHT`` for a filled sample or a prediction that leaned on one, 0 missing."""
    trust = np.where((codes == ORIGIN_MEASURED) | from_measured, 1.0, FILLED_WEIGHT)
    return np.where(finite_rows(markers), trust, 0.0)


def _formula_trust(
    ms: MarkerSet, calibration: SkeletonCalibration, trust: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(F, J)`` trust of each joint's centre formula and of its segment's frame
    formula: the product of the trusts of the marker samples each reads (1 when it
    reads none), so every guess a formula takes in lowers its say further."""
    centre_deps, frame_deps = formula_dependencies(ms)
    label_index = {label: m for m, label in enumerate(calibration.marker_labels)}
    n_frames, n_joints = trust.shape[0], calibration.skeleton.n_joints

    def product_of(labels: set[str]) -> np.ndarray:
        idx = sorted(label_index[lab] for lab in labels if lab in label_index)
        if not idx:
            return np.ones(n_frames)
        # Floored so that many guesses never read as a missing sample (trust 0).
        product = trust[:, idx].prod(axis=1)
        return np.where(product > 0, np.maximum(product, np.finfo(np.float64).tiny), 0.0)

    centre = np.ones((n_frames, n_joints))
    frame = np.ones((n_frames, n_joints))
    for j, name in enumerate(calibration.skeleton.joint_names):
        centre[:, j] = product_of(centre_deps.get(name, set()))
        frame[:, j] = product_of(frame_deps.get(calibration.segments[j], set()))
    return centre, frame


def _marker_implied_centres(
    calibration: SkeletonCalibration,
    centres: np.ndarray,
    rotations: np.ndarray,
    markers: np.ndarray,
    centre_trust: np.ndarray,
    rotation_trust: np.ndarray,
    trust: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint centres ``(F, J, 3)`` averaged with where each segment's own markers put
    its joint, given the segment's measured rotation, and their trust ``(F, J)``.

    One vote per marker and one for the formula's centre, each with a trust (a
    marker's vote is no more trusted than the rotation that carries it). Only the most
    trusted votes count, equally: where any measurement places a joint, guesses do not
    move it at all, and they place it only where nothing better does. The trust
    returned is that of the votes counted.
    """
    out = centres.copy()
    out_trust = centre_trust.copy()
    for j in range(centres.shape[1]):
        members = calibration.cluster_markers(j)
        members = members[np.isfinite(calibration.marker_local[members]).all(axis=1)]
        if not len(members):
            continue
        carried = rows_times(calibration.marker_local[members], np.swapaxes(rotations[:, j], 1, 2))
        implied = markers[:, members] - carried
        votes = np.concatenate([centres[:, j : j + 1], implied], axis=1)
        weights = np.concatenate(
            [centre_trust[:, j : j + 1], np.minimum(trust[:, members], rotation_trust[:, j : j + 1])], axis=1
        )
        weights = np.where(finite_rows(votes), weights, 0.0)
        best = weights.max(axis=1)
        # Trusts are powers of FILLED_WEIGHT, so half the best separates the tiers.
        counted = (weights > 0) & (weights >= 0.5 * best[:, None])
        total = np.where(counted[..., None], votes, 0.0).sum(axis=1)
        count = counted.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, j] = np.where((count > 0)[:, None], total / count[:, None], np.nan)
        out_trust[:, j] = best
    return out, out_trust


def _segment_rotation(
    j: int,
    calibration: SkeletonCalibration,
    measured_r: np.ndarray,
    joint_p: np.ndarray,
    target_p: np.ndarray,
    markers: np.ndarray,
    children: list[int],
    sockets: set[int],
    exact_bones: bool,
    trust: np.ndarray,
    frame_trust: np.ndarray,
    centre_trust: np.ndarray,
) -> np.ndarray:
    """World rotation ``(F, 3, 3)`` of the segment joint ``j`` moves, its joint at
    ``joint_p`` ``(F, 3)`` already placed.

    A rotation-only least-squares fit about the joint of three kinds of vectors: the
    segment's measured frame axes (a prior, so the problem is always posed), its
    markers (static-trial coordinates against measured positions) and its child joints
    (calibrated offsets against their measured or solved centres, weighted most), each
    scaled by its trust ``(F,)`` / ``(F, M)`` / ``(F, J)``, so filled samples only
    settle what measurements leave free. Then,
    when the segment has exactly one bone, the smallest turn puts that child exactly on
    its wanted direction: only the bone length is imposed, the twist stays fitted.
    """
    sk = calibration.skeleton
    members = calibration.cluster_markers(j)
    members = members[np.isfinite(calibration.marker_local[members]).all(axis=1)]
    local = [np.eye(3) * FRAME_PRIOR_LENGTH]
    world = [np.swapaxes(measured_r, 1, 2) * FRAME_PRIOR_LENGTH]
    weights = [np.repeat(FRAME_PRIOR_WEIGHT * frame_trust[:, None], 3, axis=1)]
    if len(members):
        local.append(calibration.marker_local[members])
        world.append(markers[:, members] - joint_p[:, None, :])
        weights.append(trust[:, members])
    if children:
        local.append(sk.offsets[children])
        world.append(target_p[:, children] - joint_p[:, None, :])
        weights.append(CHILD_WEIGHT * centre_trust[:, children])
    rot = fit_rotation(np.concatenate(local), np.concatenate(world, axis=1), np.concatenate(weights, axis=1))
    if exact_bones:
        bones = [c for c in children if sk.segment_lengths[c] > MIN_BONE_LENGTH]
        if len(bones) == 1 and bones[0] not in sockets:
            rot = aim_segment(rot, sk.offsets[bones[0]], target_p[:, bones[0]] - joint_p)
    return rot


def _descendants(children: list[list[int]]) -> list[list[int]]:
    out: list[list[int]] = [[] for _ in children]
    for j in reversed(range(len(children))):
        for c in children[j]:
            out[j] += [c, *out[c]]
    return out


def _refine_subtrees(
    calibration: SkeletonCalibration,
    world_p: np.ndarray,
    world_r: np.ndarray,
    markers: np.ndarray,
    target_p: np.ndarray,
    children: list[list[int]],
    trust: np.ndarray,
    centre_trust: np.ndarray,
) -> None:
    """One sweep of block coordinate descent on the marker fit, in place.

    For each joint below the root, in tree order, the rotation about the joint that
    best carries every marker of its subtree (as the skeleton now predicts them) onto
    the measured ones (weighted by their trust ``(F, M)``), with its children's targets
    (by ``centre_trust`` ``(F, J)``) and its current rotation as weaker terms, is
    applied to the joint's segment and everything below it. Offsets (bone
    lengths) and socket translations are untouched.
    """
    below = _descendants(children)
    n_frames = world_p.shape[0]
    usable = np.isfinite(calibration.marker_local).all(axis=1)
    carried = predicted_markers(calibration, world_p, world_r)
    for j in range(1, len(children)):
        subtree = np.array([j, *below[j]])
        members = np.flatnonzero(np.isin(calibration.marker_joint, subtree) & usable)
        if not len(members):
            continue
        pivot = world_p[:, j].copy()
        rot = world_r[:, j]
        # Row vectors times R give coordinates in joint j's frame.
        local = [rows_times(carried[:, members] - pivot[:, None, :], rot)]
        world = [markers[:, members] - pivot[:, None, :]]
        weights = [trust[:, members]]
        kids = children[j]
        if kids:
            local.append(rows_times(world_p[:, kids] - pivot[:, None, :], rot))
            world.append(target_p[:, kids] - pivot[:, None, :])
            weights.append(CHILD_WEIGHT * centre_trust[:, kids])
        local.append(np.broadcast_to(np.eye(3) * FRAME_PRIOR_LENGTH, (n_frames, 3, 3)))
        world.append(np.swapaxes(rot, 1, 2) * FRAME_PRIOR_LENGTH)
        weights.append(np.full((n_frames, 3), FRAME_PRIOR_WEIGHT))
        new_r = fit_rotation(np.concatenate(local, axis=1), np.concatenate(world, axis=1),
                             np.concatenate(weights, axis=1))
        ok = finite_rows(new_r, 2) & finite_rows(rot, 2)
        safe_rot = np.where(ok[:, None, None], rot, np.eye(3))
        delta = np.where(ok[:, None, None], new_r @ np.swapaxes(safe_rot, 1, 2), np.eye(3))
        delta_t = np.swapaxes(delta, 1, 2)
        # R_new = delta @ R_old, i.e. the rows of R_new^T are the rows of R_old^T times delta^T.
        old_t = np.swapaxes(world_r[:, subtree], 2, 3).reshape(n_frames, -1, 3)
        world_r[:, subtree] = np.swapaxes(rows_times(old_t, delta_t).reshape(n_frames, len(subtree), 3, 3), 2, 3)
        lower = subtree[1:]
        if len(lower):
            world_p[:, lower] = pivot[:, None, :] + rows_times(world_p[:, lower] - pivot[:, None, :], delta_t)
        carried[:, members] = pivot[:, None, :] + rows_times(carried[:, members] - pivot[:, None, :], delta_t)


def _socket_vectors(
    chains: dict[str, tuple[str, str, str]],
    index: dict[str, int],
    world_p: np.ndarray,
    capsules: np.ndarray,
) -> np.ndarray:
    """``(F, 2, 3)`` solved socket joint minus its capsule point (left, right)."""
    out = np.full((world_p.shape[0], 2, 3), np.nan)
    for side, name in enumerate(chains):
        if name in index:
            out[:, side] = world_p[:, index[name]] - capsules[:, index[name]]
    return out


def predicted_markers(
    calibration: SkeletonCalibration, world_p: np.ndarray, world_r: np.ndarray
) -> np.ndarray:
    """Markers as the solved skeleton carries them, ``(F, M, 3)`` metres, lab frame:
    each marker's calibrated coordinates in its segment frame, turned by that segment
    and placed from its anchor joint's solved centre (the segment's own joint, or the
    child joint a girdle marker follows)."""
    out = np.full((world_p.shape[0], len(calibration.marker_joint), 3), np.nan)
    joint, anchor = calibration.marker_joint, calibration.marker_anchor
    for j, a in {(int(j), int(a)) for j, a in zip(joint, anchor, strict=True) if j >= 0}:
        members = np.flatnonzero((joint == j) & (anchor == a))
        carried = rows_times(calibration.marker_local[members], np.swapaxes(world_r[:, j], 1, 2))
        out[:, members] = world_p[:, a, None, :] + carried
    return out


def marker_reconstruction_rms(
    calibration: SkeletonCalibration,
    world_p: np.ndarray,
    world_r: np.ndarray,
    markers: np.ndarray,
    codes: np.ndarray,
) -> np.ndarray:
    """``(F,)`` metres: RMS distance between predicted and measured markers, over the
    samples coded measured (filled samples are not a measurement); NaN where none.

    The same figures as ``predicted_markers`` compared with ``markers`` at once, worked
    out one group of markers at a time so that no (F, M, 3) temporary is made.
    """
    err2 = np.full(markers.shape[:2], np.nan)
    joint, anchor = calibration.marker_joint, calibration.marker_anchor
    for j, a in {(int(j), int(a)) for j, a in zip(joint, anchor, strict=True) if j >= 0}:
        members = np.flatnonzero((joint == j) & (anchor == a))
        carried = rows_times(calibration.marker_local[members], np.swapaxes(world_r[:, j], 1, 2))
        carried += world_p[:, a, None, :]
        carried -= markers[:, members]
        err2[:, members] = squared_norms(carried)
    use = (codes == ORIGIN_MEASURED) & np.isfinite(err2)
    count = use.sum(axis=1)
    total = np.where(use, err2, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.sqrt(total / np.maximum(count, 1)), np.nan)


def bone_length_deviation(
    parents: np.ndarray, lengths: np.ndarray, world_p: np.ndarray, sockets: set[int]
) -> np.ndarray:
    """``(F,)`` metres: the largest ``| |p_j - p_parent| - length_j |`` over the bones
    (joints at a fixed distance from their parent; socket joints are excluded)."""
    bones = [j for j, p in enumerate(parents) if p >= 0 and j not in sockets]
    out = np.full(world_p.shape[0], np.nan)
    if not bones:
        return out
    idx = np.array(bones)
    solved = vector_norms(world_p[:, idx] - world_p[:, parents[idx]])
    dev = np.abs(solved - lengths[idx][None, :])
    finite = np.isfinite(dev)
    if finite.any():
        with np.errstate(invalid="ignore"):
            out = np.where(finite.any(axis=1), np.nanmax(np.where(finite, dev, np.nan), axis=1), np.nan)
    return out
