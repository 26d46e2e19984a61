"""Procrustes alignment, PCA shape models and samples along modes (torchfmap.analysis.statistics)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap import Shape
from torchfmap.analysis import (
    generalized_procrustes,
    pca,
    pca_coefficients,
    procrustes,
    render_modes,
    sample_mode,
    to_template,
)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _similarity_tangent(d: np.ndarray, base: np.ndarray) -> np.ndarray:
    """``d`` ``[n, 3]`` without its components along infinitesimal translations, rotations and scaling
    of ``base`` (centred): the part of a deformation that Procrustes cannot remove."""
    gens = [base]
    for a in range(3):
        e = np.zeros_like(base)
        e[:, a] = 1.0
        A = np.zeros((3, 3))
        A[(a + 1) % 3, (a + 2) % 3], A[(a + 2) % 3, (a + 1) % 3] = 1.0, -1.0
        gens += [e, base @ A.T]
    q, _ = np.linalg.qr(np.stack([g.ravel() for g in gens], 1))
    f = d.ravel()
    return (f - q @ (q.T @ f)).reshape(d.shape)


@pytest.fixture(scope="module")
def collection(make_bumpy_sphere):
    """Random similarities of one mesh deformed along a known mode, amplitudes symmetric about 0."""
    base = make_bumpy_sphere(3).verts
    base = base - base.mean(0)
    d = np.stack([base[:, 1] ** 2 - np.mean(base[:, 1] ** 2), np.zeros(len(base)), 0.5 * base[:, 0] * base[:, 1]], 1)
    mode = _similarity_tangent(d, base)
    mode /= np.sqrt((mode**2).sum(1).mean())  # unit RMS vertex length, as pca returns
    rng = np.random.default_rng(0)
    amps = np.linspace(-0.12, 0.12, 16)
    shapes = []
    for a in amps:
        shapes.append(np.exp(rng.normal()) * (base + a * mode) @ _rotation(rng).T + rng.normal(size=3) * 5)
    return base, mode, amps, np.stack(shapes)


def test_procrustes_recovers_a_similarity():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3))
    R, s, t = _rotation(rng), 2.7, rng.normal(size=3)
    R_hat, s_hat, t_hat = procrustes(x, s * x @ R.T + t)
    np.testing.assert_allclose(R_hat, R, atol=1e-10)
    assert abs(s_hat - s) < 1e-10
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    R_rigid, s_rigid, _ = procrustes(x, x @ R.T + t, scale=False)
    np.testing.assert_allclose(R_rigid, R, atol=1e-10)
    assert s_rigid == 1.0


def test_procrustes_never_reflects():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 3)) * np.array([3.0, 2.0, 1.0])
    mirrored = x * np.array([1.0, 1.0, -1.0])  # best orthogonal fit is the reflection itself
    R, _, t = procrustes(x, mirrored, scale=False)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    cost = np.sum((x @ R.T + t - mirrored) ** 2)
    # No rotation near the answer does better (a constrained optimum, not just any rotation).
    for _ in range(50):
        w = rng.normal(size=3) * 0.05
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        Rp = R @ (np.eye(3) + K + K @ K / 2)
        Rp, r = np.linalg.qr(Rp)
        Rp = Rp * np.sign(np.diag(r))[None, :]
        assert np.sum((x @ Rp.T + t - mirrored) ** 2) >= cost - 1e-9


def test_gpa_recovers_mode_and_mean(collection):
    base, mode, amps, shapes = collection
    aligned, mean = generalized_procrustes(shapes)
    assert aligned.shape == shapes.shape and mean.shape == base.shape
    assert np.sqrt((mean**2).sum(1).mean()) == pytest.approx(1.0, abs=1e-12)  # documented: unit size
    # The mean is the base shape up to a similarity (the amplitudes are symmetric about 0).
    R, s, t = procrustes(base, mean)
    assert np.sqrt(((s * base @ R.T + t - mean) ** 2).sum(1).mean()) < 1e-3
    m, modes, var = pca(aligned, 3)
    np.testing.assert_allclose(m, aligned.mean(0))
    want = mode @ R.T  # the known mode, in the frame of the mean
    cos = np.sum(modes[0] * want) / np.linalg.norm(modes[0]) / np.linalg.norm(want)
    assert abs(cos) >= 0.99
    assert var[1] < 1e-2 * var[0]  # one mode carries the variation
    # Its standard deviation is that of the amplitudes, at the mean's (unit) scale.
    sd_expected = np.std(amps, ddof=1) * s
    assert np.sqrt(var[0]) == pytest.approx(sd_expected, rel=0.02)


def test_gpa_aligned_shapes_are_similar_images_of_the_inputs(collection):
    *_, shapes = collection
    for scale in (True, False):
        aligned, mean = generalized_procrustes(torch.as_tensor(shapes), scale=scale)
        for x, y in zip(shapes[:4], aligned[:4].numpy()):
            R, s, t = procrustes(x, y, scale=scale)
            assert np.abs(s * x @ R.T + t - y).max() < 1e-9 * np.abs(y).max()
        if not scale:  # sizes are kept: each aligned shape is its centred input, rotated
            c = shapes - shapes.mean(1, keepdims=True)
            np.testing.assert_allclose(np.linalg.norm(aligned.numpy(), axis=(1, 2)), np.linalg.norm(c, axis=(1, 2)))
            np.testing.assert_allclose(mean.numpy(), aligned.numpy().mean(0), atol=1e-12)


def test_gpa_weights_ignore_vertices_of_zero_weight(collection):
    *_, shapes = collection
    noisy = shapes.copy()
    rng = np.random.default_rng(3)
    junk = np.zeros(shapes.shape[1], dtype=bool)
    junk[::7] = True
    noisy[:, junk] = rng.normal(size=(shapes.shape[0], junk.sum(), 3)) * 50
    w = (~junk).astype(float)
    _, mean_w = generalized_procrustes(noisy, weights=w)
    _, mean_sub = generalized_procrustes(shapes[:, ~junk])
    R, s, t = procrustes(mean_sub, mean_w[~junk])
    np.testing.assert_allclose(s * mean_sub @ R.T + t, mean_w[~junk], atol=1e-8)
    assert s == pytest.approx(1.0, abs=1e-8)


def test_kinds_dtypes_and_batch_of_two():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(2, 30, 3))
    al, mean = generalized_procrustes(x)
    assert isinstance(al, np.ndarray) and isinstance(mean, np.ndarray)
    t = torch.as_tensor(x, dtype=torch.float32)
    al32, mean32 = generalized_procrustes(t)
    assert al32.dtype == torch.float32 and mean32.dtype == torch.float32
    np.testing.assert_allclose(al32.numpy(), al, atol=1e-4)
    R, _, _ = procrustes(t[0], t[1])
    assert isinstance(R, torch.Tensor) and R.dtype == torch.float32


def test_pca_closed_form():
    rng = np.random.default_rng(5)
    n = 60
    mean = rng.normal(size=(n, 3))
    u1, u2 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    u2 -= np.sum(u1 * u2) / np.sum(u1 * u1) * u1  # orthogonal directions
    u1, u2 = (u / np.sqrt((u**2).sum(1).mean()) for u in (u1, u2))
    a = rng.normal(size=40) * 3.0
    b = rng.normal(size=40) * 0.5
    a -= a.mean()
    b -= b.mean()
    b -= np.dot(a, b) / np.dot(a, a) * a  # uncorrelated coefficients: the modes are u1, u2 exactly
    shapes = mean + a[:, None, None] * u1 + b[:, None, None] * u2
    m, modes, var = pca(shapes, 2)
    np.testing.assert_allclose(m, mean, atol=1e-10)
    np.testing.assert_allclose(var, [np.var(a, ddof=1), np.var(b, ddof=1)], rtol=1e-10)
    for got, want in zip(modes, (u1, u2)):
        assert abs(np.sum(got * want) / n) == pytest.approx(1.0, abs=1e-10)  # unit RMS, parallel
    coef = pca_coefficients(shapes, m, modes)
    np.testing.assert_allclose(np.abs(coef), np.abs(np.stack([a, b], 1)), atol=1e-9)
    samples = sample_mode(m, modes, var, 1, [-2.0, 0.0, 2.0])
    assert samples.shape == (3, n, 3)
    np.testing.assert_allclose(samples[1], m)
    np.testing.assert_allclose(pca_coefficients(samples[2], m, modes), [0.0, 2.0 * np.sqrt(var[1])], atol=1e-9)


def test_pca_weighted_modes_are_orthonormal():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(12, 25, 3))
    w = rng.uniform(0.1, 2.0, size=25)
    _, modes, var = pca(x, 5, weights=w)
    wn = w / w.sum()
    gram = np.einsum("ind,jnd,n->ij", modes, modes, wn)
    np.testing.assert_allclose(gram, np.eye(5), atol=1e-10)
    assert np.all(np.diff(var) <= 0)


def test_pca_reconstructs_vertices_of_zero_weight():
    rng = np.random.default_rng(10)
    mean, u1, u2 = rng.normal(size=(3, 20, 3))
    coef = rng.normal(size=(9, 2))
    shapes = mean + coef[:, 0, None, None] * u1 + coef[:, 1, None, None] * u2  # rank 2
    w = np.ones(20)
    w[:4] = 0.0  # these vertices do not enter the fit, but follow the modes
    m, modes, _ = pca(shapes, 2, weights=w)
    c = pca_coefficients(shapes, m, modes, weights=w)
    np.testing.assert_allclose(m + np.einsum("bk,knd->bnd", c, modes), shapes, atol=1e-10)


def test_geomstats_kendall_mean_agrees(make_bumpy_sphere):
    """Cross-check: the full Procrustes mean against geomstats' Fréchet mean on Kendall shape space,
    on a spread-out collection (there GPA without scale removal lands 0.04 away)."""
    import importlib.util

    if importlib.util.find_spec("geomstats") is None:
        pytest.skip("geomstats is not installed")
    with pytest.MonkeyPatch.context() as mp:
        if not hasattr(np, "trapz"):  # geomstats 2.8 still imports np.trapz, removed in numpy 2.4
            mp.setattr(np, "trapz", np.trapezoid, raising=False)
        from geomstats.geometry.pre_shape import PreShapeSpace
        from geomstats.learning.frechet_mean import FrechetMean
    base = make_bumpy_sphere(3).verts
    base = base - base.mean(0)
    rng = np.random.default_rng(9)
    shapes = np.stack([
        np.exp(rng.normal()) * (base + 0.05 * rng.normal(size=base.shape) + 0.2 * rng.normal() * base**2)
        @ _rotation(rng).T for _ in range(16)
    ])
    n = shapes.shape[1]
    space = PreShapeSpace(k_landmarks=n, ambient_dim=3, equip=True)
    space.equip_with_group_action("rotations")
    space.equip_with_quotient()
    fm = FrechetMean(space.quotient)
    fm.fit(space.projection(shapes))
    kendall = np.asarray(fm.estimate_)
    _, mean = generalized_procrustes(shapes)
    mean = mean / np.sqrt(n)  # geomstats: unit Frobenius norm; ours: unit RMS radius
    R, _, _ = procrustes(kendall, mean, scale=False)
    assert np.linalg.norm(kendall @ R.T - mean) < 2e-3  # measured 4e-4: two estimators of one mean


def test_to_template_indexing_and_harmonic_fill():
    # A flat grid: the cotangent Laplacian reproduces linear functions, so harmonic filling of an
    # identity map's missing rows gives back the exact positions.
    g = np.linspace(0.0, 1.0, 9)
    xx, yy = np.meshgrid(g, g)
    verts = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    idx = np.arange(verts.shape[0]).reshape(9, 9)
    faces = np.concatenate([np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()], 1),
                            np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)])
    template = Shape(verts, faces)
    rng = np.random.default_rng(7)
    perm = rng.permutation(verts.shape[0])
    other = verts[perm] * 2.0  # shape 1: a scaled, renumbered copy; template vertex j is its vertex inv[j]
    inv = np.argsort(perm)
    full = to_template([verts, other], [np.arange(verts.shape[0]), inv])
    np.testing.assert_allclose(full[1], 2.0 * verts)
    interior = (verts[:, 0] > 0) & (verts[:, 0] < 1) & (verts[:, 1] > 0) & (verts[:, 1] < 1)
    holes = interior & (rng.uniform(size=verts.shape[0]) < 0.4)
    p2p = np.where(holes, -1, inv)
    filled = to_template([other], [p2p], template)
    np.testing.assert_allclose(filled[0], 2.0 * verts, atol=1e-9)
    with pytest.raises(ValueError, match="pass the template mesh"):
        to_template([other], [p2p])


def test_render_modes_writes_a_picture(tmp_path, make_icosphere):
    from matplotlib.image import imread

    s = make_icosphere(2)
    rng = np.random.default_rng(8)
    shapes = s.verts[None] + 0.05 * rng.normal(size=(6, 1, 1)) * s.verts[None] * np.array([1.0, 0.0, 0.0])
    aligned, _ = generalized_procrustes(shapes)
    m, modes, var = pca(aligned, 2)
    out = tmp_path / "modes.png"
    render_modes(m, modes, var, s.faces, out, n_modes=2, title="test")
    img = imread(out)
    assert img.shape[0] > 100 and img[..., :3].std() > 0.05


def test_bad_input_messages():
    x = np.zeros((3, 10, 3))
    with pytest.raises(ValueError, match=r"\[B, n, 3\]"):
        generalized_procrustes(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="at least 2 shapes"):
        generalized_procrustes(np.ones((1, 10, 3)))
    with pytest.raises(ValueError, match="one place"):
        generalized_procrustes(x)
    with pytest.raises(ValueError, match="non-finite"):
        generalized_procrustes(np.full((3, 10, 3), np.nan))
    with pytest.raises(ValueError, match=r"weights of shape \[4\] do not fit"):
        generalized_procrustes(np.random.default_rng(0).normal(size=(3, 10, 3)), weights=np.ones(4))
    with pytest.raises(ValueError, match="k must be between 1 and B - 1"):
        pca(np.random.default_rng(0).normal(size=(3, 10, 3)), 3)
    m, modes, var = pca(np.random.default_rng(0).normal(size=(4, 10, 3)), 2)
    with pytest.raises(ValueError, match="mode must be in"):
        sample_mode(m, modes, var, 2, [1.0])
    with pytest.raises(ValueError, match="same shape"):
        procrustes(np.ones((4, 3)), np.ones((5, 3)))
