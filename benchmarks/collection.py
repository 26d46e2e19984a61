"""Consistent maps in FAUST_r collections: pairwise maps, then Consistent ZoomOut; pyFM as the baseline.

    python benchmarks/collection.py [--groups 0-9,80-89,0-5] [--models classical,pretrained]
                                    [--pyfm-groups 0-5] [--rows 0] [--out runs/bench/collection]

Groups are ranges of FAUST_r scans of one person in different poses (person = index // 10); every
ordered pair of a group is matched. For each group and each torchfmap model (``classical``: the
classical pipeline, ``pretrained``: the shipped learned model, as ``torchfmap.match`` runs them),
the pairwise maps go through ``torchfmap.collection.synchronize`` (Consistent ZoomOut with
``CZO_DEFAULTS``: 100 → 200 by 10, latent dimension 0.9 k, cycle × isometry weights, pairwise
transposes, 1500 samples per shape), which is what ``match_collection`` runs after its pairwise matches.

pyFM (``--pyfm-groups``, if ``pyFM`` is installed): its pairwise maps with the settings of
``benchmarks/classical.py`` (WKS 100 energies every 5th, K = 20, ZoomOut 20 → 100 by 5), on meshes
processed once, then its own functional map network ``pyFM.FMN.FMN`` with its Consistent ZoomOut
(``zoomout_refine(nit=16, step=5, subsample=1000, isometric=True, weight_type="icsm", M_init=20,
cclb_ratio=0.9)``: the same sizes), whose point maps are ``fmn.p2p``.

Errors: mean exact geodesic error on the target / √area × 100 of each ordered pair (all 5000
ground-truth points, or ``--rows`` of them drawn once), then the mean and median over pairs.
Cycle errors: ``torchfmap.fmap.network.cycle_consistency_error`` of the functional maps (relative,
over all triangles) and ``pointmap_cycle_error`` of the point maps (× 100, on unit-area shapes).
Maps and errors are kept under ``--out`` so an interrupted run resumes.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _results import FAUST_R, existing_data, load_results

import torchfmap as tfm
from torchfmap.collection import CZO_DEFAULTS, synchronize
from torchfmap.data import read_vts
from torchfmap.eval import GeodesicDistances, evaluate_pairs
from torchfmap.fmap.network import cycle_consistency_error, pointmap_cycle_error
from torchfmap.prepared import prepare


def parse_groups(text: str) -> list[list[int]]:
    """``"0-9,80-89"`` → ``[[0..9], [80..89]]`` (inclusive ranges)."""
    out = []
    for part in filter(None, text.split(",")):
        lo, _, hi = part.partition("-")
        out.append(list(range(int(lo), int(hi or lo) + 1)))
    return out


def group_label(g: list[int]) -> str:
    return f"{g[0]:03d}-{g[-1]:03d}"


def pyfm_maps(meshes, pairs):
    """pyFM pairwise: ``{(a, b): (p2p a → b [n_a], FM_12 [k_a, k_b] = functions on b to a, seconds)}``."""
    from pyFM.functional import FunctionalMapping

    out = {}
    for a, b in pairs:
        t = time.perf_counter()
        fm = FunctionalMapping(meshes[b], meshes[a])  # mesh1 = target, mesh2 = source: p2p_21 is a → b
        fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100, verbose=False)
        fm.fit(K=(20, 20), w_descr=1e0, w_lap=1e-2, w_dcomm=1e-1, w_orient=0.0, verbose=False)
        FM = fm.zoomout_refine(nit=16, step=5, verbose=False)
        out[(a, b)] = (fm.get_p2p(FM=FM, n_jobs=1), np.asarray(FM), time.perf_counter() - t)
    return out


def pyfm_network(meshes, fmaps_t2s, n):
    """pyFM's FMN + Consistent ZoomOut: ``({(a, b): p2p a → b}, {(a, b): FM b → a}, seconds)``; the
    functional maps are those of its final latent basis (CCLB), ``Y_a Y_b⁺``."""
    from pyFM.FMN import FMN

    t = time.perf_counter()
    fmn = FMN(meshes, maps_dict={(b, a): C for (a, b), C in fmaps_t2s.items()})
    fmn.zoomout_refine(nit=16, step=5, subsample=1000, isometric=True, weight_type="icsm", M_init=20,
                       cclb_ratio=0.9, n_jobs=1, verbose=False)
    # zoomout_refine leaves maps of the final size and drops its point maps: one more latent basis
    # at that size (as each of its iterations does) gives the final point maps and consistent maps.
    fmn.set_isometries(M=fmn.M)
    fmn.set_weights(weight_type="icsm")
    fmn.compute_W(M=fmn.M)
    fmn.compute_CLB()
    fmn.compute_CCLB(int(0.9 * fmn.M), verbose=False)
    fmn.compute_p2p(complete=True, n_jobs=1)
    sec = time.perf_counter() - t
    Y = [np.asarray(fmn.CCLB[i]) for i in range(n)]
    return ({(a, b): np.asarray(fmn.p2p[(b, a)]) for a in range(n) for b in range(n) if a != b},
            {(a, b): Y[a] @ np.linalg.pinv(Y[b]) for a in range(n) for b in range(n) if a != b}, sec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(FAUST_R))
    ap.add_argument("--groups", default="0-9,80-89,0-5", help="comma-separated inclusive ranges of scan indices")
    ap.add_argument("--models", default="classical,pretrained", help="torchfmap pairwise maps: classical, pretrained")
    ap.add_argument("--pyfm-groups", default="0-5", help="groups also run through pyFM (empty: none)")
    ap.add_argument("--rows", type=int, default=0, help="ground-truth points evaluated per pair (0: all)")
    ap.add_argument("--out", default="runs/bench/collection")
    args = ap.parse_args()
    data = existing_data(args.data)
    if data is None:
        return 2
    out = Path(args.out)
    (out / "maps").mkdir(parents=True, exist_ok=True)
    groups = parse_groups(args.groups)
    models = [m for m in args.models.split(",") if m]
    pyfm_groups = [group_label(g) for g in parse_groups(args.pyfm_groups)]
    if pyfm_groups:
        try:
            import pyFM  # noqa: F401
        except ImportError:
            print("pyFM is not installed: its rows are left out", file=sys.stderr)
            pyfm_groups = []

    names = {i: f"tr_reg_{i:03d}" for g in groups for i in g}
    prepared = {i: prepare(data / "off" / f"{names[i]}.off") for i in names}
    corr = {i: read_vts(data / "corres" / f"{names[i]}.vts", prepared[i].n_original) for i in names}
    n_rows = len(next(iter(corr.values())))
    rows = (np.arange(n_rows) if args.rows <= 0 else
            np.sort(np.random.default_rng(0).choice(n_rows, min(args.rows, n_rows), replace=False)))
    unit = {i: torch.as_tensor(prepared[i].verts) for i in names}

    maps: dict[tuple, np.ndarray] = {}  # (method, group, a, b) -> p2p a → b (as loaded)
    summary: dict[tuple, dict] = {}  # (method, group) -> cycle errors and seconds

    def stored(path: Path, make):
        if path.exists():
            z = np.load(path, allow_pickle=False)
            return {k: z[k] for k in z.files}
        got = make()
        np.savez(path, **got)
        return got

    for g in groups:
        lab, n = group_label(g), len(g)
        pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
        shapes = [prepared[i] for i in g]
        for model in models:
            def pairwise_one(a, b, model=model, shapes=shapes):
                t = time.perf_counter()
                r = tfm.match(shapes[a], shapes[b], None if model == "classical" else model)
                return {"p2p": r.p2p_s2t, "C": np.asarray(r.fmap_t2s, dtype=np.float64), "sec": time.perf_counter() - t}

            pw = {(a, b): stored(out / "maps" / f"{model}_{names[g[a]]}__{names[g[b]]}.npz",
                                 lambda a=a, b=b: pairwise_one(a, b)) for a, b in pairs}
            print(f"{lab} {model}: {len(pw)} pairwise maps", flush=True)

            def sync(pw=pw, shapes=shapes, pairs=pairs):
                t = time.perf_counter()
                res = synchronize(shapes, {(shapes[a].name, shapes[b].name): torch.as_tensor(v["C"])
                                           for (a, b), v in pw.items()},
                                  pairwise={(shapes[a].name, shapes[b].name): v["p2p"] for (a, b), v in pw.items()},
                                  **CZO_DEFAULTS)
                got = {f"{a}__{b}": res.maps[(shapes[a].name, shapes[b].name)] for a, b in pairs}
                got.update(sec=time.perf_counter() - t, cyc_before=res.cycle_error["before"],
                           cyc_after=res.cycle_error["after"], pcyc_before=res.pointmap_cycle_error["before"],
                           pcyc_after=res.pointmap_cycle_error["after"])
                return got

            cz = stored(out / "maps" / f"{model}_czo_{lab}.npz", sync)
            for a, b in pairs:
                maps[(model, lab, g[a], g[b])] = pw[(a, b)]["p2p"]
                maps[(model + "+czo", lab, g[a], g[b])] = cz[f"{a}__{b}"]
            summary[(model, lab)] = {"cyc": float(cz["cyc_before"]), "pcyc": float(cz["pcyc_before"]),
                                     "sec": float(sum(float(v["sec"]) for v in pw.values()))}
            summary[(model + "+czo", lab)] = {"cyc": float(cz["cyc_after"]), "pcyc": float(cz["pcyc_after"]),
                                              "sec": float(cz["sec"])}
            print(f"{lab} {model}: Consistent ZoomOut {float(cz['sec']):.1f} s, cycle error "
                  f"{float(cz['cyc_before']):.3g} -> {float(cz['cyc_after']):.3g}", flush=True)
        if lab in pyfm_groups:
            from pyFM.mesh import TriMesh

            meshes = []
            for s in shapes:
                m = TriMesh(s.original.verts, s.original.faces, area_normalize=True, center=True)
                # 128: FunctionalMapping.preprocess processes to max(k_process, k_descr = 128) and
                # would otherwise solve its copies again, in bases whose signs the network's lack.
                m.process(k=128, intrinsic=False, verbose=False)
                meshes.append(m)

            def pyfm_pairwise(meshes=meshes, pairs=pairs):
                got = pyfm_maps(meshes, pairs)
                flat = {f"p2p_{a}__{b}": v[0] for (a, b), v in got.items()}
                flat.update({f"C_{a}__{b}": v[1] for (a, b), v in got.items()})
                flat["sec"] = sum(v[2] for v in got.values())
                return flat

            pw = stored(out / "maps" / f"pyfm_{lab}.npz", pyfm_pairwise)

            def pyfm_sync(pw=pw, meshes=meshes, n=n, pairs=pairs):
                p2p, fm, sec = pyfm_network(meshes, {(a, b): pw[f"C_{a}__{b}"] for a, b in pairs}, n)
                got = {f"p2p_{a}__{b}": p2p[(a, b)] for a, b in pairs}
                got.update({f"C_{a}__{b}": fm[(a, b)] for a, b in pairs})
                got["sec"] = sec
                return got

            cz = stored(out / "maps" / f"pyfm_czo_{lab}.npz", pyfm_sync)
            for method, z in (("pyFM", pw), ("pyFM+FMN", cz)):
                net = {(b, a): torch.as_tensor(z[f"C_{a}__{b}"]) for a, b in pairs}
                pts = {(b, a): torch.as_tensor(z[f"p2p_{a}__{b}"]) for a, b in pairs}
                for a, b in pairs:
                    maps[(method, lab, g[a], g[b])] = z[f"p2p_{a}__{b}"]
                summary[(method, lab)] = {"cyc": cycle_consistency_error(net, 100),
                                          "pcyc": pointmap_cycle_error(pts, [unit[i] for i in g]),
                                          "sec": float(z["sec"])}
            print(f"{lab} pyFM: pairwise {float(pw['sec']):.1f} s, FMN {float(cz['sec']):.1f} s", flush=True)

    # Errors, grouped by target so that each target's geodesics are shared by all its maps.
    tag = "all" if args.rows <= 0 else f"rows{args.rows}"
    done = load_results(out / f"errors_{tag}.jsonl", lambda r: (r["method"], r["group"], r["source"], r["target"]))
    with open(out / f"errors_{tag}.jsonl", "a") as log:
        for b in sorted(names):
            todo = [k for k in maps if k[3] == b and k not in done]
            if not todo:
                continue
            t = time.perf_counter()
            geo = GeodesicDistances(prepared[b].original)
            errs = evaluate_pairs({b: (prepared[b].original, geo)},
                                  [(b, maps[k], corr[k[2]][rows], corr[b][rows]) for k in todo])
            for k, e in zip(todo, errs):
                done[k] = r = {"method": k[0], "group": k[1], "source": k[2], "target": k[3],
                               "error": 100 * float(e.mean())}
                log.write(json.dumps(r) + "\n")
            log.flush()
            print(f"  errors onto {names[b]}: {len(todo)} maps, {time.perf_counter() - t:.0f} s", flush=True)

    print(f"\nFAUST_r, every ordered pair of each group; mean exact geodesic error / sqrt(area) x 100 over "
          f"{'all' if args.rows <= 0 else args.rows} ground-truth points per pair\n")
    print("| shapes | pairs | method | mean | median | fmap cycle error | point-map cycle error ×100 | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for (method, lab), s in summary.items():
        e = np.array([r["error"] for k, r in done.items() if k[0] == method and k[1] == lab])
        print(f"| {lab} | {len(e)} | {method} | {e.mean():.2f} | {np.median(e):.2f} | {s['cyc']:.2e} | "
              f"{100 * s['pcyc']:.2f} | {s['sec']:.1f} |")
    print("\nseconds: all pairwise matches of the group (pairwise rows), the synchronisation alone (+czo, +FMN rows)")
    for (method, lab), s in summary.items():
        if method.endswith("+czo"):
            e0 = np.array([r["error"] for k, r in done.items() if k[0] == method[:-4] and k[1] == lab])
            e1 = np.array([r["error"] for k, r in done.items() if k[0] == method and k[1] == lab])
            ok = e1.mean() <= e0.mean() and e1.mean() <= 3.0
            print(f"target {lab} {method}: mean {e1.mean():.2f} <= pairwise {e0.mean():.2f} and <= 3.0: "
                  f"{'met' if ok else 'NOT met'}; cycle error {s['cyc']:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
