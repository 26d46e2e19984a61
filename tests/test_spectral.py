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
from torchfmap.ordering import nested_dissection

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
@pytest.mark.parametrize("ordering", ["colamd", "nested-dissection"])
@pytest.mark.parametrize("mass, k", [("fem", 25), ("lumped", 50)])
def test_repeated_eigenvalues_on_symmetric_mesh(make_icosphere, mass, k, ordering, workers):
    s = make_icosphere(4)
    W, M = laplacian_and_mass(s, mass=mass)
    # workers=2 (lumped mass): two spectrum slices, stitched between the 13-fold l = 6 cluster's neighbours
    ev, _ = eigsh_smallest(W, M, k, coords=s.verts if ordering == "nested-dissection" else None, workers=workers)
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


def test_sparser_ordering_is_kept(make_icosphere, monkeypatch):
    """Of COLAMD and nested dissection, the solver keeps the factorisation with less fill."""
    import torchfmap.eigensolver as es

    s = make_icosphere(5)
    W, M = laplacian_and_mass(s)
    A = (W + 1e-3 * sp.diags(M)).tocsc()
    factors = []
    real_splu = es.spla.splu

    def spy(B, **kw):
        lu = real_splu(B, **kw)
        factors.append((kw.get("permc_spec", "COLAMD"), lu.L.nnz + lu.U.nnz))
        return lu

    monkeypatch.setattr(es.spla, "splu", spy)
    solve = _shifted_solver(A, s.verts, spd=True)
    b = np.random.default_rng(1).standard_normal(s.n_verts)
    np.testing.assert_allclose(A @ solve(b), b, atol=1e-8 * np.abs(b).max())
    (_, fill_colamd), (_, fill_nd) = factors
    kept_nd = not hasattr(solve, "__self__")  # the permuting closure, not SuperLU's bound method
    assert kept_nd == (fill_nd < fill_colamd)


def test_nested_dissection_ordering_cuts_fill(make_icosphere):
    s = make_icosphere(5)  # 10242 vertices
    W, M = laplacian_and_mass(s)
    A = (W + 1e-3 * sp.diags(M)).tocsc()
    perm = nested_dissection(A, s.verts)
    np.testing.assert_array_equal(np.sort(perm), np.arange(s.n_verts))
    colamd = spla.splu(A)
    nd = spla.splu(A[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    assert nd.L.nnz + nd.U.nnz < 0.8 * (colamd.L.nnz + colamd.U.nnz)
    with pytest.raises(ValueError, match="coords has 3 rows"):
        nested_dissection(A, s.verts[:3])


def test_nested_dissection_solver_matches_colamd(make_bumpy_sphere):
    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ev_nd, phi_nd = eigsh_smallest(W, M, 30, coords=s.verts)
    ev, phi = eigsh_smallest(W, M, 30)
    np.testing.assert_allclose(ev_nd[1:], ev[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev_nd, phi_nd).max() < 1e-8


def test_shifted_solver_falls_back_to_pivoting_when_not_spd(make_icosphere, monkeypatch):
    import torchfmap.eigensolver as es

    calls = []
    real_splu = es.spla.splu
    monkeypatch.setattr(es.spla, "splu", lambda A, **kw: calls.append(kw) or real_splu(A, **kw))
    s = make_icosphere(3)
    W, M = laplacian_and_mass(s)
    A = (W - 5.0 * sp.diags(M)).tocsc()  # between eigenvalues 2 and 6: indefinite
    solve = _shifted_solver(A, s.verts, spd=True)
    # COLAMD, then the unpivoted nested dissection, found not SPD and replaced by a pivoted one
    assert [c.get("diag_pivot_thresh") for c in calls] == [None, 0.0, None]
    b = np.random.default_rng(0).standard_normal(s.n_verts)
    x = solve(b)
    assert np.linalg.norm(A @ x - b) < 1e-10 * np.linalg.norm(b) * np.abs(A).max() * s.n_verts
    calls.clear()
    _shifted_solver((W + 1e-3 * sp.diags(M)).tocsc(), s.verts, spd=True)
    assert [c.get("diag_pivot_thresh") for c in calls] == [None, 0.0]  # SPD: no pivoted retry


def test_two_slices_match_one_slice(make_bumpy_sphere):
    """Spectrum slicing (the upper slice in a forked process) gives the single-slice result."""
    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ev1, phi1 = eigsh_smallest(W, M, 60, coords=s.verts, workers=1)
    ev2, phi2 = eigsh_smallest(W, M, 60, coords=s.verts, workers=2)
    np.testing.assert_allclose(ev2[1:], ev1[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev2, phi2).max() < 1e-8
    assert np.abs(phi2.T @ (M[:, None] * phi2) - np.eye(60)).max() < 1e-10
    # no repeated eigenvalues on the bumpy sphere: the same vectors, signs fixed the same way
    np.testing.assert_allclose(phi2, phi1, atol=1e-6)


def test_slices_that_do_not_cover_fall_back(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 50, workers=1)
    calls = []
    real_nearest = es._nearest
    monkeypatch.setattr(es, "_nearest", lambda W, M, k, tau, *a: calls.append(k) or real_nearest(W, M, k, tau, *a))
    # an upper slice far above the lower one leaves a gap
    monkeypatch.setattr(es, "_slice_plan", lambda k, area: (30, 100 * ref[-1], 25))
    ev, phi = eigsh_smallest(W, M, 50, workers=2)
    assert calls == [30, 50]  # the lower slice here, then the single-slice solve (the child's call is not seen)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8


def test_failing_child_falls_back(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 50, workers=1)
    real_nearest = es._nearest

    def upper_fails(W, M, k, tau, *a):
        if tau > 0:  # only the upper slice, in the child, is centred above zero
            raise MemoryError("no memory for the upper slice")
        return real_nearest(W, M, k, tau, *a)

    monkeypatch.setattr(es, "_nearest", upper_fails)
    ev, _ = eigsh_smallest(W, M, 50, workers=2)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)


def test_stitch_cuts_at_the_widest_gap_of_the_overlap():
    from torchfmap.eigensolver import _stitch

    vec = lambda lam: np.tile(lam, (3, 1))  # columns tagged by their eigenvalue
    low = np.array([0.0, 1.0, 2.0, 3.0, 3.1, 3.2, 5.0, 5.5, 6.0])  # trusted below 5.0 (2 guard pairs)
    high = np.array([2.0, 3.0, 3.1, 3.2, 5.0, 5.5, 6.0, 7.0, 8.0, 9.0, 10.0])  # nearest 6: trusted |λ − 6| < 3
    ev, X = _stitch((low, vec(low)), (high, vec(high)), 6.0, 9)
    # overlap (3, 5): the cut falls in the 3.2 → 5 gap, so the 3.1–3.2 cluster comes whole from one slice
    np.testing.assert_array_equal(ev, [0, 1, 2, 3, 3.1, 3.2, 5, 5.5, 6])
    np.testing.assert_array_equal(X[0], ev)
    assert len(_stitch((low, vec(low)), (high, vec(high)), 6.0, 11)[0]) == 11
    assert _stitch((low, vec(low)), (high, vec(high)), 6.0, 12) is None  # high trusted below 9 only: 11 values
    far = high + 3.0  # nearest 9: trusted above 6, low trusted below 5: a gap
    assert _stitch((low, vec(low)), (far, vec(far)), 9.0, 9) is None
    cluster = np.array([0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0])  # low trusted below 3.0
    high2 = np.array([2.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 4.0, 5.0, 6.0])
    ev, _ = _stitch((cluster, vec(cluster)), (high2, vec(high2)), 3.5, 9)  # high trusted on (2, 5)
    np.testing.assert_array_equal(ev, [0, 1, 2, 3, 3, 3, 3, 3, 3])  # the 6 copies all from the upper slice


def test_failing_lower_slice_stops_the_child(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    real_nearest = es._nearest

    def lower_fails(W, M, k, tau, *a):
        if tau < 0:
            raise KeyboardInterrupt
        return real_nearest(W, M, k, tau, *a)

    monkeypatch.setattr(es, "_nearest", lower_fails)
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
    theta, y = _lanczos(_diagonal_op(d), len(d), 5, 1e-12, rng.standard_normal(len(d)))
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
    theta, _ = _lanczos(_diagonal_op(d), 400, 4, 1e-12, v0)
    np.testing.assert_allclose(np.sort(theta), [7.0, 8.0, 9.0, 10.0], rtol=1e-12)


def test_lanczos_that_does_not_converge_returns_none():
    from torchfmap.eigensolver import _lanczos

    # 200 wanted values of a dense cluster: no Krylov space of 3k + 60 steps resolves them
    d = 1.0 + 1e-3 * np.random.default_rng(0).random(20000)
    assert _lanczos(_diagonal_op(d), len(d), 200, 1e-12, np.ones(len(d))) is None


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


def test_unconverged_lanczos_falls_back_to_arpack(make_bumpy_sphere, monkeypatch):
    import torchfmap.eigensolver as es

    s = make_bumpy_sphere()
    W, M = laplacian_and_mass(s)
    ref, _ = eigsh_smallest(W, M, 40, workers=1)
    monkeypatch.setattr(es, "_lanczos", lambda *a: None)
    ev, phi = eigsh_smallest(W, M, 40, workers=1)
    np.testing.assert_allclose(ev[1:], ref[1:], rtol=1e-10)
    assert relative_residuals(W, M, ev, phi).max() < 1e-8
