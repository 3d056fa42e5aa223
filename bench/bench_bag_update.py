"""What adding a derived version to an archived bag costs, as its versions pile up.

    .venv/bin/python bench/bench_bag_update.py [--versions 12] [--files 28] [--file-kib 900]
        [--out bench/results_bag_update.md]

One package is archived the way the ingest flow does (stage the original, a first
derived version, bag, commit), with derived versions shaped like a 12 s trial's (28
files, about 25 MB). Then ``--versions`` more are added one after another with
``archive.bagging.add_derived_version``, each a copy of the one before with every file
changed. Each addition is timed, and so, in the same process right after it, is the
baseline: a sha256 of every payload file of the bag as it stands (what an update that
re-hashed the whole bag would read). A re-process of the archive pays one addition per
capture, so the first column is its cost per capture at each count of versions.

Also timed: how long each addition holds the archive lock (every writer of the archive,
on every worker, waits while it is held, so a unit of U seconds that holds it L seconds
lets at most U / L workers write without queueing), and the catalog's read of the
package's rows after it (``archive.catalog.capture_rows``, paid for each capture by every
catalog fold during a run).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from archive import bagging, catalog
from archive.bagging import add_derived_version, make_package_bag
from archive.layout import derived_version
from archive.store import ArchiveStore
from schemas.hashing import sha256_of_file


def _first_package(root: Path, files: int, file_bytes: int) -> tuple[Path, str]:
    rng = np.random.default_rng(14)
    store = ArchiveStore(root)
    source = root.parent / "inbox" / "trial01.c3d"
    source.parent.mkdir(parents=True)
    source.write_bytes(rng.bytes(400_000))
    staged = store.stage_original(source)
    key = "v-0001"
    first = staged.staging_dir / "data" / "derived" / key
    first.mkdir(parents=True)
    for i in range(files):
        (first / f"file{i:02d}.bin").write_bytes(rng.bytes(file_bytes))
    record = {"capture_id": staged.capture_id, "sha256": staged.sha256,
              "original": f"data/original/{staged.original.name}", "source_path": str(source),
              "session": {"kind": "loose"}, "validation_status": "ok",
              "derived": {key: {"chain": [], "created_utc": "2026-01-01T00:00:00Z"}}}
    make_package_bag(staged.staging_dir, record)
    return store.commit(staged, record), key


def _hash_payload_seconds(package: Path) -> float:
    started = time.perf_counter()
    for path in sorted((package / "data").rglob("*")):
        if path.is_file():
            sha256_of_file(path)
    return time.perf_counter() - started


def _timing_the_archive_lock(held: list[float]):
    """``archive_lock`` as bagging calls it, appending to ``held`` how long each outermost
    exclusive hold lasted."""
    real = bagging.archive_lock
    depth = [0]

    @contextlib.contextmanager
    def timed(root, **kwargs):
        with real(root, **kwargs):
            depth[0] += 1
            started = time.perf_counter()
            try:
                yield
            finally:
                depth[0] -= 1
                if depth[0] == 0 and not kwargs.get("shared"):
                    held.append(time.perf_counter() - started)
    return timed


def measure(versions: int, files: int, file_bytes: int) -> list[dict[str, float]]:
    work = Path(tempfile.mkdtemp(prefix="bench-bag-update-"))
    held: list[float] = []
    real_lock, bagging.archive_lock = bagging.archive_lock, _timing_the_archive_lock(held)
    try:
        root = work / "archive"
        package, latest = _first_package(root, files, file_bytes)
        rows = []
        for n in range(2, versions + 2):
            outputs = root / ".staging" / f"new-{n}"
            shutil.copytree(derived_version(package, latest), outputs)
            for path in outputs.iterdir():
                path.write_bytes(path.read_bytes()[:-1] + bytes([n % 256]))
            key = f"v-{n:04d}"
            held.clear()
            started = time.perf_counter()
            add_derived_version(root, package.name, outputs, key, {"chain": [], "created_utc": "2026-01-01T00:00:00Z"})
            add_s = time.perf_counter() - started
            lock_s = sum(held)
            started = time.perf_counter()
            catalog.capture_rows(package)
            rows_s = time.perf_counter() - started
            rows.append({"version": n, "add_s": add_s, "lock_s": lock_s, "rows_s": rows_s,
                         "full_hash_s": _hash_payload_seconds(package)})
            latest = key
            print(f"version {n}: {add_s * 1000:.0f} ms, lock held {lock_s * 1000:.0f} ms", file=sys.stderr)
        return rows
    finally:
        bagging.archive_lock = real_lock
        shutil.rmtree(work, ignore_errors=True)


def format_markdown(rows: list[dict[str, float]], args: argparse.Namespace, command: str) -> str:
    mb = args.files * args.file_kib / 1024
    lines = ["# Adding a derived version to a bag", "",
             f"`{command}`, {time.strftime('%Y-%m-%d', time.gmtime())}: one package, derived versions of "
             f"{args.files} files of {args.file_kib} KiB ({mb:.0f} MiB) each, added one after another.", "",
             "Add: `add_derived_version` (clone, manifests, bagit tag files, swap, anchor). Full re-hash: a "
             "sha256 of every payload file of the bag after it, timed right after (the baseline: what an "
             "update re-hashing the whole bag reads). Lock held: the part of the add that holds the archive "
             "lock. Catalog rows: `catalog.capture_rows` of the package after the add.", "",
             "| version added | add (ms) | lock held (ms) | catalog rows (ms) | full re-hash (ms) "
             "| add / full re-hash | add / add of the 2nd |",
             "|---:|---:|---:|---:|---:|---:|---:|"]
    first = rows[0]["add_s"]
    for r in rows:
        lines.append(f"| {r['version']} | {r['add_s'] * 1000:.0f} | {r['lock_s'] * 1000:.0f} "
                     f"| {r['rows_s'] * 1000:.1f} | {r['full_hash_s'] * 1000:.0f} | "
                     f"{r['add_s'] / r['full_hash_s']:.2f} | {r['add_s'] / first:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--versions", type=int, default=12)
    parser.add_argument("--files", type=int, default=28)
    parser.add_argument("--file-kib", type=int, default=900)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    rows = measure(args.versions, args.files, args.file_kib * 1024)
    command = ".venv/bin/python bench/bench_bag_update.py " + " ".join(sys.argv[1:])
    text = format_markdown(rows, args, command.strip())
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
