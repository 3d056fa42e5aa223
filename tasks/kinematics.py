"""Rotations for forward kinematics: rigid fits, bone aiming, relative rotations and
Euler angles.

Conventions: rotation matrices ``(..., 3, 3)`` map a segment's local coordinates to the
lab (columns are the segment's x, y, z axes in the lab frame); quaternions are
scalar-last ``(x, y, z, w)``; angles are right-handed (counter-clockwise positive seen
from the positive axis) unless a function says it follows the paper's left-handed,
clockwise-positive convention. An Euler order is scipy's intrinsic upper-case sequence:
``"YXZ"`` means ``R = R_Y(e1) @ R_X(e2) @ R_Z(e3)``. NaN in gives NaN out, frame by
frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

ALGORITHM_VERSION = "1.0.0"

# A frame is flagged singular when the middle Euler angle is this close to +-90 degrees.
SINGULAR_MARGIN_DEG = 5.0
# Largest element change of the polar Newton step at which nearest_rotation stops.
NEWTON_STOP = 1e-8

_AXIS = {"X": 0, "Y": 1, "Z": 2}



def finite_rows(values: np.ndarray, axes: int = 1) -> np.ndarray:
    """``np.isfinite(values).all(...)`` over the last ``axes`` axes, the same booleans.

    Computed one slice of those axes at a time: numpy's reduction over a short trailing
    axis (a point's three coordinates, a matrix's nine entries) costs several times the
    whole-array operations, and the solve asks this of every (F, ...) array it uses.
    """
    values = np.asarray(values)
    lead = values.shape[: values.ndim - axes]
    flat = values.reshape(*lead, int(np.prod(values.shape[values.ndim - axes :], dtype=np.int64)))
    if flat.shape[-1] == 0:
        return np.ones(lead, dtype=bool)
    out = np.isfinite(flat[..., 0])
    for k in range(1, flat.shape[-1]):
        out &= np.isfinite(flat[..., k])
    return out


def nan_rows(values: np.ndarray) -> np.ndarray:
    """``np.isnan(values).any(axis=-1)``, the same booleans, one slice at a time."""
    values = np.asarray(values)
    out = np.zeros(values.shape[:-1], dtype=bool)
    for k in range(values.shape[-1]):
        out |= np.isnan(values[..., k])
    return out


def squared_norms(vectors: np.ndarray) -> np.ndarray:
    """``(...)`` squared Euclidean lengths of ``vectors`` ``(..., k)`` (k a few: points,
    quaternions): the same values as ``np.sum(vectors**2, axis=-1)``, which numpy adds
    over a short axis in order, here as whole-array operations (a reduction over a
    trailing axis of three costs several times as much)."""
    total = vectors[..., 0] * vectors[..., 0]
    for k in range(1, vectors.shape[-1]):
        total += vectors[..., k] * vectors[..., k]
    return total


def vector_norms(vectors: np.ndarray) -> np.ndarray:
    """``(...)`` Euclidean lengths of ``vectors`` ``(..., k)``: the same values as
    ``np.linalg.norm(vectors, axis=-1)`` (see :func:`squared_norms`)."""
    return np.sqrt(squared_norms(vectors))


def _order_axes(order: str) -> tuple[int, int, int, float]:
    """Axis indices (i, j, k) of a Tait-Bryan order and its parity (+1 cyclic, -1 not)."""
    if len(order) != 3 or set(order.upper()) != {"X", "Y", "Z"}:
        raise ValueError(f"not a Tait-Bryan order: {order!r}")
    i, j, k = (_AXIS[c] for c in order.upper())
    parity = 1.0 if (j - i) % 3 == 1 else -1.0
    return i, j, k, parity


def axis_rotation(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` right-handed rotation by ``angle_rad`` ``(...)`` about lab axis ``axis``."""
    angle_rad = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros((*angle_rad.shape, 3, 3))
    a, b = (axis + 1) % 3, (axis + 2) % 3
    out[..., axis, axis] = 1.0
    out[..., a, a] = c
    out[..., b, b] = c
    out[..., a, b] = -s
    out[..., b, a] = s
    return out


def euler_to_matrix(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """``(..., 3, 3)`` from intrinsic angles ``(..., 3)`` radians in ``order``."""
    i, j, k, _ = _order_axes(order)
    a = np.asarray(angles_rad, dtype=np.float64)
    return axis_rotation(i, a[..., 0]) @ axis_rotation(j, a[..., 1]) @ axis_rotation(k, a[..., 2])


def euler_atan2(matrices: np.ndarray, order: str) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsic Euler angles by atan2 extraction, any Tait-Bryan order.

    matrices ``(..., 3, 3)``; returns angles ``(..., 3)`` radians (e1, e3 in
    (-pi, pi], e2 in [-pi/2, pi/2]) and ``singular`` ``(...)`` bool where
    ``|e2|`` is within ``SINGULAR_MARGIN_DEG`` of 90 degrees. At a singular frame only
    e1 + e3 (or e1 - e3) is defined; e3 is set to 0 there and e1 carries the rest, so
    the angles still rebuild the matrix exactly.
    """
    i, j, k, p = _order_axes(order)
    m = np.asarray(matrices, dtype=np.float64)
    # atan2 of sine and cosine keeps e2 accurate near +-90 degrees, where asin is not.
    e2 = np.arctan2(p * m[..., i, k], np.hypot(m[..., i, i], m[..., i, j]))
    e1 = np.arctan2(-p * m[..., j, k], m[..., k, k])
    e3 = np.arctan2(-p * m[..., i, j], m[..., i, i])
    singular = np.abs(e2) > np.radians(90.0 - SINGULAR_MARGIN_DEG)
    # Near gimbal lock the two atan2 pairs above lose precision; solve e1 from the
    # elements that stay well conditioned, with e3 = 0.
    locked = np.cos(e2) < 1e-6
    if np.any(locked):
        e1_locked = np.arctan2(p * m[..., k, j], m[..., j, j])
        e1 = np.where(locked, e1_locked, e1)
        e3 = np.where(locked, 0.0, e3)
    return np.stack([e1, e2, e3], axis=-1), singular


def euler_paper(matrices: np.ndarray, order: str = "XYZ") -> np.ndarray:
    """Euler angles by the paper's formula, radians ``(..., 3)`` in (X, Y, Z) roles.

    For order XYZ the paper writes, with R's elements xx xy xz / yx yy yz / zx zy zz::

        Z = atan(xy / xx);  Y = -asin(xz);  X = asin(yz / cos Y), X = 180 deg - X if zz < 0

    in its left-handed, clockwise-positive convention: these are the negatives of the
    right-handed intrinsic XYZ angles of the same matrix. For another order (i, j, k) the
    same formula is applied with the axes permuted and the sign of the order's parity.
    Returned in the order's own sequence (e1, e2, e3), clockwise positive. Valid where
    ``|e2| < 90`` and ``|e3| < 90`` degrees (the plain ``atan`` has no quadrant).
    """
    i, j, k, p = _order_axes(order)
    m = np.asarray(matrices, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        e3 = np.arctan(p * m[..., i, j] / m[..., i, i])
        e2 = -np.arcsin(np.clip(p * m[..., i, k], -1.0, 1.0))
        e1 = np.arcsin(np.clip(p * m[..., j, k] / np.cos(e2), -1.0, 1.0))
    e1 = np.where(m[..., k, k] < 0.0, np.pi - e1, e1)
    e1 = (e1 + np.pi) % (2.0 * np.pi) - np.pi
    return np.stack([e1, e2, e3], axis=-1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def unwrap_euler(angles_rad: np.ndarray) -> np.ndarray:
    """Angles ``(n_frames, ..., 3)`` made continuous over frames (axis 0).

    Every Tait-Bryan rotation has two angle triplets, ``(e1, e2, e3)`` and
    ``(e1 + pi, pi - e2, e3 + pi)``; extraction always returns the one with
    ``|e2| <= 90`` degrees, so a motion through the middle axis's 90 degrees (a leg
    abducted past the horizontal in YXZ order) makes e1 and e3 jump by half a turn.
    Where both jump by more than a quarter turn in one frame the other triplet is taken
    from there on (until the next such jump), then each angle is unwrapped by whole
    turns; e2 may then leave [-90, 90] degrees. NaN frames are skipped and stay NaN.
    """
    out = np.array(angles_rad, dtype=np.float64, copy=True)
    if out.shape[0] < 2:
        return out
    flat = out.reshape(out.shape[0], -1, 3)
    for col in range(flat.shape[1]):
        ok = np.isfinite(flat[:, col]).all(axis=1)
        if ok.sum() < 2:
            continue
        series = flat[ok, col]
        step = np.abs(_wrap(np.diff(series, axis=0)))
        flips = (step[:, 0] > np.pi / 2) & (step[:, 2] > np.pi / 2)
        other = np.concatenate([[False], np.cumsum(flips) % 2 == 1])
        alternative = np.stack([series[:, 0] + np.pi, np.pi - series[:, 1], series[:, 2] + np.pi], axis=1)
        series = np.where(other[:, None], alternative, series)
        flat[ok, col] = np.unwrap(series, axis=0)
    return out


def relative_rotations(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Each joint's rotation relative to its parent, ``(F, J, 3, 3)``.

    world ``(F, J, 3, 3)`` segment-to-lab; parents ``(J,)`` (-1 for the root, whose
    entry stays relative to the lab). ``local[j] = world[parent]^T @ world[j]``.
    """
    local = np.array(world, copy=True)
    for j, parent in enumerate(parents):
        if parent >= 0:
            local[:, j] = np.swapaxes(world[:, parent], -1, -2) @ world[:, j]
    return local


def compose_rotations(local: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Segment-to-lab rotations ``(F, J, 3, 3)`` from each joint's rotation relative to
    its parent ``local`` ``(F, J, 3, 3)`` (the root's relative to the lab); parents
    ``(J,)``, each before its children. The inverse of ``relative_rotations``."""
    world = np.array(local, copy=True)
    for j in range(1, len(parents)):
        world[:, j] = world[:, int(parents[j])] @ local[:, j]
    return world


def matrices_to_quaternions(matrices: np.ndarray) -> np.ndarray:
    """``(..., 4)`` scalar-last unit quaternions, ``w >= 0``; NaN where the matrix is NaN.

    Each frame uses the largest of the four diagonal combinations (w, x, y or z) as the
    pivot, so no square root of a small number is taken.
    """
    m = np.asarray(matrices, dtype=np.float64)
    shape = m.shape[:-2]
    r = m.reshape(-1, 3, 3)
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    pivots = np.stack([r[:, 0, 0], r[:, 1, 1], r[:, 2, 2], trace], axis=1)
    choice = np.argmax(np.where(np.isfinite(pivots), pivots, -np.inf), axis=1)
    del pivots
    q = np.empty((r.shape[0], 4))
    # Only the entries each pivot needs are gathered (not r[sel] whole): a long trial's
    # (F, J, 3, 3) copy was the motion stage's largest temporary.
    for k in range(3):
        i, j, n = k, (k + 1) % 3, (k + 2) % 3
        sel = np.flatnonzero(choice == k)
        t = np.sqrt(np.maximum(1.0 + 2.0 * r[sel, i, i] - trace[sel], 1e-300)) * 2.0
        q[sel, i] = 0.25 * t
        q[sel, j] = (r[sel, j, i] + r[sel, i, j]) / t
        q[sel, n] = (r[sel, n, i] + r[sel, i, n]) / t
        q[sel, 3] = (r[sel, n, j] - r[sel, j, n]) / t
    sel = np.flatnonzero(choice == 3)
    t = np.sqrt(np.maximum(1.0 + trace[sel], 1e-300)) * 2.0
    q[sel, 3] = 0.25 * t
    q[sel, 0] = (r[sel, 2, 1] - r[sel, 1, 2]) / t
    q[sel, 1] = (r[sel, 0, 2] - r[sel, 2, 0]) / t
    q[sel, 2] = (r[sel, 1, 0] - r[sel, 0, 1]) / t
    q /= vector_norms(q)[:, None]
    q *= np.where(q[:, 3:4] < 0.0, -1.0, 1.0)
    q[~finite_rows(r, 2)] = np.nan
    return q.reshape(*shape, 4)


def quaternions_to_matrices(quaternions: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` from scalar-last quaternions ``(..., 4)``; NaN stays NaN."""
    q = np.asarray(quaternions, dtype=np.float64)
    flat = q.reshape(-1, 4)
    out = np.full((flat.shape[0], 3, 3), np.nan)
    ok = np.isfinite(flat).all(axis=1)
    if ok.any():
        out[ok] = Rotation.from_quat(flat[ok]).as_matrix()
    return out.reshape(*q.shape[:-1], 3, 3)


def rows_times(vectors: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """``vectors @ matrices`` per frame: vectors ``(F, K, 3)`` as rows, matrices
    ``(F, 3, 3)``; ``(F, K, 3)``. Written out because numpy's stacked ``matmul`` on 3 x 3
    blocks is several times slower than nine multiply-adds over whole arrays."""
    v0, v1, v2 = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    m = matrices[:, None, :, :]
    return np.stack([v0 * m[..., 0, k] + v1 * m[..., 1, k] + v2 * m[..., 2, k] for k in range(3)], axis=-1)


def weighted_cross_covariance(world: np.ndarray, local: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``sum_k w_k world_k local_k^T`` per frame, ``(F, 3, 3)``; world, local ``(F, K, 3)``
    (local may also be ``(K, 3)``), weights ``(F, K)``, all finite."""
    wb = world * weights[..., None]
    if local.ndim == 2:
        # Vectors shared by every frame: one matrix product over all frames at once
        # (a fifth of the time of nine reductions; the sums differ only in rounding).
        n_frames, n_vectors = wb.shape[:2]
        return (np.swapaxes(wb, 1, 2).reshape(n_frames * 3, n_vectors) @ local).reshape(n_frames, 3, 3)
    local = np.broadcast_to(local, world.shape)
    out = np.empty((world.shape[0], 3, 3))
    for i in range(3):
        for j in range(3):
            out[:, i, j] = np.sum(wb[..., i] * local[..., j], axis=1)
    return out


def cofactor_matrices(m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Cofactor matrices ``(3, 3, F)`` of the 3 x 3 matrices ``m`` ``(3, 3, F)``: entry
    ``(i, j)`` of frame ``f`` is ``m[i, j, f]``, the frame axis last so that every entry
    is one contiguous row of F numbers. Unitless (products of two entries of ``m``).

    The cofactor matrix is ``det(m) * inv(m).T``; each entry is formed as ``p * q - u *
    v`` of two products of entries, element by element. Written into ``out`` ``(3, 3,
    F)`` when given (not ``m`` itself)."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    g, h, i = m[2, 0], m[2, 1], m[2, 2]
    if out is None:
        out = np.empty_like(m)
    product = np.empty_like(a)
    # Each entry is p * q - u * v, formed in place (no temporary per product).
    for (row, col), (p, q, u, v) in (
        ((0, 0), (e, i, f, h)), ((0, 1), (f, g, d, i)), ((0, 2), (d, h, e, g)),
        ((1, 0), (c, h, b, i)), ((1, 1), (a, i, c, g)), ((1, 2), (b, g, a, h)),
        ((2, 0), (b, f, c, e)), ((2, 1), (c, d, a, f)), ((2, 2), (a, e, b, d)),
    ):
        entry = out[row, col]
        np.multiply(p, q, out=entry)
        np.multiply(u, v, out=product)
        entry -= product
    return out


def first_row_determinants(m: np.ndarray, cofactors: np.ndarray) -> np.ndarray:
    """``(F,)`` determinants of the matrices ``m`` ``(3, 3, F)`` (frame axis last, as
    :func:`cofactor_matrices`) from their cofactor matrices ``cofactors`` ``(3, 3, F)``:
    the first row's entries times their cofactors, added left to right."""
    return m[0, 0] * cofactors[0, 0] + m[0, 1] * cofactors[0, 1] + m[0, 2] * cofactors[0, 2]


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotation ``R`` maximising ``trace(R^T m)`` per frame, ``(F, 3, 3)`` (the
    Kabsch solution, reflections excluded).

    m ``(F, 3, 3)`` a weighted sum of outer products ``world_k local_k^T``. With
    ``m = U S V^T`` the answer is ``U diag(1, 1, det(U V^T)) V^T``. Adding the cofactor
    matrix to (scaled) ``m`` leaves that answer as the augmented matrix's polar factor
    and makes it invertible even when the vectors lie in a plane (three markers), so a
    determinant-scaled Newton iteration in plain array arithmetic finds it (batched
    LAPACK calls cost microseconds per 3 x 3 matrix). Frames where that cannot hold
    (a genuine reflection) go through the SVD. Frames whose vectors span less than a
    plane, or that are NaN or zero, come back NaN.
    """
    m = np.asarray(m, dtype=np.float64)
    out = np.full(m.shape, np.nan)
    finite = finite_rows(m, 2)
    safe = np.where(finite[:, None, None], m, 0.0)
    scale = np.sqrt(np.sum(safe**2, axis=(1, 2)))
    ok_scale = scale > 0
    x = safe / np.where(ok_scale, scale, 1.0)[:, None, None]
    xt = np.ascontiguousarray(x.transpose(1, 2, 0))
    cof_x = cofactor_matrices(xt)
    y = xt + cof_x
    cof = cofactor_matrices(y)
    det = first_row_determinants(y, cof)
    newton = ok_scale & (det > 1e-9)
    idx = np.flatnonzero(newton)
    if len(idx) < len(det):
        y, cof, det = y[:, :, idx], cof[:, :, idx], det[idx]
    # The iteration runs in three buffers, in place: the same arithmetic as
    # y_next = 0.5 * (gamma * y + cof / (gamma * det)) with no trial-sized temporaries,
    # which on long trials halves its time (it is most of every rotation fit).
    y_next = np.empty_like(y)
    for _ in range(40):
        gamma = det ** (-1.0 / 3.0)
        np.divide(cof, gamma * det, out=cof)
        np.multiply(y, gamma, out=y_next)
        y_next += cof
        y_next *= 0.5
        np.subtract(y_next, y, out=cof)  # cof is spent: the step, for its size
        np.abs(cof, out=cof)
        change = cof.max() if len(idx) else 0.0
        y, y_next = y_next, y
        cofactor_matrices(y, out=cof)
        det = first_row_determinants(y, cof)
        # Newton converges quadratically: after a step of 1e-8 the next would move y
        # by about 1e-16, so it is not taken.
        if change < NEWTON_STOP:
            break
    proper = det > 0.5
    out[idx[proper]] = y[:, :, proper].transpose(2, 0, 1)
    rest = ok_scale & np.isnan(out[:, 0, 0])
    if rest.any():
        u, sv, vt = np.linalg.svd(x[rest])
        d = np.ones((int(rest.sum()), 3))
        d[:, 2] = np.sign(np.linalg.det(u @ vt))
        rot = u @ (d[:, :, None] * vt)
        rot[~(sv[:, 1] > 1e-9 * sv[:, 0])] = np.nan
        out[rest] = rot
    # A line (rank one) has no defined rotation about itself.
    line = ok_scale & ~(np.sum(cof_x**2, axis=(0, 1)) > 1e-18)
    out[line] = np.nan
    return out


def rigid_fit(
    local: np.ndarray, world: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid pose per frame (Kabsch), ``world ~ R @ local + t``.

    local ``(M, 3)`` metres in the segment frame; world ``(F, M, 3)`` metres, lab frame;
    weights ``(F, M)`` (0 where a point is missing; NaN points must have weight 0).
    Returns R ``(F, 3, 3)`` and t ``(F, 3)``; NaN in frames with fewer than three
    weighted points.
    """
    w = np.where(finite_rows(world), weights, 0.0)
    x = np.where(w[..., None] > 0, world, 0.0)
    total = w.sum(axis=1)
    safe = np.where(total > 0, total, 1.0)
    local_mean = (w @ local) / safe[:, None]
    world_mean = np.matmul(w[:, None, :], x)[:, 0] / safe[:, None]
    b = x - world_mean[:, None, :]
    # sum w b (l - l_mean)^T, with the coordinates shared by every frame (the second
    # term is zero but for rounding).
    wb_sum = np.einsum("fk,fki->fi", w, b)
    cov = weighted_cross_covariance(b, local, w) - wb_sum[:, :, None] * local_mean[:, None, :]
    rot = nearest_rotation(cov)
    t = world_mean - np.matmul(rot, local_mean[..., None])[..., 0]
    bad = (w > 0).sum(axis=1) < 3
    rot[bad] = np.nan
    t[bad] = np.nan
    return rot, t


def fit_rotation(local: np.ndarray, world: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Rotation-only weighted Procrustes per frame: ``world ~ R @ local``, no translation.

    local ``(F, K, 3)`` or ``(K, 3)`` vectors in the segment frame; world ``(F, K, 3)``
    the same vectors measured in the lab frame (both taken from the segment's joint);
    weights ``(F, K)`` (0 drops a vector; NaN vectors are dropped). Returns ``(F, 3, 3)``;
    NaN in frames where the weighted vectors span less than a plane.
    """
    ok = finite_rows(world)
    if local.ndim == 2 and np.isfinite(local).all():
        a = local  # shared by every frame: weighted_cross_covariance's one product
    else:
        local = np.broadcast_to(local, world.shape)
        ok &= finite_rows(local)
        a = np.where(ok[..., None], local, 0.0)
    b = np.where(ok[..., None], world, 0.0)
    return nearest_rotation(weighted_cross_covariance(b, a, np.where(ok, weights, 0.0)))


def swing_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``, ``(..., 3, 3)``.

    a, b ``(..., 3)`` (any non-zero length). For opposite directions the rotation is a
    half turn about an axis perpendicular to ``a``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ua = a / vector_norms(a)[..., None]
        ub = b / vector_norms(b)[..., None]
    axis = np.cross(ua, ub)
    s = vector_norms(axis)
    c = np.sum(ua * ub, axis=-1)
    angle = np.arctan2(s, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit_axis = axis / s[..., None]
    # Opposite (or identical) directions: pick any axis perpendicular to a.
    not_parallel = np.where(np.abs(ua[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    perp = np.cross(ua, not_parallel)
    with np.errstate(invalid="ignore", divide="ignore"):
        perp = perp / vector_norms(perp)[..., None]
    unit_axis = np.where((s < 1e-12)[..., None], perp, unit_axis)
    return _axis_angle_matrix(unit_axis, angle)


def _axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(..., 3, 3)`` from unit axes ``(..., 3)`` and angles ``(...)``."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    c, s = np.cos(angle), np.sin(angle)
    t = 1.0 - c
    out = np.empty((*angle.shape, 3, 3))
    out[..., 0, 0] = c + x * x * t
    out[..., 0, 1] = x * y * t - z * s
    out[..., 0, 2] = x * z * t + y * s
    out[..., 1, 0] = y * x * t + z * s
    out[..., 1, 1] = c + y * y * t
    out[..., 1, 2] = y * z * t - x * s
    out[..., 2, 0] = z * x * t - y * s
    out[..., 2, 1] = z * y * t + x * s
    out[..., 2, 2] = c + z * z * t
    return out


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation ``(..., 3, 3)`` by ``angle`` ``(...)`` radians about unit ``axis`` ``(..., 3)``."""
    return _axis_angle_matrix(np.asarray(axis, dtype=np.float64), np.asarray(angle, dtype=np.float64))


def aim_segment(rotation: np.ndarray, child_offset: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Turn a measured segment frame so a child joint lies along a wanted direction.

    rotation ``(F, 3, 3)`` the segment's measured frame (segment to lab); child_offset
    ``(3,)`` metres, the child joint in the segment frame; direction ``(F, 3)`` lab
    frame, from the segment's joint toward where the child should be. The correction is
    the smallest rotation (a swing), so the twist about the bone stays as measured.
    Returns ``(F, 3, 3)``.
    """
    current = rotation @ child_offset
    return swing_rotation(current, direction) @ rotation


def euler_angles(
    local_rotations: np.ndarray, orders: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-joint Euler angles over a trial, in each joint's declared order.

    local_rotations ``(F, J, 3, 3)`` relative to the parent; orders one per joint.
    Returns ``euler_deg`` ``(F, J, 3)`` degrees (right-handed, by atan2 extraction,
    unwrapped over frames), ``singular`` ``(F, J)`` bool, and ``paper_gap_deg`` ``(J,)``
    the largest difference between the atan2 angles and the paper's formula (sign
    converted) over frames where the formula is valid (NaN when there are none).
    """
    n_frames, n_joints = local_rotations.shape[:2]
    euler = np.full((n_frames, n_joints, 3), np.nan)
    singular = np.zeros((n_frames, n_joints), dtype=bool)
    gap = np.full(n_joints, np.nan)
    for j, order in enumerate(orders):
        angles, sing = euler_atan2(local_rotations[:, j], order)
        paper = -euler_paper(local_rotations[:, j], order)
        valid = ~sing & (np.abs(angles[:, 2]) < np.radians(89.0)) & np.isfinite(angles).all(axis=1)
        if valid.any():
            diff = (paper[valid] - angles[valid] + np.pi) % (2.0 * np.pi) - np.pi
            gap[j] = float(np.degrees(np.abs(diff).max()))
        euler[:, j] = angles
        singular[:, j] = sing
    return np.degrees(unwrap_euler(euler)), singular, gap


def hinge_axis(
    relative: np.ndarray, iterations: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The single axis that best explains a joint's relative rotations.

    relative ``(F, 3, 3)`` the lower segment's rotation in the upper segment's frame
    (finite frames only). Model: ``relative[f] ~ Rot(axis, angle[f]) @ reference``.
    Returns axis ``(3,)`` (unit, upper frame), reference ``(3, 3)``, angle ``(F,)``
    radians and the RMS rotation off that axis in radians: of a true hinge, only the
    two segments' own pose noise; of a joint that also twists or tilts, more.
    """
    reference = relative[len(relative) // 2]
    axis = np.array([0.0, 1.0, 0.0])
    for _ in range(iterations):
        vectors = Rotation.from_matrix(relative @ reference.T).as_rotvec()
        axis = np.linalg.eigh(vectors.T @ vectors)[1][:, -1]
        angle = vectors @ axis
        # The mean of the relative rotations with the hinge turned back out of them.
        reference = nearest_rotation((_axis_angle_matrix(axis, -angle) @ relative).sum(axis=0)[None])[0]
    vectors = Rotation.from_matrix(relative @ reference.T).as_rotvec()
    angle = vectors @ axis
    off = vectors - angle[:, None] * axis
    return axis, reference, angle, float(np.sqrt(np.mean(np.sum(off**2, axis=1))))


def _set_minus_rotated_cross(out: np.ndarray, rot: np.ndarray, v: np.ndarray) -> None:
    """Write ``-R [v]x`` into out ``(F, K, 3, 3)``; rot ``(F, 3, 3)``, v ``(K, 3)`` or
    ``(F, K, 3)``. Column k of ``R [v]x`` is ``R (v x e_k)``: combinations of R's
    columns, as whole arrays rather than stacked 3 x 3 products."""
    r0, r1, r2 = (rot[:, None, :, c] for c in range(3))
    v0, v1, v2 = (v[..., c, None] for c in range(3))
    out[..., 0] = r2 * v1 - r1 * v2
    out[..., 1] = r0 * v2 - r2 * v0
    out[..., 2] = r1 * v0 - r0 * v1


def hinged_pair_fit(
    rotation: np.ndarray,
    translation: np.ndarray,
    angle: np.ndarray,
    upper_local: np.ndarray,
    upper_world: np.ndarray,
    upper_weights: np.ndarray,
    lower_local: np.ndarray,
    lower_world: np.ndarray,
    lower_weights: np.ndarray,
    joint_offset: np.ndarray,
    axis: np.ndarray,
    reference: np.ndarray,
    iterations: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted least-squares pose of two segments joined by a hinge, frame by frame.

    The upper segment's pose ``world ~ R @ local + t`` and the hinge angle are the
    unknowns (7 per frame); the lower segment's markers are carried by
    ``R @ (joint_offset + Rot(axis, angle) @ reference @ lower_local) + t``. rotation
    ``(F, 3, 3)``, translation ``(F, 3)`` metres and angle ``(F,)`` radians start the
    Gauss-Newton iterations (each segment's own rigid fit is close enough: the
    corrections are of the order of the skin motion); upper_local ``(M, 3)`` /
    lower_local ``(N, 3)`` marker coordinates in each segment's frame about its joint;
    upper_world ``(F, M, 3)`` / lower_world ``(F, N, 3)`` lab frame, weights ``(F, M)`` /
    ``(F, N)`` (0 where missing); joint_offset ``(3,)`` the joint in the upper frame;
    axis ``(3,)`` and reference ``(3, 3)`` from ``hinge_axis``. Returns R ``(F, 3, 3)``,
    t ``(F, 3)`` and the angle ``(F,)``; frames that need a pose must have weighted
    markers that pose each segment.
    """
    rot, t, theta = rotation.copy(), translation.copy(), angle.copy()
    x = np.where(upper_weights[..., None] > 0, upper_world, 0.0)
    y = np.where(lower_weights[..., None] > 0, lower_world, 0.0)
    root_weights = np.sqrt(np.concatenate([upper_weights, lower_weights], axis=1))
    n_frames, n_upper = x.shape[0], x.shape[1]
    jac = np.zeros((n_frames, n_upper + y.shape[1], 3, 7))
    jac[..., 3:6] = np.eye(3)
    for _ in range(iterations):
        hinge = _axis_angle_matrix(np.broadcast_to(axis, (n_frames, 3)), theta) @ reference
        rot_t = np.swapaxes(rot, 1, 2)
        turned = rows_times(lower_local, np.swapaxes(hinge, 1, 2))
        carried = joint_offset + turned
        res_x = rows_times(upper_local, rot_t) + t[:, None] - x
        res_y = rows_times(carried, rot_t) + t[:, None] - y
        # Perturbation R <- R @ exp([w]x): d(R v)/dw = -R [v]x.
        _set_minus_rotated_cross(jac[:, :n_upper, :, :3], rot, upper_local)
        _set_minus_rotated_cross(jac[:, n_upper:, :, :3], rot, carried)
        jac[:, n_upper:, :, 6] = rows_times(np.cross(axis, turned), rot_t)
        residual = np.concatenate([res_x, res_y], axis=1)
        scaled = (jac * root_weights[..., None, None]).reshape(n_frames, -1, 7)
        normal = np.swapaxes(scaled, 1, 2) @ scaled
        gradient = (np.swapaxes(scaled, 1, 2) @ (residual * root_weights[..., None]).reshape(n_frames, -1, 1))[..., 0]
        step = -np.linalg.solve(normal + 1e-12 * np.eye(7), gradient[..., None])[..., 0]
        size = vector_norms(step[:, :3])
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = step[:, :3] / size[:, None]
        unit = np.where((size > 0)[:, None], unit, [1.0, 0.0, 0.0])
        rot = rot @ _axis_angle_matrix(unit, size)
        t = t + step[:, 3:6]
        theta = theta + step[:, 6]
    return rot, t, theta
