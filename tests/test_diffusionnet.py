"""Gradient operators, the DiffusionNet operator bundle and the DiffusionNet / PointMLP networks."""
from __future__ import annotations

import glob
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import torchfmap.gradients as G
from torchfmap.descriptors import hks
from torchfmap import PreparedShape, diffusion_operators
from torchfmap.gradients import gradient_operators, tangent_frames, vertex_normals
from torchfmap.nn.networks import DiffusionNet, PointMLP
from torchfmap.nn.networks.diffusionnet import LearnedTimeDiffusion, SpatialGradientFeatures, spectral_diffusion
from torchfmap.shape import Shape, load_shape

FAUST = sorted(glob.glob(str(Path(__file__).resolve().parents[2] / "shared" / "data" / "FAUST_r" / "off" / "*.off")))

warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")


@pytest.fixture(autouse=True)
def _one_thread():
    """These problems are small: one intra-op thread avoids OpenMP overhead (and oversubscription
    on a shared CPU), which otherwise dominates the run time."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def plane_mesh(nx: int = 12, ny: int = 9, jitter: float = 0.3, seed: int = 0) -> Shape:
    """A jittered triangulated grid in the z = 0 plane."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], 1)
    inner = (xs.ravel() > 0) & (xs.ravel() < nx - 1) & (ys.ravel() > 0) & (ys.ravel() < ny - 1)
    v[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2))
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return Shape(v * 0.1, f, name="plane")


def sphere(subdivisions: int = 3) -> Shape:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return Shape(np.asarray(m.vertices), np.asarray(m.faces), name=f"ico{subdivisions}")


def blob(subdivisions: int = 2, seed: int = 0) -> Shape:
    """An asymmetric closed surface (anisotropically scaled, bumped icosphere): simple spectrum."""
    s = sphere(subdivisions)
    rng = np.random.default_rng(seed)
    v = s.verts * np.array([1.0, 0.7, 0.45])
    v *= 1 + 0.1 * np.sin(3 * v[:, :1] + 1) * np.cos(2 * v[:, 1:2])
    v += 0.01 * rng.standard_normal(v.shape)
    return Shape(v, s.faces, name="blob")


def grad3d(shape: Shape, f: np.ndarray, point_cloud: bool = False) -> np.ndarray:
    faces = None if point_cloud else shape.faces
    fr = tangent_frames(shape.verts, faces)
    gx, gy = gradient_operators(shape.verts, faces, fr)
    return (gx @ f)[:, None] * fr[:, 0] + (gy @ f)[:, None] * fr[:, 1]


# --------------------------------------------------------------------------- gradients (numpy)


def test_frames_orthonormal_and_normals_outward():
    s = sphere(2)
    fr = tangent_frames(s.verts, s.faces)
    assert fr.shape == (s.n_verts, 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", fr, fr), np.broadcast_to(np.eye(3), fr.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(fr), 1.0, atol=1e-12)  # right-handed
    for faces in (s.faces, None):
        n = vertex_normals(s.verts, faces)
        assert (np.einsum("ij,ij->i", n, s.verts) > 0.99).all()


def test_point_cloud_normals_point_out_of_the_solid_where_the_centroid_lies_outside_it():
    """A torus's hole holds its centroid: "away from the centroid" flips the inner half of the
    normals; orientation from the enclosed solid gets (nearly) all of them."""
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=96, minor_sections=32)
    v = np.asarray(tm.vertices)
    truth = np.asarray(tm.vertex_normals)
    n = vertex_normals(v, None)
    right = np.einsum("ij,ij->i", n, truth) > 0
    old = np.einsum("ij,ij->i", n, v - v.mean(0)) > 0  # the old rule, for scale
    assert right.mean() > 0.98
    assert (np.einsum("ij,ij->i", np.where(old[:, None], n, -n), truth) > 0).mean() < 0.8
    # an open cloud (a hemisphere) encloses nothing: away from the centroid, as before
    cap = sphere(3).verts
    cap = cap[cap[:, 2] > 0.1]
    assert G._inward_directions(cap, float(np.median(np.linalg.norm(cap[G._knn(cap, 1)[:, 0]] - cap, axis=1)))) is None
    assert (np.einsum("ij,ij->i", vertex_normals(cap, None), cap) > 0).all()


@pytest.mark.skipif(not FAUST, reason="FAUST_r not present")
def test_point_cloud_normals_agree_with_a_body_mesh():
    s = load_shape(FAUST[0])
    agree = np.einsum("ij,ij->i", vertex_normals(s.verts, None), vertex_normals(s.verts, s.faces)) > 0
    assert agree.mean() > 0.9  # 0.97 on tr_reg_000; away from the centroid, 0.66


@pytest.mark.parametrize("point_cloud", [False, True])
def test_gradient_exact_on_linear_function_over_plane(point_cloud):
    s = plane_mesh()
    a, b = 1.7, -0.6
    f = a * s.verts[:, 0] + b * s.verts[:, 1] + 0.3
    g = grad3d(s, f, point_cloud)
    expect = np.broadcast_to([a, b, 0.0], g.shape)
    np.testing.assert_allclose(g, expect, atol=1e-6 * np.hypot(a, b))


def test_gradient_rows_sum_to_zero():
    s = sphere(2)
    fr = tangent_frames(s.verts, s.faces)
    for op in gradient_operators(s.verts, s.faces, fr):
        np.testing.assert_allclose(np.asarray(op.sum(1)).ravel(), 0.0, atol=1e-10)


@pytest.mark.parametrize("point_cloud", [False, True])
def test_gradient_of_height_on_sphere_is_tangent_projection(point_cloud):
    s = sphere(4)  # 2562 vertices, edge ≈ 0.03 (unit sphere)
    g = grad3d(s, s.verts[:, 2], point_cloud)
    nrm = s.verts / np.linalg.norm(s.verts, axis=1, keepdims=True)
    expect = np.array([0.0, 0.0, 1.0]) - nrm[:, 2:3] * nrm  # e_z projected on the tangent plane
    err = np.linalg.norm(g - expect, axis=1)
    assert err.mean() < 0.01 and err.max() < 0.05
    assert np.abs(np.einsum("ij,ij->i", g, nrm)).max() < 0.02  # tangent


# --------------------------------------------------------------------------- operator bundle


def test_diffusion_operators_shapes_and_cache_hit(tmp_path, monkeypatch):
    s = blob(2)
    ops = diffusion_operators(s, k_eig=20, cache_dir=tmp_path)
    n = s.n_verts
    assert ops.mass.shape == (n,) and ops.evals.shape == (20,) and ops.evecs.shape == (n, 20)
    assert ops.gradX.shape == (n, n) and ops.gradX.layout == torch.sparse_csr and ops.gradX.dtype == torch.float32
    assert ops.frames.shape == (n, 3, 3)
    assert len(list(tmp_path.glob("*-gradops-*.npz"))) == 1

    def boom(*a, **k):  # a cache hit must not recompute anything
        raise AssertionError("recomputed despite a cache entry")

    monkeypatch.setattr(G, "gradient_operators", boom)
    monkeypatch.setattr(G, "tangent_frames", boom)
    ops2 = diffusion_operators(s, k_eig=20, cache_dir=tmp_path)
    for name in ("mass", "evals", "evecs", "frames"):
        assert torch.equal(getattr(ops, name), getattr(ops2, name)), name
    for name in ("gradX", "gradY"):
        a, b = getattr(ops, name), getattr(ops2, name)
        assert torch.equal(a.crow_indices(), b.crow_indices())
        assert torch.equal(a.col_indices(), b.col_indices())
        assert torch.equal(a.values(), b.values())
    # the torch operators agree with the numpy ones
    fr = tangent_frames(s.verts, s.faces)
    gx, _ = gradient_operators(s.verts, s.faces, fr)
    np.testing.assert_allclose(ops.gradX.to_dense().double().numpy(), gx.toarray(), rtol=1e-5, atol=1e-5 * abs(gx).max())


def test_diffusion_operators_point_cloud(tmp_path):
    s = sphere(2)
    ops = diffusion_operators(Shape(s.verts, None), k_eig=10, cache_dir=tmp_path)
    assert ops.gradY.shape == (s.n_verts, s.n_verts) and ops.evecs.shape == (s.n_verts, 10)


# --------------------------------------------------------------------------- networks


@pytest.fixture(scope="module")
def blob_ops(tmp_path_factory):
    s = blob(2)
    return s, diffusion_operators(s, k_eig=30, cache_dir=tmp_path_factory.mktemp("cache"), dtype=torch.float64)


def test_output_shapes(blob_ops):
    s, ops = blob_ops
    n = s.n_verts
    ops32 = ops.to(torch.float32)
    net = DiffusionNet(3, 7, width=16, n_blocks=2)
    x = torch.randn(n, 3)
    mass, evals, evecs, gx, gy = ops32.as_args()
    assert net(x, *ops32.as_args()).shape == (n, 7)
    assert net(x[None], mass[None], evals[None], evecs[None], gx, gy).shape == (1, n, 7)
    xb = torch.randn(2, n, 3)
    rep = lambda t: t.expand(2, *t.shape)  # noqa: E731
    shared = net.eval()(xb, rep(mass), rep(evals), rep(evecs), gx, gy)
    listed = net(xb, rep(mass), rep(evals), rep(evecs), [gx, gx], [gy, gy])
    single = torch.stack([net(xb[i], mass, evals, evecs, gx, gy) for i in range(2)])
    assert shared.shape == (2, n, 7)
    torch.testing.assert_close(shared, single, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(listed, single, rtol=1e-4, atol=1e-5)
    net_ng = DiffusionNet(3, 5, width=8, n_blocks=1, with_gradient_features=False, last_activation=torch.tanh)
    out = net_ng(x, mass, evals, evecs)
    assert out.shape == (n, 5) and out.abs().max() < 1
    with torch.autocast("cpu", dtype=torch.bfloat16):  # sparse products stay in float32
        assert net(x, *ops32.as_args()).shape == (n, 7)
    mlp = PointMLP(3, 7, width=16)
    assert mlp(x, *ops32.as_args()).shape == (n, 7) and mlp(xb).shape == (2, n, 7)


def test_rotation_invariance(tmp_path):
    s = blob(2)
    R = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64))[0].numpy()
    rotated = Shape(s.verts @ R.T, s.faces)
    torch.manual_seed(0)
    net = DiffusionNet(16, 8, width=32, n_blocks=2).double().eval()
    for blk in net.blocks:  # non-trivial diffusion times
        blk.diffusion.diffusion_time.data.uniform_(0.0, 0.05)
    net_xyz = DiffusionNet(3, 8, width=32, n_blocks=2).double().eval()
    outs, outs_xyz = [], []
    for shape in (s, rotated):
        ops = diffusion_operators(shape, k_eig=40, cache_dir=tmp_path, dtype=torch.float64)
        x = hks(ops.evals, ops.evecs, n_times=16)  # intrinsic, hence rotation-invariant input
        outs.append(net(x, *ops.as_args()))
        outs_xyz.append(net_xyz(torch.as_tensor(shape.verts), *ops.as_args()))
    assert outs[0].abs().mean() > 1e-3
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-6, atol=1e-6 * outs[0].abs().max().item())
    # extrinsic (xyz) input is not invariant, so the check above is not vacuous
    assert (outs_xyz[0] - outs_xyz[1]).abs().max() > 1e-3 * outs_xyz[0].abs().max()


def test_gradient_features_complex_form_and_frame_invariance():
    torch.manual_seed(0)
    layer = SpatialGradientFeatures(6).double()
    gx, gy = torch.randn(2, 50, 6, dtype=torch.float64).unbind(0)
    out = layer(gx, gy)
    g = torch.complex(gx, gy)
    A = torch.complex(layer.A_re.weight, layer.A_im.weight)
    torch.testing.assert_close(out, torch.tanh((g.conj() * (g @ A.T)).real))
    # rotating every vertex's tangent frame by its own angle leaves the features unchanged
    rot = torch.exp(1j * torch.rand(50, 1, dtype=torch.float64) * 6.3) * g
    torch.testing.assert_close(layer(rot.real, rot.imag), out)


def test_gradcheck_learned_time_diffusion():
    small = sphere(1)  # 42 vertices
    o = diffusion_operators(small, k_eig=12, cache=False, dtype=torch.float64)
    x = torch.randn(1, small.n_verts, 3, dtype=torch.float64, requires_grad=True)
    t = torch.tensor([0.0, 0.05, 0.3], dtype=torch.float64, requires_grad=True)
    args = (o.evals[None], o.evecs[None], o.mass[None])
    assert torch.autograd.gradcheck(lambda x, t: spectral_diffusion(x, *args, t), (x, t))
    layer = LearnedTimeDiffusion(3).double()
    layer.diffusion_time.data = torch.tensor([0.01, 0.1, 1.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: layer(x, *args), (x,))
    # negative times are projected back to ≥ 0 and keep a gradient
    layer.diffusion_time.data[0] = -1.0
    layer(x, *args).sum().backward()
    assert layer.diffusion_time.min() >= 0 and layer.diffusion_time.grad[0] != 0


def test_gradcheck_full_network_float64():
    """Checks the custom CSR backward used for the gradient operators, end to end."""
    small = blob(1, seed=1)
    o = diffusion_operators(small, k_eig=12, cache=False, dtype=torch.float64)
    torch.manual_seed(0)
    net = DiffusionNet(3, 2, width=4, n_blocks=2, dropout=False).double()
    for blk in net.blocks:
        blk.diffusion.diffusion_time.data.fill_(0.02)
    x = torch.randn(small.n_verts, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: net(x, *o.as_args()), (x,))


def test_overfits_small_regression(blob_ops):
    s, ops = blob_ops
    ops32 = ops.to(torch.float32)
    x = torch.as_tensor(s.verts, dtype=torch.float32)
    target = torch.sin(3 * x[:, :1]) * x[:, 1:2] + x[:, 2:3] ** 2
    torch.manual_seed(0)
    net = DiffusionNet(3, 1, width=32, n_blocks=2, dropout=False)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(x, *ops32.as_args()), target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0], losses[::10]


@pytest.mark.skipif(not FAUST, reason="FAUST_r data not present")
def test_faust_forward_backward(tmp_path, capsys):
    s = PreparedShape(load_shape(FAUST[0]), cache_dir=tmp_path)
    ops = s.diffusion_operators(128)
    net = DiffusionNet(3, 256, width=128, n_blocks=4)
    x = torch.as_tensor(s.verts, dtype=torch.float32)
    net(x, *ops.as_args()).square().mean().backward()  # warm-up
    net.zero_grad()
    t0 = time.perf_counter()
    out = net(x, *ops.as_args())
    out.square().mean().backward()
    dt = time.perf_counter() - t0
    assert out.shape == (s.n_verts, 256) and torch.isfinite(out).all()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    with capsys.disabled():
        print(
            f"\nDiffusionNet 128×4 forward+backward on {s.name} ({s.n_verts} verts, k=128, "
            f"{torch.get_num_threads()} thread): {dt * 1e3:.0f} ms"
        )
