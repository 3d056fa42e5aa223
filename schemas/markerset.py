"""Marker-set definitions: markers, the segment each rides on, joint centres, segment
frames and the joint hierarchy, as data in ``schemas/markersets/<name>.yaml``.

Expressions
    A point is written as an expression, evaluated per frame:

    - ``LKNE``: a marker label, or a joint name (the joint's own centre expression);
    - ``{midpoint: [a, b]}``: the midpoint of two points;
    - ``{mean: [a, b, ...]}``: the mean of two or more points;
    - ``{weighted: [[a, w_a], [b, w_b], ...]}``: an affine combination, weights sum to 1;
    - ``{in_frame: SEGMENT, offset: [x, y, z], at: p, scale: [a, b]}``: a point fixed
      in a segment frame: ``base + R @ (offset * s)``, where ``base`` is the point ``at``
      (default: the frame's origin) and ``s = |a - b|`` when ``scale``
      is given (the offset is then a ratio of that distance) and 1 otherwise (the
      offset is in metres). Used for sets without medial markers and for joints that
      sit inside the body (hip, spine).

    The paper's knee is ``{midpoint: [{midpoint: [LKNE, LKNM]}, LKNF]}``.
Segment frames
    ``origin`` is a point expression. ``primary`` gives the direction of one axis
    exactly: ``{axis: z, from: p, to: q}`` (unit vector from p to q) or
    ``{axis: y, along: [SEGMENT, y]}`` (another segment's axis). ``secondary`` gives a
    second axis the same way; it is made orthogonal to the primary (Gram-Schmidt) and
    the third axis completes a right-handed frame. Frames are built to be close to
    x forward, y left, z up when the performer stands at rest facing +x (within about
    30 degrees where the markers do not allow better; the skeleton stage takes the
    rest orientation from the static trial). A segment's origin is usually the joint
    that moves it; where that joint is itself fixed in the segment (sparse sets), the
    origin is a marker point instead.
Markers
    ``label``, ``segment`` (the segment whose frame turns the marker) and, for a marker
    on the shoulder girdle, ``follows``: the child joint whose centre carries it.
Calibration on the trial
    ``trial_calibration: true`` asks the motion stage to refit the static calibration's
    bones and marker coordinates to each trial's own motion (``tasks.ik.calibrate_on_trial``);
    a joint with ``trial_refit: false`` keeps its static offset from its parent in that refit.
Joints
    ``name``, ``parent`` (None for the root), ``segment`` (the segment the joint
    moves), ``rotation_order`` (scipy's intrinsic sequence, upper case, e.g. ``YXZ``:
    the order of the Euler angles e1, e2, e3 at the export edges) and ``centre``.

Units are metres; positions are in the lab frame. ``evaluate_markerset`` is the
reference evaluation of these formulas (numpy in, numpy out).
"""

from __future__ import annotations

import hashlib
from functools import cache
from importlib import resources
from typing import Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

MARKERSET_SCHEMA_VERSION = 1


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Midpoint(_Strict):
    midpoint: list[Expr] = Field(min_length=2, max_length=2)


class Mean(_Strict):
    mean: list[Expr] = Field(min_length=2)


class Weighted(_Strict):
    weighted: list[tuple[Expr, float]] = Field(min_length=2)

    @field_validator("weighted")
    @classmethod
    def _weights_sum_to_one(cls, terms: list[tuple[Expr, float]]) -> list[tuple[Expr, float]]:
        total = sum(w for _, w in terms)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"weights must sum to 1, got {total}")
        return terms


class InFrame(_Strict):
    in_frame: str
    offset: tuple[float, float, float]
    at: Expr | None = None
    scale: tuple[Expr, Expr] | None = None


Expr = Union[str, Midpoint, Mean, Weighted, InFrame]  # noqa: UP007 (recursive alias)

Midpoint.model_rebuild()
Mean.model_rebuild()
Weighted.model_rebuild()
InFrame.model_rebuild()

AxisName = Literal["x", "y", "z"]


class AxisDef(_Strict):
    """One axis direction: from one point to another, or along another frame's axis."""

    axis: AxisName
    from_: Expr | None = Field(default=None, alias="from")
    to: Expr | None = None
    along: tuple[str, AxisName] | None = None

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @model_validator(mode="after")
    def _one_way(self) -> AxisDef:
        by_points = self.from_ is not None and self.to is not None
        if by_points == (self.along is not None):
            raise ValueError("give either from and to, or along")
        return self


class SegmentFrame(_Strict):
    origin: Expr
    primary: AxisDef
    secondary: AxisDef

    @model_validator(mode="after")
    def _distinct_axes(self) -> SegmentFrame:
        if self.primary.axis == self.secondary.axis:
            raise ValueError("primary and secondary must name different axes")
        return self


class MarkerDef(_Strict):
    """A marker and the segment it rides on. ``follows`` names a joint whose centre
    carries the marker while ``segment`` turns it: an acromion marker sits on the
    shoulder girdle, which moves with the shoulder but not with the upper arm's turns."""

    label: str
    segment: str
    description: str = ""
    follows: str | None = None


class JointDef(_Strict):
    name: str
    parent: str | None
    segment: str
    rotation_order: str
    centre: Expr
    # False: calibration on the trial keeps this joint's offset from its parent at the
    # static value (its segment's marker coordinates are still refitted).
    trial_refit: bool = True

    @field_validator("rotation_order")
    @classmethod
    def _valid_order(cls, order: str) -> str:
        if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
            raise ValueError(f"rotation_order must be a permutation of XYZ, got {order!r}")
        return order


class MarkerSet(_Strict):
    """One marker set. See the module docstring for the formula language."""

    name: str
    schema_version: int
    description: str
    markers: list[MarkerDef]
    segments: dict[str, SegmentFrame]
    joints: list[JointDef]
    # Whether the motion stage refits the static calibration to each trial by default:
    # for sets whose joint centres are nominal offsets from lateral markers and whose
    # limb segments carry a second (wand) marker that lets the trial's motion refit them.
    trial_calibration: bool = False

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(m.label for m in self.markers)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def joint(self, name: str) -> JointDef:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    @model_validator(mode="after")
    def _consistent(self) -> MarkerSet:
        labels = [m.label for m in self.markers]
        if len(set(labels)) != len(labels):
            raise ValueError("marker labels must be unique")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise ValueError("joint names must be unique")
        if set(labels) & set(names):
            raise ValueError("a joint may not share a name with a marker")
        roots = [j.name for j in self.joints if j.parent is None]
        if len(roots) != 1:
            raise ValueError(f"exactly one root joint expected, got {roots}")
        for j in self.joints:
            if j.parent is not None and j.parent not in names:
                raise ValueError(f"joint {j.name}: unknown parent {j.parent}")
            if j.segment not in self.segments:
                raise ValueError(f"joint {j.name}: segment {j.segment} has no frame")
        driven = [j.segment for j in self.joints]
        if len(set(driven)) != len(driven):
            raise ValueError("each segment is moved by exactly one joint")
        for m in self.markers:
            if m.segment not in self.segments:
                raise ValueError(f"marker {m.label}: unknown segment {m.segment}")
            if m.follows is not None:
                mover = {j.segment: j.name for j in self.joints}.get(m.segment)
                follows = next((j for j in self.joints if j.name == m.follows), None)
                # The marker's joint must hang from the joint that turns it, so that one
                # pass from the root poses both before the marker is predicted.
                if follows is None or follows.parent != mover:
                    raise ValueError(f"marker {m.label}: follows {m.follows!r}, not a child joint of {mover}")
        points = set(labels) | set(names)
        for owner, expr in self._expressions():
            for ref in _point_refs(expr):
                if ref not in points:
                    raise ValueError(f"{owner}: unknown point {ref!r}")
            for seg in _frame_refs(expr):
                if seg not in self.segments:
                    raise ValueError(f"{owner}: unknown segment {seg!r}")
        _check_acyclic(self)
        return self

    def _expressions(self) -> list[tuple[str, Expr]]:
        out: list[tuple[str, Expr]] = [(f"joint {j.name}", j.centre) for j in self.joints]
        for seg, frame in self.segments.items():
            out.append((f"segment {seg}", frame.origin))
            for ax in (frame.primary, frame.secondary):
                if ax.along is not None:
                    out.append((f"segment {seg}", InFrame(in_frame=ax.along[0], offset=(0, 0, 0))))
                else:
                    out.extend([(f"segment {seg}", ax.from_), (f"segment {seg}", ax.to)])
        return out


def _children(expr: Expr) -> list[Expr]:
    if isinstance(expr, Midpoint):
        return list(expr.midpoint)
    if isinstance(expr, Mean):
        return list(expr.mean)
    if isinstance(expr, Weighted):
        return [e for e, _ in expr.weighted]
    if isinstance(expr, InFrame):
        out = list(expr.scale) if expr.scale is not None else []
        return out + ([expr.at] if expr.at is not None else [])
    return []


def _point_refs(expr: Expr) -> set[str]:
    if isinstance(expr, str):
        return {expr}
    refs: set[str] = set()
    for child in _children(expr):
        refs |= _point_refs(child)
    return refs


def _frame_refs(expr: Expr) -> set[str]:
    refs = {expr.in_frame} if isinstance(expr, InFrame) else set()
    for child in _children(expr):
        refs |= _frame_refs(child)
    return refs


def _dependencies(ms: MarkerSet) -> dict[str, set[str]]:
    """Graph over ``joint:<name>`` and ``segment:<name>`` nodes."""
    joint_names = set(ms.joint_names)

    def deps_of(exprs: list[Expr]) -> set[str]:
        out: set[str] = set()
        for e in exprs:
            out |= {f"joint:{r}" for r in _point_refs(e) if r in joint_names}
            out |= {f"segment:{s}" for s in _frame_refs(e)}
        return out

    graph = {f"joint:{j.name}": deps_of([j.centre]) for j in ms.joints}
    for seg, frame in ms.segments.items():
        exprs: list[Expr] = [frame.origin]
        extra: set[str] = set()
        for ax in (frame.primary, frame.secondary):
            if ax.along is not None:
                extra.add(f"segment:{ax.along[0]}")
            else:
                exprs += [ax.from_, ax.to]
        graph[f"segment:{seg}"] = deps_of(exprs) | extra
    return graph


def _check_acyclic(ms: MarkerSet) -> None:
    graph = _dependencies(ms)
    state: dict[str, int] = {}

    def visit(node: str, trail: tuple[str, ...]) -> None:
        if state.get(node) == 2:
            return
        if state.get(node) == 1:
            raise ValueError("circular definition: " + " -> ".join((*trail, node)))
        state[node] = 1
        for dep in sorted(graph[node]):
            visit(dep, (*trail, node))
        state[node] = 2

    for node in sorted(graph):
        visit(node, ())


# ---------------------------------------------------------------- loading


def available_markersets() -> tuple[str, ...]:
    """Names of the marker sets shipped with the package, sorted."""
    folder = resources.files("schemas") / "markersets"
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")))


def markerset_text(name: str) -> str:
    """The YAML text of a shipped marker set (what its hash is taken over)."""
    if name not in available_markersets():
        raise KeyError(f"unknown marker set {name!r}; known: {available_markersets()}")
    return (resources.files("schemas") / "markersets" / f"{name}.yaml").read_text("utf-8")


def markerset_sha256(name: str) -> str:
    """sha256 of the definition file, for provenance."""
    return hashlib.sha256(markerset_text(name).encode("utf-8")).hexdigest()


@cache
def load_markerset(name: str) -> MarkerSet:
    """Load and validate ``schemas/markersets/<name>.yaml``."""
    ms = MarkerSet.model_validate(yaml.safe_load(markerset_text(name)))
    if ms.name != name:
        raise ValueError(f"{name}.yaml declares name {ms.name!r}")
    return ms


# ---------------------------------------------------------------- evaluation


_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


class _Evaluator:
    def __init__(self, ms: MarkerSet, points: dict[str, np.ndarray]) -> None:
        self.ms = ms
        self.points = points
        self.joints: dict[str, np.ndarray] = {}
        self.frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.joint_defs = {j.name: j for j in ms.joints}

    def point(self, expr: Expr) -> np.ndarray:
        if isinstance(expr, str):
            if expr in self.joint_defs:
                if expr not in self.joints:
                    self.joints[expr] = self.point(self.joint_defs[expr].centre)
                return self.joints[expr]
            return np.asarray(self.points[expr], dtype=np.float64)
        if isinstance(expr, Midpoint):
            return 0.5 * (self.point(expr.midpoint[0]) + self.point(expr.midpoint[1]))
        if isinstance(expr, Mean):
            return sum(self.point(e) for e in expr.mean) / len(expr.mean)
        if isinstance(expr, Weighted):
            return sum(w * self.point(e) for e, w in expr.weighted)
        origin, rotation = self.frame(expr.in_frame)
        offset = np.asarray(expr.offset, dtype=np.float64)
        scaled = offset[None, :] * np.ones((origin.shape[0], 1))
        if expr.scale is not None:
            dist = np.linalg.norm(self.point(expr.scale[0]) - self.point(expr.scale[1]), axis=-1)
            scaled = scaled * dist[:, None]
        base = origin if expr.at is None else self.point(expr.at)
        return base + np.einsum("nij,nj->ni", rotation, scaled)

    def direction(self, ax: AxisDef) -> np.ndarray:
        if ax.along is not None:
            _, rotation = self.frame(ax.along[0])
            return rotation[:, :, _AXIS_INDEX[ax.along[1]]]
        return _unit(self.point(ax.to) - self.point(ax.from_))

    def frame(self, segment: str) -> tuple[np.ndarray, np.ndarray]:
        if segment not in self.frames:
            fd = self.ms.segments[segment]
            origin = self.point(fd.origin)
            first = self.direction(fd.primary)
            second = self.direction(fd.secondary)
            second = _unit(second - np.sum(second * first, axis=-1, keepdims=True) * first)
            i, j = _AXIS_INDEX[fd.primary.axis], _AXIS_INDEX[fd.secondary.axis]
            k = 3 - i - j
            third = np.cross(first, second)
            # (i, j, k) cyclic means e_i x e_j = e_k; otherwise it is -e_k.
            if (j - i) % 3 != 1:
                third = -third
            rotation = np.empty((*origin.shape, 3))
            rotation[:, :, i], rotation[:, :, j], rotation[:, :, k] = first, second, third
            self.frames[segment] = (origin, rotation)
        return self.frames[segment]


def evaluate_markerset(
    ms: MarkerSet, points: dict[str, np.ndarray]
) -> tuple[dict[str, np.ndarray], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Joint centres and segment frames from marker positions, by the set's formulas.

    ``points`` maps each marker label to ``(n_frames, 3)`` metres, lab frame (NaN
    propagates). Returns ``(joint_centres, frames)``: joint name -> ``(n_frames, 3)``
    metres, and segment name -> ``(origin (n_frames, 3), rotation (n_frames, 3, 3))``
    whose columns are the segment's x, y, z axes in the lab frame.
    """
    ev = _Evaluator(ms, points)
    for seg in ms.segments:
        ev.frame(seg)
    centres = {j.name: ev.point(j.name) for j in ms.joints}
    return centres, dict(ev.frames)


def evaluate_expression(ms: MarkerSet, points: dict[str, np.ndarray], expr: Expr) -> np.ndarray:
    """One point expression of ``ms``, ``(n_frames, 3)`` metres, lab frame."""
    return _Evaluator(ms, points).point(expr)
