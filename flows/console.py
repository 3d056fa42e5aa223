"""What the CLI and the demo print for people: the results table of a batch, and the
browser's default port."""

from __future__ import annotations

import sys
from typing import Any

# Where `mocap-archive browse` listens on 127.0.0.1 unless told otherwise.
BROWSE_PORT = 8765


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
    counts = {s: sum(r["status"] == s for r in results)
              for s in ("archived", "quarantined", "duplicate", "failed", "refused")}
    refused = (f", {counts['refused']} refused (links out of the inbox, dangling or not files)"
               if counts["refused"] else "")
    print(f"{len(results)} files: {counts['archived']} archived, {counts['quarantined']} quarantined, "
          f"{counts['duplicate']} duplicates, {counts['failed']} failed (kept under failed/, retried next time)"
          f"{refused}", file=out)
