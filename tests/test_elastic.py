"""The elastic basis (thin-shell vibration modes) and the hybrid model built on it."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla
import torch
import trimesh

import torchfmap as tfm
from torchfmap.bases import basis, elastic_basis, shell_hessian
from torchfmap.shell import _bending_blocks, rigid_motions
from torchfmap.fmap.convert import adjoint_blocks_to_pointmap, adjoint_fmap_to_pointmap


@pytest.fixture(scope="module")
def sphere() -> tfm.PreparedShape:
    m = trimesh.creation.icosphere(3)  # 642 vertices
    return tfm.prepare(tfm.Shape(np.asarray(m.vertices), np.asarray(m.faces), name="sphere"), cache=False)


def dihedral(X: np.ndarray) -> float:
    """Signed dihedral angle at edge ``X[0]X[1]`` between triangles ``(0, 1, 2)`` and ``(1, 0, 3)``."""
    i, j, k, l = X
    n1, n2 = np.cross(j - i, k - i), np.cross(i - j, l - j)
    n1, n2 = n1 / np.linalg.norm(n1), n2 / np.linalg.norm(n2)
    t = (j - i) / np.linalg.norm(j - i)
    return float(np.arctan2(np.cross(n1, n2) @ t, n1 @ n2))


def test_bending_hessian_is_the_dihedral_angles_gradient_squared():
    X = np.random.default_rng(0).standard_normal((4, 3))
    h, g = 1e-6, np.zeros(12)
    for a in range(12):
        up, down = X.ravel().copy(), X.ravel().copy()
        up[a] += h
        down[a] -= h
        g[a] = (dihedral(up.reshape(4, 3)) - dihedral(down.reshape(4, 3))) / (2 * h)
    i, j, k, l = X
    areas = 0.5 * (np.linalg.norm(np.cross(j - i, k - i)) + np.linalg.norm(np.cross(i - j, l - j)))
    expected = np.outer(g, g) * np.linalg.norm(j - i) ** 2 / areas
    got = _bending_blocks(X, np.array([[0, 1, 2, 3]]))[0]
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)


def test_shell_hessian_kernel_is_the_rigid_motions(sphere):
    V, F = sphere.verts, sphere.faces
    H = shell_hessian(V, F, bending=1e-2)
    assert abs(H - H.T).max() < 1e-12
    for r in rigid_motions(V).T:
        assert np.linalg.norm(H @ r) < 1e-10 * np.linalg.norm(r) * abs(H).max()
    # A closed convex surface is infinitesimally rigid: nothing else is free, even without bending.
    for bend in (1e-2, 0.0):
        lowest = spla.eigsh(shell_hessian(V, F, bend), 8, sigma=-1e-3, which="LM")[0]
        lowest.sort()
        assert np.all(np.abs(lowest[:6]) < 1e-8) and lowest[6] > 1e-4, (bend, lowest)


def test_sphere_modes_are_spherical_harmonics(sphere):
    """A round shell's softest modes: normal displacements of degree 2 (five of one frequency),
    then of degree 3 (seven); degree 1 is rigid."""
    E = basis(sphere, "elastic", 12)
    L = sphere.basis(16)
    share = (L.evecs.T @ (E.mass[:, None] * E.evecs)) ** 2
    assert share[4:9, :5].sum(0).min() > 0.999
    assert share[9:16, 5:12].sum(0).min() > 0.99
    ev = E.evals.numpy()
    assert np.ptp(ev[:5]) < 1e-3 * ev[0] and ev[5] > 1.2 * ev[4]
    G = E.evecs.T @ (E.mass[:, None] * E.evecs)
    assert float((G - torch.eye(12, dtype=G.dtype)).abs().max()) < 1e-10


@pytest.mark.parametrize("workers", [1, 2])
def test_known_kernel_is_left_out_of_the_iteration(make_bumpy_sphere, monkeypatch, workers):
    """Given the rigid motions, the sparse solve gives the dense solve's pairs without the ARPACK
    rerun that six zero eigenvalues would cause; the kernel's pairs come first."""
    import scipy.linalg as sla

    import torchfmap.eigensolver as es

    s = tfm.prepare(make_bumpy_sphere(3), cache=False)  # 642 vertices: 1926 unknowns, the sparse path
    H, M = shell_hessian(s.verts, s.faces), np.repeat(s.operators()[1], 3)
    ref_evals, ref = sla.eigh(H.toarray(), np.diag(M), subset_by_index=[0, 39])
    arpack, real_eigsh = [], spla.eigsh
    monkeypatch.setattr(es.spla, "eigsh", lambda *a, **kw: arpack.append(1) or real_eigsh(*a, **kw))
    es.eigsh_smallest(H, M, 40, workers=1)
    assert arpack  # what the kernel saves: the repeated zeros send a plain solve to ARPACK
    arpack.clear()
    evals, evecs = es.eigsh_smallest(H, M, 40, workers=workers, kernel=rigid_motions(s.verts))
    assert not arpack
    scale = ref_evals[-1]
    assert np.abs(evals[:6]).max() < 1e-10 * scale
    np.testing.assert_allclose(evals[6:], ref_evals[6:], rtol=1e-9)
    G = evecs.T @ (M[:, None] * ref)
    assert np.abs(G[:6, :6].T @ G[:6, :6] - np.eye(6)).max() < 1e-8  # the same kernel
    np.testing.assert_allclose(np.abs(np.diag(G)[6:]), 1.0, atol=1e-8)  # the same modes, one by one
    assert np.abs(evecs.T @ (M[:, None] * evecs) - np.eye(40)).max() < 1e-10
    with pytest.raises(ValueError, match="kernel must be"):
        es.eigsh_smallest(H, M, 40, kernel=rigid_motions(s.verts)[:10])
    with pytest.raises(ValueError, match="linearly dependent"):
        es.eigsh_smallest(H, M, 40, kernel=np.repeat(rigid_motions(s.verts)[:, :1], 2, axis=1))


def test_elastic_basis_is_solved_in_the_background(tmp_cache, make_bumpy_sphere):
    from torchfmap import prepared
    from torchfmap.parallel import can_fork
    from torchfmap.shell import solve_elastic

    if not can_fork():
        pytest.skip("no forked children here (one CPU, or one BLAS thread asked for)")
    shapes = [tfm.prepare(make_bumpy_sphere(2, seed=i)) for i in range(2)]
    shapes[1].basis_arrays(20)  # a shape that has its Laplacian basis and lacks only the elastic one
    with prepared.bases_in_background(shapes, 20, elastic=12):
        assert all(s.cached_elastic(12) is None for s in shapes)  # nothing solved here, in the block
    for s in shapes:
        got = s.cached_elastic(12)
        assert got is not None and s.cached_basis(20) is not None
        want = solve_elastic(s.verts, s.faces, s.operators()[1], 12)
        np.testing.assert_allclose(got[0], want[0], rtol=1e-9)
        np.testing.assert_allclose(got[1], want[1], atol=1e-7)
    assert all(tfm.prepare(make_bumpy_sphere(2, seed=i)).in_cache(20, elastic=12) for i in range(2))  # on disk too


def test_elastic_basis_is_cached_and_grows_by_prefix(tmp_path):
    shape = tfm.Shape(*_bumpy(), name="bumpy")
    a = tfm.prepare(shape, cache_dir=tmp_path)
    small = a.elastic_arrays(6)
    big = tfm.prepare(shape, cache_dir=tmp_path).elastic_arrays(10)
    np.testing.assert_allclose(np.abs(big[1][:, :6]), np.abs(small[1]), atol=1e-6)
    a.basis_arrays(3)
    again = tfm.prepare(shape, cache_dir=tmp_path)
    assert again.in_cache(3, elastic=10) and not again.in_cache(3, elastic=11)
    np.testing.assert_array_equal(again.elastic_arrays(10)[1], big[1])  # from disk, no solve
    assert np.all(np.diff(big[0]) >= -1e-9) and big[0][0] > 0


def _bumpy() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(2)
    V = np.asarray(m.vertices) * (1 + 0.1 * np.sin(3 * np.asarray(m.vertices)[:, :1]))
    return V, np.asarray(m.faces)


def test_elastic_basis_refuses_point_clouds():
    V, _ = _bumpy()
    with pytest.raises(ValueError, match="needs a mesh"):
        elastic_basis(tfm.Shape(V, None, name="cloud"), 4)


def test_blocks_conversion():
    """One block is the adjoint conversion; a block the map preserves exactly keeps the identity."""
    g = torch.Generator().manual_seed(0)
    n = 40
    ex, ey = torch.randn(n, 6, generator=g, dtype=torch.float64), torch.randn(n, 4, generator=g, dtype=torch.float64)
    C = torch.randn(6, 6, generator=g, dtype=torch.float64)
    assert torch.equal(adjoint_blocks_to_pointmap([(C, ex, ex)]), adjoint_fmap_to_pointmap(C, ex, ex))
    eye = torch.eye(6, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
    eye = adjoint_blocks_to_pointmap([(eye[0], ex, ex), (eye[1], ey, ey)])
    assert torch.equal(eye, torch.arange(n))
    with pytest.raises(ValueError):
        adjoint_blocks_to_pointmap([])


def test_hybrid_model_trains_both_maps(sphere):
    from torchfmap.features import network_side
    from torchfmap.nn import FMapNet

    torch.manual_seed(0)
    net = FMapNet(input="xyz", k_eig=16, width=16, n_blocks=1, out_channels=16, k=8, k_elastic=6, n_soft=200)
    side = network_side(sphere, "xyz", 16, 16, k_elastic=6)
    assert side["elastic_evecs"].shape == (1, sphere.n_verts, 6)
    loss, terms = net.compute_loss({"x": side, "y": side})
    assert {"elastic_orth", "elastic_bij", "elastic_couple"} <= set(terms) and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
    with torch.no_grad():
        f = net.features(side)
        assert net.pointmap(f, f, side, side).shape == (sphere.n_verts,)
    plain = network_side(sphere, "xyz", 16, 16)  # as a point cloud's side: no shell, the Laplacian map alone
    assert not net.hybrid(plain, side)
    assert not any(name.startswith("elastic_") for name in net.compute_loss({"x": plain, "y": plain})[1])
