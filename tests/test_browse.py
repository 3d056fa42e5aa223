"""The archive browser in a real browser: Debian's chromium driven by Playwright.

A generated session (a static and a dynamic trial) and a broken file are archived once;
the pages are then read served by ``mocap-archive browse`` and as the static site
``mocap-archive site`` writes, opened from ``file://``. A screenshot of each page goes to
``out/browse-screenshots/``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from archive import catalog
from archive.motion_parquet import read_markers
from archive.site import capture_data, chain_changes, static_file_href, write_site
from archive.store import latest_version_key
from flows import stages
from flows.browse import archive_file, make_server
from flows.cli import main
from flows.pipeline import archive_paths
from flows.reprocess import reprocess
from schemas.conventions import ORIGIN_COLOURS, ORIGIN_FLAGGED, ORIGIN_MEASURED, ORIGIN_MISSING
from synthetic.session import write_session
from tests.conftest import REPO

pytestmark = pytest.mark.flow

CHROMIUM = Path("/usr/bin/chromium")
# As root in a container chromium needs --no-sandbox; headless WebGL needs software GL.
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
SCREENSHOTS = REPO / "out" / "browse-screenshots"
JOINT_TOLERANCE_M = 1e-4  # 0.1 mm
BUMP = "+browse-test"
FILLED_CODES = [c for c in ORIGIN_COLOURS if c not in (ORIGIN_MEASURED, ORIGIN_MISSING, ORIGIN_FLAGGED)]


@pytest.fixture(scope="module")
def archive(prefect_harness, tmp_path_factory) -> Path:
    inbox = tmp_path_factory.mktemp("inbox")
    write_session(inbox, seed=3, n_trials=1, trial_seconds=3.0, static_seconds=1.5)
    (inbox / "broken.c3d").write_bytes(b"this is not a C3D file " * 40)
    root = tmp_path_factory.mktemp("archive")
    results = archive_paths(paths=[str(inbox)], archive_root=str(root))
    assert sorted(r["status"] for r in results) == ["archived", "archived", "quarantined"]
    # A second derived version of each capture, made by a new report stage version.
    with pytest.MonkeyPatch.context() as mp:
        bumped = tuple(stages.StageSpec(s.name, s.version + BUMP, s.outputs) if s.name == "report" else s
                       for s in stages.STAGES)
        mp.setattr(stages, "STAGES", bumped)
        mp.setattr(stages, "STAGE_BY_NAME", {s.name: s for s in bumped})
        assert len(reprocess(archive_root=str(root))) == 2
    return root


@pytest.fixture(scope="module")
def dynamic(archive) -> tuple[str, Path]:
    """The dynamic trial's capture id and its latest derived version folder."""
    (package,) = [p for p in (archive / "captures").iterdir() if "trial01" in p.name]
    record = json.loads((package / "capture.json").read_text())
    return package.name, package / "data" / "derived" / latest_version_key(record)


@pytest.fixture(scope="module")
def server(archive) -> Iterator[str]:
    httpd = make_server(archive, 0)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/"
    finally:
        httpd.shutdown()
        httpd.server_close()


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (see .ci/run)", pytrace=False)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


class Watched:
    """A page with its console errors, uncaught exceptions, failed loads and every URL asked for."""

    def __init__(self, browser) -> None:
        self.page = browser.new_page(viewport={"width": 1280, "height": 1000})
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.page.on("console",
                     lambda m: self.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))
        self.page.on("requestfailed", lambda r: self.errors.append(f"failed to load {r.url}"))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.on("response", lambda r: self.errors.append(f"HTTP {r.status} {r.url}") if r.status >= 400 else None)

    def open_capture(self, url: str) -> None:
        self.page.goto(url)
        self.page.wait_for_function("window.__mocap && (window.__mocap.ready || window.__mocap.errors.length > 0)",
                                    timeout=60_000)
        assert self.page.evaluate("window.__mocap.errors") == []
        assert self.page.evaluate("window.__mocap.ready")

    def screenshot(self, name: str) -> Path:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        path = SCREENSHOTS / name
        self.page.screenshot(path=str(path), full_page=True)
        assert path.stat().st_size > 10_000
        return path


def _listed(page) -> set[str]:
    return set(page.eval_on_selector_all("#captures tbody tr", "rows => rows.map(r => r.dataset.sha256)"))


def _catalogue_rows(archive: Path) -> dict[str, str]:
    _, rows = catalog.query(archive, "SELECT sha256, status FROM captures")
    return dict(rows)


def _filled_sample(version: Path) -> tuple[int, str, int]:
    """A frame, the label of a marker gap-filled there, and its origin code: the frame
    with the most filled markers, so that the choice does not depend on one gap."""
    m = read_markers(version / "markers.parquet")
    filled = np.isin(m.origin, FILLED_CODES)
    frame = int(filled.sum(axis=1).argmax())
    point = int(np.flatnonzero(filled[frame])[0])
    return frame, m.labels[point], int(m.origin[frame, point])


def _joints_at(version: Path, frame: int) -> dict[str, np.ndarray]:
    t = pq.read_table(version / "joints.parquet").to_pandas()
    at = t[t.frame == frame]
    return {row.joint: np.array([row.x, row.y, row.z]) for row in at.itertuples()}


def test_catalogue_lists_every_capture_and_filters_narrow_it(browser, server, archive):
    expected = _catalogue_rows(archive)
    w = Watched(browser)
    w.page.goto(server)
    assert _listed(w.page) == set(expected)
    assert w.page.locator("#sessions tbody tr").count() == 1
    w.screenshot("catalogue.png")

    w.page.select_option("#f-status", "quarantined")
    quarantined = {s for s, status in expected.items() if status == "quarantined"}
    assert _listed(w.page) == quarantined and len(quarantined) == 1
    reason = w.page.locator("#captures tbody tr td.reason").inner_text()
    assert "no reader could parse the file" in reason
    # A quarantined original belongs to no session.
    assert w.page.locator("#sessions tbody tr").count() == 0

    w.page.click("#f-clear")
    assert _listed(w.page) == set(expected)
    w.page.fill("#f-search", "static")
    assert len(_listed(w.page)) == 1
    w.page.fill("#f-search", "")
    w.page.fill("#f-date", "2003-03")
    assert _listed(w.page) == {s for s, status in expected.items() if status == "archived"}
    w.page.fill("#f-date", "1999")
    assert _listed(w.page) == set()
    assert w.errors == []


def test_capture_page_plays_without_console_errors(browser, server, dynamic):
    capture_id, _ = dynamic
    w = Watched(browser)
    w.open_capture(f"{server}captures/{capture_id}/index.html")
    assert w.page.evaluate("window.__mocap.frame()") == 0
    w.page.click("#play")
    w.page.wait_for_function("window.__mocap.frame() > 10", timeout=20_000)
    label = w.page.inner_text("#frame-label")
    w.page.click("#play")
    frame = w.page.evaluate("window.__mocap.frame()")
    assert w.page.evaluate("window.__mocap.playing()") is False
    assert f"frame {frame} " in w.page.inner_text("#frame-label") and label.startswith("frame ")
    assert int(w.page.input_value("#slider")) == frame
    versions = w.page.inner_text("#versions")
    assert "What changed from the version before" in versions and BUMP in versions
    assert "The first derived version." in versions
    w.page.evaluate("window.__mocap.setFrame(Math.floor(window.__mocap.nFrames() / 2))")
    w.page.wait_for_timeout(300)
    w.screenshot("capture.png")
    assert w.errors == []


def test_joint_positions_and_marker_colours_match_the_archive(browser, server, dynamic):
    capture_id, version = dynamic
    frame, label, code = _filled_sample(version)
    w = Watched(browser)
    w.open_capture(f"{server}captures/{capture_id}/index.html")
    expected = _joints_at(version, frame)
    assert set(w.page.evaluate("window.__mocap.jointNames()")) == set(expected)
    worst = 0.0
    for name, position in expected.items():
        shown = np.array(w.page.evaluate(f"window.__mocap.jointPosition({name!r}, {frame})"))
        worst = max(worst, float(np.abs(shown - position).max()))
    assert worst <= JOINT_TOLERANCE_M, f"joint {worst * 1000:.3f} mm from joints.parquet at frame {frame}"

    assert w.page.evaluate(f"window.__mocap.markerOrigin({label!r}, {frame})") == code
    assert w.page.evaluate(f"window.__mocap.markerColour({label!r}, {frame})") == ORIGIN_COLOURS[code]
    # ... and so is what the screen shows at its centre (8-bit rounding of the colour
    # conversion allowed).
    drawn = w.page.evaluate(f"window.__mocap.markerPixel({label!r}, {frame})")
    assert drawn is not None, f"{label} is not in view at frame {frame}"
    assert max(abs(int(drawn[i:i + 2], 16) - int(ORIGIN_COLOURS[code][i:i + 2], 16)) for i in (1, 3, 5)) <= 2, drawn
    m = read_markers(version / "markers.parquet")
    measured = m.labels[int(np.flatnonzero(m.origin[frame] == ORIGIN_MEASURED)[0])]
    assert w.page.evaluate(f"window.__mocap.markerColour({measured!r}, {frame})") == ORIGIN_COLOURS[ORIGIN_MEASURED]
    assert ORIGIN_COLOURS[code] != ORIGIN_COLOURS[ORIGIN_MEASURED]
    assert w.errors == []


def test_static_site_works_from_file_urls(browser, archive, dynamic, tmp_path):
    capture_id, version = dynamic
    out = tmp_path / "site"
    assert main(["site", "--archive", str(archive), "--out", str(out)]) == 0
    w = Watched(browser)
    w.page.goto((out / "index.html").as_uri())
    assert _listed(w.page) == set(_catalogue_rows(archive))
    w.screenshot("site-catalogue.png")
    w.page.click(f"#captures a:has-text('{capture_id}')")
    w.page.wait_for_function("window.__mocap && (window.__mocap.ready || window.__mocap.errors.length > 0)",
                             timeout=60_000)
    assert w.page.evaluate("window.__mocap.errors") == []
    frame = 40
    expected = _joints_at(version, frame)["ankle_r"]
    shown = np.array(w.page.evaluate(f"window.__mocap.jointPosition('ankle_r', {frame})"))
    assert np.abs(shown - expected).max() <= JOINT_TOLERANCE_M
    # The page's links reach the archive's files where they lie.
    href = w.page.get_attribute("#files a:has-text('motion.glb')", "href")
    assert (Path(w.page.url.removeprefix("file://")).parent / href).resolve() == (version / "motion.glb").resolve()
    w.screenshot("site-capture.png")
    assert w.errors == []
    assert all(u.startswith(("file:", "data:", "blob:")) for u in w.requests), \
        [u for u in w.requests if not u.startswith(("file:", "data:", "blob:"))]
    # Written again into its own folder; refused in a folder holding something else.
    assert main(["site", "--archive", str(archive), "--out", str(out)]) == 0
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert main(["site", "--archive", str(archive), "--out", str(tmp_path / "other")]) == 2
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_capture_data_lists_every_file_of_each_version(archive, dynamic, tmp_path):
    capture_id, latest = dynamic
    rows = {r["capture_id"]: r for r in catalog.load(archive)["captures"].to_pylist()}
    data = capture_data(archive, capture_id, rows[capture_id], static_file_href(archive, tmp_path))
    first, second = data["versions"]
    package = latest.parents[2]
    for listed in (first, second):
        folder = package / "data" / "derived" / listed["version_key"]
        on_disk = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
        assert [f["name"] for f in listed["files"]] == on_disk
    assert second["version_key"] == latest.name and first["changes"] is None
    (change,) = second["changes"]
    assert change["stage"] == "report" and change["version"][1] == change["version"][0] + BUMP
    assert change["parameters"] == []
    record = json.loads((package / "capture.json").read_text())
    assert data["provenance"]["original_sha256"] == record["sha256"]
    assert data["provenance"]["latest_version"] == latest.name
    assert data["markers"]["n_frames"] == read_markers(latest / "markers.parquet").origin.shape[0]


def test_chain_changes_name_stage_versions_and_parameters():
    before = [{"stage": "ingest", "algorithm_version": "1.0.0", "parameters": {"readers": ["ezc3d"]}},
              {"stage": "gapfill", "algorithm_version": "1.2.0", "parameters": {"method": "auto", "pca": {"k": 3}}}]
    after = [{"stage": "ingest", "algorithm_version": "1.0.0", "parameters": {"readers": ["ezc3d"]}},
             {"stage": "gapfill", "algorithm_version": "1.3.0", "parameters": {"method": "auto", "pca": {"k": 5}}},
             {"stage": "export", "algorithm_version": "2.0.0", "parameters": {}}]
    assert chain_changes(before, after) == [
        {"stage": "gapfill", "version": ["1.2.0", "1.3.0"], "parameters": [{"name": "pca.k", "old": 3, "new": 5}]},
        {"stage": "export", "version": [None, "2.0.0"], "parameters": []},
    ]
    assert chain_changes(after, after) == []


def test_server_serves_only_the_archive_and_only_reads(archive, server):
    from urllib.error import HTTPError
    from urllib.request import Request, urlopen

    package = next((archive / "captures").iterdir())
    assert archive_file(archive, f"captures/{package.name}/bag-info.txt") == package / "bag-info.txt"
    for refused in ("../../etc/passwd", "catalog.parquet", ".archive.lock", f"captures/{package.name}/../../x",
                    "captures/%2e%2e/%2e%2e/etc/passwd"):
        assert archive_file(archive, refused) is None, refused
    with urlopen(f"{server}archive/captures/{package.name}/bag-info.txt") as r:
        assert r.read() == (package / "bag-info.txt").read_bytes()
    for method, path in (("POST", ""), ("PUT", "archive/captures/x"), ("DELETE", "index.html")):
        with pytest.raises(HTTPError) as caught:
            urlopen(Request(server + path, method=method, data=b"" if method != "DELETE" else None))
        assert caught.value.code == 501
    with pytest.raises(HTTPError) as caught:
        urlopen(f"{server}archive/catalog.parquet")
    assert caught.value.code == 404


def test_write_site_refuses_a_folder_inside_the_archive(archive):
    from archive.site import SiteError

    with pytest.raises(SiteError, match="inside the archive"):
        write_site(archive, archive / "site")
    assert not (archive / "site").exists()


def test_a_qc_verdict_column_is_shown_and_filtered_when_the_catalog_has_one(browser, archive, dynamic, tmp_path,
                                                                            monkeypatch):
    import pyarrow as pa

    from archive import site

    tables = catalog.load(archive)
    captures = tables["captures"]
    verdicts = ["warn" if (c or "").startswith(dynamic[0]) else ("pass" if s == "archived" else None)
                for c, s in zip(captures.column("capture_id").to_pylist(), captures.column("status").to_pylist(),
                                strict=True)]
    with_verdict = {**tables, "captures": captures.append_column("qc_verdict", pa.array(verdicts, pa.string()))}
    monkeypatch.setattr(site.catalog, "load", lambda root: with_verdict)
    out = tmp_path / "site"
    write_site(archive, out)
    w = Watched(browser)
    w.page.goto((out / "index.html").as_uri())
    assert w.page.is_visible("#f-qc_verdict")
    assert "QC verdict" in w.page.inner_text("#captures thead")
    w.page.select_option("#f-qc_verdict", "warn")
    assert _listed(w.page) == {captures.column("sha256")[verdicts.index("warn")].as_py()}
    w.page.click(f"#captures a:has-text('{dynamic[0]}')")
    w.page.wait_for_function("window.__mocap && window.__mocap.ready", timeout=60_000)
    assert "qc_verdict" in w.page.inner_text("#qc") and "warn" in w.page.inner_text("#qc")
    assert w.errors == []


def test_the_verdict_filter_follows_the_catalog_columns(browser, server, archive):
    has_verdict = "qc_verdict" in catalog.load(archive)["captures"].column_names
    w = Watched(browser)
    w.page.goto(server)
    assert w.page.is_visible("#f-qc_verdict") == has_verdict
    assert ("QC verdict" in w.page.inner_text("#captures thead")) == has_verdict
    assert w.errors == []


def test_positions_reach_the_page_to_the_millimetre_with_gaps_kept():
    import base64

    from archive.site import INT16_MISSING, encode_positions

    rng = np.random.default_rng(5)
    p = rng.uniform(-3.0, 3.0, size=(20, 4, 3))
    p[3, 1] = np.nan
    small = encode_positions(p)
    assert small["encoding"] == "int16"
    decoded = np.frombuffer(base64.b64decode(small["data"]), "<i2").reshape(p.shape)
    assert (decoded[3, 1] == INT16_MISSING).all()
    finite = np.isfinite(p)
    assert np.abs(decoded[finite] * small["scale"] - p[finite]).max() <= 0.0005
    # A coordinate beyond the int16 range of millimetres: float32 metres instead.
    p[0, 0, 0] = 40.0
    wide = encode_positions(p)
    assert wide["encoding"] == "float32"
    back = np.frombuffer(base64.b64decode(wide["data"]), "<f4").reshape(p.shape)
    assert np.isnan(back[3, 1]).all() and np.abs(back[finite] - p[finite]).max() < 1e-5
