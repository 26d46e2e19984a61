"""Differentiable functional-map layers: gradients (float64 gradcheck), contracts, agreement with the
classical solver and an explicit per-row reference, chunked vs dense soft maps, padding, and a
real-data check on FAUST_r (skipped when the data is absent).

Conventions (see :mod:`torchfmap`): ``C_xy`` is ``[B, k_y, k_x]``, ``p2p_yx`` ``[n_y]`` sends Y
vertices to X vertices, ``C_xy = Φ_y⁺ Π_yx Φ_x``.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck, gradgradcheck

from torchfmap.fmap.convert import pointmap_to_fmap
from torchfmap.fmap.solve import laplacian_mask, solve_fmap, solve_rowwise
from torchfmap.nn import RegularizedFMap, SoftPointMap, SpectralProjection
from torchfmap.nn import functional as F

f64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rand(*shape, seed=None, g=None, dtype=f64, requires_grad=False) -> torch.Tensor:
    g = g if g is not None else gen(0 if seed is None else seed)
    return torch.randn(*shape, generator=g, dtype=dtype).requires_grad_(requires_grad)


def spectrum(B: int, k: int, g: torch.Generator, start: float = 0.1) -> torch.Tensor:
    """Strictly positive, strictly increasing eigenvalues ``[B, k]`` (no kinks for gradcheck)."""
    return (start + (torch.rand(B, k, generator=g, dtype=f64) + 0.3).cumsum(-1)).contiguous()


def orthonormal_basis(n: int, k: int, g: torch.Generator, B: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """``evecs`` ``[B, n, k]`` with ``Φᵀ M Φ = I`` for a random positive mass ``[B, n]``."""
    mass = torch.rand(B, n, generator=g, dtype=f64) + 0.5
    q, _ = torch.linalg.qr(torch.randn(B, n, k, generator=g, dtype=f64))
    return q / mass.sqrt()[..., None], mass


def resolvent_mask_reference(ex: np.ndarray, ey: np.ndarray, gamma: float = 0.5) -> np.ndarray:
    """Ren et al. 2019 resolvent mask, written out independently: eigenvalues normalised by the largest of both."""
    scale = max(ex.max(), ey.max())
    mx, my = np.clip(ex / scale, 0, None) ** gamma, np.clip(ey / scale, 0, None) ** gamma
    zx = mx / (mx**2 + 1) + 1j / (mx**2 + 1)
    zy = my / (my**2 + 1) + 1j / (my**2 + 1)
    return np.abs(zy[:, None] - zx[None, :]) ** 2


def rowwise_reference(A: np.ndarray, Bc: np.ndarray, D: np.ndarray, lam: float) -> np.ndarray:
    """Explicit minimiser of ‖CA − Bc‖² + λ Σ D_ij C_ij², one k_x × k_x normal equation per row of C."""
    C = np.zeros((Bc.shape[0], A.shape[0]))
    for i in range(Bc.shape[0]):
        C[i] = np.linalg.solve(A @ A.T + lam * np.diag(D[i]), A @ Bc[i])
    return C


# ---------------------------------------------------------------------------------------------
# spectral_projection


def test_spectral_projection_contract_and_values():
    g = gen(1)
    feat, (evecs, mass) = rand(2, 30, 5, g=g), orthonormal_basis(30, 4, g, B=2)
    out = F.spectral_projection(feat, evecs, mass)
    assert out.shape == (2, 4, 5)
    for b in range(2):
        ref = evecs[b].numpy().T @ np.diag(mass[b].numpy()) @ feat[b].numpy()
        np.testing.assert_allclose(out[b].numpy(), ref, rtol=1e-12, atol=1e-12)
    # a function in the span is recovered exactly (Φᵀ M Φ = I)
    a = rand(2, 4, 3, g=g)
    torch.testing.assert_close(F.spectral_projection(evecs @ a, evecs, mass), a, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="vertex counts"):
        F.spectral_projection(feat[:, :29], evecs, mass)
    with pytest.raises(ValueError, match="vertex counts"):
        F.spectral_projection(feat, evecs, mass[:, :29])


def test_spectral_projection_gradcheck():
    g = gen(2)
    feat = rand(2, 7, 3, g=g, requires_grad=True)
    evecs = rand(2, 7, 4, g=g, requires_grad=True)
    mass = (torch.rand(2, 7, generator=g, dtype=f64) + 0.5).requires_grad_()
    assert gradcheck(F.spectral_projection, (feat, evecs, mass))


def test_spectral_projection_module_matches_functional():
    g = gen(3)
    feat, (evecs, mass) = rand(1, 20, 6, g=g), orthonormal_basis(20, 5, g)
    torch.testing.assert_close(SpectralProjection()(feat, evecs, mass), F.spectral_projection(feat, evecs, mass))


# ---------------------------------------------------------------------------------------------
# regularized_fmap


@pytest.mark.parametrize("mask", ["resolvent", "difference"])
def test_regularized_fmap_gradcheck(mask):
    """w.r.t. coef_x, coef_y, both spectra and λ, with k_x ≠ k_y."""
    g = gen(4)
    B, kx, ky, d = 2, 4, 3, 6
    cx, cy = rand(B, kx, d, g=g, requires_grad=True), rand(B, ky, d, g=g, requires_grad=True)
    ex, ey = spectrum(B, kx, g).requires_grad_(), spectrum(B, ky, g).requires_grad_()
    lam = torch.tensor(0.3 if mask == "resolvent" else 0.02, dtype=f64, requires_grad=True)
    fn = lambda cx, cy, ex, ey, lam: F.regularized_fmap(cx, cy, ex, ey, lam, mask)  # noqa: E731
    assert fn(cx, cy, ex, ey, lam).shape == (B, ky, kx)
    assert gradcheck(fn, (cx, cy, ex, ey, lam))


@pytest.mark.parametrize("mask", ["resolvent", "difference"])
def test_regularized_fmap_gradgradcheck(mask):
    """Double backward (create_graph) goes through the differentiable backward of the solve."""
    g = gen(5)
    cx, cy = rand(1, 4, 6, g=g, requires_grad=True), rand(1, 3, 6, g=g, requires_grad=True)
    ex, ey = spectrum(1, 4, g).requires_grad_(), spectrum(1, 3, g).requires_grad_()
    fn = lambda cx, cy, ex, ey: F.regularized_fmap(cx, cy, ex, ey, 0.1, mask)  # noqa: E731
    assert gradgradcheck(fn, (cx, cy, ex, ey))


def test_regularized_fmap_gradient_finite_at_zero_eigenvalue():
    """A first eigenvalue of exactly 0 (closed surface) must not give inf/NaN gradients w.r.t. the spectra."""
    g = gen(6)
    cx, cy = rand(1, 4, 8, g=g), rand(1, 4, 8, g=g)
    ex = torch.tensor([[0.0, 1.0, 2.0, 3.0]], dtype=f64, requires_grad=True)
    ey = torch.tensor([[0.0, 1.1, 2.2, 3.5]], dtype=f64, requires_grad=True)
    F.regularized_fmap(cx, cy, ex, ey, 0.1, "resolvent").square().sum().backward()
    assert torch.isfinite(ex.grad).all() and torch.isfinite(ey.grad).all()
    assert ey.grad[0, 1:].abs().sum() > 0


@pytest.mark.parametrize("kx,ky", [(6, 4), (4, 6), (5, 5)])
def test_regularized_fmap_recovers_consistent_map(kx, ky):
    """Consistent data (coef_y = C_true coef_x, d ≥ k) and small λ: C_xy coef_x ≈ coef_y and C_xy ≈ C_true."""
    g = gen(7)
    B, d = 2, 12
    cx = rand(B, kx, d, g=g)
    C_true = rand(B, ky, kx, g=g)
    cy = C_true @ cx
    ex, ey = spectrum(B, kx, g), spectrum(B, ky, g)
    for mask in ("resolvent", "difference"):
        C = F.regularized_fmap(cx, cy, ex, ey, 1e-9, mask=mask)
        assert C.shape == (B, ky, kx)
        torch.testing.assert_close(C @ cx, cy, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(C, C_true, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("mask", ["resolvent", "difference"])
@pytest.mark.parametrize("kx,ky,d", [(7, 5, 9), (5, 7, 9), (6, 6, 4)])
def test_regularized_fmap_matches_solve_fmap_and_loop(mask, kx, ky, d):
    """Same energy three ways: the layer, the classical solver with raw weights, an explicit per-row loop."""
    g = gen(8)
    B, lam = 2, 0.05
    cx, cy = rand(B, kx, d, g=g), rand(B, ky, d, g=g)
    ex, ey = spectrum(B, kx, g, start=0.0), spectrum(B, ky, g, start=0.0)
    ex[:, 0] = 0.0  # a closed surface's first eigenvalue
    C = F.regularized_fmap(cx, cy, ex, ey, lam, mask=mask)
    with torch.no_grad():
        C_batched = solve_fmap(cx, cy, ex, ey, w_desc=1.0, w_lap=lam, mask=mask, normalize_weights=False)
    torch.testing.assert_close(C, C_batched, rtol=1e-10, atol=1e-12)
    for b in range(B):
        C_single = solve_fmap(cx[b], cy[b], ex[b], ey[b], w_desc=1.0, w_lap=lam, mask=mask, normalize_weights=False)
        torch.testing.assert_close(C[b], C_single, rtol=1e-10, atol=1e-12)
        exn, eyn = ex[b].numpy(), ey[b].numpy()
        D = (eyn[:, None] - exn[None, :]) ** 2 if mask == "difference" else resolvent_mask_reference(exn, eyn)
        np.testing.assert_allclose(laplacian_mask(ex[b], ey[b], mask).numpy(), D, rtol=1e-12, atol=1e-14)
        ref = rowwise_reference(cx[b].numpy(), cy[b].numpy(), D, lam)
        np.testing.assert_allclose(C[b].numpy(), ref, rtol=1e-9, atol=1e-11)
        # stationarity of the energy: ∇ = 2 (CA − B) Aᵀ + 2 λ D ⊙ C = 0
        A, Bc, Cb = cx[b].numpy(), cy[b].numpy(), C[b].numpy()
        grad = (Cb @ A - Bc) @ A.T + lam * D * Cb
        assert np.abs(grad).max() < 1e-9 * max(1.0, np.abs(A @ Bc.T).max())


def test_regularized_fmap_pair_and_module():
    g = gen(9)
    cx, cy = rand(2, 6, 10, g=g), rand(2, 4, 10, g=g)
    ex, ey = spectrum(2, 6, g), spectrum(2, 4, g)
    C_xy, C_yx = F.regularized_fmap_pair(cx, cy, ex, ey, 1e-2)
    assert C_xy.shape == (2, 4, 6) and C_yx.shape == (2, 6, 4)
    torch.testing.assert_close(C_yx, F.regularized_fmap(cy, cx, ey, ex, 1e-2))
    m2 = RegularizedFMap(lam=1e-2, mask="resolvent", bidirectional=True)
    out = m2(cx, cy, ex, ey)
    torch.testing.assert_close(out[0], C_xy)
    torch.testing.assert_close(out[1], C_yx)
    m1 = RegularizedFMap(lam=1e-2, mask="difference", bidirectional=False)
    torch.testing.assert_close(m1(cx, cy, ex, ey), F.regularized_fmap(cx, cy, ex, ey, 1e-2, "difference"))


def test_regularized_fmap_module_gradcheck():
    g = gen(10)
    cx, cy = rand(1, 5, 7, g=g, requires_grad=True), rand(1, 4, 7, g=g, requires_grad=True)
    ex, ey = spectrum(1, 5, g).requires_grad_(), spectrum(1, 4, g).requires_grad_()
    module = RegularizedFMap(lam=0.1, bidirectional=True)
    assert gradcheck(lambda *a: module(*a), (cx, cy, ex, ey))


def test_regularized_fmap_errors():
    g = gen(11)
    cx, cy = rand(1, 4, 6, g=g), rand(1, 4, 5, g=g)
    ev = spectrum(1, 4, g)
    with pytest.raises(ValueError, match="descriptor counts"):
        F.regularized_fmap(cx, cy, ev, ev, 1e-2)
    with pytest.raises(ValueError, match="unknown mask"):
        F.regularized_fmap(cx, cx, ev, ev, 1e-2, mask="nope")


def test_solve_rowwise_non_positive_definite_fallback():
    """Systems that are not positive definite (here λ < 0) are still solved exactly, with correct gradients."""
    g = gen(12)
    A = rand(1, 4, 6, g=g, requires_grad=True)
    Bc = rand(1, 3, 6, g=g, requires_grad=True)
    D = torch.rand(1, 3, 4, generator=g, dtype=f64) + 0.5
    lam = -3.0 * float(torch.linalg.eigvalsh(A[0].detach() @ A[0].detach().T).max())
    C = solve_rowwise(A, Bc, D, lam)
    ref = rowwise_reference(A[0].detach().numpy(), Bc[0].detach().numpy(), D[0].numpy(), lam)
    np.testing.assert_allclose(C[0].detach().numpy(), ref, rtol=1e-10, atol=1e-12)
    assert gradcheck(lambda a, b: solve_rowwise(a, b, D, lam), (A, Bc))


def test_solve_rowwise_lu_fallback_large_k_two_threads():
    """The LU fallback at k = 160 with two threads (torch's batched CPU LU breaks there: pytorch#142815)."""
    g = gen(13)
    k, d = 160, 240
    A = rand(1, k, d, g=g).float()
    Bc = rand(1, k, d, g=g).float()
    D = torch.rand(1, k, k, generator=g, dtype=f64).float() + 0.5
    lam = -2.0 * float(torch.linalg.eigvalsh(A[0].double() @ A[0].double().T).max())  # indefinite: LU
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        C = solve_rowwise(A, Bc, D, lam)
    finally:
        torch.set_num_threads(threads)
    ref = rowwise_reference(A[0].double().numpy(), Bc[0].double().numpy(), D[0].double().numpy(), lam)
    np.testing.assert_allclose(C[0].double().numpy(), ref, rtol=2e-3, atol=2e-3 * np.abs(ref).max())


def test_regularized_fmap_float32_matches_float64():
    g = gen(13)
    cx, cy = rand(2, 30, 64, g=g), rand(2, 20, 64, g=g)
    ex, ey = spectrum(2, 30, g), spectrum(2, 20, g)
    C64 = F.regularized_fmap(cx, cy, ex, ey, 1e-3)
    C32 = F.regularized_fmap(cx.float(), cy.float(), ex.float(), ey.float(), 1e-3)
    assert C32.dtype == torch.float32
    assert float((C32.double() - C64).abs().max() / C64.abs().max()) < 1e-4


# ---------------------------------------------------------------------------------------------
# soft point maps


def _soft_inputs(g, B=2, ny=5, nx=6, d=3):
    fy, fx = rand(B, ny, d, g=g, requires_grad=True), rand(B, nx, d, g=g, requires_grad=True)
    tau = torch.tensor(0.5, dtype=f64, requires_grad=True)
    return fy, fx, tau


def test_soft_pointmap_contract():
    g = gen(20)
    fy, fx, _ = _soft_inputs(g, ny=8, nx=9, d=4)
    P = F.soft_pointmap(fy, fx, 0.1)
    assert P.shape == (2, 8, 9)
    torch.testing.assert_close(P.sum(-1), torch.ones(2, 8, dtype=f64))
    assert (P >= 0).all()
    # the largest cosine similarity gets the largest weight
    cos = torch.nn.functional.normalize(fy, dim=-1) @ torch.nn.functional.normalize(fx, dim=-1).transpose(-1, -2)
    assert torch.equal(P.argmax(-1), cos.argmax(-1))


def test_soft_pointmap_sinkhorn_is_nearly_doubly_stochastic():
    g = gen(21)
    fy, fx, _ = _soft_inputs(g, B=1, ny=10, nx=10, d=4)
    P = F.soft_pointmap(fy, fx, 0.5, sinkhorn_iters=200).detach()
    torch.testing.assert_close(P.sum(-1), torch.ones(1, 10, dtype=f64), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(P.sum(-2), torch.ones(1, 10, dtype=f64), rtol=1e-6, atol=1e-6)


def test_soft_pointmap_masks():
    g = gen(22)
    fy, fx, _ = _soft_inputs(g, B=2, ny=6, nx=7, d=3)
    mask_x = torch.ones(2, 7, dtype=torch.bool)
    mask_y = torch.ones(2, 6, dtype=torch.bool)
    mask_x[0, 5:] = False
    mask_y[1, 4:] = False
    for iters in (0, 5):
        P = F.soft_pointmap(fy, fx, 0.3, sinkhorn_iters=iters, mask_x=mask_x, mask_y=mask_y)
        assert torch.isfinite(P).all()
        assert (P[0, :, 5:] == 0).all() and (P[1, 4:, :] == 0).all()
        rows = P.sum(-1)
        torch.testing.assert_close(rows[mask_y], torch.ones_like(rows[mask_y]))
        # padding behaves like its absence: the real block equals the unpadded map
        torch.testing.assert_close(P[0, :, :5], F.soft_pointmap(fy[:1], fx[:1, :5], 0.3, sinkhorn_iters=iters)[0])
        torch.testing.assert_close(P[1, :4, :], F.soft_pointmap(fy[1:, :4], fx[1:], 0.3, sinkhorn_iters=iters)[0])


@pytest.mark.parametrize("iters", [0, 3])
@pytest.mark.parametrize("masked", [False, True])
def test_soft_pointmap_gradcheck(iters, masked):
    g = gen(23)
    fy, fx, tau = _soft_inputs(g)
    kw = {}
    if masked:
        mask_x = torch.ones(2, 6, dtype=torch.bool)
        mask_y = torch.ones(2, 5, dtype=torch.bool)
        mask_x[0, 4:] = False
        mask_y[1, 3:] = False
        kw = dict(mask_x=mask_x, mask_y=mask_y)
    fn = lambda fy, fx, tau: F.soft_pointmap(fy, fx, tau, sinkhorn_iters=iters, **kw)  # noqa: E731
    assert gradcheck(fn, (fy, fx, tau))


def test_soft_pointmap_hard_straight_through():
    g = gen(24)
    fy, fx, _ = _soft_inputs(g, B=1, ny=6, nx=8, d=4)
    P_hard = F.soft_pointmap(fy, fx, 0.2, hard=True)
    P_soft = F.soft_pointmap(fy, fx, 0.2)
    one_hot = torch.nn.functional.one_hot(P_soft.detach().argmax(-1), 8).to(f64)
    torch.testing.assert_close(P_hard.detach(), one_hot, rtol=0, atol=1e-15)  # one_hot + P − P: exact up to rounding
    w = rand(1, 6, 8, seed=99)
    (gh,) = torch.autograd.grad((P_hard * w).sum(), fx)
    (gs,) = torch.autograd.grad((P_soft * w).sum(), fx)
    torch.testing.assert_close(gh, gs)


def test_soft_pointmap_apply_gradcheck_chunked_checkpoint():
    """chunk (3) smaller than n_y (7): three chunks, each recomputed in the backward (checkpoint path)."""
    g = gen(25)
    fy, fx = rand(1, 7, 3, g=g, requires_grad=True), rand(1, 5, 3, g=g, requires_grad=True)
    f_x = rand(1, 5, 2, g=g, requires_grad=True)
    tau = torch.tensor(0.4, dtype=f64, requires_grad=True)
    fn = lambda fy, fx, f_x, tau: F.soft_pointmap_apply(fy, fx, f_x, tau, chunk=3)  # noqa: E731
    assert gradcheck(fn, (fy, fx, f_x, tau))
    out = fn(fy, fx, f_x, tau)
    assert out.shape == (1, 7, 2)
    assert out.grad_fn is not None


def test_soft_fmap_gradcheck():
    g = gen(26)
    fy, fx = rand(1, 7, 3, g=g, requires_grad=True), rand(1, 6, 3, g=g, requires_grad=True)
    evx, evy = rand(1, 6, 3, g=g, requires_grad=True), rand(1, 7, 2, g=g, requires_grad=True)
    my = (torch.rand(1, 7, generator=g, dtype=f64) + 0.5).requires_grad_()
    tau = torch.tensor(0.4, dtype=f64, requires_grad=True)
    fn = lambda fy, fx, evx, evy, my, tau: F.soft_fmap(fy, fx, evx, evy, my, tau, chunk=2)  # noqa: E731
    assert fn(fy, fx, evx, evy, my, tau).shape == (1, 2, 3)
    assert gradcheck(fn, (fy, fx, evx, evy, my, tau))


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 1e-5)])
def test_chunked_matches_dense(dtype, tol):
    """soft_pointmap_apply / soft_fmap (chunked, checkpointed) = dense Π, values and gradients."""
    g = gen(27)
    B, ny, nx, d, k = 2, 300, 250, 16, 10
    fy0, fx0 = rand(B, ny, d, g=g, dtype=dtype), rand(B, nx, d, g=g, dtype=dtype)
    evx, (evy, my) = rand(B, nx, k, g=g, dtype=dtype), orthonormal_basis(ny, 8, g, B=B)
    evy, my = evy.to(dtype), my.to(dtype)
    w = rand(B, 8, k, g=g, dtype=dtype)

    def run(chunked: bool):
        fy, fx = fy0.clone().requires_grad_(), fx0.clone().requires_grad_()
        tau = torch.tensor(0.07, dtype=dtype, requires_grad=True)
        if chunked:
            pulled = F.soft_pointmap_apply(fy, fx, evx, tau, chunk=64)
            C = F.soft_fmap(fy, fx, evx, evy, my, tau, chunk=64)
        else:
            P = F.soft_pointmap(fy, fx, tau)
            pulled = P @ evx
            C = F.pointmap_to_fmap_soft(P, evx, evy, my)
        ((C * w).sum() + pulled.square().mean()).backward()
        return pulled.detach(), C.detach(), fy.grad, fx.grad, tau.grad

    for a, b in zip(run(True), run(False)):
        scale = max(float(b.abs().max()), 1.0)
        assert float((a - b).abs().max()) <= tol * scale, (float((a - b).abs().max()), scale)
    with torch.no_grad():  # the no-grad path (no checkpointing) agrees too
        torch.testing.assert_close(
            F.soft_pointmap_apply(fy0, fx0, evx, 0.07, chunk=64), F.soft_pointmap(fy0, fx0, 0.07) @ evx, rtol=tol, atol=tol
        )


def test_chunked_masks_match_unpadded_shapes():
    """A padded batch through the chunked path with masks gives each shape's own unpadded result,
    values and gradients (padded rows zero, padded columns receive no mass)."""
    g = gen(31)
    d, k = 6, 4
    sizes = [(40, 35), (28, 22)]  # (n_y, n_x) per item; padded to (40, 35)
    feats = [(rand(1, ny, d, g=g), rand(1, nx, d, g=g), rand(1, nx, k, g=g)) for ny, nx in sizes]
    ny_max, nx_max = max(s[0] for s in sizes), max(s[1] for s in sizes)
    fy_pad = torch.randn(len(sizes), ny_max, d, generator=g, dtype=f64)  # padding is garbage, not zeros
    fx_pad = torch.randn(len(sizes), nx_max, d, generator=g, dtype=f64)
    ev_pad = torch.randn(len(sizes), nx_max, k, generator=g, dtype=f64)
    mask_y = torch.zeros(len(sizes), ny_max, dtype=torch.bool)
    mask_x = torch.zeros(len(sizes), nx_max, dtype=torch.bool)
    for b, ((ny, nx), (fy, fx, ev)) in enumerate(zip(sizes, feats)):
        fy_pad[b, :ny], fx_pad[b, :nx], ev_pad[b, :nx] = fy[0], fx[0], ev[0]
        mask_y[b, :ny], mask_x[b, :nx] = True, True
    fy_pad.requires_grad_()
    out = F.soft_pointmap_apply(fy_pad, fx_pad, ev_pad, 0.2, chunk=7, mask_x=mask_x, mask_y=mask_y)
    out.square().sum().backward()
    for b, ((ny, nx), (fy, fx, ev)) in enumerate(zip(sizes, feats)):
        fy = fy.clone().requires_grad_()
        ref = F.soft_pointmap_apply(fy, fx, ev, 0.2, chunk=7)
        ref.square().sum().backward()
        torch.testing.assert_close(out[b, :ny], ref[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(fy_pad.grad[b, :ny], fy.grad[0], rtol=1e-12, atol=1e-12)
        assert bool((out[b, ny:] == 0).all())
    dense = F.soft_pointmap(fy_pad.detach(), fx_pad, 0.2, mask_x=mask_x, mask_y=mask_y) @ ev_pad
    torch.testing.assert_close(out.detach(), dense, rtol=1e-10, atol=1e-12)


def test_soft_pointmap_module_learnable_tau():
    g = gen(28)
    fy, fx = rand(1, 9, 4, g=g), rand(1, 8, 4, g=g)
    evx, (evy, my) = rand(1, 8, 3, g=g), orthonormal_basis(9, 2, g)
    m = SoftPointMap(tau=0.1, learn_tau=True, chunk=4).double()
    assert [n for n, _ in m.named_parameters()] == ["log_tau"]
    tau = float(m.tau.detach())  # log τ is stored in float32, so τ is 0.1 to float32 precision
    assert math.isclose(tau, 0.1, rel_tol=1e-6)
    P = m(fy, fx)
    torch.testing.assert_close(P, F.soft_pointmap(fy, fx, tau))
    (P * rand(1, 9, 8, seed=5)).sum().backward()
    assert m.log_tau.grad is not None and torch.isfinite(m.log_tau.grad) and m.log_tau.grad != 0
    m.zero_grad()
    C = m.fmap(fy, fx, evx, evy, my)
    torch.testing.assert_close(C, F.pointmap_to_fmap_soft(F.soft_pointmap(fy, fx, tau), evx, evy, my))
    (C * rand(1, 2, 3, seed=6)).sum().backward()
    assert m.log_tau.grad is not None and m.log_tau.grad != 0
    # gradcheck w.r.t. log τ and the features, through the module
    lt = m.log_tau.detach().clone().requires_grad_()
    fyg, fxg = fy.clone().requires_grad_(), fx.clone().requires_grad_()
    call = torch.func.functional_call
    assert gradcheck(lambda lt, a, b: call(m, {"log_tau": lt}, (a, b)), (lt, fyg, fxg))
    fmap_fn = lambda lt, a, b: F.soft_fmap(a, b, evx, evy, my, lt.exp(), chunk=m.chunk)  # noqa: E731  (= m.fmap)
    assert gradcheck(fmap_fn, (lt, fyg, fxg))
    (g_ref,) = torch.autograd.grad((fmap_fn(lt, fy, fx) * rand(1, 2, 3, seed=6)).sum(), lt)
    torch.testing.assert_close(m.log_tau.grad, g_ref)
    fixed = SoftPointMap(tau=0.1, learn_tau=False)
    assert list(fixed.parameters()) == [] and "log_tau" in dict(fixed.named_buffers())


def test_soft_pointmap_module_sinkhorn_masks_gradcheck():
    g = gen(29)
    m = SoftPointMap(tau=0.3, sinkhorn_iters=3).double()
    fy, fx = rand(2, 5, 3, g=g, requires_grad=True), rand(2, 6, 3, g=g, requires_grad=True)
    mask_x = torch.ones(2, 6, dtype=torch.bool)
    mask_x[1, 4:] = False
    mask_y = torch.ones(2, 5, dtype=torch.bool)
    mask_y[0, 4:] = False
    lt = m.log_tau.detach().clone().requires_grad_()
    fn = lambda lt, a, b: torch.func.functional_call(m, {"log_tau": lt}, (a, b), {"mask_x": mask_x, "mask_y": mask_y})  # noqa: E731
    assert gradcheck(fn, (lt, fy, fx))


# ---------------------------------------------------------------------------------------------
# batching with padding


def test_padded_batch_matches_individual_calls():
    """Two shapes of different sizes, padded with zero mass (and junk elsewhere), give the same
    coefficients, functional maps and masked soft maps as unpadded individual calls."""
    g = gen(30)
    sizes, k, d, n_pad = (40, 55), 6, 9, 55
    bases = [orthonormal_basis(n, k, g) for n in sizes]
    feats = [rand(1, n, d, g=g) for n in sizes]
    evals = [spectrum(1, k, g) for _ in sizes]

    feat_b = rand(2, n_pad, d, g=g) * 100  # junk in the padding
    evecs_b = rand(2, n_pad, k, g=g) * 100
    mass_b = torch.zeros(2, n_pad, dtype=f64)
    mask = torch.zeros(2, n_pad, dtype=torch.bool)
    for b, n in enumerate(sizes):
        feat_b[b, :n], evecs_b[b, :n], mass_b[b, :n] = feats[b][0], bases[b][0][0], bases[b][1][0]
        mask[b, :n] = True

    coef_b = F.spectral_projection(feat_b, evecs_b, mass_b)
    coefs = [F.spectral_projection(feats[b], *bases[b]) for b in range(2)]
    for b in range(2):
        torch.testing.assert_close(coef_b[b], coefs[b][0], rtol=1e-12, atol=1e-12)

    # a pair batch: X = (shape 0, shape 1), Y = (shape 1, shape 0)
    ev_b = torch.cat(evals)
    C_b = F.regularized_fmap(coef_b, coef_b.flip(0), ev_b, ev_b.flip(0), 1e-2)
    torch.testing.assert_close(C_b[0], F.regularized_fmap(coefs[0], coefs[1], evals[0], evals[1], 1e-2)[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(C_b[1], F.regularized_fmap(coefs[1], coefs[0], evals[1], evals[0], 1e-2)[0], rtol=1e-10, atol=1e-12)

    # dense soft map with vertex masks, then its functional map through the zero-mass padding
    P_b = F.soft_pointmap(feat_b.flip(0), feat_b, 0.2, mask_x=mask, mask_y=mask.flip(0))
    Cs_b = F.pointmap_to_fmap_soft(P_b, evecs_b, evecs_b.flip(0), mass_b.flip(0))
    for b, (x, y) in enumerate(((0, 1), (1, 0))):
        P = F.soft_pointmap(feats[y], feats[x], 0.2)
        torch.testing.assert_close(P_b[b, : sizes[y], : sizes[x]], P[0])
        Cs = F.pointmap_to_fmap_soft(P, bases[x][0], bases[y][0], bases[y][1])
        torch.testing.assert_close(Cs_b[b], Cs[0], rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# real data


def _faust_gt_pointmap(faust_dir, name_x: str, name_y: str, Y_verts: np.ndarray) -> torch.Tensor:
    """Dense ``p2p_yx`` from the 5000 ground-truth samples: each Y vertex → nearest (Euclidean) Y sample → its X vertex."""
    from scipy.spatial import cKDTree

    vts_x = np.loadtxt(faust_dir / "corres" / f"{name_x}.vts", dtype=np.int64) - 1
    vts_y = np.loadtxt(faust_dir / "corres" / f"{name_y}.vts", dtype=np.int64) - 1
    _, nearest = cKDTree(Y_verts[vts_y]).query(Y_verts)
    return torch.as_tensor(vts_x[nearest])


def test_faust_regularized_fmap_recovers_ground_truth(faust_dir, tmp_path, monkeypatch):
    """Features that correspond exactly under the ground-truth map give back its functional map."""
    from torchfmap import compute_basis, load_shape

    monkeypatch.setenv("TORCHFMAP_CACHE", str(tmp_path))
    X = load_shape(faust_dir / "off" / "tr_reg_000.off")
    Y = load_shape(faust_dir / "off" / "tr_reg_001.off")
    k = 30
    bx, by = compute_basis(X, 40), compute_basis(Y, k)
    assert any(tmp_path.iterdir())  # the bases went to the temporary cache
    p2p_yx = _faust_gt_pointmap(faust_dir, "tr_reg_000", "tr_reg_001", Y.verts)
    assert p2p_yx.shape == (Y.n_verts,) and int(p2p_yx.max()) < X.n_verts
    evx, evy, my = bx.evecs[:, :k], by.evecs, by.mass
    C_gt = pointmap_to_fmap(p2p_yx, evx, evy, my)
    # sanity: a near-isometry, so C_gt is far from zero and roughly orthogonal
    assert float(torch.linalg.norm(C_gt.T @ C_gt - torch.eye(k, dtype=f64))) / math.sqrt(k) < 0.5

    g = gen(31)
    errors = {}
    for name, kf in (("in-span", k), ("beyond-span", 40)):
        # 200 smooth random functions on X with decaying spectrum; on Y their exact pull-back
        a = torch.randn(kf, 200, generator=g, dtype=f64) / (1.0 + torch.arange(kf, dtype=f64))[:, None]
        F_x = bx.evecs[:, :kf] @ a
        F_y = F_x[p2p_yx]
        cx = F.spectral_projection(F_x[None], evx[None], bx.mass[None])
        cy = F.spectral_projection(F_y[None], evy[None], my[None])
        C = F.regularized_fmap(cx, cy, bx.evals[None, :k], by.evals[None], 1e-3, mask="resolvent")[0]
        errors[name] = float(torch.linalg.norm(C - C_gt) / torch.linalg.norm(C_gt))
    # measured: ≈ 2e-5 (in span: only the λ bias) and ≈ 0.046 (10 of the 40 functions outside the basis)
    assert errors["in-span"] < 1e-3, errors
    assert errors["beyond-span"] < 0.1, errors
