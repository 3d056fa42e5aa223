"""Ballet motion: key states, parameterised steps, enchainements and their realisation
as a smooth (C2) pose sequence.

Angles are degrees about the parent segment's rest axes (x forward, y left, z up):
hip flexion is a negative y rotation, abduction of the left leg a positive x rotation,
knee flexion a positive y rotation, plantar flexion a positive y rotation, trunk
flexion a positive y rotation. Setters take anatomical names and handle the signs and
the left/right mirror.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from synthetic.body import JOINT_INDEX, JOINTS, Body
from synthetic.hip import hip_displacement
from synthetic.kinematics import (
    PoseSequence,
    contact_landmarks,
    forward_kinematics,
    landmark_positions,
    translate,
)
from synthetic.smooth import interpolate_keys, smoothstep5

SIDES = ("l", "r")
SIDE_SIGN = {"l": 1.0, "r": -1.0}
SPINE_JOINTS = ("lumbosacral", "thoracolumbar", "midthoracic", "upperthoracic")
SPINE_SHARE = (0.3, 0.3, 0.25, 0.15)
N_JOINTS = len(JOINTS)
# Leg segment lengths at the reference height; only their ratio matters.
_REST = {j.name: np.asarray(j.rest_position) for j in JOINTS}
_THIGH = float(np.linalg.norm(_REST["knee_l"] - _REST["hip_l"]))
_SHANK = float(np.linalg.norm(_REST["ankle_l"] - _REST["knee_l"]))


@dataclass
class State:
    """One key state of the performer.

    ``angles`` ``(n_joints, 3)`` degrees; ``support`` (left, right) weights of the feet
    that carry the body (pinned to the floor); ``flat`` (left, right) how much each foot
    is held at its floor orientation; ``foot_turnout`` degrees of each planted foot away
    from the facing direction; ``foot_pitch`` degrees of plantar flexion of a planted
    foot (releve); ``flight`` metres above the floor (jumps).
    """

    angles: np.ndarray = field(default_factory=lambda: np.zeros((N_JOINTS, 3)))
    support: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5]))
    flat: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0]))
    foot_turnout: np.ndarray = field(default_factory=lambda: np.zeros(2))
    foot_pitch: np.ndarray = field(default_factory=lambda: np.zeros(2))
    flight: float = 0.0

    def copy(self) -> State:
        return replace(
            self,
            angles=self.angles.copy(),
            support=self.support.copy(),
            flat=self.flat.copy(),
            foot_turnout=self.foot_turnout.copy(),
            foot_pitch=self.foot_pitch.copy(),
        )

    def vector(self) -> np.ndarray:
        return np.concatenate(
            [self.angles.ravel(), self.support, self.flat, self.foot_turnout, self.foot_pitch, [self.flight]]
        )

    # ---- anatomical setters ------------------------------------------------------
    def set_hip(self, side: str, flexion: float = 0.0, abduction: float = 0.0, external: float = 0.0) -> State:
        s = SIDE_SIGN[side]
        self.angles[JOINT_INDEX[f"hip_{side}"]] = (s * abduction, -flexion, s * external)
        return self

    def bend_leg(self, side: str, knee: float, external: float = 0.0) -> State:
        """Bend the knee by ``knee`` degrees in the plane of the turned-out leg, with
        the thigh flexed in that plane just enough to keep the ankle under the hip, so
        planted feet do not slide."""
        s = SIDE_SIGN[side]
        k = np.radians(knee)
        thigh_flexion = np.degrees(np.arctan2(_SHANK * np.sin(k), _THIGH + _SHANK * np.cos(k)))
        in_plane = Rotation.from_euler("ZY", [s * external, -thigh_flexion], degrees=True)
        ay, ax, az = in_plane.as_euler("YXZ", degrees=True)
        self.angles[JOINT_INDEX[f"hip_{side}"]] = (ax, ay, az)
        return self.set_knee(side, knee)

    def set_knee(self, side: str, flexion: float) -> State:
        self.angles[JOINT_INDEX[f"knee_{side}"]] = (0.0, flexion, 0.0)
        return self

    def set_ankle(self, side: str, plantar: float, external: float = 0.0) -> State:
        self.angles[JOINT_INDEX[f"ankle_{side}"]] = (0.0, plantar, SIDE_SIGN[side] * external)
        return self

    def set_arm(
        self, side: str, flexion: float, abduction: float, elbow: float = 15.0, elevation: float = 0.0
    ) -> State:
        s = SIDE_SIGN[side]
        self.angles[JOINT_INDEX[f"sternoclavicular_{side}"]] = (s * elevation, 0.0, 0.0)
        self.angles[JOINT_INDEX[f"shoulder_{side}"]] = (s * abduction, -flexion, 0.0)
        self.angles[JOINT_INDEX[f"elbow_{side}"]] = (0.0, -elbow, 0.0)
        self.angles[JOINT_INDEX[f"wrist_{side}"]] = (0.0, -5.0, 0.0)
        return self

    def set_spine(self, flexion: float = 0.0, side_bend: float = 0.0, twist: float = 0.0) -> State:
        """Trunk flexion (+ forward), bend toward the left (+) and twist to the left (+),
        in degrees, spread over the four spine joints."""
        for name, share in zip(SPINE_JOINTS, SPINE_SHARE, strict=True):
            self.angles[JOINT_INDEX[name]] = (-side_bend * share, flexion * share, twist * share)
        return self

    def set_head(self, flexion: float = 0.0, twist: float = 0.0) -> State:
        self.angles[JOINT_INDEX["cervicothoracic"]] = (0.0, 0.4 * flexion, 0.4 * twist)
        self.angles[JOINT_INDEX["craniovertebral"]] = (0.0, 0.6 * flexion, 0.6 * twist)
        return self

    def set_pelvis(self, yaw: float | None = None, anterior_tilt: float = 0.0, hike_left: float = 0.0) -> State:
        root = self.angles[JOINT_INDEX["root"]]
        root[0], root[1] = hike_left, anterior_tilt
        if yaw is not None:
            root[2] = yaw
        return self

    def level_support_leg(self, side: str, external: float) -> State:
        """Keep the supporting thigh vertical whatever the pelvis tilt (root order ZXY,
        hip order YXZ: the hip's y and x angles undo the pelvis's y and x)."""
        root = self.angles[JOINT_INDEX["root"]]
        self.angles[JOINT_INDEX[f"hip_{side}"]] = (-root[0], -root[1], SIDE_SIGN[side] * external)
        return self

    def stand_on(self, side: str) -> State:
        self.support = np.array([1.0, 0.0]) if side == "l" else np.array([0.0, 1.0])
        return self

    def stand_on_both(self) -> State:
        self.support = np.array([0.5, 0.5])
        self.flat = np.array([1.0, 1.0])
        return self

    def free_foot(self, side: str) -> State:
        self.flat[SIDES.index(side)] = 0.0
        return self


# Turnout of a trained dancer: the hip gives most of it, the knee and foot the rest.
HIP_TURNOUT = 50.0
FOOT_TURNOUT = 75.0


def first_position(arms: str = "bras_bas") -> State:
    """Heels together, feet turned out, arms in the named position."""
    st = State()
    for side in SIDES:
        st.set_hip(side, external=HIP_TURNOUT)
        st.foot_turnout[SIDES.index(side)] = FOOT_TURNOUT
    set_arms(st, arms)
    return st


ARM_POSITIONS: dict[str, tuple[float, float, float]] = {
    # shoulder flexion, abduction, elbow flexion
    "bras_bas": (15.0, 12.0, 25.0),
    "first": (65.0, 20.0, 45.0),
    "second": (20.0, 80.0, 15.0),
    "fifth": (165.0, 20.0, 35.0),
    "out": (0.0, 80.0, 5.0),
}


def set_arms(st: State, position: str, side: str | None = None) -> State:
    flexion, abduction, elbow = ARM_POSITIONS[position]
    for s in SIDES if side is None else (side,):
        st.set_arm(s, flexion, abduction, elbow)
    return st


@dataclass
class Timeline:
    """Key states at times (s); the motion is a smoothstep blend between them."""

    times: list[float] = field(default_factory=list)
    states: list[State] = field(default_factory=list)
    labels: list[tuple[float, str]] = field(default_factory=list)
    spots: list[tuple[float, float]] = field(default_factory=list)

    @property
    def end(self) -> float:
        return self.times[-1] if self.times else 0.0

    @property
    def last(self) -> State:
        return self.states[-1]

    def key(self, after: float, state: State) -> None:
        self.times.append(self.end + after if self.times else 0.0)
        self.states.append(state.copy())

    def hold(self, seconds: float) -> None:
        self.key(seconds, self.last)


# ---------------------------------------------------------------- steps


def plie(tl: Timeline, depth_deg: float = 60.0, tempo: float = 1.0) -> None:
    """Knees bend over the turned-out feet, trunk upright; heels lift in a grand plie."""
    tl.labels.append((tl.end, f"plie {depth_deg:.0f}"))
    base = tl.last
    st = base.copy()
    for side in SIDES:
        st.bend_leg(side, depth_deg, HIP_TURNOUT)
    if depth_deg > 90.0:
        st.foot_pitch[:] = 0.25 * (depth_deg - 90.0)
    set_arms(st, "second")
    tl.key(1.6 * tempo, st)
    tl.hold(0.3 * tempo)
    tl.key(1.6 * tempo, base)


def tendu(tl: Timeline, side: str, direction: str = "seconde", tempo: float = 1.0) -> None:
    """The working foot slides out to a point on the floor and closes."""
    tl.labels.append((tl.end, f"tendu {direction} {side}"))
    base = tl.last
    other = "r" if side == "l" else "l"
    shift = base.copy().stand_on(other)
    tl.key(0.4 * tempo, shift)
    out = shift.copy().free_foot(side)
    angle = 27.0
    if direction == "devant":
        out.set_hip(side, flexion=angle, external=HIP_TURNOUT)
    elif direction == "derriere":
        out.set_hip(side, flexion=-angle, external=HIP_TURNOUT)
    else:
        out.set_hip(side, abduction=angle, external=HIP_TURNOUT)
    out.set_ankle(side, 55.0)
    tl.key(0.6 * tempo, out)
    tl.hold(0.25 * tempo)
    tl.key(0.6 * tempo, shift)
    tl.key(0.3 * tempo, base)


def developpe(
    tl: Timeline, side: str, direction: str = "seconde", angle_deg: float = 90.0, tempo: float = 1.0
) -> float:
    """The working leg unfolds through passe to ``angle_deg`` (thigh elevation from
    straight down, lab frame) devant or a la seconde, is held, and closes. Above 100
    degrees part of the elevation comes from pelvic tilt. Returns the time (s) at which
    the full extension is first reached."""
    tl.labels.append((tl.end, f"developpe {direction} {angle_deg:.0f} {side}"))
    base = tl.last
    other = "r" if side == "l" else "l"
    ext = HIP_TURNOUT + 10.0
    shift = base.copy().stand_on(other)
    set_arms(shift, "second")
    tl.key(0.5 * tempo, shift)
    passe = shift.copy().free_foot(side)
    if direction == "devant":
        passe.set_hip(side, flexion=60.0, external=ext)
    else:
        passe.set_hip(side, flexion=35.0, abduction=45.0, external=ext)
    passe.set_knee(side, 125.0)
    passe.set_ankle(side, 50.0)
    tl.key(0.9 * tempo, passe)
    tilt = 0.35 * max(0.0, angle_deg - 100.0)
    full = passe.copy()
    if direction == "devant":
        full.set_pelvis(anterior_tilt=-tilt)
        full.set_hip(side, flexion=angle_deg - tilt, external=ext)
    else:
        full.set_pelvis(hike_left=SIDE_SIGN[side] * tilt)
        full.set_hip(side, abduction=angle_deg - tilt, external=ext)
    full.level_support_leg(other, HIP_TURNOUT)
    full.set_knee(side, 0.0)
    # The trunk takes back most of the pelvic tilt, leaning a little away from the leg.
    if direction == "devant":
        full.set_spine(flexion=0.7 * tilt)
    else:
        full.set_spine(side_bend=SIDE_SIGN[side] * 0.7 * tilt)
    reached = tl.end + 1.2 * tempo
    tl.key(1.2 * tempo, full)
    tl.hold(1.0 * tempo)
    tl.key(1.2 * tempo, shift)
    tl.key(0.4 * tempo, base)
    return reached


def arabesque(tl: Timeline, side: str, tempo: float = 1.0) -> None:
    """Standing leg straight, working leg extended behind, back arched, arms reaching."""
    tl.labels.append((tl.end, f"arabesque {side}"))
    base = tl.last
    other = "r" if side == "l" else "l"
    shift = base.copy().stand_on(other)
    tl.key(0.5 * tempo, shift)
    pose = shift.copy().free_foot(side)
    pose.set_pelvis(anterior_tilt=30.0)
    pose.level_support_leg(other, HIP_TURNOUT)
    pose.set_hip(side, flexion=-55.0, external=35.0)
    pose.set_knee(side, 0.0)
    pose.set_ankle(side, 60.0)
    pose.set_spine(flexion=-35.0)
    pose.set_head(flexion=-10.0)
    pose.set_arm(other, 95.0, 15.0, 10.0)
    pose.set_arm(side, 10.0, 85.0, 10.0)
    tl.key(1.4 * tempo, pose)
    tl.hold(1.2 * tempo)
    tl.key(1.3 * tempo, shift)
    tl.key(0.4 * tempo, base)


def port_de_bras(tl: Timeline, depth_deg: float = 50.0, tempo: float = 1.0) -> None:
    """Arms through first and fifth while the trunk bends forward, back and sideways
    and twists."""
    tl.labels.append((tl.end, "port de bras"))
    base = tl.last
    st = set_arms(base.copy(), "first")
    tl.key(0.8 * tempo, st)
    fwd = set_arms(st.copy(), "fifth").set_spine(flexion=depth_deg).set_head(flexion=15.0)
    fwd.set_pelvis(anterior_tilt=0.4 * depth_deg)
    for side in SIDES:
        fwd.angles[JOINT_INDEX[f"hip_{side}"], 1] -= 0.4 * depth_deg
    tl.key(1.4 * tempo, fwd)
    back = set_arms(base.copy(), "fifth").set_spine(flexion=-0.6 * depth_deg).set_head(flexion=-15.0)
    tl.key(1.6 * tempo, back)
    side_b = set_arms(base.copy(), "fifth").set_spine(side_bend=0.5 * depth_deg, twist=0.4 * depth_deg)
    set_arms(side_b, "second", "r")
    tl.key(1.2 * tempo, side_b)
    tl.key(1.0 * tempo, set_arms(base.copy(), "second"))
    tl.key(0.8 * tempo, base)


def releve(tl: Timeline, plantar_deg: float = 75.0, tempo: float = 1.0) -> None:
    """Rise onto demi-pointe on both feet, arms in fifth."""
    tl.labels.append((tl.end, f"releve {plantar_deg:.0f}"))
    base = tl.last
    up = set_arms(base.copy(), "fifth")
    up.foot_pitch[:] = plantar_deg
    tl.key(0.9 * tempo, up)
    tl.hold(0.8 * tempo)
    tl.key(0.9 * tempo, base)


def pirouette(tl: Timeline, side: str, turns: int = 1, tempo: float = 1.0) -> None:
    """Prepare in demi-plie, turn ``turns`` times en dehors on one leg in releve with the
    other in passe and arms in first, spotting with the head, and close.

    The weight moves between the feet only while both are flat on the floor, so the
    pinned contact never drags the supporting foot through the floor."""
    tl.labels.append((tl.end, f"pirouette {side}"))
    base = tl.last
    other = "r" if side == "l" else "l"
    plie_state = base.copy()
    for s in SIDES:
        plie_state.bend_leg(s, 40.0, HIP_TURNOUT)
    set_arms(plie_state, "first")
    tl.key(0.6 * tempo, plie_state)
    tl.key(0.2 * tempo, plie_state.copy().stand_on(other))
    up = base.copy().stand_on(other).free_foot(side)
    set_arms(up, "first")
    up.set_hip(side, flexion=35.0, abduction=45.0, external=HIP_TURNOUT + 10.0)
    up.set_knee(side, 125.0).set_ankle(side, 50.0)
    up.foot_pitch[SIDES.index(other)] = 75.0
    tl.key(0.3 * tempo, up)
    yaw = float(up.angles[JOINT_INDEX["root"], 2]) + SIDE_SIGN[side] * 360.0 * turns
    turned = up.copy().set_pelvis(yaw=yaw)
    start = tl.end
    tl.key(0.8 * turns * tempo, turned)
    tl.spots.append((start, tl.end))
    closed = base.copy().stand_on(other).set_pelvis(yaw=yaw)
    set_arms(closed, "first")
    closed.foot_pitch[SIDES.index(other)] = 75.0
    tl.key(0.3 * tempo, closed)
    lowered = closed.copy()
    lowered.foot_pitch[:] = 0.0
    tl.key(0.3 * tempo, lowered)
    tl.key(0.3 * tempo, base.copy().set_pelvis(yaw=yaw))


def saute(tl: Timeline, height: float = 0.12, tempo: float = 1.0) -> None:
    """A small jump from demi-plie: legs straight and turned out, feet pointed."""
    tl.labels.append((tl.end, "saute"))
    base = tl.last
    plie_state = base.copy()
    for s in SIDES:
        plie_state.bend_leg(s, 55.0, HIP_TURNOUT)
    tl.key(0.6 * tempo, plie_state)
    air = base.copy()
    air.flat[:] = 0.0
    for s in SIDES:
        air.set_ankle(s, 60.0)
    air.flight = height
    tl.key(0.16, air)
    tl.key(0.16, plie_state)
    tl.key(0.7 * tempo, base)


STEPS = ("plie", "tendu", "developpe", "port_de_bras", "arabesque", "releve", "pirouette", "saute")


def enchainement(rng: np.random.Generator, seconds: float, first_step: int = 0) -> Timeline:
    """A linked sequence of steps from first position, about ``seconds`` long."""
    tl = Timeline()
    tl.key(0.0, first_position())
    tl.hold(0.5)
    k = first_step
    while tl.end < seconds - 2.0:
        step = STEPS[k % len(STEPS)]
        side = SIDES[int(rng.integers(2))]
        tempo = float(rng.uniform(0.85, 1.15))
        if step == "plie":
            plie(tl, float(rng.choice([60.0, 130.0])), tempo)
        elif step == "tendu":
            tendu(tl, side, str(rng.choice(["devant", "seconde", "derriere"])), tempo)
        elif step == "developpe":
            developpe(tl, side, str(rng.choice(["devant", "seconde"])), float(rng.uniform(90.0, 180.0)), tempo)
        elif step == "port_de_bras":
            port_de_bras(tl, float(rng.uniform(40.0, 60.0)), tempo)
        elif step == "arabesque":
            arabesque(tl, side, tempo)
        elif step == "releve":
            releve(tl, float(rng.uniform(60.0, 85.0)), tempo)
        elif step == "pirouette":
            pirouette(tl, side, 1, tempo)
        else:
            saute(tl, float(rng.uniform(0.08, 0.15)), tempo)
        tl.hold(0.3)
        k += 1
    tl.hold(max(0.5, seconds - tl.end))
    return tl


def static_pose() -> Timeline:
    """Neutral stance, feet parallel under the hips, arms out to the sides."""
    tl = Timeline()
    st = State()
    set_arms(st, "out")
    tl.key(0.0, st)
    tl.labels.append((0.0, "static"))
    return tl


# ---------------------------------------------------------------- realisation


def _spotting(times: np.ndarray, yaw: np.ndarray, spots: list[tuple[float, float]]) -> np.ndarray:
    """Head-and-neck twist (degrees, + left) that keeps the eyes on a front point while
    the body turns, then whips round: ``(n_frames,)``."""
    twist = np.zeros_like(times)
    for start, end in spots:
        inside = (times >= start) & (times <= end)
        if not inside.any():
            continue
        y0 = yaw[np.argmax(inside)]
        turned = yaw[inside] - y0
        sign = np.sign(turned[-1]) or 1.0
        rel = np.abs(turned)
        whip = 360.0 * smoothstep5((rel - 60.0) / 240.0)
        twist[inside] = -sign * (rel - whip)
    return twist


@dataclass(frozen=True)
class Realised:
    """A trial's truth before markers: sample times (s), the pose, the keyed joint
    angles ``(n_frames, n_joints, 3)`` degrees (the ankles of planted feet differ: their
    true local rotations are in ``pose.local_rotations``) and the step labels with
    their start times."""

    times: np.ndarray
    pose: PoseSequence
    angles_deg: np.ndarray
    labels: list[tuple[float, str]]


def realise(
    body: Body,
    tl: Timeline,
    rate: float,
    duration: float | None = None,
    max_hip_displacement: tuple[float, float] = (0.004, 0.004),
    sway: tuple[float, float] = (0.0, 0.0),
) -> Realised:
    """Sample the timeline at ``rate`` Hz and pose the body.

    Supporting feet are pinned: the body is translated so the support-weighted contact
    landmarks (balls of the feet) stay where they were in the first frame, lifted by
    ``flight`` in jumps; the first frame stands on the floor because every step starts
    from a flat-footed position. ``sway`` is an amplitude (degrees) and frequency (Hz)
    of a slow postural sway of the pelvis (static trials).
    """
    end = tl.end if duration is None else duration
    n_frames = max(2, round(end * rate))
    times = np.arange(n_frames) / rate
    values = interpolate_keys(times, np.asarray(tl.times), np.stack([s.vector() for s in tl.states]))
    k = N_JOINTS * 3
    angles = values[:, :k].reshape(n_frames, N_JOINTS, 3)
    support = values[:, k : k + 2]
    flat = values[:, k + 2 : k + 4]
    turnout = values[:, k + 4 : k + 6]
    pitch = values[:, k + 6 : k + 8]
    flight = values[:, k + 8]

    root = JOINT_INDEX["root"]
    if sway[0] > 0.0:
        phase = 2.0 * np.pi * sway[1] * times
        angles[:, root, 0] += sway[0] * np.sin(phase)
        angles[:, root, 1] += 0.7 * sway[0] * np.sin(1.3 * phase + 1.0)
    twist = _spotting(times, angles[:, root, 2], tl.spots)
    angles[:, JOINT_INDEX["cervicothoracic"], 2] += 0.4 * twist
    angles[:, JOINT_INDEX["craniovertebral"], 2] += 0.6 * twist

    hips = np.stack(
        [
            hip_displacement(angles[:, JOINT_INDEX[f"hip_{s}"]], "YXZ", int(SIDE_SIGN[s]), max_hip_displacement[i])
            for i, s in enumerate(SIDES)
        ],
        axis=1,
    )
    yaw = angles[:, root, 2]
    targets = {}
    for i, s in enumerate(SIDES):
        euler = np.stack([yaw + SIDE_SIGN[s] * turnout[:, i], pitch[:, i]], axis=1)
        targets[s] = (Rotation.from_euler("ZY", euler, degrees=True), flat[:, i])
    rest_root = body.joint_rest_positions()[root]
    pose = forward_kinematics(body, angles, np.tile(rest_root, (n_frames, 1)), hips, targets)

    contacts = landmark_positions(body, pose, list(contact_landmarks()))
    weights = support / support.sum(axis=1, keepdims=True)
    anchors = contacts[0]
    contact = np.einsum("nf,nfc->nc", weights, contacts)
    anchor = weights @ anchors
    shift = anchor - contact
    shift[:, 2] += flight
    pose = translate(pose, shift)
    return Realised(times=times, pose=pose, angles_deg=angles, labels=list(tl.labels))
