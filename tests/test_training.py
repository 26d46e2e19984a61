"""Training: data module, Lightning module, train.py (smoke, checkpoint reload, resume, CPU DDP)
and matching with a model. Everything runs on tiny synthetic shapes (configs/smoke.yaml)."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from torchfmap.features import random_rotation
from torchfmap.training.datamodule import PairDataModule, collate_pair
from torchfmap.training.module import FMapModule
from torchfmap.training.run import apply_overrides, build_parser, fit, load_config

warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")

pytestmark = pytest.mark.filterwarnings("ignore:.*resuming from a checkpoint that ended before the epoch ended.*")

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "smoke.yaml"


def smoke_config(*overrides: str) -> dict:
    return apply_overrides(load_config(SMOKE), list(overrides))


def logged(summary: dict, key: str = "train/loss") -> list[tuple[int, float]]:
    with open(Path(summary["log_dir"]) / "metrics.csv") as fh:
        return [(int(r["step"]), float(r[key])) for r in csv.DictReader(fh) if r.get(key)]


def smoke_datamodule(**kw) -> PairDataModule:
    cfg = load_config(SMOKE)["data"]
    cfg.update(kw)
    return PairDataModule(**cfg)


def test_repeated_set_options_all_apply():
    """``--set a=1 --set b=2`` keeps both (a repeated option once replaced the earlier ones silently)."""
    args = build_parser(SMOKE).parse_args(["--set", "init=pretrained", "--set", "model.lr=3e-4", "trainer.max_steps=5"])
    cfg = apply_overrides(load_config(SMOKE), args.set)
    assert cfg["init"] == "pretrained" and cfg["model"]["lr"] == 3e-4 and cfg["trainer"]["max_steps"] == 5


# ------------------------------------------------------------------------------------ data module
def test_datamodule_items_and_cache(tmp_cache):
    dm = smoke_datamodule()
    dm.prepare_data()
    prepared = sorted(p.name for p in tmp_cache.glob("*.npz"))
    # each of the 6 shapes: its basis and its gradient operators, one entry each
    assert sum(n.endswith("-basis-lumped.npz") for n in prepared) == 6
    assert sum("-gradops-" in n for n in prepared) == 6
    dm.prepare_data()  # resuming: nothing recomputed, nothing new
    assert sorted(p.name for p in tmp_cache.glob("*.npz")) == prepared
    dm.setup("fit")
    assert len(dm.train_names) == 4 and len(dm.val_pairs) == 2
    assert not set(dm.train_names) & set(dm.val_names)
    rec = dm.store[dm.train_names[0]]
    area = torch.as_tensor(rec["mass"], dtype=torch.float64).sum()
    assert abs(float(area) - 1.0) < 1e-3  # unit area
    assert float(rec["verts"].double().mul(rec["mass"].double()[:, None]).sum(0).norm()) < 1e-3  # centred
    batch = collate_pair([dm.train_dataset()[0]])
    x = batch["x"]
    assert x["feat"].shape == (1, x["verts"].shape[1], 3)
    assert x["evecs"].shape[0] == 1 and x["mass"].shape[0] == 1
    assert x["gradX"].layout == torch.sparse_csr and x["gradX"] is rec["gradX"]  # passed through untouched
    v = next(iter(dm.val_dataloader()))
    assert v["y"]["corr"].shape == v["x"]["corr"].shape and v["x"]["corr"].shape[0] <= 200


def test_discretizations_add_remeshed_and_point_cloud_training_shapes(tmp_cache):
    """Each training shape also comes decimated and as a point cloud (the robust Laplacian);
    validation stays on the meshes as given, and a training step runs on a point-cloud pair."""
    dm = smoke_datamodule(discretizations=["decimate", "pointcloud"])
    dm.prepare_data()
    dm.setup("fit")
    originals = [n for n in dm.train_names if "~" not in n]
    assert len(originals) == 4 and len(dm.train_names) == 12
    assert not any("~" in n for n in dm.val_names)
    dec, cloud = dm.store[f"{originals[0]}~decimate"], dm.store[f"{originals[0]}~pointcloud"]
    full = dm.store[originals[0]]
    assert dec["verts"].shape[0] < 0.8 * full["verts"].shape[0] and dec["faces"] is not None
    assert cloud["faces"] is None and cloud["verts"].shape[0] <= full["verts"].shape[0]
    assert abs(float(cloud["mass"].double().sum()) - 1.0) < 0.1  # normalised (by its own area estimate, within 4 %)
    pair = next(i for i, (a, b) in enumerate(dm.train_dataset().pairs) if a.endswith("~pointcloud"))
    m = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8)
    loss, _ = m.compute_loss(collate_pair([dm.train_dataset()[pair]]))
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="unknown discretization"):
        smoke_datamodule(discretizations=["voxels"])



def test_shapes_as_point_clouds_trains_and_validates_on_point_clouds(tmp_cache):
    """data.shapes_as: every shape, training and validation, is its face-less point cloud; the
    ground truth still indexes the same vertices, and a validation step measures an error."""
    dm = smoke_datamodule(shapes_as="pointcloud")
    dm.prepare_data()
    dm.setup("fit")
    assert not any("~" in n for n in dm.train_names)
    assert all(dm.store[n]["faces"] is None for n in dm.train_names + dm.val_names)
    m = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8)
    loss, _ = m.compute_loss(collate_pair([dm.train_dataset()[0]]))
    assert torch.isfinite(loss)
    batch = next(iter(dm.val_dataloader()))
    err = m._geodesics_of(batch["x"]).lookup(int(batch["x"]["corr"][0]), np.array([0, 1]))
    assert np.all(np.isfinite(err)) and err.max() > 0
    with pytest.raises(ValueError, match="only 'pointcloud'"):
        smoke_datamodule(shapes_as="decimate")
    with pytest.raises(ValueError, match="combines only with point-cloud discretizations"):
        smoke_datamodule(shapes_as="pointcloud", discretizations=["decimate"])


def test_point_clouds_also_train_on_their_decimated_meshes_vertices(tmp_cache):
    """``shapes_as: pointcloud`` with ``discretizations: [decimate+pointcloud]``: beside each
    training cloud, the vertices of its decimated mesh as a cloud (fewer, unevenly spread points);
    every shape is a cloud and validation stays on the clouds as given."""
    dm = smoke_datamodule(shapes_as="pointcloud", discretizations=["decimate+pointcloud"])
    dm.prepare_data()
    dm.setup("fit")
    originals = [n for n in dm.train_names if "~" not in n]
    assert len(dm.train_names) == 2 * len(originals) and not any("~" in n for n in dm.val_names)
    assert all(dm.store[n]["faces"] is None for n in dm.train_names + dm.val_names)
    full, dec = dm.store[originals[0]], dm.store[f"{originals[0]}~decimate+pointcloud"]
    assert dec["verts"].shape[0] < 0.8 * full["verts"].shape[0]
    m = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8)
    pair = next(i for i, (a, b) in enumerate(dm.train_dataset().pairs) if a.endswith("~decimate+pointcloud"))
    loss, _ = m.compute_loss(collate_pair([dm.train_dataset()[pair]]))
    assert torch.isfinite(loss)


def test_checkpoints_say_what_the_model_was_trained_on(tmp_cache, tmp_path):
    """``shapes`` in a checkpoint: a point-cloud run's model is not trilaterated between point
    clouds by the matcher (:func:`torchfmap.match`); a mesh run's is. ``cloud_neighbors``: the
    point-cloud Laplacian the run trained on, which the matcher then prepares point clouds with;
    ``cloud_contacts`` likewise."""
    from torchfmap.frozen import load_frozen
    from torchfmap.learned import load_model

    run = fit(smoke_config("trainer.max_steps=2", "data.shapes_as=pointcloud", "data.cloud_neighbors=12",
                           "data.cloud_contacts=true"), out=tmp_path / "pc", quiet=True)
    assert load_model(run["last_ckpt"]).config["shapes"] == "pointcloud"
    assert load_model(run["last_ckpt"]).config["cloud_neighbors"] == 12
    assert load_frozen(run["last_ckpt"]).config["cloud_neighbors"] == 12
    assert load_model(run["last_ckpt"]).config["cloud_contacts"] is True
    assert load_frozen(run["last_ckpt"]).config["cloud_contacts"] is True
    assert load_frozen("pretrained").config["cloud_contacts"] is False  # older checkpoints: off
    assert FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8).config["shapes"] == "mesh"
    with pytest.raises(ValueError, match="unknown shapes 'points'"):
        FMapModule(k_eig=24, k=8, shapes="points")


def test_partial_training_pairs_parts_with_full_shapes(tmp_cache):
    """data.partial: each training shape also gives a cut and a holed part, kept at its full
    shape's scale, paired as y with the other full shapes; validation pairs are parts of the
    validation shapes, with ground truth only on the vertices they kept."""
    from torchfmap.training.datamodule import part_file

    dm = smoke_datamodule(partial=["cut", "holes"], input="xyz+wks", n_wks=16)
    dm.prepare_data()
    dm.setup("fit")
    originals = [n for n in dm.train_names if "~" not in n]
    assert len(originals) == 4 and set(dm.parts) == {f"{n}~{k}" for n in originals + dm.val_names for k in ("cut", "holes")}
    name = originals[0]
    cut, full = dm.store[f"{name}~cut"], dm.store[name]
    area = float(cut["mass"].double().sum())
    assert cut["partial"] and not full["partial"]
    assert 0.55 < area < 0.8  # a plane cut removes 25-40 % of the area: the part keeps its fraction
    file, kept = part_file(dm._shape_dataset().files[name], "cut", dm._part_seed(name, 0))
    assert kept.size == cut["verts"].shape[0] and file.exists()
    # The part's WKS input is on its full shape's energy grid: at the highest (most local)
    # energy, values at kept vertices stay near the full shape's.
    top_part, top_full = cut["wks"][:, -1].double(), full["wks"][kept, -1].double()
    assert float((top_part - top_full).abs().median() / top_full.abs().median()) < 0.3
    pairs = dm.train_dataset().pairs
    partial = [(a, b) for a, b in pairs if "~" in b]
    assert len(partial) == 8 * 3 and all("~" not in a and dm.parts[b] != a for a, b in partial)
    assert len(pairs) == 4 * 3 + len(partial)  # the full pairs stay
    assert all("~" in b for _, b in dm.val_pairs) and all("~" not in a for a, _ in dm.val_pairs)
    v = next(iter(dm.val_dataloader()))
    cy = v["y"]["corr"]
    assert (cy < 0).any() and (cy >= 0).any() and int(cy.max()) < v["y"]["verts"].shape[1]

    m = FMapModule(input="xyz+wks", n_wks=16, k_eig=24, width=8, n_blocks=1, out_channels=8, k=8)
    i = pairs.index(partial[0])
    loss, terms = m.compute_loss(collate_pair([dm.train_dataset()[i]]))
    assert torch.isfinite(loss) and set(terms) == {"partial_orth", "couple"}
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    assert np.isfinite(m.validation_step(v, 0))
    with pytest.raises(ValueError, match="unknown part kind"):
        smoke_datamodule(partial=["slices"])


def test_init_starts_from_the_given_weights(tmp_cache, tmp_path):
    """``init``: fine-tuning starts from a checkpoint's weights (its validation error at step 0),
    and a resumed run ignores it."""
    first = fit(smoke_config("trainer.max_steps=10"), out=tmp_path / "a", quiet=True)
    cfg = smoke_config("trainer.max_steps=2", f"init={first['last_ckpt']}", "validate_before=true")
    second = fit(cfg, out=tmp_path / "b", quiet=True)
    assert second["initial_geo_err"] == pytest.approx(first["val_geo_err"], abs=1e-6)
    scratch = fit(smoke_config("trainer.max_steps=2", "validate_before=true"), out=tmp_path / "c", quiet=True)
    assert scratch["initial_geo_err"] != pytest.approx(first["val_geo_err"], abs=1e-3)


def test_random_rotation_is_a_rotation():
    for mode in ("up", "so3"):
        R = random_rotation(mode, up_axis=1)
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=R.dtype), atol=1e-12)
        assert abs(float(torch.det(R)) - 1.0) < 1e-12
    R = random_rotation("up", up_axis=1)
    assert torch.allclose(R[:, 1], torch.tensor([0.0, 1.0, 0.0], dtype=R.dtype))


def test_wks_input_datamodule(tmp_cache):
    dm = smoke_datamodule(input="xyz+wks", n_wks=16)
    dm.prepare_data()
    dm.setup("fit")
    item = dm.train_dataset()[0]
    assert item["x"]["feat"].shape[1] == 3 + 16 and torch.isfinite(item["x"]["feat"]).all()


# ------------------------------------------------------------------------------------------ module
def test_nan_loss_skips_step(tmp_cache, monkeypatch):
    m = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8)
    monkeypatch.setattr(m, "compute_loss", lambda batch: (torch.tensor(float("nan")), {}))
    assert m.training_step({"x": {"name": "a"}, "y": {"name": "b"}}, 0) is None
    assert m.n_skipped == 1


def test_smoke_training_decreases_loss_and_reloads(tmp_cache, tmp_path):
    # Overfit one pair (both directions), no sampling noise: the loss must fall steadily.
    cfg = smoke_config("data.train={start: 0, stop: 2}", "model.n_soft=null", "trainer.max_steps=30")
    out = tmp_path / "run"
    s = fit(cfg, out=out, quiet=True)
    losses = [v for _, v in logged(s)]
    assert len(losses) >= 25 and all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5]), losses
    assert np.isfinite(s["val_geo_err"]) and s["global_step"] == 30
    assert (out / "last.ckpt").exists() and (out / "result.json").exists()
    m = FMapModule.load_from_checkpoint(out / "last.ckpt", map_location="cpu", weights_only=False)
    trained = s["module"].state_dict()
    for k, v in m.state_dict().items():
        assert torch.equal(v, trained[k]), k
    assert m.hparams.k == cfg["model"]["k"] and m.config["k_eig"] == cfg["data"]["k_eig"]


def test_self_refinement_targets_repair_a_noisy_map_and_train(tmp_cache, tmp_path):
    """The self-refinement term's targets are the matcher's feature refinement of the network's
    maps: on a shape matched to itself through a noisy C, with its positions as the features
    (exact for a self-map), the target is nearer the identity; a smoke run logs the term."""
    from torchfmap.fmap import feature_refine

    dm = smoke_datamodule()
    dm.prepare_data()
    dm.setup("fit")
    x = collate_pair([dm.train_dataset()[0]])["x"]
    k, n = 12, x["evecs"].shape[1]
    feat = (x["verts"] - x["verts"].mean(1, keepdim=True)).to(x["evecs"].dtype)
    C0 = torch.eye(k, dtype=feat.dtype) + 0.3 * torch.randn(k, k, generator=torch.Generator().manual_seed(0),
                                                            dtype=feat.dtype)
    net = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=k, w_refine=1.0, n_refine=n)
    C_xy, C_yx = net.refined_fmaps(feat, feat, x, x, C0[None], C0.T[None])
    assert C_xy.shape == (1, k, k) and not C_xy.requires_grad
    eye = torch.eye(k, dtype=feat.dtype)
    # measured: 0.002 against 1.06 for C0 (Frobenius distance to the identity over that of I)
    assert torch.linalg.norm(C_xy[0] - eye) < 0.1 * torch.linalg.norm(C0 - eye)
    ev = x["evecs"][0, :, :k]
    torch.testing.assert_close(C_xy[0], feature_refine(C0, ev, ev, None, feat[0], feat[0])[0])
    s = fit(smoke_config("model.w_refine=1.0", "model.n_refine=200", "trainer.max_steps=6"), out=tmp_path / "run",
            quiet=True)
    refine = [v for _, v in logged(s, "train/refine")]
    assert len(refine) >= 1 and all(np.isfinite(refine)) and min(refine) > 0


def test_teacher_features_guide_the_refinement_term(tmp_cache, tmp_path):
    """``data.teacher``: each training point cloud carries the teacher's features of the mesh its
    points come from (the decimated variant's of the decimated mesh), row for row; with
    ``model.refine_with: teacher`` they, not the network's own, make the refinement term's targets."""
    from torchfmap.checkpoints import checkpoint_path
    from torchfmap.features import network_side
    from torchfmap.fmap import feature_refine
    from torchfmap.prepared import PreparedShape
    from torchfmap.shape import load_shape

    dm = smoke_datamodule(shapes_as="pointcloud", discretizations=["decimate+pointcloud"], teacher="pretrained")
    dm.prepare_data()
    dm.setup("fit")
    teacher = FMapModule.from_checkpoint(checkpoint_path("pretrained"))
    ds = dm._shape_dataset()
    for key in (dm.train_names[0], f"{dm.train_names[0]}~decimate+pointcloud"):
        mesh = PreparedShape(load_shape(dm._teacher_mesh(ds, key)))
        assert mesh.faces is not None
        with torch.no_grad():
            want = teacher.features(network_side(mesh, "wks", 128, 128))[0]
        got = dm.store[key]["teacher"]
        assert got.shape == (dm.store[key]["verts"].shape[0], want.shape[1])
        # the cloud's points are the mesh's vertices: same rows, same features
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert all("teacher" not in dm.store[n] for n in dm.val_names)
    batch = collate_pair([dm.train_dataset()[0]])
    x, y = batch["x"], batch["y"]
    net = FMapModule(k_eig=24, width=8, n_blocks=1, out_channels=8, k=8, w_refine=1.0, n_refine=10_000,
                     refine_with="teacher", refine_weight=3.0)
    fx, fy = net.features(x), net.features(y)
    C_xy, C_yx = net.fmaps(fx, fy, x, y)
    ref = net.refined_fmaps(x["teacher"], y["teacher"], x, y, C_xy, C_yx)[0]
    ev_x, ev_y = x["evecs"][0, :, :8], y["evecs"][0, :, :8]
    tx, ty = x["teacher"][0].to(ev_x.dtype), y["teacher"][0].to(ev_y.dtype)
    torch.testing.assert_close(ref[0], feature_refine(C_xy[0].detach(), ev_x, ev_y, None, tx, ty, weight=3.0)[0])
    _, terms = net.compute_loss(batch)
    assert terms["refine"] > 0
    del batch["x"]["teacher"]
    assert "refine" not in net.compute_loss(batch)[1]  # a pair without the teacher's features skips the term
    s = fit(smoke_config("data.shapes_as=pointcloud", "data.teacher=pretrained", "model.w_refine=1.0",
                         "model.refine_with=teacher", "trainer.max_steps=4"), out=tmp_path / "run", quiet=True)
    refine = [v for _, v in logged(s, "train/refine")]
    assert len(refine) >= 1 and all(np.isfinite(refine)) and min(refine) > 0
    with pytest.raises(ValueError, match="unknown refine_with 'teachers'"):
        FMapModule(k_eig=24, k=8, refine_with="teachers")
    with pytest.raises(ValueError, match="does not combine with partial"):
        smoke_datamodule(teacher="pretrained", partial=["cut"])


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_builds_its_data_and_model(path):
    """Each config's ``data`` and ``model`` sections are options the classes take (a misspelt or
    removed key fails here, not an hour into a run)."""
    cfg = load_config(path)
    PairDataModule(**cfg["data"])
    FMapModule(**{"k_eig": cfg["data"].get("k_eig", 128), **cfg["model"]})


def test_resume_continues_from_its_step(tmp_cache, tmp_path):
    out = tmp_path / "run"
    first = fit(smoke_config("trainer.max_steps=6", "trainer.val_check_interval=3"), out=out, quiet=True)
    assert first["global_step"] == 6
    second = fit(smoke_config("trainer.max_steps=10", "trainer.val_check_interval=3"), out=out, resume="auto", quiet=True)
    assert second["start_step"] == 6
    assert second["global_step"] == 10
    steps = [st for st, _ in logged(second)]
    assert steps and min(steps) >= 6


def test_stop_at_step_keeps_the_full_schedule(tmp_cache, tmp_path):
    # Stopped at step 6 of a 20-step cosine run: the learning rate at the stop must be the full
    # schedule's (not yet at its floor), and the run must end at the first validation past 6.
    cfg = smoke_config("trainer.max_steps=20", "trainer.val_check_interval=3", "stop_at_step=5",
                       "model.scheduler=cosine", "model.lr_min_factor=0.1")
    s = fit(cfg, out=tmp_path / "run", quiet=True)
    assert s["global_step"] == 6
    lrs = [v for _, v in logged(s, "lr-Adam")]
    lr0 = cfg["model"]["lr"]
    assert lrs and lrs[-1] > 0.5 * lr0  # a 6-step cosine schedule would be near 0.1 * lr0 here


def test_bf16_mixed_training_step(tmp_cache, tmp_path):
    # Mixed precision for the network; the spectral heads stay float32 (finite maps, a valid step).
    s = fit(smoke_config("trainer.max_steps=4", "trainer.val_check_interval=4", "trainer.precision=bf16-mixed"),
            out=tmp_path / "run", quiet=True)
    assert s["global_step"] == 4 and s["skipped_steps"] == 0 and np.isfinite(s["val_geo_err"])
    m, batch = s["module"], None
    dm = smoke_datamodule()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fx, fy = m.features(batch["x"]), m.features(batch["y"])
        C_xy, C_yx = m.fmaps(fx, fy, batch["x"], batch["y"])
    assert fx.dtype == torch.bfloat16 and C_xy.dtype == torch.float32 and torch.isfinite(C_xy).all()


@pytest.mark.ddp
def test_ddp_cpu_two_processes(tmp_cache, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, str(REPO / "train.py"), "--config", str(SMOKE), "--out", str(out), "--max-steps", "4",
           "--set", "trainer.devices=2", "trainer.strategy={name: ddp, process_group_backend: gloo}",
           "trainer.val_check_interval=3", "validate_before=false"]  # last step not validated: a final validate on both ranks
    env = {**os.environ, "TORCHFMAP_CACHE": str(tmp_cache), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((out / "result.json").read_text())
    assert res["global_step"] == 4 and np.isfinite(res["val_geo_err"])
    assert (out / "last.ckpt").exists()
    assert "final val/geo_err" in proc.stdout


# ------------------------------------------------------------------------------------ matching
def test_match_with_model_returns_valid_map(tmp_cache):
    from torchfmap.data.synthetic import articulated_body, remesh_variant
    from torchfmap.learned import load_model
    from torchfmap.matching import match_with_model

    torch.manual_seed(0)
    model = FMapModule(k_eig=24, width=16, n_blocks=2, out_channels=32, k=12, n_soft=200).eval()
    src = articulated_body(resolution=1, seed=3, name="src")
    tgt, _ = remesh_variant(articulated_body(resolution=1, seed=4, name="tgt"), seed=1)
    for kw in ({"refine": "none"}, {"k_final": 30}, {"finetune_steps": 2, "refine": "none"}):
        res = match_with_model(src, tgt, model, **kw)
        assert res.p2p_s2t.shape == (src.n_verts,) and res.p2p_s2t.dtype.kind == "i"
        assert res.p2p_s2t.min() >= 0 and res.p2p_s2t.max() < tgt.n_verts
        k = kw.get("k_final", 12)
        assert isinstance(res.fmap_t2s, np.ndarray) and res.fmap_t2s.shape == (k, k) and np.isfinite(res.fmap_t2s).all()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    match_with_model(src, tgt, model, finetune_steps=2, refine="none")
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())  # fine-tuning works on a copy
    if not (Path(__import__("torchfmap").__file__).parent / "pretrained" / "faust_r.ckpt").exists():
        with pytest.raises(FileNotFoundError, match="no pretrained model"):
            load_model("pretrained")


def test_hybrid_training_logs_the_elastic_map_and_reloads(tmp_cache, tmp_path):
    """``data.k_elastic`` gives every side its elastic basis (cached beside the Laplacian's), the
    model follows it, the run logs the elastic map's terms and its checkpoint matches as a hybrid."""
    s = fit(smoke_config("data.k_elastic=6", "trainer.max_steps=6"), out=tmp_path / "run", quiet=True)
    assert sum("-elastic-" in p.name for p in tmp_cache.glob("*.npz")) == 6
    orth = [v for _, v in logged(s, "train/elastic_orth")]
    assert len(orth) >= 1 and all(np.isfinite(orth)) and np.isfinite(s["val_geo_err"])
    from torchfmap import load_model

    net = load_model(tmp_path / "run" / "last.ckpt")
    assert net.config["k_elastic"] == 6
    with pytest.raises(ValueError, match="model.k_elastic=8"):
        fit(smoke_config("data.k_elastic=6", "model.k_elastic=8", "trainer.max_steps=1"), out=tmp_path / "r2",
            quiet=True)
    with pytest.raises(ValueError, match="k_elastic"):
        smoke_datamodule(k_elastic=6, shapes_as="pointcloud")
