"""QC report: every plot present and non-empty on a generated capture, offline, degrading
section by section, escaping names, and found from the archive."""

from __future__ import annotations

import base64
import dataclasses
import io
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread
from matplotlib.ticker import AutoLocator, MaxNLocator
from PIL import Image

from archive import qc
from archive.bagging import make_package_bag
from archive.carriers import save_capture
from archive.motion_parquet import marker_samples_from_capture, write_motion_archive
from archive.qc import QCInputs, qc_report_path, render_qc_html, write_qc_report
from archive.store import ArchiveStore, write_json_atomic
from schemas.conventions import ORIGIN_MEASURED, ORIGIN_MISSING
from schemas.markerset import load_markerset
from schemas.tables import RESOLUTION
from synthetic.session import write_session
from tasks.gapfill import fill_gaps
from tasks.ik import solve_motion
from tasks.ingest import read_c3d
from tasks.skeleton import calibrate_skeleton

SECTION_IDS = [anchor for anchor, _, _ in qc.SECTIONS]


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A generated trial taken through ingest, gap filling and the skeleton solve."""
    folder = write_session(tmp_path_factory.mktemp("session"), seed=7, n_trials=1,
                           trial_seconds=4.0, static_seconds=1.0)
    static = read_c3d(folder / "synthetic_s7_static.c3d")
    trial = read_c3d(folder / "synthetic_s7_trial01.c3d")
    filled, origin = fill_gaps(trial.positions, rate=trial.rate, reference=static.positions)
    calibration = calibrate_skeleton(static.positions, static.labels, load_markerset("dense72"),
                                     static_origin=static.origin)
    motion = solve_motion(filled, trial.labels, calibration, rate=trial.rate, origin=origin)
    return trial, filled, origin, motion


@pytest.fixture(scope="module")
def full_page(processed) -> str:
    trial, filled, origin, motion = processed
    q = QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin, filled, origin, motion)
    return render_qc_html(q, title="synthetic_s7_trial01", facts={"capture id": "synthetic_s7_trial01"})


def sections(page: str) -> dict[str, str]:
    found = dict(re.findall(r"<section id='([a-z-]+)'>(.*?)</section>", page, flags=re.S))
    assert list(found) == SECTION_IDS
    return found


def images(fragment: str) -> list[bytes]:
    return [base64.b64decode(b) for b in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", fragment)]


def test_the_page_of_a_generated_capture_has_every_plot(full_page, tmp_path):
    for anchor, body in sections(full_page).items():
        pngs = images(body)
        assert len(pngs) == 1, f"{anchor}: {body[:200]}"
        png = pngs[0]
        assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000, anchor
        pixels = imread(io.BytesIO(png))
        assert pixels.shape[0] > 200 and pixels.shape[1] > 400, anchor
        # Not a blank canvas: many distinct colours.
        assert len(np.unique(pixels.reshape(-1, pixels.shape[2]), axis=0)) > 50, anchor
        (tmp_path / f"{anchor}.png").write_bytes(png)
        assert "not available" not in body
    assert "interpolated-spline" in full_page or "combined" in full_page


def test_the_page_needs_nothing_but_itself(full_page):
    assert not re.search(r"(?:src|href)\s*=\s*['\"](?!data:)", full_page)
    assert "http://" not in full_page and "https://" not in full_page
    assert full_page.startswith("<!DOCTYPE html>")


def test_an_ingest_only_capture_gets_a_gap_map_and_clear_notes(processed):
    trial, *_ = processed
    page = render_qc_html(QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin))
    found = sections(page)
    assert len(images(found["gap-map"])) == 1
    assert "as ingested" in page
    assert "not available: no gap-filled positions" in found["filled-vs-measured"]
    for anchor in ("bone-lengths", "hip-displacement", "joint-angles", "skeleton-poses"):
        assert images(found[anchor]) == []
        assert "not available: no solved skeleton motion" in found[anchor]


def test_a_capture_without_arrays_still_renders_every_section():
    page = render_qc_html(QCInputs(("a", "b"), 100.0))
    for body in sections(page).values():
        assert "not available:" in body and images(body) == []


def test_a_failing_plot_costs_its_section_only(processed, monkeypatch):
    trial, filled, origin, motion = processed

    def broken(q):
        raise ValueError("boom")

    monkeypatch.setattr(qc, "SECTIONS", (("gap-map", "Gap map", broken), qc.SECTIONS[2]))
    page = render_qc_html(QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin, filled, origin,
                                   motion))
    found = dict(re.findall(r"<section id='([a-z-]+)'>(.*?)</section>", page, flags=re.S))
    assert "not available: the plot failed (ValueError: boom)" in found["gap-map"]
    assert len(images(found["bone-lengths"])) == 1


def test_hostile_labels_and_facts_are_escaped():
    n_frames, labels = 240, ("<script>alert(1)</script>", "$\\frac{a}{", "a\x00b")
    positions = np.random.default_rng(0).normal(size=(n_frames, 3, 3))
    origin = np.zeros((n_frames, 3), dtype=np.uint8)
    positions[50:90, 0] = np.nan
    origin[50:90, 0] = ORIGIN_MISSING
    filled = np.nan_to_num(positions, nan=0.5)
    filled_origin = np.where(origin == ORIGIN_MISSING, 1, ORIGIN_MEASURED).astype(np.uint8)
    page = render_qc_html(QCInputs(labels, 120.0, positions, origin, filled, filled_origin),
                          title="<b>t</b>", facts={"<i>k</i>": "<img src=x onerror=alert(1)>"})
    assert "<script>" not in page and "<b>t</b>" not in page and "<img src=x" not in page
    found = sections(page)
    assert len(images(found["gap-map"])) == 1
    assert len(images(found["filled-vs-measured"])) == 1


def test_worst_gaps_are_the_longest_filled_ones():
    n_frames = 200
    origin = np.zeros((n_frames, 3), dtype=np.uint8)
    filled_origin = origin.copy()
    for marker, (a, b), code in ((0, (10, 20), 1), (1, (50, 120), 3), (2, (5, 60), ORIGIN_MISSING)):
        origin[a:b, marker] = ORIGIN_MISSING
        filled_origin[a:b, marker] = code
    q = QCInputs(("a", "b", "c"), 100.0, None, origin, np.zeros((n_frames, 3, 3)), filled_origin)
    # The unfilled gap of marker c is not a filled gap, however long.
    assert qc.worst_gaps(q, 5) == [(1, 50, 120), (0, 10, 20)]


def test_qc_html_from_a_derived_directory_and_found_in_the_archive(processed, tmp_path, monkeypatch):
    trial, filled, origin, motion = processed
    root = tmp_path / "arch"
    store = ArchiveStore(root)
    source = tmp_path / "trial01.c3d"
    source.write_bytes(b"stand-in for the original")
    staged = store.stage_original(source)
    derived = staged.staging_dir / "data" / "derived" / "v-00000000000000aa"
    save_capture(trial, derived)
    write_json_atomic(derived / "provenance.json", {"source_sha256": staged.sha256})
    # Ingest only: the gap map, and notes for the rest.
    page = write_qc_report(derived).read_text()
    assert len(images(sections(page)["gap-map"])) == 1
    assert "not available: no solved skeleton motion" in page
    # With the motion archive beside it, the inputs of every plot come from the files.
    write_motion_archive(derived, provenance={"source_sha256": staged.sha256},
                         markers=marker_samples_from_capture(trial, filled, origin), motion=motion)
    q, notes = qc.inputs_from_derived(derived)
    assert notes == {}
    keep = trial.marker_indices
    np.testing.assert_array_equal(q.origin, trial.origin[:, keep])
    np.testing.assert_array_equal(q.filled_origin, origin[:, keep])
    # As archived: float32 markers, world positions on the 2**-20 m grid.
    np.testing.assert_allclose(q.filled, filled[:, keep], rtol=2.0**-24, atol=0)
    assert q.motion is not None
    np.testing.assert_allclose(q.motion.world_positions, motion.world_positions, rtol=0,
                               atol=RESOLUTION["position_m"] / 2)
    # (Every plot is drawn in the test above; here two suffice to show the files are read.)
    monkeypatch.setattr(qc, "SECTIONS", (qc.SECTIONS[1], qc.SECTIONS[5]))
    path = write_qc_report(derived, facts={"performer": "dancer-7"})
    assert path.name == "qc.html"
    drawn = dict(re.findall(r"<section id='([a-z-]+)'>(.*?)</section>", path.read_text(), flags=re.S))
    assert [len(images(body)) for body in drawn.values()] == [1, 1]
    assert "dancer-7" in path.read_text()
    assert staged.sha256 in path.read_text() and "v-00000000000000aa" in path.read_text()
    record = {"capture_id": staged.capture_id, "sha256": staged.sha256,
              "original": f"data/original/{staged.original.name}", "session": {},
              "derived": {"v-00000000000000aa": {"created_utc": "2026-01-01T00:00:00Z"}}}
    make_package_bag(staged.staging_dir, record)
    package = store.commit(staged, record)
    assert qc_report_path(root, staged.capture_id) == package / "data" / "derived" / "v-00000000000000aa" / "qc.html"
    for bad in ("../../etc", "/etc/passwd", "a\x00b"):
        with pytest.raises(FileNotFoundError):
            qc_report_path(root, bad)
    with pytest.raises(FileNotFoundError):
        qc_report_path(root, staged.capture_id, "../../../etc/passwd")


def test_the_inputs_from_a_derived_directory_leave_model_outputs_out(processed, tmp_path):
    trial, *_ = processed
    kinds = ("angle", *trial.point_kinds[1:])
    for point_kinds, keep in ((trial.point_kinds, np.arange(len(trial.labels))),
                              (kinds, np.arange(1, len(trial.labels)))):
        derived = tmp_path / f"v-{len(keep)}"
        save_capture(dataclasses.replace(trial, point_kinds=point_kinds), derived)
        q, notes = qc.inputs_from_derived(derived)
        assert notes == {} and q.labels == tuple(trial.labels[i] for i in keep)
        np.testing.assert_array_equal(q.positions, trial.positions[:, keep])
        np.testing.assert_array_equal(q.origin, trial.origin[:, keep])


def test_an_empty_directory_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_qc_report(tmp_path)
    assert not (Path(tmp_path) / "qc.html").exists()


def test_the_pose_panel_is_mplot3d_s_orthographic_view_at_equal_scale():
    from mpl_toolkits.mplot3d import proj3d

    ax = Figure().add_subplot(projection="3d")
    ax.set_proj_type("ortho")
    ax.view_init(elev=qc.POSE_ELEVATION, azim=qc.POSE_AZIMUTH)
    for set_lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        set_lim(-1, 1)
    ax.set_box_aspect((1, 1, 1))
    points = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    theirs = np.stack(proj3d.proj_transform(*points.T, ax.get_proj())[:2], axis=1)
    ours = points @ qc.view_basis(qc.POSE_ELEVATION, qc.POSE_AZIMUTH).T
    # The same picture up to one scale and a shift: no skew, no mirror, equal axes.
    fit, *_ = np.linalg.lstsq(np.c_[ours, np.ones(len(ours))], theirs, rcond=None)
    scale = fit[0, 0]
    assert scale > 0
    np.testing.assert_allclose(fit[:2], scale * np.eye(2), atol=1e-12)
    np.testing.assert_allclose(np.c_[ours, np.ones(len(ours))] @ fit, theirs, atol=1e-12)


@pytest.mark.parametrize("shape", [(0, 3), (50, 0)])
def test_an_empty_capture_gets_a_note_in_its_gap_map_section(shape):
    labels = tuple(f"M{i}" for i in range(shape[1]))
    q = QCInputs(labels, 100.0, positions=np.full((*shape, 3), np.nan), origin=np.full(shape, ORIGIN_MISSING, np.uint8))
    with pytest.raises(qc.Unavailable, match="no samples"):
        qc.gap_map(q)
    body = sections(render_qc_html(q))["gap-map"]
    assert "not available: no samples" in body


def test_map_columns_keep_a_one_frame_gap_and_rank_holes_over_fills_over_measured():
    n_frames, width = 12_000, 600  # 20 frames a column
    origin = np.full((n_frames, 3), ORIGIN_MEASURED, np.uint8)
    origin[4321, 0] = ORIGIN_MISSING
    origin[100:140, 1] = 3
    origin[105, 1] = ORIGIN_MISSING
    origin[7000, 2] = 2
    origin[7001, 2] = 6
    columns = qc.column_codes(origin, width)
    assert columns.shape == (width, 3)
    expected = np.full((width, 3), ORIGIN_MEASURED)
    expected[4321 // 20, 0] = ORIGIN_MISSING
    expected[5:7, 1] = 3
    expected[105 // 20, 1] = ORIGIN_MISSING  # the hole inside the fill
    expected[7000 // 20, 2] = 6  # two fills in one column: the higher code
    np.testing.assert_array_equal(columns, expected)


def test_map_columns_of_a_short_capture_repeat_each_frame():
    origin = np.array([[0], [1], [255]], np.uint8)
    np.testing.assert_array_equal(qc.column_codes(origin, 6)[:, 0], [0, 0, 1, 1, 255, 255])
    # A code beyond uint8 is drawn as unknown, above fills.
    wide = np.array([[0], [300], [1]])
    np.testing.assert_array_equal(qc.column_codes(wide, 1)[:, 0], [256])


def test_the_gap_map_of_a_long_capture_shows_a_one_frame_hole():
    n_frames = 60_000  # over eight minutes at 120 Hz: some 90 frames a pixel column
    origin = np.full((n_frames, 4), ORIGIN_MEASURED, np.uint8)
    origin[33_333, 2] = ORIGIN_MISSING
    plot = qc.gap_map(QCInputs(("a", "b", "c", "d"), 120.0, origin=origin))
    pixels = (imread(io.BytesIO(base64.b64decode(plot.png_base64)))[..., :3] * 255).round().astype(int)
    red = np.all(pixels == [0xD6, 0x27, 0x28], axis=2)
    # The hole's column, in the third of four rows only (the legend's swatch aside).
    rows, cols = np.nonzero(red)
    map_cols = cols < pixels.shape[1] - 2.0 * qc.DPI
    assert map_cols.any()
    assert len(set(cols[map_cols].tolist())) <= 2
    span = rows[map_cols]
    assert span.min() > pixels.shape[0] * 0.3 and span.max() < pixels.shape[0] * 0.85


@pytest.mark.parametrize("shape", [(1, 1, 3), (7, 13, 3), (120, 333, 3)])
def test_png_bytes_decode_to_the_same_pixels(shape):
    pixels = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    pixels[: shape[0] // 2] = (12, 200, 99)  # flat colour, as plots mostly are
    png = qc.png_bytes(pixels)
    Image.open(io.BytesIO(png)).verify()  # chunk lengths and CRCs
    with Image.open(io.BytesIO(png)) as image:
        assert image.mode == "RGB" and image.size == (shape[1], shape[0])
        np.testing.assert_array_equal(np.asarray(image), pixels)
    np.testing.assert_array_equal((imread(io.BytesIO(png)) * 255).round().astype(np.uint8), pixels)


def test_a_panel_draws_its_curves_inside_its_frame_only():
    canvas = qc._Canvas(200, 120)
    panel = qc._Panel(canvas, 40, 20, 180, 100, xlim=(0.0, 1.0), ylim=(0.0, 1.0))
    x = np.linspace(-0.5, 1.5, 400)
    panel.line(x, 0.5 + 2 * np.sin(8 * x), "#00c800", 1.5)  # far beyond the view both ways
    panel.frame(xlabels=False, ylabels=False)
    pixels = canvas.pixels().astype(int)
    green = (pixels[..., 1] > 150) & (pixels[..., 0] < 120) & (pixels[..., 2] < 120)
    rows, cols = np.nonzero(green)
    assert green.sum() > 200
    assert rows.min() > panel.top and rows.max() < panel.bottom
    assert cols.min() > panel.left and cols.max() < panel.right
    # The frame: one black pixel wide on every side.
    for r, c in ((panel.top, 100), (panel.bottom, 100), (60, panel.left), (60, panel.right)):
        assert pixels[r, c].max() == 0, (r, c)
    assert pixels[panel.top - 1, 100].min() == 255 and pixels[60, panel.right + 1].min() == 255


def test_painting_a_panel_fills_its_inside_and_keeps_its_frame():
    canvas = qc._Canvas(320, 240)
    panel = qc._Panel(canvas, 64, 48, 256, 192)
    sizes = []

    def paint(height: int, width: int) -> np.ndarray:
        sizes.append((height, width))
        return np.full((height, width, 3), (0, 200, 0), np.uint8)

    canvas.paint(panel.inside, paint)
    panel.frame(xticks=False, yticks=False)
    pixels = canvas.pixels()
    painted = np.all(pixels == (0, 200, 0), axis=2)
    rows, cols = np.nonzero(painted)
    assert painted.sum() == sizes[0][0] * sizes[0][1]
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (panel.top + 1, panel.bottom - 1, panel.left + 1,
                                                                panel.right - 1)
    # Right against the frame on every side, which stays dark.
    middle_row, middle_col = int(rows.mean()), int(cols.mean())
    for r, c in ((rows.min() - 1, middle_col), (rows.max() + 1, middle_col),
                 (middle_row, cols.min() - 1), (middle_row, cols.max() + 1)):
        assert pixels[r, c].max() < 100, (r, c)


def _draw_a_small_figure(canvas: qc._Canvas) -> None:
    """Curves, a translucent span, a paint, a frame with its tick labels, and texts on
    white, turned, coloured and straddling the paint's edge."""
    panel = qc._Panel(canvas, 50, 10, 170, 70, xlim=(0.0, 1.0), ylim=(0.0, 1.0))
    panel.xspan(0.2, 0.43, "#f3e5ab", alpha=0.5)
    x = np.linspace(0.0, 1.0, 50)
    panel.line(x, 0.5 + 0.4 * np.sin(9 * x), "#1f77b4", 1.0)
    panel.line(x, 0.5 + 0.3 * np.cos(7 * x), "#d62728", 1.6, dashes=qc._dashes(1.6))
    canvas.paint((110, 76, 150, 92), lambda height, width: np.full((height, width, 3), (90, 160, 30), np.uint8))
    panel.frame()
    panel.ylabel("up (mm)", 0.35)
    canvas.text(102, 84, "on the paint", 8.0, ha="left", va="center")
    canvas.text(4, 100, "red", 9.0, "#d62728", ha="left", va="center")
    canvas.text(178, 2, "cut off", 9.0, ha="left", va="top")


def test_a_canvas_gives_the_pixels_of_agg_s_white_fill_and_of_blending_every_text(monkeypatch):
    monkeypatch.setattr(qc, "GLYPHS", qc._Glyphs())
    width, height = 200, 110
    canvas = qc._Canvas(width, height)
    _draw_a_small_figure(canvas)
    pixels = canvas.pixels()
    # The reference: Agg's white rectangle over its transparent start, then every paint,
    # rule and text laid over the renderer's RGB, each text blended with what it covers.
    reference = qc._Canvas(width, height)
    reference.agg = qc.RendererAgg(width, height, qc.DPI)
    reference.fill_rect(0, 0, width, height, "white")
    _draw_a_small_figure(reference)
    expected = np.asarray(reference.agg.buffer_rgba())[..., :3].copy()
    for (left, top, right, bottom), paint in reference.paints:
        expected[top:bottom, left:right] = paint(bottom - top, right - left)
    for x0, y0, x1, y1, colour in reference.rules:
        expected[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = colour
    for left, top, mask, colour, _ in reference.texts:
        x0, y0 = max(left, 0), max(top, 0)
        x1, y1 = min(left + mask.shape[1], width), min(top + mask.shape[0], height)
        cover = mask[y0 - top:y1 - top, x0 - left:x1 - left, None] * np.float32(1 / 255)
        region = expected[y0:y1, x0:x1]
        region[...] = (region + (colour - region) * cover + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(pixels, expected)
    # Texts wholly on white came from the kept ones; the text over the paint's edge and
    # the one cut by the image's edge were blended where they lie.
    kept = {key[:3] for key in qc.GLYPHS.inked}
    assert ("red", 9.0, 0) in kept and ("up (mm)", 9.0, 90) in kept
    assert ("on the paint", 8.0, 0) not in kept and ("cut off", 9.0, 0) not in kept
    assert not (pixels[76:92, 110:150] == (90, 160, 30)).all()  # the text is on the paint
    # Drawn again from the kept texts: the same pixels.
    again = qc._Canvas(width, height)
    _draw_a_small_figure(again)
    np.testing.assert_array_equal(again.pixels(), pixels)


def test_text_sits_on_one_baseline_and_turns_to_read_upwards():
    glyphs = qc._Glyphs()
    ascent, descent, _ = glyphs.metrics(10.0)
    mask = glyphs.mask("xg", 10.0)
    assert mask.shape[0] == ascent + descent
    x_width = round(glyphs.glyph("x", 10.0)[3])
    x_rows = np.flatnonzero(mask[:, :x_width].max(axis=1))
    g_rows = np.flatnonzero(mask[:, x_width:].max(axis=1))
    assert x_rows.max() == ascent - 1  # the x stands on the baseline
    assert g_rows.max() > ascent  # the g's tail goes below it
    canvas = qc._Canvas(100, 100)
    box = canvas.text(50, 50, "Label", 10.0, rotation=90, ha="center", va="center")
    width, height = canvas.text_size("Label", 10.0)
    assert (box[2] - box[0], box[3] - box[1]) == (height, width)
    pixels = canvas.pixels()
    ink = np.nonzero(pixels.min(axis=2) < 128)
    assert np.ptp(ink[0]) > np.ptp(ink[1])  # taller than wide


@pytest.mark.parametrize(("values", "expected"), [
    ([-0.04, -0.02, 0.0, 0.02, 0.04], ["\u22120.04", "\u22120.02", "0.00", "0.02", "0.04"]),
    ([0.0, 2.5, 5.0], ["0.0", "2.5", "5.0"]),
    ([1273.5, 1274.0, 1274.5], ["1273.5", "1274.0", "1274.5"]),
    ([0.0, 200.0, 400.0], ["0", "200", "400"]),
    ([1e-5, 2e-5, 3e-5], ["1e\u221205", "2e\u221205", "3e\u221205"]),
])
def test_tick_labels_have_the_fewest_decimals_that_give_the_values(values, expected):
    assert qc.tick_labels(np.array(values)) == expected


def test_decimating_a_curve_keeps_each_column_s_extremes_and_its_breaks():
    rng = np.random.default_rng(1)
    x = np.arange(10_000) / 100.0
    y = rng.normal(size=x.size)
    y[5000] = 50.0  # a one-sample spike
    y[3000:3100] = np.nan
    dx, dy = qc.decimate(x, y, 0.0, 100.0, 300)
    assert len(dx) < len(x) / 5
    assert np.all(np.diff(dx) > 0)
    assert np.nanmax(dy) == 50.0 and np.isnan(dy).sum() == 100
    columns, kept = np.floor(x * 3), np.floor(dx * 3)
    for c in range(300):
        here, there = y[columns == c], dy[kept == c]
        if np.isfinite(here).any():
            assert np.nanmin(there) == np.nanmin(here) and np.nanmax(there) == np.nanmax(here), c
    assert dx[0] == x[0] and dx[-1] == x[-1]
    short = np.arange(50.0)
    np.testing.assert_array_equal(qc.decimate(short, short, 0.0, 50.0, 300)[1], short)


def test_the_page_is_the_same_bytes_every_time(processed):
    trial, filled, origin, motion = processed
    q = QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin, filled, origin, motion)
    facts = {"capture id": "synthetic_s7_trial01"}
    first = render_qc_html(q, title="synthetic_s7_trial01", facts=facts).encode()
    # Another page drawn in between must not change the next (nothing carried over).
    render_qc_html(QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin), title="other")
    second = render_qc_html(q, title="synthetic_s7_trial01", facts=facts).encode()
    assert first == second
    for png in images(first.decode()):
        chunks = []
        at = 8
        while at < len(png):
            length = int.from_bytes(png[at:at + 4], "big")
            chunks.append(png[at + 4:at + 8])
            at += 12 + length
        assert chunks == [b"IHDR", b"IDAT", b"IEND"]  # no time, no text


def test_the_shared_glyph_cache_changes_no_pixel_and_serves_threads(processed, monkeypatch):
    trial, filled, origin, motion = processed
    q = QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin, filled, origin, motion)
    warm = render_qc_html(q, title="synthetic_s7_trial01")
    assert qc.GLYPHS.glyphs  # the process-wide cache was used and kept
    # A cold cache, and one too small to keep a page's texts, draw the same bytes.
    monkeypatch.setattr(qc, "GLYPHS", qc._Glyphs())
    assert render_qc_html(q, title="synthetic_s7_trial01") == warm
    monkeypatch.setattr(qc, "GLYPHS", qc._Glyphs(max_masks=3))
    assert render_qc_html(q, title="synthetic_s7_trial01") == warm
    assert len(qc.GLYPHS.masks) <= 3 and 0 < len(qc.GLYPHS.inked) <= 3
    # Threads drawing at once from one cold cache (FreeType's face is shared).
    monkeypatch.setattr(qc, "GLYPHS", qc._Glyphs())
    titles = [f"page {k}" for k in range(4)]
    with ThreadPoolExecutor(4) as pool:
        pages = list(pool.map(lambda t: render_qc_html(q, title=t), titles))
    monkeypatch.setattr(qc, "GLYPHS", qc._Glyphs())
    assert pages == [render_qc_html(q, title=t) for t in titles]


def test_bones_are_either_varying_or_held(processed):
    *_, motion = processed
    varying, held = qc._varying_bones(motion)
    sk = motion.skeleton
    with_length = [sk.joint_names[j] for j in range(1, sk.n_joints) if sk.segment_lengths[j] > 0]
    assert sorted([name for name, _ in varying] + held) == sorted(with_length)
    assert varying and held
    for _, deviation in varying:
        assert np.nanmax(np.abs(deviation)) >= qc.STABLE_BONE_MM


def test_the_floor_is_a_grid_under_the_pose_one_square_beyond_it():
    pose = np.array([[0.1, 0.1, 0.9], [0.6, 0.35, 0.0], [np.nan, np.nan, np.nan]])
    segments, corner = qc._floor(pose)
    assert np.all(segments[..., 2] == 0)
    np.testing.assert_allclose(corner, [-0.25, -0.25, 0.0])
    xs, ys = np.unique(segments[..., 0]), np.unique(segments[..., 1])
    np.testing.assert_allclose(xs, np.arange(-0.25, 1.01, qc.FLOOR_STEP))
    np.testing.assert_allclose(ys, np.arange(-0.25, 0.76, qc.FLOOR_STEP))
    assert len(segments) == len(xs) + len(ys)


@pytest.mark.parametrize(("limits", "beyond"), [((-0.67, 13.99), True), ((1273.4, 1275.8), True),
                                               ((5.0, -5.0), True), ((0.0, 1e-13), False)])
def test_ticks_are_located_inside_the_view_only_and_where_matplotlib_puts_them(limits, beyond):
    length_px = 500  # a panel some six inches long: 9 bins at most
    ours = qc.ticks(*limits, length_px, 24.0)
    low, high = sorted(limits)
    theirs = AutoLocator()
    theirs.set_params(nbins=max(1, min(9, int(length_px / qc.PX_PER_PT // 24.0))))
    everywhere = np.asarray(theirs.tick_values(low, high))
    assert len(ours) >= 2
    assert (len(everywhere) > len(ours)) == beyond  # matplotlib's own went beyond the view
    np.testing.assert_array_equal(ours, everywhere[(everywhere >= low) & (everywhere <= high)])


def test_the_shared_locators_place_ticks_as_fresh_ones_and_labels_take_allclose_s_decimals():
    rng = np.random.default_rng(5)
    for _ in range(300):
        scale = 10.0 ** rng.uniform(-6, 5)
        low = rng.normal() * scale * rng.choice([0.0, 1.0, 100.0])
        high = low + abs(rng.normal()) * scale
        bins = int(rng.integers(1, 10))
        fresh = MaxNLocator(nbins=bins, steps=[1, 2, 2.5, 5, 10]).tick_values(low, high)
        np.testing.assert_array_equal(qc._locator(bins).tick_values(low, high), fresh)
        tolerance = 1e-9 * max(float(np.abs(fresh).max()), 1e-300)
        decimals = next((d for d in range(8) if np.allclose(np.round(fresh, d), fresh, rtol=0, atol=tolerance)), 8)
        if decimals <= 4:
            fractions = [label.partition(".")[2] for label in qc.tick_labels(fresh)]
            assert {len(f) for f in fractions} == {decimals}, (fresh, fractions)


def test_isolated_samples_are_the_lone_true_runs_including_at_the_ends() -> None:
    mask = np.array([True, False, True, True, False, True, False, False, True])
    assert qc.isolated_samples(mask).tolist() == [True, False, False, False, False, True, False, False, True]
    assert not qc.isolated_samples(np.zeros(0, bool)).size


def _decoded(plot: qc.Plot) -> np.ndarray:
    """A plot's pixels, ``(H, W, 3)`` 0-255 ints."""
    return (imread(io.BytesIO(base64.b64decode(plot.png_base64)))[..., :3] * 255).round().astype(int)


def _has_colour(pixels: np.ndarray, colour: str) -> bool:
    rgb = [int(colour[i:i + 2], 16) for i in (1, 3, 5)]
    return bool(np.all(pixels == rgb, axis=2).any())


def test_the_gap_map_keys_only_the_codes_it_holds():
    origin = np.zeros((500, 3), np.uint8)
    origin[100:140, 1] = 1  # filled, nothing missing
    pixels = _decoded(qc.gap_map(QCInputs(("a", "b", "c"), 100.0, origin=origin, filled_origin=origin)))
    assert _has_colour(pixels, qc.ORIGIN_COLOURS[1])
    assert not _has_colour(pixels, qc.ORIGIN_COLOURS[ORIGIN_MISSING])
    origin[300, 2] = ORIGIN_MISSING
    assert _has_colour(_decoded(qc.gap_map(QCInputs(("a", "b", "c"), 100.0, origin=origin))),
                       qc.ORIGIN_COLOURS[ORIGIN_MISSING])


def test_virtual_and_unlabelled_points_are_mapped_apart_with_legible_rows():
    labels = ("LASI", "PELO", "*12", "RASI", "LHJC", "CentreOfMass", *(f"M{k}" for k in range(60)))
    assert qc.map_groups(labels) == [("marker", [0, 3, *range(6, 66)]), ("unlabelled", [2]),
                                     ("virtual", [1, 4, 5])]
    origin = np.zeros((200, len(labels)), np.uint8)
    plot = qc.gap_map(QCInputs(labels, 100.0, origin=origin))
    assert "markers: 62" in plot.caption and "unlabelled trajectories (no marker name): 1" in plot.caption
    assert "virtual points computed by a modelling package (not measured): 3" in plot.caption
    # Past 40 rows, each row is at least its label's line tall: the image grows with them.
    assert _decoded(plot).shape[0] >= len(labels) * qc._inches(qc.MAP_DENSE_ROW_IN)
    assert qc.MAP_DENSE_ROW_IN * qc.DPI >= 1.2 * qc._px(qc.MAP_DENSE_LABEL_PT)


def test_the_solver_s_deviation_is_drawn_only_when_there_is_one(processed):
    *_, motion = processed
    assert np.nanmax(motion.bone_length_deviation) * 1000 < qc.STABLE_BONE_MM  # rigid bones by construction
    q = QCInputs(tuple(processed[0].labels), motion.rate, motion=motion)
    flat = qc.bone_lengths(q)
    assert "no deviation over time to plot" in flat.caption and "middle" not in flat.caption
    deviating = dataclasses.replace(motion, bone_length_deviation=np.linspace(0, 0.002, motion.n_frames))
    drawn = qc.bone_lengths(QCInputs(q.labels, motion.rate, motion=deviating))
    assert "middle: the solver's largest deviation" in drawn.caption and "largest 2 mm" in drawn.caption
    assert _decoded(drawn).shape[0] - _decoded(flat).shape[0] == qc._inches(2.0) + qc._inches(0.3)


def test_a_skipped_stage_s_reason_is_shown_where_its_sections_are_empty(processed):
    trial, *_ = processed
    log = {"ingest": {"status": "done", "note": "ezc3d"},
           "skeleton": {"status": "skipped", "note": "labels match no known marker set"},
           "motion": {"status": "skipped", "note": "no skeleton calibration"},
           "gapfill": {"status": "reused", "from": "v-0000000000000001"}}
    page = render_qc_html(QCInputs(tuple(trial.labels), trial.rate, trial.positions, trial.origin), stage_log=log)
    found = sections(page)
    for anchor in ("bone-lengths", "hip-displacement", "joint-angles", "skeleton-poses"):
        assert "(the skeleton stage was skipped: labels match no known marker set)" in found[anchor]
    assert "stage was" not in found["filled-vs-measured"] and "stage was" not in found["gap-map"]
    assert "<tr><td>skeleton</td><td>skipped</td><td>labels match no known marker set</td></tr>" in page
    assert "<tr><td>gapfill</td><td>reused</td><td>from v-0000000000000001</td></tr>" in page
    assert "<h2>Stages</h2>" not in render_qc_html(QCInputs(tuple(trial.labels), trial.rate, trial.positions,
                                                            trial.origin))


def test_the_worst_gaps_of_body_markers_come_before_longer_ones_of_unlabelled_trajectories():
    origin = np.zeros((300, 3), np.uint8)
    origin[10:200, 0] = ORIGIN_MISSING  # "*12": long
    origin[50:60, 1] = ORIGIN_MISSING   # "LASI": short
    origin[100:130, 2] = ORIGIN_MISSING  # "PELO": a model's point
    filled_origin = np.where(origin == ORIGIN_MISSING, 1, ORIGIN_MEASURED).astype(np.uint8)
    filled = np.zeros((300, 3, 3))
    q = QCInputs(("*12", "LASI", "PELO"), 100.0, filled.copy(), origin, filled, filled_origin)
    assert qc.worst_gaps(q, 3) == [(1, 50, 60), (0, 10, 200), (2, 100, 130)]
