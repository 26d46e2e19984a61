"""Rigid alignment (torchfmap.align): Kabsch/Umeyama in closed form, trimmed multi-start ICP."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from torchfmap import Shape, load_shape
from torchfmap.align import (
    align_shape,
    kabsch,
    prealign_rotation,
    prealign_rotations,
    register_rigid,
    rigid_icp,
    rotation_angle,
    start_rotations,
)
from torchfmap.data.remesh import subdivide
from torchfmap.data.synthetic import articulated_body
from torchfmap.prepared import PreparedShape


def _axis_angle(axis, degrees: float) -> np.ndarray:
    """The rotation by ``degrees`` about ``axis`` (Rodrigues), built independently of the module."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


@pytest.fixture(scope="module")
def body12k() -> Shape:
    """A posed generated body of 11 650 vertices (no symmetry left by the pose)."""
    return articulated_body(resolution=3, seed=3)


# ----------------------------------------------------------------------------------------- Kabsch
def test_kabsch_recovers_a_known_motion(make_rigid):
    rng = np.random.default_rng(0)
    P = rng.normal(size=(200, 3))
    R, t = make_rigid(1)
    R_hat, t_hat = kabsch(P, P @ R.T + t)
    assert np.abs(R_hat - R).max() < 1e-10 and np.abs(t_hat - t).max() < 1e-10
    R_hat, t_hat, s_hat = kabsch(P, 0.37 * P @ R.T + t, scale=True)
    assert np.abs(R_hat - R).max() < 1e-10 and abs(s_hat - 0.37) < 1e-10 and np.abs(t_hat - t).max() < 1e-10
    # Without scale the same similarity gives the same rotation (scale does not bias it).
    assert np.abs(kabsch(P, 0.37 * P @ R.T + t)[0] - R).max() < 1e-10


def test_kabsch_weights_ignore_outliers(make_rigid):
    rng = np.random.default_rng(1)
    P = rng.normal(size=(100, 3))
    R, t = make_rigid(2)
    Q = P @ R.T + t
    Q[:30] += rng.normal(size=(30, 3)) * 5  # gross outliers, given zero weight
    w = np.r_[np.zeros(30), np.ones(70)]
    R_hat, t_hat = kabsch(P, Q, weights=w)
    assert np.abs(R_hat - R).max() < 1e-10 and np.abs(t_hat - t).max() < 1e-10
    assert np.abs(kabsch(P, Q)[0] - R).max() > 1e-3  # the outliers do matter without the weights


def test_kabsch_batched_torch_keeps_kind_dtype(make_rigid):
    rng = np.random.default_rng(2)
    P = torch.as_tensor(rng.normal(size=(4, 50, 3)))
    Rs = torch.stack([torch.as_tensor(make_rigid(i)[0]) for i in range(4)])
    ts = torch.as_tensor(rng.normal(size=(4, 3)))
    R_hat, t_hat = kabsch(P, P @ Rs.transpose(1, 2) + ts[:, None])
    assert R_hat.shape == (4, 3, 3) and t_hat.shape == (4, 3)
    assert (R_hat - Rs).abs().max() < 1e-10 and (t_hat - ts).abs().max() < 1e-10
    R32, _ = kabsch(P[0].float(), P[0].float() @ Rs[0].float().T)
    assert R32.dtype == torch.float32 and isinstance(R32, torch.Tensor) and (R32 - Rs[0].float()).abs().max() < 1e-5
    Rn, _ = kabsch(P[0].numpy().astype(np.float32), (P[0] @ Rs[0].T).numpy().astype(np.float32))
    assert isinstance(Rn, np.ndarray) and Rn.dtype == np.float32


def test_kabsch_never_reflects():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(60, 3))
    P = np.linalg.qr(X - X.mean(0))[0] * [3.0, 2.0, 1.0]  # centred, exactly uncorrelated axes of decreasing spread
    mirrored = P * [1.0, 1.0, -1.0]  # the best orthogonal fit is this reflection
    R, _ = kabsch(P, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # Of the proper candidates, the identity costs 4 Σ z², the half-turns about x and y 4 Σ y² and
    # 4 Σ x²: z is the thinnest axis, so the best rotation leaves the points where they are.
    np.testing.assert_allclose(R, np.eye(3), atol=1e-10)


def test_kabsch_planar_and_collinear_inputs(make_rigid):
    rng = np.random.default_rng(4)
    planar = np.c_[rng.normal(size=(40, 2)), np.zeros(40)]
    R, t = make_rigid(5)
    R_hat, t_hat = kabsch(planar, planar @ R.T + t)  # a plane fixes a rotation uniquely
    assert np.linalg.det(R_hat) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R_hat - R).max() < 1e-10 and np.abs(t_hat - t).max() < 1e-10
    line = np.outer(rng.normal(size=30), [1.0, 2.0, 2.0])
    R_hat, t_hat = kabsch(line, line @ R.T + t)  # rotation about the line is free: any fit must be exact
    assert np.linalg.det(R_hat) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(line @ R_hat.T + t_hat - (line @ R.T + t)).max() < 1e-10


def test_kabsch_rejects_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        kabsch(np.zeros((5, 3)), np.zeros((6, 3)))
    with pytest.raises(ValueError, match=r"\[n, 3\]"):
        kabsch(np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        kabsch(np.full((5, 3), np.nan), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        kabsch(np.ones((5, 3)), np.ones((5, 3)), weights=-np.ones(5))


# ----------------------------------------------------------------------------------------- starts
def test_start_rotations_are_the_cube_group():
    S = start_rotations(24)
    np.testing.assert_allclose(S[0], np.eye(3))
    assert np.allclose(np.linalg.det(S), 1.0)
    keys = {tuple(np.rint(M).astype(int).ravel()) for M in S}
    assert len(keys) == 24
    assert all(tuple(np.rint(A @ B).astype(int).ravel()) in keys for A in S for B in S)  # closed: a group
    # Every rotation lies within the group's covering radius (62.8°) of a start.
    rng = np.random.default_rng(0)
    for _ in range(100):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r)) * (1 if np.linalg.det(q * np.sign(np.diag(r))) > 0 else -1)
        assert min(rotation_angle(M, q) for M in S) < math.radians(62.9)
    more = start_rotations(60)
    assert more.shape == (60, 3, 3) and np.allclose(np.linalg.det(more), 1.0)


def test_rotation_angle_small_and_large():
    assert rotation_angle(_axis_angle([1, 2, 3], 1e-6 * 180 / math.pi)) == pytest.approx(1e-6, rel=1e-9)
    assert rotation_angle(_axis_angle([1, 0, 1], 150.0)) == pytest.approx(math.radians(150.0), rel=1e-12)


# -------------------------------------------------------------------------------------------- ICP
def test_icp_recovers_20_degrees_on_a_12k_body(body12k):
    R, t = _axis_angle([1, 2, 3], 20.0), np.array([0.1, -0.2, 0.3])
    target = body12k.verts @ R.T + t
    R_hat, t_hat = rigid_icp(body12k.verts, target)  # the contract: defaults, exact copy
    assert rotation_angle(R_hat, R) < 1e-4 and np.linalg.norm(t_hat - t) < 1e-4
    R_hat, t_hat = rigid_icp(torch.as_tensor(body12k.verts), torch.as_tensor(target), n_starts=1)
    assert isinstance(R_hat, torch.Tensor) and rotation_angle(R_hat, R) < 1e-10


def test_icp_resampled_target_on_the_surface(body12k):
    """Source: 12 000 random points of the surface, none a target vertex; paired with surface points."""
    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(body12k.verts, body12k.faces, process=False), 12000, seed=1)
    R, t = _axis_angle([-2, 1, 0.5], 20.0), np.array([0.05, 0.3, -0.1])
    res = register_rigid(pts, body12k.verts @ R.T + t, target_faces=body12k.faces, n_starts=1)
    assert rotation_angle(res.R, R) < 1e-4 and np.linalg.norm(res.t - t) < 1e-4 and res.converged
    # Nearest vertices alone leave a bias of the order of the edge length: the surface pairing matters.
    vert = register_rigid(pts, body12k.verts @ R.T + t, n_starts=1)
    assert rotation_angle(vert.R, R) > 3 * rotation_angle(res.R, R)


def test_trimmed_icp_with_partial_overlap(body12k):
    v = body12k.verts
    keep = v[:, 0] < np.quantile(v[:, 0], 0.7)  # cut 30 % of the body away from the target
    R, t = _axis_angle([0, 1, 1], 20.0), np.array([0.2, 0.0, -0.1])
    target = v[keep] @ R.T + t
    init = (np.eye(3), t + v[keep].mean(0) @ R.T - v.mean(0))  # centroids do not coincide for a part
    trimmed = register_rigid(v, target, trim=0.35, n_starts=1, init=init)
    assert rotation_angle(trimmed.R, R) < 1e-4 and np.linalg.norm(trimmed.t - t) < 1e-4
    plain = register_rigid(v, target, n_starts=1, init=init)
    assert rotation_angle(plain.R, R) > 1e-2  # the missed part pulls plain ICP away


def test_multistart_finds_large_rotations(make_bumpy_sphere):
    """Rotations of 150-170 degrees: 24 starts find every one; a single start from the identity
    misses some (which ones depends on the bumps' floating-point details, so the test asks for at
    least one) and is never better."""
    s = make_bumpy_sphere(4)
    t = np.array([1.0, 2.0, 3.0])
    missed = 0
    for axis, angle in (([1, -1, 2], 150.0), ([0, 1, 0], 170.0), ([1, 1, 0], 160.0), ([2, 0, -1], 165.0)):
        R = _axis_angle(axis, angle)
        target = s.verts @ R.T + t
        single = register_rigid(s.verts, target, n_starts=1)
        multi = register_rigid(s.verts, target, n_starts=24)
        assert rotation_angle(multi.R, R) < 1e-6, (axis, angle)
        assert multi.rms <= single.rms + 1e-9
        if rotation_angle(single.R, R) > 0.5:
            missed += 1
            assert multi.start > 0 and multi.start_rms[multi.start] < 0.99 * multi.start_rms[0]
    assert missed >= 1


def test_icp_with_scale(make_bumpy_sphere):
    s = make_bumpy_sphere(3)
    R, t = _axis_angle([0, 0, 1], 15.0), np.array([0.3, 0.0, 0.0])
    R_hat, _, s_hat = rigid_icp(s.verts, 1.7 * s.verts @ R.T + t, scale=True, n_starts=1)
    assert rotation_angle(R_hat, R) < 1e-8 and abs(float(s_hat) - 1.7) < 1e-8


def test_align_shape_and_prealign(make_bumpy_sphere):
    s = make_bumpy_sphere(3)
    R, t = _axis_angle([3, 1, 0], 100.0), np.array([5.0, 0.0, -1.0])
    moved = Shape(s.verts @ R.T + t, s.faces, name="moved")
    aligned, _ = align_shape(s, moved)
    assert aligned.n_verts == s.n_verts and np.array_equal(aligned.faces, s.faces)
    assert np.abs(aligned.verts - moved.verts).max() < 1e-8
    # Prepared shapes are centred and of unit area: only the rotation is left to find.
    A, B = PreparedShape(s, cache=False), PreparedShape(moved, cache=False)
    Rp = prealign_rotation(B, A)
    assert np.abs(B.verts @ Rp.T - A.verts).max() < 1e-8
    fits = prealign_rotations(B, A, n=3)
    assert 1 <= len(fits) <= 3 and np.abs(B.verts @ fits[0].T - A.verts).max() < 1e-8  # the best fit first
    for i, Ri in enumerate(fits):
        assert abs(np.linalg.det(Ri) - 1) < 1e-10
        assert all(rotation_angle(Ri, Rj) >= np.pi / 4 - 1e-9 for Rj in fits[:i])  # distinct local fits


def test_prealign_rotations_offers_the_second_fit_of_a_symmetric_shape():
    """An elongated box fits itself upside down as well as upright (the RMS cannot tell them apart):
    both turns must be offered."""
    import trimesh

    box = trimesh.creation.box([1.0, 2.0, 4.0]).subdivide().subdivide()
    A = PreparedShape(Shape(box.vertices, box.faces, name="box"), cache=False)
    fits = prealign_rotations(A, A, n=4, n_starts=24)
    angles = sorted(rotation_angle(R) for R in fits)
    assert angles[0] < 1e-6 and any(abs(a - np.pi) < 1e-6 for a in angles), angles
    with pytest.raises(ValueError, match="n >= 1"):
        prealign_rotations(A, A, n=0)


def test_icp_rejects_bad_input():
    pts = np.random.default_rng(0).normal(size=(20, 3))
    with pytest.raises(ValueError, match="trim"):
        rigid_icp(pts, pts, trim=1.5)
    with pytest.raises(ValueError, match="method"):
        rigid_icp(pts, pts, method="normal")
    with pytest.raises(ValueError, match="target_faces"):
        rigid_icp(pts, pts, target_faces=np.array([[0, 1, 99]]))
    with pytest.raises(ValueError, match="init"):
        rigid_icp(pts, pts, init=(np.eye(3) * 2, np.zeros(3)))


def test_icp_faust_subdivided_scan(faust_dir):
    """A subdivided FAUST_r scan (19 990 vertices, on the surface but off the vertices) onto the original."""
    s = load_shape(faust_dir / "off" / "tr_reg_000.off")
    sub = subdivide(s)
    R, t = _axis_angle([1, 2, 3], 20.0), np.array([0.1, -0.2, 0.3])
    res = register_rigid(sub.verts, s.verts @ R.T + t, target_faces=s.faces, n_starts=1)
    assert rotation_angle(res.R, R) < 1e-4 and np.linalg.norm(res.t - t) < 1e-4


def test_align_command_moves_the_source_back(tmp_path, make_bumpy_sphere, make_rigid, capsys):
    from torchfmap.cli import main
    from torchfmap.shape import Shape, load_shape, save_shape

    s = make_bumpy_sphere(3, seed=2, amplitude=0.3)
    R, t = make_rigid(5)
    save_shape(s, tmp_path / "target.off")
    save_shape(Shape(s.verts @ R.T + t, s.faces), tmp_path / "moved.off")
    out = tmp_path / "aligned.off"
    assert main(["align", str(tmp_path / "moved.off"), str(tmp_path / "target.off"), "-o", str(out)]) == 0
    assert "RMS to target" in capsys.readouterr().out
    assert np.abs(load_shape(out).verts - s.verts).max() < 1e-6
    assert main(["align", str(tmp_path / "moved.off"), str(tmp_path / "target.off"), "-o", str(out),
                 "--trim", "1.5"]) == 2
    assert "--trim must lie in [0, 1)" in capsys.readouterr().err
