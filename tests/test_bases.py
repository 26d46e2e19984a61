"""torchfmap.bases: closed forms and properties of each basis, and each one in the solve + ZoomOut."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import bumpy_sphere

import torchfmap as tfm
from torchfmap.bases import (
    BASES,
    basis,
    compressed_manifold_modes,
    coordinate_manifold_harmonics,
    hamiltonian_basis,
    localized_manifold_harmonics,
)
from torchfmap.fmap import solve_fmap, zoomout


@pytest.fixture(scope="module")
def shape() -> tfm.PreparedShape:
    return tfm.prepare(bumpy_sphere(3, seed=1), cache=False)  # 642 vertices, no symmetry


@pytest.fixture(scope="module")
def cap(shape) -> np.ndarray:
    """A spherical cap, a quarter of the surface or so."""
    return shape.verts[:, 2] > 0.1


def gram_error(b: tfm.SpectralBasis) -> float:
    G = b.evecs.T @ (b.mass[:, None] * b.evecs)
    return float((G - torch.eye(b.k, dtype=G.dtype)).abs().max())


def inside_fraction(b: tfm.SpectralBasis, region: np.ndarray) -> torch.Tensor:
    """``[k]`` share of each function's squared M-norm on the region."""
    r = torch.as_tensor(region)
    return (b.mass[r, None] * b.evecs[r] ** 2).sum(0)


def effective_area(b: tfm.SpectralBasis) -> torch.Tensor:
    """``[k]`` participation area ``(∫f²)² / ∫f⁴`` (the area for an indicator; 1 for the constant on unit area)."""
    m = b.mass[:, None]
    return (m * b.evecs**2).sum(0) ** 2 / (m * b.evecs**4).sum(0)


def test_registry_names_and_unknown(shape):
    assert set(BASES) == {"laplacian", "hamiltonian", "lmh", "cmh", "cmm", "elastic"}
    lb = basis(shape, "laplacian", 10)
    assert torch.equal(lb.evecs, shape.basis(10).evecs)
    with pytest.raises(ValueError, match="unknown basis 'nope'"):
        basis(shape, "nope", 10)


def test_cmh_reconstructs_coordinates_exactly(shape):
    k = 30
    b = coordinate_manifold_harmonics(shape, k)
    lb = shape.basis(k)
    X = torch.as_tensor(shape.verts)
    rel = lambda r: float(torch.sqrt((b.mass[:, None] * r**2).sum() / (b.mass[:, None] * X**2).sum()))
    assert rel(b.reconstruct(b.project(X)) - X) < 1e-8
    assert rel(lb.reconstruct(lb.project(X)) - X) > 1e-3  # the plain basis of the same size does not
    assert gram_error(b) < 1e-10
    # first k - 3 columns: the Laplacian eigenbasis; last 3: coordinates, evals their Rayleigh quotients
    assert torch.allclose(b.evecs[:, :k - 3], shape.basis(k - 3).evecs)
    W = shape.operators()[0]
    tail = b.evecs[:, k - 3:].numpy()
    rq = tail.T @ (W @ tail)
    assert np.allclose(rq, np.diag(b.evals[k - 3:].numpy()), atol=1e-8 * b.evals.max().item())
    # also the file's coordinates (scale and translation away): the constant is in the basis
    Y = torch.as_tensor(shape.original.verts)
    assert float((b.reconstruct(b.project(Y)) - Y).abs().max() / Y.abs().max()) < 1e-8


def test_cmh_flat_shape_keeps_k():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 20), np.linspace(0, 1, 20)), -1).reshape(-1, 2)
    faces = [[i * 20 + j, i * 20 + j + 1, (i + 1) * 20 + j] for i in range(19) for j in range(19)]
    faces += [[i * 20 + j + 1, (i + 1) * 20 + j + 1, (i + 1) * 20 + j] for i in range(19) for j in range(19)]
    s = tfm.Shape(np.c_[g, np.zeros(len(g))], np.array(faces))
    b = coordinate_manifold_harmonics(tfm.prepare(s, cache=False), 12)
    assert b.k == 12 and gram_error(b) < 1e-10  # z is constant: two coordinate columns, ten eigenfunctions


def test_hamiltonian_zero_potential_is_laplacian(shape):
    h = hamiltonian_basis(shape, 20, np.zeros(shape.n_verts))
    lb = shape.basis(20)
    assert torch.allclose(h.evals, lb.evals, rtol=1e-8, atol=1e-8)
    cross = lb.evecs.T @ (lb.mass[:, None] * h.evecs)
    assert torch.allclose(cross.abs(), torch.eye(20, dtype=cross.dtype), atol=1e-6)


def test_hamiltonian_step_localises_on_region(shape, cap):
    h = hamiltonian_basis(shape, 15, region=cap)
    assert gram_error(h) < 1e-10
    assert float(inside_fraction(h, cap).min()) > 0.9
    # an indicator of vertex indices gives the same potential as the mask
    h2 = hamiltonian_basis(shape, 15, region=np.flatnonzero(cap))
    assert torch.allclose(h2.evals, h.evals)
    # eigenvalues of L + V lie above the Laplacian's (V ≥ 0) and, for localised modes, near the region's
    assert bool((h.evals >= shape.basis(15).evals - 1e-8).all())


def test_lmh_localised_and_orthogonal_to_global(shape, cap):
    k_g = 10
    psi = localized_manifold_harmonics(shape, 12, cap, global_basis=k_g)
    phi = shape.basis(k_g)
    assert gram_error(psi) < 1e-10
    assert float((phi.evecs.T @ (phi.mass[:, None] * psi.evecs)).abs().max()) < 1e-10
    assert float(inside_fraction(psi, cap).min()) > 0.9
    both = localized_manifold_harmonics(shape, 22, cap, global_basis=phi, include_global=True)
    assert both.k == 22 and gram_error(both) < 1e-10
    assert torch.allclose(both.evecs[:, :k_g], phi.evecs)
    W = shape.operators()[0]
    e = both.evecs[:, k_g:].numpy()
    assert np.allclose(both.evals[k_g:].numpy(), np.einsum("ij,ij->j", e, W @ e))  # Dirichlet energies
    # with no global basis and the same penalty, LMH is the Hamiltonian basis of the step
    lmh0 = localized_manifold_harmonics(shape, 8, cap, global_basis=0, mu_region=500.0)
    ham = hamiltonian_basis(shape, 8, region=cap, strength=500.0)
    cross = ham.evecs.T @ (ham.mass[:, None] * lmh0.evecs)
    assert float(torch.linalg.svdvals(cross).min()) > 0.999


def test_region_errors(shape):
    with pytest.raises(ValueError, match="region is empty"):
        hamiltonian_basis(shape, 5, region=np.zeros(shape.n_verts, bool))
    with pytest.raises(ValueError, match="out of range"):
        hamiltonian_basis(shape, 5, region=np.array([0, shape.n_verts]))
    with pytest.raises(ValueError, match="exactly one of potential or region"):
        hamiltonian_basis(shape, 5)
    with pytest.raises(ValueError, match="non-negative"):
        hamiltonian_basis(shape, 5, -np.ones(shape.n_verts))


@pytest.fixture(scope="module")
def cmm(shape) -> tfm.SpectralBasis:
    return compressed_manifold_modes(shape, 20, mu=300.0)


def test_cmm_orthonormal_sparse_localised(shape, cmm):
    assert gram_error(cmm) < 1e-8
    E = cmm.evecs.abs()
    assert float((E < 1e-3 * E.max(0).values).double().mean()) > 0.5  # most entries ~0
    lb = shape.basis(20)
    assert float(effective_area(cmm).median()) < 0.25 * float(effective_area(lb).median())
    assert bool((cmm.evals[1:] >= cmm.evals[:-1]).all())


def test_cmm_small_mu_spans_laplacian_eigenspace(shape, cmm):
    k = 16  # the bumped sphere's harmonics of degree ≤ 3: a clear gap above
    lb = shape.basis(k)
    overlap = lambda b: float((lb.evecs.T @ (lb.mass[:, None] * b.evecs)).pow(2).sum() / k)
    near = compressed_manifold_modes(shape, k, mu=1.0, max_iter=400)
    far = compressed_manifold_modes(shape, k, mu=300.0, max_iter=400)
    assert overlap(near) > 0.99
    assert overlap(far) < overlap(near) - 0.02


def _permuted(s: tfm.Shape, seed: int = 0) -> tuple[tfm.Shape, np.ndarray]:
    """``(copy, perm)``: copy vertex ``i`` is vertex ``perm[i]`` of ``s``."""
    perm = np.random.default_rng(seed).permutation(s.n_verts)
    inv = np.argsort(perm)
    return tfm.Shape(s.verts[perm], inv[s.faces]), perm


@pytest.mark.parametrize("name", ["laplacian", "cmh", "lmh", "hamiltonian", "cmm"])
def test_each_basis_recovers_a_permutation(shape, cap, name):
    Y_shape, perm = _permuted(shape.original)
    X, Y = shape, tfm.prepare(Y_shape, cache=False)
    k_init, k = 10, 30
    opts = {"laplacian": ({}, {}), "cmh": ({}, {}), "cmm": ({"mu": 300.0, "max_iter": 400},) * 2,
            "lmh": ({"region": cap, "global_basis": 20, "include_global": True},
                    {"region": cap[perm], "global_basis": 20, "include_global": True}),
            "hamiltonian": ({"region": cap}, {"region": cap[perm]})}[name]
    bx, by = basis(X, name, k, **opts[0]), basis(Y, name, k, **opts[1])
    dx, dy = X.descriptors("wks", 50, 1, 30), Y.descriptors("wks", 50, 1, 30)
    bx0, by0 = bx.truncate(k_init), by.truncate(k_init)
    C = solve_fmap(bx0.project(dx), by0.project(dy), bx0.evals, by0.evals)
    _, p2p = zoomout(C, bx.evecs, by.evecs, by.mass, k, 2, return_p2p=True)
    hit = p2p.numpy() == perm  # Y vertex i is X vertex perm[i]
    where = cap[perm] if name == "hamiltonian" else np.ones(Y.n_verts, bool)  # a localised basis maps its region
    assert hit[where].mean() > 0.95


def test_cmm_kept_in_the_cache(tmp_cache):
    p = tfm.prepare(bumpy_sphere(2, seed=2))  # 162 vertices, cache on (the test's own folder)
    a = compressed_manifold_modes(p, 8, mu=100.0, max_iter=200)
    assert len(list(tmp_cache.glob(f"{p.key}-cmm-*.npz"))) == 1
    b = compressed_manifold_modes(tfm.prepare(bumpy_sphere(2, seed=2)), 8, mu=100.0, max_iter=200)
    assert torch.equal(a.evecs, b.evecs)
    c = compressed_manifold_modes(p, 8, mu=50.0, max_iter=200)  # another option: another entry
    assert len(list(tmp_cache.glob(f"{p.key}-cmm-*.npz"))) == 2 and not torch.equal(a.evecs, c.evecs)
