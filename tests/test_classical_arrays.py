"""The torch-free classical kernels (:mod:`torchfmap.classical`) against their torch counterparts
and against closed forms: the classical matcher runs on the former, the layers on the latter."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap import classical as cl
from torchfmap.descriptors import landmark_wks, spectral_descriptors
from torchfmap.fmap import (adjoint_fmap_to_pointmap, feature_refine, icp_refine, knn, laplacian_mask,
                            orthogonality_error, pointmap_to_fmap, solve_fmap, zoomout)
from torchfmap.fmap.solve import descriptor_commutativity_operators
from torchfmap.prepared import PreparedShape


@pytest.fixture(scope="module")
def pair(make_bumpy_sphere):
    """Two prepared bumpy spheres (642 vertices) and their 40-pair bases as arrays and as tensors."""
    X, Y = (PreparedShape(make_bumpy_sphere(3, seed=s), cache=False) for s in (0, 1))
    return X, Y, X.basis_arrays(40), Y.basis_arrays(40), X.basis(40), Y.basis(40)


@pytest.mark.parametrize("kind", ["wks", "hks", "wks+hks"])
def test_descriptors_equal_the_torch_ones(pair, kind):
    X, _, ax, _, bx, _ = pair
    got = cl.spectral_descriptor_arrays(*ax, kind, 60, 3)
    want = spectral_descriptors(bx, kind, 60, 3).numpy()
    assert got.shape == want.shape == (X.n_verts, 20 * len(kind.split("+")))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ax[2] @ got**2, 1.0, rtol=1e-12)  # unit M-norm columns


def test_landmark_kernels_equal_the_torch_ones(pair):
    _, _, ax, _, bx, _ = pair
    idx = np.array([3, 100, 400])
    got = cl.landmark_wks_arrays(*ax, idx)
    d = landmark_wks(bx.evals, bx.evecs, torch.as_tensor(idx), n_energies=cl.LANDMARK_ENERGIES)
    want = (d / torch.sqrt((bx.mass[:, None] * d**2).sum(0))).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", ["resolvent", "difference"])
def test_mask_equals_the_torch_one(pair, kind):
    _, _, ax, ay, bx, by = pair
    np.testing.assert_allclose(cl.laplacian_mask(ax[0], ay[0], kind), laplacian_mask(bx.evals, by.evals, kind).numpy(),
                               rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="unknown mask"):
        cl.laplacian_mask(ax[0], ay[0], "nope")


def test_solves_equal_the_torch_ones(pair):
    """Every term of the energy, one at a time and together, gives the torch solver's map."""
    X, Y, ax, ay, bx, by = pair
    k = 15
    dx, dy = (cl.spectral_descriptor_arrays(*a, "wks", 60, 3) for a in (ax, ay))
    cx, cy = ax[1][:, :k].T @ (ax[2][:, None] * dx), ay[1][:, :k].T @ (ay[2][:, None] * dy)
    dcomm = (cl.commutativity_operators(dx, ax[1][:, :k], ax[2]), cl.commutativity_operators(dy, ay[1][:, :k], ay[2]))
    orient = (cl.orientation_operators(X.verts, X.faces, dx, ax[1][:, :k]), cl.orientation_operators(Y.verts, Y.faces, dy, ay[1][:, :k]))
    torch_dcomm = descriptor_commutativity_operators(torch.as_tensor(dx), bx.evecs[:, :k], bx.mass)
    np.testing.assert_allclose(dcomm[0], torch_dcomm.numpy(), rtol=1e-10, atol=1e-13)
    points = (ax[1][[5, 50], :k], ay[1][[7, 70], :k])
    T = torch.as_tensor
    for opts in ({}, {"w_dcomm": 0.1, "dcomm_ops": dcomm}, {"w_orient": 1.0, "orient_ops": orient},
                 {"w_points": 0.3, "points": points}, {"mask": "difference", "w_dcomm": 0.1, "dcomm_ops": dcomm,
                                                       "w_orient": 1.0, "orient_ops": orient}):
        got = cl.solve_fmap(cx, cy, ax[0][:k], ay[0][:k], **opts)
        topts = {n: tuple(T(a) for a in v) if isinstance(v, tuple) else v for n, v in opts.items()}
        want = solve_fmap(T(cx), T(cy), T(ax[0][:k]), T(ay[0][:k]), **topts).numpy()
        assert got.shape == (k, k)
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10 * np.abs(want).max())


def test_nearest_is_exact_where_float32_cannot_tell(pair):
    """Near-ties below float32's resolution are settled in float64, as a float64 brute force does."""
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(2000, 30)) * 50
    query = ref[rng.integers(0, 2000, 1500)] + rng.normal(size=(1500, 30)) * 1e-6
    twins = ref[:200] + 1e-9 * rng.normal(size=(200, 30))  # a second point within 1e-9 of the first 200
    ref = np.concatenate([ref, twins])
    exact = ((query[:, None, :] - ref[None]) ** 2).sum(-1).argmin(1)
    np.testing.assert_array_equal(cl.nearest(query, ref, chunk=256), exact)
    np.testing.assert_array_equal(cl.nearest(query, ref), knn(torch.as_tensor(query), torch.as_tensor(ref))[1].numpy())
    with pytest.raises(ValueError, match="dimension"):
        cl.nearest(query, ref[:, :5])


def test_zoomout_icp_and_scores_equal_the_torch_ones(pair):
    X, Y, ax, ay, bx, by = pair
    T = torch.as_tensor
    # A rough start: the identity between the 10-pair bases, up to signs of the eigenvectors.
    C0 = np.diag(np.sign(np.sum(ax[1][:, :10] * ay[1][:, :10] * ay[2][:, None], 0)))
    samples = (X.samples(300), Y.samples(300))
    marks = (np.array([0, 10]), np.array([0, 10]))
    for kw in ({}, {"samples": samples}, {"samples": samples, "landmarks": marks}):
        C, p2p = cl.zoomout(C0, ax[1], ay[1], ay[2], 40, 5, **kw)
        tkw = {n: tuple(T(a) for a in v) for n, v in kw.items()}
        Ct, p2pt = zoomout(T(C0), bx.evecs, by.evecs, by.mass, 40, 5, return_p2p=True, **tkw)
        np.testing.assert_array_equal(p2p, p2pt.numpy())
        np.testing.assert_allclose(C, Ct.numpy(), atol=1e-10)
        if "landmarks" in kw:
            assert (p2p[marks[1]] == marks[0]).all()
    np.testing.assert_allclose(cl.icp_refine(C0, ax[1], ay[1], 5), icp_refine(T(C0), bx.evecs, by.evecs, 5).numpy(), atol=1e-10)
    np.testing.assert_array_equal(cl.adjoint_pointmap(C0, ax[1], ay[1]), adjoint_fmap_to_pointmap(T(C0), bx.evecs, by.evecs).numpy())
    # Entries that vanish come out near 1e-16 either way, in digits that depend on the order of summation.
    np.testing.assert_allclose(cl.pointmap_to_fmap(p2p, ax[1], ay[1], ay[2]),
                               pointmap_to_fmap(T(p2p), bx.evecs, by.evecs, by.mass).numpy(), atol=1e-12)
    assert cl.orthogonality_error(p2p, ax[1], ay[1], ay[2]) == pytest.approx(orthogonality_error(T(p2p), bx.evecs, by.evecs, by.mass))
    with pytest.raises(ValueError, match="ZoomOut to k=41"):
        cl.zoomout(C0, ax[1], ay[1], ay[2], 41)


def test_identity_map_is_recovered(make_bumpy_sphere):
    """A shape matched to itself: the classical pipeline gives the identity, with an orthogonal C."""
    import torchfmap as tfm

    s = PreparedShape(make_bumpy_sphere(3), cache=False)
    res = tfm.match(s, s, k_init=10, k_final=30)
    assert isinstance(res.fmap_t2s, np.ndarray) and res.fmap_t2s.shape == (30, 30)
    assert (res.p2p_s2t == np.arange(s.n_verts)).mean() > 0.99
    np.testing.assert_allclose(res.fmap_t2s.T @ res.fmap_t2s, np.eye(30), atol=0.05)


def test_feature_refinement_repairs_a_noisy_map_and_equals_the_torch_one(make_bumpy_sphere):
    """A shape matched to itself through a noisy C: the features (here the vertices' positions,
    exact for a self-map) pull the point map back to the identity, where the spectral
    coordinates alone leave it off; numpy and torch give the same map."""
    s = PreparedShape(make_bumpy_sphere(3), cache=False)
    _, phi, mass = s.basis_arrays(30)
    rng = np.random.default_rng(0)
    C0 = np.eye(30) + 0.5 * rng.standard_normal((30, 30))
    feats = s.verts - s.verts.mean(0)
    identity = np.arange(s.n_verts)
    C, p2p = cl.feature_refine(C0, phi, phi, mass, feats, feats)
    _, spectral = cl.feature_refine(C0, phi, phi, mass, feats, feats, weight=0.0)
    # measured: 0.81 of the vertices right, against 0.05 by the same iterations without the
    # features and 0.01 by the adjoint point map of C0
    assert (p2p == identity).mean() > 0.7 and (spectral == identity).mean() < 0.2
    np.testing.assert_allclose(C, cl.pointmap_to_fmap(p2p, phi, phi, mass))
    T = torch.as_tensor
    Ct, p2pt = feature_refine(T(C0), T(phi), T(phi), T(mass), T(feats), T(feats))
    np.testing.assert_array_equal(p2p, p2pt.numpy())
    np.testing.assert_allclose(C, Ct.numpy(), atol=1e-10)
    # The first iterations on samples (as for large shapes), the last at full resolution.
    samples = (s.samples(300), s.samples(300))
    C, p2p = cl.feature_refine(C0, phi, phi, mass, feats, feats, samples=samples)
    Ct, p2pt = feature_refine(T(C0), T(phi), T(phi), T(mass), T(feats), T(feats), samples=tuple(map(T, samples)))
    assert (p2p == identity).mean() > 0.7  # measured 1.00
    np.testing.assert_array_equal(p2p, p2pt.numpy())
    np.testing.assert_allclose(C, Ct.numpy(), atol=1e-10)
    # Without the features' weight, one iteration is the adjoint point map.
    _, p2p0 = cl.feature_refine(C0, phi, phi, mass, feats, feats, iters=1, weight=0.0)
    np.testing.assert_array_equal(p2p0, cl.adjoint_pointmap(C0, phi, phi))
    with pytest.raises(ValueError, match="at least 1 iteration"):
        cl.feature_refine(C0, phi, phi, mass, feats, feats, iters=0)
    with pytest.raises(ValueError, match="do not fit bases"):
        cl.feature_refine(C0, phi, phi, mass, feats[:-1], feats)
