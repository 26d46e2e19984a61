"""The HTML viewer: a self-contained page (plain checks) that draws and answers clicks in a real headless browser.

The browser tests drive Chromium through the DevTools protocol over ``--remote-debugging-pipe``
(NUL-separated JSON on file descriptors 3 and 4), so they need nothing beyond the standard library;
they skip when no Chromium is found (``TORCHFMAP_TEST_BROWSER`` names one explicitly).
"""
from __future__ import annotations

import base64
import io
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from torchfmap import Shape
from torchfmap.viz import coordinate_colors

plotly = pytest.importorskip("plotly", reason="the HTML viewer needs the plotly package")

from torchfmap.viewer import hex_colors, round_coordinates, viewer_html, write_viewer

_DATA_RE = re.compile(r'<script type="application/json" id="tfm-data">(.*?)</script>', re.DOTALL)


def _payload(page: str) -> dict:
    m = _DATA_RE.search(page)
    assert m, "the page has no data element"
    return json.loads(m.group(1))


def _grid(n: int = 21, name: str = "grid") -> Shape:
    """An ``n x n`` grid in the xy plane over ``[-1, 1]^2``, bent into a shallow bowl (z small).

    Vertex ``r * n + c`` sits at ``x = -1 + 2c/(n-1)``, ``y = -1 + 2r/(n-1)``; the bowl is symmetric
    under ``x -> -x`` so a mirrored copy looks the same from the front.
    """
    t = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(t, t)
    v = np.stack([x.ravel(), y.ravel(), 0.05 * (x.ravel() ** 2 + y.ravel() ** 2)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return Shape(v, faces, name=name)


def _mirror_map(n: int) -> np.ndarray:
    """``[n*n]``: vertex (r, c) of the grid to vertex (r, n-1-c): a bijection."""
    r, c = np.divmod(np.arange(n * n), n)
    return r * n + (n - 1 - c)


def _vivid(verts: np.ndarray) -> np.ndarray:
    """Saturated colours varying along x (red to green), easy to tell from the white page and the grey UI."""
    u = coordinate_colors(verts)[:, 0]
    return np.stack([1.0 - u, u, np.full_like(u, 0.1)], 1)


# --------------------------------------------------------------------------------------------- plain checks


def test_round_coordinates_closed_form():
    rng = np.random.default_rng(0)
    v = rng.uniform(-3.0, 5.0, size=(200, 3)) * np.array([1.0, 0.2, 0.01])
    extent = float((v.max(0) - v.min(0)).max())  # about 8: one digit before the point
    for digits in (3, 5):
        r = round_coordinates(v, digits)
        assert np.abs(r - v).max() <= 0.5 * 10.0 ** (1 - digits) * 10.0 ** np.floor(np.log10(extent)) + 1e-12
        # Fixed decimals: every entry printed has at most digits-1 of them.
        assert all(len(repr(x).split(".")[1]) <= digits - 1 for x in r.ravel().tolist() if "e" not in repr(x))
    assert np.array_equal(round_coordinates(np.zeros((4, 3))), np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"shape \[n, 3\]"):
        round_coordinates(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="digits"):
        round_coordinates(v, 0)


def test_hex_colors_known_values():
    assert hex_colors(np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 1.0], [2.0, -1.0, np.nan]])) == "ff0000" "0080ff" "ff0000"
    assert hex_colors(np.zeros((0, 3))) == ""


def test_page_is_self_contained_and_holds_the_data(make_icosphere):
    source = make_icosphere(3)
    target = Shape(source.verts * 2.0 + 1.0, source.faces, name="big")
    rng = np.random.default_rng(1)
    p2p = rng.integers(0, target.n_verts, source.n_verts)
    page = viewer_html(source, target, p2p)

    # Nothing is loaded from anywhere: no element points at a file or a server.
    assert not re.search(r"<(script|link|img|iframe|object|embed)\b[^>]*\s(src|href)\s*=", page, re.IGNORECASE)
    assert "<link" not in page.lower()
    assert "Plotly.newPlot" in page and plotly.offline.get_plotlyjs() in page

    d = _payload(page)
    for key, shape in (("source", source), ("target", target)):
        v = np.asarray(d[key]["verts"]).reshape(-1, 3)
        extent = float((shape.verts.max(0) - shape.verts.min(0)).max())
        assert np.abs(v - shape.verts).max() <= 5e-5 * extent
        assert np.array_equal(np.asarray(d[key]["faces"]).reshape(-1, 3), shape.faces)
    assert d["p2p"] == p2p.tolist()
    assert d["source"]["colors"] == hex_colors(coordinate_colors(source.verts))
    assert d["title"] == "icosphere3 -> big"

    # Size: plotly.js plus well under 100 bytes per vertex of data.
    extra = len(page.encode()) - len(plotly.offline.get_plotlyjs().encode())
    assert 0 < extra < 100 * (source.n_verts + target.n_verts) + 20_000


def test_target_colours_come_through_the_map():
    n = 9
    grid = _grid(n)
    p2p = _mirror_map(n)
    d = _payload(viewer_html(grid, grid, p2p))
    src = np.frombuffer(bytes.fromhex(d["source"]["colors"]), np.uint8).reshape(-1, 3)
    tgt = np.frombuffer(bytes.fromhex(d["target"]["colors"]), np.uint8).reshape(-1, 3)
    assert np.array_equal(tgt[p2p], src)  # a bijection: each target vertex has exactly its source's colour
    assert not np.array_equal(tgt, src)


def test_point_cloud_and_title_escaping(make_icosphere):
    s = make_icosphere(2)
    cloud = Shape(s.verts, None, name="cloud")
    page = viewer_html(cloud, s, np.arange(s.n_verts), title="</script><b>x & y</b>")
    d = _payload(page)
    assert d["source"]["faces"] is None and d["target"]["faces"] is not None
    assert d["title"] == "</script><b>x & y</b>"
    assert "<title>&lt;/script&gt;&lt;b&gt;x &amp; y&lt;/b&gt;</title>" in page
    assert "</script><b>" not in page


def test_bad_input_is_refused(make_icosphere):
    s = make_icosphere(1)
    n = s.n_verts
    with pytest.raises(ValueError, match="entries but the source has"):
        viewer_html(s, s, np.arange(n - 1))
    with pytest.raises(ValueError, match="integer"):
        viewer_html(s, s, np.arange(n, dtype=float))
    with pytest.raises(ValueError, match="outside"):
        viewer_html(s, s, np.full(n, n))
    with pytest.raises(ValueError, match="up must be"):
        viewer_html(s, s, np.arange(n), up="w")
    with pytest.raises(ValueError, match="source_colors"):
        viewer_html(s, s, np.arange(n), source_colors=np.zeros((n, 4)))
    bad = Shape(np.where(np.arange(n)[:, None] == 2, np.nan, s.verts), s.faces)
    with pytest.raises(ValueError, match="target has non-finite"):
        viewer_html(s, bad, np.arange(n))


def test_write_viewer_is_atomic(tmp_path, make_icosphere, monkeypatch):
    s = make_icosphere(1)
    out = tmp_path / "sub" / "view.html"
    write_viewer(s, s, np.arange(s.n_verts), out)
    first = out.read_text(encoding="utf-8")
    assert _payload(first)["p2p"] == list(range(s.n_verts))
    assert sorted(p.name for p in out.parent.iterdir()) == ["view.html"]

    # A bad map fails before anything is written; a failing rename leaves the old page and no temp file.
    with pytest.raises(ValueError):
        write_viewer(s, s, np.arange(3), out)

    def broken_replace(a, b):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_viewer(s, s, np.zeros(s.n_verts, dtype=int), out)
    assert out.read_text(encoding="utf-8") == first
    assert sorted(p.name for p in out.parent.iterdir()) == ["view.html"]


def test_view_command_writes_the_page(tmp_path, make_icosphere, capsys):
    from torchfmap.cli import main
    from torchfmap.shape import save_shape

    s = make_icosphere(1)
    save_shape(s, tmp_path / "a.off")
    save_shape(s, tmp_path / "b.off")
    np.savetxt(tmp_path / "map.txt", np.arange(s.n_verts)[::-1], fmt="%d")
    out = tmp_path / "view.html"
    assert main(["view", str(tmp_path / "a.off"), str(tmp_path / "b.off"), str(tmp_path / "map.txt"),
                 "-o", str(out)]) == 0
    assert "self-contained" in capsys.readouterr().out
    assert _payload(out.read_text(encoding="utf-8"))["p2p"] == list(range(s.n_verts))[::-1]
    np.savetxt(tmp_path / "short.txt", np.arange(5), fmt="%d")
    assert main(["view", str(tmp_path / "a.off"), str(tmp_path / "b.off"), str(tmp_path / "short.txt"),
                 "-o", str(tmp_path / "v2.html")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchfmap: error: ") and "short.txt: has 5 entries" in err
    assert not (tmp_path / "v2.html").exists()


# --------------------------------------------------------------------------------------------- headless browser

_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          # WebGL without a GPU: ANGLE on SwiftShader, the software rasteriser that ships with Chromium.
          "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
_WIDTH, _HEIGHT = 1000, 600


def _find_browser() -> str | None:
    named = os.environ.get("TORCHFMAP_TEST_BROWSER")
    if named:
        return named
    for exe in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome"):
        path = shutil.which(exe)
        if path:
            return path
    return None


class _Browser:
    """A headless Chromium driven through the DevTools protocol on a pipe, with one open page."""

    def __init__(self, exe: str) -> None:
        import fcntl

        self.profile = tempfile.mkdtemp(prefix="tfm-chromium-")
        to_r, to_w = os.pipe()      # we write commands, the browser reads them on fd 3
        from_r, from_w = os.pipe()  # the browser writes replies on fd 4
        # Copies above 10 so that the dup2 onto 3 and 4 in the child cannot clobber one another.
        hi_r, hi_w = fcntl.fcntl(to_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_w, fcntl.F_DUPFD, 10)

        def in_child() -> None:
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        self._w = os.fdopen(to_w, "wb", buffering=0)
        self._r = os.fdopen(from_r, "rb", buffering=0)
        self._buf = b""
        self._id = 0
        self.attachment: str | None = None  # the id Chrome gives our attachment to the page, sent with page commands
        self.proc: subprocess.Popen | None = None
        try:
            self.proc = subprocess.Popen(
                [exe, *_FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-pipe",
                 f"--window-size={_WIDTH},{_HEIGHT}", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                preexec_fn=in_child, pass_fds=(3, 4))  # noqa: PLW1509 - the fork only dup2()s, no locks taken
        finally:
            for fd in (to_r, from_w, hi_r, hi_w):  # the child's ends: ours would keep the pipe open
                os.close(fd)
        try:
            target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            self.attachment = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            self.send("Emulation.setDeviceMetricsOverride",
                      {"width": _WIDTH, "height": _HEIGHT, "deviceScaleFactor": 1, "mobile": False})
        except BaseException:
            self.close()
            raise

    def send(self, method: str, params: dict | None = None) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if self.attachment is not None and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self.attachment
        self._w.write(json.dumps(msg).encode() + b"\0")
        while True:  # events arrive interleaved with replies; skip them
            while b"\0" not in self._buf:
                if not select.select([self._r], [], [], 60.0)[0]:
                    raise RuntimeError(f"{method}: no reply from the browser in 60 s")
                chunk = self._r.read(1 << 16)
                if not chunk:
                    raise RuntimeError("the browser closed the pipe")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def eval(self, expr: str):
        r = self.send("Runtime.evaluate", {"expression": expr, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expr: str, timeout: float = 60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = self.eval(expr)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {expr}")

    def open(self, url: str) -> str:
        """Navigate and wait until the viewer has finished (ready, no-webgl or failed); returns the status."""
        self.send("Page.navigate", {"url": url})
        return self.wait_for("document.readyState === 'complete' && document.body"
                             " && document.body.dataset.tfmStatus !== 'loading' && document.body.dataset.tfmStatus")

    def screenshot(self) -> np.ndarray:
        from matplotlib.image import imread

        png = base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"})["data"])
        return imread(io.BytesIO(png), format="png")[..., :3]

    def click(self, x: float, y: float) -> None:
        for kind, button in (("mouseMoved", "none"), ("mousePressed", "left"), ("mouseReleased", "left")):
            self.send("Input.dispatchMouseEvent",
                      {"type": kind, "x": x, "y": y, "button": button, "clickCount": 1})
            time.sleep(0.15)  # gl3d picks on its next animation frame

    def close(self) -> None:
        try:
            if self.proc is not None:
                try:
                    self.send("Browser.close")
                    self.proc.wait(15)
                except (OSError, RuntimeError, subprocess.TimeoutExpired):
                    self.proc.kill()
                    self.proc.wait()
        finally:
            self._w.close()
            self._r.close()
            shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def browser():
    if not sys.platform.startswith("linux"):
        pytest.skip("the DevTools pipe set-up here is for Linux")
    exe = _find_browser()
    if exe is None:
        pytest.skip("no Chromium found (apt-get install chromium, or set TORCHFMAP_TEST_BROWSER)")
    try:
        b = _Browser(exe)
    except (OSError, RuntimeError) as exc:  # the browser is missing, broken, or speaks no pipe protocol
        pytest.skip(f"{exe} could not be driven over --remote-debugging-pipe: {exc}")
    if not b.eval("!!document.createElement('canvas').getContext('webgl')"):
        b.close()
        pytest.skip(f"{exe} offers no WebGL, even on SwiftShader; the viewer cannot draw there")
    yield b
    b.close()


_N = 21


@pytest.fixture(scope="module")
def grid_page(tmp_path_factory) -> Path:
    """Grid -> the same grid mirrored in x (a bijection), vivid colours."""
    grid = _grid(_N)
    path = tmp_path_factory.mktemp("viewer") / "grid.html"
    write_viewer(grid, grid, _mirror_map(_N), path, title="grid", source_colors=_vivid(grid.verts))
    return path


def _errors(b: _Browser) -> str:
    return b.eval("document.getElementById('tfm-errors').textContent")


def _panel_boxes(b: _Browser, shot: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Pixel bounding box (x0, y0, x1, y1) of the coloured (saturated) pixels in each half of the plot."""
    top = int(np.ceil(b.eval("document.getElementById('tfm-plot').getBoundingClientRect().top")))
    sat = shot.max(-1) - shot.min(-1) > 0.2
    sat[:top] = False  # the header's checkbox is coloured too
    boxes = []
    for lo, hi in ((0, _WIDTH // 2), (_WIDTH // 2, _WIDTH)):
        ys, xs = np.nonzero(sat[:, lo:hi])
        assert xs.size > 0.05 * (hi - lo) * (_HEIGHT - top), "a panel is (nearly) blank"
        boxes.append((lo + xs.min(), ys.min(), lo + xs.max(), ys.max()))
    return boxes


def test_browser_draws_both_shapes_in_their_colours(browser, grid_page):
    assert browser.open(grid_page.as_uri()) == "ready", _errors(browser)
    assert _errors(browser) == ""
    time.sleep(0.3)
    shot = browser.screenshot()
    (sx0, sy0, sx1, sy1), (tx0, ty0, tx1, ty1) = _panel_boxes(browser, shot)
    # Same geometry, same camera: the two grids cover the same area of their halves.
    assert abs((sx1 - sx0) - (tx1 - tx0)) <= 4 and abs((sy1 - sy0) - (ty1 - ty0)) <= 4

    def colour(x0, y0, x1, y1, fx, fy):
        x, y = int(x0 + fx * (x1 - x0)), int(y0 + fy * (y1 - y0))
        return shot[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).mean(0)

    # The map mirrors x, so the target's left shows the source's right colour (green), and vice versa.
    s_left, s_right = colour(sx0, sy0, sx1, sy1, 0.15, 0.5), colour(sx0, sy0, sx1, sy1, 0.85, 0.5)
    t_left, t_right = colour(tx0, ty0, tx1, ty1, 0.15, 0.5), colour(tx0, ty0, tx1, ty1, 0.85, 0.5)
    assert s_left[0] > s_left[1] + 0.3 and s_right[1] > s_right[0] + 0.3  # red on the left, green on the right
    assert np.abs(t_left - s_right).max() < 0.15 and np.abs(t_right - s_left).max() < 0.15


def _vertex_at(fx: float, fy: float) -> np.ndarray:
    """Grid coordinates (x, y) under the fraction (fx, fy) of a panel's box (front view: +y up on screen)."""
    return np.array([-1.0 + 2.0 * fx, 1.0 - 2.0 * fy])


def test_browser_click_marks_the_image_and_the_preimages(browser, grid_page):
    assert browser.open(grid_page.as_uri()) == "ready", _errors(browser)
    time.sleep(0.3)
    src_box, tgt_box = _panel_boxes(browser, browser.screenshot())
    grid = _grid(_N)
    p2p = _mirror_map(_N)
    cell = 2.0 / (_N - 1)

    # A click on the source picks the vertex under the mouse and marks its image.
    fx, fy = 0.3, 0.35
    x0, y0, x1, y1 = src_box
    browser.click(x0 + fx * (x1 - x0), y0 + fy * (y1 - y0))
    i = int(browser.wait_for("document.getElementById('tfm-info').dataset.source", timeout=10))
    assert np.abs(grid.verts[i, :2] - _vertex_at(fx, fy)).max() < 1.5 * cell
    assert int(browser.eval("document.getElementById('tfm-info').dataset.target")) == p2p[i]
    marks = browser.eval("(function(d){return [d[2].x, d[2].y, d[3].x, d[3].y];})"
                         "(document.getElementById('tfm-plot').data)")
    assert np.allclose([m[0] for m in marks], [*grid.verts[i, :2], *grid.verts[p2p[i], :2]], atol=1e-4)
    assert browser.eval("location.hash") == f"#source={i}"

    # A click on the target picks its vertex and marks the (here single) preimage.
    fx, fy = 0.8, 0.6
    x0, y0, x1, y1 = tgt_box
    browser.click(x0 + fx * (x1 - x0), y0 + fy * (y1 - y0))
    j = int(browser.wait_for("(function(e){return e.dataset.target !== '' && e.textContent.startsWith('target')"
                             " && e.dataset.target;})(document.getElementById('tfm-info'))", timeout=10))
    assert np.abs(grid.verts[j, :2] - _vertex_at(fx, fy)).max() < 1.5 * cell
    assert browser.eval("document.getElementById('tfm-info').dataset.source") == str(int(np.flatnonzero(p2p == j)[0]))
    assert _errors(browser) == ""


def test_browser_address_and_script_select(browser, tmp_path, make_icosphere):
    """A point cloud onto a mesh, a map with collisions: ``#source=I`` on opening, then the page's API."""
    mesh = make_icosphere(2)
    cloud = Shape(mesh.verts, None, name="cloud")
    rng = np.random.default_rng(3)
    p2p = rng.integers(0, mesh.n_verts // 3, mesh.n_verts)  # many preimages, and vertices nothing reaches
    path = tmp_path / "cloud.html"
    write_viewer(cloud, mesh, p2p, path)

    assert browser.open(path.as_uri() + "#source=17") == "ready", _errors(browser)
    info = "document.getElementById('tfm-info')"
    assert browser.eval(f"{info}.dataset.source") == "17"
    assert browser.eval(f"{info}.dataset.target") == str(p2p[17])

    j = int(np.bincount(p2p).argmax())
    sel = browser.eval(f"window.torchfmapViewer.selectTarget({j})")
    assert sel == {"source": np.flatnonzero(p2p == j).tolist(), "target": [j]}
    assert browser.eval(f"{info}.dataset.source") == ",".join(map(str, sel["source"]))
    assert browser.eval("document.getElementById('tfm-plot').data[2].x.length") == int((p2p == j).sum())

    lonely = int(np.setdiff1d(np.arange(mesh.n_verts), p2p)[0])
    assert browser.eval(f"window.torchfmapViewer.selectTarget({lonely})") == {"source": [], "target": [lonely]}
    assert browser.eval(f"{info}.dataset.source") == ""
    assert "no source vertex" in browser.eval(f"{info}.textContent")

    assert browser.eval("(function(){try{window.torchfmapViewer.selectSource(1e9);return ''}"
                        "catch(e){return e.name}})()") == "RangeError"
    assert _errors(browser) == ""
