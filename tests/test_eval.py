"""Exact geodesic evaluation against closed forms."""
from __future__ import annotations

import numpy as np

from torchfmap import Shape
from torchfmap.eval import GeodesicDistances, evaluate_pairs


def plane(n: int = 21) -> Shape:
    """A flat square ``[0, 1]²`` triangulated on an ``n × n`` grid: geodesics are straight lines."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return Shape(verts, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]))


def test_exact_distances_on_a_plane_are_euclidean():
    s = plane()
    geo = GeodesicDistances(s)
    rng = np.random.default_rng(0)
    for v in rng.integers(0, s.n_verts, 5):
        targets = rng.integers(0, s.n_verts, 7)
        want = np.linalg.norm(s.verts[targets] - s.verts[v], axis=1)
        np.testing.assert_allclose(geo.lookup(int(v), targets), want, atol=1e-9)  # radius-bounded propagation
        np.testing.assert_allclose(geo.from_source(int(v))[targets], want, atol=1e-9)


def test_errors_are_zero_for_the_truth_and_exact_for_a_shift():
    s = plane()
    gt = np.arange(s.n_verts)
    shifted = gt.copy()
    shifted[gt % 21 < 20] += 1  # one grid step (1/20) along y where possible
    e_true, e_shift = evaluate_pairs({0: (s, None)}, [(0, gt, gt, gt), (0, shifted, gt, gt)])
    assert e_true.max() == 0.0
    moved = gt % 21 < 20
    np.testing.assert_allclose(e_shift[moved], 0.05, atol=1e-9)  # √area = 1
    heat = evaluate_pairs({0: (s, None)}, [(0, shifted, gt, gt)], method="heat")[0]
    assert 0 < np.median(np.abs(heat[moved] - 0.05)) < 0.01  # the heat method only approximates (worst at the border)
