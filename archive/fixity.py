"""Fixity audits: re-hash every bag and every quarantined original, name what changed.

A bag is checked with ``bagit`` (every payload and tag file against its manifest);
when it fails, each file is diagnosed on its own so the report names it: ``changed``
(hash differs), ``missing`` (listed, not on disk) or ``extra`` (on disk, not listed).
A quarantined (or failed, awaiting retry) original is checked against the sha256 its
folder is named after.
Packages the catalog lists but the disk lacks are ``missing`` too. The audit (when,
what was checked, what failed) is filed in the catalog.
"""

from __future__ import annotations

import hashlib
import re
import time
import uuid
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import bagit

from archive import catalog
from archive.catalog import archive_lock
from schemas.hashing import sha256_of_file

_SHA256 = re.compile(r"[0-9a-f]{64}")
_TAGMANIFEST = re.compile(r"tagmanifest-[a-z0-9]+\.txt")


@dataclass(frozen=True)
class FixityProblem:
    """One file that failed: ``path`` relative to the archive root; ``problem`` is
    ``changed``, ``missing``, ``extra`` or ``invalid`` (not a readable bag)."""

    location: str
    path: str
    problem: str
    expected: str | None = None
    found: str | None = None

    def describe(self) -> str:
        text = f"{self.problem.upper():8} {self.path}"
        if self.expected or self.found:
            text += f" (expected {self.expected}, found {self.found})"
        return text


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
                problems.append(FixityProblem(location, f"{location}/{rel}", "changed", f"{algorithm}:{expected}", f"{algorithm}:{found}"))
    return problems


def _unlisted_tag_files(bag: bagit.Bag, location: str) -> list[FixityProblem]:
    """Tag files outside ``data/`` that no tagmanifest covers (bagit ignores them)."""
    package = Path(bag.path)
    listed = set(bag.tagfile_entries())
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
    return [FixityProblem(location, f"{location}/tagmanifest-sha256.txt", "changed", f"sha256:{expected}", f"sha256:{found}")]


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
            problems.append(FixityProblem(location, f"{location}/{parts[1]}", "changed", f"sha256:{parts[0]}", f"sha256:{found}"))
    return problems or [FixityProblem(location, location, "invalid", "a BagIt bag", error)]


def check_bag(
    package: Path, location: str, *, processes: int = 1, tagmanifest_sha256: str | None = None
) -> tuple[int, int, list[FixityProblem]]:
    """Re-hash one bag: (files checked, bytes checked, problems).

    ``tagmanifest_sha256``, when known (from the catalog), is checked too.
    """
    problems = _tagmanifest_matches_catalog(package, location, tagmanifest_sha256)
    try:
        bag = bagit.Bag(str(package))
    except (bagit.BagError, ValueError, UnicodeDecodeError) as exc:
        return 0, 0, problems + _diagnose_unopenable(package, location, str(exc))
    sizes = [(package / rel).stat().st_size for rel in bag.entries if (package / rel).is_file()]
    problems += _unlisted_tag_files(bag, location) + _original_matches_bag_info(bag, location)
    try:
        bag.validate(processes=processes)
    except bagit.BagError as exc:
        found = _diagnose_bag(bag, location)
        problems += found or [FixityProblem(location, location, "invalid", "a valid bag", str(exc))]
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
        problems += [FixityProblem(location, f"{location}/{p.name}", "extra") for p, h in hashes.items() if h != folder.name]
    return len(originals), sum(p.stat().st_size for p in originals), problems


def _catalogued(root: Path) -> dict[str, str | None]:
    """Location -> tagmanifest sha256 of everything the catalog lists."""
    if not (root / catalog.CATALOG_FILE).exists():
        return {}
    table = catalog.load(root)["captures"]
    return dict(zip(table.column("location").to_pylist(), table.column("tagmanifest_sha256").to_pylist(), strict=True))


def verify_archive(root: str | Path, *, processes: int = 1, record: bool = True) -> FixityReport:
    """Re-hash every bag under ``captures/`` and every original kept under
    ``quarantine/`` and ``failed/``.

    Each item is checked under the archive's shared lock (writers wait for one item at
    most, never for the whole audit). With ``record`` the audit is filed in the catalog
    (``audits/<audit_id>.json`` and the ``audits``, ``fixity_problems`` tables, and
    each capture's ``fixity_status``). ``processes`` > 1 hashes a bag's files in
    parallel. The report's ``ok`` is False when anything changed, is missing or extra.
    """
    root = Path(root).resolve()
    started = _now()
    clock = time.perf_counter()
    report = FixityReport(audit_id=f"{started:%Y%m%dT%H%M%S.%fZ}-{uuid.uuid4().hex[:6]}", started_utc=_iso(started))
    catalogued = _catalogued(root)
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
                    n_files, n_bytes, problems = check_bag(item, location, processes=processes,
                                                           tagmanifest_sha256=catalogued.get(location))
                else:
                    n_files, n_bytes, problems = check_quarantine(item, location)
            report.checked.append(location)
            report.n_files += n_files
            report.n_bytes += n_bytes
            report.problems += problems
    for location in sorted(set(catalogued) - set(report.checked)):
        if not (root / location).exists():
            report.problems.append(FixityProblem(location, location, "missing", "a package the catalog lists"))
    report.seconds = time.perf_counter() - clock
    report.finished_utc = _iso(_now())
    if record:
        catalog.record_audit(root, report.to_dict())
    return report


def format_report(report: FixityReport) -> str:
    """The report as text: one line per problem, then a summary line."""
    lines = [p.describe() for p in report.problems]
    mib = report.n_bytes / 2**20
    verdict = "OK" if report.ok else f"FAILED: {len(report.problems)} problem(s)"
    lines.append(f"{verdict}: {len(report.checked)} packages, {report.n_files} files, {mib:.1f} MiB "
                 f"checked in {report.seconds:.2f} s (audit {report.audit_id})")
    return "\n".join(lines)
