"""The QC report of one capture: a self-contained HTML page with embedded plots.

Sections (each says ``not available: <why>`` when its inputs are absent, so the page
works on an ingest-only capture and on a fully processed one alike):

``gap-map``            every marker over time: measured, filled (colour per method), missing
``filled-vs-measured`` the longest filled gaps: x, y, z of the filled samples against the
                       measured ones around them
``bone-lengths``       each solved bone's deviation from its calibrated length, the worst
                       bone per frame and the marker reconstruction RMS
``hip-displacement``   each hip's (and shoulder's) distance from its capsule point over time
``joint-angles``       Euler angles of the main joints, in each joint's declared order
``skeleton-poses``     a few frames of the solved skeleton drawn in the lab frame

Images are PNG made with matplotlib's Agg canvas (no pyplot, so no global state shared
between threads) and embedded as base64 ``data:`` URIs: the page needs nothing but
itself, offline, decades later. Every name shown (C3D labels, session fields) is
escaped. Units: metres and seconds in, millimetres, degrees and seconds on the plots.

What a page costs is matplotlib building axes and ticks and laying out and rendering
text, so (measured by ``bench/bench_qc.py``): margins are set in inches rather than
measured by ``tight_layout``; legends have fixed places; axis labels sit at fixed
distances rather than being placed past the measured tick labels; a figure of several
rows of panels is one row of axes drawn once per row and the rows stacked
(:func:`_stacked_png`), so that axes and ticks are built once; the gap map is painted
into its axes at screen resolution, marker names as plain texts; the poses are
projected onto plain axes rather than drawn by mplot3d, in one line collection per
kind; and the PNG rows are left unfiltered (:func:`png_bytes`).
"""

from __future__ import annotations

import base64
import html
import json
import struct
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import AutoLocator
from matplotlib.transforms import ScaledTranslation, blended_transform_factory

from archive.carriers import load_capture
from archive.motion_parquet import read_motion_archive
from archive.store import atomic_path, contained_path, safe_component
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_NAMES
from schemas.motion import MotionResult

QC_FILE = "qc.html"
DPI = 80
# One colour per origin code; measured is quiet so that fills and holes stand out.
ORIGIN_COLOURS: dict[int, str] = {
    0: "#d5dbe0", 1: "#1f77b4", 2: "#17becf", 3: "#2ca02c", 4: "#bcbd22", 5: "#9467bd",
    6: "#ff7f0e", 255: "#d62728",
}
UNKNOWN_COLOUR = "#000000"
MAIN_JOINTS = ("hip", "knee", "ankle", "shoulder", "elbow")
STABLE_BONE_MM = 0.01
# Titles placed at the top of their axes: left to itself matplotlib lays out every tick
# of the axes at each draw to find whether one rises above it (none does here).
TITLE_Y = 1.0
TICK_LABEL_GAP = 7 / 72  # inches between an axes and its tick labels (tick length and pad)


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
    # Plain text for matplotlib: a "$" in a C3D label would start mathtext.
    return str(text).replace("\x00", "").replace("$", r"\$")


def _pixels(fig: Figure) -> np.ndarray:
    """The figure drawn at :data:`DPI`, ``(H, W, 3)`` uint8 (a copy: the canvas buffer
    is reused by the next draw)."""
    fig.set_dpi(DPI)
    # The figure's own Agg canvas when it has one: its renderer (kept while the size
    # stays) caches the metrics of every text drawn, which the rows of a stacked image
    # share.
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.array(np.asarray(canvas.buffer_rgba())[..., :3])


def png_bytes(pixels: np.ndarray, level: int = 3) -> bytes:
    """A PNG of ``(H, W, 3)`` uint8 RGB ``pixels``, its rows unfiltered (PNG filter
    type 0). Plots are mostly flat colour, which zlib packs better as it is than after
    the per-row filters that PNG encoders try (matplotlib's and Pillow's): smaller
    images in a quarter of the time. RGB rather than matplotlib's RGBA: the figures are
    opaque."""
    height, width, _ = pixels.shape
    rows = np.zeros((height, 1 + 3 * width), np.uint8)  # each row: its filter byte, then RGB
    rows[:, 1:] = pixels.reshape(height, 3 * width)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8 bits, truecolour
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), level)) + chunk(b"IEND", b""))


def _encode_png(pixels: np.ndarray) -> str:
    return base64.b64encode(png_bytes(pixels)).decode("ascii")


def _png(fig: Figure) -> str:
    return _encode_png(_pixels(fig))


def _stacked_png(fig: Figure, draw_row: Callable[[int], None], n_rows: int) -> str:
    """One image of ``n_rows`` panel rows, each drawn by ``draw_row(row)`` into the same
    figure and stacked top to bottom. A row's axes are built once and their tick
    objects reused by every row: building axes and their ticks is a large part of a
    plot's cost, and a grid of rows x columns axes would build each one anew."""
    rows = []
    for row in range(n_rows):
        draw_row(row)
        rows.append(_pixels(fig))
    return _encode_png(np.concatenate(rows, axis=0))


def _margins(fig: Figure, left: float, right: float, top: float, bottom: float,
             hspace: float = 0.0, wspace: float = 0.0) -> None:
    """Fixed margins in inches (space between axes in inches too), in place of
    ``tight_layout``, which draws the figure once more to measure its texts."""
    width, height = fig.get_size_inches()
    rows, cols = _grid_shape(fig)
    axes_h = max(height - top - bottom - hspace * (rows - 1), 0.1) / rows
    axes_w = max(width - left - right - wspace * (cols - 1), 0.1) / cols
    fig.subplots_adjust(left=left / width, right=1 - right / width, top=1 - top / height,
                        bottom=bottom / height, hspace=hspace / axes_h, wspace=wspace / axes_w)


class _InViewLocator(AutoLocator):
    """matplotlib's default tick locator, keeping only the ticks inside the view: the
    default adds one beyond each end (for autoscaling to round numbers, not done here),
    and an axis builds a tick, some ten artists, for every location it is given."""

    def __call__(self) -> np.ndarray:
        vmin, vmax = sorted(self.axis.get_view_interval())
        locs = np.asarray(super().__call__())
        slack = (vmax - vmin) * 1e-9
        return locs[(locs >= vmin - slack) & (locs <= vmax + slack)]


def _new_axes(ax: Any) -> Any:
    """``ax`` with ticks only where they show (:class:`_InViewLocator`); returns it."""
    ax.xaxis.set_major_locator(_InViewLocator())
    ax.yaxis.set_major_locator(_InViewLocator())
    return ax


def _place_axis_labels(ax: Any, *, below: float = 0.32, left: float = 0.5) -> None:
    """The x label ``below`` inches under the axes, the y label ``left`` inches left of
    them. Placed automatically, matplotlib measures every tick label of the axes (and of
    the axes sharing it) at each draw to clear them: half the cost of drawing a panel."""
    inches = ax.figure.dpi_scale_trans
    ax.xaxis.set_label_coords(0.5, 0, transform=ax.transAxes + ScaledTranslation(0, -below, inches))
    ax.yaxis.set_label_coords(0, 0.5, transform=ax.transAxes + ScaledTranslation(-left, 0, inches))


def _size_row(fig: Figure, axes_height: float, *, left: float, right: float, top: float, bottom: float,
              wspace: float) -> None:
    """Size a figure of one row of axes (the row of a stacked image) to axes of
    ``axes_height`` inches with these margins, in inches."""
    fig.set_size_inches(fig.get_size_inches()[0], top + axes_height + bottom)
    _margins(fig, left=left, right=right, top=top, bottom=bottom, wspace=wspace)


def _grid_shape(fig: Figure) -> tuple[int, int]:
    specs = [ax.get_subplotspec() for ax in fig.axes if ax.get_subplotspec() is not None]
    if not specs:
        return 1, 1
    return specs[0].get_gridspec().get_geometry()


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

def gap_map(q: QCInputs) -> Plot:
    """Marker x time image coloured by origin code, with a legend of the codes shown."""
    origin = _final_origin(q)
    n_frames, n_points = origin.shape
    if origin.size == 0:
        raise Unavailable(f"no samples to map ({n_frames} frames, {n_points} points)")
    fig = Figure(figsize=(11, max(3.0, 0.14 * n_points + 1.2)))
    ax = _new_axes(fig.add_subplot())
    label_size = 6 if n_points > 40 else 8
    names = [_label(s) for s in q.labels]
    # Room for the longest label at its font size (about 0.6 em a character).
    longest = max((len(n) for n in names), default=1)
    _margins(fig, left=min(0.3 + longest * label_size * 0.6 / 72, 3.5), right=2.0, top=0.45, bottom=0.55)
    duration = n_frames / q.rate
    # The map itself is painted into the drawn axes (see _paint_axes); the axes give it
    # its time axis and frame.
    ax.set_xlim(0, duration)
    ax.set_ylim(n_points - 0.5, -0.5)
    ax.set_xlabel("time (s)")
    _place_axis_labels(ax)
    _row_names(ax, names, label_size)
    present = set(np.unique(origin).tolist())
    handles = [Patch(color=ORIGIN_COLOURS.get(c, UNKNOWN_COLOUR), label=f"{c} {ORIGIN_NAMES.get(c, 'unknown')}")
               for c in sorted(present | {ORIGIN_MEASURED, ORIGIN_MISSING})]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, title="origin")
    stage = "after gap filling" if q.filled_origin is not None else "as ingested (not gap-filled)"
    ax.set_title(f"Samples per marker over time, {stage}", y=TITLE_Y)
    pixels = _pixels(fig)
    _paint_axes(pixels, ax, lambda height, width: _map_pixels(origin, height, width))
    counts = {ORIGIN_NAMES.get(c, str(c)): int((origin == c).sum()) for c in sorted(present)}
    caption = "; ".join(f"{k}: {v} samples ({100 * v / origin.size:.2f} %)" for k, v in counts.items())
    return Plot(_encode_png(pixels), f"Gap map of {n_points} markers over {duration:.1f} s", caption)


# The RGB of each origin code (index 256: a code beyond uint8), as 0-255.
_PALETTE = (np.array([to_rgb(ORIGIN_COLOURS.get(code, UNKNOWN_COLOUR)) for code in range(257)]) * 255
            ).round().astype(np.uint8)


def _code_rank(codes: np.ndarray) -> np.ndarray:
    """How much a sample's code has to be seen: missing 3, unknown 2, filled 1,
    measured 0."""
    known_fill = np.isin(codes, [c for c in ORIGIN_COLOURS if c not in (ORIGIN_MEASURED, ORIGIN_MISSING)])
    return np.select([codes == ORIGIN_MISSING, codes == ORIGIN_MEASURED, known_fill], [3, 0, 1], default=2)


def column_codes(origin: np.ndarray, width: int) -> np.ndarray:
    """``(width, P)`` palette indices: for each of ``width`` equal spans of the frames of
    ``origin`` ``(F, P)``, the code of each marker that most has to be seen in it
    (missing over unknown over filled over measured, the higher code on a tie). A gap of
    one frame thus keeps its column however many frames share it; with fewer frames
    than columns, each frame spans several."""
    codes = np.asarray(origin, dtype=np.int64)
    index = np.where((codes >= 0) & (codes < 256), codes, 256)
    score = _code_rank(codes) * 512 + index
    starts = (np.arange(width) * codes.shape[0]) // width
    return np.maximum.reduceat(score, starts, axis=0) % 512


def _map_pixels(origin: np.ndarray, height: int, width: int) -> np.ndarray:
    """The gap map as ``(height, width, 3)`` RGB: marker rows top to bottom, time left
    to right, each pixel column summarising its frames (:func:`column_codes`)."""
    n_points = origin.shape[1]
    rows = ((np.arange(height) + 0.5) * n_points / height).astype(np.intp)
    return _PALETTE[column_codes(origin, width)[:, rows].T]


def _paint_axes(pixels: np.ndarray, ax: Any, paint: Callable[[int, int], np.ndarray]) -> None:
    """Fill the inside of ``ax`` in the drawn figure ``pixels`` with ``paint(height,
    width)``, inside the frame. An image given to matplotlib is resampled to the screen
    in a float pass per screen pixel, a tenth of a second for a gap map; and it would
    sample one frame per pixel column, letting short gaps fall between columns."""
    box = ax.get_window_extent()
    # Agg snaps each frame line to the pixel at the rounded edge (display y runs upwards,
    # array rows downwards); the inside is what lies between them.
    x0, y0, x1, y1 = (round(float(v)) for v in box.extents)
    top, bottom = pixels.shape[0] - y1 + 1, pixels.shape[0] - y0
    left, right = x0 + 1, x1
    if bottom > top and right > left:
        pixels[top:bottom, left:right] = paint(bottom - top, right - left)


def _row_names(ax: Any, names: Sequence[str], size: float) -> None:
    """``names[i]`` left of image row ``i``, in place of tick labels: a tick costs some
    ten artists to build, and a gap map has a row per marker."""
    ax.set_yticks([])
    # x in inches left of the axes, y in data (row) units: the place of a tick label.
    place = blended_transform_factory(ax.transAxes, ax.transData) + ScaledTranslation(
        -TICK_LABEL_GAP, 0, ax.figure.dpi_scale_trans)
    for row, name in enumerate(names):
        ax.text(0, row, name, transform=place, fontsize=size, ha="right", va="center")


def worst_gaps(q: QCInputs, limit: int) -> list[tuple[int, int, int]]:
    """The longest gaps that gap filling filled at least in part: (marker, start, stop)
    frames, longest first."""
    if q.filled is None or q.filled_origin is None:
        raise Unavailable("no gap-filled positions in this derived version")
    was_missing = q.origin == ORIGIN_MISSING if q.origin is not None else q.filled_origin != ORIGIN_MEASURED
    found = []
    for marker in range(was_missing.shape[1]):
        for start, stop in _runs(was_missing[:, marker]):
            codes = q.filled_origin[start:stop, marker]
            if ((codes != ORIGIN_MEASURED) & (codes != ORIGIN_MISSING)).any():
                found.append((stop - start, marker, start, stop))
    found.sort(key=lambda g: (-g[0], g[1], g[2]))
    return [(m, a, b) for _, m, a, b in found[:limit]]


def filled_vs_measured(q: QCInputs, limit: int = 4) -> Plot:
    """For each worst gap: x, y, z over a window around it, measured against filled."""
    gaps = worst_gaps(q, limit)
    if not gaps or q.filled is None or q.filled_origin is None:
        raise Unavailable("gap filling filled no samples (no gaps, or none fillable)")
    measured_pos = q.positions if q.positions is not None else np.where(
        (q.filled_origin == ORIGIN_MEASURED)[..., None], q.filled, np.nan)
    t = _times(q.filled.shape[0], q.rate)
    # One row of three axes per gap, drawn in turn (see _stacked_png); each row has its
    # own time window, the time axis is labelled under the last.
    fig = Figure(figsize=(11, 2.4))
    axes = fig.subplots(1, 3)
    for ax, axis in zip(axes, "xyz", strict=True):
        _new_axes(ax).set_ylabel(f"{axis} (mm)")
        ax.locator_params(nbins=5)
        _place_axis_labels(ax, left=0.66)

    def draw_row(row: int) -> None:
        last = row == len(gaps) - 1
        _size_row(fig, 1.6, left=0.85, right=0.15, top=0.35, bottom=0.55 if last else 0.3, wspace=0.85)
        for ax in axes:
            _remove_drawn(ax)
            ax.set_xlabel("time (s)" if last else "")
        methods = _gap_row(axes, q, measured_pos, t, gaps[row])
        for ax in axes:
            ax.relim()
            ax.autoscale_view()
        # Each row's legend names that row's methods only, placed where it hides least.
        axes[2].legend(handles=[Line2D([], [], color="black", lw=1.2, label="measured")] + [
            Line2D([], [], color=ORIGIN_COLOURS.get(code, UNKNOWN_COLOUR), lw=1.6, ls="--", marker=".",
                   label=f"filled: {ORIGIN_NAMES.get(code, code)}") for code in methods],
            fontsize=7, loc="best")

    caption = ", ".join(f"{q.labels[m]} ({(b - a) / q.rate:.2f} s)" for m, a, b in gaps)
    return Plot(_stacked_png(fig, draw_row, len(gaps)),
                f"Filled against measured trajectories around the {len(gaps)} longest gaps",
                f"Longest filled gaps: {caption}. Shaded: the gap; black: measured; dashed: filled "
                "(a dot: a lone filled sample).")


def _gap_row(axes: Sequence[Any], q: QCInputs, measured_pos: np.ndarray, t: np.ndarray,
             gap: tuple[int, int, int]) -> list[int]:
    """x, y, z of one gap's marker over a window around the gap: measured, and filled
    per method; returns the fill methods drawn."""
    assert q.filled is not None and q.filled_origin is not None
    marker, start, stop = gap
    lo, hi, methods = _gap_window(q, gap)
    codes = q.filled_origin[lo:hi, marker]
    for k, ax in enumerate(axes):
        ax.plot(t[lo:hi], measured_pos[lo:hi, marker, k] * 1000, color="black", lw=1.2)
        for code in methods:
            values = np.where(codes == code, q.filled[lo:hi, marker, k] * 1000, np.nan)
            colour = ORIGIN_COLOURS.get(code, UNKNOWN_COLOUR)
            ax.plot(t[lo:hi], values, color=colour, lw=1.6, ls="--")
            # A line needs two samples: a lone filled sample gets a dot, or it would not show.
            alone = isolated_samples(codes == code)
            ax.plot(t[lo:hi][alone], values[alone], ls="none", marker=".", ms=5, color=colour)
        # Each frame owns the half frame either side of its time, so a one-frame gap
        # is shaded one frame wide rather than not at all.
        half = 0.5 / q.rate
        ax.axvspan(t[start] - half, t[stop - 1] + half, color="#f3e5ab", alpha=0.5, lw=0)
    axes[0].set_title(f"{_label(q.labels[marker])}: gap of {(stop - start) / q.rate:.2f} s "
                      f"at {t[start]:.2f} s", loc="left", fontsize=9, y=TITLE_Y)
    return methods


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
    return lo, hi, sorted(set(codes[(codes != ORIGIN_MEASURED) & (codes != ORIGIN_MISSING)].tolist()))


def _motion(q: QCInputs) -> MotionResult:
    if q.motion is None:
        raise Unavailable("no solved skeleton motion in this derived version")
    return q.motion


def _time_panels_png(fig: Figure, panels: Sequence[Callable[[Any], None]], axes_height: float, *,
                     left: float, right: float, top: float, gap: float, bottom: float) -> str:
    """Panels over one time axis, stacked top to bottom and drawn in turn by
    ``panels[i](ax)`` into the one axes of ``fig`` (see :func:`_stacked_png`): ``top``
    inches above the first for its title, ``gap`` between panels, the time axis labelled
    under the last."""
    ax = fig.axes[0]

    def draw_row(row: int) -> None:
        first, last = row == 0, row == len(panels) - 1
        _size_row(fig, axes_height, left=left, right=right, top=top if first else gap / 2,
                  bottom=bottom if last else gap / 2, wspace=0.0)
        _clear_panel(ax)
        ax.tick_params(axis="x", labelbottom=last)
        ax.set_xlabel("time (s)" if last else "")
        panels[row](ax)
        ax.relim()
        ax.autoscale_view()

    return _stacked_png(fig, draw_row, len(panels))


def _remove_drawn(ax: Any) -> None:
    """Remove the lines, collections, patches and legend drawn into ``ax``, keeping the
    axes and their ticks for the next row."""
    for artist in [*ax.lines, *ax.collections, *ax.patches]:
        artist.remove()
    if ax.get_legend() is not None:
        ax.get_legend().remove()


def _clear_panel(ax: Any) -> None:
    """Remove what a panel drew (:func:`_remove_drawn`), its title and y label."""
    _remove_drawn(ax)
    ax.set_title("")
    ax.set_ylabel("")
    ax.ticklabel_format(axis="y", useOffset=True)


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
    """Per-bone deviation from the calibrated length over time, the worst bone per frame,
    and the marker reconstruction RMS."""
    m = _motion(q)
    t = m.times
    varying, held = _varying_bones(m)
    fig = Figure(figsize=(11, 2.5))
    _place_axis_labels(_new_axes(fig.add_subplot()), left=0.5)

    def bones(ax: Any) -> None:
        for name, deviation in varying:
            ax.plot(t, deviation, lw=0.8, label=_label(name))
        ax.axhline(0, color="#999999", lw=0.6)
        ax.set_ylabel("length - calibrated (mm)")
        ax.set_title("Bone-length stability: bones that vary, against their calibrated length", y=TITLE_Y)
        if varying:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
        else:
            ax.text(0.5, 0.5, f"every bone held within {STABLE_BONE_MM} mm of its calibrated length",
                    transform=ax.transAxes, ha="center", va="center", fontsize=9, color="#555555")
            if t.size > 1:
                ax.set_xlim(t[0], t[-1])  # else the empty panel's 0..1 would not match the time axes below

    def worst(ax: Any) -> None:
        ax.plot(t, m.bone_length_deviation * 1000, color="#d62728", lw=1)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.set_ylabel("solver's largest\ndeviation (mm)")

    def rms(ax: Any) -> None:
        ax.plot(t, m.marker_rms * 1000, color="#1f77b4", lw=1)
        ax.set_ylabel("marker RMS (mm)")

    png = _time_panels_png(fig, (bones, worst, rms), 2.0, left=1.0, right=1.6, top=0.35, gap=0.3, bottom=0.55)
    finite = m.bone_length_deviation[np.isfinite(m.bone_length_deviation)]
    largest = float(finite.max()) * 1000 if finite.size else float("nan")
    solved_rms = m.marker_rms[np.isfinite(m.marker_rms)]
    caption = ("Top: bones whose length varies (joints that move in a socket, such as the hips, do so "
               "by design); middle: the solver's largest bone-length deviation per frame; bottom: "
               "markers predicted from the solved skeleton against the measured ones. "
               f"Largest deviation {largest:.3g} mm; median marker RMS "
               f"{float(np.median(solved_rms)) * 1000 if solved_rms.size else float('nan'):.2f} mm.")
    if held:
        caption += f" Held within {STABLE_BONE_MM} mm of their calibrated length throughout: {', '.join(held)}."
    return Plot(png, "Bone-length deviation and marker RMS over time", caption)


def hip_displacement(q: QCInputs) -> Plot:
    """Each hip's and shoulder's distance from its capsule point over time (mm)."""
    m = _motion(q)
    t = m.times
    fig = Figure(figsize=(11, 2.0))
    _place_axis_labels(_new_axes(fig.add_subplot()), left=0.45)

    def sides(ax: Any, displacement: np.ndarray) -> None:
        for side, colour, k in (("left", "#1f77b4", 0), ("right", "#d62728", 1)):
            ax.plot(t, displacement[:, k] * 1000, color=colour, lw=1, label=side)

    def hips(ax: Any) -> None:
        sides(ax, m.hip_displacement)
        ax.set_ylabel("hip (mm)")
        ax.set_title("Hip and shoulder displacement from the capsule point", y=TITLE_Y)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1))

    def shoulders(ax: Any) -> None:
        sides(ax, m.shoulder_displacement)
        ax.set_ylabel("shoulder (mm)")

    png = _time_panels_png(fig, (hips, shoulders), 1.7, left=0.85, right=0.8, top=0.35, gap=0.2, bottom=0.55)
    peak = np.nanmax(m.hip_displacement, axis=0) * 1000 if np.isfinite(m.hip_displacement).any() else [np.nan] * 2
    return Plot(png, "Hip displacement over time",
                f"Peak hip displacement: left {peak[0]:.1f} mm, right {peak[1]:.1f} mm.")


def main_joints(names: Sequence[str]) -> list[str]:
    """The main joints present (hips, knees, ankles, shoulders, elbows), else the first
    eight non-root joints."""
    found = [n for base in MAIN_JOINTS for n in names if n.split("_")[0] == base]
    return found or list(names[1:9])


ANGLE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c")  # e1, e2, e3


def joint_angles(q: QCInputs) -> Plot:
    """Euler angles (degrees, declared order) of the main joints over time, two joints
    a row; one legend above the rows, the time axis under the last."""
    m = _motion(q)
    sk = m.skeleton
    joints = main_joints(sk.joint_names)
    if not joints:
        raise Unavailable("the skeleton has no joint besides the root")
    pairs = [joints[i:i + 2] for i in range(0, len(joints), 2)]
    fig = Figure(figsize=(11, 2.0))
    axes = fig.subplots(1, 2)
    for ax in axes:
        _new_axes(ax)
        for colour in ANGLE_COLOURS:
            ax.plot(m.times, np.zeros_like(m.times), lw=1, color=colour)
        ax.set_ylabel("deg")
        ax.locator_params(axis="y", nbins=4)
        _place_axis_labels(ax, left=0.5)
    legend = fig.legend(handles=[Line2D([], [], color=c, lw=1.5, label=f"e{k + 1}: {('first', 'second', 'third')[k]} "
                                        "axis of the joint's order") for k, c in enumerate(ANGLE_COLOURS)],
                        loc="upper center", ncols=3, fontsize=8, frameon=False)

    def draw_row(row: int) -> None:
        first, last = row == 0, row == len(pairs) - 1
        # The legend heads the first row; the time axis is labelled under the last.
        legend.set_visible(first)
        _size_row(fig, JOINT_PANEL_HEIGHT, left=0.7, right=0.15, top=0.3 + 0.45 * first, bottom=0.1 + 0.45 * last,
                  wspace=0.65)
        for ax, name in zip(axes, [*pairs[row], None], strict=False):
            _angle_panel(ax, m, name, last)

    return Plot(_stacked_png(fig, draw_row, len(pairs)), f"Joint angles of {len(joints)} joints",
                "Euler angles relative to the parent segment, in each joint's declared order: " + ", ".join(joints))


JOINT_PANEL_HEIGHT = 1.7  # inches, the axes of one joint


def _angle_panel(ax: Any, m: MotionResult, name: str | None, last: bool) -> None:
    """The three angles of joint ``name`` in ``ax`` (hidden when ``name`` is None)."""
    ax.set_visible(name is not None)
    if name is None:
        return
    j = m.skeleton.index(name)
    order = m.skeleton.rotation_orders[j]
    for line, k in zip(ax.lines, range(3), strict=True):
        line.set_ydata(m.euler_deg[:, j, k])
    ax.relim()
    ax.autoscale_view()
    # The axis of each angle in the title, one legend for the figure: the same content
    # as a legend per panel at a fraction of the text to lay out.
    ax.set_title(f"{_label(name)} ({order}): e1 {order[0]}, e2 {order[1]}, e3 {order[2]}", fontsize=9,
                 loc="left", y=TITLE_Y)
    ax.tick_params(axis="x", labelbottom=last)
    ax.set_xlabel("time (s)" if last else "")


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


def _pose_panel(ax: Any, p: np.ndarray, parents: Sequence[int], colours: Sequence[str], basis: np.ndarray,
                left: float, title: str) -> float:
    """One pose ``p`` ``(J, 3)`` projected by ``basis``: the floor, the lab axes from its
    corner, the bones coloured by side, the solved joints and ``title`` above. Placed
    with its floor's left edge at ``left`` and its floor's lowest point at 0 (screen
    metres); returns its floor's right edge."""
    floor, corner = _floor(p)
    flat_floor = floor @ basis.T
    shift = np.array([left, 0.0]) - flat_floor.reshape(-1, 2).min(axis=0)

    def screen(points: np.ndarray) -> np.ndarray:
        return points @ basis.T + shift

    # One collection per kind of line rather than a Line2D per segment: a pose has some
    # fifty segments, and each Line2D costs more to build than to draw.
    ax.add_collection(LineCollection(flat_floor + shift, colors="#dddddd", linewidths=0.6, zorder=2,
                                     capstyle="projecting"))
    tips = corner + 2 * FLOOR_STEP * np.eye(3)
    ax.add_collection(LineCollection(screen(np.stack([np.broadcast_to(corner, (3, 3)), tips], axis=1)),
                                     colors=LAB_AXIS_COLOURS, linewidths=1.2, zorder=2, capstyle="projecting"))
    # Labels centred a little beyond each tip, so none sits on its own line (z points up).
    label_at = corner + 2.5 * FLOOR_STEP * np.eye(3)
    for at, name, colour in zip(screen(label_at), "xyz", LAB_AXIS_COLOURS, strict=True):
        ax.text(*at, name, fontsize=7, color=colour, ha="center", va="center")
    bones = [j for j in range(1, len(parents)) if np.isfinite(p[[parents[j], j]]).all()]
    ends = np.array([[parents[j], j] for j in bones], dtype=np.intp).reshape(-1, 2)
    ax.add_collection(LineCollection(screen(p[ends]), colors=[colours[j] for j in bones], linewidths=2,
                                     zorder=2, capstyle="projecting"))
    xy = screen(p[np.isfinite(p).all(axis=1)])
    ax.scatter(xy[:, 0], xy[:, 1], s=6, color="black", zorder=3)
    right = left + float(np.ptp(flat_floor[..., 0]))
    # Above the axes, centred on the pose's floor.
    above = blended_transform_factory(ax.transData, ax.transAxes) + ScaledTranslation(0, 6 / 72,
                                                                                      ax.figure.dpi_scale_trans)
    ax.text((left + right) / 2, 1.0, title, transform=above, fontsize=9, ha="center", va="bottom")
    return right


def skeleton_poses(q: QCInputs, n: int = 4) -> Plot:
    """A few frames of the solved skeleton in the lab frame (left blue, right red), seen
    from one oblique view at equal scale, with the floor under it and the lab axes."""
    m = _motion(q)
    frames = pose_frames(m, n)
    if not frames:
        raise Unavailable("no frame has most joints solved")
    sk = m.skeleton
    basis = view_basis(POSE_ELEVATION, POSE_AZIMUTH)
    fig = Figure(figsize=(2.8 * len(frames), 4.6))
    # The poses side by side in one axes, at one scale: axes cost more to build than a
    # pose to draw.
    ax = fig.add_subplot()
    _margins(fig, left=0.1, right=0.1, top=0.35, bottom=0.1)
    colours = ["#1f77b4" if s.endswith("_l") else "#d62728" if s.endswith("_r") else "#333333"
               for s in sk.joint_names]
    left = 0.0
    for f in frames:
        left = _pose_panel(ax, m.world_positions[f], sk.parents, colours, basis, left, f"t = {f / m.rate:.2f} s")
        left += POSE_GAP
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_axis_off()
    return Plot(_png(fig), f"Skeleton poses at {len(frames)} frames",
                "Solved joint positions in the lab frame at equal scale, seen from above the floor "
                f"(elevation {POSE_ELEVATION:g} deg, azimuth {POSE_AZIMUTH:g} deg); left side blue, right side "
                f"red; grey: the floor in {FLOOR_STEP:g} m squares; the lab x, y, z axes {2 * FLOOR_STEP:g} m long in red, "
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
"""


def _facts_table(facts: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in facts.items())
    return f"<table class='facts'>{rows}</table>"


def _legend_table() -> str:
    rows = "".join(f"<tr><td><span class='swatch' style='background:{c}'></span>{code}</td>"
                   f"<td>{html.escape(ORIGIN_NAMES.get(code, str(code)))}</td></tr>" for code, c in ORIGIN_COLOURS.items())
    return f"<table class='legend'><tr><th>origin code</th><th>meaning</th></tr>{rows}</table>"


def _section(anchor: str, heading: str, draw: Callable[[QCInputs], Plot], q: QCInputs) -> str:
    try:
        plot = draw(q)
        body = (f"<figure><img src='data:image/png;base64,{plot.png_base64}' alt='{html.escape(plot.alt)}'>"
                f"<figcaption>{html.escape(plot.caption)}</figcaption></figure>")
    except Unavailable as why:
        body = f"<p class='na'>not available: {html.escape(str(why))}</p>"
    except Exception as exc:  # a bad input must cost one section, never the report
        body = f"<p class='na'>not available: the plot failed ({html.escape(type(exc).__name__)}: {html.escape(str(exc))})</p>"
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
    if q.motion is not None:
        facts["joints"] = q.motion.skeleton.n_joints
    return facts


def render_qc_html(q: QCInputs, *, title: str = "QC report", facts: Mapping[str, Any] | None = None) -> str:
    """The QC page for ``q`` as one self-contained HTML string.

    ``facts`` (capture id, sha256, version key, session fields ...) are shown in a
    table at the top, escaped. Every section of :data:`SECTIONS` appears, with its
    image or a ``not available: ...`` note.
    """
    if q.rate <= 0:
        raise ValueError("rate must be positive (Hz)")
    head = {**(facts or {}), **_summary(q)}
    sections = "".join(_section(anchor, heading, draw, q) for anchor, heading, draw in SECTIONS)
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f"<h1>{html.escape(title)}</h1>{_facts_table(head)}<h2>Origin codes</h2>{_legend_table()}"
            f"{sections}</body></html>\n")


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
    return array[:, [lookup[name] for name in labels]]


def inputs_from_derived(directory: str | Path) -> tuple[QCInputs, dict[str, str]]:
    """QC inputs from a derived directory: the capture carrier (``capture.npz/json``),
    and where present the Parquet motion archive (``markers.parquet`` gap-filled,
    ``joints/skeleton/quality.parquet``). Returns the inputs and notes on what could not
    be read (each section then says it is not available)."""
    directory = Path(directory)
    notes: dict[str, str] = {}
    labels: tuple[str, ...] = ()
    rate = 0.0
    positions = origin = filled = filled_origin = None
    motion = None
    if (directory / "capture.npz").is_file():
        try:
            capture = load_capture(directory)
            keep = capture.marker_indices
            labels = tuple(capture.labels[i] for i in keep)
            rate = capture.rate
            positions, origin = capture.positions[:, keep], capture.origin[:, keep]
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


def _json_fields(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_qc_report(directory: str | Path, *, title: str | None = None, facts: Mapping[str, Any] | None = None) -> Path:
    """Render ``<directory>/qc.html`` from the files in a derived directory (see
    :func:`inputs_from_derived`); returns its path. ``facts`` (capture id, version key,
    session fields ...) head the page; the source sha256 and reader come from the
    files. Call it on a directory still in staging, before bagging."""
    directory = Path(directory)
    q, notes = inputs_from_derived(directory)
    provenance, carrier = _json_fields(directory / "provenance.json"), _json_fields(directory / "capture.json")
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
    page = render_qc_html(q, title=title or f"QC report: {directory.name}", facts=head)
    return write_qc_html(directory / QC_FILE, page)


def qc_report_path(root: str | Path, capture_id: str, version_key: str | None = None) -> Path:
    """The ``qc.html`` of an archived capture: of ``version_key``, or of the newest
    derived version that has one. Raises ``FileNotFoundError`` when there is none."""
    package = contained_path(Path(root).resolve() / "captures", safe_component(capture_id))
    derived = package / "data" / "derived"
    if version_key is not None:
        path = contained_path(derived, safe_component(version_key), QC_FILE)
        if not path.is_file():
            raise FileNotFoundError(f"no QC report for {capture_id} version {version_key}")
        return path
    record = json.loads((package / "capture.json").read_text()) if (package / "capture.json").is_file() else {}
    created = {k: str(v.get("created_utc", "")) for k, v in (record.get("derived") or {}).items() if isinstance(v, dict)}
    candidates = sorted((p for p in derived.glob(f"*/{QC_FILE}")), key=lambda p: (created.get(p.parent.name, ""), p.parent.name))
    if not candidates:
        raise FileNotFoundError(f"no QC report for {capture_id} under {derived}")
    return candidates[-1]
