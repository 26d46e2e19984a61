"""The disk cache of bases: hits, misses, truncation, damage, atomic writes, concurrent writers."""
from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np
import pytest
import torch

import torchfmap.prepared as spectral  # where bases are solved and cached
from torchfmap import Shape, cache_dir, clear_cache, compute_bases, compute_basis
from torchfmap.eigensolver import can_fork
from torchfmap.cache import cache_key, load_entry, save_entry


def entries(d):
    return sorted(p.name for p in d.iterdir() if p.suffix == ".npz")


def leftovers(d):
    return sorted(p.name for p in d.iterdir() if p.suffix != ".npz")


@pytest.fixture
def count_solves(monkeypatch):
    """Counts calls of the eigensolve behind compute_basis."""
    calls = []
    real = spectral._solve

    def counting(*args, **kwargs):
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(spectral, "_solve", counting)
    return calls


@pytest.fixture
def forbid_solve(monkeypatch):
    def install():
        def boom(*args, **kwargs):
            raise AssertionError("recomputed although the cache holds the basis")

        monkeypatch.setattr(spectral, "_solve", boom)

    return install


def test_cache_dir_resolution(tmp_cache, tmp_path, monkeypatch):
    assert cache_dir() == tmp_cache
    explicit = tmp_path / "explicit"
    assert cache_dir(explicit) == explicit and explicit.is_dir()
    monkeypatch.delenv("TORCHFMAP_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "torchfmap"


def test_second_call_is_bit_identical(tmp_cache, make_bumpy_sphere, count_solves):
    s = make_bumpy_sphere(3)
    b1 = compute_basis(s, 20)
    assert count_solves == [20]
    files = entries(tmp_cache)
    assert len(files) == 1 and files[0].endswith("-basis-lumped.npz")
    assert leftovers(tmp_cache) == []
    b2 = compute_basis(s, 20)
    assert len(count_solves) == 1, "second call recomputed"
    for name in ("evals", "evecs", "mass"):
        assert torch.equal(getattr(b1, name), getattr(b2, name)), name
    assert entries(tmp_cache) == files
    # an equal copy of the shape (same bytes) hits the same entry
    b3 = compute_basis(Shape(s.verts.copy(), s.faces.copy(), name="other"), 20)
    assert len(count_solves) == 1 and torch.equal(b3.evecs, b1.evecs)


def test_cache_false_neither_reads_nor_writes(tmp_cache, make_bumpy_sphere, count_solves):
    s = make_bumpy_sphere(2)
    compute_basis(s, 10, cache=False)
    assert entries(tmp_cache) == []
    compute_basis(s, 10)
    compute_basis(s, 10, cache=False)
    assert len(count_solves) == 3


def test_explicit_cache_dir_argument(tmp_cache, tmp_path, make_bumpy_sphere):
    other = tmp_path / "other-cache"
    compute_basis(make_bumpy_sphere(2), 10, cache_dir=other)
    assert len(entries(other)) == 1 and entries(tmp_cache) == []


def test_changed_vertices_or_parameters_recompute(tmp_cache, make_bumpy_sphere, count_solves):
    s = make_bumpy_sphere(3)
    b = compute_basis(s, 15)
    v = s.verts.copy()
    v[7] += 1e-9
    moved = Shape(v, s.faces)
    bm = compute_basis(moved, 15)
    assert len(count_solves) == 2 and len(entries(tmp_cache)) == 2
    assert not torch.equal(bm.evecs, b.evecs)
    bf = compute_basis(s, 15, mass="fem")
    assert len(count_solves) == 3 and len(entries(tmp_cache)) == 3
    assert not torch.allclose(bf.evals[1:], b.evals[1:], rtol=1e-6)
    # a potential (Hamiltonian basis) is part of the key too
    compute_basis(s, 15, potential=np.linspace(0, 1, s.n_verts))
    assert len(count_solves) == 4 and len(entries(tmp_cache)) == 4
    # and everything hits now
    compute_basis(moved, 15)
    compute_basis(s, 15, mass="fem")
    assert len(count_solves) == 4
    keys = {
        cache_key("basis", s.verts, s.faces, {"laplacian": "cotan", "mass": "lumped"}),
        cache_key("basis", v, s.faces, {"laplacian": "cotan", "mass": "lumped"}),
        cache_key("basis", s.verts, s.faces, {"laplacian": "cotan", "mass": "fem"}),
        cache_key("basis", s.verts, s.faces[:, [1, 2, 0]], {"laplacian": "cotan", "mass": "lumped"}),
    }
    assert len(keys) == 4


def test_truncation_from_larger_cached_basis(tmp_cache, make_bumpy_sphere, forbid_solve):
    s = make_bumpy_sphere(3)
    big = compute_basis(s, 30)
    forbid_solve()
    small = compute_basis(s, 12)
    assert small.k == 12
    assert torch.equal(small.evals, big.evals[:12]) and torch.equal(small.evecs, big.evecs[:, :12])
    assert torch.equal(compute_basis(s, 30).evecs, big.evecs)
    with pytest.raises(AssertionError, match="recomputed"):
        compute_basis(s, 31)  # more than cached: must recompute


def test_larger_request_replaces_smaller_entry(tmp_cache, make_bumpy_sphere, count_solves):
    s = make_bumpy_sphere(3)
    compute_basis(s, 10)
    compute_basis(s, 25)
    assert len(count_solves) == 2 and len(entries(tmp_cache)) == 1
    compute_basis(s, 20)
    assert len(count_solves) == 2


def test_corrupt_entry_is_a_miss_and_rewritten(tmp_cache, make_bumpy_sphere, count_solves):
    s = make_bumpy_sphere(3)
    b1 = compute_basis(s, 20)
    (name,) = entries(tmp_cache)
    p = tmp_cache / name
    good = p.read_bytes()
    p.write_bytes(good[: len(good) // 2])  # truncated, e.g. by a full disk or a killed copy
    assert load_entry(p.stem) is None
    b2 = compute_basis(s, 20)
    assert len(count_solves) == 2
    assert torch.equal(b1.evals, b2.evals) and torch.equal(b1.evecs, b2.evecs)
    assert p.stat().st_size == len(good)
    assert load_entry(p.stem) is not None
    # garbage of the right name is a miss too
    p.write_bytes(b"not a zip file at all")
    compute_basis(s, 20)
    assert len(count_solves) == 3 and load_entry(p.stem) is not None


def test_clear_cache(tmp_cache, make_bumpy_sphere):
    s = make_bumpy_sphere(2)
    compute_basis(s, 8)
    compute_basis(s, 8, mass="fem")
    (tmp_cache / ".basis-x.abc.tmp").write_bytes(b"stale")
    keep = tmp_cache / "README.txt"
    keep.write_text("not a cache entry")
    assert clear_cache() == 3
    assert entries(tmp_cache) == [] and sorted(p.name for p in tmp_cache.iterdir()) == ["README.txt"]
    assert clear_cache() == 0


def test_atomic_write_leaves_nothing_on_failure(tmp_cache, make_bumpy_sphere, monkeypatch):
    real_savez = np.savez

    def failing_savez(file, *args, **kwargs):
        file.write(b"PK\x03\x04 half an archive")  # bytes hit the temporary file, then the disk fails
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(OSError, match="No space left"):
        save_entry("basis-test", {"a": np.arange(5.0)})
    assert list(tmp_cache.iterdir()) == []

    s = make_bumpy_sphere(2)
    try:
        compute_basis(s, 8)
    except OSError:
        pass
    assert list(tmp_cache.iterdir()) == [], "partial entry or temporary file left behind"

    # an existing good entry survives a failed overwrite
    monkeypatch.setattr(np, "savez", real_savez)
    p = save_entry("basis-test", {"a": np.arange(5.0)})
    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(OSError):
        save_entry("basis-test", {"a": np.zeros(3)})
    np.testing.assert_array_equal(load_entry("basis-test")["a"], np.arange(5.0))
    assert [x.name for x in tmp_cache.iterdir()] == [p.name]


def _concurrent_worker(verts, faces, k, directory, barrier, queue):
    try:
        import torchfmap.prepared as spectral
        from torchfmap import Shape, compute_basis

        real_save = spectral.save_entry

        def synchronised_save(*args, **kwargs):
            # both processes have missed and solved; now they write the same key at the same moment
            barrier.wait(timeout=120)
            return real_save(*args, **kwargs)

        spectral.save_entry = synchronised_save
        shape = Shape(verts, faces)
        barrier.wait(timeout=120)
        b = compute_basis(shape, k, cache_dir=directory)
        queue.put((os.getpid(), "ok", b.evals.numpy()))
    except BaseException as exc:  # noqa: BLE001 - report anything to the parent
        queue.put((os.getpid(), "error", repr(exc)))


def test_concurrent_writers_same_key(tmp_cache, make_bumpy_sphere, forbid_solve):
    s = make_bumpy_sphere(4)  # 2562 vertices: both processes are still solving when the other starts
    k = 30
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    queue = ctx.Queue()
    procs = [
        ctx.Process(target=_concurrent_worker, args=(s.verts, s.faces, k, str(tmp_cache), barrier, queue))
        for _ in range(2)
    ]
    for p in procs:
        p.start()
    results = [queue.get(timeout=180) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert all(status == "ok" for _, status, _ in results), results
    np.testing.assert_array_equal(results[0][2], results[1][2])
    assert len(entries(tmp_cache)) == 1 and leftovers(tmp_cache) == []
    forbid_solve()
    b = compute_basis(s, k)  # loads the entry the two processes raced to write
    np.testing.assert_array_equal(b.evals.numpy(), results[0][2])


def test_compute_bases_two_at_a_time(tmp_cache, make_bumpy_sphere, count_solves):
    """compute_bases gives compute_basis's results, solving pairs of shapes at once (one forked)."""
    shapes = [make_bumpy_sphere(3, seed=s) for s in range(3)]
    out = compute_bases(shapes, 20)
    # the second shape of the first pair is solved in the child, where this counter does not see it
    assert len(count_solves) == (2 if can_fork() else 3)
    assert len(entries(tmp_cache)) == 3
    for s, b in zip(shapes, out):
        ref = compute_basis(s, 20, cache=False)
        np.testing.assert_allclose(b.evals[1:], ref.evals[1:], rtol=1e-10)
        np.testing.assert_allclose(b.evecs, ref.evecs, atol=1e-8)
    count_solves.clear()
    again = compute_bases(shapes, 20)
    assert count_solves == []
    assert all(torch.equal(a.evecs, b.evecs) for a, b in zip(out, again))
    twice = compute_bases([shapes[0], shapes[0]], 20, cache=False)  # a repeated shape is solved once
    assert count_solves == [20] and torch.equal(twice[0].evecs, twice[1].evecs)


def test_compute_bases_raises_the_error_of_either_shape(tmp_cache, make_bumpy_sphere, make_icosphere):
    with pytest.raises(ValueError, match="42 vertices"):
        compute_bases([make_bumpy_sphere(3), make_icosphere(1)], 42)  # the icosphere is the child's
