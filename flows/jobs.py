"""The job one capture is while the pipeline works on it: every key, who sets it, what
it holds.

A job is a plain mapping of JSON values (paths as strings), so that it crosses to a
Dask worker, into ``inputs.jsonl`` and into a Prefect task's parameters unchanged;
these TypedDicts are its declared schema. A batch writes a :class:`CaptureUnit` per
capture (``flows.batches``); ``flows.work.archive_capture`` runs the steps, each
returning the job with its keys added (:class:`CaptureJob`), and hands back a result
(``flows.work.package``). Paths are absolute on the machine that runs the step, except
where said; the archive records inbox-relative ones (``flows.work.delivered_path``).
"""

from __future__ import annotations

from typing import Any, TypedDict


class CaptureUnit(TypedDict, total=False):
    """One line of a run's ``inputs.jsonl``: a capture to archive."""

    index: int  # its place in the batch
    key: str  # the queue's name for it: "file:<index>", or "session:..." for a static trial
    path: str  # where the original was delivered
    inbox: str  # the inbox root it was delivered under
    session: dict[str, Any]  # the session description (schemas/session.py), or {"kind": "loose"}
    session_id: str
    session_warnings: list[str]  # what checking session.yaml found, reported with each trial
    role: str  # "static", "dynamic" or "loose"
    leads: bool  # a static trial: the session's dynamic trials wait for it
    after: str  # the key of the static trial this one waits for
    bytes: int  # the file's size, to start the largest first
    refused: str  # why the input is not taken at all (a link out of the inbox ...)
    static_sha256: str  # set when the static trial is archived: the reference of this one
    static_capture_id: str
    static_work: str  # the static trial's derived directory
    read_from: str  # where the bytes are when not at ``path`` (an original requeued)
    delivered_inbox: str  # the inbox of a requeued original, from its quarantine report
    accept_flagged_samples: bool  # the --accept-flagged-samples override


class CaptureJob(CaptureUnit, total=False):
    """A :class:`CaptureUnit` with what the steps of ``flows.work`` add to it."""

    # archive_original: hashed and copied into a staging package
    sha256: str  # of the original
    staging_dir: str  # the package being assembled (.staging/pkg-*)
    original: str  # the staged copy, data/original/<file>
    capture_id: str
    work: str  # the derived directory being written
    duplicate_of: list[str]  # [status, name] of the capture with the same sha256
    catalog_restored: str  # a location re-listed in the catalog
    anchor_event: str  # how the anchor log names the commit ("archived", "requeued" ...)
    # ingest
    reader: str
    markerset: str | None
    parameters: dict[str, dict[str, Any]]  # every stage's parameters (flows.stages.stage_parameters)
    frames: int
    points: int
    rate: float  # Hz
    # validate
    validation_status: str
    warnings: list[str]
    # export
    provenance: dict[str, Any]  # the derived version's record (schemas/provenance.py)
    # every step
    stages: dict[str, dict[str, Any]]  # stage name -> its log entry (status, seconds, note, summary)
    error: dict[str, Any]  # why the capture is refused: it goes to quarantine with this reason
