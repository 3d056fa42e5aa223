"""Fixed-point text made for whole tables: the bytes Python's ``"%.<d>f"`` gives."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.decimal_text import FixedPointText, fixed_point_rows

OPENSIM_NON_FINITE = ("NaN", "NaN", "NaN")


def python_rows(values: np.ndarray, decimals: list[int], separator: str = "\t",
                non_finite: tuple[str, str, str] = ("nan", "inf", "-inf")) -> bytes:
    """The reference: each value through Python's own formatting."""
    def field(value: float, d: int) -> str:
        if np.isnan(value):
            return non_finite[0]
        if np.isinf(value):
            return non_finite[1] if value > 0 else non_finite[2]
        return f"{value:.{d}f}"

    return "".join(separator.join(field(v, d) for v, d in zip(row, decimals, strict=True)) + "\n"
                   for row in values.tolist()).encode("ascii")


def edge_values(decimals: int) -> np.ndarray:
    """Powers of ten and their neighbours, exact binary ties (odd multiples of 2**-k),
    decimal half-way points a few ulps either side, signed zeros, tiny negatives, and
    values too large to scale exactly."""
    values = [0.0, -0.0, 1e-300, -1e-300, -4e-7, 4e-7, 0.5, -0.5, 1.5, 2.5, 1e15, -3e17, 2.0**60]
    for e in range(16):
        values += [10.0**e, 10.0**e - 1, -(10.0**e) + 1, 9999.5 * 10.0 ** (e - 4)]
    values += list(np.arange(-41, 41, 2) / 2.0**7)
    halfway = (np.arange(-50, 50) + 0.5) / 10.0**decimals
    for ulps in (-2, -1, 0, 1, 2):
        values += list(halfway + ulps * np.spacing(halfway))
    values = np.array(values)
    return np.concatenate([values, -values[::3]])


@pytest.mark.parametrize("decimals", [0, 1, 2, 3, 5, 6, 7, 8, 9, 12])
def test_edge_values_are_formatted_as_python_formats_them(decimals):
    values = edge_values(decimals)
    values = values[: len(values) // 5 * 5].reshape(-1, 5)
    assert fixed_point_rows(values, decimals) == python_rows(values, [decimals] * 5)


def test_random_tables_with_a_count_per_column_and_non_finite_values():
    rng = np.random.default_rng(11)
    for trial in range(40):
        n_rows, n_columns = int(rng.integers(1, 300)), int(rng.integers(1, 12))
        values = rng.normal(0.0, 10.0 ** rng.integers(-6, 7), (n_rows, n_columns))
        values[rng.random(values.shape) < 0.05] = np.nan
        values[rng.random(values.shape) < 0.02] = np.inf
        values[rng.random(values.shape) < 0.02] = -np.inf
        decimals = [int(d) for d in rng.choice([0, 6, 8], n_columns)]
        non_finite = OPENSIM_NON_FINITE if trial % 2 else ("nan", "inf", "-inf")
        separator = " " if trial % 3 else "\t"
        expected = python_rows(values, decimals, separator, non_finite)
        assert fixed_point_rows(values, decimals, separator=separator, non_finite=non_finite) == expected


def test_a_table_larger_than_a_block_is_the_rows_of_its_blocks():
    rng = np.random.default_rng(2)
    values = rng.normal(0.0, 500.0, (3000, 70))
    assert fixed_point_rows(values, 6) == python_rows(values, [6] * 70)


def test_rows_of_chosen_columns_are_the_rows_of_those_columns_alone():
    rng = np.random.default_rng(4)
    values = rng.normal(0.0, 100.0, (50, 9))
    values[3, 2] = 1e18  # Python's own formatting for that block
    decimals = [0, 8, 6, 6, 6, 6, 6, 3, 3]
    text = FixedPointText(values, decimals)
    for columns in ([0, 1, 2, 3, 4, 5, 6, 7, 8], [0, 2, 5, 8], [4], [1, 7], []):
        assert text.rows(columns, separator=" ") == python_rows(values[:, columns], [decimals[c] for c in columns],
                                                                " ")
    assert text.rows() == python_rows(values, decimals)


def test_empty_tables():
    assert fixed_point_rows(np.zeros((0, 4)), 6) == b""
    assert fixed_point_rows(np.zeros((3, 0)), 6) == b"\n\n\n"


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="rows, columns"):
        fixed_point_rows(np.zeros(3), 6)
    with pytest.raises(ValueError, match="decimal counts for"):
        fixed_point_rows(np.zeros((2, 3)), [6, 6])
    with pytest.raises(ValueError, match="one ASCII character"):
        fixed_point_rows(np.zeros((2, 3)), 6, separator=", ")
    with pytest.raises(ValueError, match="increasing"):
        FixedPointText(np.zeros((2, 3)), 6).rows([2, 1])
