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


def print_results_table(results: list[dict[str, Any]], out=sys.stdout) -> None:
    width = max((len(r["path"]) for r in results), default=4)
    width = min(width, 70)
    print(f"{'file':{width}}  {'status':11}  {'reader':12}  {'frames':>6}  {'points':>6}  {'rate':>7}", file=out)
    for r in results:
        path = r["path"] if len(r["path"]) <= width else "..." + r["path"][-(width - 3):]
        rate = f"{r['rate']:.2f}" if r.get("rate") else "-"
        print(f"{path:{width}}  {r['status']:11}  {(r.get('reader') or '-'):12}  "
              f"{r.get('frames') if r.get('frames') is not None else '-':>6}  "
              f"{r.get('points') if r.get('points') is not None else '-':>6}  {rate:>7}", file=out)
        for e in r.get("errors", []):
            print(f"    error: {e}", file=out)
    counts = {s: sum(r["status"] == s for r in results) for s in ("archived", "quarantined", "duplicate", "failed")}
    print(f"{len(results)} files: {counts['archived']} archived, {counts['quarantined']} quarantined, "
          f"{counts['duplicate']} duplicates, {counts['failed']} failed (kept under failed/, retried next time)",
          file=out)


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
        batch_flow(run_folder=str(folder), archive_root=str(args.archive.resolve()), run_name=folder.name,
                   dask_workers=args.dask_workers, dask_address=args.dask_address)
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


def cmd_verify(args: argparse.Namespace) -> int:
    from archive.fixity import format_report, verify_archive

    if not _require_archive("verify", args.archive):
        return 2
    report = verify_archive(args.archive)
    if args.json:
        json.dump(report.to_dict(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    return 0 if report.ok else 1


def cmd_query(args: argparse.Namespace) -> int:
    from archive import catalog

    if not _require_archive("query", args.archive):
        return 2
    try:
        columns, rows = catalog.query(args.archive, args.sql)
    except Exception as exc:  # DuckDB's parser and binder errors, shown as they are
        print(f"mocap-archive query: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(catalog.format_json(columns, rows) if args.json else catalog.format_table(columns, rows))
    return 0


def cmd_catalog(args: argparse.Namespace) -> int:
    from archive import catalog

    if not _require_archive("catalog", args.archive):
        return 2
    tables = catalog.rebuild(args.archive)
    for name, table in sorted(tables.items()):
        print(f"{name}: {table.num_rows} rows")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from archive.qc import qc_report_path

    try:
        path = qc_report_path(args.archive, args.capture_id)
    except FileNotFoundError as exc:
        print(f"mocap-archive report: {exc}", file=sys.stderr)
        return 2
    print(path)
    if args.open:
        import webbrowser

        webbrowser.open(path.as_uri())
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from flows.compare import markdown_report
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
    from synthetic.session import write_session

    folder = write_session(Path(args.out), seed=args.seed, n_trials=args.trials)
    print(folder)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from flows.demo import run_demo

    return run_demo(Path(args.out), seed=args.seed, n_trials=args.trials)


def cmd_requeue(args: argparse.Namespace) -> int:
    from flows.requeue import requeue_command

    return requeue_command(args.archive, args.sha256, args.all_quarantined, args.json)


def _add_worker_options(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument("--dask-workers", type=int, default=0, metavar="N",
                       help="run the captures of the whole batch on a local Dask cluster of N worker processes "
                            "(default: one at a time in this process)")
    where.add_argument("--dask-address", metavar="tcp://HOST:PORT",
                       help="run them on an existing dask.distributed scheduler; every worker must see the "
                            "archive root at the same path")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mocap-archive", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("ingest", help="archive every C3D under the given paths")
    p.add_argument("paths", nargs="+", help="C3D files or folders (searched recursively)")
    p.add_argument("--archive", required=True, type=Path, help="archive root folder")
    p.add_argument("--json", action="store_true", help="print one JSON array, one object per file")
    _add_worker_options(p)
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("verify", help="re-hash every package; non-zero exit when anything changed")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("query", help="run SQL on the catalog (DuckDB)")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("sql", help="e.g. \"SELECT capture_id, performer FROM captures\"")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("catalog", help="rebuild the catalog from the bags alone")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("--rebuild", action="store_true", required=True)
    p.set_defaults(func=cmd_catalog)

    p = sub.add_parser("report", help="print the path of a capture's QC report")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("capture_id")
    p.add_argument("--open", action="store_true", help="also open it in a browser")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("compare", help="compare the dense72 skeleton with its core30 subset on one take")
    p.add_argument("static", type=Path, help="static trial C3D")
    p.add_argument("dynamic", type=Path, help="dynamic trial C3D (same take, dense72 labels)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--full", default="dense72")
    p.add_argument("--subset", default="core30")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("serve", help="run the nightly ingest and weekly fixity schedules on this machine")
    p.add_argument("--inbox", required=True, type=Path)
    p.add_argument("--archive", required=True, type=Path)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("reprocess", help="redo the stages whose version or parameters changed")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("--dry-run", action="store_true", help="only list what is stale")
    p.add_argument("--json", action="store_true")
    _add_worker_options(p)
    p.set_defaults(func=cmd_reprocess)

    p = sub.add_parser("requeue", help="judge quarantined originals again with this version's code")
    p.add_argument("--archive", required=True, type=Path)
    p.add_argument("sha256", nargs="*", help="sha256 of each quarantined original to judge again")
    p.add_argument("--all-quarantined", action="store_true", help="every quarantined original")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_requeue)

    p = sub.add_parser("generate", help="write a synthetic ballet session (C3D + truth)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=9)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("demo", help="generate a ballet session and archive it")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--seed", type=int, default=2003)
    p.add_argument("--trials", type=int, default=9)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    _prefect_environment()
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
