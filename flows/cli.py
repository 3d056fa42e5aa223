"""Command-line interface: ``mocap-archive <subcommand>``.

Runs flows on Prefect's embedded server (a temporary local server with SQLite started
on first use), unless ``PREFECT_API_URL`` points at a real one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from flows.console import BROWSE_PORT, print_results_table


def _prefect_environment() -> None:
    # The archive machines are often offline: never phone home.
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_CLOUD_ENABLE_ORCHESTRATION_TELEMETRY", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # Logs go to stderr so that --json output on stdout stays parseable.
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    if not os.environ.get("PREFECT_API_URL"):
        # The embedded server is stopped as soon as the outermost flow run ends, often
        # while its task-run recorder is still flushing bookkeeping events; it then
        # logs cancellation tracebacks about its own, discarded, database. Flow and
        # task states and logs still reach the console through the client.
        os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
        # A first start in a new PREFECT_HOME builds the server's database; on a busy
        # machine that took longer than Prefect's default 20 s and the run failed before
        # it began. A scheduled ingest should wait instead.
        os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")


def _run_batch(command: str, flow_name: str, folder: Path, total: int, args: argparse.Namespace,
               what: str) -> list[dict[str, Any]]:
    """Run a planned batch on the run's one Prefect API with a progress bar; its results."""
    from flows import pipeline
    from flows.api import run_api
    from flows.batches import read_results
    from flows.progress import ProgressBar

    batch_flow = getattr(pipeline, flow_name)
    with run_api() as api, ProgressBar(total):
        print(f"mocap-archive {command}: {what}, run {folder.name}, Prefect API {api.url}", file=sys.stderr)
        # An override is a flow parameter only when given (ingest's --accept-flagged-samples).
        overrides = {"accept_flagged_samples": True} if getattr(args, "accept_flagged_samples", False) else {}
        batch_flow(run_folder=str(folder), archive_root=str(args.archive.resolve()), run_name=folder.name,
                   dask_workers=args.dask_workers, dask_address=args.dask_address, **overrides)
    return read_results(folder)


def cmd_ingest(args: argparse.Namespace) -> int:
    from flows.batches import plan_ingest

    missing = [p for p in args.paths if not Path(p).exists()]
    if missing:
        print(f"mocap-archive ingest: no such file or folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    # The batch is planned before Prefect is started: nothing to do answers at once.
    folder, total = plan_ingest([str(p) for p in args.paths], args.archive)
    if folder is None:
        print("mocap-archive ingest: no .c3d files found", file=sys.stderr)
        if args.json:
            sys.stdout.write("[]\n")
        return 0
    results = _run_batch("ingest", "archive_batch", folder, total, args, f"{total} files")
    if args.json:
        from flows.work import RESULT_KEYS

        json.dump([{k: r.get(k) for k in RESULT_KEYS} for r in results], sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print_results_table(results)
        print(f"archive: {Path(args.archive).resolve()}")
        print(f"results: {folder / 'results.jsonl'}")
    # Exit 0 when every file is accounted for (even quarantined); a failure on our side
    # (the original kept under failed/) is the tool failing, so it is non-zero.
    accounted = len(results) == total and not any(r["status"] == "failed" for r in results)
    return 0 if accounted else 1


def cmd_reprocess(args: argparse.Namespace) -> int:
    from flows.reprocess import dry_run_rows, plan_archive, plan_reprocess

    if not _require_archive("reprocess", args.archive):
        return 2
    # Planning reads capture.json files only; Prefect starts only when there is work.
    plans = plan_archive(str(args.archive))
    if args.dry_run:
        listed = dry_run_rows(plans)
        if args.json:
            json.dump(listed, sys.stdout, indent=2)
            sys.stdout.write("\n")
            return 0
        stale = [r for r in listed if r["stale"]]
        for r in stale:
            print(f"{r['capture_id']}: redo {', '.join(r['rerun'])}; reuse {', '.join(r['reuse']) or 'nothing'}")
        print(f"{len(stale)} of {len(listed)} captures stale")
        return 0
    folder, total = plan_reprocess(str(args.archive), plans)
    results = [] if folder is None else _run_batch(
        "reprocess", "reprocess_batch", folder, total, args, f"{total} of {len(plans)} captures stale")
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for r in results:
            if r["status"] != "reprocessed":
                print(f"{r['capture_id']}: {r['status']}: {'; '.join(r.get('errors', []))}")
                continue
            redone = [k for k, v in r["stages"].items() if v["status"] != "reused"]
            print(f"{r['capture_id']}: {r['previous']} -> {r['version_key']} (redone: {', '.join(redone)})")
        print(f"{sum(r['status'] == 'reprocessed' for r in results)} of {len(plans)} captures re-processed")
    return 0 if all(r["status"] == "reprocessed" for r in results) else 1


def _require_archive(command: str, archive: Path) -> bool:
    if not (archive / "captures").is_dir():
        print(f"mocap-archive {command}: {archive} is not an archive (no captures/)", file=sys.stderr)
        return False
    return True


# verify's exit status when every file checked out but the audit could not be filed.
EXIT_RECORD_NOT_WRITTEN = 3


def cmd_verify(args: argparse.Namespace) -> int:
    from archive import catalog
    from archive.fixity import format_report, verify_archive

    if not _require_archive("verify", args.archive):
        return 2
    record_to: Path | None = args.record_to
    if record_to is not None and (record_to.exists() or not record_to.parent.is_dir()):
        why = "already exists" if record_to.exists() else "is in a folder that does not exist"
        print(f"mocap-archive verify: --record-to {record_to} {why}", file=sys.stderr)
        return 2
    report = verify_archive(args.archive, record=False, anchor_existing=args.anchor_existing)
    not_written = None
    if record_to is not None:
        try:
            # "x": the record goes to a new file, never over an existing one.
            with open(record_to, "x", encoding="utf-8") as handle:
                json.dump(report.to_dict(), handle, indent=2, sort_keys=True)
                handle.write("\n")
        except OSError as exc:
            not_written = f"{record_to}: {exc.strerror or exc}"
    elif not args.no_record:
        try:
            catalog.record_audit(args.archive, report.to_dict())
        except OSError as exc:
            not_written = f"{args.archive}: {exc.strerror or exc}"
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    if not_written:
        print(f"mocap-archive verify: the audit record could not be written ({not_written}); "
              "the result above stands. Use --no-record, or --record-to FILE elsewhere.", file=sys.stderr)
    if not report.ok:
        return 1
    return EXIT_RECORD_NOT_WRITTEN if not_written or report.not_written else 0


def cmd_query(args: argparse.Namespace) -> int:
    from archive import catalog

    if not _require_archive("query", args.archive):
        return 2
    target, fmt = (args.csv, "csv") if args.csv is not None else (args.parquet, "parquet")
    if target is not None and (target.exists() or not target.parent.is_dir()):
        why = "already exists" if target.exists() else "is in a folder that does not exist"
        print(f"mocap-archive query: --{fmt} {target} {why}", file=sys.stderr)
        return 2
    try:
        if target is not None:
            n_rows = catalog.export_query(args.archive, args.sql, target, fmt)
        else:
            columns, rows = catalog.query(args.archive, args.sql)
    except catalog.QueryRefused as exc:
        print(f"mocap-archive query: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # DuckDB's parser and binder errors, shown as they are
        print(f"mocap-archive query: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    if target is not None:
        print(f"{n_rows} row{'s' if n_rows != 1 else ''} written to {target}", file=sys.stderr)
        return 0
    print(catalog.format_json(columns, rows) if args.json else catalog.format_table(columns, rows))
    return 0


def cmd_catalog(args: argparse.Namespace) -> int:
    from archive import catalog

    if not _require_archive("catalog", args.archive):
        return 2
    if args.rebuild:
        tables = catalog.rebuild(args.archive)
        for name, table in sorted(tables.items()):
            print(f"{name}: {table.num_rows} rows")
        return 0
    writable = catalog.is_writable(args.archive)
    if args.compact and not writable:
        print(f"mocap-archive catalog: {args.archive} is not writable here: nothing compacted", file=sys.stderr)
        return 2
    # Without --rebuild: bring the catalog up to date cheaply and say what is in it.
    folded = catalog.apply_journal(args.archive) if writable else 0
    if args.compact:
        segments = catalog.compact(args.archive)
        print(f"tables written afresh: {segments} segment{'' if segments == 1 else 's'} folded in")
    tables = catalog.load(args.archive)
    captures = tables["captures"].to_pylist()
    print(f"catalog of {args.archive.resolve()}")
    for key in ("status", "fixity_status", "validation_status"):
        counts: dict[str, int] = {}
        for row in captures:
            counts[str(row[key])] = counts.get(str(row[key]), 0) + 1
        print(f"  {key}: " + (", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "none"))
    print("  tables: " + ", ".join(f"{name} {table.num_rows}" for name, table in tables.items()))
    audits = tables["audits"].to_pylist()
    if audits:
        last = audits[-1]
        print(f"  last fixity audit: {last['finished_utc']}, {last['n_checked']} checked, "
              f"{last['n_problems']} problem(s)")
    if folded:
        print(f"  {folded} pending journal entr{'y' if folded == 1 else 'ies'} folded in")
    elif catalog.has_pending(args.archive):
        print("  pending journal entries shown but not folded in (the archive is not writable here)")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from archive.store import refused_folder

    if not (args.archive / "captures" / args.capture_id).is_dir():
        folder = refused_folder(args.archive, args.capture_id)
        if folder is not None:
            # Refused or failed originals have no QC page: their report says why.
            from archive.catalog import quarantine_row

            status = "quarantined" if folder.parent.name == "quarantine" else "failed"
            reason = quarantine_row(folder, status)["quarantine_reason"] or "no reason recorded"
            print(f"mocap-archive report: {args.capture_id} was {status}, not archived: {reason[:300]}",
                  file=sys.stderr)
            path = folder / "report.json"
            print(path)
            return _open_report(path) if args.open else 0
    from archive.qc import qc_report_path

    try:
        path = qc_report_path(args.archive, args.capture_id)
    except FileNotFoundError as exc:
        print(f"mocap-archive report: {exc}", file=sys.stderr)
        return 2
    print(path)
    return _open_report(path) if args.open else 0


def _open_report(path: Path) -> int:
    import webbrowser

    # Without a display, webbrowser either finds nothing or starts a console browser
    # that takes over the terminal; neither opens the page for the person asking.
    headless = sys.platform.startswith("linux") and not any(
        os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "BROWSER"))
    if headless or not webbrowser.open(path.as_uri()):
        print(f"mocap-archive report: no browser or display available to open it; the file is {path}",
              file=sys.stderr)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    out = args.out
    # A rerun into the folder of an earlier comparison replaces that comparison; any
    # other non-empty folder may hold someone's files of the same names.
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "compare.json").is_file())):
        print(f"mocap-archive compare: {out} is not empty and holds no earlier comparison; "
              "give --out a new or empty folder", file=sys.stderr)
        return 2
    from flows.compare import check_compare_inputs, markdown_report
    from schemas.errors import InputFileError

    try:
        check_compare_inputs(args.static, args.dynamic, full=args.full, subset=args.subset)
    except (InputFileError, KeyError) as exc:
        print(f"mocap-archive compare: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        return 2
    from flows.deployments import compare_markersets_flow

    numbers = compare_markersets_flow(static=str(args.static), dynamic=str(args.dynamic), out_dir=str(args.out),
                                      full=args.full, subset=args.subset)
    print(markdown_report(numbers))
    print(f"report: {Path(args.out).resolve() / 'compare.html'}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from flows.deployments import serve

    serve(str(args.inbox.resolve()), str(args.archive.resolve()))
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from synthetic.session import session_folder, write_session

    # Writing a session replaces its trials: never over a folder that is already there.
    target = session_folder(args.out, args.seed)
    if target.exists():
        print(f"mocap-archive generate: {target} already exists; remove it or choose another --out or --seed",
              file=sys.stderr)
        return 2
    folder = write_session(Path(args.out), seed=args.seed, n_trials=args.trials)
    print(folder)
    return 0


def cmd_browse(args: argparse.Namespace) -> int:
    from flows.browse import serve

    return serve(args.archive, args.port)


def cmd_site(args: argparse.Namespace) -> int:
    from flows.browse import build_site

    return build_site(args.archive, args.out)


def cmd_demo(args: argparse.Namespace) -> int:
    from flows.demo import run_demo

    return run_demo(Path(args.out), seed=args.seed, n_trials=args.trials)


def cmd_requeue(args: argparse.Namespace) -> int:
    from flows.requeue import requeue_command

    return requeue_command(args.archive, args.sha256, args.all_quarantined, args.json,
                           accept_flagged_samples=args.accept_flagged_samples, inbox=args.inbox)


def _add_worker_options(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument("--dask-workers", type=int, default=0, metavar="N",
                       help="run the captures of the whole batch on a local Dask cluster of N worker processes "
                            "(default: one at a time in this process)")
    where.add_argument("--dask-address", metavar="tcp://HOST:PORT",
                       help="run them on an existing dask.distributed scheduler; every worker must see the "
                            "archive root at the same path")


DESCRIPTION = """\
Archive optical motion capture (C3D) of dance as BagIt packages: originals kept
byte-for-byte, every derived file (BVH, glTF, OpenEXR, Parquet, QC page) traceable to
the stage versions and parameters that made it. Flows run on a temporary local Prefect
server unless PREFECT_API_URL points at a real one."""

ARCHIVE_HELP = "archive root folder (holds captures/, quarantine/, catalog.parquet)"
JSON_HELP = "print JSON on stdout instead of a table (logs stay on stderr)"


def version_text() -> str:
    """The package version and each stage's algorithm version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        package = version("mocap-archive")
    except PackageNotFoundError:
        package = "unknown (not installed)"
    from flows.stages import STAGES

    return f"mocap-archive {package}\nstages: " + ", ".join(f"{s.name} {s.version}" for s in STAGES)


class _VersionAction(argparse.Action):
    """--version, computed only when asked: the stage versions import every stage."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        print(version_text())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mocap-archive", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_VersionAction,
                        help="print the package version and the stage versions, then exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("ingest", help="archive every C3D under the given paths")
    p.add_argument("paths", nargs="+", help="C3D files or folders (searched recursively)")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP + "; created when absent")
    p.add_argument("--json", action="store_true", help="print one JSON array, one object per file")
    p.add_argument("--accept-flagged-samples", action="store_true",
                   help="archive the samples the recorder flagged invalid (residual < 0) whose coordinates are "
                        "plausible, coded 254 flagged-invalid, never as measured; recorded in provenance")
    _add_worker_options(p)
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("verify", help="re-hash every package; non-zero exit when anything changed",
                       description="Re-hash every bag and every quarantined or failed original. Exit 0 when all "
                                   "match, 1 when anything changed, is missing or extra, "
                                   f"{EXIT_RECORD_NOT_WRITTEN} when all match but the audit record (or an "
                                   "anchor) could not be written (e.g. a read-only or full archive).")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("--json", action="store_true", help=JSON_HELP)
    record = p.add_mutually_exclusive_group()
    record.add_argument("--no-record", action="store_true",
                        help="do not file the audit in the archive (for a read-only archive)")
    record.add_argument("--record-to", type=Path, metavar="FILE",
                        help="write the audit record as JSON to FILE (a new file) instead of into the archive")
    p.add_argument("--anchor-existing", action="store_true",
                   help="anchor every bag that has no anchor yet and passes (an archive from before "
                        "anchoring); without it such bags fail the audit")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("query", help="run SQL on the catalog (DuckDB)",
                       description="Run one reading SQL statement (DuckDB dialect) on the catalog's tables: "
                                   "captures (also as catalog), derived, sessions, performers, pieces, audits, "
                                   "fixity_problems. Statements that would change anything are refused.")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("sql", help="e.g. \"SELECT capture_id, performer FROM captures\"")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help=JSON_HELP)
    out.add_argument("--csv", type=Path, metavar="OUT", help="write the result to OUT (a new file) as CSV")
    out.add_argument("--parquet", type=Path, metavar="OUT", help="write the result to OUT (a new file) as Parquet")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("catalog", help="summarise the catalog, or rebuild it from the bags alone")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--rebuild", action="store_true",
                      help="rebuild every table from the bags, quarantine and audit records (default: fold "
                           "pending entries in and print a summary)")
    mode.add_argument("--compact", action="store_true",
                      help="fold pending entries in, then write the tables afresh with every segment "
                           "(catalog/segments/) folded in, so that catalog.parquet read on its own is complete")
    p.set_defaults(func=cmd_catalog)

    p = sub.add_parser("report", help="print the path of a capture's QC report")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("capture_id", help="a capture id as ingest printed it (a quarantined one too) or a sha256")
    p.add_argument("--open", action="store_true", help="also open it in a browser")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("browse", help="serve the catalogue and a page per capture on 127.0.0.1 (read-only)")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("--port", type=int, default=BROWSE_PORT,
                   help="port on 127.0.0.1; 0 takes a free one (default: %(default)s)")
    p.set_defaults(func=cmd_browse)

    p = sub.add_parser("site", help="write the browse pages as a static site that works from file://")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("--out", required=True, type=Path, help="folder for the site (new, empty, or an earlier site's)")
    p.set_defaults(func=cmd_site)

    p = sub.add_parser("compare", help="compare the dense72 skeleton with its core30 subset on one take")
    p.add_argument("static", type=Path, help="static trial C3D")
    p.add_argument("dynamic", type=Path, help="dynamic trial C3D (same take, dense72 labels)")
    p.add_argument("--out", required=True, type=Path,
                   help="folder for compare.html, .md, .json and plots (new, empty, or an earlier comparison's)")
    p.add_argument("--full", default="dense72", help="the full marker set (default: %(default)s)")
    p.add_argument("--subset", default="core30", help="the subset marker set (default: %(default)s)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("serve", help="run the nightly ingest and weekly fixity schedules on this machine")
    p.add_argument("--inbox", required=True, type=Path, help="folder the nightly ingest reads sessions from")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("reprocess", help="redo the stages whose version or parameters changed")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("--dry-run", action="store_true", help="only list what is stale")
    p.add_argument("--json", action="store_true", help=JSON_HELP)
    _add_worker_options(p)
    p.set_defaults(func=cmd_reprocess)

    p = sub.add_parser("requeue", help="judge quarantined originals again with this version's code")
    p.add_argument("--archive", required=True, type=Path, help=ARCHIVE_HELP)
    p.add_argument("sha256", nargs="*", help="sha256 of each quarantined original to judge again")
    p.add_argument("--all-quarantined", action="store_true", help="every quarantined original")
    p.add_argument("--inbox", type=Path, default=None,
                   help="the inbox the originals were delivered under: a refused session.yaml is read again "
                        "from its folder there (the archive keeps paths relative to the inbox)")
    p.add_argument("--accept-flagged-samples", action="store_true",
                   help="archive samples the recorder flagged invalid whose coordinates are plausible, "
                        "coded flagged-invalid (254), never as measured; recorded in provenance")
    p.add_argument("--json", action="store_true", help=JSON_HELP)
    p.set_defaults(func=cmd_requeue)

    p = sub.add_parser("generate", help="write a synthetic ballet session (C3D + truth)")
    p.add_argument("--out", required=True, type=Path,
                   help="folder to write the session folder synthetic_s<SEED> into")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed; the same seed gives byte-identical files (default: %(default)s)")
    p.add_argument("--trials", type=int, default=9,
                   help="number of dynamic trials besides the static one (default: %(default)s)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("demo", help="generate a ballet session and archive it")
    p.add_argument("--out", type=Path, default=Path("out/demo"),
                   help="folder for inbox/ and archive/: new, empty, or an earlier demo's (default: %(default)s)")
    p.add_argument("--seed", type=int, default=2003, help="random seed of the session (default: %(default)s)")
    p.add_argument("--trials", type=int, default=9, help="number of dynamic trials (default: %(default)s)")
    p.set_defaults(func=cmd_demo)
    return parser


# Options naming folders the command reads or writes: a file there is a mistake.
_FOLDER_OPTIONS = ("archive", "inbox")


def _folder_options_problem(args: argparse.Namespace) -> str | None:
    for name in _FOLDER_OPTIONS:
        path = getattr(args, name, None)
        if path is None:
            continue
        if path.exists() and not path.is_dir():
            return f"--{name} {path} is a file, not a folder"
        if not path.exists() and any(parent.exists() and not parent.is_dir() for parent in path.parents):
            return f"--{name} {path} is inside a file, not a folder"
    return None


def main(argv: list[str] | None = None) -> int:
    _prefect_environment()
    args = build_parser().parse_args(argv)
    # Checked before any command runs (and before Prefect is imported): one line, not a
    # traceback from deep inside a flow.
    problem = _folder_options_problem(args)
    if problem:
        print(f"mocap-archive {args.command}: {problem}", file=sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
