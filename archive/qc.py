"""The QC report of one capture: a self-contained HTML page with embedded plots.

The page opens with the QC verdict (pass / warn / fail against the thresholds of
``schemas/qc_thresholds.py``, with its reasons; :mod:`archive.qc_verdict`), written
beside it as ``qc.json`` for other readers, and the stages' record (a skipped stage
says why). Sections (each says ``not available: <why>`` when its inputs are absent,
with the skipped stage's reason when there is one, so the page works on an
ingest-only capture and on a fully processed one alike):

``gap-map``            every marker over time: measured, filled (colour per method),
                       missing; markers, unlabelled trajectories and a modelling
                       package's virtual points in groups of their own
``filled-vs-measured`` the longest filled gaps: x, y, z of the filled samples against the
                       measured ones around them
``bone-lengths``       each solved bone's deviation from its calibrated length, the worst
                       bone per frame (when the solver's rigid bones deviate at all)
                       and the marker reconstruction RMS
``hip-displacement``   each hip's (and shoulder's) distance from its capsule point over time
``joint-angles``       Euler angles of the main joints, in each joint's declared order
``skeleton-poses``     a few frames of the solved skeleton drawn in the lab frame

Images are PNG embedded as base64 ``data:`` URIs: the page needs nothing but itself,
offline, decades later. Every name shown (C3D labels, session fields) is escaped.
Units: metres and seconds in, millimetres, degrees and seconds on the plots. The same
inputs give the same bytes (no time stamps, no ids, PNG without metadata).

How a plot is drawn (measured by ``bench/bench_qc.py``): what matplotlib's figures
cost was building axes, ticks and text artists and laying them out, not drawing, so a
plot is a :class:`_Canvas`, one matplotlib Agg renderer (``RendererAgg``, no figure,
no pyplot, no global state) that strokes the curves, spans, legend boxes and poses
with antialiasing, and everything else is numpy on its pixels: frames and ticks are
one-pixel rules at whole pixels; tick places come from matplotlib's ``MaxNLocator``;
text is composed from glyph bitmaps rendered once per character and size with
FreeType (matplotlib's ``FT2Font``, the DejaVu Sans it ships), so that a label costs a
few array copies rather than a FreeType layout, and a text on white (most are) is kept
as its pixels, so that the labels a page repeats cost one copy each; the canvas's white
is set in the renderer's buffer, not rasterised; the gap map is computed at screen
resolution; curves longer than a few points per pixel column are cut to each column's
first, lowest, highest and last point (:func:`decimate`), so a spike stays; and the
PNG rows are left unfiltered (:func:`png_bytes`).
"""

from __future__ import annotations

import base64
import functools
import html
import json
import math
import struct
import threading
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from isal import isal_zlib
from matplotlib.backends.backend_agg import RendererAgg
from matplotlib.colors import to_rgb
from matplotlib.ft2font import FT2Font
from matplotlib.path import Path as MplPath
from matplotlib.ticker import MaxNLocator
from matplotlib.transforms import Affine2D, Bbox

from archive.carriers import has_carrier, load_fields
from archive.layout import derived_root
from archive.motion_parquet import read_motion_archive
from archive.qc_verdict import capture_measures, fill_mask, judge
from archive.store import atomic_path, contained_path, read_json_object, safe_component, write_json_atomic
from schemas.capture import marker_indices_of
from schemas.conventions import (
    ORIGIN_COLOURS,
    ORIGIN_FLAGGED,
    ORIGIN_MEASURED,
    ORIGIN_MISSING,
    ORIGIN_NAMES,
    ORIGIN_UNKNOWN_COLOUR,
)
from schemas.motion import MotionResult
from schemas.point_groups import GROUP_TITLES, GROUPS, body_marker_mask, point_group

QC_FILE = "qc.html"
# The verdict and its measures, for readers other than people (the catalog, the browser).
QC_RECORD_FILE = "qc.json"
DPI = 80
PX_PER_PT = DPI / 72
# matplotlib's default colour cycle, for the bones.
CYCLE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
         "#bcbd22", "#17becf")
MAIN_JOINTS = ("hip", "knee", "ankle", "shoulder", "elbow")
STABLE_BONE_MM = 0.01
# The font: the DejaVu Sans that matplotlib ships (a fixed file, whatever the
# machine's fonts or matplotlib's settings), with FreeType's light hinting: glyphs
# fitted to the pixel grid vertically only, so that their unhinted advances, which
# place them, match their shapes (full hinting with unhinted advances spaces small
# text unevenly: "meas ured").
FONT_FILE = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
try:  # matplotlib 3.10 and later name FreeType's load flags in an enum
    from matplotlib.ft2font import LoadFlags
    FONT_HINTING: Any = LoadFlags.TARGET_LIGHT
except ImportError:  # pragma: no cover - matplotlib before 3.10
    from matplotlib.ft2font import LOAD_TARGET_LIGHT as FONT_HINTING  # type: ignore[attr-defined,no-redef]
TITLE_PT, LABEL_PT, TICK_PT = 11.0, 9.0, 8.0
TICK_LENGTH_PT, TICK_PAD_PT = 3.5, 2.5
TITLE_PAD_PT = 5.0
INK = (0, 0, 0)
GRID_NOTE = "#555555"


class Unavailable(Exception):
    """A section's inputs are absent; the message says which."""


@dataclass(frozen=True)
class QCInputs:
    """What the report draws from; any of the arrays may be None.

    labels ``(P,)`` marker names; rate Hz; positions ``(F, P, 3)`` metres as ingested
    (NaN missing) with origin ``(F, P)`` uint8; filled ``(F, P, 3)`` metres after gap
    filling with filled_origin ``(F, P)`` uint8 (codes of ``schemas.conventions``);
    motion a solved :class:`~schemas.motion.MotionResult`.
    """

    labels: tuple[str, ...]
    rate: float
    positions: np.ndarray | None = None
    origin: np.ndarray | None = None
    filled: np.ndarray | None = None
    filled_origin: np.ndarray | None = None
    motion: MotionResult | None = None


@dataclass(frozen=True)
class Plot:
    """One embedded image: base64 PNG, alternative text, caption."""

    png_base64: str
    alt: str
    caption: str


def _label(text: Any) -> str:
    # Drawn as plain glyphs (no mathtext), so only a NUL needs to go.
    return str(text).replace("\x00", "")


# ISA-L's deflate level for the PNGs (isal_zlib levels run 0 to 3).
PNG_DEFLATE_LEVEL = 2


def png_bytes(pixels: np.ndarray, level: int = PNG_DEFLATE_LEVEL) -> bytes:
    """A PNG of ``(H, W, 3)`` uint8 RGB ``pixels``, its rows unfiltered (PNG filter
    type 0), with no chunk but the image's (no time, no text): the same pixels give
    the same bytes. Plots are mostly flat colour, which deflate packs better as it is
    than after the per-row filters that PNG encoders try (matplotlib's and Pillow's):
    smaller images in a quarter of the time. The deflate stream is ISA-L's
    (``isal_zlib``, a standard zlib stream that every PNG reader decodes): over a
    trial's six figures (10 MB of rows) its level 2 took 3.7 ms for 481 kB where
    zlib's level 3 took 25 ms for 444 kB and its level 1 25 ms for 462 kB; ISA-L's
    level 3 16 ms for 491 kB."""
    rows, view = _png_rows(*pixels.shape[:2])
    view[...] = pixels
    return _png_of_rows(rows, level)


def _png_rows(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """PNG rows ``(height, 1 + 3 width)`` uint8, each its filter byte (0, none) then its
    RGB, and their pixels ``(height, width, 3)`` as a view into them: an image composed
    in the view is encoded with no copy of its pixels. The pixels are left as the
    allocator gives them: the caller writes every one."""
    rows = np.empty((height, 1 + 3 * width), np.uint8)
    rows[:, 0] = 0
    view = rows[:, 1:].view()
    view.shape = (height, width, 3)  # raises rather than copies, should a view not do
    return rows, view


def _png_of_rows(rows: np.ndarray, level: int = PNG_DEFLATE_LEVEL) -> bytes:
    """The PNG of rows made by :func:`_png_rows`."""
    height, width = rows.shape[0], (rows.shape[1] - 1) // 3

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8 bits, truecolour
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", isal_zlib.compress(rows, level)) + chunk(b"IEND", b""))


def _rgb(colour: str | Sequence[float]) -> np.ndarray:
    """``colour`` (a matplotlib colour) as three 0-255 floats (read-only)."""
    try:
        return _known_rgb(colour)
    except TypeError:  # an unhashable colour (a list): converted each time
        return np.asarray(to_rgb(colour)) * 255


@functools.lru_cache(maxsize=256)
def _known_rgb(colour: str | tuple[float, ...]) -> np.ndarray:
    # A page names a few dozen colours thousands of times (every rule and text).
    rgb = np.asarray(to_rgb(colour)) * 255
    rgb.flags.writeable = False
    return rgb


def _px(points: float) -> float:
    return points * PX_PER_PT


def _inches(inches: float) -> int:
    return round(inches * DPI)


# -- text -------------------------------------------------------------------------------

class _Glyphs:
    """Coverage bitmaps of text in :data:`FONT_FILE`, built from glyphs rendered once per
    character and size. One instance (:data:`GLYPHS`) serves every image of the process:
    a glyph depends only on the font file, the character and the size, so the bitmaps a
    page drew are the ones the next page needs (tick digits, axis names, legends). The
    caches of whole texts (their coverage, and their pixels on white) are bounded
    (:attr:`max_masks` each); a lock makes it safe for the threads of one process to
    draw at once (FreeType's face is not).

    A glyph is placed at the pen position rounded to a whole pixel and the pen advances
    by the glyph's unhinted width, which is what matplotlib's own layout does; a run of
    text is thus a few array copies once its characters are known."""

    def __init__(self, max_masks: int = 4096) -> None:
        self.font = FT2Font(str(FONT_FILE))
        self.units = float(self.font.units_per_EM)
        self.glyphs: dict[tuple[str, float], tuple[np.ndarray, int, int, float]] = {}
        self.masks: dict[tuple[str, float], np.ndarray] = {}
        self.inked: dict[tuple[str, float, int, bytes], np.ndarray] = {}
        self.max_masks = max_masks
        self.size = -1.0
        self.lock = threading.RLock()

    def glyph(self, char: str, size: float) -> tuple[np.ndarray, int, int, float]:
        """(coverage, left, top, advance) of ``char`` at ``size`` points: the bitmap's
        first column ``left`` pixels right of the pen, its first row ``top`` pixels above
        the baseline, the pen's advance in pixels."""
        key = (char, size)
        found = self.glyphs.get(key)
        if found is not None:
            return found
        with self.lock:
            found = self.glyphs.get(key)
            if found is not None:
                return found
            if self.size != size:
                self.font.set_size(size, DPI)
                self.size = size
            self.font.set_text(char, 0, flags=FONT_HINTING)
            self.font.draw_glyphs_to_bitmap(antialiased=True)
            image = np.asarray(self.font.get_image())
            x_min = self.font.get_bitmap_offset()[0] / 64
            height = self.font.get_width_height()[1]
            y_max = (height - self.font.get_descent()) / 64
            # FreeType's bitmap starts at the floor of the outline's left edge and the
            # ceiling of its top; matplotlib copies it one row lower when that top is
            # a whole pixel, leaving an empty first row.
            top = math.ceil(y_max) + (1 if y_max == math.ceil(y_max) else 0)
            advance = self.font.load_char(ord(char), flags=FONT_HINTING).linearHoriAdvance / 65536
            # The bitmap is FreeType's buffer, reused by its next glyph: keep a copy.
            found = (np.array(image), math.floor(x_min), top, advance)
            self.glyphs[key] = found
        return found

    def metrics(self, size: float) -> tuple[int, int, int]:
        """(ascent, descent, line spacing) in pixels of a line of text at ``size``."""
        em = _px(size)
        return (math.ceil(em * self.font.ascender / self.units), math.ceil(-em * self.font.descender / self.units),
                round(1.2 * em))

    def mask(self, text: str, size: float) -> np.ndarray:
        """``(h, w)`` uint8 coverage of ``text`` (lines split at ``\\n``) at ``size``
        points: each line's box is the font's ascent over its descent, lines 1.2 em
        apart, left-aligned."""
        key = (text, size)
        found = self.masks.get(key)
        if found is not None:
            return found
        with self.lock:
            found = self._compose(text, size)
            if len(self.masks) >= self.max_masks:
                self.masks.clear()  # labels that name one capture are not asked for again
            self.masks[key] = found
        return found

    def on_white(self, text: str, size: float, rotation: int, colour: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``(h, w, 3)`` uint8: ``text`` at ``size`` points turned by ``rotation`` (0 or
        90) in ``colour`` (three 0-255 floats) laid on white (:func:`_blend`), from its
        coverage ``mask`` ``(h, w)`` uint8 (:meth:`mask`, turned by ``rotation``). Most
        of a page's texts sit on white, and a page repeats them (tick labels, names,
        axes): kept, a text costs a copy rather than a blend."""
        key = (text, size, rotation, colour.tobytes())
        found = self.inked.get(key)
        if found is not None:
            return found
        found = _blend(np.full((*mask.shape, 3), 255, np.uint8), mask, colour)
        found.flags.writeable = False
        with self.lock:
            if len(self.inked) >= self.max_masks:
                self.inked.clear()
            self.inked[key] = found
        return found

    def _compose(self, text: str, size: float) -> np.ndarray:
        ascent, descent, spacing = self.metrics(size)
        lines = text.split("\n")
        placed = []
        width = 1
        for row, line in enumerate(lines):
            pen = 0.0
            for char in line:
                image, left, top, advance = self.glyph(char, size)
                placed.append((image, round(pen) + left, ascent + row * spacing - top))
                pen += advance
            width = max(width, math.ceil(pen))
        extra = [(x + image.shape[1], y + image.shape[0]) for image, x, y in placed]
        pad_left = max([0, *(-x for _, x, _ in placed)])
        pad_top = max([0, *(-y for _, _, y in placed)])
        out_w = max(width, *(e[0] for e in extra)) if extra else width
        out_h = (max(ascent + descent + (len(lines) - 1) * spacing, *(e[1] for e in extra)) if extra
                 else ascent + descent)
        out = np.zeros((out_h + pad_top, out_w + pad_left), np.uint8)
        for image, x, y in placed:
            region = out[y + pad_top:y + pad_top + image.shape[0], x + pad_left:x + pad_left + image.shape[1]]
            np.maximum(region, image, out=region)
        # The box that anchors the text is its advance box; ink beyond it (a glyph
        # overhanging the pen) is kept but not counted.
        found = out[pad_top:pad_top + ascent + descent + (len(lines) - 1) * spacing, pad_left:pad_left + width]
        if found.shape[0] < out.shape[0] - pad_top or found.shape[1] < out.shape[1] - pad_left:
            found = out[pad_top:, pad_left:]
        found.flags.writeable = False  # shared by every image that draws this text
        return found

    def width(self, text: str, size: float) -> int:
        return self.mask(text, size).shape[1]


GLYPHS = _Glyphs()


def _blend(region: np.ndarray, coverage: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """``(h, w, 3)`` uint8 ``region`` with ``colour`` (three 0-255 floats) laid over it by
    ``coverage`` ``(h, w)`` uint8 (255: all colour), rounded to the nearest level."""
    cover = coverage[..., None] * np.float32(1 / 255)
    return (region + (colour - region) * cover + 0.5).astype(np.uint8)


# -- the canvas -------------------------------------------------------------------------

def _aligned(x: float, y: float, w: int, h: int, ha: str, va: str) -> tuple[int, int]:
    """The top-left pixel of a ``w`` x ``h`` box anchored at (x, y) by ``ha``/``va``."""
    left = x - {"left": 0, "center": w / 2, "right": w}[ha]
    top = y - {"top": 0, "center": h / 2, "bottom": h}[va]
    return round(left), round(top)


class _Canvas:
    """One image: a white ``width`` x ``height`` pixel canvas (image coordinates: x
    right, y down, pixel ``(r, c)`` covering ``[c, c + 1) x [r, r + 1)``).

    Curves, fills and markers go to one Agg renderer, antialiased; what is axis-aligned
    (frames, ticks) and the texts are laid onto its pixels with numpy when the image is
    finished (:meth:`pixels`), in that order: paints (:meth:`paint`), rules, texts."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = int(width), int(height)
        self.agg = RendererAgg(self.width, self.height, DPI)
        self.to_agg = Affine2D.from_values(1, 0, 0, -1, 0, self.height)
        self.glyphs = GLYPHS
        self.paints: list[tuple[tuple[int, int, int, int], Callable[[int, int], np.ndarray]]] = []
        self.rules: list[tuple[int, int, int, int, np.ndarray]] = []
        self.texts: list[tuple[int, int, np.ndarray, np.ndarray, tuple[str, float, int]]] = []
        # Opaque white, set in the buffer (Agg starts it transparent): what a white
        # rectangle over the canvas leaves, without rasterising one.
        np.asarray(self.agg.buffer_rgba()).view(np.uint32).fill(0xFFFFFFFF)

    def _gc(self, colour: Any, lw: float = 1.0, *, dashes: Sequence[float] | None = None,
            clip: tuple[float, float, float, float] | None = None, alpha: float | None = None,
            cap: str = "butt") -> Any:
        gc = self.agg.new_gc()
        gc.set_foreground(colour)
        gc.set_linewidth(lw)
        gc.set_capstyle(cap)
        gc.set_joinstyle("round")
        gc.set_antialiased(True)
        if alpha is not None:
            gc.set_alpha(alpha)
        if dashes is not None:
            gc.set_dashes(0, list(dashes))
        if clip is not None:
            x0, y0, x1, y1 = clip
            gc.set_clip_rectangle(Bbox([[x0, self.height - y1], [x1, self.height - y0]]))
        return gc

    def polyline(self, xy: np.ndarray, colour: Any, lw: float, *, dashes: Sequence[float] | None = None,
                 clip: tuple[float, float, float, float] | None = None, cap: str = "butt") -> None:
        """One line through the ``(N, 2)`` points (image pixels; a NaN breaks it),
        ``lw`` points wide, ``dashes`` (on, off, ... points) if given."""
        if len(xy) < 2:
            return
        gc = self._gc(colour, lw, dashes=dashes, clip=clip, cap=cap)
        self.agg.draw_path(gc, MplPath(np.asarray(xy, float)), self.to_agg)

    def segments(self, segments: np.ndarray, colours: Sequence[Any], lw: float, *,
                 clip: tuple[float, float, float, float] | None = None, cap: str = "butt") -> None:
        """Straight segments ``(S, 2, 2)`` (image pixels), one path per colour."""
        segments = np.asarray(segments, float).reshape(-1, 2, 2)
        if not len(segments):
            return
        colours = list(colours) if len(colours) == len(segments) else [colours[0]] * len(segments)
        for colour in dict.fromkeys(colours):
            chosen = segments[[c == colour for c in colours]]
            codes = np.tile([MplPath.MOVETO, MplPath.LINETO], len(chosen))
            gc = self._gc(colour, lw, clip=clip, cap=cap)
            self.agg.draw_path(gc, MplPath(chosen.reshape(-1, 2), codes), self.to_agg)

    def fill_rect(self, x0: float, y0: float, x1: float, y1: float, face: Any, *, edge: Any = None,
                  lw: float = 0.8, alpha: float | None = None,
                  clip: tuple[float, float, float, float] | None = None) -> None:
        """A rectangle between image pixel corners, filled with ``face`` (None: not
        filled), outlined with ``edge`` if given."""
        square = MplPath([(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)], closed=True)
        gc = self._gc(edge if edge is not None else "none", lw if edge is not None else 0, alpha=alpha, clip=clip)
        self.agg.draw_path(gc, square, self.to_agg, None if face is None else to_rgb(face))

    def dots(self, xy: np.ndarray, diameter: float, colour: Any,
             clip: tuple[float, float, float, float] | None = None) -> None:
        """Filled discs of ``diameter`` points at the ``(N, 2)`` image pixels."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        if not len(xy):
            return
        gc = self._gc(colour, 0.0, clip=clip)
        marker = Affine2D().scale(_px(diameter) / 2)
        self.agg.draw_markers(gc, MplPath.unit_circle(), marker, MplPath(xy), self.to_agg, to_rgb(colour))

    def rule(self, x0: int, y0: int, x1: int, y1: int, colour: Any = INK) -> None:
        """Pixels ``[y0, y1) x [x0, x1)`` set to ``colour`` (frames, ticks)."""
        self.rules.append((x0, y0, x1, y1, _rgb(colour).round().astype(np.uint8)))

    def paint(self, box: tuple[int, int, int, int], paint: Callable[[int, int], np.ndarray]) -> None:
        """Pixels ``[top, bottom) x [left, right)`` of ``box`` = (left, top, right,
        bottom) set to ``paint(height, width)`` ``(height, width, 3)`` uint8."""
        self.paints.append((box, paint))

    def text(self, x: float, y: float, text: str, size: float, colour: Any = INK, *, ha: str = "left",
             va: str = "baseline", rotation: int = 0) -> tuple[int, int, int, int]:
        """``text`` at ``size`` points anchored at image pixel (x, y); ``va`` top,
        center, bottom or baseline (of the first line); ``rotation`` 0 or 90 (reading
        upwards, anchored by the turned box). Returns the box (left, top, right,
        bottom) it takes."""
        if not text:
            return (round(x), round(y), round(x), round(y))
        mask = self.glyphs.mask(text, size)
        if rotation == 90:
            mask = np.rot90(mask)
        h, w = mask.shape
        if va == "baseline":
            y -= self.glyphs.metrics(size)[0]
            va = "top"
        left, top = _aligned(x, y, w, h, ha, va)
        self.texts.append((left, top, mask, _rgb(colour), (text, size, rotation)))
        return (left, top, left + w, top + h)

    def text_size(self, text: str, size: float) -> tuple[int, int]:
        """(width, height) in pixels of ``text`` at ``size`` points, unturned."""
        h, w = self.glyphs.mask(text, size).shape
        return w, h

    def pixels(self) -> np.ndarray:
        """The finished image, ``(height, width, 3)`` uint8."""
        return self._composed()[1]

    def png(self) -> str:
        """The finished image as a base64 PNG (:func:`png_bytes`)."""
        return base64.b64encode(_png_of_rows(self._composed()[0])).decode("ascii")

    def _composed(self) -> tuple[np.ndarray, np.ndarray]:
        """The finished image composed in PNG rows (:func:`_png_rows`): the rows and
        the pixels' view into them."""
        rows, out = _png_rows(self.height, self.width)
        rgba = np.asarray(self.agg.buffer_rgba())
        # Channel by channel: numpy copies one byte of four in long runs far faster than
        # it copies the three-byte pixels of ``rgba[..., :3]`` (a third of the time).
        for k in range(3):
            out[..., k] = rgba[..., k]
        for (left, top, right, bottom), paint in self.paints:
            if bottom > top and right > left:
                out[top:bottom, left:right] = paint(bottom - top, right - left)
        for x0, y0, x1, y1, colour in self.rules:
            out[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = colour
        for left, top, mask, colour, (text, size, rotation) in self.texts:
            x0, y0 = max(left, 0), max(top, 0)
            x1, y1 = min(left + mask.shape[1], self.width), min(top + mask.shape[0], self.height)
            if x1 <= x0 or y1 <= y0:
                continue
            region = out[y0:y1, x0:x1]
            if region.shape[:2] == mask.shape and region.min() == 255:
                region[...] = self.glyphs.on_white(text, size, rotation, colour, mask)
            else:
                region[...] = _blend(region, mask[y0 - top:y1 - top, x0 - left:x1 - left], colour)
        return rows, out


# -- axes -------------------------------------------------------------------------------

def ticks(low: float, high: float, length_px: float, spacing_pt: float, *, nbins: int | None = None) -> np.ndarray:
    """Tick places for the view ``low..high`` on an axis ``length_px`` long: where
    matplotlib's default locator puts them (its ``MaxNLocator`` steps, one tick per
    ``spacing_pt`` points of axis at most), inside the view only."""
    lo, hi = sorted((float(low), float(high)))
    bins = nbins if nbins is not None else max(1, min(9, int(length_px / PX_PER_PT // spacing_pt)))
    locs = _locator(bins).tick_values(lo, hi)
    slack = (hi - lo) * 1e-9
    return locs[(locs >= lo - slack) & (locs <= hi + slack)]


@functools.lru_cache(maxsize=64)
def _locator(bins: int) -> MaxNLocator:
    # Made once per number of bins: building one (its steps checked and scaled) cost
    # more than placing the ticks. With a whole number of bins it reads no axis and
    # keeps no state between calls, so one serves every panel and thread.
    return MaxNLocator(nbins=bins, steps=[1, 2, 2.5, 5, 10])


def tick_labels(values: np.ndarray) -> list[str]:
    """Tick values as text, with the fewest decimals that give them exactly (beyond
    four, the fewest significant digits that tell them apart); matplotlib's minus
    sign."""
    values = np.asarray(values, float)
    decimals = 0
    scale = float(np.max(np.abs(values))) if values.size else 1.0
    tolerance = 1e-9 * max(scale, 1e-300)

    def exact_at(digits: int) -> bool:
        # ``np.allclose(rounded, values, rtol=0, atol=tolerance)`` without its checks
        # and broadcasting, which were most of the labels' cost.
        rounded = np.round(values, digits)
        return bool(np.all((rounded == values) | (np.abs(rounded - values) <= tolerance)))

    while decimals < 8 and not exact_at(decimals):
        decimals += 1
    if decimals > 4:
        # Tiny steps: significant digits rather than a row of zeros.
        for digits in range(1, 9):
            out = [f"{v:.{digits}g}" for v in values]
            if len(set(out)) == len(out):
                break
    else:
        out = [f"{v:.{decimals}f}" for v in values]
    return [(text.lstrip("-") if float(text) == 0 else text).replace("-", "\u2212") for text in out]


@functools.lru_cache(maxsize=1024)
def _labelled_ticks(low: float, high: float, length_px: float, spacing_pt: float, nbins: int | None
                    ) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """:func:`ticks` and their :func:`tick_labels`, kept: the panels of one image mostly
    share their time axis, and the locator and the labels' search for their decimals
    were a tenth of drawing a page."""
    values = ticks(low, high, length_px, spacing_pt, nbins=nbins)
    return tuple(float(v) for v in values), tuple(tick_labels(values))


def data_limits(*series: np.ndarray, margin: float = 0.05) -> tuple[float, float]:
    """The range of the finite values in ``series`` widened by ``margin`` of itself
    each side (matplotlib's autoscaling); a flat or empty range is widened to show."""
    finite = [np.asarray(s, float)[np.isfinite(s)] for s in series]
    finite = [f for f in finite if f.size]
    if not finite:
        return 0.0, 1.0
    lo, hi = min(float(f.min()) for f in finite), max(float(f.max()) for f in finite)
    if hi - lo <= 1e-6 * max(abs(lo), abs(hi), 1.0):
        # Flat (or flat but for rounding): 5 % of the value each side, 0.05 about zero,
        # as matplotlib widens a singular view.
        middle = (lo + hi) / 2
        pad = 0.05 * abs(middle) if abs(middle) > 1e-6 else 0.05
        return middle - pad, middle + pad
    pad = (hi - lo) * margin
    return lo - pad, hi + pad


def decimate(x: np.ndarray, y: np.ndarray, x0: float, x1: float, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """A curve cut to what ``columns`` pixel columns over ``x0..x1`` can show: where the
    curve has more than four samples a column, each column keeps only its first,
    lowest, highest and last sample (in their order), so spikes and the joins between
    columns stay. ``x`` increasing; a NaN in ``y`` breaks the curve and stays as a
    break. Shorter curves are returned as they are."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size <= 4 * max(columns, 1):
        return x, y
    # Groups: runs of samples in one column and on one side of a NaN; a NaN is a group
    # of its own and is kept.
    col = np.floor((x - x0) * (columns / (x1 - x0)))
    finite = np.isfinite(y)
    starts = np.flatnonzero(np.concatenate(([True], (col[1:] != col[:-1]) | (finite[1:] != finite[:-1]) | ~finite[1:])))
    stops = np.append(starts[1:], x.size)
    group = np.repeat(np.arange(starts.size), stops - starts)
    filled = np.where(finite, y, 0.0)
    keep = np.zeros(x.size, bool)
    keep[starts] = True
    keep[stops - 1] = True
    for extreme in (np.minimum, np.maximum):
        at_extreme = filled == extreme.reduceat(filled, starts)[group]
        first = np.flatnonzero(at_extreme)
        keep[first[np.unique(group[first], return_index=True)[1]]] = True
    return x[keep], y[keep]


class _Panel:
    """A plotting area of a :class:`_Canvas`: its frame on the pixel rows ``top`` and
    ``bottom`` and columns ``left`` and ``right``, data ``xlim`` x ``ylim`` mapped
    onto the pixel centres from frame to frame."""

    def __init__(self, canvas: _Canvas, left: int, top: int, right: int, bottom: int,
                 xlim: tuple[float, float] = (0.0, 1.0), ylim: tuple[float, float] = (0.0, 1.0)) -> None:
        self.canvas = canvas
        self.left, self.top, self.right, self.bottom = int(left), int(top), int(right), int(bottom)
        self.xlim, self.ylim = xlim, ylim

    @property
    def inside(self) -> tuple[int, int, int, int]:
        """(left, top, right, bottom) of the pixels inside the frame."""
        return self.left + 1, self.top + 1, self.right, self.bottom

    def x(self, v: Any) -> Any:
        x0, x1 = self.xlim
        return self.left + 0.5 + (np.asarray(v, float) - x0) * ((self.right - self.left) / (x1 - x0))

    def y(self, v: Any) -> Any:
        y0, y1 = self.ylim
        return self.bottom + 0.5 - (np.asarray(v, float) - y0) * ((self.bottom - self.top) / (y1 - y0))

    def line(self, x: np.ndarray, y: np.ndarray, colour: Any, lw: float = 1.0, *,
             dashes: Sequence[float] | None = None) -> None:
        """A curve in data units, cut to the screen (:func:`decimate`), clipped to the
        frame."""
        x, y = decimate(x, y, self.xlim[0], self.xlim[1], self.right - self.left)
        self.canvas.polyline(np.stack([self.x(x), self.y(y)], axis=1), colour, lw, dashes=dashes, clip=self.inside)

    def dots(self, x: np.ndarray, y: np.ndarray, diameter: float, colour: Any) -> None:
        self.canvas.dots(np.stack([self.x(x), self.y(y)], axis=1), diameter, colour, clip=self.inside)

    def hline(self, value: float, colour: Any, lw: float = 0.6) -> None:
        y = float(self.y(value))
        self.canvas.polyline(np.array([[self.left, y], [self.right + 1, y]]), colour, lw, clip=self.inside)

    def xspan(self, x0: float, x1: float, colour: Any, alpha: float = 1.0) -> None:
        """A band over the full height between data ``x0`` and ``x1``."""
        self.canvas.fill_rect(float(self.x(x0)), self.top, float(self.x(x1)), self.bottom + 1, colour,
                              alpha=alpha, clip=self.inside)

    def frame(self, *, xticks: bool = True, xlabels: bool = True, yticks: bool = True,
              ylabels: bool = True, x_nbins: int | None = None, y_nbins: int | None = None,
              top_labels: bool = False) -> None:
        """The frame, ticks outside it and their labels (:func:`ticks`); with
        ``top_labels`` the time ticks are labelled above the frame too (a tall image
        is read from its top)."""
        c = self.canvas
        c.rule(self.left, self.top, self.right + 1, self.top + 1)
        c.rule(self.left, self.bottom, self.right + 1, self.bottom + 1)
        c.rule(self.left, self.top, self.left + 1, self.bottom + 1)
        c.rule(self.right, self.top, self.right + 1, self.bottom + 1)
        length = round(_px(TICK_LENGTH_PT))
        pad = length + _px(TICK_PAD_PT)
        if xticks:
            values, labels = _labelled_ticks(*self.xlim, self.right - self.left, TICK_PT * 3, x_nbins)
            for v, text in zip(values, labels, strict=True):
                col = int(self.x(v))
                c.rule(col, self.bottom + 1, col + 1, self.bottom + 1 + length)
                if xlabels:
                    c.text(col + 0.5, self.bottom + 1 + pad, text, TICK_PT, ha="center", va="top")
                if top_labels:
                    c.rule(col, self.top - length, col + 1, self.top)
                    c.text(col + 0.5, self.top - pad, text, TICK_PT, ha="center", va="bottom")
        if yticks:
            values, labels = _labelled_ticks(*self.ylim, self.bottom - self.top, TICK_PT * 2, y_nbins)
            for v, text in zip(values, labels, strict=True):
                row = int(self.y(v))
                c.rule(self.left - length, row, self.left, row + 1)
                if ylabels:
                    c.text(self.left - pad, row + 0.5, text, TICK_PT, ha="right", va="center")

    def title(self, text: str, size: float = TITLE_PT, loc: str = "center") -> None:
        x = {"left": self.left, "center": (self.left + self.right + 1) / 2, "right": self.right + 1}[loc]
        self.canvas.text(x, self.top - _px(TITLE_PAD_PT), text, size, ha=loc, va="bottom")

    def xlabel(self, text: str, below: float = 0.3) -> None:
        """``text`` centred ``below`` inches under the frame (top of the text)."""
        self.canvas.text((self.left + self.right + 1) / 2, self.bottom + below * DPI, text, LABEL_PT, ha="center",
                         va="top")

    def ylabel(self, text: str, left: float = 0.5) -> None:
        """``text`` reading upwards, its right edge (the foot of its letters) ``left``
        inches left of the frame."""
        self.canvas.text(self.left - left * DPI, (self.top + self.bottom + 1) / 2, text, LABEL_PT, ha="right",
                         va="center", rotation=90)

    def note(self, text: str, size: float = 9.0, colour: Any = GRID_NOTE) -> None:
        self.canvas.text((self.left + self.right + 1) / 2, (self.top + self.bottom + 1) / 2, text, size, colour,
                         ha="center", va="center")


@dataclass(frozen=True)
class _Key:
    """One legend entry: a line (``dashes``, with a ``dot``) or a swatch (``patch``)."""

    label: str
    colour: str
    lw: float = 1.5
    dashes: tuple[float, ...] | None = None
    dot: bool = False
    patch: bool = False


def legend_size(canvas: _Canvas, keys: Sequence[_Key], size: float, *, title: str | None = None,
                ncols: int = 1) -> tuple[int, int]:
    """(width, height) in pixels of a legend of ``keys`` (:func:`draw_legend`)."""
    em = _px(size)
    rows = math.ceil(len(keys) / ncols)
    widths = [canvas.text_size(k.label, size)[0] for k in keys]
    column_w = [max(widths[c::ncols], default=0) for c in range(ncols)]
    width = 0.8 * em + sum(2.8 * em + w for w in column_w) + 2.0 * em * (ncols - 1)
    if title:
        width = max(width, canvas.text_size(title, size)[0] + 0.8 * em)
    height = 0.8 * em + rows * 1.2 * em + (rows - 1) * 0.5 * em + (1.5 * em if title else 0)
    return math.ceil(width), math.ceil(height)


def draw_legend(canvas: _Canvas, x: float, y: float, keys: Sequence[_Key], size: float, *,
                title: str | None = None, ncols: int = 1, frame: bool = True) -> tuple[int, int, int, int]:
    """A legend with its top-left corner at image pixel (x, y): a box (white, grey
    edge), each key's handle two em long and its label, row by row in ``ncols``
    columns. Returns its box."""
    em = _px(size)
    width, height = legend_size(canvas, keys, size, title=title, ncols=ncols)
    x, y = round(x), round(y)
    if frame:
        canvas.fill_rect(x + 0.5, y + 0.5, x + width - 0.5, y + height - 0.5, "white", edge="#cccccc", lw=0.8)
    top = y + 0.4 * em
    if title:
        canvas.text(x + width / 2, top, title, size, ha="center", va="top")
        top += 1.5 * em
    widths = [canvas.text_size(k.label, size)[0] for k in keys]
    column_w = [max(widths[c::ncols], default=0) for c in range(ncols)]
    for i, key in enumerate(keys):
        row, col = divmod(i, ncols)
        left = x + 0.4 * em + sum(2.8 * em + w + 2.0 * em for w in column_w[:col])
        middle = top + row * 1.7 * em + 0.6 * em
        if key.patch:
            canvas.fill_rect(left, middle - 0.35 * em, left + 2.0 * em, middle + 0.35 * em, key.colour)
        else:
            canvas.polyline(np.array([[left, middle], [left + 2.0 * em, middle]]), key.colour, key.lw,
                            dashes=key.dashes)
            if key.dot:
                canvas.dots(np.array([[left + em, middle]]), 4.0, key.colour)
        canvas.text(left + 2.8 * em, middle, key.label, size, ha="left", va="center")
    return (x, y, x + width, y + height)


# -- data helpers ----------------------------------------------------------------------

def _times(n_frames: int, rate: float) -> np.ndarray:
    return np.arange(n_frames) / rate


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a 1-D mask."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _final_origin(q: QCInputs) -> np.ndarray:
    origin = q.filled_origin if q.filled_origin is not None else q.origin
    if origin is None:
        raise Unavailable("no per-sample origin codes (neither ingested nor gap-filled positions)")
    return origin


# -- sections ---------------------------------------------------------------------------

# The gap map's rows: beyond MAP_DENSE_ROWS markers, rows MAP_DENSE_ROW_IN tall with
# labels of MAP_DENSE_LABEL_PT, the smallest that stay legible at the page's 80 dpi.
MAP_DENSE_ROWS = 40
MAP_ROW_IN, MAP_DENSE_ROW_IN = 0.14, 0.16
MAP_LABEL_PT, MAP_DENSE_LABEL_PT = 8.0, 7.5
MAP_GROUP_GAP_IN = 0.45  # between two groups of rows, room for the next group's heading
MAP_TOP_LABELS_ROWS = 60  # a map taller than this is labelled in time above too


def map_groups(labels: Sequence[str]) -> list[tuple[str, list[int]]]:
    """The gap map's groups of rows: (group, point indices in their order) for the
    markers, the unlabelled trajectories and a model's virtual points
    (:func:`schemas.point_groups.point_group`), the empty ones left out."""
    members: dict[str, list[int]] = {g: [] for g in GROUPS}
    for i, label in enumerate(labels):
        members[point_group(label)].append(i)
    return [(g, idx) for g, idx in members.items() if idx]


def gap_map(q: QCInputs) -> Plot:
    """Marker x time images coloured by origin code, one per group of points (markers,
    unlabelled trajectories, virtual points), with a legend of the codes shown."""
    origin = _final_origin(q)
    n_frames, n_points = origin.shape
    if origin.size == 0:
        raise Unavailable(f"no samples to map ({n_frames} frames, {n_points} points)")
    dense = n_points > MAP_DENSE_ROWS
    label_size = MAP_DENSE_LABEL_PT if dense else MAP_LABEL_PT
    row_px = _inches(MAP_DENSE_ROW_IN if dense else MAP_ROW_IN)
    names = [_label(s) for s in q.labels]
    groups = map_groups(q.labels)
    headed = len(groups) > 1
    top_labels = n_points > MAP_TOP_LABELS_ROWS
    top, bottom_margin, gap_px = _inches(0.45), _inches(0.55), _inches(MAP_GROUP_GAP_IN)
    # Under the title: the first group's heading, then the time labels above the map.
    top += (_inches(0.25) if headed else 0) + (_inches(0.2) if top_labels else 0)
    # A few markers get taller rows, filling the smallest image.
    spare = _inches(3.0) - top - bottom_margin - (len(groups) - 1) * gap_px
    row_px = max(row_px, spare // n_points)
    rows_px = n_points * row_px + (len(groups) - 1) * gap_px
    canvas = _Canvas(_inches(11), max(_inches(3.0), top + rows_px + bottom_margin))
    # Room for the longest name (measured) and the tick gap.
    longest = max((canvas.text_size(n, label_size)[0] for n in names), default=0)
    left = min(round(_px(TICK_LENGTH_PT + TICK_PAD_PT)) + longest + _inches(0.1), _inches(3.5))
    right = canvas.width - _inches(2.0)
    duration = n_frames / q.rate
    gap = round(_px(TICK_PAD_PT + 1))
    y = top
    panels = []
    for k, (group, idx) in enumerate(groups):
        panel = _Panel(canvas, left, y, right, y + len(idx) * row_px, (0.0, duration), (len(idx) - 0.5, -0.5))
        codes = origin[:, idx]
        # The map is painted inside the frame at screen resolution (see _map_pixels).
        canvas.paint(panel.inside, lambda height, width, codes=codes: _map_pixels(codes, height, width))
        last = k == len(groups) - 1
        panel.frame(yticks=False, xlabels=last, top_labels=k == 0 and top_labels)
        if headed:
            heading_y = panel.top - (_inches(0.2) if k == 0 and top_labels else 0) - _px(4)
            canvas.text(panel.left, heading_y, f"{GROUP_TITLES[group]}: {len(idx)}", 9.0, ha="left", va="bottom")
        # Names left of their rows, in place of tick labels.
        for row, i in enumerate(idx):
            canvas.text(panel.left - gap, float(panel.y(row)), names[i], label_size, ha="right", va="center")
        panels.append(panel)
        y = panel.bottom + gap_px
    panels[-1].xlabel("time (s)")
    present = sorted(set(np.unique(origin).tolist()))
    # Only the codes the map holds: a "missing" key where nothing is missing would say otherwise.
    keys = [_Key(f"{c} {ORIGIN_NAMES.get(c, 'unknown')}", ORIGIN_COLOURS.get(c, ORIGIN_UNKNOWN_COLOUR), patch=True)
            for c in present]
    draw_legend(canvas, panels[0].right + _inches(0.1), panels[0].top, keys, 8.0, title="origin")
    stage = "after gap filling" if q.filled_origin is not None else "as ingested (not gap-filled)"
    canvas.text((left + right + 1) / 2, _inches(0.45) - _px(TITLE_PAD_PT), f"Samples per marker over time, {stage}",
                TITLE_PT, ha="center", va="bottom")
    counts = {ORIGIN_NAMES.get(c, str(c)): int((origin == c).sum()) for c in present}
    caption = "; ".join(f"{k}: {v} samples ({100 * v / origin.size:.2f} %)" for k, v in counts.items())
    if headed:
        caption += ". Rows in groups: " + "; ".join(f"{GROUP_TITLES[g]}: {len(idx)}" for g, idx in groups)
    return Plot(canvas.png(), f"Gap map of {n_points} markers over {duration:.1f} s", caption)


# The RGB of each origin code (index 256: a code beyond uint8), as 0-255.
_PALETTE = (np.array([to_rgb(ORIGIN_COLOURS.get(code, ORIGIN_UNKNOWN_COLOUR)) for code in range(257)]) * 255
            ).round().astype(np.uint8)


def _code_rank(codes: np.ndarray) -> np.ndarray:
    """How much a sample's code has to be seen: missing 3, flagged invalid by the
    recorder or unknown 2, filled 1, measured 0."""
    not_fills = (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED)
    known_fill = np.isin(codes, [c for c in ORIGIN_COLOURS if c not in not_fills])
    return np.select([codes == ORIGIN_MISSING, codes == ORIGIN_MEASURED, known_fill], [3, 0, 1], default=2)


def column_codes(origin: np.ndarray, width: int) -> np.ndarray:
    """``(width, P)`` palette indices: for each of ``width`` equal spans of the frames of
    ``origin`` ``(F, P)``, the code of each marker that most has to be seen in it
    (missing over unknown over filled over measured, the higher code on a tie). A gap of
    one frame thus keeps its column however many frames share it; with fewer frames
    than columns, each frame spans several."""
    origin = np.asarray(origin)
    starts = (np.arange(width) * origin.shape[0]) // width
    if origin.dtype == np.uint8:
        # Every code a capture holds: each sample's score looked up (as 16-bit integers,
        # a quarter of the memory the reduction reads) instead of computed.
        score = _UINT8_SCORES[origin]
    else:
        codes = origin.astype(np.int64)
        index = np.where((codes >= 0) & (codes < 256), codes, 256)
        score = _code_rank(codes) * 512 + index
    return np.maximum.reduceat(score, starts, axis=0).astype(np.int64) % 512


# ``column_codes``' score of each uint8 code: its rank (``_code_rank``) then the code.
_UINT8_SCORES = (_code_rank(np.arange(256)) * 512 + np.arange(256)).astype(np.int16)


def _map_pixels(origin: np.ndarray, height: int, width: int) -> np.ndarray:
    """The gap map as ``(height, width, 3)`` RGB: marker rows top to bottom, time left
    to right, each pixel column summarising its frames (:func:`column_codes`)."""
    n_points = origin.shape[1]
    rows = ((np.arange(height) + 0.5) * n_points / height).astype(np.intp)
    # Coloured once per marker and column, then each marker's row repeated down its
    # pixel rows: the palette is looked up P times per column rather than ``height``.
    return _PALETTE[column_codes(origin, width).T][rows]


def worst_gaps(q: QCInputs, limit: int) -> list[tuple[int, int, int]]:
    """The longest gaps that gap filling filled at least in part: (marker, start, stop)
    frames, those of markers on the body first (an unlabelled trajectory or a model's
    virtual point is nobody's marker), longest first."""
    if q.filled is None or q.filled_origin is None:
        raise Unavailable("no gap-filled positions in this derived version")
    # Not measured as ingested: missing, or flagged invalid by the recorder.
    was_missing = q.origin != ORIGIN_MEASURED if q.origin is not None else q.filled_origin != ORIGIN_MEASURED
    body = body_marker_mask(q.labels) if len(q.labels) == was_missing.shape[1] else [True] * was_missing.shape[1]
    filled = fill_mask(q.filled_origin)
    found = []
    for marker in range(was_missing.shape[1]):
        for start, stop in _runs(was_missing[:, marker]):
            if filled[start:stop, marker].any():
                found.append((not body[marker], stop - start, marker, start, stop))
    found.sort(key=lambda g: (g[0], -g[1], g[2], g[3]))
    return [(m, a, b) for _, _, m, a, b in found[:limit]]


def _dashes(lw: float) -> tuple[float, float]:
    """matplotlib's ``--`` at line width ``lw`` points (its dashes scale with the line)."""
    return (3.7 * lw, 1.6 * lw)


def _row_panels(canvas: _Canvas, top: int, height: int, n: int, *, left: float, right: float, wspace: float
                ) -> list[_Panel]:
    """``n`` panels side by side, ``height`` pixels tall from pixel row ``top``, with
    ``left``, ``right`` and ``wspace`` inch margins."""
    usable = canvas.width - _inches(left) - _inches(right) - _inches(wspace) * (n - 1)
    width = usable / n
    out = []
    for k in range(n):
        x0 = _inches(left) + k * (width + _inches(wspace))
        out.append(_Panel(canvas, round(x0), top, round(x0 + width), top + height))
    return out


def _time_limits(t: np.ndarray) -> tuple[float, float]:
    return (float(t[0]), float(t[-1])) if t.size > 1 and t[-1] > t[0] else data_limits(t)


def filled_vs_measured(q: QCInputs, limit: int = 4) -> Plot:
    """For each worst gap: x, y, z over a window around it, measured against filled."""
    gaps = worst_gaps(q, limit)
    if not gaps or q.filled is None or q.filled_origin is None:
        raise Unavailable("gap filling filled no samples (no gaps, or none fillable)")
    # The measured samples: as ingested, else those gap filling kept.
    measured_from = (q.positions, q.origin) if q.positions is not None and q.origin is not None else (
        q.filled, q.filled_origin)
    t = _times(q.filled.shape[0], q.rate)
    # One row of three panels per gap, each row with its own time window; the time axis
    # is labelled under the last.
    row_top, axes_h, row_bottom, last_bottom = _inches(0.35), _inches(1.6), _inches(0.3), _inches(0.55)
    canvas = _Canvas(_inches(11), len(gaps) * (row_top + axes_h + row_bottom) + last_bottom - row_bottom)
    y = 0
    for row, gap in enumerate(gaps):
        last = row == len(gaps) - 1
        panels = _row_panels(canvas, y + row_top, axes_h, 3, left=0.85, right=0.15, wspace=0.85)
        _gap_row(canvas, panels, q, measured_from, t, gap, last)
        y += row_top + axes_h + row_bottom
    caption = ", ".join(f"{q.labels[m]} ({(b - a) / q.rate:.2f} s)" for m, a, b in gaps)
    return Plot(canvas.png(), f"Filled against measured trajectories around the {len(gaps)} longest gaps",
                f"Longest filled gaps: {caption}. Shaded: the gap; black: measured; dashed: filled "
                "(a dot: a lone filled sample).")


def _gap_row(canvas: _Canvas, panels: Sequence[_Panel], q: QCInputs, measured_from: tuple[np.ndarray, np.ndarray],
             t: np.ndarray, gap: tuple[int, int, int], last: bool) -> None:
    """x, y, z of one gap's marker over a window around the gap: measured (of
    ``measured_from``, positions ``(F, P, 3)`` and their origin codes ``(F, P)``), and
    filled per method, the gap shaded; a legend of the methods on the row's title line."""
    assert q.filled is not None and q.filled_origin is not None
    marker, start, stop = gap
    lo, hi, methods = _gap_window(q, gap)
    codes = q.filled_origin[lo:hi, marker]
    window = t[lo:hi]
    # Each frame owns the half frame either side of its time, so a one-frame gap is
    # shaded one frame wide rather than not at all.
    half = 0.5 / q.rate
    positions, origin = measured_from
    # Measured samples only: a flagged one keeps coordinates but is no measurement.
    measured_xyz = np.where((origin[lo:hi, marker] == ORIGIN_MEASURED)[:, None], positions[lo:hi, marker], np.nan)
    for k, (panel, axis) in enumerate(zip(panels, "xyz", strict=True)):
        measured = measured_xyz[:, k] * 1000
        filled = {code: np.where(codes == code, q.filled[lo:hi, marker, k] * 1000, np.nan) for code in methods}
        panel.xlim = data_limits(window)
        panel.ylim = data_limits(measured, *filled.values())
        panel.xspan(t[start] - half, t[stop - 1] + half, "#f3e5ab", alpha=0.5)
        panel.line(window, measured, "black", 1.2)
        for code, values in filled.items():
            colour = ORIGIN_COLOURS.get(code, ORIGIN_UNKNOWN_COLOUR)
            panel.line(window, values, colour, 1.6, dashes=_dashes(1.6))
            # A line needs two samples: a lone filled sample gets a dot, or it would not show.
            alone = isolated_samples(codes == code)
            panel.dots(window[alone], values[alone], 5.0, colour)
        panel.frame(x_nbins=5, y_nbins=5)
        panel.ylabel(f"{axis} (mm)", left=0.6)
        if last:
            panel.xlabel("time (s)")
    panels[0].title(f"{_label(q.labels[marker])}: gap of {(stop - start) / q.rate:.2f} s at {t[start]:.2f} s",
                    9.0, loc="left")
    # The row's legend names that row's methods only, on the row's title line, right of
    # the title: inside a panel it would hide samples (the curves fill the panels).
    keys = [_Key("measured", "black", 1.2)] + [
        _Key(f"filled: {ORIGIN_NAMES.get(code, code)}", ORIGIN_COLOURS.get(code, ORIGIN_UNKNOWN_COLOUR), 1.6,
             dashes=_dashes(1.6), dot=True) for code in methods]
    width, height = legend_size(canvas, keys, 7.0, ncols=len(keys))
    draw_legend(canvas, panels[-1].right + 1 - width, panels[0].top - height, keys, 7.0, ncols=len(keys),
                frame=False)


def isolated_samples(mask: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: the True samples of ``mask`` (``(n,)`` bool) whose neighbours on
    both sides are False (or outside the array)."""
    padded = np.concatenate(([False], mask, [False]))
    return mask & ~padded[:-2] & ~padded[2:]


def _gap_window(q: QCInputs, gap: tuple[int, int, int]) -> tuple[int, int, list[int]]:
    """The frames shown around a gap, ``lo:hi`` (the gap's length or half a second each
    side, whichever is longer), and the fill methods in them."""
    assert q.filled_origin is not None
    marker, start, stop = gap
    pad = max(stop - start, int(0.5 * q.rate))
    lo, hi = max(0, start - pad), min(q.filled_origin.shape[0], stop + pad)
    codes = q.filled_origin[lo:hi, marker]
    return lo, hi, sorted(set(codes[~np.isin(codes, (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED))].tolist()))


def _motion(q: QCInputs) -> MotionResult:
    if q.motion is None:
        raise Unavailable("no solved skeleton motion in this derived version")
    return q.motion


def _time_panels(n: int, axes_height: float, *, left: float, right: float, top: float, gap: float,
                 bottom: float) -> tuple[_Canvas, list[_Panel]]:
    """A canvas 11 inches wide of ``n`` panels over one time axis, stacked top to
    bottom: ``top`` inches above the first for its title, ``gap`` between panels,
    ``bottom`` under the last for the time axis."""
    axes_h = _inches(axes_height)
    canvas = _Canvas(_inches(11), _inches(top) + n * axes_h + (n - 1) * _inches(gap) + _inches(bottom))
    panels = []
    for k in range(n):
        y = _inches(top) + k * (axes_h + _inches(gap))
        panels.append(_Panel(canvas, _inches(left), y, canvas.width - _inches(right), y + axes_h))
    return canvas, panels


def _time_panel(panel: _Panel, t: np.ndarray, curves: Sequence[tuple[np.ndarray, str, float]], last: bool,
                ylabel: str, ylabel_left: float, *, y_nbins: int | None = None) -> None:
    """Curves ``(values, colour, lw)`` over the times ``t``, framed, the y axis
    labelled, the time axis under the ``last`` panel only."""
    panel.xlim = _time_limits(t)
    panel.ylim = data_limits(*(values for values, _, _ in curves))
    for values, colour, lw in curves:
        panel.line(t, values, colour, lw)
    panel.frame(xlabels=last, y_nbins=y_nbins)
    panel.ylabel(ylabel, ylabel_left)
    if last:
        panel.xlabel("time (s)")


def _varying_bones(m: MotionResult) -> tuple[list[tuple[str, np.ndarray]], list[str]]:
    """(name, deviation from the calibrated length in mm per frame) of the bones whose
    length varies, and the names of those held at their calibrated length."""
    sk = m.skeleton
    varying, held = [], []
    for j in (j for j in range(1, sk.n_joints) if sk.segment_lengths[j] > 0):
        length = np.linalg.norm(m.world_positions[:, j] - m.world_positions[:, sk.parents[j]], axis=1)
        deviation = (length - sk.segment_lengths[j]) * 1000
        # Bones the solver holds at their calibrated length would only draw a flat line
        # over the ones that vary (joints in a socket); they are listed instead.
        if not np.isfinite(deviation).any() or np.nanmax(np.abs(deviation)) < STABLE_BONE_MM:
            held.append(sk.joint_names[j])
        else:
            varying.append((sk.joint_names[j], deviation))
    return varying, held


def bone_lengths(q: QCInputs) -> Plot:
    """Per-bone deviation from the calibrated length over time, the solver's largest
    deviation per frame (when there is one to see) and the marker reconstruction RMS."""
    m = _motion(q)
    t = m.times
    varying, held = _varying_bones(m)
    finite = m.bone_length_deviation[np.isfinite(m.bone_length_deviation)]
    largest = float(finite.max()) * 1000 if finite.size else float("nan")
    # The solver poses rigid bones from their calibrated offsets (FK) and two-bone IK
    # keeps both lengths, so outside the sockets the deviation is rounding: a panel
    # of it would be a flat line at zero. It is drawn only when it is not.
    solver_panel = bool(finite.size) and largest >= STABLE_BONE_MM
    canvas, panels = _time_panels(3 if solver_panel else 2, 2.0, left=1.0, right=1.6, top=0.35, gap=0.3,
                                  bottom=0.55)
    bones, rms = panels[0], panels[-1]
    colours = [CYCLE[k % len(CYCLE)] for k in range(len(varying))]
    curves = [(deviation, colour, 0.8) for (_, deviation), colour in zip(varying, colours, strict=True)]
    _time_panel(bones, t, curves, False, "length - calibrated (mm)", 0.5)
    if varying:
        bones.hline(0.0, "#999999", 0.6)
        draw_legend(canvas, bones.right + _inches(0.1), bones.top,
                    [_Key(_label(name), colour, 1.0) for (name, _), colour in zip(varying, colours, strict=True)], 7.0)
    else:
        bones.note(f"every bone held within {STABLE_BONE_MM} mm of its calibrated length")
    bones.title("Bone-length stability: bones that vary, against their calibrated length")
    if solver_panel:
        _time_panel(panels[1], t, [(m.bone_length_deviation * 1000, "#d62728", 1.0)], False,
                    "solver's largest\ndeviation (mm)", 0.5)
    _time_panel(rms, t, [(m.marker_rms * 1000, "#1f77b4", 1.0)], True, "marker RMS (mm)", 0.5)
    solved_rms = m.marker_rms[np.isfinite(m.marker_rms)]
    median_rms = float(np.median(solved_rms)) * 1000 if solved_rms.size else float("nan")
    caption = "Top: bones whose length varies (joints that move in a socket, such as the hips, do so by design); "
    if solver_panel:
        caption += (f"middle: the solver's largest deviation of a bone outside the sockets per frame (largest "
                    f"{largest:.3g} mm); ")
    elif finite.size:
        caption += ("the solver keeps every bone outside the sockets at its calibrated length by construction "
                    f"(largest deviation over the trial {largest:.2g} mm), so there is no deviation over time to "
                    "plot; ")
    else:
        caption += "no bone outside the sockets was solved in any frame; "
    caption += ("bottom: markers predicted from the solved skeleton against the measured ones, median "
                f"{median_rms:.2f} mm.")
    if held:
        caption += f" Held within {STABLE_BONE_MM} mm of their calibrated length throughout: {', '.join(held)}."
    return Plot(canvas.png(), "Bone-length deviation and marker RMS over time", caption)


SIDE_COLOURS = (("left", "#1f77b4"), ("right", "#d62728"))


def hip_displacement(q: QCInputs) -> Plot:
    """Each hip's and shoulder's distance from its capsule point over time (mm)."""
    m = _motion(q)
    t = m.times
    canvas, (hips, shoulders) = _time_panels(2, 1.7, left=0.85, right=0.8, top=0.35, gap=0.2, bottom=0.55)
    for panel, displacement, name, last in ((hips, m.hip_displacement, "hip (mm)", False),
                                            (shoulders, m.shoulder_displacement, "shoulder (mm)", True)):
        _time_panel(panel, t, [(displacement[:, k] * 1000, colour, 1.0) for k, (_, colour) in enumerate(SIDE_COLOURS)],
                    last, name, 0.45)
    hips.title("Hip and shoulder displacement from the capsule point")
    draw_legend(canvas, hips.right + _inches(0.1), hips.top, [_Key(side, colour, 1.0) for side, colour in SIDE_COLOURS],
                8.0)
    peak = np.nanmax(m.hip_displacement, axis=0) * 1000 if np.isfinite(m.hip_displacement).any() else [np.nan] * 2
    return Plot(canvas.png(), "Hip displacement over time",
                f"Peak hip displacement: left {peak[0]:.1f} mm, right {peak[1]:.1f} mm.")


def main_joints(names: Sequence[str]) -> list[str]:
    """The main joints present (hips, knees, ankles, shoulders, elbows), else the first
    eight non-root joints."""
    found = [n for base in MAIN_JOINTS for n in names if n.split("_")[0] == base]
    return found or list(names[1:9])


ANGLE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c")  # e1, e2, e3
JOINT_PANEL_HEIGHT = 1.7  # inches, the axes of one joint


def joint_angles(q: QCInputs) -> Plot:
    """Euler angles (degrees, declared order) of the main joints over time, two joints
    a row; one legend above the rows, the time axis under the last."""
    m = _motion(q)
    sk = m.skeleton
    joints = main_joints(sk.joint_names)
    if not joints:
        raise Unavailable("the skeleton has no joint besides the root")
    pairs = [joints[i:i + 2] for i in range(0, len(joints), 2)]
    legend_h, row_top, axes_h, row_bottom, last_bottom = (_inches(0.45), _inches(0.3), _inches(JOINT_PANEL_HEIGHT),
                                                          _inches(0.1), _inches(0.55))
    canvas = _Canvas(_inches(11), legend_h + len(pairs) * (row_top + axes_h + row_bottom) + last_bottom - row_bottom)
    keys = [_Key(f"e{k + 1}: {('first', 'second', 'third')[k]} axis of the joint's order", c, 1.5)
            for k, c in enumerate(ANGLE_COLOURS)]
    width, _ = legend_size(canvas, keys, 8.0, ncols=3)
    draw_legend(canvas, (canvas.width - width) / 2, _inches(0.05), keys, 8.0, ncols=3, frame=False)
    y = legend_h
    for row, pair in enumerate(pairs):
        last = row == len(pairs) - 1
        for panel, name in zip(_row_panels(canvas, y + row_top, axes_h, 2, left=0.7, right=0.15, wspace=0.65), pair,
                               strict=False):
            j = sk.index(name)
            order = sk.rotation_orders[j]
            _time_panel(panel, m.times, [(m.euler_deg[:, j, k], ANGLE_COLOURS[k], 1.0) for k in range(3)], last,
                        "deg", 0.45, y_nbins=4)
            # The axis of each angle in the title, one legend for the figure.
            panel.title(f"{_label(name)} ({order}): e1 {order[0]}, e2 {order[1]}, e3 {order[2]}", 9.0, loc="left")
        y += row_top + axes_h + row_bottom
    return Plot(canvas.png(), f"Joint angles of {len(joints)} joints",
                "Euler angles relative to the parent segment, in each joint's declared order: " + ", ".join(joints))


def pose_frames(motion: MotionResult, n: int) -> list[int]:
    """Up to ``n`` frames spread over the trial where most joints are solved."""
    solved = np.isfinite(motion.world_positions).all(axis=2).mean(axis=1)
    good = np.flatnonzero(solved >= 0.8)
    if good.size == 0:
        return []
    picks = good[np.round(np.linspace(0.1, 0.9, n) * (good.size - 1)).astype(int)]
    return np.unique(picks).tolist()


# The view of the pose panels: matplotlib's mplot3d angles, degrees.
POSE_ELEVATION, POSE_AZIMUTH = 12.0, -60.0
FLOOR_STEP = 0.25  # m, the squares of the floor drawn under a pose


def view_basis(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """``(2, 3)`` rows: the screen's right and up directions in the lab frame for an
    orthographic camera at that elevation and azimuth (mplot3d's convention, z up)."""
    e, a = np.radians(elevation_deg), np.radians(azimuth_deg)
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    up = np.array([-np.sin(e) * np.cos(a), -np.sin(e) * np.sin(a), np.cos(e)])
    return np.stack([right, up])


LAB_AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z


def _floor(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The floor (z = 0) under joint positions ``p`` ``(J, 3)``: ``(S, 2, 3)`` segments
    of a grid of :data:`FLOOR_STEP` squares one square beyond the footprint, and the
    grid's corner, where the lab axes are drawn from."""
    low, high = np.nanmin(p, axis=0), np.nanmax(p, axis=0)
    lo = np.floor(low[:2] / FLOOR_STEP) * FLOOR_STEP - FLOOR_STEP
    hi = np.ceil(high[:2] / FLOOR_STEP) * FLOOR_STEP + FLOOR_STEP
    segments = []
    for axis in (0, 1):
        for value in np.arange(lo[axis], hi[axis] + FLOOR_STEP / 2, FLOOR_STEP):
            line = np.zeros((2, 3))
            line[:, axis] = value
            line[:, 1 - axis] = (lo[1 - axis], hi[1 - axis])
            segments.append(line)
    return np.stack(segments), np.array([lo[0], lo[1], 0.0])


POSE_GAP = 0.3  # m on screen between the floors of two poses


@dataclass
class _Pose:
    """One pose laid out in screen metres (x right, y up): its floor, lab axes with
    their labels, bones, joints and title."""

    floor: np.ndarray
    axes: np.ndarray
    axis_labels: np.ndarray
    bones: np.ndarray
    bone_colours: list[str]
    joints: np.ndarray
    centre: float
    title: str


def _pose_layout(p: np.ndarray, parents: Sequence[int], colours: Sequence[str], basis: np.ndarray, left: float,
                 title: str) -> tuple[_Pose, float]:
    """One pose ``p`` ``(J, 3)`` projected by ``basis``, placed with its floor's left
    edge at ``left`` and its floor's lowest point at 0 (screen metres); returns it and
    its floor's right edge."""
    floor, corner = _floor(p)
    flat_floor = floor @ basis.T
    shift = np.array([left, 0.0]) - flat_floor.reshape(-1, 2).min(axis=0)

    def screen(points: np.ndarray) -> np.ndarray:
        return points @ basis.T + shift

    tips = corner + 2 * FLOOR_STEP * np.eye(3)
    axes = screen(np.stack([np.broadcast_to(corner, (3, 3)), tips], axis=1))
    # Labels centred a little beyond each tip, so none sits on its own line (z points up).
    labels = screen(corner + 2.5 * FLOOR_STEP * np.eye(3))
    bones = [j for j in range(1, len(parents)) if np.isfinite(p[[parents[j], j]]).all()]
    ends = np.array([[parents[j], j] for j in bones], dtype=np.intp).reshape(-1, 2)
    right = left + float(np.ptp(flat_floor[..., 0]))
    pose = _Pose(flat_floor + shift, axes, labels, screen(p[ends]), [colours[j] for j in bones],
                 screen(p[np.isfinite(p).all(axis=1)]), (left + right) / 2, title)
    return pose, right


def skeleton_poses(q: QCInputs, n: int = 4) -> Plot:
    """A few frames of the solved skeleton in the lab frame (left blue, right red), seen
    from one oblique view at equal scale, with the floor under it and the lab axes."""
    m = _motion(q)
    frames = pose_frames(m, n)
    if not frames:
        raise Unavailable("no frame has most joints solved")
    sk = m.skeleton
    basis = view_basis(POSE_ELEVATION, POSE_AZIMUTH)
    colours = ["#1f77b4" if s.endswith("_l") else "#d62728" if s.endswith("_r") else "#333333"
               for s in sk.joint_names]
    poses, left = [], 0.0
    for f in frames:
        pose, left = _pose_layout(m.world_positions[f], sk.parents, colours, basis, left, f"t = {f / m.rate:.2f} s")
        poses.append(pose)
        left += POSE_GAP
    canvas = _Canvas(_inches(2.8 * len(frames)), _inches(4.6))
    # The poses side by side at one scale (equal in x and y), centred in the box with
    # a margin of 5 % of their extent.
    box_l, box_t = _inches(0.1), _inches(0.35)
    box_w, box_h = canvas.width - _inches(0.2), canvas.height - _inches(0.45)
    every = np.concatenate([np.concatenate([pz.floor.reshape(-1, 2), pz.axes.reshape(-1, 2), pz.axis_labels,
                                            pz.bones.reshape(-1, 2), pz.joints]) for pz in poses])
    low, high = every.min(axis=0), every.max(axis=0)
    span = np.maximum((high - low) * 1.1, 1e-6)
    scale = min(box_w / span[0], box_h / span[1])
    middle = (low + high) / 2

    def px(points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, float)
        return np.stack([box_l + box_w / 2 + (points[..., 0] - middle[0]) * scale,
                         box_t + box_h / 2 - (points[..., 1] - middle[1]) * scale], axis=-1)

    floors = np.concatenate([pz.floor for pz in poses])
    canvas.segments(px(floors), ["#dddddd"], 0.6, cap="projecting")
    for pose in poses:
        canvas.segments(px(pose.axes), LAB_AXIS_COLOURS, 1.2, cap="projecting")
        for at, name, colour in zip(px(pose.axis_labels), "xyz", LAB_AXIS_COLOURS, strict=True):
            canvas.text(at[0], at[1], name, 7.0, colour, ha="center", va="center")
    bones = np.concatenate([pz.bones for pz in poses])
    canvas.segments(px(bones), [c for pz in poses for c in pz.bone_colours], 2.0, cap="projecting")
    canvas.dots(px(np.concatenate([pz.joints for pz in poses])), math.sqrt(6.0), "black")
    for pose in poses:
        canvas.text(float(px(np.array([pose.centre, 0.0]))[0]), box_t - _px(6.0), pose.title, 9.0, ha="center",
                    va="bottom")
    return Plot(canvas.png(), f"Skeleton poses at {len(frames)} frames",
                "Solved joint positions in the lab frame at equal scale, seen from above the floor "
                f"(elevation {POSE_ELEVATION:g} deg, azimuth {POSE_AZIMUTH:g} deg); left side blue, right side "
                f"red; grey: the floor in {FLOOR_STEP:g} m squares; "
                f"the lab x, y, z axes {2 * FLOOR_STEP:g} m long in red, "
                "green, blue.")


SECTIONS: tuple[tuple[str, str, Callable[[QCInputs], Plot]], ...] = (
    ("gap-map", "Gap map", gap_map),
    ("filled-vs-measured", "Filled against measured around the worst gaps", filled_vs_measured),
    ("bone-lengths", "Bone-length stability", bone_lengths),
    ("hip-displacement", "Hip displacement", hip_displacement),
    ("joint-angles", "Joint angles", joint_angles),
    ("skeleton-poses", "Skeleton poses", skeleton_poses),
)


# -- the page ---------------------------------------------------------------------------

_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1100px; color: #222; }
table { border-collapse: collapse; } td, th { padding: 2px 10px; text-align: left; border-bottom: 1px solid #ddd; }
img { max-width: 100%; border: 1px solid #eee; } .na { color: #8a5300; background: #fff6e5; padding: .5em; }
.swatch { display: inline-block; width: 1em; height: 1em; vertical-align: middle; margin-right: .4em; }
.verdict { padding: .6em 1em; margin: 1em 0; border-left: .5em solid; } .verdict h2 { margin: 0 0 .3em; }
.verdict-pass { background: #eaf6ea; border-color: #2ca02c; } \
.verdict-warn { background: #fff6e0; border-color: #e6a700; }
.verdict-fail { background: #fdeaea; border-color: #d62728; } \
.verdict-unknown { background: #f0f0f0; border-color: #888; }
"""
# The stages each section draws on, in chain order: a section that is not available
# says why when one of them was skipped or failed.
SECTION_STAGES: dict[str, tuple[str, ...]] = {
    "filled-vs-measured": ("gapfill",),
    "bone-lengths": ("skeleton", "motion"),
    "hip-displacement": ("skeleton", "motion"),
    "joint-angles": ("skeleton", "motion"),
    "skeleton-poses": ("skeleton", "motion"),
}


def _facts_table(facts: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in facts.items())
    return f"<table class='facts'>{rows}</table>"


def _legend_table(flagged: bool = False) -> str:
    """The origin codes; ``flagged`` (254) only on the page of a capture that holds
    such samples, so that every other page stays as its version made it."""
    rows = "".join(f"<tr><td><span class='swatch' style='background:{c}'></span>{code}</td>"
                   f"<td>{html.escape(ORIGIN_NAMES.get(code, str(code)))}</td></tr>"
                   for code, c in ORIGIN_COLOURS.items() if flagged or code != ORIGIN_FLAGGED)
    return f"<table class='legend'><tr><th>origin code</th><th>meaning</th></tr>{rows}</table>"


def stage_reason(anchor: str, stage_log: Mapping[str, Any] | None) -> str | None:
    """Why the stages behind section ``anchor`` made nothing, from the capture's stage
    log (stage name to ``{"status", "note"}``): the first skipped or failed one, as
    ``"the skeleton stage was skipped: <its note>"``; None when none was."""
    for stage in SECTION_STAGES.get(anchor, ()):
        entry = (stage_log or {}).get(stage)
        if isinstance(entry, Mapping) and entry.get("status") in ("skipped", "failed"):
            note = f": {entry['note']}" if entry.get("note") else ""
            return f"the {stage} stage {'was skipped' if entry['status'] == 'skipped' else 'failed'}{note}"
    return None


def _section(anchor: str, heading: str, draw: Callable[[QCInputs], Plot], q: QCInputs,
             stage_log: Mapping[str, Any] | None = None) -> str:
    try:
        plot = draw(q)
        body = (f"<figure><img src='data:image/png;base64,{plot.png_base64}' alt='{html.escape(plot.alt)}'>"
                f"<figcaption>{html.escape(plot.caption)}</figcaption></figure>")
    except Unavailable as why:
        reason = stage_reason(anchor, stage_log)
        body = (f"<p class='na'>not available: {html.escape(str(why))}"
                f"{html.escape(f' ({reason})' if reason else '')}</p>")
    except Exception as exc:  # a bad input must cost one section, never the report
        body = ("<p class='na'>not available: the plot failed "
                f"({html.escape(type(exc).__name__)}: {html.escape(str(exc))})</p>")
    return f"<section id='{anchor}'><h2>{html.escape(heading)}</h2>{body}</section>"


def _summary(q: QCInputs) -> dict[str, Any]:
    arrays = [a for a in (q.filled_origin, q.origin) if a is not None]
    facts: dict[str, Any] = {"markers": len(q.labels), "rate (Hz)": f"{q.rate:g}"}
    if arrays:
        n_frames = arrays[0].shape[0]
        facts["frames"] = n_frames
        facts["duration (s)"] = f"{n_frames / q.rate:.3f}" if q.rate > 0 else "-"
    for key, origin in (("missing as ingested", q.origin), ("missing after gap filling", q.filled_origin)):
        if origin is not None:
            facts[key] = f"{100 * float((origin == ORIGIN_MISSING).mean()):.2f} %" if origin.size else "no samples"
    for key, origin in (("flagged invalid by the recorder, as ingested", q.origin),
                        ("flagged invalid by the recorder, unfilled", q.filled_origin)):
        if origin is not None and origin.size and (origin == ORIGIN_FLAGGED).any():
            facts[key] = f"{100 * float((origin == ORIGIN_FLAGGED).mean()):.2f} % (code 254, never measured)"
    if q.motion is not None:
        facts["joints"] = q.motion.skeleton.n_joints
    return facts


def qc_measures(q: QCInputs) -> dict[str, float | None]:
    """The QC verdict's measures of ``q`` (:func:`archive.qc_verdict.capture_measures`):
    the origin codes after gap filling (as ingested when there was none) of the
    markers on the body, the solved motion's marker RMS and bones."""
    origin = q.filled_origin if q.filled_origin is not None else q.origin
    m = q.motion
    return capture_measures(
        rate=q.rate, filled_origin=origin, body_markers=np.array(body_marker_mask(q.labels), bool),
        marker_rms=None if m is None else m.marker_rms,
        world_positions=None if m is None else m.world_positions,
        parents=None if m is None else m.skeleton.parents)


def qc_record(q: QCInputs) -> dict[str, Any]:
    """What ``qc.json`` holds: ``verdict`` (pass, warn, fail, or None when nothing
    could be measured), ``reasons``, ``measures`` (value, unit, thresholds and level of
    each) and ``thresholds_version``."""
    measures = qc_measures(q)
    return judge(measures).to_dict(measures)


def _measure_row(m: Mapping[str, Any]) -> str:
    value = "-" if m["value"] is None else f"{m['value']:.3g}"
    cells = (m["label"], value, m["unit"], f"{m['warn_above']:g}", f"{m['fail_above']:g}", m["level"] or "not measured")
    return "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>"


def _verdict_block(record: Mapping[str, Any]) -> str:
    verdict = record.get("verdict")
    rows = "".join(_measure_row(m) for m in record["measures"].values())
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in record["reasons"])
    return (f"<div id='qc-verdict' class='verdict verdict-{verdict or 'unknown'}'>"
            f"<h2>QC verdict: {html.escape(verdict or 'unknown (nothing could be measured)')}</h2>"
            f"<ul>{reasons}</ul><table class='measures'><tr><th>measure</th><th>value</th><th>unit</th>"
            f"<th>warn above</th><th>fail above</th><th>level</th></tr>{rows}</table>"
            f"<p>Thresholds declared in <code>schemas/qc_thresholds.py</code> (version "
            f"{html.escape(str(record['thresholds_version']))}); the verdict is the worst level. Shares and "
            "filled runs count the markers on the body, not unlabelled trajectories nor a modelling "
            "package's virtual points.</p></div>")


def _stages_table(stage_log: Mapping[str, Any] | None) -> str:
    """Each stage's status and note as the pipeline recorded them (a skipped stage
    says why); nothing when no log was given."""
    rows = []
    for name, entry in (stage_log or {}).items():
        if not isinstance(entry, Mapping):
            continue
        note = entry.get("note") or (f"from {entry['from']}" if entry.get("from") else "")
        cells = (name, entry.get("status", ""), note)
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>")
    if not rows:
        return ""
    return ("<h2>Stages</h2><table class='stages'><tr><th>stage</th><th>status</th><th>note</th></tr>"
            f"{''.join(rows)}</table>")


def render_qc_html(q: QCInputs, *, title: str = "QC report", facts: Mapping[str, Any] | None = None,
                   stage_log: Mapping[str, Any] | None = None, record: Mapping[str, Any] | None = None) -> str:
    """The QC page for ``q`` as one self-contained HTML string.

    The QC verdict (``record``, :func:`qc_record` of ``q`` when not given) heads it;
    ``facts`` (capture id, sha256, version key, session fields ...) are shown in a
    table under it, escaped; ``stage_log`` (stage name to its recorded ``status`` and
    ``note``) is listed, and a section whose stage was skipped or failed gives the
    reason. Every section of :data:`SECTIONS` appears, with its image or a
    ``not available: ...`` note.
    """
    if q.rate <= 0:
        raise ValueError("rate must be positive (Hz)")
    head = {**(facts or {}), **_summary(q)}
    flagged = any(a is not None and (a == ORIGIN_FLAGGED).any() for a in (q.origin, q.filled_origin))
    verdict = _verdict_block(record if record is not None else qc_record(q))
    sections = "".join(_section(anchor, heading, draw, q, stage_log) for anchor, heading, draw in SECTIONS)
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>{verdict}{_facts_table(head)}{_stages_table(stage_log)}"
            f"<h2>Origin codes</h2>{_legend_table(flagged)}{sections}</body></html>\n")


def write_qc_html(path: str | Path, text: str) -> Path:
    """Write a rendered page atomically (temporary file, rename). Write it into a
    derived directory *before* that directory is bagged: a bag's payload never changes."""
    path = Path(path)
    with atomic_path(path, ".html") as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


# -- from files on disk -------------------------------------------------------------------

def _align(labels: Sequence[str], other: Sequence[str], array: np.ndarray) -> np.ndarray | None:
    """``array``'s point columns (ordered as ``other``) reordered to ``labels``."""
    lookup = {name: i for i, name in enumerate(other)}
    if not all(name in lookup for name in labels):
        return None
    return _point_columns(array, [lookup[name] for name in labels])


def _point_columns(array: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """``array``'s point columns (axis 1) in ``order``: the array itself, not a copy,
    when they are in that order already (as the pipeline writes them: most captures
    are all markers, in the order the other files keep)."""
    return array if np.array_equal(order, np.arange(array.shape[1])) else array[:, order]


def inputs_from_derived(directory: str | Path) -> tuple[QCInputs, dict[str, str]]:
    """QC inputs from a derived directory: the capture carrier (``archive.carriers``),
    and where present the Parquet motion archive (``markers.parquet`` gap-filled,
    ``joints/skeleton/quality.parquet``). Returns the inputs and notes on what could not
    be read (each section then says it is not available)."""
    directory = Path(directory)
    notes: dict[str, str] = {}
    labels: tuple[str, ...] = ()
    rate = 0.0
    positions = origin = filled = filled_origin = None
    motion = None
    if has_carrier(directory, "capture"):
        try:
            # The fields the page draws, not the whole capture: its residuals, analog
            # channels and C3D parameters were a third of the report's reading.
            capture = load_fields(directory, "capture", ("labels", "point_kinds", "rate", "positions", "origin"))
            all_positions, all_origin = capture["positions"], capture["origin"]
            n_points = len(capture["labels"])
            if all_positions.shape[1:] != (n_points, 3) or all_origin.shape != all_positions.shape[:2]:
                raise ValueError(f"positions {all_positions.shape} and origin {all_origin.shape} do not match "
                                 f"{n_points} labels")
            keep = marker_indices_of(capture["point_kinds"])
            labels = tuple(capture["labels"][i] for i in keep)
            rate = float(capture["rate"])
            positions, origin = _point_columns(all_positions, keep), _point_columns(all_origin, keep)
        except Exception as exc:
            notes["capture carrier"] = f"unreadable: {type(exc).__name__}: {exc}"
    if any((directory / f).is_file() for f in ("markers.parquet", "joints.parquet")):
        try:
            archived = read_motion_archive(directory)
            if archived.markers is not None:
                mk = archived.markers
                if not labels:
                    labels, rate = tuple(mk.labels), mk.rate
                filled = _align(labels, mk.labels, mk.positions)
                filled_origin = _align(labels, mk.labels, mk.origin)
            motion = archived.motion
            rate = rate or (motion.rate if motion is not None else 0.0)
        except Exception as exc:
            notes["motion archive"] = f"unreadable: {type(exc).__name__}: {exc}"
    if rate <= 0:
        raise FileNotFoundError(f"{directory}: no capture carrier or motion archive to report on")
    return QCInputs(labels, rate, positions, origin, filled, filled_origin, motion), notes


def write_qc_report(directory: str | Path, *, title: str | None = None, facts: Mapping[str, Any] | None = None,
                    stage_log: Mapping[str, Any] | None = None) -> Path:
    """Render ``<directory>/qc.html`` and write the verdict to ``<directory>/qc.json``
    (:func:`qc_record`) from the files in a derived directory (see
    :func:`inputs_from_derived`); returns the page's path. ``facts`` (capture id,
    version key, session fields ...) head the page; the source sha256 and reader come
    from the files; ``stage_log`` is the stages' record so far (why a stage was
    skipped). Call it on a directory still in staging, before bagging."""
    directory = Path(directory)
    q, notes = inputs_from_derived(directory)
    provenance, carrier = read_json_object(directory / "provenance.json"), read_json_object(directory / "capture.json")
    head: dict[str, Any] = {}
    # The directory may still carry a working name in staging; only a key names a version.
    if directory.name.startswith("v-"):
        head["version key"] = directory.name
    sha = provenance.get("source_sha256") or carrier.get("source_sha256")
    if sha:
        head["source sha256"] = sha
    if carrier.get("reader"):
        head["reader"] = carrier["reader"]
    head.update({**(facts or {}), **notes})
    record = qc_record(q)
    page = render_qc_html(q, title=title or f"QC report: {directory.name}", facts=head, stage_log=stage_log,
                          record=record)
    write_json_atomic(directory / QC_RECORD_FILE, record)
    return write_qc_html(directory / QC_FILE, page)


def qc_report_path(root: str | Path, capture_id: str, version_key: str | None = None) -> Path:
    """The ``qc.html`` of an archived capture: of ``version_key``, or of the newest
    derived version that has one. Raises ``FileNotFoundError`` when there is none."""
    package = contained_path(Path(root).resolve() / "captures", safe_component(capture_id))
    derived = derived_root(package)
    if version_key is not None:
        path = contained_path(derived, safe_component(version_key), QC_FILE)
        if not path.is_file():
            raise FileNotFoundError(f"no QC report for {capture_id} version {version_key}")
        return path
    record = json.loads((package / "capture.json").read_text()) if (package / "capture.json").is_file() else {}
    created = {k: str(v.get("created_utc", "")) for k, v in (record.get("derived") or {}).items()
               if isinstance(v, dict)}
    candidates = sorted((p for p in derived.glob(f"*/{QC_FILE}")),
                        key=lambda p: (created.get(p.parent.name, ""), p.parent.name))
    if not candidates:
        raise FileNotFoundError(f"no QC report for {capture_id} under {derived}")
    return candidates[-1]
