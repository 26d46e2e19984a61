"""The point-cloud contact detector and the Laplacian cut it drives."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import expit

import torchfmap as tfm
from torchfmap.contacts import (ContactDetector, cut_contacts, cut_edges, edge_features, load_contact_detector,
                                upper_edges)
from torchfmap.operators import laplacian_and_mass
from torchfmap.prepared import PreparedShape


def _two_sheets(gap: float, n: int = 30, seed: int = 0) -> tuple[np.ndarray, int]:
    """Two jittered square grids of spacing 1/n, the second shifted by half a cell and lifted by
    ``gap`` spacings: two surfaces touching over their whole extent."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2) / n
    a = np.c_[g + rng.normal(0, 0.05 / n, g.shape), np.zeros(len(g))]
    b = np.c_[g + 0.5 / n + rng.normal(0, 0.05 / n, g.shape), np.full(len(g), gap / n)]
    return np.r_[a, b], len(g)


def _cloud_stiffness(points: np.ndarray) -> sp.csr_matrix:
    return laplacian_and_mass(tfm.Shape(points, None), n_neighbors=10)[0]


def test_detector_sums_its_trees_log_odds(tmp_path: Path):
    # tree 0: x1 <= 0.5 -> -1, else +2; tree 1: a single leaf of 0.5; baseline 0.2
    det = ContactDetector(feature=np.array([1, 0, 0, 0]), threshold=np.array([0.5, 0, 0, 0]),
                          left=np.array([1, 0, 0, 0]), right=np.array([2, 0, 0, 0]),
                          is_leaf=np.array([False, True, True, True]), value=np.array([0, -1.0, 2.0, 0.5]),
                          roots=np.array([0, 3]), baseline=0.2)
    x = np.array([[9.0, 0.1], [9.0, 0.5], [-9.0, 0.7]])
    np.testing.assert_allclose(det.probability(x), expit([0.2 - 1 + 0.5, 0.2 - 1 + 0.5, 0.2 + 2 + 0.5]), rtol=1e-12)
    det.save(tmp_path / "d.npz")
    np.testing.assert_array_equal(load_contact_detector(tmp_path / "d.npz").probability(x), det.probability(x))
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no temporary file left behind


def test_edge_features_ignore_position_rotation_and_scale():
    points, _ = _two_sheets(1.0, n=12)
    rows, cols = np.array([0, 5, 150]), np.array([1, 150, 151])
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    moved = 3.7 * points @ R.T + np.array([1.0, -2.0, 5.0])
    np.testing.assert_allclose(edge_features(moved, rows, cols), edge_features(points, rows, cols), atol=1e-4)
    np.testing.assert_array_equal(edge_features(points, cols, rows), edge_features(points, rows, cols))


@pytest.mark.parametrize("gap", [0.7, 1.5])
def test_cut_separates_two_touching_sheets(gap: float):
    points, m = _two_sheets(gap)
    L = _cloud_stiffness(points)
    W, n_cut = cut_contacts(points - points.mean(0), L)
    off = sp.triu(L, 1).tocoo()
    cross = (off.row < m) != (off.col < m)
    kept = np.asarray(W[off.row, off.col]).ravel() != 0
    assert n_cut == int((~kept).sum())
    assert kept[cross].mean() < 0.2, kept[cross].mean()  # most bridges between the sheets are gone
    assert kept[~cross].mean() > 0.9, kept[~cross].mean()  # the sheets themselves keep their edges
    np.testing.assert_allclose(np.asarray(W.sum(1)).ravel(), 0, atol=1e-10)
    assert abs(W - W.T).max() == 0 and (sp.triu(W, 1).data <= 0).all()  # still a Laplacian


def test_pieces_too_small_to_stand_alone_keep_their_edges():
    points, _ = _two_sheets(1.0, n=10)
    L = _cloud_stiffness(points)
    W, n_cut = cut_contacts(points - points.mean(0), L, threshold=-1.0)  # every edge detected
    assert n_cut == 0 and abs(W - L).max() < 1e-12  # each lone point would be a piece: nothing is cut


def test_cut_edges_removes_a_bridge_but_not_a_lone_vertex():
    """A path of 200 vertices: cutting its middle edge leaves two halves of 100, both large
    enough to stand alone; cutting the first edge would leave vertex 0 alone (0.5 % < 1 %)."""
    n = 200
    W = sp.diags([np.ones(n - 1)], [1], shape=(n, n))
    L = (sp.diags(np.asarray((W + W.T).sum(1)).ravel()) - W - W.T).tocsr()
    rows, cols, w = upper_edges(L)
    assert (cols == rows + 1).all() and (w == 1).all()
    marked = np.isin(rows, [0, n // 2])
    cut, removed = cut_edges(L, marked)
    assert removed.tolist() == (rows == n // 2).tolist()
    assert cut[n // 2, n // 2 + 1] == 0 and cut[0, 1] == -1
    np.testing.assert_allclose(np.asarray(cut.sum(1)).ravel(), 0, atol=1e-12)


def test_only_point_clouds_are_cut(make_bumpy_sphere):
    mesh = make_bumpy_sphere(2)
    for a, b in zip(laplacian_and_mass(mesh), laplacian_and_mass(mesh, cut_contacts=True)):
        assert abs(sp.csr_matrix(a) - sp.csr_matrix(b)).max() == 0 if sp.issparse(a) else np.array_equal(a, b)
    points, _ = _two_sheets(1.0)
    cloud = tfm.Shape(points, None)
    (W0, M0), (W1, M1) = laplacian_and_mass(cloud), laplacian_and_mass(cloud, cut_contacts=True)
    assert W1.nnz < W0.nnz
    np.testing.assert_array_equal(M0, M1)  # the cut leaves the masses, hence the area and scale


def test_prepared_clouds_are_keyed_by_the_cut():
    points, _ = _two_sheets(1.0, n=12)
    plain = PreparedShape(tfm.Shape(points, None), cache=False)
    cut = plain.with_cloud_laplacian(plain.cloud_neighbors, True)
    assert cut.cloud_contacts and cut.key != plain.key and cut.scale == pytest.approx(plain.scale)
    assert cut.with_cloud_laplacian(plain.cloud_neighbors, True) is cut
    assert cut.operators()[0].nnz < plain.operators()[0].nnz


def test_a_refitted_detector_changes_the_cache_key(tmp_path: Path, monkeypatch):
    import torchfmap.contacts as contacts

    points, _ = _two_sheets(1.0, n=12)
    before = PreparedShape(tfm.Shape(points, None), cache=False, cloud_contacts=True).key
    other = tmp_path / "other.npz"
    other.write_bytes(contacts.DEFAULT_DETECTOR.read_bytes() + b"\0")  # another file, another digest
    monkeypatch.setattr(contacts, "DEFAULT_DETECTOR", other)
    assert PreparedShape(tfm.Shape(points, None), cache=False, cloud_contacts=True).key != before


def test_fitted_detector_reproduces_the_classifier():
    pytest.importorskip("sklearn")
    from sklearn.ensemble import HistGradientBoostingClassifier

    from torchfmap.training.contacts import fit_detector

    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 5))
    Y = X[:, 0] + 0.5 * X[:, 3] ** 2 > 1.0
    det = fit_detector(X, Y)
    clf = HistGradientBoostingClassifier(max_iter=200, learning_rate=0.1, max_leaf_nodes=63, random_state=0).fit(X, Y)
    np.testing.assert_allclose(det.probability(X), clf.predict_proba(X)[:, 1], atol=1e-12)
    assert ((det.probability(X) > 0.5) == Y).mean() > 0.95


def test_shipped_detector_on_a_held_out_shape(faust_dir: Path):
    """tr_reg_097 (arms against the body; not among the detector's training shapes) as a cloud,
    through the 10-neighbour Laplacian the point-cloud model reads: the detector marks 98.6 % of the
    edges its mesh says are contacts and 5.5 % of the others (measured); the cut, which gives
    pieces too small to stand alone (fingers) their edges back, removes 66 % and 3.7 %."""
    from torchfmap.contacts import CONTACT_THRESHOLD
    from torchfmap.training.contacts import cloud_edges, contact_labels

    mesh = tfm.load_shape(faust_dir / "off" / "tr_reg_097.off")
    points = mesh.verts - mesh.verts.mean(0)
    rows, cols = cloud_edges(points, n_neighbors=10)  # the edges of _cloud_stiffness
    contact = contact_labels(mesh, rows, cols)
    assert contact.sum() > 500  # the shape has contacts to find
    marked = load_contact_detector().probability(edge_features(points, rows, cols)) > CONTACT_THRESHOLD
    assert marked[contact].mean() > 0.95 and marked[~contact].mean() < 0.1
    W, _ = cut_contacts(points, _cloud_stiffness(mesh.verts))
    removed = np.asarray(W[rows, cols]).ravel() == 0
    assert removed[contact].mean() > 0.55 and removed[~contact].mean() < 0.06
