"""Re-processing: find archived captures whose outputs were made by older stage versions
or parameters, and redo exactly the stale stages, keeping earlier outputs in place.

A capture's derivation chain is the list of (stage, ALGORITHM_VERSION, parameters). The
first stage whose record differs from the current one is stale, and so is every stage
after it; the files of the stages before it are reused (hard links into the new derived
directory), not recomputed. The new directory is built under ``.staging`` and added to the
capture's bag by ``archive.bagging.add_derived_version`` (built beside the bag, swapped in
by rename); ``capture.json`` records it with the next ``sequence`` number.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from archive.store import ArchiveStore, latest_version_key
from flows import batches, stages
from schemas.provenance import version_key


def plan_capture(package: Path) -> dict[str, Any]:
    """What re-processing one archived capture would do (nothing when up to date)."""
    record = json.loads((package / "capture.json").read_text())
    latest = latest_version_key(record)
    stored_chain = record["derived"][latest]["chain"]
    stored = record["derived"][latest].get("parameters", {})
    # An override given at ingest stays with the capture: it is the archive's decision
    # on that file, not a setting of the code.
    parameters = stages.stage_parameters(markerset=record.get("markerset"), sha256=record["sha256"],
                                         static_sha256=stored.get("gapfill", {}).get("reference_sha256"),
                                         accept_flagged_samples=bool(
                                             stored.get("ingest", {}).get("accept_flagged_samples")))
    chain = stages.stage_chain(parameters)
    new_key = version_key(record["sha256"], chain)
    names = [rec["stage"] for rec in chain]
    first_stale = next((i for i, (old, new) in enumerate(zip(stored_chain, chain, strict=False)) if old != new),
                       None if len(stored_chain) == len(chain) else min(len(stored_chain), len(chain)))
    if new_key in record["derived"]:
        first_stale = None
    return {
        "capture_id": record["capture_id"], "package": str(package), "role": record.get("role"),
        "bytes": (package / record["original"]).stat().st_size if (package / record["original"]).is_file() else 0,
        "static_capture_id": record.get("static_capture_id"), "latest": latest, "new_key": new_key,
        "stale": first_stale is not None,
        "reuse": names[:first_stale] if first_stale is not None else names,
        "rerun": names[first_stale:] if first_stale is not None else [],
        "parameters": parameters, "chain": chain,
    }


def plan_archive(archive_root: str) -> list[dict[str, Any]]:
    """Plans for every archived capture, static trials first (others calibrate on them)."""
    store = ArchiveStore(archive_root)
    plans = [plan_capture(p) for p in sorted(store.captures.iterdir()) if (p / "capture.json").exists()]
    return sorted(plans, key=lambda plan: (plan["role"] != "static", plan["capture_id"]))


def reprocess_units(plans: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The stale plans as units of work: a static trial ahead of the captures
    calibrated on it, which follow it (``after``) when it is re-processed too."""
    stale = [p for p in plans if p["stale"]]
    statics = {p["capture_id"] for p in stale if p["role"] == "static"}
    units = []
    for index, plan in enumerate(stale):
        unit = {**plan, "index": index, "key": plan["capture_id"], "leads": plan["capture_id"] in statics}
        if plan.get("static_capture_id") in statics and plan["role"] != "static":
            unit["after"] = plan["static_capture_id"]
        units.append(unit)
    return units


DRY_RUN_KEYS = ("capture_id", "stale", "rerun", "reuse", "latest", "new_key")


def dry_run_rows(plans: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What a dry run reports of each plan."""
    return [{k: p[k] for k in DRY_RUN_KEYS} for p in plans]


def plan_reprocess(archive_root: str, plans: list[dict[str, Any]]) -> tuple[Path | None, int]:
    """The stale plans as a batch in a new run folder; (folder, count), no folder when
    nothing is stale."""
    return batches.plan_batch(archive_root, "reprocess", iter(reprocess_units(plans)))


def reprocess(archive_root: str, dry_run: bool = False, dask_workers: int = 0,
              dask_address: str | None = None) -> list[dict[str, Any]]:
    """List what is stale and, unless ``dry_run``, redo it on one executor for the
    whole archive. A dry run, or an archive with nothing stale, answers without
    Prefect. Returns one entry per capture (dry run) or per re-processed capture."""
    plans = plan_archive(archive_root)
    if dry_run:
        return dry_run_rows(plans)
    folder, _ = plan_reprocess(archive_root, plans)
    if folder is None:
        return []
    from flows.pipeline import reprocess_batch

    reprocess_batch(run_folder=str(folder), archive_root=str(Path(archive_root).resolve()), run_name=folder.name,
                    dask_workers=dask_workers, dask_address=dask_address)
    return batches.read_results(folder)
