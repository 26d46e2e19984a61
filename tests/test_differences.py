"""Shape differences (Rustamov et al. 2013): closed forms, distortion regions, shape-space features."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap import PreparedShape, Shape
from torchfmap.analysis import (
    area_ratio,
    difference_eigenpairs,
    difference_features,
    distortion_functions,
    render_functions,
    shape_space,
)
from torchfmap.fmap import (
    pointmap_to_fmap,
    shape_difference_area,
    shape_difference_conformal,
)

K = 30


def _basis(shape: Shape, k: int = K):
    # Not normalised: the scale of Y relative to X is what the area difference must see.
    return PreparedShape(shape, normalize=False, cache=False).basis(k)


@pytest.fixture(scope="module")
def base(make_bumpy_sphere):
    """A shape without symmetries (simple spectrum), 2562 vertices: the sparse eigensolver's path."""
    X = make_bumpy_sphere(4)
    return X, _basis(X)


def _copy(X: Shape, s: float, seed: int, make_rigid) -> tuple[Shape, torch.Tensor]:
    """``s`` times a rigid motion of X with its vertices renumbered, and ``p2p_yx`` (Y → X)."""
    R, t = make_rigid(seed)
    perm = np.random.default_rng(seed).permutation(X.n_verts)  # Y's vertex i is X's vertex perm[i]
    Y = Shape((s * X.verts @ R.T + t)[perm], np.argsort(perm)[X.faces])
    return Y, torch.as_tensor(perm)


def _fmap(p2p_yx: torch.Tensor, bx, by) -> torch.Tensor:
    """``C_xy`` ``[k_y, k_x]``: ``Φ_y⁺ Π_yx Φ_x`` with Y's mass, the convention of algebra.py."""
    return pointmap_to_fmap(p2p_yx, bx.evecs, by.evecs, by.mass)


@pytest.mark.parametrize("s", [1.0, 2.5, 0.6])
def test_similarity_closed_forms(base, make_rigid, s):
    X, bx = base
    Y, p2p = _copy(X, s, seed=3, make_rigid=make_rigid)
    by = _basis(Y)
    C = _fmap(p2p, bx, by)
    I = torch.eye(K, dtype=C.dtype)
    V = shape_difference_area(C)
    R = shape_difference_conformal(C, bx.evals, by.evals)
    rel = lambda A, B: float((A - B).norm() / B.norm())
    assert rel(V, s**2 * I) < 1e-3  # areas scale by s²
    assert rel(R[1:, 1:], I[1:, 1:]) < 1e-3  # Dirichlet energy is scale-invariant in 2-D
    # The constant mode has no Dirichlet energy: row 0 of R is zero by construction, column 0 ≈ 0.
    assert float(R[0].abs().max()) == 0.0
    assert float(R[1:, 0].abs().max()) < 1e-3
    ratio = area_ratio(V, bx.evecs)
    assert float((ratio - s**2).abs().max()) < 1e-3 * s**2


def test_direction_matters(base, make_rigid):
    """The map taken the other way (Y → X with X's mass) sees the inverse scaling: 1/s²."""
    X, bx = base
    s = 2.0
    Y, p2p_yx = _copy(X, s, seed=4, make_rigid=make_rigid)
    by = _basis(Y)
    p2p_xy = torch.argsort(p2p_yx)
    V_yx = shape_difference_area(_fmap(p2p_xy, by, bx))
    assert torch.allclose(V_yx, torch.eye(K, dtype=V_yx.dtype) / s**2, atol=1e-3 / s**2)


def _inflate(X: Shape, centre: np.ndarray, amount: float) -> tuple[Shape, np.ndarray]:
    """X with a cap around the unit direction ``centre`` pushed out radially (areas grow there)."""
    u = X.verts / np.linalg.norm(X.verts, axis=1, keepdims=True)
    bump = np.exp(-6.0 * np.sum((u - centre) ** 2, axis=1))
    return Shape(X.verts * (1.0 + amount * bump)[:, None], X.faces), bump


def test_area_ratio_and_distortion_region(base):
    X, bx = base
    Y, bump = _inflate(X, np.array([0.0, 0.0, 1.0]), 0.5)
    # k_y = 2 k_x: with k_y = k_x the truncated C loses the high modes' energy (smallest eigenvalue
    # of V 0.77 here instead of 0.9994, the value of the pointwise limit Φ_xᵀ M_y Φ_x).
    by = _basis(Y, 2 * K)
    C = _fmap(torch.arange(X.n_verts), bx, by)
    V = shape_difference_area(C)
    ratio = area_ratio(V, bx.evecs)
    # Closed form: ∫_X ρ dA_X = area(Y) whatever k (the constant mode is carried exactly).
    assert float((ratio * bx.mass).sum()) == pytest.approx(float(by.mass.sum()), rel=1e-9)
    # And ρ is the per-vertex area ratio seen through X's k modes: in the pointwise limit
    # (V = Φ_xᵀ M_y Φ_x) exactly its projection Φ_x Φ_xᵀ M_x (m_y / m_x).
    low_pass = bx.evecs @ bx.project(by.mass / bx.mass)
    err = ((ratio - low_pass) ** 2 * bx.mass).sum().sqrt() / ((low_pass**2 * bx.mass).sum().sqrt())
    assert float(err) < 1e-2
    vals, funcs = distortion_functions(V, bx.evecs, 2)
    assert float(vals[0]) > 1.5  # the cap is enlarged...
    f2 = funcs[:, 0] ** 2 * bx.mass
    assert float(f2.sum()) == pytest.approx(1.0, abs=1e-8)  # unit L² norm
    cap = torch.as_tensor(bump > 0.1)  # 7 % of the area
    assert float(f2[cap].sum()) > 0.8  # ...and the leading function lives on it (measured 0.85)
    # A radial inflation is nearly conformal: the conformal difference stays close to I.
    R = shape_difference_conformal(C, bx.evals, by.evals)
    vals_c, funcs_c = distortion_functions(R, bx.evecs, 1, evals_x=bx.evals)
    assert funcs_c.shape == (X.n_verts, 1) and 0.9 < float(vals_c[0]) < 1.1


def test_eigenpairs_of_synthetic_differences():
    torch.manual_seed(0)
    k = 8
    Q, _ = torch.linalg.qr(torch.randn(k, k, dtype=torch.float64))
    mu = torch.tensor([1.0, 0.9, 1.05, 3.0, 0.2, 1.5, 0.99, 1.01], dtype=torch.float64)
    vals, vecs = difference_eigenpairs(Q @ torch.diag(mu) @ Q.T)
    order = torch.argsort(mu.log().abs(), descending=True)
    assert torch.allclose(vals, mu[order])
    assert torch.allclose((vecs.T @ Q[:, order]).abs(), torch.eye(k, dtype=vals.dtype), atol=1e-10)
    # Conformal: R = Λ⁺ S with S = Λ^{1/2} Q' diag(μ') Q'ᵀ Λ^{1/2} on the non-constant modes.
    lam = torch.cat([torch.zeros(1), torch.linspace(1.0, 9.0, k - 1)]).double()
    Q2, _ = torch.linalg.qr(torch.randn(k - 1, k - 1, dtype=torch.float64))
    mu2 = torch.linspace(0.5, 2.5, k - 1, dtype=torch.float64)
    S = torch.zeros(k, k, dtype=torch.float64)
    S[1:, 1:] = lam[1:].sqrt()[:, None] * (Q2 @ torch.diag(mu2) @ Q2.T) * lam[1:].sqrt()[None, :]
    inv = torch.where(lam > 0, 1.0 / lam.clamp_min(1e-300), torch.zeros_like(lam))
    R = inv[:, None] * S
    vals, vecs = difference_eigenpairs(R, evals_x=lam)
    assert torch.allclose(vals.sort().values, mu2)
    assert torch.allclose(R @ vecs, vecs * vals, atol=1e-10)  # eigenvectors of R itself
    assert float(vecs[0].abs().max()) == 0.0 and torch.allclose(vecs.norm(dim=0), torch.ones(k - 1, dtype=vals.dtype))


def test_features_are_log_euclidean():
    torch.manual_seed(1)
    k = 6
    A = torch.randn(3, k, k, dtype=torch.float64)
    logs = 0.3 * (A + A.transpose(-1, -2))
    lam, Q = torch.linalg.eigh(logs)
    V = (Q * lam.exp()[:, None, :]) @ Q.transpose(-1, -2)  # SPD with a known logarithm
    F = difference_features(V)
    assert F.shape == (3, k * (k + 1) // 2)
    for i in range(3):
        for j in range(3):
            assert float((F[i] - F[j]).norm()) == pytest.approx(float((logs[i] - logs[j]).norm()), rel=1e-9)
    assert torch.allclose(difference_features(torch.linalg.inv(V)), -F, atol=1e-9)  # a map and its inverse
    assert torch.allclose(difference_features(torch.eye(k, dtype=torch.float64)), torch.zeros(1, F.shape[1],
                          dtype=torch.float64))
    lin = difference_features(V, log=False)
    assert float(lin[0].norm()) == pytest.approx(float((V[0] - torch.eye(k, dtype=V.dtype)).norm()), rel=1e-12)


def test_shape_space_is_classical_mds():
    torch.manual_seed(2)
    F = torch.randn(10, 2, dtype=torch.float64) @ torch.randn(2, 15, dtype=torch.float64)  # rank 2
    coords, explained = shape_space(F, 2)
    assert float(explained.sum()) == pytest.approx(1.0, abs=1e-12)
    assert torch.allclose(torch.cdist(coords, coords), torch.cdist(F, F), atol=1e-9)
    with pytest.raises(ValueError, match="dim must be between 1 and 9"):
        shape_space(F, 10)


def test_render_functions_writes_a_picture(tmp_path, make_icosphere):
    from matplotlib.image import imread

    s = make_icosphere(2)
    out = tmp_path / "f.png"
    render_functions(s, np.stack([s.verts[:, 0], s.verts[:, 1] ** 2], 1), out, titles=["x", "y²"], azimuths=(0, 90))
    img = imread(out)
    assert img.shape[0] > 100 and img[..., :3].std() > 0.05
    with pytest.raises(ValueError, match="values but the shape has"):
        render_functions(s, np.zeros(3), out)


def test_bad_input_messages(base):
    bx = base[1]
    with pytest.raises(ValueError, match="square"):
        difference_eigenpairs(torch.zeros(3, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="evals_x has 2 eigenvalues"):
        difference_eigenpairs(torch.eye(3, dtype=torch.float64), evals_x=torch.tensor([0.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="not constant"):
        area_ratio(torch.eye(3, dtype=torch.float64), bx.evecs[:, 1:])
    with pytest.raises(ValueError, match="n must be between"):
        distortion_functions(torch.eye(3, dtype=torch.float64), bx.evecs, 4)


def test_faust_same_person_differs_less(faust_dir):
    """On real scans, a pose change of one person is closer to an isometry than a change of person."""
    from scipy.spatial import cKDTree

    from torchfmap.data.datasets import ground_truth_map, read_vts

    names = ["tr_reg_000", "tr_reg_005", "tr_reg_050"]  # person 0 pose 0 (base), person 0 pose 5, person 5 pose 0
    shapes = [PreparedShape.load(faust_dir / "off" / f"{n}.off") for n in names]
    bases = [s.basis(K if i == 0 else 2 * K) for i, s in enumerate(shapes)]
    corr = [s.to_core[read_vts(faust_dir / "corres" / f"{n}.vts", s.n_original)] for n, s in zip(names, shapes)]
    dist = {}
    for j in (1, 2):
        y = shapes[j]
        p2p = ground_truth_map(corr[0], corr[j], y.n_verts).p2p_yx
        known = np.flatnonzero(p2p >= 0)
        _, nn = cKDTree(y.verts[known]).query(y.verts[p2p < 0])
        p2p[p2p < 0] = p2p[known[nn]]  # vertices without ground truth follow their nearest covered one
        C = _fmap(torch.as_tensor(p2p), bases[0], bases[j])
        dist["area", j] = float(difference_features(shape_difference_area(C)).norm())
        R = shape_difference_conformal(C, bases[0].evals, bases[j].evals)
        dist["conformal", j] = float(difference_features(R, evals_x=bases[0].evals).norm())
    assert dist["area", 1] < dist["area", 2]
    assert dist["conformal", 1] < dist["conformal", 2]
