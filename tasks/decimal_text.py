"""Tables of numbers as fixed-point decimal text: the bytes ``"%.<d>f" % value`` gives,
made for a whole block of rows at once.

The text exports (BVH, TRC, MOT) hold hundreds of thousands of numbers a trial, and
Python's ``%`` formatting costs far more per number than the arithmetic that made it.
Here each value is scaled by ``10**d`` exactly (the float64 product and its rounding
error, Dekker's two-product), rounded to the nearest integer with ties to even (as
Python's correctly rounded conversion rounds the exact binary value), and its digits
are looked up four at a time in tables of digit groups and written into packed
records, one fixed-width slot a field, from which the unused bytes are dropped. The
result is the same bytes as Python's, sign of zero included (``-0.000000`` for
``-0.0`` and for a small negative value).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from functools import lru_cache
from typing import Final

import numpy as np

# |value * 10**d| below this: the scaled value, its integer part and the tie test are
# exact in float64. A block with any larger value is formatted by Python.
LARGEST_EXACT: Final = 2.0**52
PYTHON_NON_FINITE: Final = ("nan", "inf", "-inf")
# Dekker's splitting constant for float64 (2**27 + 1).
_SPLITTER: Final = 134217729.0
# Values formatted at a time: their temporaries stay in cache (a few times faster
# than one pass over a trial's table).
VALUES_PER_BLOCK: Final = 1 << 16
_SKIP: Final = 0  # a byte no field holds: marks the unused slots
_GROUP_DIGITS: Final = 4
_WORD: Final = {1: np.dtype(np.uint8), 2: np.dtype(np.uint16), 4: np.dtype(np.uint32)}


def _digit_table(width: int, zero_padded: bool) -> np.ndarray:
    """The text of 0 .. 10**width - 1, each ``width`` bytes read as one unsigned word:
    right-aligned, padded with ``0`` digits or with ``_SKIP``."""
    table = np.full((10**width, width), _SKIP, dtype=np.uint8)
    for value in range(10**width):
        text = str(value).zfill(width) if zero_padded else str(value)
        table[value, width - len(text):] = np.frombuffer(text.encode("ascii"), dtype=np.uint8)
    return table.view(_WORD[width]).reshape(-1)


# The leading group of a number's whole part (no leading zeros: ``0`` is one digit),
# and every other group of digits.
_LEADING_GROUP: Final = _digit_table(_GROUP_DIGITS, zero_padded=False)
_GROUPS: Final = {width: _digit_table(width, zero_padded=True) for width in _WORD}


def _fraction_widths(decimals: int) -> list[int]:
    """The fraction's digits as groups of 1, 2 and 4, left to right."""
    fours, rest = divmod(decimals, _GROUP_DIGITS)
    return [w for w in (1, 2) if rest & w] + [_GROUP_DIGITS] * fours


@lru_cache(maxsize=64)
def _record(n_groups: int, decimals: int) -> np.dtype:
    """The packed slot of one field: sign, ``n_groups`` groups of whole digits (the
    highest first), the point and the fraction's groups, the separator."""
    parts = [("sign", _WORD[1])] + [(f"whole{k}", _WORD[_GROUP_DIGITS]) for k in range(n_groups - 1, -1, -1)]
    if decimals:
        parts.append(("point", _WORD[1]))
        parts += [(f"fraction{i}", _WORD[width]) for i, width in enumerate(_fraction_widths(decimals))]
    parts.append(("separator", _WORD[1]))
    offsets = np.cumsum([0] + [kind.itemsize for _, kind in parts]).tolist()
    return np.dtype({"names": [name for name, _ in parts], "formats": [kind for _, kind in parts],
                     "offsets": offsets[:-1], "itemsize": offsets[-1]})


def _split(a: np.ndarray | float) -> tuple[np.ndarray | float, np.ndarray | float]:
    """``a`` as ``hi + lo``, each with at most 26 significant bits."""
    t = _SPLITTER * a
    hi = t - (t - a)
    return hi, a - hi


def _scaled_integers(values: np.ndarray, scale: float) -> np.ndarray | None:
    """``values * scale`` rounded to the nearest integer, ties to even, as float64: the
    rounding of the exact product, not of its float64 approximation. None when a
    product reaches :data:`LARGEST_EXACT`."""
    product = values * scale
    if (np.abs(product) >= LARGEST_EXACT).any():
        return None
    nearest = np.rint(product)
    # product - nearest is exact. Only a product half-way between two integers can
    # round the other way: its rounding error says to which side the exact value lies.
    off = product - nearest
    ties = np.flatnonzero(np.abs(off) == 0.5)
    if ties.size:
        a = values.reshape(-1)[ties]
        p = product.reshape(-1)[ties]
        a_hi, a_lo = _split(a)
        s_hi, s_lo = _split(scale)
        # values * scale == product + error, exactly (Dekker's two-product).
        error = ((a_hi * s_hi - p) + a_hi * s_lo + a_lo * s_hi) + a_lo * s_lo
        tie_off = off.reshape(-1)[ties]
        step = ((tie_off > 0) & (error > 0)).astype(np.float64) - ((tie_off < 0) & (error < 0))
        nearest.reshape(-1)[ties] += step
    return nearest


def _field_matrix(values: np.ndarray, decimals: int, non_finite: tuple[str, str, str]) -> np.ndarray | None:
    """uint8 ``(F, N, width)``: each value's text right-aligned in a slot of ``width``
    bytes whose last is left for the separator; unused bytes are ``_SKIP``. None when a
    value is too large to format exactly here, or a non-finite text longer than a slot."""
    finite = np.isfinite(values)
    nearest = _scaled_integers(np.where(finite, values, 0.0), 10.0**decimals)
    if nearest is None:
        return None
    scaled = np.abs(nearest).astype(np.int64)
    whole = scaled // 10**decimals
    fraction = scaled - whole * 10**decimals
    largest = int(whole.max(initial=0))
    # int32 where it holds the numbers: its division is several times faster.
    whole = whole.astype(np.int32) if largest < 2**31 else whole
    n_groups = -(-len(str(largest)) // _GROUP_DIGITS)
    record = _record(n_groups, decimals)
    fields = np.empty(values.shape, dtype=record)
    fields["sign"] = (np.signbit(values) & finite) * np.uint8(ord("-"))
    group_size = 10**_GROUP_DIGITS
    if n_groups == 1:
        fields["whole0"] = _LEADING_GROUP.take(whole)
    else:
        # The group holding the leading digit; the groups above it are left empty.
        leading = np.zeros(values.shape, dtype=np.int8)
        for k in range(1, n_groups):
            leading += whole >= group_size**k
        remaining = whole
        for k in range(n_groups):
            quotient = remaining // group_size
            group = remaining - quotient * group_size
            fields[f"whole{k}"] = np.where(leading == k, _LEADING_GROUP.take(group),
                                           np.where(leading > k, _GROUPS[_GROUP_DIGITS].take(group), _SKIP))
            remaining = quotient
    if decimals:
        fields["point"] = ord(".")
        remaining = fraction.astype(np.int32) if decimals <= 9 else fraction
        widths = _fraction_widths(decimals)
        for i in range(len(widths) - 1, -1, -1):
            quotient = remaining // 10 ** widths[i]
            fields[f"fraction{i}"] = _GROUPS[widths[i]].take(remaining - quotient * 10 ** widths[i])
            remaining = quotient
    fields["separator"] = _SKIP
    text = fields.view(np.uint8).reshape(-1, record.itemsize)
    if not finite.all():
        kinds = (np.isnan(values), np.isposinf(values), np.isneginf(values))
        for token, mask in zip(non_finite, kinds, strict=True):
            where = mask.reshape(-1)
            if not where.any():
                continue
            if len(token) > record.itemsize - 1:
                return None
            text[where, :-1] = _SKIP
            text[where, record.itemsize - 1 - len(token):-1] = np.frombuffer(token.encode("ascii"), dtype=np.uint8)
    return text.reshape((*values.shape, record.itemsize))


def fixed_point_rows(values: np.ndarray, decimals: int | Sequence[int], *, separator: str = "\t",
                     non_finite: tuple[str, str, str] = PYTHON_NON_FINITE) -> bytes:
    """Each row of ``values`` ``(F, N)`` as N fields joined by ``separator`` and ended by
    ``\\n``, ASCII. Field ``k`` is ``"%.<decimals[k]>f" % value`` (``decimals`` one
    count for every column, or one per column); a NaN, +inf and -inf are written as
    ``non_finite`` (Python's ``nan``, ``inf``, ``-inf`` by default). A row of no columns
    is an empty line.
    """
    return FixedPointText(values, decimals, non_finite=non_finite).rows(separator=separator)


class FixedPointText:
    """The text of every value of a table, made once: :meth:`rows` then writes the
    rows of any of its columns (as :func:`fixed_point_rows` of those columns would).

    values ``(F, N)``; ``decimals`` and ``non_finite`` as :func:`fixed_point_rows`.
    Holds about ``width`` bytes a value (a sign, the digits, the point, a separator).
    """

    def __init__(self, values: np.ndarray, decimals: int | Sequence[int], *,
                 non_finite: tuple[str, str, str] = PYTHON_NON_FINITE) -> None:
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2:
            raise ValueError(f"values must be (rows, columns), got shape {values.shape}")
        n_rows, n_columns = values.shape
        if isinstance(decimals, int | np.integer):
            counts = [int(decimals)] * n_columns
        else:
            counts = [int(d) for d in decimals]
        if len(counts) != n_columns:
            raise ValueError(f"{len(counts)} decimal counts for {n_columns} columns")
        if any(d < 0 for d in counts):
            raise ValueError("decimal counts must be non-negative")
        self.n_rows, self.n_columns, self.counts, self.non_finite = n_rows, n_columns, counts, non_finite
        # Neighbouring columns of one decimal count share a matrix.
        self._groups: list[tuple[int, int]] = []
        start = 0
        while start < n_columns:
            stop = start
            while stop < n_columns and counts[stop] == counts[start]:
                stop += 1
            self._groups.append((start, stop))
            start = stop
        # Per block of rows (small enough for their temporaries to stay in cache): a
        # field matrix per group, or the values, for Python to format.
        self._blocks: list[list[np.ndarray] | np.ndarray] = []
        rows_per_block = max(1, VALUES_PER_BLOCK // max(n_columns, 1))
        for r in range(0, n_rows, rows_per_block) if n_columns else ():
            block = values[r:r + rows_per_block]
            matrices = []
            for start, stop in self._groups:
                matrix = _field_matrix(block[:, start:stop], counts[start], non_finite)
                if matrix is None:
                    break
                matrices.append(matrix)
            self._blocks.append(matrices if len(matrices) == len(self._groups) else block)

    def rows(self, columns: Sequence[int] | None = None, *, separator: str = "\t") -> bytes:
        """The rows of ``columns`` (increasing indices; None: all), fields joined by
        ``separator``, each row ended by ``\\n``."""
        sep = separator.encode("ascii")
        if len(sep) != 1:
            raise ValueError("the separator must be one ASCII character")
        chosen = list(range(self.n_columns)) if columns is None else [int(c) for c in columns]
        if any(b <= a for a, b in itertools.pairwise(chosen)) or (
                chosen and not 0 <= chosen[0] <= chosen[-1] < self.n_columns):
            raise ValueError("columns must be increasing indices of the table's columns")
        if not chosen:
            return b"\n" * self.n_rows
        # Per group, the chosen columns within it (None: all of them).
        picks = []
        for start, stop in self._groups:
            inside = [c - start for c in chosen if start <= c < stop]
            picks.append(None if len(inside) == stop - start else inside)
        out = []
        for block in self._blocks:
            if isinstance(block, np.ndarray):
                out.append(_python_rows(block[:, chosen], [self.counts[c] for c in chosen], separator,
                                        self.non_finite))
                continue
            pieces = []
            for matrix, pick in zip(block, picks, strict=True):
                piece = matrix if pick is None else matrix[:, pick]
                if piece.shape[1]:
                    piece[..., -1] = sep[0]
                    pieces.append(piece.reshape(len(piece), -1))
            text = np.concatenate(pieces, axis=1) if len(pieces) > 1 else pieces[0]
            text[:, -1] = ord("\n")
            out.append(text.tobytes().translate(None, bytes([_SKIP])))
        return b"".join(out)


def _python_rows(values: np.ndarray, counts: list[int], separator: str,
                 non_finite: tuple[str, str, str]) -> bytes:
    """:func:`fixed_point_rows` by Python's own formatting (values too large to scale)."""
    row_format = separator.join(f"%.{d}f" for d in counts)
    # Python writes a non-finite value as one of these whatever the format.
    tokens = dict(zip(PYTHON_NON_FINITE, non_finite, strict=True))
    lines = [separator.join(tokens.get(field, field) for field in (row_format % tuple(row)).split(separator))
             for row in values.tolist()]
    return "".join(line + "\n" for line in lines).encode("ascii")
