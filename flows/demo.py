"""The demo: generate a ballet session, archive it on Prefect's embedded server."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

# Written into the demo's folder so that a later run knows the folder is its own.
DEMO_MARKER = ".mocap-archive-demo"
# What a run of the demo creates in its folder, and so may replace on the next run.
DEMO_ENTRIES = ("inbox", "archive")


class DemoFolderError(RuntimeError):
    """The demo's output folder holds something the demo did not write."""


def prepare_demo_folder(out: Path) -> None:
    """Make ``out`` ready for a fresh demo run without touching anything else.

    A new or empty folder is used as it is. A folder with the demo's marker is the
    demo's own: only its ``inbox/`` and ``archive/`` are replaced, anything else kept.
    Any other non-empty folder (or a file) raises :class:`DemoFolderError`: the demo
    never deletes what it did not write.
    """
    if out.exists() and not out.is_dir():
        raise DemoFolderError(f"{out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / DEMO_MARKER).is_file():
            raise DemoFolderError(f"{out} is not empty and was not written by the demo; "
                                  "give --out a new or empty folder")
        for name in DEMO_ENTRIES:
            if (out / name).is_dir() and not (out / name).is_symlink():
                shutil.rmtree(out / name)
            elif (out / name).exists() or (out / name).is_symlink():
                raise DemoFolderError(f"{out / name} is not a folder the demo wrote; move it away first")
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_MARKER).write_text(
        "Written by `mocap-archive demo`. The next demo run into this folder replaces "
        f"{' and '.join(e + '/' for e in DEMO_ENTRIES)} and keeps everything else.\n")


def run_demo(out: Path, *, seed: int = 2003, n_trials: int = 9) -> int:
    """Write a synthetic session into ``out/inbox`` and ingest it into ``out/archive``.

    Each run starts from an empty inbox and archive so that the demo always shows a
    first ingest (see :func:`prepare_demo_folder` for what may be replaced). Returns
    the process exit code; 2 when ``out`` holds something the demo did not write.
    """
    out = out.resolve()
    try:
        prepare_demo_folder(out)
    except DemoFolderError as exc:
        print(f"mocap-archive demo: {exc}", file=sys.stderr)
        return 2
    # Prefect is imported only once the folder is known to be usable: a refusal is instant.
    from flows.api import run_api
    from flows.pipeline import archive_paths
    from synthetic.session import write_session

    inbox = out / "inbox"
    inbox.mkdir(parents=True)
    print(f"generating a ballet session (seed {seed}, 1 static + {n_trials} dynamic trials) ...", file=sys.stderr)
    session = write_session(inbox, seed=seed, n_trials=n_trials)
    with run_api():
        results = archive_paths(paths=[str(inbox)], archive_root=str(out / "archive"))
    from flows.console import BROWSE_PORT, print_results_table

    print_results_table(results)
    archive = out / "archive"
    print(f"\nsession generated:  {session}")
    print(f"ground truth:       {session / 'truth'}")
    print(f"archive:            {archive}")
    for r in results:
        if r["status"] == "archived":
            print(f"  {r['capture_id']}: {Path(r['derived_dir']) / 'qc.html'}")

    from archive import catalog
    from archive.fixity import format_report, verify_archive

    print("\nfixity audit of the new archive:")
    audit = verify_archive(archive)
    print("  " + format_report(audit).replace("\n", "\n  "))
    columns, rows = catalog.query(
        archive, "SELECT capture_id, marker_set, validation_status, n_derived FROM captures ORDER BY capture_id")
    print("\ncatalog (mocap-archive query):")
    print(catalog.format_table(columns, rows))
    print("\ntry:")
    print(f"  .venv/bin/mocap-archive query --archive {archive} "
          "\"SELECT performer, piece, COUNT(*) FROM captures GROUP BY ALL\"")
    print(f"  .venv/bin/mocap-archive verify --archive {archive}")
    print(f"  .venv/bin/mocap-archive reprocess --archive {archive} --dry-run")
    print(f"\nbrowse the archive (catalogue, a 3-D player per capture) at http://127.0.0.1:{BROWSE_PORT}/:")
    print(f"  .venv/bin/mocap-archive browse --archive {archive}")
    ok = all(r["status"] == "archived" for r in results) and audit.ok
    return 0 if ok else 1
