"""A file cut short is refused with the frame counts, never archived as a shorter capture."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.jobs import CaptureUnit
from flows.work import archive_capture
from schemas.errors import C3DTruncated
from tasks.c3d_header import read_layout
from tasks.ingest import declared_frames, read_c3d
from tests.conftest import shared_c3d_dir

# Three writers: Vicon (CMU), Motion Analysis Cortex, PhoeniX (whose POINT:FRAMES is
# one more than its header's count).
SOURCES = ["cmu/cmu_85_02.c3d", "c3d-org/mac_jump2.c3d", "c3d-org/Dance1.c3d"]
CUTS_PERCENT = range(5, 100, 5)


def _cut(tmp_path: Path, source: str, n_bytes: int) -> Path:
    path = tmp_path / f"{Path(source).stem}-{n_bytes}.c3d"
    path.write_bytes((shared_c3d_dir() / source).read_bytes()[:n_bytes])
    return path


def test_a_cut_file_is_refused_naming_declared_and_read_frames(tmp_path):
    path = _cut(tmp_path, "cmu/cmu_85_02.c3d", 324345)
    with pytest.raises(C3DTruncated) as info:
        read_c3d(path)
    message = str(info.value)
    assert str(path) in message
    assert "declares 810 frames, 480 were read" in message
    assert "the declared data needs 540576" in message


def test_a_cut_file_is_quarantined_with_the_reason(tmp_path):
    path = _cut(tmp_path, "cmu/cmu_85_02.c3d", 324345)
    result = archive_capture(CaptureUnit(path=str(path), session={"kind": "loose"}, role="loose"),
                             str(tmp_path / "archive"))
    assert result["status"] == "quarantined"
    assert "810 frames, 480 were read" in result["errors"][0] and str(path) in result["errors"][0]
    assert (tmp_path / "archive" / "quarantine" / result["sha256"] / "report.json").is_file()


@pytest.mark.parametrize("source", SOURCES)
def test_every_twentieth_of_a_file_is_quarantined_never_archived(tmp_path, source):
    size = (shared_c3d_dir() / source).stat().st_size
    archive = str(tmp_path / "archive")
    outcomes = {}
    for percent in CUTS_PERCENT:
        path = _cut(tmp_path, source, size * percent // 100)
        result = archive_capture(CaptureUnit(path=str(path), session={"kind": "loose"}, role="loose"), archive)
        outcomes[percent] = result["status"]
        assert result["status"] == "quarantined", (percent, result["status"], result["errors"])
        assert result["errors"] and str(path) in result["errors"][0]
    assert len(outcomes) == 19


@pytest.mark.parametrize("source", ["c3d-org/Dance.c3d", "c3d-org/Dance1.c3d"])
def test_a_point_frames_one_more_than_the_header_is_a_note_not_damage(source):
    capture = read_c3d(shared_c3d_dir() / source)
    layout = read_layout(shared_c3d_dir() / source)
    expected, where, notes = declared_frames(layout)
    assert (capture.n_frames, where) == (expected, "the header")
    assert any("POINT:FRAMES" in w for w in capture.warnings) and notes
