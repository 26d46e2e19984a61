"""Point maps judged and refined by geodesic distances (:mod:`torchfmap.fmap.distances`)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchfmap.data.partial import plane_cut
from torchfmap.data.synthetic import articulated_body, random_pose
from torchfmap.fmap.distances import geodesic_anchors, geodesic_refine, heat_solver, metric_distortion
from torchfmap.fmap.partial import boundary_weights
from torchfmap.prepared import PreparedShape


@pytest.fixture(scope="module")
def posed_part():
    """A 30 % cut of one pose of the synthetic body and another pose of it, at one scale; the
    poses share their vertex order, so the true map is ``kept``. Returns (part, full, kept)."""
    a = articulated_body(pose=random_pose(np.random.default_rng(3)))
    b = articulated_body(pose=random_pose(np.random.default_rng(4)))
    X = PreparedShape(b, cache=False)
    cut = plane_cut(a, 0.3, seed=2)
    Y = PreparedShape(cut.shape, scale=X.scale, cache=False)
    return Y, X, cut.kept


def _scrambled(Y, kept: np.ndarray, radius: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The true map with every part vertex within ``radius`` (Euclidean, unit-area units) of one
    vertex sent to a random full vertex: (map, wrong region mask)."""
    rng = np.random.default_rng(seed)
    centre = Y.verts[rng.integers(Y.n_verts)]
    wrong = np.linalg.norm(Y.verts - centre, axis=1) < radius
    p2p = kept.copy()
    p2p[wrong] = rng.integers(0, kept.max() + 1, int(wrong.sum()))
    return p2p, wrong


def test_refine_moves_a_wrong_region_back(posed_part):
    Y, X, kept = posed_part
    p2p, wrong = _scrambled(Y, kept, 0.25)
    assert 0.05 < wrong.mean() < 0.4
    err = lambda m: np.linalg.norm(X.verts[m] - X.verts[kept], axis=1)  # noqa: E731
    before = err(p2p)
    out = geodesic_refine(p2p, Y.verts, Y.faces, X.verts, X.faces, weights_y=boundary_weights(Y.verts, Y.faces))
    assert out.dtype == np.int64 and out.shape == kept.shape
    after = err(out)
    assert before[wrong].mean() > 0.3  # the region was far off (the body is ~1.3 tall at unit area)
    assert after[wrong].mean() < 0.05, after[wrong].mean()
    assert after.mean() < 0.04, after.mean()


def test_refine_keeps_the_true_map_and_follows_tensors(posed_part):
    Y, X, kept = posed_part
    out = geodesic_refine(torch.as_tensor(kept), Y.verts, Y.faces, X.verts, X.faces, n_anchors=32)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.int64
    err = np.linalg.norm(X.verts[out.numpy()] - X.verts[kept], axis=1)
    assert np.median(err) < 0.02 and err.mean() < 0.03


def test_shared_anchors_give_the_same_map(posed_part):
    Y, X, kept = posed_part
    p2p, _ = _scrambled(Y, kept, 0.2, seed=1)
    solvers = (heat_solver(Y.verts, Y.faces), heat_solver(X.verts, X.faces))
    anchors = geodesic_anchors(Y.verts, solvers[0], 48)
    assert anchors[0].shape == (48,) and anchors[1].shape == (48, Y.n_verts)
    a = geodesic_refine(p2p, Y.verts, Y.faces, X.verts, X.faces, solvers=solvers, anchors=anchors)
    b = geodesic_refine(p2p, Y.verts, Y.faces, X.verts, X.faces, n_anchors=48)
    np.testing.assert_array_equal(a, b)


def test_metric_distortion_sees_a_wrong_region(posed_part):
    Y, X, kept = posed_part
    p2p, _ = _scrambled(Y, kept, 0.25)
    good = metric_distortion(kept, Y.verts, Y.faces, X.verts, X.faces)
    bad = metric_distortion(p2p, Y.verts, Y.faces, X.verts, X.faces)
    assert good < 0.03 and bad > 3 * good


def test_refine_rejects_a_map_of_the_wrong_length(posed_part):
    Y, X, kept = posed_part
    with pytest.raises(ValueError, match="one X vertex per Y vertex"):
        geodesic_refine(kept[:-1], Y.verts, Y.faces, X.verts, X.faces)
