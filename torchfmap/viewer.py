"""A self-contained HTML viewer of a correspondence: two shapes side by side, coloured through the map.

The page inlines plotly.js (the offline bundle of the ``plotly`` package), so it opens without any
network. The source is coloured by its normalised xyz coordinates, the target by those colours pulled
through the map (:func:`torchfmap.viz.transfer_colors`); both panels rotate and zoom with the mouse,
and their cameras follow each other. Clicking a source vertex marks it and its image on the target;
clicking a target vertex marks it and all its preimages on the source.

The page also answers to its address: ``view.html#source=I`` (or ``#target=J``) selects that vertex
when it opens, and ``window.torchfmapViewer.selectSource(i)`` / ``.selectTarget(j)`` do the same from
a script (each returns a promise of the selection ``{source: [...], target: [...]}``). The selection
is written into ``#tfm-info`` (``data-source``, ``data-target``), script errors into ``#tfm-errors``,
and ``document.body.dataset.tfmStatus`` becomes ``"ready"`` once drawn (``"no-webgl"`` where the
browser cannot draw 3-D).
"""
from __future__ import annotations

import html
import json
import os
import re
import tempfile

import numpy as np

from .shape import Shape
from .viz import coordinate_colors, transfer_colors

__all__ = ["hex_colors", "round_coordinates", "viewer_html", "write_viewer"]

_UP_AXES = {"x": 0, "y": 1, "z": 2}


def round_coordinates(verts: np.ndarray, digits: int = 5) -> np.ndarray:
    """Coordinates rounded to ``digits`` significant digits of the shape's size, to keep the page small.

    Args:
        verts: ``[n, 3]`` float positions (any units).
        digits: significant digits kept relative to the largest side ``L`` of the bounding box:
            with ``10^e <= L < 10^(e+1)``, every coordinate is rounded to ``digits - 1 - e``
            decimals, an error of at most ``0.5 · 10^(e + 1 - digits)`` (same units).

    Returns:
        ``[n, 3]`` float64, every entry rounded to a fixed number of decimals.

    Raises:
        ValueError: if ``verts`` is not ``[n, 3]`` or ``digits < 1``.
    """
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape [n, 3], got {list(v.shape)}")
    if digits < 1:
        raise ValueError(f"digits must be at least 1, got {digits}")
    if v.shape[0] == 0:
        return v.copy()
    extent = float((v.max(0) - v.min(0)).max())
    # Decimals chosen from the shape's size, not per number: coordinates near 0 would otherwise
    # keep far more digits than the picture can show.
    decimals = digits - 1 - (int(np.floor(np.log10(extent))) if extent > 0 else 0)
    return np.round(v, decimals)


def hex_colors(colors: np.ndarray) -> str:
    """Colours as one string of 6 hexadecimal digits per vertex (``rrggbb``, no separators).

    Args:
        colors: ``[n, 3]`` RGB in ``[0, 1]`` (values outside are clipped).

    Returns:
        A string of length ``6 n``.

    Raises:
        ValueError: if ``colors`` is not ``[n, 3]``.
    """
    c = np.asarray(colors, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colors must have shape [n, 3], got {list(c.shape)}")
    rgb = np.round(np.clip(np.nan_to_num(c), 0.0, 1.0) * 255).astype(np.uint8)
    return rgb.tobytes().hex()


def _check_map(p2p: np.ndarray, n_source: int, n_target: int) -> np.ndarray:
    p2p = np.asarray(p2p)
    if p2p.ndim != 1 or p2p.shape[0] != n_source:
        raise ValueError(f"the map has {p2p.reshape(-1).shape[0]} entries but the source has {n_source} vertices")
    if not np.issubdtype(p2p.dtype, np.integer):
        raise ValueError("the map must hold integer vertex indices")
    if p2p.size and (p2p.min() < 0 or p2p.max() >= n_target):
        raise ValueError(f"the map has target indices outside [0, {n_target})")
    return p2p.astype(np.int64)


def _shape_payload(shape: Shape, colors: np.ndarray, digits: int) -> dict:
    return {
        "name": shape.name,
        "verts": round_coordinates(shape.verts, digits).reshape(-1).tolist(),
        "faces": None if shape.faces is None else np.asarray(shape.faces, dtype=np.int64).reshape(-1).tolist(),
        "colors": hex_colors(colors),
    }


def _json_for_script(obj: object) -> str:
    # "<" escaped so that no string in the data (a title, a name) can close the <script> element.
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")


def viewer_html(
    source: Shape,
    target: Shape,
    p2p_s2t: np.ndarray,
    *,
    title: str | None = None,
    up: str = "y",
    source_colors: np.ndarray | None = None,
    digits: int = 5,
) -> str:
    """The viewer page as one HTML string (plotly.js inlined; nothing is fetched when it opens).

    Args:
        source, target: the shapes (meshes, drawn as surfaces, or point clouds, drawn as dots).
        p2p_s2t: ``[n_source]`` int, for each source vertex its target vertex (the command-line convention).
        title: heading of the page; by default ``"<source name> -> <target name>"``.
        up: world axis shown upwards at first (``"y"`` for FAUST-like scans); the camera starts in
            front, looking along minus the next axis (−z for ``up="y"``), as :mod:`torchfmap.viz`.
        source_colors: ``[n_source, 3]`` RGB in ``[0, 1]``; by default the normalised xyz coordinates.
        digits: significant digits of the coordinates kept in the page (see :func:`round_coordinates`).

    Returns:
        The page, about 4.8 MB of plotly.js plus roughly 60 bytes per vertex.

    Raises:
        ValueError: if the map does not have one integer entry per source vertex inside the target,
            ``up`` is not an axis, ``source_colors`` has the wrong shape, or a coordinate is not finite.
        ImportError: if the ``plotly`` package is not installed.
    """
    if up not in _UP_AXES:
        raise ValueError(f"up must be one of {sorted(_UP_AXES)}, got {up!r}")
    for role, shape in (("source", source), ("target", target)):
        if not np.isfinite(shape.verts).all():
            raise ValueError(f"the {role} has non-finite vertex coordinates")
    p2p = _check_map(p2p_s2t, source.n_verts, target.n_verts)
    if source_colors is None:
        src_col = coordinate_colors(source.verts)
    else:
        src_col = np.asarray(source_colors, dtype=np.float64)
        if src_col.shape != (source.n_verts, 3):
            raise ValueError(f"source_colors must have shape [{source.n_verts}, 3], got {list(src_col.shape)}")
    tgt_col = transfer_colors(src_col, target, p2p)
    try:
        from plotly.offline import get_plotlyjs
    except ImportError as exc:  # pragma: no cover - plotly is a dependency
        raise ImportError("the HTML viewer needs the plotly package: pip install plotly") from exc

    if title is None:
        title = f"{source.name or 'source'} -> {target.name or 'target'}"
    u = _UP_AXES[up]
    payload = {
        "title": title,
        "up": u,
        # Screen axes as in viz._view_rotation: right, up, and towards the viewer.
        "right": (u + 2) % 3,
        "eye": (u + 1) % 3,
        "source": _shape_payload(source, src_col, digits),
        "target": _shape_payload(target, tgt_col, digits),
        "p2p": p2p.tolist(),
    }
    parts = {
        "TITLE": html.escape(title),
        "DATA": _json_for_script(payload),
        "PLOTLY": get_plotlyjs(),
        "CSS": _CSS,
        "ERRORS_JS": _ERRORS_JS,
        "VIEWER_JS": _VIEWER_JS,
    }
    # One pass over the template: inserted text (plotly.js, a title) is never scanned for placeholders.
    return re.sub(r"@([A-Z_]+)@", lambda m: parts[m.group(1)], _PAGE)


def write_viewer(
    source: Shape,
    target: Shape,
    p2p_s2t: np.ndarray,
    path: str | os.PathLike,
    *,
    title: str | None = None,
    up: str = "y",
    source_colors: np.ndarray | None = None,
    digits: int = 5,
) -> None:
    """Write the viewer page of :func:`viewer_html` to ``path``, atomically.

    The page goes to a temporary file in the same folder first and then replaces ``path``, so a
    reader never sees half a page and a failure leaves any earlier file untouched. Parent folders
    are created.

    Args:
        source, target, p2p_s2t, title, up, source_colors, digits: as :func:`viewer_html`.
        path: the ``.html`` file to write.

    Raises:
        ValueError: as :func:`viewer_html`.
    """
    page = viewer_html(source, target, p2p_s2t, title=title, up=up, source_colors=source_colors, digits=digits)
    p = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(p))
    os.makedirs(parent, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".viewer-", suffix=".html.tmp", dir=parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(page)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a page is meant to be shared
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


# --------------------------------------------------------------------------------------------- the page

_CSS = """
html, body { margin: 0; height: 100%; font: 14px system-ui, sans-serif; color: #222; background: #fff; }
body { display: flex; flex-direction: column; }
header { padding: 6px 12px; border-bottom: 1px solid #ddd; }
h1 { font-size: 16px; margin: 0 0 4px 0; }
#tfm-help { color: #666; font-size: 12px; }
#tfm-info { margin-top: 4px; min-height: 1.2em; font-variant-numeric: tabular-nums; }
#tfm-labels { display: flex; }
#tfm-labels div { flex: 1; text-align: center; font-weight: 600; padding-top: 4px; }
#tfm-plot { flex: 1; min-height: 300px; }
#tfm-errors { color: #b00; margin: 0; padding: 4px 12px; white-space: pre-wrap; }
"""

# Runs before plotly.js so that errors raised while it loads are recorded too.
_ERRORS_JS = """
(function () {
  "use strict";
  function report(msg) {
    var box = document.getElementById("tfm-errors");
    if (!box) { return; }
    box.hidden = false;
    box.textContent += msg + "\\n";
  }
  window.__tfmReport = report;
  window.addEventListener("error", function (e) {
    report("error: " + (e.message || e) + (e.filename ? " (" + e.filename + ":" + e.lineno + ")" : ""));
  });
  window.addEventListener("unhandledrejection", function (e) { report("unhandled rejection: " + e.reason); });
  var consoleError = console.error;
  console.error = function () {
    report("console.error: " + Array.prototype.join.call(arguments, " "));
    return consoleError.apply(console, arguments);
  };
})();
"""

_VIEWER_JS = """
(function () {
  "use strict";
  var D = JSON.parse(document.getElementById("tfm-data").textContent);
  var S = D.source, T = D.target, P2P = D.p2p;
  var nS = S.verts.length / 3, nT = T.verts.length / 3;
  var info = document.getElementById("tfm-info");
  var gd = document.getElementById("tfm-plot");
  var AX = ["x", "y", "z"];
  document.getElementById("tfm-source-label").textContent = "source: " + S.name + " (" + nS + " vertices)";
  document.getElementById("tfm-target-label").textContent = "target: " + T.name + " (" + nT + " vertices)";

  function coords(flat) {
    var n = flat.length / 3, c = {x: new Array(n), y: new Array(n), z: new Array(n)};
    for (var i = 0; i < n; i++) { c.x[i] = flat[3 * i]; c.y[i] = flat[3 * i + 1]; c.z[i] = flat[3 * i + 2]; }
    return c;
  }
  function colors(hex) {
    var out = new Array(hex.length / 6);
    for (var i = 0; i < out.length; i++) { out[i] = "#" + hex.substr(6 * i, 6); }
    return out;
  }
  var SC = coords(S.verts), TC = coords(T.verts);

  // Preimages of each target vertex, as offsets into one array (CSR), built once.
  var start = new Int32Array(nT + 1), pre = new Int32Array(nS);
  for (var i = 0; i < nS; i++) { start[P2P[i] + 1]++; }
  for (var j = 0; j < nT; j++) { start[j + 1] += start[j]; }
  var fill = start.slice(0, nT);
  for (var i2 = 0; i2 < nS; i2++) { pre[fill[P2P[i2]]++] = i2; }

  function shapeTrace(shape, c, scene) {
    var col = colors(shape.colors);
    if (shape.faces === null) {
      return {type: "scatter3d", mode: "markers", x: c.x, y: c.y, z: c.z, scene: scene, hoverinfo: "none",
              marker: {size: 2, color: col}};
    }
    var f = shape.faces, m = f.length / 3, I = new Array(m), J = new Array(m), K = new Array(m);
    for (var t = 0; t < m; t++) { I[t] = f[3 * t]; J[t] = f[3 * t + 1]; K[t] = f[3 * t + 2]; }
    return {type: "mesh3d", x: c.x, y: c.y, z: c.z, i: I, j: J, k: K, vertexcolor: col, scene: scene,
            hoverinfo: "none", flatshading: false,
            lighting: {ambient: 0.65, diffuse: 0.5, specular: 0.05, roughness: 0.9, fresnel: 0.1}};
  }
  function markerTrace(scene, color) {
    return {type: "scatter3d", mode: "markers", x: [], y: [], z: [], scene: scene, hoverinfo: "none",
            showlegend: false, marker: {size: 7, color: color, line: {color: "#000", width: 2}}};
  }
  // One scale for both panels (a part looks smaller than the whole): each scene's box gets its shape's
  // bounding box over the larger of the two, and the camera stands back far enough to frame both.
  function extent(c) {
    return [c.x, c.y, c.z].map(function (a) {
      var lo = Infinity, hi = -Infinity;
      for (var q = 0; q < a.length; q++) { if (a[q] < lo) { lo = a[q]; } if (a[q] > hi) { hi = a[q]; } }
      return a.length ? hi - lo : 0;
    });
  }
  var EXT = [extent(SC), extent(TC)];
  var BIG = Math.max.apply(null, EXT[0].concat(EXT[1])) || 1;
  function ratio(e) { return e.map(function (v) { return Math.max(v / BIG, 0.02); }); }
  function eyeDistance() {
    var t = Math.tan(Math.PI / 8);  // half of plotly's 45 degree vertical field of view
    var aspect = Math.max(gd.clientWidth / 2, 1) / Math.max(gd.clientHeight, 1);
    return Math.max.apply(null, EXT.map(function (e) {
      var r = ratio(e);
      return r[D.eye] / 2 + 1.15 * Math.max(r[D.up] / 2 / t, r[D.right] / 2 / (t * aspect));
    }));
  }
  function scene(domainX, e, dist) {
    var up = {x: 0, y: 0, z: 0}, eye = {x: 0, y: 0, z: 0}, hidden = {visible: false}, r = ratio(e);
    up[AX[D.up]] = 1;
    eye[AX[D.eye]] = dist;
    return {domain: {x: domainX, y: [0, 1]}, aspectmode: "manual", aspectratio: {x: r[0], y: r[1], z: r[2]},
            xaxis: hidden, yaxis: hidden, zaxis: hidden,
            camera: {up: up, eye: eye, center: {x: 0, y: 0, z: 0}}, dragmode: "orbit"};
  }

  function pick(c, ids) {
    return {x: ids.map(function (k) { return c.x[k]; }), y: ids.map(function (k) { return c.y[k]; }),
            z: ids.map(function (k) { return c.z[k]; })};
  }
  var drawn = false;
  // Resolves to the selection {source: [...], target: [...]} once the markers are drawn.
  function mark(srcIds, tgtIds) {
    var sel = {source: srcIds, target: tgtIds};
    if (!drawn) { return Promise.resolve(sel); }
    var a = pick(SC, srcIds), b = pick(TC, tgtIds);
    return Plotly.restyle(gd, {x: [a.x, b.x], y: [a.y, b.y], z: [a.z, b.z]}, [2, 3]).then(function () { return sel; });
  }
  function checkIndex(k, n, what) {
    if (typeof k !== "number" || !isFinite(k) || Math.floor(k) !== k || k < 0 || k >= n) {
      throw new RangeError("no " + what + " vertex " + k + " (the " + what + " has " + n + ")");
    }
  }
  function setInfo(text, src, tgt) {
    info.textContent = text;
    info.dataset.source = src;
    info.dataset.target = tgt;
  }
  function remember(hash) {
    try { history.replaceState(null, "", hash); } catch (e) { /* file:// pages may refuse; not needed */ }
  }

  function selectSource(i) {
    checkIndex(i, nS, "source");
    var j = P2P[i];
    setInfo("source vertex " + i + " \\u2192 target vertex " + j, String(i), String(j));
    remember("#source=" + i);
    return mark([i], [j]);
  }
  function selectTarget(j) {
    checkIndex(j, nT, "target");
    var ids = Array.prototype.slice.call(pre, start[j], start[j + 1]);
    var shown = ids.length > 12 ? ids.slice(0, 12).join(", ") + ", \\u2026" : ids.join(", ");
    var text = ids.length === 0 ? "target vertex " + j + ": no source vertex maps to it"
      : "target vertex " + j + " \\u2190 source vert" + (ids.length === 1 ? "ex " : "ices (" + ids.length + ") ") + shown;
    setInfo(text, ids.join(","), String(j));
    remember("#target=" + j);
    return mark(ids, [j]);
  }
  function clear() {
    setInfo("", "", "");
    return mark([], []);
  }
  function fromHash() {
    var m = /^#(source|target)=(\\d+)$/.exec(location.hash);
    if (!m) { return; }
    var k = parseInt(m[2], 10);
    try {
      (m[1] === "source" ? selectSource : selectTarget)(k);
    } catch (e) {
      setInfo(e.message, "", "");
    }
  }

  window.torchfmapViewer = {selectSource: selectSource, selectTarget: selectTarget, clear: clear,
                            nSource: nS, nTarget: nT};

  var probe = document.createElement("canvas");
  if (!(probe.getContext("webgl") || probe.getContext("experimental-webgl"))) {
    window.__tfmReport("WebGL is not available in this browser: the 3-D view cannot be drawn");
    document.body.dataset.tfmStatus = "no-webgl";
    fromHash();
    return;
  }

  var traces = [shapeTrace(S, SC, "scene"), shapeTrace(T, TC, "scene2"),
                markerTrace("scene", "#fff"), markerTrace("scene2", "#fff")];
  var dist = eyeDistance();
  var layout = {scene: scene([0, 0.5], EXT[0], dist), scene2: scene([0.5, 1], EXT[1], dist), margin: {l: 0, r: 0, t: 0, b: 0},
                showlegend: false, paper_bgcolor: "#fff", hovermode: "closest"};
  var config = {responsive: true, displaylogo: false, scrollZoom: true,
                modeBarButtonsToRemove: ["toImage", "hoverClosest3d", "tableRotation"]};

  Plotly.newPlot(gd, traces, layout, config).then(function () {
    drawn = true;
    gd.on("plotly_click", function (ev) {
      var p = ev && ev.points && ev.points[0];
      if (!p) { return; }
      var k = p.pointNumber;
      // Out of plotly's event: restyling inside the gl3d pick callback recurses without end.
      if (p.curveNumber === 0) { setTimeout(function () { selectSource(k); }, 0); }
      else if (p.curveNumber === 1) { setTimeout(function () { selectTarget(k); }, 0); }
    });
    // One camera for both panels: whichever the user turns, the other follows when the drag ends.
    var syncing = false, link = document.getElementById("tfm-link");
    gd.on("plotly_relayout", function (ev) {
      if (syncing || !link.checked) { return; }
      var upd = ev["scene.camera"] ? {"scene2.camera": ev["scene.camera"]}
        : ev["scene2.camera"] ? {"scene.camera": ev["scene2.camera"]} : null;
      if (!upd) { return; }
      syncing = true;
      Plotly.relayout(gd, upd).then(function () { syncing = false; }, function () { syncing = false; });
    });
    window.addEventListener("hashchange", fromHash);
    fromHash();
    document.body.dataset.tfmStatus = "ready";
  }).catch(function (e) {
    window.__tfmReport("the plot could not be drawn: " + (e && e.message || e));
    document.body.dataset.tfmStatus = "failed";
  });
})();
"""

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="torchfmap">
<title>@TITLE@</title>
<style>@CSS@</style>
<script>@ERRORS_JS@</script>
</head>
<body data-tfm-status="loading">
<header>
<h1>@TITLE@</h1>
<div id="tfm-help">Drag to rotate, scroll to zoom. Click a source vertex (left) to mark its image on the target;
click a target vertex (right) to mark its preimages on the source.
<label><input type="checkbox" id="tfm-link" checked> same camera for both</label></div>
<div id="tfm-info" data-source="" data-target=""></div>
</header>
<pre id="tfm-errors" hidden></pre>
<div id="tfm-labels"><div id="tfm-source-label"></div><div id="tfm-target-label"></div></div>
<div id="tfm-plot"></div>
<script type="application/json" id="tfm-data">@DATA@</script>
<script>@PLOTLY@</script>
<script>@VIEWER_JS@</script>
</body>
</html>
"""
