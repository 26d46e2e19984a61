"""Laplace–Beltrami eigenbases: known spectra, orthonormality, residuals, invariances, options."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchfmap import Shape, compute_basis, laplacian_and_mass, load_shape
from torchfmap.eigensolver import _shifted_solver, eigsh_smallest, relative_residuals

# Unit sphere: λ = l(l+1) with multiplicity 2l+1; l = 0..4 gives exactly 25 eigenvalues.
SPHERE_25 = np.concatenate([np.full(2 * l + 1, l * (l + 1.0)) for l in range(5)])


def strip(R=None, nx=48, ny=16, L=3.0, w=1.0):
    """A flat ``L × w`` rectangle, or the same rectangle bent isometrically around a cylinder of radius R."""
    x, y = np.meshgrid(np.linspace(0, L, nx + 1), np.linspace(0, w, ny + 1), indexing="ij")
    x, y = x.ravel(), y.ravel()
    if R is None:
        v = np.stack([x, y, np.zeros_like(x)], 1)
    else:
        v = np.stack([R * np.sin(x / R), y, R * (1 - np.cos(x / R))], 1)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return Shape(v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]), name="strip")


def check_basis(shape, basis, *, laplacian="cotan", mass="lumped", ortho_tol=1e-10, res_tol=1e-8):
    W, M = laplacian_and_mass(shape, laplacian=laplacian, mass=mass)
    ev, phi = basis.evals.numpy(), basis.evecs.numpy()
    Mm = sp.diags(M) if isinstance(M, np.ndarray) else M
    gram = phi.T @ (Mm @ phi)
    assert np.abs(gram - np.eye(basis.k)).max() <= ortho_tol
    res = relative_residuals(W, M, ev, phi)
    assert res.shape == (basis.k,)
    assert res.max() <= res_tol, res
    assert np.all(np.diff(ev) >= -1e-12 * abs(ev).max())
    return W, M


@pytest.fixture(scope="module")
def sphere_spectra(make_icosphere):
    out = {}
    for sub in (3, 4):
        s = make_icosphere(sub)
        out[sub] = (s, compute_basis(s, 25, cache=False))
    return out


def test_sphere_spectrum_and_multiplicities(sphere_spectra):
    errs = {}
    for sub, (s, b) in sphere_spectra.items():
        ev = b.evals.numpy()
        assert abs(ev[0]) < 1e-10
        errs[sub] = np.abs(ev[1:] - SPHERE_25[1:]) / SPHERE_25[1:]
        # each cluster l holds 2l+1 values, well separated from the next
        start = 0
        for l in range(5):
            cluster = ev[start : start + 2 * l + 1]
            assert np.all(np.abs(cluster - l * (l + 1)) <= 0.05 * max(l * (l + 1), 1)), (sub, l, cluster)
            start += 2 * l + 1
    assert errs[3].max() < 0.04
    assert errs[4].max() < 0.01
    # second-order convergence: refining once divides the error by about 4
    assert errs[4].max() < 0.5 * errs[3].max()
    assert np.median(errs[4]) < 0.5 * np.median(errs[3])


def test_sphere_orthonormality_and_residuals(sphere_spectra):
    for s, b in sphere_spectra.values():
        assert b.evals.dtype == torch.float64 and b.evecs.shape == (s.n_verts, 25) and b.mass.shape == (s.n_verts,)
        check_basis(s, b)
        assert float(b.mass.sum()) == pytest.approx(s.area(), rel=1e-12)
        # first eigenvector is constant: 1/sqrt(area)
        np.testing.assert_allclose(np.abs(b.evecs[:, 0].numpy()), 1 / np.sqrt(s.area()), rtol=1e-8)


def test_rigid_motion_invariance(make_bumpy_sphere, make_rigid):
    s = make_bumpy_sphere(3)  # 642 vertices: the sparse shift-invert path
    R, t = make_rigid(3)
    moved = Shape(s.verts @ R.T + t, s.faces)
    b0 = compute_basis(s, 30, cache=False)
    b1 = compute_basis(moved, 30, cache=False)
    check_basis(s, b0)
    check_basis(moved, b1)
    e0, e1 = b0.evals.numpy(), b1.evals.numpy()
    scale = e0[1:].min()
    np.testing.assert_allclose(e1[1:], e0[1:], rtol=1e-8)
    assert abs(e1[0] - e0[0]) <= 1e-8 * scale
    # simple spectrum: eigenvectors agree up to sign
    for i in range(1, 30):
        a, b = b0.evecs[:, i].numpy(), b1.evecs[:, i].numpy()
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-5 * np.abs(a).max()


def test_isometric_bending_invariance():
    flat = strip()
    e_flat = compute_basis(flat, 20, cache=False).evals.numpy()
    # Neumann rectangle 3 × 1: λ = (πm/3)² + (πn)²
    ana = np.sort([(np.pi * m / 3.0) ** 2 + (np.pi * n) ** 2 for m in range(20) for n in range(8)])[:20]
    assert (np.abs(e_flat[1:] - ana[1:]) / ana[1:]).max() < 0.03
    for R in (1.5, 0.7):
        bent = strip(R=R)
        assert abs(bent.area() - flat.area()) < 0.01 * flat.area()
        b = compute_basis(bent, 20, cache=False)
        check_basis(bent, b)
        e = b.evals.numpy()
        assert abs(e[0]) < 1e-8 * e[1]
        rel = np.abs(e[1:] - e_flat[1:]) / e_flat[1:]
        assert rel.max() < 0.02, (R, rel.max())


def test_dtype_float32(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    b64 = compute_basis(s, 12, cache=False)
    b32 = compute_basis(s, 12, dtype=torch.float32, cache=False)
    for name in ("evals", "evecs", "mass"):
        x = getattr(b32, name)
        assert x.dtype == torch.float32
        torch.testing.assert_close(x, getattr(b64, name).to(torch.float32))
    assert b64.to(torch.float32).evecs.dtype == torch.float32


def test_truncate(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    b = compute_basis(s, 20, cache=False)
    t = b.truncate(8)
    assert t.k == 8 and t.n == s.n_verts
    assert torch.equal(t.evals, b.evals[:8]) and torch.equal(t.evecs, b.evecs[:, :8]) and torch.equal(t.mass, b.mass)
    direct = compute_basis(s, 8, cache=False)
    torch.testing.assert_close(t.evals, direct.evals)
    with pytest.raises(ValueError, match="20 eigenpairs to 21"):
        b.truncate(21)


def test_project_reconstruct_round_trip(make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    b = compute_basis(s, 15, cache=False)
    a = torch.randn(15, 3, dtype=torch.float64)
    torch.testing.assert_close(b.project(b.reconstruct(a)), a)
    with pytest.raises(ValueError, match="vertices"):
        b.project(torch.zeros(s.n_verts + 1))


def test_fem_mass(make_bumpy_sphere):
    s = make_bumpy_sphere(3)
    b = compute_basis(s, 20, mass="fem", cache=False)
    W, Mf = check_basis(s, b, mass="fem")
    assert sp.issparse(Mf)
    ref = sla.eigh(W.toarray(), Mf.toarray(), subset_by_index=[0, 19], eigvals_only=True)
    np.testing.assert_allclose(b.evals.numpy()[1:], ref[1:], rtol=1e-9)
    # stored mass is the lumped (row-sum) mass
    np.testing.assert_allclose(b.mass.numpy(), np.asarray(Mf.sum(1)).ravel(), rtol=1e-12)
    # consistent mass gives larger eigenvalues than lumped mass on the same mesh
    lumped = compute_basis(s, 20, cache=False).evals.numpy()
    assert np.all(b.evals.numpy()[1:] > lumped[1:])


def test_fem_sphere_spectrum(sphere_spectra):
    s, lumped = sphere_spectra[3]
    b = compute_basis(s, 25, mass="fem", cache=False)
    ev = b.evals.numpy()
    assert np.abs(ev[1:] - SPHERE_25[1:]).max() / SPHERE_25[1:].max() < 0.05
    # the exact sphere spectrum lies between the lumped and the consistent-mass approximations
    assert np.median(ev[1:] - SPHERE_25[1:]) > 0 > np.median(lumped.evals.numpy()[1:] - SPHERE_25[1:])



@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("mass, k", [("fem", 25), ("lumped", 50)])
def test_repeated_eigenvalues_on_symmetric_mesh(make_icosphere, mass, k, workers):
    s = make_icosphere(4)
    W, M = laplacian_and_mass(s, mass=mass)
    ev, _ = eigsh_smallest(W, M, k, workers=workers)
    Mm = sp.diags(M) if isinstance(M, np.ndarray) else M
    # Dense reference: scipy's own eigsh(sigma=...) sometimes drops a copy of a repeated eigenvalue
    # here (seen once with FEM mass: 4 copies of a 5-fold one), a dense solve never does.
    ref = sla.eigh(W.toarray(), Mm.toarray(), subset_by_index=[0, k - 1], eigvals_only=True)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-8)


def test_point_cloud_robust_basis(make_icosphere):
    s = make_icosphere(3)
    pc = Shape(s.verts, name="cloud")
    b = compute_basis(pc, 16, laplacian="robust", cache=False)
    W, M = check_basis(pc, b, laplacian="robust")
    ev = b.evals.numpy()
    assert abs(ev[0]) < 1e-8 * ev[1]
    # a point sample of the unit sphere: roughly l(l+1)
    np.testing.assert_allclose(ev[1:16], SPHERE_25[1:16], rtol=0.15)
    # robust Laplacian on the mesh itself works too
    bm = compute_basis(s, 16, laplacian="robust", cache=False)
    check_basis(s, bm, laplacian="robust")


def test_k_too_large_names_vertex_count(make_icosphere):
    s = make_icosphere(1)  # 42 vertices
    with pytest.raises(ValueError, match="42 vertices"):
        compute_basis(s, 42, cache=False)
    W, M = laplacian_and_mass(s)
    with pytest.raises(ValueError, match="42 vertices"):
        eigsh_smallest(W, M, 42)
    with pytest.raises(ValueError, match="mass kind"):
        compute_basis(s, 5, mass="nonsense", cache=False)


def test_faust_matches_scipy(faust_dir):
    s = load_shape(faust_dir / "off" / "tr_reg_000.off")
    b = compute_basis(s, 50, cache=False)
    W, M = check_basis(s, b)
    ref, _ = spla.eigsh(W, 50, sp.diags(M), sigma=-0.01)
    ref = np.sort(ref)
    ev = b.evals.numpy()
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-8)
    assert abs(ev[0] - ref[0]) <= 1e-8 * ref[1]


def test_shifted_solver_counts_the_eigenvalues_below_the_shift(make_icosphere, make_bumpy_sphere):
    s = make_icosphere(3)
    W, M = laplacian_and_mass(s)
    A = (W - 5.0 * sp.diags(M)).tocsc()  # between the sphere's eigenvalues ≈ 2 (×3) and ≈ 6: indefinite
    solve, below = _shifted_solver(A)
    assert below == 4  # λ = 0 and the three λ ≈ 2
    b = np.random.default_rng(0).standard_normal(s.n_verts)
    np.testing.assert_allclose(A @ solve(b), b, atol=1e-9 * np.abs(b).max())
    assert _shifted_solver((W + 1e-3 * sp.diags(M)).tocsc())[1] == 0
    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ev = sla.eigh(W.toarray(), np.diag(M), eigvals_only=True)
    for tau in (0.5 * (ev[37] + ev[38]), 0.5 * (ev[80] + ev[81])):
        assert _shifted_solver((W - tau * sp.diags(M)).tocsc())[1] == np.count_nonzero(ev < tau)


def test_shifted_solver_falls_back_to_pivoting_without_a_count(make_icosphere, monkeypatch):
    import torchfmap.eigensolver as es

    real_splu = es.spla.splu

    def no_unpivoted(A, **kw):
        if kw.get("diag_pivot_thresh") == 0.0:
            raise RuntimeError("Factor is exactly singular")
        return real_splu(A, **kw)

    monkeypatch.setattr(es.spla, "splu", no_unpivoted)
    s = make_icosphere(3)
    W, M = laplacian_and_mass(s)
    A = (W - 5.0 * sp.diags(M)).tocsc()
    solve, below = _shifted_solver(A)
    assert below is None
    b = np.random.default_rng(0).standard_normal(s.n_verts)
    np.testing.assert_allclose(A @ solve(b), b, atol=1e-9 * np.abs(b).max())
    # no count in the upper slice: the spectrum is solved in one slice, with the same result
    ref, _ = eigsh_smallest(W, M, 50, workers=1)
    ev, _ = eigsh_smallest(W, M, 50, workers=2)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)


def test_minimum_degree_order_fills_less_than_colamd(make_icosphere):
    """Why the factorisation is symmetric minimum degree, not SuperLU's default COLAMD."""
    s = make_icosphere(5)  # 10242 vertices
    W, M = laplacian_and_mass(s)
    A = (W + 1e-3 * sp.diags(M)).tocsc()
    colamd = spla.splu(A)
    mmd = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    assert mmd.L.nnz + mmd.U.nnz < 0.8 * (colamd.L.nnz + colamd.U.nnz)


def test_indefinite_stiffness_is_refused(make_bumpy_sphere):
    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    with pytest.raises(ValueError, match="negative eigenvalues"):
        eigsh_smallest((W - 10.0 * sp.diags(M)).tocsr(), M, 40, workers=1)


def test_two_slices_match_one_slice(make_bumpy_sphere, monkeypatch):
    """Spectrum slicing (the upper slice in a forked process) gives the single-slice result."""
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ev1, phi1 = eigsh_smallest(W, M, 60, workers=1)
    calls = []
    real_lowest = es._lowest
    monkeypatch.setattr(es, "_lowest", lambda W, M, k, *a, **kw: calls.append(k) or real_lowest(W, M, k, *a, **kw))
    ev2, phi2 = eigsh_smallest(W, M, 60, workers=2)
    assert calls == [35]  # the lower slice's 33 pairs and 2 guard pairs, and no single-slice retry
    np.testing.assert_allclose(ev2[1:], ev1[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev2, phi2).max() < 1e-8
    assert np.abs(phi2.T @ (M[:, None] * phi2) - np.eye(60)).max() < 1e-10
    # no repeated eigenvalues on the bumpy sphere: the same vectors, signs fixed the same way
    np.testing.assert_allclose(phi2, phi1, atol=1e-6)


def test_slices_that_do_not_overlap_fall_back(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 50, workers=1)
    calls = []
    real_lowest = es._lowest
    monkeypatch.setattr(es, "_lowest", lambda W, M, k, *a, **kw: calls.append(k) or real_lowest(W, M, k, *a, **kw))
    # the upper slice starts at index 35, far above the lower slice's 20 pairs: a gap
    monkeypatch.setattr(es, "_slice_plan", lambda k, area: (20, 35, 0.5 * (ref[35] + ref[49])))
    ev, phi = eigsh_smallest(W, M, 50, workers=2)
    assert calls == [22, 50]  # 20 and 2 guard pairs  # the lower slice here, then the single-slice solve
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8


@pytest.mark.parametrize("failure", ["raises", "returns None"])
def test_failing_child_falls_back(make_bumpy_sphere, monkeypatch, failure):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 50, workers=1)

    def upper_fails(*a):
        if failure == "raises":
            raise MemoryError("no memory for the upper slice")
        return None  # no inertia, no convergence or repeated eigenvalues

    monkeypatch.setattr(es, "_upper_slice", upper_fails)
    ev, _ = eigsh_smallest(W, M, 50, workers=2)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)


def test_upper_slice_indexes_its_pairs_by_inertia(make_bumpy_sphere):
    from torchfmap.eigensolver import _upper_slice

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref = sla.eigh(W.toarray(), np.diag(M), subset_by_index=[0, 159], eigvals_only=True)
    for tau in (0.5 * (ref[45] + ref[46]), ref[60] + 1e-3, 1.3 * ref[70]):  # wherever Weyl's law puts the shift
        ev, X, first = _upper_slice(W, M, 70, 40, tau, 1e-12)
        np.testing.assert_allclose(ev, ref[first : first + len(ev)], rtol=1e-9)
        assert first <= 40 and first + len(ev) >= 70
        assert relative_residuals(W, M, ev, X).max() < 1e-8
    # a shift on an eigenvalue makes the operator singular to rounding: refused, never wrong
    out = _upper_slice(W, M, 70, 40, ref[45], 1e-12)
    assert out is None or np.allclose(out[0], ref[out[2] : out[2] + len(out[0])], rtol=1e-9)


def test_stitch_joins_by_index_at_the_widest_gap_of_the_overlap():
    from torchfmap.eigensolver import _stitch

    lam = np.array([0, 1, 2, 3, 4, 5, 6, 7, 7.001, 7.002, 10, 11, 12, 13, 14.0])
    tag = lambda v, sign: np.tile(sign * v, (3, 1))  # columns tagged by eigenvalue and slice
    low = (lam[:10], tag(lam[:10], 1.0))  # indices 0..9
    high = (lam[8:13], tag(lam[8:13], -1.0), 8)  # indices 8..12
    ev, X = _stitch(low, high, 12)
    # overlap 8, 9: the cut goes above the 7–7.002 cluster, which comes whole from the lower slice
    np.testing.assert_array_equal(ev, lam[:12])
    np.testing.assert_array_equal(np.sign(X[0, 1:]), [1.0] * 9 + [-1.0] * 2)
    assert _stitch(low, high, 14) is None  # high ends at index 12
    assert _stitch(low, (lam[9:14], tag(lam[9:14], -1.0), 8), 12) is None  # indices off by one: values disagree
    assert _stitch(low, (lam[10:], tag(lam[10:], -1.0), 10), 12) is None  # no overlap
    flat = np.array([0, 1, 2, 3, 4, 5, 6, 7, 7, 7, 7, 7, 12, 13, 14.0])
    assert _stitch((flat[:10], tag(flat[:10], 1.0)), (flat[7:], tag(flat[7:], -1.0), 7), 12) is None  # one cluster
    ev, X = _stitch(low, (lam, tag(lam, -1.0), 0), 12)  # high from index 0
    np.testing.assert_array_equal(ev, lam[:12])


def test_failing_lower_slice_stops_the_child(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)

    def lower_fails(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(es, "_lowest", lower_fails)
    with pytest.raises(KeyboardInterrupt):
        eigsh_smallest(W, M, 50, workers=2)
    import multiprocessing as mp

    assert not mp.active_children()  # the upper slice's process was stopped and reaped


def test_can_fork_declines_with_threads_or_one_thread_pools(monkeypatch):
    import threading

    from torchfmap.eigensolver import can_fork

    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    base = can_fork()  # True on a Linux machine with two or more CPUs
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    assert not can_fork()
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        assert not can_fork()  # another Python thread could hold a lock the child would need
    finally:
        release.set()
        other.join()
    assert can_fork() == base


def _diagonal_op(d):
    return lambda x: d * x


def test_lanczos_finds_the_largest_magnitude_eigenvalues_of_a_known_spectrum():
    from torchfmap.eigensolver import _lanczos

    rng = np.random.default_rng(3)
    d = np.concatenate([rng.uniform(-1, 1, 1500), [5.0, -4.0, 3.5, -3.0, 2.5]])  # both signs, as an interior shift gives
    theta, y = _lanczos(_diagonal_op(d), len(d), (2, 3), 1e-12, rng.standard_normal(len(d)))
    np.testing.assert_allclose(np.sort(theta), [-4.0, -3.0, 2.5, 3.5, 5.0], rtol=1e-12)
    # eigenvectors of a diagonal operator are coordinate vectors
    np.testing.assert_allclose(np.abs(y[len(d) - 5 :, np.argsort(-np.abs(theta))]).max(0), 1.0, atol=1e-10)
    np.testing.assert_allclose(y.T @ y, np.eye(5), atol=1e-12)


def test_lanczos_goes_on_past_an_invariant_subspace():
    from torchfmap.eigensolver import _lanczos

    d = np.linspace(0.0, 1.0, 400)
    d[:4] = [10.0, 9.0, 8.0, 7.0]
    v0 = np.zeros(400)
    v0[:2] = 1.0  # spans an invariant subspace of dimension 2: the Krylov space stops growing
    theta, _ = _lanczos(_diagonal_op(d), 400, (0, 4), 1e-12, v0)
    np.testing.assert_allclose(np.sort(theta), [7.0, 8.0, 9.0, 10.0], rtol=1e-12)


def test_lanczos_that_does_not_converge_returns_none():
    from torchfmap.eigensolver import _lanczos

    # 200 wanted values of a dense cluster: no Krylov space of 3k + 60 steps resolves them
    d = 1.0 + 1e-3 * np.random.default_rng(0).random(20000)
    assert _lanczos(_diagonal_op(d), len(d), (0, 200), 1e-12, np.ones(len(d))) is None


def test_symmetric_mesh_falls_back_to_arpack_and_asymmetric_one_does_not(make_icosphere, make_bumpy_sphere, monkeypatch):
    """Single-vector Lanczos misses copies of exactly repeated eigenvalues (it found 42 of the
    icosphere's first 50 correctly), so a result with repeated eigenvalues is redone by ARPACK."""
    import torchfmap.eigensolver as es

    arpack = []
    real_eigsh = es.spla.eigsh
    monkeypatch.setattr(es.spla, "eigsh", lambda *a, **kw: arpack.append(a[1]) or real_eigsh(*a, **kw))
    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ev, phi = eigsh_smallest(W, M, 60, workers=1)
    assert arpack == []
    ref = sla.eigh(W.toarray(), np.diag(M), subset_by_index=[0, 59], eigvals_only=True)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-9)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8
    s = make_icosphere(4)
    W, M = laplacian_and_mass(s)
    ev, _ = eigsh_smallest(W, M, 50, workers=1)
    assert arpack == [50]
    assert es._has_repeated(ev) and not es._has_repeated(ref)
    # with slices: the lower slice goes to ARPACK, the upper one refuses, and the single slice
    # that follows goes straight to ARPACK instead of running Lanczos again
    lanczos_here = []
    real_lanczos = es._lanczos
    monkeypatch.setattr(es, "_lanczos", lambda op, n, want, *a: lanczos_here.append(want) or real_lanczos(op, n, want, *a))
    arpack.clear()
    ev2, _ = eigsh_smallest(W, M, 50, workers=2)
    assert lanczos_here == [(0, 30)] and arpack == [30, 50]  # the child's calls are not seen here
    np.testing.assert_allclose(ev2[1:], ev[1:], rtol=1e-9)


def test_unconverged_lanczos_falls_back_to_arpack(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 40, workers=1)
    monkeypatch.setattr(es, "_lanczos", lambda *a: None)
    ev, phi = eigsh_smallest(W, M, 40, workers=1)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8


def test_bad_potential_is_refused(make_bumpy_sphere):
    s = make_bumpy_sphere()
    for bad, what in [(-np.ones(s.n_verts), "minimum is -1"), (np.ones(5), r"shape \[642\], got \[5\]"), (np.full(s.n_verts, np.nan), "642 non-finite")]:
        with pytest.raises(ValueError, match=what):
            compute_basis(s, 10, potential=bad, cache=False)
    b = compute_basis(s, 10, potential=np.linspace(0, 50, s.n_verts), cache=False)
    assert b.evals[0] > 0  # a positive potential lifts the constant mode


@pytest.mark.parametrize("workers", [1, 2])
def test_two_components_have_two_zero_eigenvalues(make_bumpy_sphere, workers):
    """Each connected component has its own constant mode: a repeated eigenvalue 0, which
    single-vector Lanczos alone would find once."""
    a, b = make_bumpy_sphere(seed=0), make_bumpy_sphere(seed=1)
    s = Shape(np.concatenate([a.verts, b.verts + 5.0]), np.concatenate([a.faces, b.faces + a.n_verts]), name="two spheres")
    W, M = laplacian_and_mass(s)
    ev, phi = eigsh_smallest(W, M, 60, workers=workers)
    ref = sla.eigh(W.toarray(), np.diag(M), subset_by_index=[0, 59], eigvals_only=True)
    assert np.all(np.abs(ev[:2]) < 1e-8 * ev[2]) and ev[2] > 0.5
    np.testing.assert_allclose(ev[2:], ref[2:], rtol=1e-9)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8


def test_upper_slice_vectors_go_to_shared_rows_where_they_fit(make_bumpy_sphere):
    from torchfmap.eigensolver import _upper_slice, _upper_slice_into

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    args = (W, M, 70, 40, 60.0, 1e-12)
    ev, X, first = _upper_slice(*args)
    out = np.zeros((len(ev) + 3, s.n_verts))
    ev2, none, first2 = _upper_slice_into(out, *args)
    assert none is None and first2 == first
    np.testing.assert_array_equal(out[: len(ev)].T, X)
    small = np.zeros((len(ev) - 1, s.n_verts))
    np.testing.assert_array_equal(_upper_slice_into(small, *args)[1], X)  # too many rows: returned as usual
    assert not small.any()
