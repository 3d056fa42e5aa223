"""Command-line interface: ``mocap-archive``."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    raise SystemExit("not yet wired")
