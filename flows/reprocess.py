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
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.context import get_run_context

from archive import bagging, catalog
from archive.store import ArchiveStore, latest_version_key, write_json_atomic
from flows import stages
from schemas.provenance import version_key


def plan_capture(package: Path) -> dict[str, Any]:
    """What re-processing one archived capture would do (nothing when up to date)."""
    record = json.loads((package / "capture.json").read_text())
    latest = latest_version_key(record)
    stored_chain = record["derived"][latest]["chain"]
    stored = record["derived"][latest].get("parameters", {})
    parameters = stages.stage_parameters(markerset=record.get("markerset"), sha256=record["sha256"],
                                         static_sha256=stored.get("gapfill", {}).get("reference_sha256"))
    chain = stages.stage_chain(parameters)
    new_key = version_key(record["sha256"], chain)
    names = [rec["stage"] for rec in chain]
    first_stale = next((i for i, (old, new) in enumerate(zip(stored_chain, chain, strict=False)) if old != new),
                       None if len(stored_chain) == len(chain) else min(len(stored_chain), len(chain)))
    if new_key in record["derived"]:
        first_stale = None
    return {
        "capture_id": record["capture_id"], "package": str(package), "role": record.get("role"),
        "static_capture_id": record.get("static_capture_id"), "latest": latest, "new_key": new_key,
        "stale": first_stale is not None,
        "reuse": names[:first_stale] if first_stale is not None else names,
        "rerun": names[first_stale:] if first_stale is not None else [],
        "parameters": parameters, "chain": chain,
    }


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _latest_dir(package: Path) -> Path:
    record = json.loads((package / "capture.json").read_text())
    return package / "data" / "derived" / latest_version_key(record)


@task(name="reprocess-capture", retries=1, retry_delay_seconds=1)
def reprocess_capture(plan: dict[str, Any], archive_root: str, flow_run_id: str | None) -> dict[str, Any]:
    """Redo the stale stages of one capture into a new derived directory."""
    store = ArchiveStore(archive_root)
    package = Path(plan["package"])
    record = json.loads((package / "capture.json").read_text())
    old_dir = package / "data" / "derived" / plan["latest"]
    static_work = None
    if plan.get("static_capture_id"):
        static_work = str(_latest_dir(store.capture_dir(plan["static_capture_id"])))
    elif plan.get("role") == "static":
        static_work = None  # the static trial calibrates on its own (new) outputs
    holding = Path(tempfile.mkdtemp(dir=store.staging, prefix="reprocess-"))
    work = holding / plan["new_key"]
    work.mkdir()
    stage_log: dict[str, Any] = {}
    for name in plan["reuse"]:
        for file_name in stages.STAGE_BY_NAME[name].outputs:
            if (old_dir / file_name).exists():
                _link_or_copy(old_dir / file_name, work / file_name)
        stage_log[name] = {"status": "reused", "from": plan["latest"]}
    provenance = stages.capture_provenance(
        sha256=record["sha256"], original_name=Path(record["original"]).name, parameters=plan["parameters"],
        markerset=record.get("markerset"), reader=record.get("reader"), session=record.get("session"),
        flow_run_id=flow_run_id)
    context = {"original": str(package / record["original"]), "static_work": static_work,
               "markerset": record.get("markerset"), "parameters": plan["parameters"], "provenance": provenance,
               "title": f"QC report: {Path(record['original']).name}",
               "facts": {"capture id": plan["capture_id"], "version key": plan["new_key"]}}
    for name in plan["rerun"]:
        outcome = stages.run_named_stage(name, work, context)
        stage_log[name] = {"status": outcome.status, "seconds": round(outcome.seconds, 4), "note": outcome.note}
    provenance["stages"] = stage_log
    write_json_atomic(work / "provenance.json", provenance)
    entry = {"chain": plan["chain"], "parameters": plan["parameters"], "created_utc": provenance["created_utc"],
             "stages": stage_log, "previous": plan["latest"], "sequence": len(record["derived"])}
    bagging.add_derived_version(archive_root, plan["capture_id"], work, plan["new_key"], entry)
    shutil.rmtree(holding, ignore_errors=True)
    catalog.record_capture(archive_root, plan["capture_id"])
    return {"capture_id": plan["capture_id"], "version_key": plan["new_key"], "previous": plan["latest"],
            "stages": stage_log}


def plan_archive(archive_root: str) -> list[dict[str, Any]]:
    """Plans for every archived capture, static trials first (others calibrate on them)."""
    store = ArchiveStore(archive_root)
    plans = [plan_capture(p) for p in sorted(store.captures.iterdir()) if (p / "capture.json").exists()]
    return sorted(plans, key=lambda plan: (plan["role"] != "static", plan["capture_id"]))


@flow(name="reprocess", log_prints=True)
def reprocess(archive_root: str, dry_run: bool = False) -> list[dict[str, Any]]:
    """List what is stale and, unless ``dry_run``, redo it. Returns one entry per capture."""
    logger = get_run_logger()
    run_id = str(get_run_context().flow_run.id)
    plans = plan_archive(archive_root)
    stale = [p for p in plans if p["stale"]]
    logger.info("%d captures, %d stale", len(plans), len(stale))
    for p in stale:
        logger.info("%s: redo %s, reuse %s", p["capture_id"], ", ".join(p["rerun"]), ", ".join(p["reuse"]) or "nothing")
    if dry_run:
        return [{k: p[k] for k in ("capture_id", "stale", "rerun", "reuse", "latest", "new_key")} for p in plans]
    results = []
    statics = [p for p in stale if p["role"] == "static"]
    others = [p for p in stale if p["role"] != "static"]
    for p in statics:
        results.append(reprocess_capture(p, archive_root, run_id))
    futures = [reprocess_capture.submit(p, archive_root, run_id) for p in others]
    results += [f.result() for f in futures]
    logger.info("re-processed %d captures", len(results))
    return results
