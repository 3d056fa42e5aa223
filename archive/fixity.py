"""Fixity audits: re-hash every bag and every quarantined original, name what changed.

A bag is checked with ``bagit`` (every payload and tag file against its manifest);
when it fails, each file is diagnosed on its own so the report names it: ``changed``
(hash differs), ``missing`` (listed, not on disk) or ``extra`` (on disk, not listed).
A quarantined (or failed, awaiting retry) original is checked against the sha256 its
folder is named after.
Packages the catalog lists but the disk lacks are ``missing`` too.

Each bag's tagmanifest is held against its last line in the anchor log
(``audits/anchors.jsonl``, :mod:`archive.anchors`), written by the pipeline when it
made or changed the bag: a bag whose files agree with manifests that are not the
anchored ones was ``remanifested`` (a change laundered through new manifests); a bag
with no anchor is ``unanchored``; a log line edited, deleted or inserted breaks the
``chain``; a catalog whose hashes disagree with the log, or whose rows disagree with
the folders on disk, is a ``catalog`` problem. The audit (when, what was checked, what
failed, how long the anchor log was) is filed in the catalog; an audit that cannot be
filed (a read-only or full disk) still returns its result, saying what was not written.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
import uuid
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import bagit

from archive import anchors, catalog
from archive.anchors import LOG_LOCATION, TAGMANIFEST, Anchor, AnchorLog
from archive.catalog import archive_lock
from schemas.hashing import sha256_of_file

_SHA256 = re.compile(r"[0-9a-f]{64}")
_TAGMANIFEST = re.compile(r"tagmanifest-[a-z0-9]+\.txt")


@dataclass(frozen=True)
class FixityProblem:
    """One file that failed: ``path`` relative to the archive root; ``problem`` is
    ``changed``, ``missing``, ``extra``, ``invalid`` (not a readable bag or log line),
    ``remanifested`` (agrees with manifests that are not the anchored ones),
    ``unanchored`` (a bag the anchor log does not know), ``chain`` (a log line not
    chained to the one before) or ``catalog`` (the catalog disagrees with the disk or
    the log). With ``found`` alone, ``found`` says what is wrong."""

    location: str
    path: str
    problem: str
    expected: str | None = None
    found: str | None = None

    def describe(self) -> str:
        text = f"{self.problem.upper():8} {self.path}"
        if self.expected:
            text += f" (expected {self.expected}, found {self.found})"
        elif self.found:
            text += f": {self.found}"
        return text


# What each kind of problem means, printed under the list when one occurs.
_MEANING = {
    "remanifested": "its files agree with manifests made after the pipeline anchored the bag: a change "
                    "laundered through new manifests (the anchored hashes are in " + LOG_LOCATION + ")",
    "unanchored": "a bag the anchor log does not know: put in place outside the pipeline, or the log lost lines",
    "chain": "a line of the anchor log was edited, deleted or inserted",
    "catalog": "the catalog disagrees with the disk or the anchor log (e.g. rebuilt from a changed bag)",
}


@dataclass
class FixityReport:
    """The outcome of one audit. Times are UTC ISO 8601; ``n_bytes`` counts the bytes
    hashed; ``seconds`` is the wall-clock duration."""

    audit_id: str
    started_utc: str
    finished_utc: str = ""
    checked: list[str] = field(default_factory=list)
    n_files: int = 0
    n_bytes: int = 0
    seconds: float = 0.0
    problems: list[FixityProblem] = field(default_factory=list)
    # The anchor log as this audit read it ({"lines", "head_sha256"}): the next audit
    # checks that the log still begins with those lines.
    anchor_log: dict[str, Any] | None = None
    anchored: list[str] = field(default_factory=list)
    # What the audit could not write (its record, anchors, the catalog): the result stands.
    not_written: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["ok"] = self.ok
        return data


def _now() -> datetime:
    return datetime.now(UTC)


def _iso(moment: datetime) -> str:
    # Microseconds: audits are ordered by start time, and two may start in one second.
    return moment.isoformat(timespec="microseconds").replace("+00:00", "Z")


def _diagnose_bag(bag: bagit.Bag, location: str) -> list[FixityProblem]:
    """Each payload or tag file of a failing bag that differs from its manifests."""
    package = Path(bag.path)
    problems = []
    # Files listed but absent are found below, entry by entry.
    _, only_on_disk = bag.compare_manifests_with_fs()
    problems += [FixityProblem(location, f"{location}/{p}", "extra") for p in sorted(only_on_disk)]
    for rel, hashes in sorted(bag.entries.items()):
        path = package / rel
        if not path.is_file():
            problems.append(FixityProblem(location, f"{location}/{rel}", "missing"))
            continue
        for algorithm, expected in sorted(hashes.items()):
            with open(path, "rb") as handle:
                found = hashlib.file_digest(handle, algorithm).hexdigest()
            if found != expected.lower():
                problems.append(FixityProblem(location, f"{location}/{rel}", "changed", f"{algorithm}:{expected}",
                                              f"{algorithm}:{found}"))
    return problems


def _unlisted_tag_files(bag: bagit.Bag, location: str, listed: set[str] | None = None) -> list[FixityProblem]:
    """Tag files outside ``data/`` that no tagmanifest covers (bagit ignores them);
    ``listed``: the tag files to take as covered, instead of the tagmanifest's."""
    package = Path(bag.path)
    listed = set(bag.tagfile_entries()) if listed is None else listed
    extra = []
    for path in sorted(package.rglob("*")):
        rel = path.relative_to(package).as_posix()
        if path.is_file() and rel.split("/")[0] != "data" and rel not in listed and not _TAGMANIFEST.fullmatch(rel):
            extra.append(FixityProblem(location, f"{location}/{rel}", "extra"))
    return extra


def _original_matches_bag_info(bag: bagit.Bag, location: str) -> list[FixityProblem]:
    """The manifest's hash of the original must still be the one bag-info declares."""
    name, declared = bag.info.get("Original-File"), bag.info.get("Original-SHA256")
    if not isinstance(name, str) or not isinstance(declared, str):
        return []
    listed = bag.entries.get(f"data/original/{name}", {}).get("sha256")
    if listed == declared:
        return []
    return [FixityProblem(location, f"{location}/bag-info.txt", "changed",
                          f"Original-SHA256 {listed} (the manifest's)", f"Original-SHA256 {declared}")]


def _tagmanifest_matches_catalog(package: Path, location: str, expected: str | None) -> list[FixityProblem]:
    """The tagmanifest against the hash the catalog recorded when the bag was filed."""
    path = package / "tagmanifest-sha256.txt"
    if expected is None or not path.is_file():
        return []
    found = sha256_of_file(path)
    if found == expected:
        return []
    return [FixityProblem(location, f"{location}/tagmanifest-sha256.txt", "changed", f"sha256:{expected}",
                          f"sha256:{found}")]


def _diagnose_unopenable(package: Path, location: str, error: str) -> list[FixityProblem]:
    """A bag bagit cannot open: name the tag files that differ from the tagmanifest,
    read as plain text (``<sha256> <path>`` lines), else report the bag invalid."""
    problems = []
    manifest = package / "tagmanifest-sha256.txt"
    lines = manifest.read_text(errors="replace").splitlines() if manifest.is_file() else []
    for line in lines:
        parts = line.strip().split(maxsplit=1)
        if len(parts) != 2 or "/" in parts[1] or parts[1] == "..":
            continue
        path = package / parts[1]
        if not path.is_file():
            problems.append(FixityProblem(location, f"{location}/{parts[1]}", "missing"))
        elif (found := sha256_of_file(path)) != parts[0].lower():
            problems.append(FixityProblem(location, f"{location}/{parts[1]}", "changed", f"sha256:{parts[0]}",
                                          f"sha256:{found}"))
    return problems or [FixityProblem(location, location, "invalid", "a BagIt bag", error)]


def _against_anchor(package: Path, location: str, anchor: Anchor, consistent: bool) -> list[FixityProblem]:
    """The bag's tag files and tagmanifest against its last anchor.

    ``consistent``: the bag passed its own checks, so a difference from the anchor is a
    change carried through new manifests (``remanifested``), else ``changed``.
    """
    state = anchors.tagmanifest_state(package)
    if state is not None and state[0] == anchor.tagmanifest_sha256:
        return []
    kind = "remanifested" if consistent and state is not None else "changed"
    where = f"as anchored {anchor.utc}, {LOG_LOCATION} line {anchor.line}"
    problems = []
    for name in sorted(set(anchor.tag_files) | set(state[1] if state else ())):
        path, anchored = package / name, anchor.tag_files.get(name)
        if "/" in name or name in ("", "..", "."):
            continue
        if anchored is None:
            if path.is_file():
                problems.append(FixityProblem(location, f"{location}/{name}", kind,
                                              f"no such tag file ({where})", "one listed in the tagmanifest"))
        elif not path.is_file():
            problems.append(FixityProblem(location, f"{location}/{name}", "missing", f"sha256:{anchored} ({where})",
                                          "no file"))
        elif (found := sha256_of_file(path)) != anchored:
            problems.append(FixityProblem(location, f"{location}/{name}", kind, f"sha256:{anchored} ({where})",
                                          f"sha256:{found}"))
    if state is not None and not problems:
        problems.append(FixityProblem(location, f"{location}/{TAGMANIFEST}", kind,
                                      f"sha256:{anchor.tagmanifest_sha256} ({where})", f"sha256:{state[0]}"))
    return problems


def check_bag(
    package: Path, location: str, *, processes: int = 1, tagmanifest_sha256: str | None = None,
    anchor: Anchor | None = None,
) -> tuple[int, int, list[FixityProblem]]:
    """Re-hash one bag: (files checked, bytes checked, problems).

    ``anchor``, the bag's last line in the anchor log, is what its tag files and
    tagmanifest must be; without one, ``tagmanifest_sha256`` (from the catalog), when
    known, is checked instead.
    """
    problems = [] if anchor is not None else _tagmanifest_matches_catalog(package, location, tagmanifest_sha256)
    try:
        bag = bagit.Bag(str(package))
    except (bagit.BagError, ValueError, UnicodeDecodeError) as exc:
        problems += _diagnose_unopenable(package, location, str(exc))
        return 0, 0, problems + (_against_anchor(package, location, anchor, False) if anchor else [])
    sizes = [(package / rel).stat().st_size for rel in bag.entries if (package / rel).is_file()]
    if not (package / TAGMANIFEST).is_file():
        # One file gone, not every tag file unlisted; the anchor still knows the tag files.
        problems.append(FixityProblem(location, f"{location}/{TAGMANIFEST}", "missing"))
        if anchor is not None:
            problems += _unlisted_tag_files(bag, location, set(anchor.tag_files))
    else:
        problems += _unlisted_tag_files(bag, location)
    problems += _original_matches_bag_info(bag, location)
    try:
        bag.validate(processes=processes)
    except bagit.BagError as exc:
        found = _diagnose_bag(bag, location)
        problems += found or [FixityProblem(location, location, "invalid", "a valid bag", str(exc))]
    if anchor is not None:
        problems += _against_anchor(package, location, anchor, consistent=not problems)
    return len(bag.entries), sum(sizes), problems


def check_quarantine(folder: Path, location: str) -> tuple[int, int, list[FixityProblem]]:
    """Re-hash a quarantined original against its folder's sha256 name."""
    if not _SHA256.fullmatch(folder.name):
        return 0, 0, [FixityProblem(location, location, "extra", "a sha256-named folder", folder.name)]
    problems = []
    if not (folder / "report.json").is_file():
        problems.append(FixityProblem(location, f"{location}/report.json", "missing"))
    entries = sorted(p for p in folder.iterdir() if p.name != "report.json")
    problems += [FixityProblem(location, f"{location}/{p.name}", "extra") for p in entries if not p.is_file()]
    originals = [p for p in entries if p.is_file()]
    hashes = {p: sha256_of_file(p) for p in originals}
    if not originals:
        problems.append(FixityProblem(location, f"{location}/<original>", "missing", f"sha256:{folder.name}"))
    elif folder.name not in hashes.values():
        problems += [FixityProblem(location, f"{location}/{p.name}", "changed", f"sha256:{folder.name}", f"sha256:{h}")
                     for p, h in hashes.items()]
    else:
        problems += [FixityProblem(location, f"{location}/{p.name}", "extra")
                     for p, h in hashes.items() if h != folder.name]
    return len(originals), sum(p.stat().st_size for p in originals), problems


def _reason(exc: OSError) -> str:
    code = exc.errno if exc.errno is not None else next((a for a in exc.args if isinstance(a, int)), None)
    return exc.strerror or (os.strerror(code) if code is not None else str(exc))


def _catalog_tables(root: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The catalog's tables (None without a catalog) and, when they could not be
    brought up to date on disk, why not."""
    if not (root / catalog.CATALOG_FILE).exists():
        return None, None
    try:
        return catalog.load(root), None
    except OSError as exc:
        # A full disk or a quota stops the catalog folding its journal into the tables;
        # the audit goes on against the same catalog, assembled in memory.
        with archive_lock(root, shared=True):
            tables = catalog.current_in_memory(root)
        return tables, (f"the catalog was not brought up to date on disk ({_reason(exc)}); "
                        "checked as assembled in memory")


def _catalogued(tables: dict[str, Any] | None) -> dict[str, str | None]:
    """Location -> tagmanifest sha256 of everything the catalog lists."""
    if tables is None:
        return {}
    table = tables["captures"]
    return dict(zip(table.column("location").to_pylist(), table.column("tagmanifest_sha256").to_pylist(), strict=True))


def _current_anchor(log: AnchorLog, item: Path) -> Anchor | None:
    """The bag's last anchor, re-reading the log when it seems not to match: a writer
    may have anchored the bag after this audit first read the log."""
    anchor = log.latest.get(item.name)
    state = anchors.tagmanifest_state(item)
    if anchor is None or state is None or state[0] != anchor.tagmanifest_sha256:
        log.refresh()
        anchor = log.latest.get(item.name)
    return anchor


def _log_problems(root: Path, log: AnchorLog, n_bags: int, anchor_existing: bool) -> list[FixityProblem]:
    """The anchor log itself: each line against the chain, the whole against the
    length and head hash the last recorded audit saw."""
    problems = [FixityProblem(LOG_LOCATION, f"{LOG_LOCATION}:{p.line}", p.kind, found=p.text)
                for p in log.all_problems()]
    earlier = [a for a in catalog.read_audits(root) if isinstance(a.get("anchor_log"), dict)]
    seen = earlier[-1] if earlier else None
    if not log.exists:
        if seen is not None and seen["anchor_log"].get("lines"):
            problems.append(FixityProblem(LOG_LOCATION, LOG_LOCATION, "missing", found=(
                f"audit history missing: audit {seen['audit_id']} read {seen['anchor_log']['lines']} lines here")))
        elif n_bags and not anchor_existing:
            problems.append(FixityProblem(LOG_LOCATION, LOG_LOCATION, "missing", found=(
                f"audit history missing: the archive holds {n_bags} bag(s) but no anchor log (deleted, or an "
                "archive from before anchoring: `mocap-archive verify --anchor-existing` starts it)")))
        return problems
    if seen is not None:
        lines, head = seen["anchor_log"].get("lines"), seen["anchor_log"].get("head_sha256")
        if isinstance(lines, int) and lines > log.n_lines:
            problems.append(FixityProblem(LOG_LOCATION, LOG_LOCATION, "chain", found=(
                f"{log.n_lines} lines, {lines} when audit {seen['audit_id']} read it: lines were deleted")))
        elif isinstance(lines, int) and lines > 0 and log.line_hashes[lines - 1] != head:
            problems.append(FixityProblem(LOG_LOCATION, f"{LOG_LOCATION}:{lines}", "chain", found=(
                f"not the line audit {seen['audit_id']} read there (sha256 {head}): the log was rewritten")))
    return problems


def _catalog_against_log(log: AnchorLog, catalogued: dict[str, str | None]) -> list[FixityProblem]:
    """Catalog rows whose tagmanifest hash is not the one last anchored for the bag."""
    problems = []
    for location, recorded in sorted(catalogued.items(), key=lambda r: str(r[0])):
        kind, _, name = str(location).partition("/")
        anchor = log.latest.get(name) if kind == "captures" else None
        if anchor is not None and recorded is not None and recorded != anchor.tagmanifest_sha256:
            problems.append(FixityProblem(
                location, location, "catalog",
                f"tagmanifest sha256:{anchor.tagmanifest_sha256} ({LOG_LOCATION} line {anchor.line})",
                f"sha256:{recorded} in {catalog.CATALOG_FILE}"))
    return problems


def _anchor_existing(root: Path, report: FixityReport, candidates: dict[Path, str]) -> None:
    """Anchor bags that had no anchor and passed this audit, each only if its
    tagmanifest is still the one checked."""
    if not candidates:
        return
    try:
        with archive_lock(root, shared=True), anchors.appending(root) as log:
            for item, checked in sorted(candidates.items()):
                state = anchors.tagmanifest_state(item)
                if state is not None and state[0] == checked and log.append(item.name, item, "anchored-existing"):
                    report.anchored.append(f"captures/{item.name}")
    except OSError as exc:
        report.not_written.append(f"anchors of {len(candidates) - len(report.anchored)} bag(s) in "
                                  f"{root / LOG_LOCATION}: {_reason(exc)}")


def verify_archive(root: str | Path, *, processes: int = 1, record: bool = True,
                   anchor_existing: bool = False) -> FixityReport:
    """Re-hash every bag under ``captures/`` and every original kept under
    ``quarantine/`` and ``failed/``; hold each bag against its anchor, the anchor log
    against its chain, and the catalog against both the disk and the log.

    Each item is checked under the archive's shared lock (writers wait for one item at
    most, never for the whole audit). With ``record`` the audit is filed in the catalog
    (``audits/<audit_id>.json`` and the ``audits``, ``fixity_problems`` tables, and
    each capture's ``fixity_status``). ``anchor_existing`` anchors every bag that has
    no anchor yet and passed (an archive from before anchoring), listed in
    ``anchored``. ``processes`` > 1 hashes a bag's files in parallel. The report's
    ``ok`` is False when anything changed, is missing, extra, unanchored or
    inconsistent; what could not be written is in ``not_written``, never raised.
    """
    root = Path(root).resolve()
    started = _now()
    clock = time.perf_counter()
    report = FixityReport(audit_id=f"{started:%Y%m%dT%H%M%S.%fZ}-{uuid.uuid4().hex[:6]}", started_utc=_iso(started))
    tables, note = _catalog_tables(root)
    report.not_written += [note] if note else []
    catalogued = _catalogued(tables)
    log = AnchorLog.read(root)
    unanchored: dict[Path, str] = {}
    for kind in ("captures", "quarantine", "failed"):
        folder = root / kind
        for item in sorted(folder.iterdir()) if folder.is_dir() else []:
            location = f"{kind}/{item.name}"
            with archive_lock(root, shared=True):
                if not item.exists():
                    continue  # moved away by a writer meanwhile (e.g. a re-quarantine)
                if not item.is_dir():
                    report.problems.append(FixityProblem(location, location, "extra"))
                    continue
                if kind == "captures":
                    anchor = _current_anchor(log, item)
                    n_files, n_bytes, problems = check_bag(item, location, processes=processes,
                                                           tagmanifest_sha256=catalogued.get(location), anchor=anchor)
                    if anchor is None and (log.exists or anchor_existing):
                        state = anchors.tagmanifest_state(item)
                        if anchor_existing and not problems and state is not None:
                            unanchored[item] = state[0]
                        else:
                            problems.append(FixityProblem(location, location, "unanchored",
                                                          f"a line in {LOG_LOCATION}", "none"))
                else:
                    n_files, n_bytes, problems = check_quarantine(item, location)
            report.checked.append(location)
            report.n_files += n_files
            report.n_bytes += n_bytes
            report.problems += problems
    n_bags = sum(1 for loc in report.checked if loc.startswith("captures/"))
    report.problems += _log_problems(root, log, n_bags, anchor_existing)
    missing = set()
    for location in sorted(set(catalogued) - set(report.checked), key=str):
        if not (root / location).exists():
            report.problems.append(FixityProblem(location, location, "missing", "a package the catalog lists"))
            missing.add(location)
    for name, anchor in sorted(log.latest.items()):
        location = f"captures/{name}"
        if location not in missing and not (root / location).exists():
            report.problems.append(FixityProblem(location, location, "missing", f"a bag anchored {anchor.utc} "
                                                 f"({LOG_LOCATION} line {anchor.line})"))
            missing.add(location)
    against = _catalog_against_log(log, catalogued)
    if against:
        # Confirmed on a fresh read: a re-process may have moved bag and log on meanwhile.
        log.refresh()
        against = _catalog_against_log(log, _catalogued(_catalog_tables(root)[0]))
    report.problems += against
    for difference in catalog.disk_catalog_differences(root):
        location, sep, what = difference.partition(": ")
        if not sep:
            location, what = catalog.CATALOG_FILE, difference
        if location in missing:
            continue  # named already as a missing package
        if location.startswith("captures/") and location not in report.checked and (root / location).exists():
            continue  # moved in after this audit began: its catalog entry may be on its way
        report.problems.append(FixityProblem(location, location, "catalog", found=what))
    if anchor_existing:
        _anchor_existing(root, report, unanchored)
        log.refresh()
    report.anchor_log = {"lines": log.n_lines, "head_sha256": log.head} if log.exists else None
    report.seconds = time.perf_counter() - clock
    report.finished_utc = _iso(_now())
    if record:
        try:
            catalog.record_audit(root, report.to_dict())
        except OSError as exc:
            report.not_written.append(f"the audit record under {root / catalog.AUDITS_DIR}: {_reason(exc)}")
    return report


def format_report(report: FixityReport) -> str:
    """The report as text: one line per problem, what each kind of problem means, what
    was anchored or not written, then a summary line."""
    lines = [p.describe() for p in report.problems]
    kinds = sorted({p.problem for p in report.problems} & set(_MEANING))
    lines += [f"  {kind}: {_MEANING[kind]}" for kind in kinds]
    if report.anchored:
        lines.append(f"ANCHORED {len(report.anchored)} bag(s) that had no anchor: from now on a change to them "
                     "is detected; one made before now is not")
    lines += [f"NOT WRITTEN {what}" for what in report.not_written]
    mib = report.n_bytes / 2**20
    verdict = "OK" if report.ok else f"FAILED: {len(report.problems)} problem(s)"
    lines.append(f"{verdict}: {len(report.checked)} packages, {report.n_files} files, {mib:.1f} MiB "
                 f"checked in {report.seconds:.2f} s (audit {report.audit_id})")
    return "\n".join(lines)
