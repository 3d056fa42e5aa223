"""``mocap-archive browse`` and ``mocap-archive site``: the archive's pages, served on
this machine or written as a static site (the pages themselves are ``archive.site``'s).

The server listens on 127.0.0.1 only and only reads: GET and HEAD, the site's pages
(made afresh from the catalog on each request for a page, so a running server shows
new captures), and the archive's files under ``/archive/`` (captures, quarantined and
failed originals; nothing outside the archive, no hidden files).
"""

from __future__ import annotations

import mimetypes
import sys
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Final
from urllib.parse import unquote, urlsplit

from archive import catalog
from archive.site import SiteError, SiteFile, asset_files, relative_href, site_files, write_site

HOST: Final = "127.0.0.1"
# The archive folders whose files a page links to.
SERVED_FOLDERS: Final = ("captures", "quarantine", "failed")
FILES_PREFIX: Final = "archive/"


class NotAnArchive(ValueError):
    """The folder given is not an archive."""


def check_archive(root: Path) -> Path:
    """``root`` resolved, or :class:`NotAnArchive` when it holds no archive."""
    root = root.resolve()
    if not root.is_dir() or not ((root / "captures").is_dir() or (root / catalog.CATALOG_FILE).is_file()):
        raise NotAnArchive(f"{root}: not an archive (no captures/ and no {catalog.CATALOG_FILE})")
    return root


def served_file_href(archive_path: str, page: str) -> str:
    """Links from a served page to the archive's files, through ``/archive/``."""
    return relative_href(FILES_PREFIX + archive_path, page)


def archive_file(root: Path, url_path: str) -> Path | None:
    """The archive file ``/archive/<url_path>`` names, or None when it may not be served:
    outside :data:`SERVED_FOLDERS`, hidden, not a regular file, or (through a link)
    outside the archive."""
    parts = [p for p in unquote(url_path).split("/") if p]
    if not parts or parts[0] not in SERVED_FOLDERS or any(p.startswith(".") for p in parts):
        return None
    path = root.joinpath(*parts)
    try:
        resolved = path.resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if root not in resolved.parents or not resolved.is_file():
        return None
    return resolved


def make_handler(root: Path) -> type[BaseHTTPRequestHandler]:
    """A request handler serving archive ``root``'s pages and files, read-only."""

    assets = asset_files()

    class Handler(BaseHTTPRequestHandler):
        server_version = "mocap-archive-browse"

        def _send(self, status: int, body: bytes, content_type: str, *, head: bool) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            if not head:
                self.wfile.write(body)

        def _answer(self, *, head: bool) -> None:
            path = urlsplit(self.path).path.lstrip("/")
            if path == "" or path.endswith("/"):
                path += "index.html"
            if path.startswith(FILES_PREFIX):
                found = archive_file(root, path[len(FILES_PREFIX):])
                if found is None:
                    self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head=head)
                    return
                kind = mimetypes.guess_type(found.name)[0] or "application/octet-stream"
                self._send(HTTPStatus.OK, found.read_bytes(), kind, head=head)
                return
            try:
                # The assets (three.js among them) need no catalog: only pages read it.
                wanted = unquote(path)
                item: SiteFile | None = assets.get(wanted) or site_files(root, served_file_href).get(wanted)
                body = item.content() if item else None
            except (SiteError, catalog.CatalogError) as exc:
                self._send(HTTPStatus.INTERNAL_SERVER_ERROR, f"{exc}\n".encode(), "text/plain; charset=utf-8",
                           head=head)
                return
            if item is None or body is None:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8", head=head)
                return
            self._send(HTTPStatus.OK, body, item.content_type, head=head)

        def do_GET(self) -> None:
            self._answer(head=False)

        def do_HEAD(self) -> None:
            self._answer(head=True)

        def log_message(self, format: str, *args: object) -> None:
            sys.stderr.write(f"browse: {self.address_string()} {format % args}\n")

    return Handler


def make_server(root: Path, port: int = 0) -> ThreadingHTTPServer:
    """A server for archive ``root`` on 127.0.0.1:``port`` (0: any free port), not yet
    serving; ``server_address`` holds the port taken."""
    root = check_archive(root)
    return ThreadingHTTPServer((HOST, port), make_handler(root))


def serve(root: Path, port: int) -> int:
    """Serve archive ``root`` until interrupted; returns the exit code."""
    try:
        server = make_server(root, port)
    except NotAnArchive as exc:
        print(f"mocap-archive browse: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mocap-archive browse: cannot listen on {HOST}:{port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    host, taken = server.server_address[:2]
    print(f"serving the archive {root.resolve()} at http://{host}:{taken}/ (read-only; Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    finally:
        server.server_close()
    return 0


def build_site(root: Path, out: Path) -> int:
    """Write archive ``root``'s static site into ``out``; returns the exit code."""
    try:
        written = write_site(check_archive(root), out)
    except (NotAnArchive, SiteError) as exc:
        print(f"mocap-archive site: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(written)} files; open {(out.resolve() / 'index.html').as_uri()}")
    return 0
