"""The archive's indented JSON: what it reads back as, what it refuses, how it is laid out."""

from __future__ import annotations

import json
import random
from typing import Any

import pytest

from archive.store import readable_json, write_json_atomic

# Text that is awkward for a writer that cuts JSON apart: quotes, brackets and the
# separators, control characters, non-ASCII.
AWKWARD_TEXT = ['', 'a', '"', '\\', '], [', '},\n  {', '\x00', '\x01\t\n', 'é', '日本', '{"k": 1}', ', "2"']


def random_value(rng: random.Random, depth: int = 0) -> Any:
    """A JSON-shaped value: dicts with text keys, lists, tuples and scalars, nested up
    to five deep."""
    kind = rng.choice(["scalar"] * 3 + (["dict", "list", "tuple", "matrix"] if depth < 5 else []))
    if kind == "scalar":
        return random_scalar(rng)
    if kind == "dict":
        return {rng.choice(AWKWARD_TEXT) + str(rng.randrange(50)): random_value(rng, depth + 1)
                for _ in range(rng.randrange(6))}
    if kind == "matrix":
        return [[random_scalar(rng) for _ in range(rng.randrange(4))] for _ in range(rng.randrange(5))]
    items = [random_value(rng, depth + 1) for _ in range(rng.randrange(6))]
    return items if kind == "list" else tuple(items)


def random_scalar(rng: random.Random) -> Any:
    return rng.choice([
        rng.randrange(-10**6, 10**6), rng.uniform(-1e3, 1e3), rng.choice([1e-300, -0.0, 2.0**60, 1e22]),
        rng.choice(AWKWARD_TEXT), True, False, None,
    ])


def reference_layout(value: Any, newline: str = "\n") -> str:
    """The documented layout, built the slow way: ``json.dumps`` of every piece."""
    holds_container = isinstance(value, dict | list | tuple) and any(
        isinstance(v, dict | list | tuple) for v in (value.values() if isinstance(value, dict) else value))
    if isinstance(value, dict) and value:
        inner = newline + "  "
        items = [json.dumps({k: 0}, sort_keys=True)[1:-4] + ": " + reference_layout(v, inner)
                 for k, v in sorted(value.items())]
        return "{" + inner + ("," + inner).join(items) + newline + "}"
    if holds_container:
        inner = newline + "  "
        return "[" + inner + ("," + inner).join(reference_layout(v, inner) for v in value) + newline + "]"
    return json.dumps(value, separators=(", ", ": "), allow_nan=False)


SEEDS = range(300)


@pytest.mark.parametrize("seed", SEEDS[::30])
def test_random_nested_data_reads_back_as_it_was(seed, tmp_path):
    rng = random.Random(seed)
    for _ in range(30):
        data = random_value(rng)
        expected = json.loads(json.dumps(data))  # tuples become lists
        assert json.loads(readable_json(data)) == expected
        write_json_atomic(tmp_path / "x.json", data)
        assert json.loads((tmp_path / "x.json").read_text()) == expected


@pytest.mark.parametrize("seed", SEEDS[::30])
def test_lists_of_scalars_take_one_line_and_the_rest_is_indented_by_two(seed):
    rng = random.Random(seed)
    for _ in range(30):
        data = random_value(rng)
        assert readable_json(data) == reference_layout(data)


def test_a_matrix_is_one_line_a_row_and_dicts_are_laid_out_as_json_dumps_does():
    data = {"b": {"x": 1.5, "y": "text"}, "a": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "c": [], "d": {}, "e": ["m", None]}
    assert readable_json(data) == "\n".join([
        "{",
        '  "a": [',
        "    [1, 0, 0],",
        "    [0, 1, 0],",
        "    [0, 0, 1]",
        "  ],",
        '  "b": {',
        '    "x": 1.5,',
        '    "y": "text"',
        "  },",
        '  "c": [],',
        '  "d": {},',
        '  "e": ["m", null]',
        "}",
    ])


@pytest.mark.parametrize("seed", SEEDS[::30])
def test_without_lists_the_text_is_json_dumps_indented(seed):
    rng = random.Random(seed)

    def no_lists(depth: int = 0) -> Any:
        if depth > 4 or rng.random() < 0.4:
            return random_scalar(rng)
        return {rng.choice(AWKWARD_TEXT) + str(k): no_lists(depth + 1) for k in range(rng.randrange(5))}

    for _ in range(30):
        data = no_lists()
        assert readable_json(data) == json.dumps(data, indent=2, sort_keys=True)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("where", [
    lambda v: v,
    lambda v: [1, v],
    lambda v: {"a": v},
    lambda v: {"a": {"b": 1, "c": v}},
    lambda v: {"a": [[1, 2], [v, 3]]},
    lambda v: {"a": [[1, 2], [3, [v]]]},
    lambda v: [{"a": [1]}, {"b": [{"c": v}]}],
])
def test_nan_and_infinity_are_refused(bad, where, tmp_path):
    with pytest.raises(ValueError, match="Out of range float"):
        readable_json(where(bad))
    with pytest.raises(ValueError, match="Out of range float"):
        write_json_atomic(tmp_path / "x.json", where(bad))
    assert not (tmp_path / "x.json").exists()


def test_keys_that_are_not_text_are_named_and_refused_as_json_dumps_does():
    data = {"m": {2: [1], 10: {"x": [1]}}, "n": {1.5: 1, 2: {}}, "o": {True: 2, False: [[1]]}, "p": {None: 3}}
    assert json.loads(readable_json(data)) == json.loads(json.dumps(data, sort_keys=True))
    assert readable_json(data) == reference_layout(data)
    with pytest.raises(TypeError):
        readable_json({1: [[1]], "a": 2})  # keys json.dumps cannot sort
    with pytest.raises(TypeError):
        readable_json({"a": {(1, 2): 3}, "b": [1]})
    with pytest.raises(TypeError):
        readable_json({"a": [object()]})


def test_a_container_inside_itself_is_refused():
    loop: list[Any] = [[1]]
    loop.append(loop)
    with pytest.raises(ValueError, match="Circular"):
        readable_json({"a": loop})
