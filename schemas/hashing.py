"""The one definition of a file's fixity hash, shared by ingest and the archive store.

(The single place in schemas/ that reads a file other than its own data: both tasks/
and archive/ need the same definition and neither may import the other.)
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_of_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()
