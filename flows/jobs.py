"""The typed jobs of a run: what a capture is while the pipeline works on it.

A batch is written as JSON lines (``runs/<run>/inputs.jsonl``, ``flows.batches``), one
record per unit of work. At the Prefect task boundary a record becomes a frozen
dataclass: a :class:`CaptureUnit` (a capture to archive) or a :class:`ReprocessPlan`
(an archived capture to re-process). Their fields are paths (strings, absolute on the
machine that runs the step, except where said), hashes and the few settings of the
run. A dataclass crosses to a Dask worker by pickling, which the same code on every
worker reads back; ``to_json``/``from_json`` are the record of ``inputs.jsonl``.

``flows.work.archive_capture`` turns a unit into a :class:`CaptureJob`, which each step
returns with its fields filled (``dataclasses.replace``), and hands back a result: a
plain JSON record, the line of ``results.jsonl`` (:data:`CaptureResult`). The archive
records inbox-relative paths, never these (``flows.work.delivered_path``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

J = TypeVar("J", bound="_JsonRecord")

# The result of one unit: a JSON object with at least ``status`` (archived, duplicate,
# quarantined, failed, refused, reprocessed); see ``flows.work.RESULT_KEYS``.
CaptureResult = dict[str, Any]


class JobRecordError(ValueError):
    """A line of ``inputs.jsonl`` that is not a job of this kind (a field this code does
    not know, a required field missing): the run folder was written by other code."""


class _JsonRecord:
    """``to_json``/``from_json`` for a frozen dataclass of JSON values: tuples stand for
    JSON arrays, a field at its default is left out of the record."""

    @classmethod
    def from_json(cls: type[J], record: Mapping[str, Any]) -> J:
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(record) - set(fields))
        if unknown:
            raise JobRecordError(f"{cls.__name__}: unknown fields {unknown}")
        values = {k: tuple(v) if isinstance(v, list) and _is_tuple_field(fields[k]) else v
                  for k, v in record.items()}
        try:
            return cls(**values)
        except TypeError as exc:
            raise JobRecordError(f"{cls.__name__}: {exc}") from None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.default is not dataclasses.MISSING and value == f.default:
                continue
            if f.default_factory is not dataclasses.MISSING and value == f.default_factory():
                continue
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


def _is_tuple_field(f: dataclasses.Field) -> bool:
    return str(f.type).startswith("tuple")


@dataclass(frozen=True)
class CaptureUnit(_JsonRecord):
    """A capture to archive: one line of an ingest run's ``inputs.jsonl``."""

    path: str  # where the original was delivered
    index: int = 0  # its place in the batch
    key: str = ""  # the queue's name for it: "file:<index>", or "session:..." for a static trial
    inbox: str | None = None  # the inbox root it was delivered under
    # The session description (schemas/session.py), {"kind": "loose"}, or None when not given.
    session: dict[str, Any] | None = None
    session_id: str | None = None
    session_warnings: tuple[str, ...] = ()  # what checking session.yaml found, reported with each trial
    role: str | None = None  # "static", "dynamic" or "loose"
    leads: bool = False  # a static trial: the session's dynamic trials wait for it
    after: str | None = None  # the key of the static trial this one waits for
    bytes: int = 0  # the file's size, to start the largest first
    refused: str | None = None  # why the input is not taken at all (a link out of the inbox ...)
    static_sha256: str | None = None  # set when the static trial is archived: the reference of this one
    static_capture_id: str | None = None
    static_work: str | None = None  # the static trial's derived directory
    read_from: str | None = None  # where the bytes are when not at ``path`` (an original requeued)
    delivered_inbox: str | None = None  # the inbox of a requeued original, from an older quarantine report
    delivered_as: str | None = None  # a requeued original's inbox-relative path, from its quarantine report
    accept_flagged_samples: bool = False  # the --accept-flagged-samples override
    anchor_event: str = "archived"  # how the anchor log names the commit ("archived", "requeued")


@dataclass(frozen=True)
class CaptureJob(CaptureUnit):
    """A :class:`CaptureUnit` with what the steps of ``flows.work`` fill in."""

    # archive_original: hashed and copied into a staging package
    sha256: str | None = None  # of the original
    staging_dir: str | None = None  # the package being assembled (.staging/pkg-*)
    original: str | None = None  # the staged copy, data/original/<file>
    capture_id: str | None = None
    work: str | None = None  # the derived directory being written
    duplicate_of: tuple[str, str] | None = None  # (status, name) of the capture with the same sha256
    catalog_restored: str | None = None  # a location re-listed in the catalog
    # ingest
    reader: str | None = None
    markerset: str | None = None
    parameters: dict[str, dict[str, Any]] = field(default_factory=dict)  # flows.stages.stage_parameters
    frames: int | None = None
    points: int | None = None
    rate: float | None = None  # Hz
    # validate
    validation_status: str | None = None
    warnings: tuple[str, ...] = ()
    # export
    provenance: dict[str, Any] | None = None  # the derived version's record (schemas/provenance.py)
    # every step: stage name -> its log entry (status, seconds, note, summary)
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    error: dict[str, Any] | None = None  # why the capture is refused: it goes to quarantine with this reason

    @classmethod
    def of(cls, unit: CaptureUnit) -> CaptureJob:
        """The job of ``unit`` before any step."""
        return cls(**{f.name: getattr(unit, f.name) for f in dataclasses.fields(CaptureUnit)})

    @property
    def passing(self) -> bool:
        """True when nothing more is to be done (a duplicate, refused or failed)."""
        return self.duplicate_of is not None or self.error is not None


@dataclass(frozen=True)
class ReprocessPlan(_JsonRecord):
    """An archived capture to re-process: one line of a reprocess run's ``inputs.jsonl``
    (``flows.reprocess.plan_capture``)."""

    capture_id: str
    package: str  # the capture's package in captures/
    latest: str  # the derived version the plan starts from
    new_key: str  # the version it makes
    chain: tuple[dict[str, Any], ...]  # (stage, algorithm_version, parameters) of the new version
    parameters: dict[str, dict[str, Any]]  # every stage's parameters
    reuse: tuple[str, ...] = ()  # stages whose files are linked from ``latest``
    rerun: tuple[str, ...] = ()  # stages run again
    stale: bool = True
    role: str | None = None
    static_capture_id: str | None = None
    bytes: int = 0
    index: int = 0
    key: str = ""
    leads: bool = False
    after: str | None = None
