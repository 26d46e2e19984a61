"""Unsupervised functional-map losses: gradients (float64 gradcheck), explicit dense formulas,
zero at exact isometries of closed-form shapes and clearly positive for a non-isometric deformation,
reductions, and the weighted :class:`FMapLoss`.

Shapes: an icosphere (162 vertices) and a rigidly rotated, translated copy with permuted vertices
(an exact isometry: its Laplacian is a permutation of the original's), and the same sphere scaled
anisotropically into an ellipsoid (same connectivity, identity map, rescaled to the sphere's area).
With ``k = 4`` (l = 0, 1) or ``k = 9`` (l = 0, 1, 2) the basis holds complete eigenspaces, so the
ground-truth map is exactly orthogonal; ``k = 10`` cuts the l = 3 eigenspace and it no longer is.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from torchfmap import Shape, compute_basis, cotan_stiffness
from torchfmap.fmap.convert import pointmap_to_fmap
from torchfmap.nn import losses as L

f64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rand(*shape, seed=0, g=None, requires_grad=False) -> torch.Tensor:
    g = g if g is not None else gen(seed)
    return torch.randn(*shape, generator=g, dtype=f64).requires_grad_(requires_grad)


def random_orthogonal(k: int, g: torch.Generator, B: int | None = None) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(*(() if B is None else (B,)), k, k, generator=g, dtype=f64))
    return q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[..., None, :]


def sqnorm(x: torch.Tensor) -> float:
    return float((x**2).sum())


# ---------------------------------------------------------------------------------------------
# closed-form shapes


@pytest.fixture(scope="module")
def spheres(make_icosphere, make_rigid):
    """Sphere X, its rigid permuted copy Y (p2p_yx = perm), an equal-area ellipsoid E (identity map); k = 10 bases."""
    X = make_icosphere(2)
    n = X.n_verts
    R, t = make_rigid(3)
    perm = np.random.default_rng(3).permutation(n)  # Y vertex i is X vertex perm[i]
    Y = Shape(X.verts[perm] @ R.T + t, np.argsort(perm)[X.faces], name="rotated")
    ev = X.verts * np.array([1.0, 0.7, 0.5])
    E = Shape(ev, X.faces.copy(), name="ellipsoid")
    E = Shape(ev * np.sqrt(X.area() / E.area()), X.faces.copy(), name="ellipsoid")
    bases = {name: compute_basis(s, 10, cache=False) for name, s in (("X", X), ("Y", Y), ("E", E))}
    return dict(X=X, Y=Y, E=E, perm=torch.as_tensor(perm), bases=bases, n=n)


def gt_maps(spheres, k: int):
    bx, by, be = (spheres["bases"][s].truncate(k) for s in "XYE")
    C_iso = pointmap_to_fmap(spheres["perm"], bx.evecs, by.evecs, by.mass)[None]
    ident = torch.arange(spheres["n"])
    C_ell = pointmap_to_fmap(ident, bx.evecs, be.evecs, be.mass)[None]
    C_ell_back = pointmap_to_fmap(ident, be.evecs, bx.evecs, bx.mass)[None]
    return bx, by, be, C_iso, C_ell, C_ell_back


@pytest.mark.parametrize("k", [4, 9])
def test_losses_vanish_at_exact_isometry(spheres, k):
    bx, by, _, C, _, _ = gt_maps(spheres, k)
    # the spectra agree (same intrinsic mesh) and C is block diagonal and orthogonal
    torch.testing.assert_close(bx.evals, by.evals, rtol=1e-8, atol=1e-8)
    assert L.orthogonality_loss(C) < 1e-12
    Q = random_orthogonal(k, gen(1))[None]
    lap_ref = L.laplacian_commutativity_loss(Q, bx.evals[None], by.evals[None])
    lap = L.laplacian_commutativity_loss(C, bx.evals[None], by.evals[None])
    assert lap_ref > 1.0 and lap < 1e-12 * lap_ref
    assert L.bijectivity_loss(C, C.transpose(-1, -2)) < 1e-12
    assert L.bijectivity_loss(C, C.transpose(-1, -2), both=False) < 1e-12
    # the map back (X vertex perm[i] → Y vertex i) is the transpose of C
    C_yx = pointmap_to_fmap(torch.argsort(spheres["perm"]), by.evecs, bx.evecs, bx.mass)[None]
    torch.testing.assert_close(C_yx, C.transpose(-1, -2), rtol=1e-9, atol=1e-9)
    assert L.bijectivity_loss(C, C_yx) < 1e-12
    assert L.coupling_loss(C, C_yx.transpose(-1, -2)) < 1e-12


def test_cut_eigenspace_breaks_orthogonality(spheres):
    """k = 10 keeps one function of the 7-dimensional l = 3 eigenspace: C_gt is no longer orthogonal."""
    _, _, _, C, _, _ = gt_maps(spheres, 10)
    assert L.orthogonality_loss(C) > 0.1


@pytest.mark.parametrize("k", [4, 9])
def test_losses_positive_for_non_isometric_deformation(spheres, k):
    bx, _, be, C_iso, C, C_back = gt_maps(spheres, k)
    # measured (k = 4 / 9): orthogonality 0.030 / 0.12, Laplacian 0.05 / 0.044 of Σλ², bijectivity 0.060 / 0.24
    orth, orth_iso = float(L.orthogonality_loss(C)), float(L.orthogonality_loss(C_iso))
    assert orth > 0.01 and orth > 1e10 * orth_iso
    lap = float(L.laplacian_commutativity_loss(C, bx.evals[None], be.evals[None]))
    assert lap > 1e-2 * float(be.evals[:k].square().sum())
    assert L.bijectivity_loss(C, C.transpose(-1, -2)) > 0.02
    # the true inverse map is better than the transpose, yet still not exact in a truncated basis
    assert 0 < L.bijectivity_loss(C, C_back) < L.bijectivity_loss(C, C.transpose(-1, -2))


# ---------------------------------------------------------------------------------------------
# explicit formulas


@pytest.mark.parametrize("ky,kx", [(5, 8), (8, 5), (6, 6)])
def test_laplacian_commutativity_rectangular_matches_dense(ky, kx):
    g = gen(10)
    B = 2
    C = rand(B, ky, kx, g=g)
    ex = torch.rand(B, 10, generator=g, dtype=f64).cumsum(-1)  # longer than k_x and k_y: sliced
    ey = torch.rand(B, 10, generator=g, dtype=f64).cumsum(-1)
    out = L.laplacian_commutativity_loss(C, ex, ey, reduction="none")
    assert out.shape == (B,)
    for b in range(B):
        dense = C[b] @ torch.diag(ex[b, :kx]) - torch.diag(ey[b, :ky]) @ C[b]
        assert abs(float(out[b]) - sqnorm(dense)) < 1e-10 * max(1.0, sqnorm(dense))


@pytest.mark.parametrize("ky,kx", [(5, 8), (8, 5)])
def test_orthogonality_and_bijectivity_match_dense(ky, kx):
    g = gen(11)
    C_xy, C_yx = rand(2, ky, kx, g=g), rand(2, kx, ky, g=g)
    orth = L.orthogonality_loss(C_xy, reduction="none")
    bij = L.bijectivity_loss(C_xy, C_yx, reduction="none")
    bij1 = L.bijectivity_loss(C_xy, C_yx, reduction="none", both=False)
    for b in range(2):
        assert abs(float(orth[b]) - sqnorm(C_xy[b].T @ C_xy[b] - torch.eye(kx, dtype=f64))) < 1e-9
        one = sqnorm(C_yx[b] @ C_xy[b] - torch.eye(kx, dtype=f64))
        two = sqnorm(C_xy[b] @ C_yx[b] - torch.eye(ky, dtype=f64))
        assert abs(float(bij1[b]) - one) < 1e-9 * one
        assert abs(float(bij[b]) - (one + two)) < 1e-9 * (one + two)


def test_descriptor_commutativity():
    g = gen(12)
    B, nf, k = 2, 3, 6
    C = random_orthogonal(k, g, B=B)
    S = rand(B, nf, k, k, g=g)
    ops_x = S + S.transpose(-1, -2)  # multiplicative operators are symmetric
    ops_y = C[:, None] @ ops_x @ C[:, None].transpose(-1, -2)
    assert L.descriptor_commutativity_loss(C, ops_x, ops_y) < 1e-20
    # otherwise: the explicit sum over descriptors, for a rectangular map too
    ky, kx = 4, 6
    C2 = rand(B, ky, kx, g=g)
    oy = rand(B, nf, ky, ky, g=g)
    out = L.descriptor_commutativity_loss(C2, ops_x, oy, reduction="none")
    for b in range(B):
        ref = sum(sqnorm(C2[b] @ ops_x[b, f] - oy[b, f] @ C2[b]) for f in range(nf))
        assert ref > 1.0 and abs(float(out[b]) - ref) < 1e-10 * ref


def test_coupling_loss():
    g = gen(13)
    C = rand(2, 4, 5, g=g)
    assert float(L.coupling_loss(C, C.clone())) == 0.0
    D = rand(2, 4, 5, g=g)
    out = L.coupling_loss(C, D, reduction="none")
    for b in range(2):
        assert abs(float(out[b]) - sqnorm(C[b] - D[b])) < 1e-10


@pytest.fixture(scope="module")
def small_stiffness(make_icosphere):
    s = make_icosphere(1)  # 42 vertices
    W = cotan_stiffness(s.verts, s.faces).tocoo()
    dense = torch.as_tensor(W.toarray(), dtype=f64)
    sparse = torch.sparse_coo_tensor(np.vstack([W.row, W.col]), W.data, W.shape, dtype=f64, check_invariants=True).coalesce()
    return s, dense, sparse


def test_dirichlet_loss_matches_dense_trace(small_stiffness):
    s, W, Ws = small_stiffness
    g = gen(14)
    Fm = rand(2, s.n_verts, 3, g=g)
    out = L.dirichlet_loss(Fm, W, reduction="none")
    out_sparse = L.dirichlet_loss(Fm, Ws, reduction="none")
    W2 = 2.0 * W
    out_list = L.dirichlet_loss(Fm, [W, W2], reduction="none")
    for b in range(2):
        ref = float(torch.trace(Fm[b].T @ W @ Fm[b]))
        assert ref > 0
        assert abs(float(out[b]) - ref) < 1e-10 * ref
        assert abs(float(out_sparse[b]) - ref) < 1e-10 * ref
    assert abs(float(out_list[1]) - 2.0 * float(out[1])) < 1e-10 * float(out[1])
    # constant functions have zero Dirichlet energy
    const = torch.ones(2, s.n_verts, 3, dtype=f64) * torch.tensor([1.0, -2.0, 3.5], dtype=f64)
    assert float(L.dirichlet_loss(const, W).abs()) < 1e-10
    assert float(L.dirichlet_loss(const, Ws).abs()) < 1e-10


def test_dirichlet_loss_smooth_map_beats_scrambled(small_stiffness):
    """Pulled-back coordinates under the identity are smoother than under a random permutation."""
    s, W, _ = small_stiffness
    xyz = torch.as_tensor(s.verts, dtype=f64)
    scrambled = xyz[torch.randperm(s.n_verts, generator=gen(15))]
    assert L.dirichlet_loss(xyz[None], W) < 0.5 * L.dirichlet_loss(scrambled[None], W)


# ---------------------------------------------------------------------------------------------
# gradients


def test_gradcheck_orthogonality():
    assert gradcheck(L.orthogonality_loss, (rand(2, 4, 5, seed=20, requires_grad=True),))


@pytest.mark.parametrize("ky,kx", [(3, 5), (5, 3)])
def test_gradcheck_laplacian_commutativity(ky, kx):
    g = gen(21)
    C = rand(2, ky, kx, g=g, requires_grad=True)
    ex = torch.rand(2, 6, generator=g, dtype=f64).cumsum(-1).requires_grad_()
    ey = torch.rand(2, 6, generator=g, dtype=f64).cumsum(-1).requires_grad_()
    assert gradcheck(L.laplacian_commutativity_loss, (C, ex, ey))
    assert gradcheck(lambda *a: L.laplacian_commutativity_loss(*a, mask="resolvent"), (C, ex, ey))


def test_resolvent_laplacian_loss_is_scale_free_and_vanishes_on_isometries():
    """The resolvent form reads eigenvalues normalised by the largest: scaling both spectra (a change
    of area units) leaves it unchanged, and the identity between equal spectra costs nothing."""
    g = gen(22)
    C = rand(2, 6, 6, g=g)
    ex = torch.rand(2, 6, generator=g, dtype=f64).cumsum(-1)
    ey = torch.rand(2, 6, generator=g, dtype=f64).cumsum(-1)
    res = L.laplacian_commutativity_loss(C, ex, ey, mask="resolvent", reduction="none")
    assert torch.allclose(res, L.laplacian_commutativity_loss(C, 1e3 * ex, 1e3 * ey, mask="resolvent",
                                                              reduction="none"), rtol=1e-12)
    assert torch.allclose(L.laplacian_commutativity_loss(C, 1e3 * ex, 1e3 * ey, reduction="none"),
                          1e6 * L.laplacian_commutativity_loss(C, ex, ey, reduction="none"), rtol=1e-12)
    eye = torch.eye(6, dtype=f64).expand(2, 6, 6)
    assert float(L.laplacian_commutativity_loss(eye, ex, ex, mask="resolvent")) < 1e-24
    assert float(res.min()) > 0
    with pytest.raises(ValueError, match="unknown mask"):
        L.laplacian_commutativity_loss(C, ex, ey, mask="ratio")


@pytest.mark.parametrize("both", [True, False])
def test_gradcheck_bijectivity(both):
    g = gen(22)
    C_xy, C_yx = rand(2, 3, 4, g=g, requires_grad=True), rand(2, 4, 3, g=g, requires_grad=True)
    assert gradcheck(lambda a, b: L.bijectivity_loss(a, b, both=both), (C_xy, C_yx))


def test_gradcheck_descriptor_commutativity():
    g = gen(23)
    C = rand(2, 3, 4, g=g, requires_grad=True)
    ox, oy = rand(2, 2, 4, 4, g=g, requires_grad=True), rand(2, 2, 3, 3, g=g, requires_grad=True)
    assert gradcheck(L.descriptor_commutativity_loss, (C, ox, oy))


def test_gradcheck_coupling():
    g = gen(24)
    assert gradcheck(L.coupling_loss, (rand(2, 3, 4, g=g, requires_grad=True), rand(2, 3, 4, g=g, requires_grad=True)))


def test_gradcheck_dirichlet(small_stiffness):
    s, W, Ws = small_stiffness
    Fm = rand(2, s.n_verts, 2, seed=25, requires_grad=True)
    Wg = W.clone().requires_grad_()
    assert gradcheck(L.dirichlet_loss, (Fm, Wg))
    assert gradcheck(lambda f: L.dirichlet_loss(f, Ws), (Fm,))


def test_gradcheck_fmap_loss():
    g = gen(26)
    C_xy, C_yx = rand(2, 3, 4, g=g, requires_grad=True), rand(2, 4, 3, g=g, requires_grad=True)
    Cs_xy, Cs_yx = rand(2, 3, 4, g=g, requires_grad=True), rand(2, 4, 3, g=g, requires_grad=True)
    ex = torch.rand(2, 4, generator=g, dtype=f64).cumsum(-1).requires_grad_()
    ey = torch.rand(2, 3, generator=g, dtype=f64).cumsum(-1).requires_grad_()
    loss = L.FMapLoss(w_bij=1.0, w_orth=0.5, w_lap=1e-2, w_couple=2.0)
    assert gradcheck(lambda *a: loss(*a)[0], (C_xy, C_yx, ex, ey, Cs_xy, Cs_yx))


# ---------------------------------------------------------------------------------------------
# reductions and the combined loss


def _loss_calls(g):
    C, C2 = rand(3, 4, 5, g=g), rand(3, 5, 4, g=g)
    ex, ey = torch.rand(3, 5, generator=g, dtype=f64), torch.rand(3, 4, generator=g, dtype=f64)
    ox, oy = rand(3, 2, 5, 5, g=g), rand(3, 2, 4, 4, g=g)
    W = torch.eye(6, dtype=f64) * 2 - 1
    return {
        "orthogonality": lambda r: L.orthogonality_loss(C, reduction=r),
        "laplacian": lambda r: L.laplacian_commutativity_loss(C, ex, ey, reduction=r),
        "bijectivity": lambda r: L.bijectivity_loss(C, C2, reduction=r),
        "descriptor": lambda r: L.descriptor_commutativity_loss(C, ox, oy, reduction=r),
        "coupling": lambda r: L.coupling_loss(C, C * 0.5, reduction=r),
        "dirichlet": lambda r: L.dirichlet_loss(rand(3, 6, 2, seed=1), W, reduction=r),
    }


@pytest.mark.parametrize("name", ["orthogonality", "laplacian", "bijectivity", "descriptor", "coupling", "dirichlet"])
def test_reductions(name):
    call = _loss_calls(gen(30))[name]
    per_item = call("none")
    assert per_item.shape == (3,)
    assert (per_item != 0).all()
    torch.testing.assert_close(call("sum"), per_item.sum())
    torch.testing.assert_close(call("mean"), per_item.mean())
    assert call("mean").dim() == 0
    with pytest.raises(ValueError, match="reduction"):
        call("max")


def test_fmap_loss_total_and_terms():
    g = gen(31)
    C_xy, C_yx = rand(2, 3, 4, g=g, requires_grad=True), rand(2, 4, 3, g=g, requires_grad=True)
    Cs_xy, Cs_yx = rand(2, 3, 4, g=g), rand(2, 4, 3, g=g)
    ex, ey = torch.rand(2, 4, generator=g, dtype=f64), torch.rand(2, 3, generator=g, dtype=f64)
    w = dict(w_bij=1.5, w_orth=0.5, w_lap=0.1, w_couple=2.0)
    total, terms = L.FMapLoss(**w)(C_xy, C_yx, ex, ey, Cs_xy, Cs_yx)
    expected = {
        "bij": L.bijectivity_loss(C_xy, C_yx),
        "orth": L.orthogonality_loss(C_xy) + L.orthogonality_loss(C_yx),
        "lap": L.laplacian_commutativity_loss(C_xy, ex, ey) + L.laplacian_commutativity_loss(C_yx, ey, ex),
        "couple": L.coupling_loss(C_xy, Cs_xy) + L.coupling_loss(C_yx, Cs_yx),
    }
    assert set(terms) == set(expected)
    for key, val in expected.items():
        torch.testing.assert_close(terms[key], val.detach())
        assert not terms[key].requires_grad
    ref_total = 1.5 * expected["bij"] + 0.5 * expected["orth"] + 0.1 * expected["lap"] + 2.0 * expected["couple"]
    torch.testing.assert_close(total, ref_total)
    assert total.requires_grad
    total.backward()
    assert C_xy.grad is not None and C_yx.grad is not None

    # zero weights skip their terms entirely (no evals needed when w_lap = 0: the default)
    total2, terms2 = L.FMapLoss(w_bij=0.0, w_orth=1.0, w_couple=0.0)(C_xy, C_yx, C_soft_xy=Cs_xy)
    assert set(terms2) == {"orth"}
    torch.testing.assert_close(total2, expected["orth"])
    # coupling is skipped without a soft map, and one direction is enough
    _, terms3 = L.FMapLoss()(C_xy, C_yx)
    assert set(terms3) == {"bij", "orth"}
    _, terms4 = L.FMapLoss()(C_xy, C_yx, C_soft_xy=Cs_xy)
    torch.testing.assert_close(terms4["couple"], L.coupling_loss(C_xy, Cs_xy).detach())
    # the self-refinement term reads its targets like the coupling, and sends them no gradient
    Cr_xy, Cr_yx = rand(2, 3, 4, g=g, requires_grad=True), rand(2, 4, 3, g=g, requires_grad=True)
    total5, terms5 = L.FMapLoss(w_bij=0.0, w_orth=0.0, w_couple=0.0, w_refine=0.5)(
        C_xy, C_yx, C_ref_xy=Cr_xy, C_ref_yx=Cr_yx)
    assert set(terms5) == {"refine"}
    torch.testing.assert_close(total5, 0.5 * (L.coupling_loss(C_xy, Cr_xy) + L.coupling_loss(C_yx, Cr_yx)))
    total5.backward()
    assert Cr_xy.grad is None and Cr_yx.grad is None


def test_fmap_loss_zero_at_isometry(spheres):
    bx, by, _, C, _, _ = gt_maps(spheres, 9)
    C_yx = C.transpose(-1, -2)
    total, terms = L.FMapLoss(w_lap=1.0)(C, C_yx, bx.evals[None], by.evals[None], C_soft_xy=C.clone(), C_soft_yx=C_yx.clone())
    assert set(terms) == {"bij", "orth", "lap", "couple"}
    assert float(total) < 1e-10


def test_partial_orthogonality_loss_is_zero_on_the_slanted_identity():
    """A part's first r functions carried exactly, the others to nothing: ‖CCᵀ − diag(1_r, 0)‖² = 0;
    a map with orthonormal rows is off by the k − r missing ones; the gradient is exact."""
    from torchfmap.nn.losses import partial_orthogonality_loss

    k_p, k_f, r = 6, 8, 4
    C = torch.zeros(1, k_p, k_f, dtype=torch.float64)
    C[0, :r, :r] = torch.linalg.qr(torch.randn(r, r, dtype=torch.float64))[0]
    assert float(partial_orthogonality_loss(C, r)) < 1e-20
    Q = torch.linalg.qr(torch.randn(k_f, k_p, dtype=torch.float64))[0].T[None]  # orthonormal rows
    assert float(partial_orthogonality_loss(Q, r)) == pytest.approx(k_p - r)
    assert torch.allclose(partial_orthogonality_loss(torch.cat([C, Q]), torch.tensor([r, r]), reduction="none"),
                          torch.tensor([0.0, k_p - r], dtype=torch.float64), atol=1e-12)
    X = torch.randn(2, k_p, k_f, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: partial_orthogonality_loss(c, 3), (X,))
