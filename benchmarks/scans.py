"""Meshes as scanners and remeshers give them: SHREC'19-like scans, marching-cubes remeshes and
point clouds of FAUST_r, matched by torchfmap (classical and ``model="pretrained"``) and pyFM.

    python benchmarks/scans.py [--tables a,b,c,cli] [--every 47] [--limit 8] [--pc-pairs 4] [--no-pyfm]

Pairs: every ``--every``-th of the 380 ordered pairs of 080–099 (the learning test protocol), the
first ``--limit`` of them (default: 8 pairs, spread over the 20 test shapes).

(a) **SHREC'19-like scans**: both shapes through :func:`torchfmap.data.scans.scan_like` (10 floating
    fragments each, vertex noise 0.05 × the mean edge length, seed = the shape's number, so the two
    shapes of a pair differ), matched with ``torchfmap.match`` (what ``torchfmap match`` runs) on
    the degraded meshes. pyFM runs on the degraded meshes as they are (its ``TriMesh`` accepts
    them: each fragment adds one zero eigenvalue to its basis) and, as a second row, on the largest
    component of each with the other vertices carried by their nearest vertex on it. The degraded
    target's first n vertices are the clean target's, so a prediction ≥ n (on a fragment) is taken
    to the nearest original vertex in space (column "on pieces" counts them); errors are exact
    geodesics on the CLEAN target for the source's original vertices. The same pairs clean give the
    reference rows.
(b) **Marching-cubes remeshes**: both shapes through :func:`torchfmap.data.scans.marching_cubes_remesh`
    (signed distance on a 2.5 mm grid of the 1 m body, its sign the exact winding number, parts
    closer than 2.5 voxels pushed apart first so that none fuses; marching cubes at the zero level,
    decimated to about 5000 vertices, one small floating blob: 2 components; the body checked to keep
    the input's genus 0 with no pinched vertex, the grid refined if not). Ground truth by nearest vertex: each original source vertex
    is represented by its nearest new vertex (on the body), each new target vertex by its nearest
    original target vertex; errors on the clean target. "transfer floor" is the error of the true
    map seen through these two transfers (the quantisation the ground truth itself adds).
(c) **Point clouds**: the FAUST_r vertices written as face-less PLY and read back with
    ``torchfmap.load_shape`` (robust point-cloud Laplacian), geodesics on the clean mesh. pyFM
    needs faces, so it has no row here.
(cli) ``torchfmap match`` on a PLY point-cloud pair and on an OFF scan pair (multi-component):
    exit status, the warning lines, and the error of the written map.

Errors are mean geodesic errors ÷ √area × 100.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.data import faust_split, pairs as all_pairs, read_vts
from torchfmap.data.scans import marching_cubes_remesh, scan_like
from torchfmap.eval import GeodesicDistances, geodesic_error
from torchfmap.shape import Shape, ShapeWarning, _components, save_shape



def pyfm_map(sa: Shape, sb: Shape) -> np.ndarray:
    """pyFM A → B ``[n_A]`` with benchmarks/classical.py's settings, on the meshes as given."""
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    m1 = TriMesh(sb.verts, sb.faces, area_normalize=True, center=True)  # mesh1 = target
    m2 = TriMesh(sa.verts, sa.faces, area_normalize=True, center=True)  # mesh2 = source
    fm = FunctionalMapping(m1, m2)
    fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, verbose=False)
    fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=0.0, verbose=False)
    FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
    return fm.get_p2p(FM=FM, n_jobs=1)  # p2p_21: vertex of mesh1 (target) for each vertex of mesh2 (source)


def largest_component(s: Shape) -> tuple[Shape, np.ndarray, np.ndarray]:
    """``(core, keep, to_core)``: the largest component by area (vertices in order), the original ids
    of its vertices, and for every original vertex the core vertex nearest to it (itself if kept)."""
    count, labels = _components(s.n_verts, s.faces)
    area = np.bincount(labels[s.faces[:, 0]], weights=s.face_areas(), minlength=count)
    main = int(np.argmax(area))
    keep = np.flatnonzero(labels == main)
    index = np.full(s.n_verts, -1)
    index[keep] = np.arange(keep.size)
    faces = index[s.faces[labels[s.faces[:, 0]] == main]]
    to_core = index.copy()
    lost = to_core < 0
    to_core[lost] = cKDTree(s.verts[keep]).query(s.verts[lost])[1]
    return Shape(s.verts[keep], faces, s.name), keep, to_core


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--tables", default="a,b,c,cli")
    ap.add_argument("--every", type=int, default=47)
    ap.add_argument("--limit", type=int, default=8)
    ap.add_argument("--pc-pairs", type=int, default=4, help="pairs for the point-cloud table (the first of the list)")
    ap.add_argument("--pieces", type=int, default=10)
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--work", default="runs/bench/scans_files", help="folder for the PLY / OFF files")
    ap.add_argument("--out", default="runs/bench/scans.jsonl", help="per-pair results (JSON lines, resumed)")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    tables = set(args.tables.split(","))
    pair_list = all_pairs(faust_split("test"))[:: args.every][: args.limit]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    shapes, corr, geos, scans, mcs = {}, {}, {}, {}, {}

    def get(name):
        if name not in shapes:
            shapes[name] = tfm.load_shape(data / "off" / f"{name}.off")
            corr[name] = read_vts(data / "corres" / f"{name}.vts", shapes[name].n_verts)
        return shapes[name]

    def scan(name):
        if name not in scans:
            scans[name] = scan_like(get(name), n_pieces=args.pieces, noise=args.noise, seed=int(name[-3:]))
        return scans[name]

    def mc(name):
        if name not in mcs:
            new, nearest = marching_cubes_remesh(get(name), seed=int(name[-3:]))
            _, labels = _components(new.n_verts, new.faces)
            body = np.flatnonzero(labels == np.bincount(labels).argmax())
            # each original vertex → its nearest new vertex on the body
            rep = body[cKDTree(new.verts[body]).query(get(name).verts)[1]]
            mcs[name] = (new, nearest, rep)
        return mcs[name]

    def error(a, b, p2p):
        """Error of ``p2p`` [n_A original vertices] → original vertices of B, on the clean B."""
        if b not in geos:
            geos.clear()
            geos[b] = GeodesicDistances(get(b))
        return 100 * float(geodesic_error(get(b), p2p, corr[a], corr[b], geo=geos[b]).mean())

    net = [None]

    def model():
        if net[0] is None:
            net[0] = tfm.load_model("pretrained")
        return net[0]

    out = Path(args.out)
    done = load_results(out, lambda r: (r["table"], r["method"], r["source"], r["target"]))
    log = open(out, "a")

    def record(table, method, a, b, fn):
        key = (table, method, a, b)
        if key not in done:
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ShapeWarning)
                p2p, extra = fn()
            sec = time.perf_counter() - t
            r = {"table": table, "method": method, "source": a, "target": b, "seconds": sec, **extra}
            r["error"] = error(a, b, p2p) if p2p is not None else None
            done[key] = r
            log.write(json.dumps(r) + "\n")
            log.flush()
            print(f"  ({table}) {method:24s} {a[-3:]} -> {b[-3:]}: "
                  f"{r['error']:6.2f}  {sec:5.1f} s {'' if not extra else extra}", flush=True)
        return done[key]

    def on_clean_target(b, p2p_full, n_a):
        """A map of the degraded source into the degraded target, read on the clean shapes."""
        p2p = np.asarray(p2p_full)[:n_a].copy()
        nb = get(b).n_verts
        off = p2p >= nb
        if off.any():
            p2p[off] = cKDTree(get(b).verts).query(scan(b).verts[p2p[off]])[1]
        return p2p, {"on_pieces": int(off.sum())}

    # ------------------------------------------------------------------ (a) and clean references
    if tables & {"a", "b"}:
        print(f"pairs: {', '.join(f'{a[-3:]}->{b[-3:]}' for a, b in pair_list)}")
        for a, b in pair_list:
            sa, sb = get(a), get(b)
            record("clean", "torchfmap classical", a, b, lambda: (tfm.match(sa, sb).p2p_s2t, {}))
            record("clean", "torchfmap pretrained", a, b, lambda: (tfm.match(sa, sb, model=model()).p2p_s2t, {}))
            if "a" in tables and not args.no_pyfm:
                record("clean", "pyFM", a, b, lambda: (pyfm_map(sa, sb), {}))
            if "a" in tables:
                da, db = scan(a), scan(b)
                record("a", "torchfmap classical", a, b,
                       lambda: on_clean_target(b, tfm.match(da, db).p2p_s2t, sa.n_verts))
                record("a", "torchfmap pretrained", a, b,
                       lambda: on_clean_target(b, tfm.match(da, db, model=model()).p2p_s2t, sa.n_verts))
                if not args.no_pyfm:
                    record("a", "pyFM (as is)", a, b, lambda: on_clean_target(b, pyfm_map(da, db), sa.n_verts))

                    def lcc():
                        ca_, keep_a, to_a = largest_component(da)
                        cb_, keep_b, _ = largest_component(db)
                        return on_clean_target(b, keep_b[pyfm_map(ca_, cb_)[to_a]], sa.n_verts)

                    record("a", "pyFM (largest component)", a, b, lcc)
            if "b" in tables:
                (ma, _, rep_a), (mb, near_b, rep_b) = mc(a), mc(b)

                def floor():
                    p2p = np.zeros(sa.n_verts, dtype=np.int64)
                    p2p[corr[a]] = near_b[rep_b[corr[b]]]
                    return p2p, {}

                record("b", "transfer floor", a, b, floor)
                record("b", "torchfmap classical", a, b,
                       lambda: (near_b[tfm.match(ma, mb).p2p_s2t[rep_a]], {"n_verts": [ma.n_verts, mb.n_verts]}))
                record("b", "torchfmap pretrained", a, b,
                       lambda: (near_b[tfm.match(ma, mb, model=model()).p2p_s2t[rep_a]], {}))
                near_a = mc(a)[1]
                # The model's map between the clean shapes, read through the same two transfers: what
                # this protocol reports for a map exactly as good as the FAUST_r one.
                record("b", "pretrained FAUST_r map via transfers", a, b,
                       lambda: (near_b[rep_b[tfm.match(sa, sb, model=model()).p2p_s2t[near_a[rep_a]]]], {}))

    # ------------------------------------------------------------------ (c) point clouds
    pc_pairs = pair_list[: args.pc_pairs]
    if "c" in tables:
        def cloud(name):
            p = work / f"{name}_cloud.ply"
            if not p.exists():
                save_shape(Shape(get(name).verts, None, name), p)
            return tfm.load_shape(p)

        for a, b in pc_pairs:
            pa, pb = cloud(a), cloud(b)
            assert pa.is_point_cloud and pa.n_verts == get(a).n_verts
            record("c", "torchfmap classical", a, b, lambda: (tfm.match(pa, pb).p2p_s2t, {}))
            record("c", "torchfmap pretrained", a, b, lambda: (tfm.match(pa, pb, model=model()).p2p_s2t, {}))
    log.close()

    # ------------------------------------------------------------------ tables
    def table(name, methods, with_pieces=False, ref=None, plist=pair_list):
        rows = [(m, [done.get((name, m, a, b)) for a, b in plist]) for m in methods]
        rows = [(m, rs) for m, rs in rows if all(r is not None for r in rs)]
        if not rows:
            return {}
        print("\n| method | " + " | ".join(f"{a[-3:]}→{b[-3:]}" for a, b in plist) + " | mean | s / pair |"
              + (" on pieces |" if with_pieces else ""))
        print("|---|" + "---|" * (len(plist) + 2) + ("---|" if with_pieces else ""))
        means = {}
        for m, rs in rows:
            e = np.array([r["error"] for r in rs])
            means[m] = float(e.mean())
            print(f"| {m} | " + " | ".join(f"{x:.2f}" for x in e) + f" | **{e.mean():.2f}** | "
                  f"{np.mean([r['seconds'] for r in rs]):.1f} |" + (f" {sum(r.get('on_pieces', 0) for r in rs)} |" if with_pieces else ""))
        return means

    ref = table("clean", ["torchfmap classical", "torchfmap pretrained", "pyFM"])
    if "a" in tables:
        print("\n(a) SHREC'19-like scans (both shapes degraded), errors on the clean target")
        ma = table("a", ["torchfmap classical", "torchfmap pretrained", "pyFM (as is)", "pyFM (largest component)"], True)
        if ma:
            print(f"target: pretrained mean <= 6: {'met' if ma['torchfmap pretrained'] <= 6 else 'NOT met'} "
                  f"({ma['torchfmap pretrained']:.2f})")
            for p in ("pyFM (as is)", "pyFM (largest component)"):
                if p in ma:
                    print(f"target: classical <= {p}: {'met' if ma['torchfmap classical'] <= ma[p] else 'NOT met'} "
                          f"({ma['torchfmap classical']:.2f} vs {ma[p]:.2f})")
    if "b" in tables:
        print("\n(b) marching-cubes remeshes (2 components), ground truth by nearest vertex, errors on the clean target")
        mb = table("b", ["transfer floor", "torchfmap classical", "torchfmap pretrained",
                         "pretrained FAUST_r map via transfers"])
        if mb and "torchfmap pretrained" in ref:
            ratio = mb["torchfmap pretrained"] / ref["torchfmap pretrained"]
            print(f"target: pretrained on remeshes <= 1.5x its FAUST_r error on the same pairs: "
                  f"{'met' if ratio <= 1.5 else 'NOT met'} ({mb['torchfmap pretrained']:.2f} vs {ref['torchfmap pretrained']:.2f}, {ratio:.2f}x)")
            via = "pretrained FAUST_r map via transfers"
            if via in mb:
                print(f"  against its FAUST_r maps read through the same transfers: "
                      f"{mb['torchfmap pretrained'] / mb[via]:.2f}x ({mb['torchfmap pretrained']:.2f} vs {mb[via]:.2f})")
    if "c" in tables:
        print("\n(c) point clouds (FAUST_r vertices as face-less PLY), geodesics on the clean mesh")
        table("c", ["torchfmap classical", "torchfmap pretrained"], plist=pc_pairs)
        table("clean", ["torchfmap classical", "torchfmap pretrained"], plist=pc_pairs)

    # ------------------------------------------------------------------ the command line
    if "cli" in tables:
        a, b = pair_list[0]
        print(f"\n(cli) torchfmap match on {a} -> {b}")
        cases = {}
        pa, pb = work / f"{a}_cloud.ply", work / f"{b}_cloud.ply"
        for name, p in ((a, pa), (b, pb)):
            if not p.exists():
                save_shape(Shape(get(name).verts, None, name), p)
        cases["point clouds (PLY)"] = (pa, pb)
        oa, ob = work / f"{a}_scan.off", work / f"{b}_scan.off"
        save_shape(scan(a), oa)
        save_shape(scan(b), ob)
        cases["scans (OFF, 11 components)"] = (oa, ob)
        exe = Path(sys.executable).parent / "torchfmap"
        for label, (x, y) in cases.items():
            m = work / f"map_{x.stem}.txt"
            t = time.perf_counter()
            proc = subprocess.run([str(exe), "match", str(x), str(y), "-o", str(m)], capture_output=True, text=True)
            sec = time.perf_counter() - t
            print(f"  $ torchfmap match {x} {y} -o {m}\n    exit {proc.returncode}, {sec:.1f} s")
            for line in proc.stderr.strip().splitlines():
                print(f"    stderr: {line}")
            if proc.returncode == 0:
                p2p = np.loadtxt(m, dtype=np.int64)
                if "scan" in x.stem:
                    p2p, extra = on_clean_target(b, p2p, get(a).n_verts)
                else:
                    extra = {}
                print(f"    map: {p2p.shape[0]} lines, error on the clean target {error(a, b, p2p):.2f} {extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
