"""What a C3D file declares about itself, read from its own bytes.

The readers report what they managed to read, and ezc3d even rewrites POINT:FRAMES to
the frames it found, so a file cut short reads as a shorter, complete capture. The
header and the parameter section as stored say how much data the file should hold;
this module reads them directly (a few kilobytes, no reader needed), so ingest can
compare what was read against what was declared. Nothing here trusts the bytes: every
offset is bounded by the file, every loop by the section's size.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

BLOCK_BYTES = 512
# The parameter records ingest compares against the data; all numeric scalars.
DECLARED_PARAMETERS = (
    ("POINT", "FRAMES"), ("POINT", "USED"), ("POINT", "SCALE"), ("POINT", "RATE"), ("POINT", "DATA_START"),
    ("ANALOG", "USED"), ("ANALOG", "RATE"),
)
# A parameter section of more blocks than this is not one a capture system writes.
MAX_PARAMETER_BLOCKS = 255
PROCESSOR_BY_CODE = {84: "Intel", 85: "DEC", 86: "MIPS"}


@dataclass(frozen=True)
class C3DLayout:
    """The header's numbers and the declared parameters, as stored in the file.

    Frame numbers are the header's (1-based, 16-bit); ``parameters`` maps
    ``"GROUP:NAME"`` to the first value of each of :data:`DECLARED_PARAMETERS` present
    (int or float, possibly non-finite: judging them is the caller's job).
    """

    file_bytes: int
    processor: str
    parameter_block: int
    parameter_blocks: int
    n_points: int
    analog_per_frame: int
    first_frame: int
    last_frame: int
    scale: float
    data_block: int
    rate: float
    parameters: dict[str, float | int] = field(default_factory=dict)
    # Byte offset of the last parameter record's data: where the records reach at least.
    last_parameter_offset: int = 0

    @property
    def header_frames(self) -> int:
        """Frames the header declares (last - first + 1); 0 or less when it is unusable."""
        return self.last_frame - self.first_frame + 1

    def frame_bytes(self, scale: float | None = None) -> int:
        """Bytes one frame of point and analog data takes: 4-byte floats when the scale
        is negative, 2-byte integers otherwise."""
        word = 4 if (self.scale if scale is None else scale) < 0 else 2
        return (4 * self.n_points + self.analog_per_frame) * word

    @property
    def data_offset(self) -> int:
        """Byte offset of the first frame (from the header's data block)."""
        return (self.data_block - 1) * BLOCK_BYTES


def _float(raw: bytes, processor: str) -> float:
    if processor == "MIPS":
        return struct.unpack(">f", raw)[0]
    if processor == "DEC":
        # DEC F-float: the 16-bit halves swapped against IEEE and an exponent bias two
        # higher, hence the division by four. Its zero and reserved forms read as zero.
        return struct.unpack("<f", raw[2:4] + raw[0:2])[0] / 4.0
    return struct.unpack("<f", raw)[0]


def _int16(raw: bytes, processor: str) -> int:
    return struct.unpack(">h" if processor == "MIPS" else "<h", raw)[0]


def _uint16(raw: bytes, processor: str) -> int:
    return struct.unpack(">H" if processor == "MIPS" else "<H", raw)[0]


def _scalar(kind: int, data: bytes, processor: str) -> float | int | None:
    if kind == 1 and len(data) >= 1:
        return struct.unpack("b", data[:1])[0]
    if kind == 2 and len(data) >= 2:
        return _int16(data[:2], processor)
    if kind == 4 and len(data) >= 4:
        return _float(data[:4], processor)
    return None


@dataclass(frozen=True)
class ParameterRecord:
    """Where one parameter's data lies in the file: ``data_offset`` (bytes from the
    file's start), ``kind`` (-1 char, 1 byte, 2 int16, 4 float) and ``dims``."""

    group: str
    name: str
    kind: int
    dims: tuple[int, ...]
    data_offset: int


def parameter_records(section: bytes, processor: str, section_offset: int = 0) -> list[ParameterRecord]:
    """The parameter records of a parameter section, in file order.

    ``section`` starts at the section's 4-byte header, which lies ``section_offset``
    bytes into the file. Groups are matched by id, as the format links them; a
    malformed record ends the scan with what was found so far.
    """
    groups: dict[int, str] = {}
    found: list[tuple[int, str, int, tuple[int, ...], int]] = []
    pos = 4
    for _ in range(10_000):
        if pos + 2 > len(section):
            break
        name_len = abs(struct.unpack("b", section[pos:pos + 1])[0])
        group_id = struct.unpack("b", section[pos + 1:pos + 2])[0]
        if name_len == 0:
            break
        name = section[pos + 2:pos + 2 + name_len].decode("latin-1").upper()
        link_at = pos + 2 + name_len
        if link_at + 2 > len(section):
            break
        link = _uint16(section[link_at:link_at + 2], processor)
        if group_id < 0:
            groups[-group_id] = name
        elif group_id > 0 and link_at + 4 <= len(section):
            kind = struct.unpack("b", section[link_at + 2:link_at + 3])[0]
            n_dims = section[link_at + 3]
            dims = tuple(section[link_at + 4:link_at + 4 + n_dims])
            found.append((group_id, name, kind, dims, link_at + 4 + n_dims))
        if link == 0:
            break
        pos = link_at + link
    return [ParameterRecord(groups.get(g, ""), n, k, d, section_offset + at) for g, n, k, d, at in found]


def _declared_parameters(section: bytes, processor: str) -> dict[str, float | int]:
    """The first value of each of :data:`DECLARED_PARAMETERS` present in a section."""
    wanted = {f"{g}:{n}" for g, n in DECLARED_PARAMETERS}
    out: dict[str, float | int] = {}
    for record in parameter_records(section, processor):
        key = f"{record.group}:{record.name}"
        if key in wanted:
            value = _scalar(record.kind, section[record.data_offset:record.data_offset + 4], processor)
            if value is not None:
                out[key] = value
    return out


def read_layout(path: str | Path) -> C3DLayout | None:
    """The declared layout of a C3D file, or None when its header is not a C3D header
    (too short, no parameter section pointer, unknown processor)."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            header = handle.read(BLOCK_BYTES)
            size = path.stat().st_size
            if len(header) < BLOCK_BYTES or header[0] < 1:
                return None
            handle.seek((header[0] - 1) * BLOCK_BYTES)
            section_head = handle.read(4)
            if len(section_head) < 4 or section_head[3] not in PROCESSOR_BY_CODE:
                return None
            processor = PROCESSOR_BY_CODE[section_head[3]]
            n_blocks = min(max(section_head[2], 1), MAX_PARAMETER_BLOCKS)
            section = section_head + handle.read(n_blocks * BLOCK_BYTES - 4)
    except OSError:
        return None
    section_offset = (header[0] - 1) * BLOCK_BYTES
    records = parameter_records(section, processor, section_offset)
    word = [_uint16(header[i:i + 2], processor) for i in range(0, 24, 2)]
    scale = _float(header[12:16], processor)
    return C3DLayout(
        file_bytes=size, processor=processor, parameter_block=header[0], parameter_blocks=section_head[2],
        n_points=word[1],
        analog_per_frame=word[2], first_frame=word[3], last_frame=word[4], scale=scale,
        data_block=word[8], rate=_float(header[20:24], processor),
        parameters=_declared_parameters(section, processor),
        last_parameter_offset=max((r.data_offset for r in records), default=section_offset),
    )


def is_finite_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
