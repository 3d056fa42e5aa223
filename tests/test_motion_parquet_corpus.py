"""The markers archive of real C3D files: lossless, and smaller than the original.

Files are read in place from ../shared/data/c3d; a missing corpus fails the tests.
The comparison is against the whole original file, which also holds analog channels
and model outputs that ``markers.parquet`` does not carry (the original is archived
byte-for-byte beside it).
"""

from __future__ import annotations

import numpy as np
import pytest

from archive.motion_parquet import marker_samples_from_capture, read_markers, write_motion_archive
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from tasks.gapfill import fill_gaps
from tasks.ingest import read_c3d
from tests.conftest import manifest_entries, shared_c3d_dir


def readable(entry: dict) -> bool:
    """A reader of the manifest saw frames and points in this file."""
    return any(
        entry.get(reader, {}).get("ok") and entry[reader].get("frames") and entry[reader].get("n_points")
        for reader in ("ezc3d_1_7_2", "py_c3d_0_6_0")
    )


CORPUS = [e for e in manifest_entries() if readable(e)] or [{"path": "<corpus missing>"}]


@pytest.mark.parametrize("entry", CORPUS, ids=lambda e: e["path"])
def test_markers_archive_is_lossless_and_smaller_than_the_c3d(tmp_path, entry):
    path = shared_c3d_dir() / entry["path"]
    capture = read_c3d(path)
    markers = marker_samples_from_capture(capture)
    written = write_motion_archive(tmp_path, provenance={"source": entry["sha256"]}, markers=markers)
    back = read_markers(written["markers"])
    np.testing.assert_array_equal(back.positions, markers.positions)
    np.testing.assert_array_equal(back.origin, markers.origin)
    np.testing.assert_array_equal(back.residuals, markers.residuals)
    assert back.labels == markers.labels
    assert all(capture.point_kinds[capture.labels.index(label)] == "marker" for label in markers.labels)
    size = written["markers"].stat().st_size
    assert size < path.stat().st_size, f"{entry['path']}: markers.parquet {size} B >= C3D {path.stat().st_size} B"


def test_corpus_has_files_to_compare():
    shared_c3d_dir()
    assert len(CORPUS) >= 15


def test_gap_filled_markers_keep_their_origin_codes_in_the_archive(tmp_path):
    capture = read_c3d(shared_c3d_dir() / "c3d-org" / "Eb015vr.c3d")
    filled, origin = fill_gaps(np.asarray(capture.positions), rate=capture.rate)
    markers = marker_samples_from_capture(capture, filled, origin)
    written = write_motion_archive(tmp_path, provenance={}, markers=markers)
    back = read_markers(written["markers"])
    codes = set(np.unique(back.origin).tolist())
    assert ORIGIN_MEASURED in codes and codes - {ORIGIN_MEASURED, ORIGIN_MISSING}, codes
    np.testing.assert_array_equal(back.origin, origin)
    np.testing.assert_array_equal(back.positions, filled)
