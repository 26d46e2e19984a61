"""Vector fields as operators (:mod:`torchfmap.vectorfield`), checked against closed forms on surfaces
of revolution about z, where the rotation ``V = ẑ × p`` is a divergence-free Killing field: its
derivation commutes with the Laplacian, is antisymmetric, kills the axis coordinate, and its flow
is the rotation itself."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap import Shape, compute_basis
from torchfmap.data.surfaces import spheroid as spheroid_mesh
from torchfmap.data.surfaces import torus as torus_mesh
from torchfmap.fmap.convert import pointmap_to_fmap
from torchfmap.vectorfield import (
    advect,
    derivation_operator,
    face_field,
    face_gradients,
    flow,
    gradient_field,
    operator_to_field,
    transport_field,
)


def rotation_field(points: np.ndarray) -> np.ndarray:
    """``ẑ × p`` ``[n, 3]``: unit angular speed about z."""
    return np.stack([-points[:, 1], points[:, 0], np.zeros(len(points))], -1)


def rotate_z(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def centroids(shape: Shape) -> np.ndarray:
    return shape.verts[shape.faces].mean(1)


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.fixture(scope="module")
def torus():
    s = torus_mesh()
    return s, compute_basis(s, 100, cache=False)


@pytest.fixture(scope="module")
def spheroid():
    s = spheroid_mesh()
    return s, compute_basis(s, 100, cache=False)


def test_face_gradients_of_linear_functions_are_the_tangent_part_of_their_axis():
    s = spheroid_mesh(8, 12)
    verts, faces = torch.as_tensor(s.verts), torch.as_tensor(s.faces)
    grads, areas, normals = face_gradients(verts, faces)
    a = torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64)
    g = torch.einsum("mc,mcx->mx", (verts @ a)[faces], grads)
    expected = a - (normals @ a)[:, None] * normals
    assert torch.allclose(g, expected, atol=1e-10)
    assert torch.allclose(areas, torch.as_tensor(s.face_areas()))
    assert torch.allclose(grads.sum(1), torch.zeros_like(normals), atol=1e-9)  # constants: zero gradient


@pytest.mark.parametrize("fixture", ["torus", "spheroid"])
def test_rotation_operator_commutes_with_the_laplacian_and_is_antisymmetric(fixture, request):
    shape, basis = request.getfixturevalue(fixture)
    D = derivation_operator(shape, basis, rotation_field(centroids(shape)))
    L = torch.diag(basis.evals)
    commutator = float((D @ L - L @ D).norm() / (D.norm() * L.norm()))
    antisymmetry = float((D + D.T).norm() / D.norm())
    assert commutator <= 1e-2
    assert antisymmetry <= 5e-2
    # The operator is not trivially zero: it moves x to −y (the x-component of the field).
    x, y = (basis.project(torch.as_tensor(shape.verts[:, i])) for i in (0, 1))
    assert rel(D @ x, -y) < 1e-2


def _asymmetry_and_commutator(D: torch.Tensor, evals: torch.Tensor) -> tuple[float, float]:
    L = torch.diag(evals)
    return float((D + D.T).norm() / D.norm()), float((D @ L - L @ D).norm() / (D.norm() * L.norm()))


def test_a_gradient_field_is_neither_antisymmetric_nor_commuting(spheroid):
    # The contrast that makes the two targets above meaningful: ∇z is neither divergence-free nor
    # Killing, and both measures are an order of magnitude above the rotation's.
    shape, basis = spheroid
    gradient = _asymmetry_and_commutator(
        derivation_operator(shape, basis, np.tile([0.0, 0.0, 1.0], (shape.n_faces, 1))), basis.evals)
    rotation = _asymmetry_and_commutator(
        derivation_operator(shape, basis, rotation_field(centroids(shape))), basis.evals)
    assert gradient[0] > 0.1 and gradient[0] > 50 * rotation[0]
    assert gradient[1] > 10 * rotation[1]


@pytest.mark.parametrize("fixture", ["torus", "spheroid"])
def test_rotation_kills_the_axis_coordinate(fixture, request):
    shape, basis = request.getfixturevalue(fixture)
    D = derivation_operator(shape, basis, rotation_field(centroids(shape)))
    z = basis.project(torch.as_tensor(shape.verts[:, 2]))
    assert float((D @ z).norm() / (D.norm() * z.norm())) < 1e-3


def test_per_vertex_and_per_face_fields_give_the_same_operator(torus):
    shape, basis = torus
    D_faces = derivation_operator(shape, basis, rotation_field(centroids(shape)))
    # A per-vertex field with a normal component: the projection must remove it.
    from torchfmap.gradients import vertex_normals

    per_vertex = rotation_field(shape.verts) + 0.7 * vertex_normals(shape.verts, shape.faces)
    D_verts = derivation_operator(shape, basis, per_vertex)
    assert rel(D_verts, D_faces) < 1e-2


def test_flow_rotates_functions_and_advection_carries_them_along(torus):
    shape, basis = torus
    centre = np.array([1.0, 0.0, 0.3])

    def bump(p: np.ndarray) -> np.ndarray:
        return np.exp(-np.sum((p - centre) ** 2, axis=1) / (2 * 0.5**2))

    D = derivation_operator(shape, basis, rotation_field(centroids(shape)))
    a = basis.project(torch.as_tensor(bump(shape.verts)))
    times = torch.tensor([0.0, 0.5, 1.0])
    flowed = flow(D, a, times)
    assert flowed.shape == (3, basis.k)
    assert torch.allclose(flowed[0], a)
    for t, at in zip(times[1:].tolist(), flowed[1:]):
        # exp(tD) f = f ∘ φ_t with φ_t the rotation by t
        assert rel(at, basis.project(torch.as_tensor(bump(rotate_z(shape.verts, t))))) < 3e-2
    moved = advect(shape, basis, rotation_field(centroids(shape)), bump(shape.verts), 1.0)
    along = torch.as_tensor(bump(rotate_z(shape.verts, -1.0)))  # the bump turned by +1 rad about z
    against = torch.as_tensor(bump(rotate_z(shape.verts, 1.0)))
    assert rel(moved, along) < 3e-2 < rel(moved, against)
    several = advect(shape, basis, rotation_field(centroids(shape)), bump(shape.verts), times)
    assert several.shape == (3, shape.n_verts) and torch.allclose(several[2], moved)


@pytest.mark.parametrize("fixture", ["torus", "spheroid"])
def test_operator_to_field_recovers_the_field(fixture, request):
    shape, basis = request.getfixturevalue(fixture)
    V = face_field(shape, rotation_field(centroids(shape)))
    recovered = operator_to_field(shape, basis, derivation_operator(shape, basis, V))
    assert recovered.shape == (shape.n_faces, 3)
    assert rel(recovered, V) < 1e-2


def _spectral_gap_k(evals: torch.Tensor, k_max: int) -> int:
    """The largest k ≤ k_max that does not cut a (near-)degenerate eigenspace of a symmetric shape."""
    gaps = (evals[1:k_max + 1] - evals[:k_max]) / evals[1:k_max + 1]
    return int(torch.nonzero(gaps > 1e-3).max()) + 1


def test_transport_through_identity_and_permutation_maps_gives_back_the_field():
    x = torus_mesh(48, 20)
    basis_x = compute_basis(x, 61, cache=False)
    k = _spectral_gap_k(basis_x.evals, 60)
    basis_x = basis_x.truncate(k)
    V = face_field(x, rotation_field(centroids(x)))
    D_x = derivation_operator(x, basis_x, V)
    assert torch.allclose(transport_field(torch.eye(k, dtype=torch.float64), D_x), D_x)

    rng = np.random.default_rng(0)
    perm = rng.permutation(x.n_verts)  # vertex j of Y is vertex perm[j] of X
    face_perm = rng.permutation(x.n_faces)
    inverse = np.argsort(perm)
    y = Shape(x.verts[perm], inverse[x.faces[face_perm]], name="torus-permuted")
    basis_y = compute_basis(y, k, cache=False)  # solved again: other signs, other bases of eigenspaces
    C_xy = pointmap_to_fmap(torch.as_tensor(perm), basis_x.evecs, basis_y.evecs, basis_y.mass)
    assert float((C_xy.T @ C_xy - torch.eye(k, dtype=C_xy.dtype)).norm()) < 1e-6  # an isometry: C orthonormal
    D_y = transport_field(C_xy, D_x)
    assert rel(D_y, derivation_operator(y, basis_y, V[face_perm])) < 1e-8
    assert rel(transport_field(C_xy, D_x, orthonormal=True), D_y) < 1e-6
    assert rel(operator_to_field(y, basis_y, D_y), V[face_perm]) < 2e-2


def test_dtype_and_device_follow_the_basis(torus):
    shape, basis = torus
    b32 = basis.truncate(20).to(torch.float32)
    D = derivation_operator(shape, b32, rotation_field(centroids(shape)))
    assert D.dtype == torch.float32 and D.shape == (20, 20)
    assert operator_to_field(shape, b32, D).dtype == torch.float32


def test_bad_input_is_refused_with_a_message(torus):
    shape, basis = torus
    with pytest.raises(ValueError, match="field must be"):
        derivation_operator(shape, basis, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        derivation_operator(shape, basis, np.full((shape.n_faces, 3), np.nan))
    with pytest.raises(ValueError, match="point cloud"):
        derivation_operator(Shape(shape.verts, None), basis, rotation_field(shape.verts))
    with pytest.raises(ValueError, match=r"D must be \[k, k\]"):
        operator_to_field(shape, basis, torch.zeros(5, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="k_x"):
        transport_field(torch.zeros(4, 5), torch.zeros(4, 4))
    with pytest.raises(ValueError, match="coefficients"):
        flow(torch.zeros(4, 4), torch.zeros(5), 1.0)


def test_rotated_gradients_are_divergence_free_on_a_shape_without_symmetry(make_bumpy_sphere):
    # N × ∇h is divergence-free for any h, so its operator is antisymmetric even where no Killing
    # field exists; ∇h itself is not. For piecewise-linear h the flux of N × ∇h through an edge is
    # the same from both sides (the derivative of h along the edge), so the antisymmetry is exact
    # to rounding. The rotated gradient kills h (it flows along h's level sets).
    shape = make_bumpy_sphere(4)
    basis = compute_basis(shape, 40, cache=False)
    h = torch.as_tensor(shape.verts[:, 0] + 0.5 * shape.verts[:, 1] ** 2)
    for rotated, bound in ((True, 1e-10), (False, None)):
        D = derivation_operator(shape, basis, gradient_field(shape, h, rotated=rotated))
        asym = float((D + D.T).norm() / D.norm())
        if bound is None:
            assert asym > 0.3
        else:
            assert asym < bound
            a = basis.project(h)
            assert float((D @ a).norm() / (D.norm() * a.norm())) < 1e-2
