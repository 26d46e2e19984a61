"""The prepared shape: normalised once, one cache key, a basis that only grows, shared by the
classical and the learned path."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torchfmap as tfm
import torchfmap.prepared as prepared
from torchfmap import PreparedShape, Shape


@pytest.fixture
def solves(monkeypatch):
    """The sizes of every eigensolve behind a prepared shape."""
    calls: list[int] = []
    real = prepared._solve

    def counting(shape, k, *args, **kwargs):
        calls.append(k)
        return real(shape, k, *args, **kwargs)

    monkeypatch.setattr(prepared, "_solve", counting)
    return calls


def test_normalised_once_and_reversible(make_bumpy_sphere):
    s = make_bumpy_sphere(3)
    moved = Shape(s.verts * 2.5 + np.array([1.0, -3.0, 0.5]), s.faces, name="moved")
    p = PreparedShape(moved)
    assert p.shape.area() == pytest.approx(1.0, rel=1e-10)
    np.testing.assert_allclose(p.verts * p.scale + p.center, moved.verts, atol=1e-12)
    assert PreparedShape(moved).key == p.key  # the key hashes the normalised geometry
    assert PreparedShape(moved, laplacian="robust").key != p.key


def test_a_point_cloud_is_prepared_wherever_it_lies(make_bumpy_sphere):
    """robust_laplacian's point-cloud operators change with the cloud's position (not its scale),
    so the cloud is centred before its Laplacian is built: a moved and scaled copy gets the same
    normalised points and operators, and the operators built once for the area are those of
    the normalised cloud."""
    s = make_bumpy_sphere(3)
    cloud = Shape(s.verts, None, name="cloud")
    moved = Shape(s.verts * 2.5 + np.array([40.0, -30.0, 5.0]), None, name="moved")
    p, q = PreparedShape(cloud, cache=False), PreparedShape(moved, cache=False)
    assert q.scale == pytest.approx(2.5 * p.scale, rel=1e-9)
    assert moved.area() == pytest.approx(2.5**2 * cloud.area(), rel=1e-9)
    np.testing.assert_allclose(q.verts, p.verts, atol=1e-12)
    np.testing.assert_allclose(q.verts * q.scale + q.center, moved.verts, atol=1e-9)
    W, mass = q.operators()
    W0, mass0 = tfm.laplacian_and_mass(q.shape)
    assert mass.sum() == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(mass, mass0, rtol=1e-9)
    assert abs(W - W0).max() <= 1e-9 * abs(W0).max()
    np.testing.assert_allclose(p.operators()[1], mass, rtol=1e-9)


def test_basis_only_grows_and_the_cache_keeps_the_larger(tmp_cache, make_bumpy_sphere, solves):
    s = make_bumpy_sphere(3)
    p = PreparedShape(s)
    b10 = p.basis(10)
    b20 = p.basis(20)
    assert solves == [10, 20]
    np.testing.assert_allclose(b20.evals[:10], b10.evals, rtol=1e-8, atol=1e-9)  # λ_0 = 0 to rounding
    p.basis(15), p.basis(5)  # from memory
    fresh = PreparedShape(s)  # another process would see the same: the cache holds the 20
    assert fresh.basis(18).k == 18 and solves == [10, 20]
    entries = [f.name for f in tmp_cache.iterdir() if f.suffix == ".npz"]
    assert entries == [f"{p.key}-basis-lumped.npz"]
    with pytest.raises(ValueError, match="above n - 1"):
        p.basis(s.n_verts)


def test_learned_match_solves_each_basis_once(tmp_cache, solves):
    from torchfmap.data.synthetic import articulated_body, remesh_variant
    from torchfmap.training import FMapModule

    torch.manual_seed(0)
    net = FMapModule(k_eig=24, width=16, n_blocks=2, out_channels=32, k=12, n_soft=200).eval()
    src = PreparedShape(articulated_body(resolution=1, seed=3, name="src"))
    tgt = PreparedShape(remesh_variant(articulated_body(resolution=1, seed=4, name="tgt"), seed=1)[0])
    res = tfm.match(src, tgt, model=net, k_final=40, with_classical=True)
    # k_eig = 24 for the network, 40 for ZoomOut, 100 for the classical check: one solve of 100
    # per shape (here, or in the forked child that solves the other shape, which this list does not see)
    assert solves in ([100], [100, 100])
    for p in (src, tgt):
        assert [f.name for f in tmp_cache.iterdir() if f.name.startswith(p.key) and "-basis-" in f.name] == [f"{p.key}-basis-lumped.npz"]
        assert p.cached_basis(100) is not None and p.cached_basis(101) is None
    assert res.method in ("model", "classical") and set(res.scores) == {"model", "classical"}
    again = tfm.match(src, tgt)  # the classical path on the same prepared shapes: nothing solved
    assert solves in ([100], [100, 100]) and again.p2p_s2t.shape == (src.n_verts,)


def test_options_of_the_other_path_are_refused(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    with pytest.raises(ValueError, match="w_lap applies to the classical pipeline"):
        tfm.match(s, s, model="pretrained", w_lap=0.1)
    with pytest.raises(ValueError, match="rotations applies to the learned path"):
        tfm.match(s, s, rotations=4)
    with pytest.raises(ValueError, match="k_final applies to refine='zoomout'"):
        tfm.match(s, s, refine="icp", k_final=30)
    with pytest.raises(ValueError, match="refine='features' .* needs a model"):
        tfm.match(s, s, refine="features")
    with pytest.raises(ValueError, match="not with a network's features"):
        tfm.match(s, s, partial=True, refine="features")


def test_background_children_solve_several_shapes_and_draw_zoomouts_samples(tmp_cache, make_bumpy_sphere):
    from torchfmap.gradients import gradient_arrays
    from torchfmap.parallel import can_fork
    from torchfmap.sampling import farthest_point_sampling

    if not can_fork():
        pytest.skip("no forked children here (one CPU, or one BLAS thread asked for)")
    shapes = [PreparedShape(make_bumpy_sphere(3, seed=i)) for i in range(3)]  # two children, one solves two
    with prepared.bases_in_background(shapes, 20, samples=60, gradients=True):
        pass
    for s in shapes:
        assert s.cached_basis(20) is not None
        kept = s._memo[("samples", 60)]  # stored from the child, not drawn here
        np.testing.assert_array_equal(kept, farthest_point_sampling(s.verts, 60))
        grads = s._memo[("gradients", None)]  # the DiffusionNet operators, from the child too, and cached
        for name, want in gradient_arrays(s.verts, s.faces).items():
            np.testing.assert_array_equal(grads[name], want)
    # on disk too: a new prepared copy of each shape finds the basis and the gradient operators there
    assert all(PreparedShape(make_bumpy_sphere(3, seed=i)).in_cache(20, gradients=True) for i in range(3))
