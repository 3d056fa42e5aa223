"""The session description, ``session.yaml``: its declared fields, parsed within bounds.

A session folder's ``session.yaml`` says who danced what, when, under which licence,
which trial is the static one and which marker set was worn. It is delivered with the
trials, so it is parsed as untrusted input:

- at most ``MAX_SESSION_FILE_BYTES``;
- one YAML document of plain values: no anchors or aliases (a kilobyte of nested
  aliases expands to gigabytes), no tags beyond the standard scalar and collection
  ones, no duplicate or non-string keys, no more than ``MAX_DEPTH`` levels of nesting
  (the YAML composer recurses once per level), numbers finite;
- dates stay the text they were written as (an unquoted ``2003-06-15`` is a date to
  YAML, which JSON cannot hold) and must be ISO 8601;
- the declared fields have their types; every other key is kept under ``extra``, so
  it can never stand in for a field the pipeline sets itself (``kind``, ``folder``).

Nothing here reads a file: :func:`parse_session_yaml` takes the bytes.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from pathlib import PurePosixPath
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

from schemas.errors import SessionFileError
from schemas.markerset import available_markersets

SESSION_FILE = "session.yaml"
MAX_SESSION_FILE_BYTES = 64 * 1024
MAX_DEPTH = 16
# Declared text fields are names and short descriptions; the file bound limits the rest.
MAX_TEXT_CHARS = 2000

_YAML_TAG = "tag:yaml.org,2002:"
_PLAIN_TAGS = {_YAML_TAG + t for t in ("str", "int", "float", "bool", "null", "seq", "map")}
# Keys a session.yaml may use for a declared field under another name.
_ALIASES = {"static": "static_trial", "license": "licence"}


class _Refused(yaml.YAMLError):
    """A YAML construct the session description does not allow."""


def _where(node_or_event: Any) -> str:
    mark = node_or_event.start_mark
    return f"line {mark.line + 1}, column {mark.column + 1}"


class _SessionLoader(yaml.SafeLoader):
    """PyYAML's safe loader held to plain, bounded, JSON-shaped values."""

    def __init__(self, stream: bytes) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _Refused(f"alias *{event.anchor} at {_where(event)}: anchors and aliases are not allowed")
        if getattr(event, "anchor", None) is not None:
            raise _Refused(f"anchor &{event.anchor} at {_where(event)}: anchors and aliases are not allowed")
        tag = getattr(event, "tag", None)
        if tag not in (None, "!") and tag not in _PLAIN_TAGS:
            raise _Refused(f"tag {tag} at {_where(event)}: only plain text, numbers, lists and mappings are allowed")
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _Refused(f"nested more than {MAX_DEPTH} levels deep at {_where(event)}")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[str, Any]:
        self.flatten_mapping(node)
        mapping: dict[str, Any] = {}
        for key_node, value_node in node.value:
            if not (isinstance(key_node, yaml.ScalarNode) and key_node.tag == _YAML_TAG + "str"):
                shown = key_node.value if isinstance(key_node, yaml.ScalarNode) else "a list or mapping"
                raise _Refused(f"key {shown!r} at {_where(key_node)} is not text (quote it)")
            key = self.construct_scalar(key_node)
            if key in mapping:
                raise _Refused(f"key {key!r} given twice (again at {_where(key_node)})")
            mapping[key] = self.construct_object(value_node, deep=deep)
        return mapping

    def construct_finite_float(self, node: yaml.ScalarNode) -> float:
        value = self.construct_yaml_float(node)
        if not math.isfinite(value):
            raise _Refused(f"number {node.value!r} at {_where(node)} is not finite")
        return value

    def construct_timestamp_text(self, node: yaml.ScalarNode) -> str:
        # Kept as written: the text is what the archive records, and JSON holds it.
        return self.construct_scalar(node)


_SessionLoader.add_constructor(_YAML_TAG + "float", _SessionLoader.construct_finite_float)
_SessionLoader.add_constructor(_YAML_TAG + "timestamp", _SessionLoader.construct_timestamp_text)


def _check_text(value: Any, where: str = "") -> None:
    """Refuse text that is not valid Unicode (``"\\ud800"`` escapes): JSON, Parquet
    and the bag's tag files all need UTF-8."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise _Refused(f"{where or 'a value'} holds a character that is not valid Unicode") from None
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_text(key, where)
            _check_text(item, f"{where}.{key}" if where else key)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_text(item, f"{where}[{i}]")


def load_bounded_yaml(data: bytes) -> Any:
    """One YAML document of plain values (mappings with text keys, lists, text,
    finite numbers, booleans, null); raises ``yaml.YAMLError`` or ``ValueError``."""
    if len(data) > MAX_SESSION_FILE_BYTES:
        raise _Refused(f"{len(data)} bytes, more than the {MAX_SESSION_FILE_BYTES} a session description may hold")
    loader = _SessionLoader(data)
    try:
        value = loader.get_single_data()
    finally:
        loader.dispose()
    _check_text(value)
    return value


def _text(value: Any, *, max_chars: int = MAX_TEXT_CHARS) -> str:
    if not isinstance(value, str):
        raise ValueError(f"must be text, not {type(value).__name__} {value!r:.60} (quote it)")
    if not value.strip():
        raise ValueError("is empty")
    if len(value) > max_chars:
        raise ValueError(f"is {len(value)} characters long, more than {max_chars}")
    if "\x00" in value:
        raise ValueError("contains a NUL character")
    return value


_YEAR_MONTH = re.compile(r"(\d{4})(?:-(\d{2}))?")


def iso_date_text(value: Any) -> str:
    """``value`` as ISO 8601 date text: a year, a year and month, a date, or a date
    and time; a bare year given as a number is taken as that year."""
    if isinstance(value, int) and not isinstance(value, bool) and 1000 <= value <= 9999:
        return str(value)
    if isinstance(value, dt.date):  # a datetime is a date too
        return value.isoformat()
    text = _text(value).strip()
    match = _YEAR_MONTH.fullmatch(text)
    if match is not None:
        if match.group(2) is None or 1 <= int(match.group(2)) <= 12:
            return text
    else:
        try:
            (dt.datetime if len(text) > 10 else dt.date).fromisoformat(text)
            return text
        except ValueError:
            pass
    raise ValueError(f"{text!r} is not an ISO 8601 date (YYYY-MM-DD, YYYY-MM or YYYY)")


class Performer(BaseModel):
    """A performer given as a mapping: an ``id`` and whatever else describes them."""

    model_config = ConfigDict(extra="allow", frozen=True)

    id: str

    @field_validator("id", mode="before")
    @classmethod
    def _id_is_text(cls, value: Any) -> str:
        return _text(value, max_chars=200)


class SessionDescription(BaseModel):
    """What a ``session.yaml`` may declare. Any other key is kept, as given, under
    ``extra``; ``static`` and ``license`` are read as ``static_trial`` and ``licence``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    session_id: str | None = None
    performer: str | Performer | None = None
    piece: str | None = None
    date: str | None = None
    static_trial: str | None = None
    marker_set: str | None = None
    licence: str | None = None
    consent: str | None = None
    extra: dict[str, Any] = {}

    @model_validator(mode="before")
    @classmethod
    def _declared_and_extra(cls, raw: Any) -> Any:
        if not isinstance(raw, dict):
            raise ValueError(f"the document is {type(raw).__name__}, not a mapping of fields")
        declared = set(cls.model_fields) - {"extra"}
        fields: dict[str, Any] = {}
        given_as: dict[str, str] = {}
        extra: dict[str, Any] = {}
        for key, value in raw.items():
            name = _ALIASES.get(key, key)
            if name not in declared:
                extra[key] = value
            elif name in fields:
                raise ValueError(f"{given_as[name]!r} and {key!r} are the same field; give one")
            else:
                fields[name], given_as[name] = value, key
        return {**fields, "extra": extra}

    @field_validator("session_id", "piece", "licence", "consent", mode="before")
    @classmethod
    def _short_text(cls, value: Any) -> str | None:
        return None if value is None else _text(value)

    @field_validator("performer", mode="before")
    @classmethod
    def _performer(cls, value: Any) -> Any:
        if value is None:
            return None
        if isinstance(value, dict):
            if "id" not in value:
                raise ValueError("a performer given as a mapping needs an 'id'")
            try:
                _text(value["id"], max_chars=200)
            except ValueError as exc:
                raise ValueError(f"the performer's id {exc}") from None
            return Performer.model_validate(value)
        return _text(value, max_chars=200)

    @field_validator("date", mode="before")
    @classmethod
    def _date(cls, value: Any) -> str | None:
        return None if value is None else iso_date_text(value)

    @field_validator("static_trial", mode="before")
    @classmethod
    def _static_trial(cls, value: Any) -> str | None:
        if value is None:
            return None
        name = _text(value, max_chars=255)
        path = PurePosixPath(name.replace("\\", "/"))
        if path.is_absolute() or ".." in path.parts:
            raise ValueError(f"{name!r} must name a file inside the session folder")
        return name

    @field_validator("marker_set", mode="before")
    @classmethod
    def _marker_set(cls, value: Any) -> str | None:
        if value is None:
            return None
        name = _text(value, max_chars=100)
        known = available_markersets()
        if name not in known:
            raise ValueError(f"unknown marker set {name!r}; the shipped ones are {', '.join(known)}")
        return name

    def fields(self) -> dict[str, Any]:
        """The description as the archive records it: declared fields that are set
        (the performer as a name or a mapping), and ``extra`` when there is any."""
        fields = self.model_dump(exclude_none=True, exclude={"extra"})
        if self.extra:
            fields["extra"] = dict(self.extra)
        return fields


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _validation_reason(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors():
        where = ".".join(str(p) for p in error["loc"] if not str(p).startswith("function-"))
        message = str(error["msg"]).removeprefix("Value error, ")
        parts.append(f"{where}: {message}" if where else message)
    return "; ".join(parts)


def parse_session_yaml(data: bytes, source: str) -> SessionDescription:
    """The description in ``data``, the bytes of the ``session.yaml`` at ``source``.

    Raises :class:`SessionFileError` naming ``source`` and the problem: too large, not
    UTF-8, not YAML, a construct refused above, a field of the wrong type or value.
    An empty file is a session that declares nothing.
    """
    try:
        raw = load_bounded_yaml(data)
    except yaml.reader.ReaderError as exc:
        raise SessionFileError(source, f"not UTF-8 text, or holds a control character ({_one_line(exc)})") from None
    except (yaml.YAMLError, ValueError, RecursionError) as exc:
        # ValueError: e.g. an integer of more digits than Python converts.
        raise SessionFileError(source, f"not a session description: {_one_line(exc)}") from None
    try:
        return SessionDescription.model_validate({} if raw is None else raw)
    except ValidationError as exc:
        raise SessionFileError(source, _validation_reason(exc)) from None
