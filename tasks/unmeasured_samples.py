"""Samples that are not measurements, as the writers carry and record them.

The export formats (BVH, TRC, MOT, glTF, C3D) have no per-sample flag. A writer holds
an unsolved sample at the last solved one (:func:`hold_unsolved`) and records, beside
the file, the frame runs whose samples were filled, held or missing with their origin
codes (``schemas.conventions``), so that the archive says which exported samples are
not measurements. The writers share these functions, so every file states the runs alike.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

from schemas.conventions import ORIGIN_MEASURED
from tasks.kinematics import finite_rows


def hold_unsolved(values: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """``values`` ``(F, ..., k)`` with every non-finite sample (a row of its last axis)
    replaced by the same column's last finite one, ``fallback`` ``(k,)`` before the
    first."""
    ok = finite_rows(values)
    if ok.all():
        return values
    n_frames, width = values.shape[0], values.shape[-1]
    out = np.array(values, dtype=np.result_type(values, fallback)).reshape(n_frames, -1, width)
    # Only the columns with a sample to hold are worked on.
    ok = ok.reshape(n_frames, -1)
    gaps = np.flatnonzero(~ok.all(axis=0))
    frames = np.arange(n_frames)[:, None]
    last = np.maximum.accumulate(np.where(ok[:, gaps], frames, -1), axis=0)
    held = np.take_along_axis(out[:, gaps], np.maximum(last, 0)[..., None], axis=0)
    out[:, gaps] = np.where((last >= 0)[..., None], held, fallback)
    return out.reshape(values.shape)


def origin_runs(origin: np.ndarray) -> list[list[int]]:
    """Runs ``[start_frame, length, code]`` of samples that are not ``ORIGIN_MEASURED``."""
    return origin_runs_by_column(np.asarray(origin).reshape(-1, 1))[0]


def column_runs(origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The runs of samples that are not ``ORIGIN_MEASURED`` in every column of
    ``origin`` ``(F, N)`` uint8 codes: column, start frame, length and code, int64
    ``(n_runs,)`` each, columns in order and runs in time within a column."""
    codes = np.ascontiguousarray(np.asarray(origin).T)
    n_columns, n_frames = codes.shape
    starts = np.ones(codes.shape, dtype=bool)
    starts[:, 1:] = codes[:, 1:] != codes[:, :-1]
    at = np.flatnonzero(starts)
    # Every column's first frame starts a run, so a run ends where the next one starts.
    length = np.diff(at, append=n_columns * n_frames)
    column, start = np.divmod(at, max(n_frames, 1))
    code = codes.reshape(-1)[at].astype(np.int64)
    kept = code != ORIGIN_MEASURED
    return column[kept], start[kept], length[kept], code[kept]


def origin_runs_by_column(origin: np.ndarray) -> list[list[list[int]]]:
    """:func:`origin_runs` of each column of ``origin`` ``(F, N)``."""
    return OriginRuns.of(origin).by_column


@dataclass(frozen=True, eq=False)
class OriginRuns:
    """The runs of samples that are not ``ORIGIN_MEASURED`` in every column of one
    origin array ``(F, N)``, found once for every writer that records them:
    :func:`column_runs`' column, start frame, length and code (int64 ``(n_runs,)``
    each) and ``n_columns`` (N)."""

    column: np.ndarray
    start: np.ndarray
    length: np.ndarray
    code: np.ndarray
    n_columns: int

    @classmethod
    def of(cls, origin: np.ndarray) -> OriginRuns:
        """The runs of ``origin`` ``(F, N)`` uint8 codes."""
        return cls(*column_runs(origin), n_columns=np.shape(origin)[1])

    @functools.cached_property
    def by_column(self) -> list[list[list[int]]]:
        """Per column its runs ``[start_frame, length, code]`` (:func:`origin_runs`).
        The lists are shared by every caller: not to be changed."""
        rows = np.stack([self.start, self.length, self.code], axis=1).tolist()
        bounds = np.concatenate([[0], np.cumsum(np.bincount(self.column, minlength=self.n_columns))]).tolist()
        return [rows[a:b] for a, b in itertools.pairwise(bounds)]
