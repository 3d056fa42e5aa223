"""Local coordinate frames of neighbour clusters: a triad of three markers, or a
weighted least-squares (Kabsch) fit over more, one frame per video frame.

A marker that moves rigidly with a cluster keeps (nearly) constant coordinates in the
cluster's frame. Rotations ``R`` ``(n, 3, 3)`` have the local axes as columns in the lab
frame, so that ``lab = R @ local + origin``; positions are metres.
"""

from __future__ import annotations

import numpy as np

from tasks.kinematics import cofactor_matrices, first_row_determinants


def triad_frames(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal frames built from three markers, one per video frame.

    ``neighbours`` is ``(n, 3, 3)``: n video frames, three markers, xyz metres. The
    origin is the first marker, x points to the second, z is normal to the plane of the
    three. Returns rotations ``(n, 3, 3)`` (columns are the local axes in the lab
    frame) and origins ``(n, 3)``, so that ``lab = R @ local + origin``.
    """
    origin = neighbours[:, 0]
    x_axis = _unit(neighbours[:, 1] - origin)
    z_axis = _unit(np.cross(x_axis, neighbours[:, 2] - origin))
    y_axis = np.cross(z_axis, x_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=2), origin


def kabsch_frames(
    neighbours: np.ndarray, weights: np.ndarray, template: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transforms taking ``template`` onto each frame.

    ``neighbours`` ``(n, k, 3)`` metres, ``weights`` ``(k,)`` non-negative,
    ``template`` ``(k, 3)`` the same markers in one pose. Returns rotations ``(n, 3, 3)``
    and origins ``(n, 3)`` (the weighted centroid of each frame) with
    ``lab = R @ (template_point - template_centroid) + origin`` in the least-squares
    sense; a local coordinate is therefore relative to the template's centroid.
    """
    share = weights / weights.sum()
    template_centroid = share @ template
    centroids = share @ neighbours
    template_centred = (template - template_centroid) * share[:, None]
    centred = neighbours - centroids[:, None, :]
    covariance = template_centred.T @ centred
    return best_rotations(covariance), centroids


def best_rotations(covariance: np.ndarray) -> np.ndarray:
    """Rotations ``(n, 3, 3)`` maximising ``trace(R @ H)`` for each ``H`` in ``(n, 3, 3)``.

    From the SVD ``H = U S V^T``: ``R = V U^T``, with the last axis of ``V`` flipped where
    that would otherwise be a reflection. For many matrices at once the same rotation
    is found as the polar factor of ``H^T`` by Newton's iteration, several times faster
    than numpy's one-matrix-at-a-time SVD; matrices where that does not apply (a
    reflection would fit better, or the fit is degenerate) or does not converge get
    the SVD.
    """
    if covariance.shape[0] < _POLAR_MIN_BATCH:
        return _svd_rotations(covariance)
    rotations, converged = _polar_rotations(covariance)
    if not converged.all():
        rotations[~converged] = _svd_rotations(covariance[~converged])
    return rotations


# Below this many matrices the per-call cost of the elementwise iteration exceeds the SVD's.
_POLAR_MIN_BATCH = 200


def _svd_rotations(covariance: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(covariance)
    v = np.swapaxes(vt, 1, 2)
    flip = np.linalg.det(v @ np.swapaxes(u, 1, 2)) < 0
    v[flip, :, 2] *= -1.0
    return v @ np.swapaxes(u, 1, 2)


def _polar_rotations(
    covariance: np.ndarray, max_iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal polar factors of ``H^T`` ``(n, 3, 3)`` and where they are the answer.

    Newton's iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling ``g``
    (Higham 1986); it keeps the sign of ``det X``, so only ``det H > 0`` yields the
    proper rotation the SVD would give.
    """
    n = covariance.shape[0]
    norm = np.sqrt(np.einsum("nij,nij->n", covariance, covariance))
    x = np.swapaxes(covariance, 1, 2) / np.where(norm > 0, norm, 1.0)[:, None, None]
    # Iterated on the (3, 3, n) layout, entry (i, j) of every matrix one row of n
    # numbers: each step is then elementwise along long rows, where on (n, 3, 3) arrays
    # numpy's inner loops run over three numbers at a time.
    matrices = np.ascontiguousarray(x.transpose(1, 2, 0))
    usable = first_row_determinants(matrices, cofactor_matrices(matrices)) > 1e-9
    matrices[:, :, ~usable] = np.eye(3)[:, :, None]
    change = np.full(n, np.inf)
    for _ in range(max_iterations):
        cofactors = cofactor_matrices(matrices)
        det = first_row_determinants(matrices, cofactors)
        scale = np.abs(det) ** (-1.0 / 3.0)
        step = 0.5 * (scale * matrices + cofactors / (scale * det))
        change = np.abs(step - matrices).max(axis=(0, 1))
        matrices = step
        if change.max() < 1e-14:
            break
    # Each matrix column-major in memory, as the iteration on (n, 3, 3) arrays left it:
    # the products later taken with the rotations add in an order that can depend on
    # their strides.
    rotations = np.empty((n, 3, 3)).swapaxes(1, 2)
    rotations[...] = matrices.transpose(2, 0, 1)
    return rotations, usable & (change < 1e-12)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def to_local(rotations: np.ndarray, origins: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Lab points ``(n, 3)`` into each frame's local coordinates ``(n, 3)``."""
    # einsum, not a stacked matmul: numpy's matmul over many 3x3 stacks is far slower.
    return np.einsum("ni,nij->nj", points - origins, rotations)


def to_lab(rotations: np.ndarray, origins: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Local coordinates ``(n, 3)`` back into the lab frame ``(n, 3)``."""
    return np.einsum("nij,nj->ni", rotations, local) + origins


def kabsch_frames_many(
    positions: np.ndarray,
    cluster: np.ndarray,
    index: np.ndarray,
    share: np.ndarray,
    owner: np.ndarray,
    edge: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``kabsch_frames`` for the frames of many clusters at once: rotations ``(n, 3,
    3)`` and centroids ``(n, 3)`` of every frame's ``cluster`` ``(n, width, 3)`` metres
    (points ``index[owner]`` of ``positions``, weights ``share[owner]`` summing to 1),
    the templates at each cluster's frame ``edge``."""
    cluster = np.nan_to_num(cluster, nan=0.0)
    template = positions[edge[:, None], index]
    centroids = np.einsum("nk,nkd->nd", share[owner], cluster)
    template_centroids = np.einsum("gk,gkd->gd", share, template)
    template_centred = (template - template_centroids[:, None, :]) * share[:, :, None]
    covariance = np.einsum("nki,nkj->nij", template_centred[owner], cluster - centroids[:, None, :])
    return best_rotations(covariance), centroids

