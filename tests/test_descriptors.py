"""Heat and wave kernel signatures and their landmark variants."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap import Shape, compute_basis, hks, landmark_hks, landmark_wks, wks
from torchfmap.descriptors import hks_times, wks_energies

K = 40


@pytest.fixture(scope="module")
def bases(make_bumpy_sphere, make_rigid):
    s = make_bumpy_sphere(3, seed=0)
    R, t = make_rigid(5)
    moved = Shape(s.verts @ R.T + t, s.faces)
    other = make_bumpy_sphere(3, seed=1)  # same vertex count, different geometry
    return {
        "s": (s, compute_basis(s, K, cache=False)),
        "moved": (moved, compute_basis(moved, K, cache=False)),
        "other": (other, compute_basis(other, K, cache=False)),
    }


def test_shapes(bases):
    s, b = bases["s"]
    n = s.n_verts
    assert hks(b.evals, b.evecs, n_times=16).shape == (n, 16)
    assert wks(b.evals, b.evecs, n_energies=24).shape == (n, 24)
    assert hks(b.evals, b.evecs, times=torch.tensor([0.01, 0.1, 1.0], dtype=torch.float64)).shape == (n, 3)
    assert hks_times(b.evals, 7).shape == (7,)
    energies, sigma = wks_energies(b.evals, 9)
    assert energies.shape == (9,) and sigma.shape == ()
    for d in (hks(b.evals, b.evecs), wks(b.evals, b.evecs)):
        assert torch.isfinite(d).all() and d.dtype == torch.float64


def test_hks_positive_and_times(bases):
    _, b = bases["s"]
    h = hks(b.evals, b.evecs, n_times=16)
    assert (h > 0).all()
    hu = hks(b.evals, b.evecs, n_times=16, scaled=False)
    assert (hu > 0).all()
    t = hks_times(b.evals, 16)
    assert torch.all(t[1:] > t[:-1])
    c = 4 * np.log(10)
    assert float(t[0]) == pytest.approx(c / float(b.evals[-1]), rel=1e-12)
    assert float(t[-1]) == pytest.approx(c / float(b.evals[1]), rel=1e-12)
    # unscaled HKS at large t tends to the constant mode 1/area; scaled: mass-weighted mean is ≈ 1/area too
    area = float(b.mass.sum())
    big = hks(b.evals, b.evecs, times=torch.tensor([1e6], dtype=torch.float64), scaled=False)
    torch.testing.assert_close(big, torch.full_like(big, 1 / area), rtol=1e-8, atol=0)
    # heat trace identity: Σ_x m_x HKS_unscaled(x, t) = Σ_i exp(-λ_i t)
    torch.testing.assert_close(b.mass @ hu, torch.exp(-b.evals[None, :] * t[:, None]).sum(1))


def test_wks_nonnegative(bases):
    _, b = bases["s"]
    w = wks(b.evals, b.evecs)
    assert (w >= 0).all()
    # scaled WKS: mass-weighted integral of each column is 1
    torch.testing.assert_close(b.mass @ w, torch.ones(w.shape[1], dtype=w.dtype))


@pytest.mark.parametrize("fn", [hks, wks])
def test_batched_equals_per_item(bases, fn):
    items = [bases["s"][1], bases["other"][1]]
    evals = torch.stack([b.evals for b in items])
    evecs = torch.stack([b.evecs for b in items])
    out = fn(evals, evecs)
    assert out.shape[0] == 2 and out.shape[1] == items[0].n
    for i, b in enumerate(items):
        torch.testing.assert_close(out[i], fn(b.evals, b.evecs), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("fn", [landmark_hks, landmark_wks])
def test_landmark_batched_equals_per_item(bases, fn):
    items = [bases["s"][1], bases["other"][1]]
    lm = torch.tensor([3, 100, 400])
    out = fn(torch.stack([b.evals for b in items]), torch.stack([b.evecs for b in items]), lm)
    for i, b in enumerate(items):
        torch.testing.assert_close(out[i], fn(b.evals, b.evecs, lm), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("fn", [hks, wks, landmark_hks, landmark_wks])
def test_rigid_motion_invariance(bases, fn):
    _, b0 = bases["s"]
    _, b1 = bases["moved"]
    args = (torch.tensor([5, 77, 300]),) if fn in (landmark_hks, landmark_wks) else ()
    d0, d1 = fn(b0.evals, b0.evecs, *args), fn(b1.evals, b1.evecs, *args)
    torch.testing.assert_close(d1, d0, rtol=1e-6, atol=1e-8 * float(d0.abs().max()))


def test_landmark_hks_shape_and_peaks(bases):
    s, b = bases["s"]
    lm = torch.tensor([0, 57, 321, 600])
    T = 6
    d = landmark_hks(b.evals, b.evecs, lm, n_times=T)
    assert d.shape == (s.n_verts, len(lm) * T)
    # column l*T + t is the heat kernel k_t(·, landmark_l): at the smallest t it peaks at the landmark
    for j, v in enumerate(lm.tolist()):
        col = d[:, j * T]
        assert int(torch.argmax(col)) == v
    # the kernel is symmetric: k_t(x, l) = k_t(l, x)
    k01 = d[int(lm[1]), 0 * T]
    k10 = d[int(lm[0]), 1 * T]
    torch.testing.assert_close(k01, k10)
    # the diagonal k_t(l, l) is the (scaled) HKS at the landmark
    h = hks(b.evals, b.evecs, times=hks_times(b.evals, T))
    torch.testing.assert_close(d[lm[2], 2 * T : 3 * T], h[lm[2]])


def test_landmark_wks_shape(bases):
    s, b = bases["s"]
    lm = torch.tensor([1, 2])
    d = landmark_wks(b.evals, b.evecs, lm, n_energies=5)
    assert d.shape == (s.n_verts, 10) and torch.isfinite(d).all()


def test_float32(bases):
    _, b = bases["s"]
    b32 = b.to(torch.float32)
    lm = torch.tensor([4, 9])
    for fn, args in ((hks, ()), (wks, ()), (landmark_hks, (lm,)), (landmark_wks, (lm,))):
        d32 = fn(b32.evals, b32.evecs, *args)
        d64 = fn(b.evals, b.evecs, *args)
        assert d32.dtype == torch.float32 and torch.isfinite(d32).all()
        torch.testing.assert_close(d32, d64.to(torch.float32), rtol=1e-3, atol=1e-4 * float(d64.abs().max()))
    b32c = compute_basis(bases["s"][0], K, dtype=torch.float32, cache=False)
    assert hks(b32c.evals, b32c.evecs).dtype == torch.float32


def test_gradients_flow(bases):
    _, b = bases["s"]
    evecs = b.evecs.clone().requires_grad_(True)
    hks(b.evals, evecs).sum().backward()
    assert evecs.grad is not None and torch.isfinite(evecs.grad).all()
