"""The shipped FAUST_r model loads and maps a held-out FAUST_r pair (when the data is present)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import torchfmap as tfm
from torchfmap.eval import evaluate_pairs
from torchfmap.learned import PRETRAINED_DIR, load_model, zoomout_size
from torchfmap.matching import match_with_model

pytestmark = pytest.mark.skipif(
    not all((PRETRAINED_DIR / f).exists() for f in ("faust_r.ckpt", "faust_r_xyz.ckpt")), reason="no shipped models in this build"
)


def test_pretrained_maps_a_test_pair(faust_dir: Path):
    a, b = "tr_reg_080", "tr_reg_081"  # test shapes: never seen in training (000-079)
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    model = load_model("pretrained")
    res = match_with_model(sa, sb, model, k_final="auto", step=5)
    assert res.p2p_s2t.shape == (sa.n_verts,) and res.p2p_s2t.min() >= 0 and res.p2p_s2t.max() < sb.n_verts
    err = evaluate_pairs({0: (sb, None)}, [(0, res.p2p_s2t, ca, cb)])[0].mean()
    assert err < 0.03  # measured 1.06 (×100) for this pair with the shipped hybrid model (k = 128, ZoomOut to 200)


def test_classical_check_rescues_a_failed_pair(faust_dir: Path):
    """098 -> 080: the shipped xyz network maps it badly (error 27.7 with ZoomOut, measured), the
    classical pipeline well (1.4): the check must end with a good map."""
    a, b = "tr_reg_098", "tr_reg_080"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    res = match_with_model(sa, sb, "faust_r_xyz", k_final=100, step=5, with_classical=True)
    assert set(res.scores) == {"model", "classical"}
    err = evaluate_pairs({0: (sb, None)}, [(0, res.p2p_s2t, ca, cb)])[0].mean()
    # Whichever the check keeps must be a good map: the model's own map here is not.
    assert err < 0.05, (res.method, res.scores, err)
    assert res.method == ("classical" if res.scores["classical"] < res.scores["model"] else "model")


def test_rotation_search_rescues_a_pose_the_network_misreads(faust_dir: Path):
    """081 -> 088: the shipped xyz network maps it badly as given (28.5 with ZoomOut, measured); with
    088 turned about the up axis, well (1.2). The search must find such an orientation by itself."""
    a, b = "tr_reg_081", "tr_reg_088"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    plain = match_with_model(sa, sb, "faust_r_xyz", k_final=100, step=5)
    searched = match_with_model(sa, sb, "faust_r_xyz", k_final=100, step=5, rotations=8)
    e_plain, e_search = (evaluate_pairs({0: (sb, None)}, [(0, r.p2p_s2t, ca, cb)])[0].mean() for r in (plain, searched))
    assert e_plain > 0.1 and e_search < 0.03, (e_plain, e_search)
    with pytest.raises(ValueError, match="rotations > 1 needs ZoomOut"):
        match_with_model(sa, sb, "faust_r_xyz", rotations=8, refine="none")


def test_pretrained_is_rotation_invariant(faust_dir: Path):
    """The recommended model reads WKS, so an arbitrary rigid motion of the input changes nothing
    (measured: 1.42 as given and turned, ×100; the xyz model's error on this pose-8 pair ranges
    from 1.6 to 54 with the input's rotation)."""
    from scipy.spatial.transform import Rotation

    a, b = "tr_reg_098", "tr_reg_080"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    R = Rotation.from_euler("xyz", [40, 110, -65], degrees=True).as_matrix()
    turned = tfm.Shape(sa.verts @ R.T + np.array([0.3, -1.0, 2.0]), sa.faces, name=a + "_turned")
    errs = []
    for src in (sa, turned):
        res = match_with_model(src, sb, "pretrained", refine="none")
        errs.append(evaluate_pairs({0: (sb, None)}, [(0, res.p2p_s2t, ca, cb)])[0].mean())
    assert errs[0] < 0.05, errs
    assert abs(errs[1] - errs[0]) < 0.002, errs


def test_feature_refinement_improves_the_networks_map(faust_dir: Path):
    """refine="features" (the network's features beside the spectral coordinates) lowers the
    network's error on a test pair, from a fresh prepared pair, on the frozen and the torch
    path alike (measured ×100 for the hybrid model: 1.55 alone, 1.49 refined, on both; the
    Laplacian-only faust_r gave 1.76 and 1.60)."""
    a, b = "tr_reg_081", "tr_reg_098"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    err = {}
    for how in ("none", "features"):
        for model in ("pretrained", load_model("pretrained")):
            res = match_with_model(sa, sb, model, refine=how)
            err[how, isinstance(model, str)] = evaluate_pairs({0: (sb, None)}, [(0, res.p2p_s2t, ca, cb)])[0].mean()
    for frozen in (True, False):
        assert err["features", frozen] < err["none", frozen] - 0.0003, err  # by 0.03 (×100) at least
    assert abs(err["features", True] - err["features", False]) < 5e-4, err


def test_zoomout_size_grows_from_the_model():
    assert [zoomout_size(k) for k in (20, 50, 80, 128, 300)] == [100, 100, 160, 200, 200]


def test_zoomout_must_grow_the_networks_map(faust_dir: Path):
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in ("tr_reg_080", "tr_reg_081"))
    k = int(load_model("pretrained").config["k"])
    with pytest.raises(ValueError, match=f"would not grow the network's map of size k={k}"):
        match_with_model(sa, sb, "pretrained", k_final=k)


def test_prealign_rescues_a_turned_target(faust_dir: Path):
    """080 -> 085 with 085 turned by a random rotation: the xyz network reads the turned pose as
    another (60.2 measured); with prealign one of the ICP fits turns it back (1.19 measured)."""
    from torchfmap.features import random_rotation

    a, b = "tr_reg_080", "tr_reg_085"
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    import torch

    R = random_rotation("so3", generator=torch.Generator().manual_seed(1)).numpy()
    turned = tfm.Shape(sb.verts @ R.T, sb.faces, name=b + "_turned")
    plain = match_with_model(sa, turned, "faust_r_xyz")
    aligned = match_with_model(sa, turned, "faust_r_xyz", prealign=True)
    e_plain, e_aligned = (evaluate_pairs({0: (turned, None)}, [(0, r.p2p_s2t, ca, cb)])[0].mean()
                          for r in (plain, aligned))
    assert e_plain > 0.2 and e_aligned < 0.03, (e_plain, e_aligned)
    with pytest.raises(ValueError, match="prealign applies to models that read coordinates"):
        match_with_model(sa, turned, "pretrained", prealign=True)
    with pytest.raises(ValueError, match="prealign needs ZoomOut"):
        match_with_model(sa, turned, "faust_r_xyz", prealign=True, refine="none")


def _point_cloud_error(faust_dir: Path, model: str = "pretrained", pair: tuple[str, str] = ("tr_reg_082", "tr_reg_090"),
                       **options) -> tuple[float, object]:
    """``pair`` as face-less point clouds matched with ``model`` and ``options``: (mean exact error
    ÷ √area on the meshes the points are the vertices of, result)."""
    import warnings

    from torchfmap.shape import ShapeWarning

    a, b = pair
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in (a, b))
    pa, pb = tfm.Shape(sa.verts, None, name=f"{a}_pc"), tfm.Shape(sb.verts, None, name=f"{b}_pc")
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in (a, b))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ShapeWarning)  # one duplicate point merged
        warnings.filterwarnings("ignore", message="two point clouds with the mesh-trained model")
        res = match_with_model(pa, pb, model, **options)
    return evaluate_pairs({0: (sb, None)}, [(0, res.p2p_s2t, ca, cb)])[0].mean(), res


def test_point_clouds_get_the_trilateration(faust_dir: Path):
    """082 -> 090 as face-less point clouds with the mesh-trained model: its map after ZoomOut
    competes with the same map trilaterated and zoomed out again, and the lower ``‖CᵀC − I‖`` is
    kept. The two score within 3 % of each other here, so which one wins turns on the last digits of
    the point clouds' operators and on the model. With the hybrid model (its Laplacian map alone
    between clouds) the trilaterated one wins (scores 0.260 and 0.266, 2.61 against 10.58 for the
    network's map alone, measured); with the earlier Laplacian-only model the other one did (10.2,
    against 13.7). The check is the competition, not the toss."""
    err, res = _point_cloud_error(faust_dir)
    assert "geodesic" in res.timings and set(res.scores) == {"model", "model+geodesic"}
    alone, _ = _point_cloud_error(faust_dir, refine="none")
    assert err < alone, (err, alone)


def test_adaptation_on_a_point_cloud_pair_keeps_the_repaired_map(faust_dir: Path):
    """082 -> 090 as face-less point clouds: 30 steps of test-time adaptation, stopped and chosen
    without ground truth. Without adaptation the kept map measures 2.61 (exact; see the test
    above); the adapted map, which goes through trilateration before it competes, 2.32 (both
    measured with the hybrid model; 10.2 and 2.23 with the earlier Laplacian-only one). When only
    the network map was trilaterated, the adapted one, kept untouched, could land at 17.7 (a fresh
    cache): adaptation must not undo the repair."""
    e_plain, _ = _point_cloud_error(faust_dir)
    e_adapted, adapted = _point_cloud_error(faust_dir, finetune_steps=30)
    if "adapted" in adapted.scores:  # adaptation gave a candidate: the kept one has the lowest score
        assert (adapted.method == "adapted") == min(adapted.scores, key=adapted.scores.get).startswith("adapted")
    assert e_adapted < e_plain + 0.005, (e_plain, e_adapted)


@pytest.mark.skipif(not (PRETRAINED_DIR / "faust_r_pointcloud.ckpt").exists(), reason="no shipped point-cloud model")
def test_point_cloud_model_matches_the_pair_the_mesh_model_fails(faust_dir: Path):
    """094 -> 097 as face-less point clouds: the mesh-trained model's map is 19.1 (measured, exact,
    on the meshes) with or without trilateration; the model trained on point clouds 2.57 (2.65 before
    its distillation from the hybrid model, 2.92 before the first one, from faust_r), from its own
    map refined with its features, which is not trilaterated (its checkpoint says it was trained on
    point clouds). Two point clouds with the mesh-trained model are pointed to it."""
    import warnings

    err, res = _point_cloud_error(faust_dir, "pretrained_pointcloud", ("tr_reg_094", "tr_reg_097"))
    assert err < 0.05, err
    assert res.method == "model" and res.scores == {}  # one candidate: no trilaterated competitor
    pa = tfm.Shape(tfm.load_shape(faust_dir / "off" / "tr_reg_094.off").verts[::5], None)
    with pytest.warns(UserWarning, match="'pretrained_pointcloud' was trained on point clouds"):
        match_with_model(pa, pa, "pretrained", refine="none")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        match_with_model(pa, pa, "pretrained_pointcloud", refine="none")


@pytest.mark.skipif(not (PRETRAINED_DIR / "faust_r_pointcloud.ckpt").exists(), reason="no shipped point-cloud model")
def test_a_model_reading_cut_contacts_is_refined_uncut(faust_dir: Path):
    """A model whose config says it reads Laplacians with their contacts cut (here the shipped
    point-cloud model, flipped) gets its map refined by ZoomOut in the uncut bases: the kept point
    map is the one the returned ``C`` gives in those bases, not in the cut ones."""
    from torchfmap import classical as cl
    from torchfmap.prepared import PreparedShape

    net = load_model("pretrained_pointcloud")
    net.config["cloud_contacts"] = True
    pair = ("tr_reg_092", "tr_reg_082")
    source, target = (tfm.Shape(tfm.load_shape(faust_dir / "off" / f"{n}.off").verts, None) for n in pair)
    res = tfm.match(source, target, model=net)
    k = res.fmap_t2s.shape[0]
    agreement = []
    for contacts in (False, True):
        X, Y = (PreparedShape(s, cloud_neighbors=10, cloud_contacts=contacts) for s in (target, source))
        p2p = cl.adjoint_pointmap(res.fmap_t2s, X.basis_arrays(k)[1], Y.basis_arrays(k)[1])
        agreement.append(np.mean(X.from_core[p2p[Y.to_core]] == res.p2p_s2t))
    assert agreement[0] > 0.99 and agreement[1] < 0.5, agreement


@pytest.mark.skipif(not (PRETRAINED_DIR / "faust_r_partial.ckpt").exists(), reason="no shipped partial model in this build")
def test_pretrained_partial_from_the_command_line(faust_dir: Path, tmp_path: Path, capsys):
    """``torchfmap match PART FULL --partial --model pretrained_partial``: 081 holed by the partial
    benchmark (3-6 holes, 21 % of the area removed) onto 082: measured 2.17 (×100, exact, 300
    points), kept from the model's match of the part with its holes filled (the classical partial
    path gives 2.36 there through its own filled candidate; with a single solve size it gave 41.65,
    as the single-size classical pipeline does on the whole 081 -> 082)."""
    from torchfmap.cli import main
    from torchfmap.data.partial import part_ground_truth, random_part

    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in ("tr_reg_081", "tr_reg_082"))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in ("tr_reg_081", "tr_reg_082"))
    part = random_part(sa, "holes", seed=2812)
    tfm.save_shape(part.shape, tmp_path / "part.off")
    out = tmp_path / "map.txt"
    assert main(["match", str(tmp_path / "part.off"), str(faust_dir / "off" / "tr_reg_082.off"), "-o", str(out),
                 "--partial", "--model", "pretrained_partial"]) == 0
    assert "filled-model" in capsys.readouterr().out  # the candidates are listed with their scores
    p2p = np.loadtxt(out, dtype=np.int64)
    assert p2p.shape == (part.shape.n_verts,)
    rows = part_ground_truth(ca, part.kept, sa.n_verts)
    keep = rows >= 0
    err = evaluate_pairs({0: (sb, None)}, [(0, p2p, rows[keep], cb[keep])])[0].mean()
    assert err < 0.04, err


def test_pretrained_partial_cut_the_distortion_alone_gets_wrong(faust_dir: Path, tmp_path: Path, monkeypatch):
    """082 cut as the partial benchmark cuts it (at 083's area, 28 % removed) onto 083, from the
    command line with an empty cache: the WKS candidate that distorts geodesics least is a wrong map
    (37.2 ×100, kept by the distortion alone, with or without the model); weighted by its
    disagreement with the network's features, the kept map measures 1.96 (exact, 300 points)."""
    from torchfmap.cli import main
    from torchfmap.data.partial import part_ground_truth, random_part

    monkeypatch.setenv("TORCHFMAP_CACHE", str(tmp_path / "cache"))
    sa, sb = (tfm.load_shape(faust_dir / "off" / f"{n}.off") for n in ("tr_reg_082", "tr_reg_083"))
    ca, cb = (np.loadtxt(faust_dir / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in ("tr_reg_082", "tr_reg_083"))
    sa = sa.scaled_to_area(sb.area())
    part = random_part(sa, "cut", seed=4823)
    tfm.save_shape(part.shape, tmp_path / "part.off")
    out = tmp_path / "map.txt"
    assert main(["match", str(tmp_path / "part.off"), str(faust_dir / "off" / "tr_reg_083.off"), "-o", str(out),
                 "--partial", "--model", "pretrained_partial"]) == 0
    p2p = np.loadtxt(out, dtype=np.int64)
    rows = part_ground_truth(ca, part.kept, sa.n_verts)
    keep = rows >= 0
    err = evaluate_pairs({0: (sb, None)}, [(0, p2p, rows[keep], cb[keep])])[0].mean()
    assert err < 0.04, err


@pytest.mark.skipif(not (PRETRAINED_DIR / "faust_r_pointcloud.ckpt").exists(), reason="no shipped point-cloud model")
def test_point_cloud_model_reads_unevenly_spread_points(faust_dir: Path):
    """082 -> 080 as the vertices of their decimated meshes (half the faces, points denser where the
    surface curves), face-less: 1.81 (exact, on the decimated target mesh, ground truth by nearest
    vertex; 1.84 before the distillation from the hybrid model), where the point-cloud model trained
    on evenly spread clouds only gave 20.4 (measured)."""
    from torchfmap.data import remesh_with_correspondence

    meshes, gts = zip(*(remesh_with_correspondence(tfm.load_shape(faust_dir / "off" / f"{name}.off"),
                                                   np.loadtxt(faust_dir / "corres" / f"{name}.vts", dtype=np.int64) - 1,
                                                   "decimate")
                        for name in ("tr_reg_082", "tr_reg_080")))
    res = tfm.match(tfm.Shape(meshes[0].verts, None), tfm.Shape(meshes[1].verts, None), model="pretrained_pointcloud",
                    cache=False)
    err = evaluate_pairs({0: (meshes[1], None)}, [(0, res.p2p_s2t, gts[0], gts[1])])[0].mean()
    assert err < 0.04, err
