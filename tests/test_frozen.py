"""Frozen models (``torchfmap.frozen``) against the torch model they were read from, and the
torch-free checkpoint reader (``torchfmap.checkpoints``)."""
from __future__ import annotations

import inspect
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

import torchfmap as tfm
from torchfmap.checkpoints import PRETRAINED_DIR, UnreadableCheckpoint, read_checkpoint
from torchfmap.features import network_side
from torchfmap.frozen import CONFIG_DEFAULTS, FrozenModel, load_frozen, network_arrays
from torchfmap.nn import FMapNet
from torchfmap.shape import Shape, save_shape

SHIPPED = sorted(PRETRAINED_DIR.glob("*.ckpt"))


def _blob(bump: float = 0.0) -> Shape:
    m = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(m.vertices) * np.array([1.0, 0.8, 0.6])
    return Shape(v * (1 + bump * v[:, :1] ** 2), np.asarray(m.faces))


def _random_model(path, **kw) -> FMapNet:
    """An FMapNet with random weights and diffusion times (one negative, which the forward clamps),
    saved as ``train.py`` saves checkpoints (``state_dict`` + ``hyper_parameters``)."""
    hp = {**dict(input="xyz", k_eig=30, k=12, width=16, n_blocks=2, out_channels=8, n_wks=16, lam=1e-2), **kw}
    torch.manual_seed(0)
    net = FMapNet(**hp).double()
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("diffusion_time"):
                p.uniform_(0.0, 0.02)
                p[0] = -1.0
            else:
                p.normal_(0.0, 0.3)
    torch.save({"state_dict": net.state_dict(), "hyper_parameters": hp, "epoch": 3}, path)
    return net.eval()


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_reader_gives_what_torch_load_gives(path):
    ours, ref = read_checkpoint(path), torch.load(path, weights_only=True)
    assert dict(ours["hyper_parameters"]) == dict(ref["hyper_parameters"])
    assert list(ours["state_dict"]) == list(ref["state_dict"])
    for k, v in ref["state_dict"].items():
        assert ours["state_dict"][k].dtype == v.numpy().dtype and np.array_equal(ours["state_dict"][k], v.numpy()), k


def test_reader_keeps_views_dtypes_and_shared_storage(tmp_path):
    base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
    obj = {"t": base.T, "row": base[2], "i": torch.tensor([3, -1], dtype=torch.int64), "b": torch.tensor([True, False]),
           "h": torch.ones(2, dtype=torch.float16), "n": {"x": 1.5, "s": "a", "l": [1, (2, 3)]},
           "size": torch.Size([2, 3])}
    torch.save(obj, tmp_path / "o.pt")
    got = read_checkpoint(tmp_path / "o.pt")
    assert np.array_equal(got["t"], base.T.numpy()) and np.array_equal(got["row"], base[2].numpy())
    assert got["i"].tolist() == [3, -1] and got["b"].tolist() == [True, False] and got["h"].dtype == np.float16
    assert got["n"] == {"x": 1.5, "s": "a", "l": [1, (2, 3)]} and tuple(got["size"]) == (2, 3)


def test_reader_refuses_what_only_torch_can_read(tmp_path):
    optimiser = torch.optim.SGD([torch.nn.Parameter(torch.ones(1))], lr=0.1)
    torch.save({"state_dict": {}, "opt": optimiser}, tmp_path / "a.pt")
    with pytest.raises(UnreadableCheckpoint, match="torch.optim"):
        read_checkpoint(tmp_path / "a.pt")
    (tmp_path / "b.ckpt").write_bytes(b"not a zip")
    with pytest.raises(UnreadableCheckpoint, match="not a zip"):
        read_checkpoint(tmp_path / "b.ckpt")
    assert load_frozen(tmp_path / "a.pt") is None  # the matcher then reads it with torch
    with pytest.raises(FileNotFoundError):
        load_frozen(tmp_path / "missing.ckpt")


@pytest.mark.parametrize("kw", [dict(dropout=True), dict(dropout=False, input="xyz+wks"), dict(network="mlp")],
                         ids=["diffusionnet-dropout", "diffusionnet-xyz+wks", "mlp"])
def test_frozen_forward_equals_torch_in_float64(tmp_path, kw):
    net = _random_model(tmp_path / "m.ckpt", **kw)
    frozen = FrozenModel.from_checkpoint(tmp_path / "m.ckpt")
    X, Y = tfm.PreparedShape(_blob(), cache=False), tfm.PreparedShape(_blob(0.2), cache=False)
    cfg = net.config
    sides = [network_side(s, cfg["input"], cfg["n_wks"], cfg["k_eig"], dtype=torch.float64) for s in (X, Y)]
    arrays = [network_arrays(s, frozen.config, dtype=np.float64) for s in (X, Y)]
    with torch.no_grad():
        ft = [net.features(s) for s in sides]
        C_t = net.fmaps(*ft, *sides, both=False)[0].numpy()
    fa = [frozen.features(a) for a in arrays]
    for t, a in zip(ft, fa):
        np.testing.assert_allclose(a, t[0].numpy(), rtol=1e-10, atol=1e-10 * np.abs(a).max())
    C_f = frozen.fmap(*fa, *arrays)
    assert C_f.shape == (12, 12)
    np.testing.assert_allclose(C_f, C_t, rtol=1e-8, atol=1e-8 * np.abs(C_t).max())


def test_matcher_runs_a_named_model_frozen_and_an_option_that_needs_torch_on_torch(tmp_path):
    _random_model(tmp_path / "m.ckpt")
    X, Y = tfm.PreparedShape(_blob(), cache=False), tfm.PreparedShape(_blob(0.2), cache=False)
    net = tfm.load_model(tmp_path / "m.ckpt").float()
    frozen = tfm.match(Y, X, tmp_path / "m.ckpt", k_final=24)
    torched = tfm.match(Y, X, net, k_final=24)
    assert frozen.method == torched.method == "model" and frozen.fmap_t2s.shape == (24, 24)
    assert np.mean(frozen.p2p_s2t == torched.p2p_s2t) > 0.98  # float32 on both: rounding decides near-ties
    adapted = tfm.match(Y, X, load_frozen(tmp_path / "m.ckpt"), k_final=24, finetune_steps=2)
    assert adapted.method in ("model", "adapted") and "model" in adapted.scores  # the torch path's candidates
    assert isinstance(tfm.load_model(load_frozen(tmp_path / "m.ckpt")), FMapNet)


@pytest.mark.skipif(not (PRETRAINED_DIR / "faust_r.ckpt").exists(), reason="no shipped model in this build")
def test_model_match_on_the_command_line_does_not_import_torch(tmp_path):
    for i, bump in enumerate((0.0, 0.15)):
        save_shape(_blob(bump), tmp_path / f"s{i}.off")
    code = ("import sys; from torchfmap.cli import main; "
            f"rc = main(['match', r'{tmp_path / 's0.off'}', r'{tmp_path / 's1.off'}', '-o', r'{tmp_path / 'm.txt'}', "
            f"'--model', 'pretrained', '--save-fmap', r'{tmp_path / 'C.npy'}']); print('torch' in sys.modules, rc)")
    env = {**os.environ, "TORCHFMAP_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False 0", proc.stdout + proc.stderr
    assert np.load(tmp_path / "C.npy").shape == (128, 128)  # refined with the features at the network's size
    assert len(np.loadtxt(tmp_path / "m.txt", dtype=np.int64)) == 642


def test_point_clouds_are_read_through_the_laplacian_the_model_was_trained_on(tmp_path):
    """A model trained with a 12-neighbour point-cloud Laplacian (``cloud_neighbors``) gets point
    clouds prepared that way, whether given as files, shapes or prepared with the default; meshes
    are unaffected, and the count is part of a point cloud's cache key."""
    _random_model(tmp_path / "m.ckpt", shapes="pointcloud", cloud_neighbors=12)
    clouds = [Shape(_blob(b).verts, None) for b in (0.0, 0.2)]
    default, twelve = (tfm.PreparedShape(clouds[0], cache=False, cloud_neighbors=n) for n in (None, 12))
    assert default.cloud_neighbors == 30 and default.key != twelve.key
    assert not np.allclose(default.operators()[1], twelve.operators()[1])
    mesh = tfm.PreparedShape(_blob(), cache=False)
    assert mesh.with_cloud_laplacian(12) is mesh and twelve.with_cloud_laplacian(12) is twelve
    assert mesh.key == tfm.PreparedShape(_blob(), cache=False, cloud_neighbors=12).key
    expected = tfm.match(*(tfm.PreparedShape(c, cache=False, cloud_neighbors=12) for c in clouds), tmp_path / "m.ckpt",
                         k_final=24).p2p_s2t
    for given in (clouds, [tfm.PreparedShape(c, cache=False) for c in clouds]):
        assert np.array_equal(tfm.match(*given, tmp_path / "m.ckpt", k_final=24, cache=False).p2p_s2t, expected)


def test_reader_refuses_a_tensor_that_reaches_past_its_storage(tmp_path):
    """A tensor's size and strides come from the file: they must stay inside its storage."""
    import zipfile

    torch.save({"t": torch.arange(6, dtype=torch.float32)}, tmp_path / "ok.pt")
    with zipfile.ZipFile(tmp_path / "ok.pt") as src, zipfile.ZipFile(tmp_path / "bad.pt", "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename.endswith("data.pkl"):
                data = data.replace(b"K\x06\x85", b"K\x60\x85")  # size (6,) -> (96,)
            dst.writestr(item, data)
    assert read_checkpoint(tmp_path / "ok.pt")["t"].tolist() == [0, 1, 2, 3, 4, 5]
    with pytest.raises(UnreadableCheckpoint, match="does not fit its storage"):
        read_checkpoint(tmp_path / "bad.pt")


def test_a_batch_computes_a_shapes_frozen_features_once(tmp_path, monkeypatch):
    _random_model(tmp_path / "m.ckpt")
    shapes = [tfm.PreparedShape(_blob(b), cache=False) for b in (0.0, 0.1, 0.2)]
    calls = []
    original = FrozenModel.features
    monkeypatch.setattr(FrozenModel, "features", lambda self, side: calls.append(1) or original(self, side))
    first = tfm.match(shapes[0], shapes[1], tmp_path / "m.ckpt", k_final=24).p2p_s2t
    for a, b in [(0, 2), (1, 2), (2, 0)]:
        tfm.match(shapes[a], shapes[b], tmp_path / "m.ckpt", k_final=24)
    assert len(calls) == 3  # one a shape, not two a pair
    assert np.array_equal(tfm.match(shapes[0], shapes[1], tmp_path / "m.ckpt", k_final=24).p2p_s2t, first)


def test_a_checkpoint_without_hyper_parameters_gets_fmapnets_defaults():
    """The frozen model fills what a checkpoint leaves out with ``FMapNet``'s own defaults."""
    signature = inspect.signature(FMapNet.__init__).parameters
    assert CONFIG_DEFAULTS == {name: signature[name].default for name in CONFIG_DEFAULTS}


def test_hybrid_model_frozen_equals_torch(tmp_path):
    """A hybrid model (a second map in the elastic basis) reads the same point map frozen and on
    torch, in the matcher as well; its point map uses both maps (it differs from the Laplacian map's)."""
    net = _random_model(tmp_path / "h.ckpt", k_elastic=6)
    frozen = FrozenModel.from_checkpoint(tmp_path / "h.ckpt")
    assert frozen.config["k_elastic"] == 6
    X, Y = tfm.PreparedShape(_blob(), cache=False), tfm.PreparedShape(_blob(0.2), cache=False)
    cfg = net.config
    sides = [network_side(s, cfg["input"], cfg["n_wks"], cfg["k_eig"], dtype=torch.float64, k_elastic=6)
             for s in (X, Y)]
    arrays = [network_arrays(s, frozen.config, dtype=np.float64) for s in (X, Y)]
    with torch.no_grad():
        ft = [net.features(s) for s in sides]
        C_t = net.fmaps(*ft, *sides, both=False)[0]
        p_t = net.pointmap(*ft, *sides, C_t).numpy()
    fa = [frozen.features(a) for a in arrays]
    p_f = frozen.pointmap(*fa, *arrays, frozen.fmap(*fa, *arrays))
    np.testing.assert_array_equal(p_f, p_t)
    lb_only = tfm.fmap.adjoint_fmap_to_pointmap(C_t, sides[0]["evecs"][0, :, :12], sides[1]["evecs"][0, :, :12])
    assert np.mean(lb_only.numpy() != p_t) > 0.01
    a = tfm.match(Y, X, tmp_path / "h.ckpt", refine="none")
    b = tfm.match(Y, X, tfm.load_model(tmp_path / "h.ckpt").float(), refine="none")
    assert np.mean(a.p2p_s2t == b.p2p_s2t) > 0.98
    clouds = [Shape(s.verts, None) for s in (_blob(), _blob(0.2))]  # no shell: the Laplacian map alone
    for model in (tmp_path / "h.ckpt", tfm.load_model(tmp_path / "h.ckpt").float()):
        assert tfm.match(*clouds, model, refine="none").p2p_s2t.shape == (642,)
