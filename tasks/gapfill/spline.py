"""Smoothing-spline interpolation of one marker across interior gaps.

It works on the marker's own trajectory only, so it suits short gaps, and never
extrapolates: a gap at either end of the trial is refused. Metres, lab frame.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline
from scipy.linalg import lapack

from schemas.conventions import ORIGIN_SPLINE
from tasks.gapfill.context import FillContext
from tasks.gapfill.curves import edge_join_correction
from tasks.gapfill.gaps import Gap
from tasks.gapfill.outcome import REASON_EDGE_INTERPOLATION, GapOutcome, precheck, unfilled

# make_smoothing_spline needs at least this many samples to fit.
_MIN_SPLINE_SAMPLES = 5
# LAPACK's tridiagonal solver: (sub-, main, super-diagonal, right-hand sides).
_tridiagonal_solve = lapack.get_lapack_funcs("gtsv", (np.empty(1),))
# The spline weights kept from call to call take at most this many bytes. A layout's
# matrix grows with the square of the frame rate (gap length times context frames):
# some 0.2 MB for the longest spline gap at 240 Hz, some 4 MB at 1 kHz, so a bound on
# the number of layouts alone would let a high-rate batch hold a gigabyte.
SPLINE_WEIGHTS_CACHE_BYTES = 64 * 2**20


def context_frames(measured: np.ndarray, gap: Gap, n_context: int) -> np.ndarray:
    """Measured frame indices within ``n_context`` frames either side of the gap.

    ``measured`` is the marker's boolean ``(n_frames,)`` mask.
    """
    lo = max(gap.start - n_context, 0)
    hi = min(gap.stop + n_context, gap.n_frames)
    seen = measured[lo:hi].copy()
    seen[gap.start - lo : gap.stop - lo] = False
    return np.flatnonzero(seen) + lo


def spline_fill(
    trajectory: np.ndarray,
    measured: np.ndarray,
    gap: Gap,
    *,
    rate: float,
    context_s: float,
    smoothing: float | None,
) -> np.ndarray | None:
    """Smoothing cubic spline through measured samples around the gap.

    In the manner of Woltring's generalised cross-validated spline: the roughness
    penalty is chosen by generalised cross-validation unless ``smoothing`` (scipy's
    ``lam``, in s^3) is given; 0 means an interpolating cubic spline through the
    samples, much cheaper and nearly the same at the near-zero penalties that suit
    marker data. The spline is fitted to the measured samples within
    ``max(context_s, gap duration)`` either side, evaluated inside the gap, and joined
    to the measured path at both ends. ``trajectory`` is ``(n_frames, 3)`` metres,
    ``measured`` ``(n_frames,)`` bool. Returns ``(gap.length, 3)`` metres, or None
    when too few samples surround the gap.
    """
    n_context = max(round(context_s * rate), gap.length, _MIN_SPLINE_SAMPLES)
    frames = context_frames(measured, gap, n_context)
    n_before = int(np.count_nonzero(frames < gap.start))
    if n_before < 2 or frames.size - n_before < 2 or frames.size < _MIN_SPLINE_SAMPLES:
        return None
    times = frames / rate
    gap_times = np.arange(gap.start, gap.stop) / rate
    edge_times = np.array([gap.start - 1, gap.stop]) / rate
    if smoothing == 0:
        curve = CubicSpline(times, trajectory[frames], axis=0)
        estimate, at_edges = curve(gap_times), curve(edge_times)
    else:
        estimate, at_edges = np.empty((gap.length, 3)), np.empty((2, 3))
        for axis in range(3):
            spline = make_smoothing_spline(times, trajectory[frames, axis], lam=smoothing)
            estimate[:, axis] = spline(gap_times)
            at_edges[:, axis] = spline(edge_times)
    correction = edge_join_correction(
        at_edges[0], at_edges[1], trajectory[gap.start - 1], trajectory[gap.stop], gap.length
    )
    return estimate + correction


def interpolating_spline_fills(
    trajectories: np.ndarray,
    measured: np.ndarray,
    gaps: list[Gap],
    *,
    rate: float,
    context_s: float,
) -> list[np.ndarray | None]:
    """``spline_fill`` with ``smoothing=0`` for many interior gaps at once.

    ``trajectories`` ``(n_frames, n_points, 3)`` metres and ``measured`` ``(n_frames,
    n_points)``; gap ``g`` is filled from column ``g.marker``. An interpolating spline,
    its joining correction included, is linear in the context samples: the fill is a
    ``(gap.length, n_context)`` matrix times them. That matrix depends only on where
    the measured context frames lie relative to the gap, which is the same for most
    gaps of one length, so it is found once per layout (``_spline_weights``,
    remembered from call to call) and applied to every gap with that layout. Equal to ``spline_fill`` within rounding
    (1e-14 m on random gaps). Returns one ``(gap.length, 3)`` array
    per gap, metres, or None where too few samples surround it or an edge sample is
    missing.
    """
    results: list[np.ndarray | None] = [None] * len(gaps)
    n_frames = measured.shape[0]
    lengths = np.array([g.length for g in gaps], dtype=np.int64)
    for length in np.unique(lengths):
        members = np.flatnonzero(lengths == length)
        n_context = max(round(context_s * rate), int(length), _MIN_SPLINE_SAMPLES)
        starts = np.array([gaps[i].start for i in members])
        markers = np.array([gaps[i].marker for i in members])
        # Each gap's context window as one row: n_context frames, the gap, n_context.
        offsets = np.concatenate((np.arange(-n_context, 0), np.arange(length, length + n_context)))
        frames = starts[:, None] + offsets
        inside = (frames >= 0) & (frames < n_frames)
        seen = inside & measured[np.clip(frames, 0, n_frames - 1), markers[:, None]]
        n_before = seen[:, :n_context].sum(axis=1)
        n_seen = seen.sum(axis=1)
        enough = (n_before >= 2) & (n_seen - n_before >= 2) & (n_seen >= _MIN_SPLINE_SAMPLES)
        # The weights join the spline to the samples at both edges: a gap that is not a
        # whole run of missing frames has none there (spline_fill gives NaN for it).
        enough &= seen[:, n_context - 1] & seen[:, n_context]
        members, frames = members[enough], frames[enough]
        markers, seen = markers[enough], seen[enough]
        layouts: dict[bytes, list[int]] = {}
        for row, key in enumerate(np.packbits(seen, axis=1)):
            layouts.setdefault(key.tobytes(), []).append(row)
        for rows in layouts.values():
            layout = seen[rows[0]]
            weights = _layout_weights(int(length), offsets[layout].astype(np.int64).tobytes())
            samples = trajectories[frames[rows][:, layout], markers[rows][:, None]]
            for i, fill in zip(members[rows], weights @ samples, strict=True):
                results[i] = fill
    return results


class _WeightsCache:
    """The spline weights of the layouts asked for most recently, within ``max_bytes``
    (each entry counted as its matrix and its key's offsets): past that, the least
    recently used entries go first, and a matrix larger than the whole budget is not
    kept. Safe for the threads of one process."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.entries: OrderedDict[tuple[int, bytes], np.ndarray] = OrderedDict()
        self.lock = threading.Lock()

    def weights(self, length: int, offsets: bytes) -> np.ndarray:
        """``_spline_weights`` for the int64 ``offsets`` given as bytes, read-only."""
        key = (length, offsets)
        with self.lock:
            found = self.entries.get(key)
            if found is not None:
                self.entries.move_to_end(key)
                return found
        found = _spline_weights(length, np.frombuffer(offsets, dtype=np.int64))
        found.flags.writeable = False  # shared by every caller
        size = _entry_bytes(key, found)
        if size > self.max_bytes:
            return found
        with self.lock:
            if key not in self.entries:  # another thread may have stored it meanwhile
                self.entries[key] = found
                self.nbytes += size
            while self.nbytes > self.max_bytes:
                old_key, old = self.entries.popitem(last=False)
                self.nbytes -= _entry_bytes(old_key, old)
        return found


def _entry_bytes(key: tuple[int, bytes], weights: np.ndarray) -> int:
    return weights.nbytes + len(key[1])


_LAYOUT_WEIGHTS = _WeightsCache(SPLINE_WEIGHTS_CACHE_BYTES)


def _layout_weights(length: int, offsets: bytes) -> np.ndarray:
    """``_spline_weights`` for the int64 ``offsets`` given as bytes, remembered (within
    :data:`SPLINE_WEIGHTS_CACHE_BYTES`): gaps of one length share a few layouts (most
    often every context frame measured), in one trial's real and artificial gaps and
    from trial to trial."""
    return _LAYOUT_WEIGHTS.weights(length, offsets)


def _spline_weights(length: int, offsets: np.ndarray) -> np.ndarray:
    """The ``(length, offsets.size)`` matrix taking the context samples at frame
    ``offsets`` (relative to the gap's first frame, ascending) to ``spline_fill``'s
    values in the gap.

    Inside the gap the not-a-knot interpolating spline (scipy's default) is the cubic
    Hermite segment between the samples at -1 and ``length``, with the spline's
    slopes there. The slopes solve the spline's tridiagonal system, whose right-hand
    side is linear in the samples' divided differences, so the two slopes' weights
    come from one banded solve of the transposed system. The spline meets both edge
    samples, so ``spline_fill``'s join adds nothing. Frames stand in for seconds: the
    spline does not change when time is scaled.
    """
    x = offsets.astype(float)
    n = x.size
    h = np.diff(x)
    first_span, last_span = x[2] - x[0], x[-1] - x[-3]
    # The transposed system's three diagonals (its lower one is the system's upper):
    # rows 1 .. n-2 of the system are the spline's continuity conditions, rows 0 and
    # n-1 the not-a-knot conditions.
    below, above = np.empty(n - 1), np.empty(n - 1)
    diagonal = np.empty(n)
    below[0], below[1:] = first_span, h[:-1]
    diagonal[0], diagonal[1:-1], diagonal[-1] = h[1], 2.0 * (h[:-1] + h[1:]), h[-2]
    above[:-1], above[-1] = h[1:], last_span
    k = int(np.searchsorted(x, -1.0))
    picks = np.zeros((n, 2))
    picks[k, 0] = picks[k + 1, 1] = 1.0
    # z: rows k and k + 1 of the system's inverse.
    *_, z, info = _tridiagonal_solve(below, diagonal, above, picks)
    if info != 0:
        raise np.linalg.LinAlgError(
            f"spline system singular for context offsets {offsets.tolist()}"
        )
    z = z.T  # (2, n)
    # Weight of each divided difference d_i = (y[i + 1] - y[i]) / h[i] in the slopes.
    on_difference = np.zeros((2, n - 1))
    on_difference[:, :-1] += 3.0 * z[:, 1:-1] * h[1:]
    on_difference[:, 1:] += 3.0 * z[:, 1:-1] * h[:-1]
    on_difference[:, 0] += z[:, 0] * (h[0] + 2.0 * first_span) * h[1] / first_span
    on_difference[:, 1] += z[:, 0] * h[0] ** 2 / first_span
    on_difference[:, -2] += z[:, -1] * h[-1] ** 2 / last_span
    on_difference[:, -1] += z[:, -1] * (2.0 * last_span + h[-1]) * h[-2] / last_span
    slopes = np.zeros((2, n))
    slopes[:, :-1] -= on_difference / h
    slopes[:, 1:] += on_difference / h
    step = length + 1.0
    u = (np.arange(1.0, length + 1.0) / step)[:, None]
    u2, u3 = u * u, u * u * u
    weights = (step * (u3 - 2 * u2 + u)) * slopes[0] + (step * (u3 - u2)) * slopes[1]
    weights[:, k] += (2 * u3 - 3 * u2 + 1)[:, 0]
    weights[:, k + 1] += (3 * u2 - 2 * u3)[:, 0]
    return weights


def spline_outcome(gap: Gap, values: np.ndarray | None) -> GapOutcome:
    """A spline fill's outcome, or the refusal where too few samples surround the gap."""
    if values is None:
        return unfilled(gap, "spline", "too few measured samples around the gap")
    return GapOutcome(gap, values, ORIGIN_SPLINE, "spline")


def fill_spline(ctx: FillContext, gap: Gap) -> GapOutcome:
    """Smoothing-spline interpolation across an interior gap (see ``spline_fill``)."""
    s = ctx.settings.spline
    refusal = precheck(ctx, gap, "spline", s.max_gap_s)
    if refusal is not None:
        return refusal
    if not gap.is_interior:
        return unfilled(gap, "spline", REASON_EDGE_INTERPOLATION)
    values = spline_fill(
        ctx.positions[:, gap.marker],
        ctx.measured[:, gap.marker],
        gap,
        rate=ctx.rate,
        context_s=s.context_s,
        smoothing=s.smoothing,
    )
    return spline_outcome(gap, values)
