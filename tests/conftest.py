"""Shared fixtures: the real-data folder, an isolated cache directory, and small synthetic meshes.

No test may write into the user's cache or into ``../shared``: a fixture for the whole test run points
``TORCHFMAP_CACHE`` at a temporary folder before anything runs, and ``tmp_cache`` gives a test its
own empty one. The shared fixtures are package-scoped: every test lives in this one folder, so
each is built once for the whole run.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import tqdm
import trimesh

from torchfmap import Shape

# tqdm's monitor thread, started by the first progress bar and never stopped, would make every
# later test of the forked-children paths skip: they refuse to fork while another thread runs.
tqdm.tqdm.monitor_interval = 0

REPO_ROOT = Path(__file__).resolve().parents[1]
FAUST_DIR = REPO_ROOT.parent / "shared" / "data" / "FAUST_r"


@pytest.fixture(scope="package", autouse=True)
def _isolated_cache_env(tmp_path_factory):
    """For the whole test run: any cache write (even from module-scoped fixtures) lands in a temporary folder."""
    old = os.environ.get("TORCHFMAP_CACHE")
    os.environ["TORCHFMAP_CACHE"] = str(tmp_path_factory.mktemp("torchfmap-cache-run"))
    yield
    if old is None:
        os.environ.pop("TORCHFMAP_CACHE", None)
    else:
        os.environ["TORCHFMAP_CACHE"] = old


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch) -> Path:
    """A fresh, empty cache directory for this test, set as ``$TORCHFMAP_CACHE``."""
    d = tmp_path / "cache"
    d.mkdir()
    monkeypatch.setenv("TORCHFMAP_CACHE", str(d))
    return d


@pytest.fixture(scope="package")
def faust_dir() -> Path:
    """``../shared/data/FAUST_r`` relative to the repository root; skips when absent."""
    if not (FAUST_DIR / "off").is_dir():
        pytest.skip(f"real data not available: {FAUST_DIR}")
    return FAUST_DIR


# ---------------------------------------------------------------------------------------------
# Mesh helpers (plain functions, also exposed as fixtures so test modules need not import conftest)


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> Shape:
    """A unit (or ``radius``) icosphere; ``10·4^s + 2`` vertices."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Shape(np.asarray(m.vertices), np.asarray(m.faces), name=f"icosphere{subdivisions}")


def torus(major_radius: float = 1.0, minor_radius: float = 0.35, major_sections: int = 48, minor_sections: int = 24) -> Shape:
    """A closed torus of genus 1."""
    m = trimesh.creation.torus(
        major_radius=major_radius, minor_radius=minor_radius, major_sections=major_sections, minor_sections=minor_sections
    )
    return Shape(np.asarray(m.vertices), np.asarray(m.faces), name="torus")


def bumpy_sphere(subdivisions: int = 3, seed: int = 0, amplitude: float = 0.15) -> Shape:
    """An icosphere scaled anisotropically and pushed by smooth random bumps: no symmetry, simple spectrum."""
    s = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    v = s.verts * np.array([1.0, 0.8, 0.65])
    centres = rng.normal(size=(6, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    unit = s.verts / np.linalg.norm(s.verts, axis=1, keepdims=True)
    bump = sum(a * np.exp(-8.0 * np.sum((unit - c) ** 2, axis=1)) for a, c in zip(rng.uniform(0.3, 1.0, 6), centres))
    v = v * (1.0 + amplitude * bump)[:, None]
    return Shape(v, s.faces.copy(), name=f"bumpy{subdivisions}")


def random_rigid(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation ``R`` (det +1) and translation ``t``; apply as ``v @ R.T + t``."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q, rng.normal(size=3) * 3.0


@pytest.fixture(scope="package")
def make_icosphere():
    return icosphere


@pytest.fixture(scope="package")
def make_torus():
    return torus


@pytest.fixture(scope="package")
def make_bumpy_sphere():
    return bumpy_sphere


@pytest.fixture(scope="package")
def make_rigid():
    return random_rigid
