"""A prepared shape: normalised once, named by one cache key, everything else computed when first
asked for and then kept.

Every path of the package (the classical pipeline, the learned path, ``torchfmap precompute``,
evaluation and the training data) works on :class:`PreparedShape`, so that a shape is centred and
scaled once, its basis is solved once (a basis only grows: asking for 200 pairs after 128 solves
once more, and the cache then keeps the 200), and its descriptors, DiffusionNet operators and
orientation operators are built once.

Disk entries (:mod:`torchfmap.cache`) are named ``<key>-<what>``, ``key`` hashing the normalised
vertices, the faces and the Laplacian. This module imports torch only where it returns tensors,
so that the bases can be solved in forked processes while torch loads
(:func:`bases_in_background`, used by the command line).
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import warnings
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from .cache import cache_dir, cache_key, load_entry, save_entry
from .eigensolver import eigsh_smallest
from .operators import CLOUD_NEIGHBORS, laplacian_and_mass
from .parallel import can_fork, forked, single_threaded_blas
from .shape import Shape, ShapeWarning, clean_shape, load_shape

if TYPE_CHECKING:  # annotations only: torch is imported where tensors are made
    import torch

    from .gradients import DiffusionOperators
    from .spectral import SpectralBasis

__all__ = ["PreparedShape", "prepare", "ensure_bases", "bases_in_background",
           "compute_basis", "compute_bases", "diffusion_operators", "landmark_vertices"]

_GRAD_VERSION = 1  # bump when the gradient construction changes (invalidates cached operators)
_K_NEIGHBORS = 30  # gradient stencil of point clouds
_CLOUD_NORMALS_VERSION = 2  # bump when point-cloud normals change (2: oriented away from the enclosed solid)
_PREFETCH_PER_CHILD = 2  # shapes each background child solves: about what fits in torch's import
Arrays = tuple[np.ndarray, np.ndarray, np.ndarray]  # evals [k], evecs [n, k], lumped mass [n]


class PreparedShape:
    """A shape normalised once, with its operators computed lazily and kept.

    Args:
        shape: a mesh or point cloud, as loaded.
        normalize: centre at the area-weighted centroid and scale to unit area (what matching,
            evaluation and training use); ``False`` keeps the shape as it is.
        scale: divide by this length instead of ``√area`` (with ``normalize``): a partial shape
            prepared with its full shape's ``scale`` keeps its relative area.
        laplacian: ``"cotan"`` or ``"robust"`` (point clouds always use the robust Laplacian).
        cloud_neighbors: for a point cloud, the neighbours per point of its Laplacian (and of the
            area it is normalised by); default :data:`~torchfmap.operators.CLOUD_NEIGHBORS`.
            Ignored for meshes.
        cloud_contacts: for a point cloud, cut its Laplacian's edges between surfaces that only
            touch (:func:`~torchfmap.contacts.cut_contacts`). Ignored for meshes.
        cache: read and write the disk cache; cache_dir: its directory (default :func:`~torchfmap.cache_dir`).

        clean: repair the shape first (:func:`~torchfmap.shape.clean_shape`: duplicate vertices
            merged, degenerate faces dropped, the spectral problem solved on the largest connected
            component, or on every component above ``min_component_area`` of the area, and the
            robust Laplacian where edges are non-manifold), with one :class:`~torchfmap.shape.ShapeWarning`
            saying what was done. Results for the user (the matcher's point maps) are given for
            every original vertex through ``to_core`` / ``from_core``.

    Attributes:
        shape: the normalised, cleaned :class:`~torchfmap.Shape` (vertex order unchanged among
            the vertices it keeps); every operator, basis and feature lives on it.
        original: the shape as given.
        to_core: ``[n_original]`` the vertex of ``shape`` standing for each original vertex;
            from_core: ``[n_verts]`` the original index of each vertex of ``shape``.
        center, scale: ``shape.verts = (original.verts − center) / scale`` (``[3]``, units of the file).
        key: the cache key of the normalised geometry and Laplacian.
    """

    def __init__(self, shape: Shape, *, normalize: bool = True, scale: float | None = None, laplacian: str = "cotan",
                 clean: bool = True, min_component_area: float | None = None, cache: bool = True,
                 cache_dir: str | os.PathLike | None = None, cloud_neighbors: int | None = None,
                 cloud_contacts: bool = False) -> None:
        if laplacian not in ("cotan", "robust"):
            raise ValueError(f"unknown laplacian {laplacian!r} (expected 'cotan' or 'robust')")
        self.cloud_neighbors = int(cloud_neighbors or CLOUD_NEIGHBORS)
        if self.cloud_neighbors < 3:
            raise ValueError(f"cloud_neighbors must be at least 3, got {cloud_neighbors}")
        self.cloud_contacts = bool(cloud_contacts)
        self._options = dict(normalize=normalize, scale=scale, laplacian=laplacian, clean=clean,
                             min_component_area=min_component_area, cache=cache, cache_dir=cache_dir)
        self.original = shape
        if clean:
            cleaned = clean_shape(shape, min_component_area=min_component_area)
            if cleaned.notes:
                warnings.warn(f"{shape._label()}: " + "; ".join(cleaned.notes), ShapeWarning, stacklevel=2)
            work, self.to_core, self.from_core = cleaned.core, cleaned.to_core, cleaned.from_core
            if cleaned.non_manifold:
                laplacian = "robust"
        else:
            work, self.to_core = shape, np.arange(shape.n_verts)
            self.from_core = self.to_core
        if normalize:
            centred = work.normalized(area=False, center=True)
            cloud_operators = None
            if scale is None and centred.faces is None:
                # The area comes from the cloud's Laplacian, which is the normalised cloud's up to
                # the mass's factor scale² (robust_laplacian is scale-invariant, to 1e-14), so it is
                # built once.
                cloud_operators = laplacian_and_mass(centred, n_neighbors=self.cloud_neighbors,
                                                     cut_contacts=self.cloud_contacts)
                scale = math.sqrt(float(cloud_operators[1].sum()))
            # A given scale keeps relative sizes: a partial shape prepared at its full shape's scale
            # keeps its area fraction, which the partial solve reads.
            self.scale = math.sqrt(work.area(self.cloud_neighbors)) if scale is None else float(scale)
            if not (math.isfinite(self.scale) and self.scale > 0):
                raise ValueError(f"{shape._label()}: scale must be a positive number, got {self.scale}")
            self.shape = Shape(centred.verts / self.scale, centred.faces, shape.name, shape.path)
            self.center = (work.verts - self.shape.verts * self.scale).mean(0)
        else:
            self.shape, self.scale, self.center, cloud_operators = work, 1.0, np.zeros(3), None
        self.laplacian, self.cache, self.cache_dir = laplacian, cache, cache_dir
        params: dict[str, Any] = {"laplacian": laplacian}
        if self.shape.faces is None and self.cloud_neighbors != CLOUD_NEIGHBORS:
            params["cloud_neighbors"] = self.cloud_neighbors  # the default's keys stay those cached before
        if self.shape.faces is None and self.cloud_contacts:
            from .contacts import CONTACT_THRESHOLD, detector_digest

            params["cloud_contacts"] = f"{detector_digest()}@{CONTACT_THRESHOLD}"
        self.key = cache_key("shape", self.shape.verts, self.shape.faces, params)
        self._operators: tuple[sp.csr_matrix, np.ndarray] | None = None
        if cloud_operators is not None:
            self._operators = (cloud_operators[0], cloud_operators[1] / self.scale**2)
        self._bases: dict[str, Arrays] = {}
        self._memo: dict[tuple, Any] = {}

    def with_cloud_laplacian(self, neighbors: int, contacts: bool = False) -> "PreparedShape":
        """This shape prepared with a ``neighbors``-neighbour point-cloud Laplacian, its contacts
        cut or not: itself if it is a mesh or already has it, else the point cloud prepared again
        with the same options (what a model trained on such Laplacians reads)."""
        if self.faces is not None or (int(neighbors), bool(contacts)) == (self.cloud_neighbors, self.cloud_contacts):
            return self
        with warnings.catch_warnings():  # what the repair did was said when it was first prepared
            warnings.simplefilter("ignore", ShapeWarning)
            return PreparedShape(self.original, **self._options, cloud_neighbors=int(neighbors),
                                 cloud_contacts=bool(contacts))

    @classmethod
    def load(cls, path: str | os.PathLike, **kwargs: Any) -> "PreparedShape":
        """Load a shape file (see :func:`~torchfmap.load_shape`) and prepare it (cleaned unless
        ``clean=False``, which validates it strictly instead)."""
        return cls(load_shape(path, validate=not kwargs.get("clean", True)), **kwargs)

    # ------------------------------------------------------------------------------ geometry
    @property
    def name(self) -> str:
        return self.shape.name

    @property
    def label(self) -> str:
        """The file path or name, for messages."""
        return self.original._label()

    @property
    def n_verts(self) -> int:
        """Vertices of the prepared (cleaned) shape."""
        return self.shape.n_verts

    @property
    def n_original(self) -> int:
        """Vertices of the shape as given (the length of a point map for the user)."""
        return self.original.n_verts

    @property
    def verts(self) -> np.ndarray:
        """``[n, 3]`` normalised vertex positions."""
        return self.shape.verts

    @property
    def faces(self) -> np.ndarray | None:
        return self.shape.faces

    def operators(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """Stiffness ``W`` ``[n, n]`` and lumped mass ``[n]`` of the normalised shape."""
        if self._operators is None:
            self._operators = laplacian_and_mass(self.shape, laplacian=self.laplacian, n_neighbors=self.cloud_neighbors,
                                                 cut_contacts=self.cloud_contacts)
        return self._operators

    def check_k(self, k: int, what: str = "k") -> None:
        """Raise ``ValueError`` unless ``k`` eigenpairs can be computed (``1 ≤ k ≤ n − 1``)."""
        if not 1 <= k <= self.n_verts - 1:
            raise ValueError(f"{what} {k} is above n - 1 = {self.n_verts - 1} for {self.label} ({self.n_verts} vertices)"
                             if k >= 1 else f"{what} must be at least 1, got {k}")

    # ---------------------------------------------------------------------------------- bases
    def _basis_entry(self, mass: str, potential: np.ndarray | None) -> str:
        if mass not in ("lumped", "fem"):
            raise ValueError(f"unknown mass kind {mass!r} (expected 'lumped' or 'fem')")
        if potential is None:
            return f"{self.key}-basis-{mass}"
        return f"{self.key}-basis-{mass}-v{hashlib.sha256(self._checked_potential(potential).tobytes()).hexdigest()[:16]}"

    def _checked_potential(self, potential: np.ndarray) -> np.ndarray:
        potential = np.asarray(potential, dtype=np.float64)
        if potential.shape != (self.n_verts,):
            raise ValueError(f"potential must have shape [{self.n_verts}], got {list(potential.shape)}")
        if not np.all(np.isfinite(potential)):
            raise ValueError(f"potential for {self.label} has {int(np.sum(~np.isfinite(potential)))} non-finite values")
        if potential.min() < 0:
            # W + M diag(v) would not be positive semi-definite: the solver's shift assumes it is.
            raise ValueError(f"potential for {self.label} must be non-negative, its minimum is {potential.min():.4g}")
        return potential

    def cached_basis(self, k: int, *, mass: str = "lumped", potential: np.ndarray | None = None) -> Arrays | None:
        """The first ``k`` pairs if they are in memory or in the disk cache (no solve), else ``None``."""
        entry = self._basis_entry(mass, potential)
        have = self._bases.get(entry)
        if (have is None or have[0].shape[0] < k) and self.cache:
            stored = load_entry(entry, self.cache_dir)
            if stored is not None and (have is None or stored["evals"].shape[0] > have[0].shape[0]):
                have = self._bases[entry] = (stored["evals"], stored["evecs"], stored["mass"])
        if have is None or have[0].shape[0] < k:
            return None
        return have[0][:k], have[1][:, :k], have[2]

    def in_cache(self, k: int, *, gradients: bool = False, wks: int | None = None,
                 reference: "PreparedShape | None" = None, elastic: int = 0) -> bool:
        """Whether ``k`` eigenpairs (and the gradient operators, the WKS input of ``wks``
        energies on ``reference``'s grid, see :meth:`wks_input`, and ``elastic`` functions of the
        elastic basis, see :meth:`elastic_arrays`) can be had without computing anything."""
        if self.cached_basis(k) is None:
            return False
        if not self.cache:
            return not gradients and not wks and not elastic
        if gradients and not self.has_gradient_arrays():
            return False
        if elastic and self.cached_elastic(elastic) is None:
            return False
        d = cache_dir(self.cache_dir)
        return not wks or (d / f"{self._wks_entry(wks, k, reference)}.npz").exists()

    def basis_arrays(self, k: int, *, mass: str = "lumped", potential: np.ndarray | None = None,
                     workers: int | None = None) -> Arrays:
        """``(evals [k], evecs [n, k], lumped mass [n])`` float64 of ``W φ = λ M φ``, solved only if
        neither memory nor the cache holds ``k`` pairs; the larger basis is kept in both."""
        self.check_k(k)
        got = self.cached_basis(k, mass=mass, potential=potential)
        if got is None:
            self.store_basis(_solve(self, k, mass, potential, workers), mass=mass, potential=potential)
            got = self.cached_basis(k, mass=mass, potential=potential)
        return got  # type: ignore[return-value]

    def store_basis(self, arrays: Arrays, *, mass: str = "lumped", potential: np.ndarray | None = None) -> None:
        """Keep a solved basis (in memory, and in the cache unless a larger one is there)."""
        entry = self._basis_entry(mass, potential)
        have = self._bases.get(entry)
        if have is not None and have[0].shape[0] >= arrays[0].shape[0]:
            return
        self._bases[entry] = arrays
        if self.cache:
            save_entry(entry, {"evals": arrays[0], "evecs": arrays[1], "mass": arrays[2]}, self.cache_dir)

    def basis(self, k: int, *, mass: str = "lumped", potential: np.ndarray | None = None,
              dtype: "torch.dtype | None" = None, device: "torch.device | str | None" = None) -> "SpectralBasis":
        """The ``k`` lowest eigenpairs as a :class:`~torchfmap.SpectralBasis` (``evals`` ``[k]``
        units 1/area, ``evecs`` ``[n, k]`` M-orthonormal, ``mass`` ``[n]`` units area), float64 by default."""
        import torch

        from .spectral import SpectralBasis

        to = dict(dtype=dtype or torch.float64, device=device)
        evals, evecs, lumped = self.basis_arrays(k, mass=mass, potential=potential)
        return SpectralBasis(torch.as_tensor(evals, **to), torch.as_tensor(evecs, **to), torch.as_tensor(lumped, **to))

    def elastic_arrays(self, k: int, bending: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(evals [k], evecs [n, k])`` float64 of the elastic basis
        (:func:`torchfmap.bases.elastic_basis`: normal parts of the shell's softest modes,
        M-orthonormal), cached on disk; a cached larger basis gives its first ``k`` columns."""
        from .shell import solve_elastic

        self.check_k(k)
        if self.faces is None:
            raise ValueError(f"the elastic basis needs a mesh; {self.label} is a point cloud")
        have = self.cached_elastic(k, bending)
        if have is None:
            self.store_elastic(solve_elastic(self.verts, self.faces, self.operators()[1], k, self._bending(bending),
                                             self.label), bending)
            have = self.cached_elastic(k, bending)
        return have  # type: ignore[return-value]

    def cached_elastic(self, k: int, bending: float | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """The first ``k`` columns of the elastic basis (see :meth:`elastic_arrays`) if memory or the
        cache holds that many, else ``None``; computes nothing."""
        entry = self._elastic_entry(bending)
        have = self._memo.get(entry)
        if have is None and self.cache and self.faces is not None:
            stored = load_entry(entry, self.cache_dir)
            if stored is not None:
                have = self._memo[entry] = (stored["evals"], stored["evecs"])
        if have is None or have[0].shape[0] < k:
            return None
        return have[0][:k], have[1][:, :k]

    def store_elastic(self, arrays: tuple[np.ndarray, np.ndarray], bending: float | None = None) -> None:
        """Keep a solved elastic basis (a background child's): in memory, and in the cache unless a
        larger one is there."""
        entry = self._elastic_entry(bending)
        have = self._memo.get(entry)
        if have is not None and have[0].shape[0] >= arrays[0].shape[0]:
            return
        self._memo[entry] = arrays
        if self.cache:
            save_entry(entry, {"evals": arrays[0], "evecs": arrays[1]}, self.cache_dir)

    @staticmethod
    def _bending(bending: float | None) -> float:
        from .shell import BENDING_WEIGHT

        return BENDING_WEIGHT if bending is None else float(bending)

    def _elastic_entry(self, bending: float | None) -> str:
        return f"{self.key}-elastic-b{self._bending(bending):.6g}"

    # ---------------------------------------------------------------------------- descriptors
    def descriptor_arrays(self, kind: str = "wks", n_descr: int = 100, step: int = 5, k: int = 100) -> np.ndarray:
        """Spectral descriptors ``[n, ⌈n_descr/step⌉]`` float64 from the first ``k`` eigenpairs,
        each column of unit M-norm (:func:`torchfmap.classical.spectral_descriptor_arrays`)."""
        memo_key = ("descriptors", kind, n_descr, step, k)
        if memo_key not in self._memo:
            from .classical import spectral_descriptor_arrays

            self._memo[memo_key] = spectral_descriptor_arrays(*self.basis_arrays(k), kind, n_descr, step)
        return self._memo[memo_key]

    def descriptors(self, kind: str = "wks", n_descr: int = 100, step: int = 5, k: int = 100) -> "torch.Tensor":
        """:meth:`descriptor_arrays` as a float64 tensor (sharing its memory)."""
        import torch

        return torch.as_tensor(self.descriptor_arrays(kind, n_descr, step, k))

    def wks_input_arrays(self, n_wks: int, k: int, reference: "PreparedShape | None" = None) -> np.ndarray:
        """``[n, n_wks]`` float64 WKS of all energies (the network input of WKS models), cached on disk.

        ``reference``: for a part (prepared at its full shape's scale), the full shape whose energy
        grid and normalisation it takes (:func:`~torchfmap.descriptors.spectral_descriptors`), so
        that the network reads the same values at corresponding interior points; a part's own grid
        is shifted by its smaller area and changes every channel."""
        memo_key = ("wks_input", n_wks, k, None if reference is None else reference.key)
        if memo_key not in self._memo:
            entry_name = self._wks_entry(n_wks, k, reference)
            stored = load_entry(entry_name, self.cache_dir) if self.cache else None
            if stored is None:
                if reference is None:
                    w = self.descriptor_arrays("wks", n_wks, 1, k)
                else:
                    from .descriptors import spectral_descriptors  # a reference grid: the torch kernel

                    w = spectral_descriptors(self.basis(k), "wks", n_wks, 1, reference=reference.basis(k)).numpy()
                if self.cache:
                    save_entry(entry_name, {"wks": w}, self.cache_dir)
            else:
                w = np.asarray(stored["wks"], dtype=np.float64)
            self._memo[memo_key] = w
        return self._memo[memo_key]

    def wks_input(self, n_wks: int, k: int, reference: "PreparedShape | None" = None) -> "torch.Tensor":
        """:meth:`wks_input_arrays` as a float64 tensor (sharing its memory)."""
        import torch

        return torch.as_tensor(self.wks_input_arrays(n_wks, k, reference))

    def orientation_arrays(self, kind: str, n_descr: int, step: int, k_descr: int, k: int) -> np.ndarray:
        """``[d, k, k]`` float64 orientation operators (Ren et al. 2018) of the descriptors of
        :meth:`descriptor_arrays` ``(kind, n_descr, step, k_descr)`` in the first ``k`` basis functions."""
        memo_key = ("orientation", kind, n_descr, step, k_descr, k)
        if memo_key not in self._memo:
            from .classical import orientation_operators

            if self.faces is None:
                raise ValueError(f"{self.label}: a point cloud has no orientation operators (no faces)")
            self._memo[memo_key] = orientation_operators(
                self.verts, self.faces, self.descriptor_arrays(kind, n_descr, step, k_descr), self.basis_arrays(k)[1])
        return self._memo[memo_key]

    def orientation_operators(self, kind: str, n_descr: int, step: int, k_descr: int, k: int) -> "torch.Tensor":
        """:meth:`orientation_arrays` as a float64 tensor."""
        import torch

        return torch.as_tensor(self.orientation_arrays(kind, n_descr, step, k_descr, k))

    def commutativity_arrays(self, kind: str, n_descr: int, step: int, k_descr: int, k: int) -> np.ndarray:
        """``[d, k, k]`` float64 multiplication operators ``Φᵀ M diag(f) Φ`` of the descriptors of
        :meth:`descriptor_arrays` ``(kind, n_descr, step, k_descr)`` in the first ``k`` basis
        functions (descriptor commutativity)."""
        memo_key = ("commutativity", kind, n_descr, step, k_descr, k)
        if memo_key not in self._memo:
            from .classical import commutativity_operators

            _, evecs, mass = self.basis_arrays(k)
            self._memo[memo_key] = commutativity_operators(self.descriptor_arrays(kind, n_descr, step, k_descr), evecs, mass)
        return self._memo[memo_key]

    def commutativity_operators(self, kind: str, n_descr: int, step: int, k_descr: int, k: int) -> "torch.Tensor":
        """:meth:`commutativity_arrays` as a float64 tensor."""
        import torch

        return torch.as_tensor(self.commutativity_arrays(kind, n_descr, step, k_descr, k))

    def samples(self, n: int) -> np.ndarray:
        """``[n]`` vertex indices of a farthest-point sampling from vertex 0 (ZoomOut's
        intermediate iterations run on them); the same every time."""
        memo_key = ("samples", n)
        if memo_key not in self._memo:
            from .sampling import farthest_point_sampling

            self._memo[memo_key] = farthest_point_sampling(self.verts, n)
        return self._memo[memo_key]

    # --------------------------------------------------------------------- DiffusionNet operators
    def gradient_arrays(self, k_neighbors: int = _K_NEIGHBORS) -> dict[str, np.ndarray]:
        """Tangent frames ``[n, 3, 3]`` and the gradient operators as COO arrays (``rows``, ``cols``,
        ``vals_x``, ``vals_y``) of :func:`torchfmap.gradients.gradient_operators`, cached on disk."""
        memo_key = self._gradient_memo_key(k_neighbors)
        if memo_key in self._memo:
            return self._memo[memo_key]
        entry = load_entry(self._gradient_entry(k_neighbors), self.cache_dir) if self.cache else None
        if entry is None:
            from .gradients import gradient_arrays

            self.store_gradient_arrays(gradient_arrays(self.verts, self.faces, k_neighbors=k_neighbors), k_neighbors)
        else:
            self._memo[memo_key] = entry
        return self._memo[memo_key]

    def store_gradient_arrays(self, entry: dict[str, np.ndarray], k_neighbors: int = _K_NEIGHBORS) -> None:
        """Keep gradient arrays computed elsewhere (a background child): in memory, and in the cache."""
        self._memo[self._gradient_memo_key(k_neighbors)] = entry
        if self.cache:
            save_entry(self._gradient_entry(k_neighbors), entry, self.cache_dir)

    def has_gradient_arrays(self, k_neighbors: int = _K_NEIGHBORS) -> bool:
        """Whether :meth:`gradient_arrays` is held in memory or in the cache (nothing to compute)."""
        return self._gradient_memo_key(k_neighbors) in self._memo or bool(
            self.cache and (cache_dir(self.cache_dir) / f"{self._gradient_entry(k_neighbors)}.npz").exists())

    def _gradient_memo_key(self, k_neighbors: int) -> tuple:
        return ("gradients", k_neighbors if self.faces is None else None)

    def _gradient_entry(self, k_neighbors: int) -> str:
        return f"{self.key}-gradops-v{_GRAD_VERSION}" + (f"-nn{k_neighbors}-o{_CLOUD_NORMALS_VERSION}" if self.faces is None else "")

    def _wks_entry(self, n_wks: int, k: int, reference: "PreparedShape | None" = None) -> str:
        return f"{self.key}-wks{n_wks}-k{k}" + ("" if reference is None else f"-ref{reference.key[:16]}")

    def diffusion_operators(self, k_eig: int, *, k_neighbors: int = _K_NEIGHBORS, dtype: "torch.dtype | None" = None,
                            device: "torch.device | str | None" = None) -> "DiffusionOperators":
        """What a DiffusionNet forward needs (:class:`~torchfmap.gradients.DiffusionOperators`):
        ``k_eig`` eigenpairs, frames and gradient operators, as tensors of ``dtype`` (default float32)."""
        import torch

        from .gradients import DiffusionOperators, to_torch_sparse

        dtype = dtype or torch.float32
        b = self.basis(k_eig, dtype=dtype, device=device)
        g = self.gradient_arrays(k_neighbors)
        n = self.n_verts
        return DiffusionOperators(
            mass=b.mass, evals=b.evals, evecs=b.evecs,
            gradX=to_torch_sparse(g["rows"], g["cols"], g["vals_x"], n, dtype, device),
            gradY=to_torch_sparse(g["rows"], g["cols"], g["vals_y"], n, dtype, device),
            frames=torch.as_tensor(g["frames"], dtype=dtype, device=device),
        )


def prepare(shape: "Shape | PreparedShape | str | os.PathLike", **kwargs: Any) -> PreparedShape:
    """A :class:`PreparedShape` from a shape, a file path, or a prepared shape (returned as is)."""
    if isinstance(shape, PreparedShape):
        return shape
    if isinstance(shape, Shape):
        return PreparedShape(shape, **kwargs)
    return PreparedShape.load(shape, **kwargs)


def landmark_vertices(landmarks: Any, source: PreparedShape, target: PreparedShape) -> tuple[np.ndarray, np.ndarray]:
    """``(i [L], j [L])`` landmark vertices of the prepared source and target from ``[L, 2]``
    pairs of original vertex indices, after checking them (``ValueError`` naming the first
    out-of-range or repeated vertex)."""
    lm = np.asarray(landmarks)
    if lm.ndim != 2 or lm.shape[1] != 2 or lm.shape[0] == 0:
        raise ValueError(f"landmarks must be [L, 2] pairs (source vertex, target vertex), got shape {list(lm.shape)}")
    if not np.issubdtype(lm.dtype, np.integer):
        if not np.all(np.isfinite(lm)) or np.any(lm != np.round(lm)):
            raise ValueError("landmarks must be integer vertex indices")
        lm = lm.astype(np.int64)
    for col, (what, shape) in enumerate((("source", source), ("target", target))):
        idx = lm[:, col]
        bad = (idx < 0) | (idx >= shape.n_original)
        if bad.any():
            r = int(np.argmax(bad))
            raise ValueError(f"landmark {r + 1} ({lm[r, 0]} {lm[r, 1]}): {what} vertex {idx[r]} is out of range for "
                             f"{shape.label} ({shape.n_original} vertices, indices are 0-based)")
        core = shape.to_core[idx]
        _, first, counts = np.unique(core, return_index=True, return_counts=True)
        if (counts > 1).any():
            dup = core[first[np.argmax(counts > 1)]]
            r0, r1 = np.flatnonzero(core == dup)[:2]
            same = (f"{what} vertex {idx[r0]} is repeated" if idx[r0] == idx[r1] else
                    f"{what} vertices {idx[r0]} and {idx[r1]} are one vertex once duplicates are welded")
            raise ValueError(f"landmarks {r0 + 1} and {r1 + 1}: {same} (each landmark needs its own {what} vertex)")
    return source.to_core[lm[:, 0]], target.to_core[lm[:, 1]]


def _solve(shape: PreparedShape, k: int, mass: str = "lumped", potential: np.ndarray | None = None,
           workers: int | None = None) -> Arrays:
    """Solve ``k`` pairs of ``shape`` (no cache): what a forked child runs."""
    W, M = shape.operators() if mass == "lumped" else laplacian_and_mass(
        shape.shape, laplacian=shape.laplacian, mass=mass, n_neighbors=shape.cloud_neighbors,
        cut_contacts=shape.cloud_contacts)
    lumped = M if isinstance(M, np.ndarray) else np.asarray(M.sum(1)).ravel()
    if potential is not None:
        # Hamiltonian basis (Choukroun et al. 2018): W + M diag(v), localising the basis where v is small.
        W = (W + sp.diags(lumped * shape._checked_potential(potential))).tocsr()
        # A potential lifts the spectrum off Weyl's law, which shares the work between spectrum slices.
        workers = 1
    evals, evecs = eigsh_smallest(W, M, k, workers=workers)
    return evals, evecs, lumped


def ensure_bases(shapes: Sequence[PreparedShape], k: int) -> None:
    """Make sure every shape holds ``k`` lumped-mass eigenpairs, solving two shapes at once where
    :func:`~torchfmap.parallel.can_fork` allows: one in a forked child, one BLAS thread each (on
    two cores this beats one shape after the other, each split in two spectrum slices, since
    slices cost extra solves). A shape given twice is solved once."""
    todo = list({id(s): s for s in shapes if s.cached_basis(k) is None}.values())
    for s in todo:
        s.check_k(k)
    while todo:
        a = todo.pop(0)
        if todo and can_fork():
            b = todo.pop(0)
            with single_threaded_blas(), forked(_solve, b, k, "lumped", None, 1) as other:
                got_a = _solve(a, k, workers=1)
                got_b = other()
            if isinstance(got_b, Exception):
                raise got_b
            a.store_basis(got_a)
            b.store_basis(got_b if got_b is not None else _solve(b, k))  # None: the child died
        else:
            a.store_basis(_solve(a, k))


@contextlib.contextmanager
def bases_in_background(shapes: Sequence[PreparedShape], k: int, samples: int | None = None,
                        gradients: bool = False, elastic: int = 0) -> Iterator[None]:
    """Solve the ``k``-pair bases the shapes lack in forked children while the block runs.

    The command line imports torch (1.0–1.3 s) inside the block, so the solves cost little wall
    time of their own. Two children, each solving up to two shapes one after the other, one BLAS
    thread each, at a lower priority: the block's work keeps a core, the children share the other
    and take both once the block is done. On leaving the block the results are stored
    (memory and cache); where forking is not possible, or a child fails, the bases are solved on
    leaving as :func:`ensure_bases` does. Shapes with fewer than ``k + 1`` vertices are skipped.
    ``samples``: each child also draws its shapes' :meth:`PreparedShape.samples` of that size
    (ZoomOut's; 25–30 ms a 5k-vertex shape, off the critical path there). ``gradients``: each child
    also builds its shapes' :meth:`PreparedShape.gradient_arrays` (what a DiffusionNet model reads;
    60 ms a 5k-vertex mesh), unless the cache holds them. ``elastic``: each child also solves that
    many functions of its meshes' elastic basis (a hybrid model's; about 1.5 s a 5k-vertex mesh),
    unless memory or the cache holds them.
    """
    shapes = [s for s in shapes if 1 <= k < s.n_verts]  # the caller reports sizes that cannot be solved

    # elastic functions each mesh still lacks (0: none wanted, a point cloud, or held already)
    shells = {id(s): elastic if elastic and s.faces is not None and elastic < s.n_verts
              and s.cached_elastic(elastic) is None else 0 for s in shapes}
    todo = list({id(s): s for s in shapes if s.cached_basis(k) is None or shells[id(s)]}.values())
    todo = todo[:2 * _PREFETCH_PER_CHILD]
    if not todo or not can_fork():
        yield
        ensure_bases(shapes, k)
        return
    with contextlib.ExitStack() as stack:
        stack.enter_context(single_threaded_blas())
        groups = [todo[i::2] for i in range(min(2, len(todo)))]
        results = [(g, stack.enter_context(forked(_prefetch, g, k, samples, gradients, [shells[id(s)] for s in g],
                                                  niceness=10))) for g in groups]
        yield
        for group, result in results:
            got = result()
            if isinstance(got, list):
                for s, (basis, drawn, grads, elastic_basis) in zip(group, got):
                    if basis is not None:
                        s.store_basis(basis)
                    if drawn is not None:
                        s._memo.setdefault(("samples", samples), drawn)
                    if grads is not None:
                        s.store_gradient_arrays(grads)
                    if elastic_basis is not None:
                        s.store_elastic(elastic_basis)
    ensure_bases(shapes, k)


def _prefetch(shapes: Sequence[PreparedShape], k: int, samples: int | None, gradients: bool,
              elastic: Sequence[int]) -> list[tuple[Arrays | None, np.ndarray | None, dict[str, np.ndarray] | None,
                                                    tuple[np.ndarray, np.ndarray] | None]]:
    """What a child of :func:`bases_in_background` runs: each shape's basis unless it is held, then
    its samples if asked (and if the shape has more vertices than that), then its gradient arrays if
    asked and not cached, then ``elastic[i]`` functions of its elastic basis if that is non-zero
    (the child's copy of the shape is thrown away, so they are returned, not kept)."""
    from .gradients import gradient_arrays
    from .shell import solve_elastic

    def grads(s: PreparedShape) -> dict[str, np.ndarray] | None:
        if not gradients or s.has_gradient_arrays():
            return None
        return gradient_arrays(s.verts, s.faces, k_neighbors=_K_NEIGHBORS)

    def shell(s: PreparedShape, k_e: int) -> tuple[np.ndarray, np.ndarray] | None:
        return solve_elastic(s.verts, s.faces, s.operators()[1], k_e, s._bending(None), s.label) if k_e else None

    return [(None if s.cached_basis(k) is not None else _solve(s, k, "lumped", None, 1),
             s.samples(samples) if samples is not None and samples < s.n_verts else None, grads(s), shell(s, k_e))
            for s, k_e in zip(shapes, elastic)]


# ------------------------------------------------------------------ functions on unprepared shapes
def compute_basis(
    shape: Shape,
    k: int,
    *,
    laplacian: str = "cotan",
    mass: str = "lumped",
    potential: np.ndarray | None = None,
    dtype: "torch.dtype | None" = None,
    device: "torch.device | str | None" = None,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> "SpectralBasis":
    """The ``k`` lowest eigenpairs of ``W φ = λ M φ`` on ``shape`` as it is (no rescaling).

    Args:
        shape: a mesh or point cloud.
        k: number of eigenpairs (``k ≤ n − 1``).
        laplacian: ``"cotan"`` or ``"robust"`` (see :func:`torchfmap.operators.laplacian_and_mass`).
        mass: ``"lumped"`` (barycentric, default) or ``"fem"``.
        potential: optional ``[n]`` non-negative potential for a Hamiltonian basis ``W + M diag(v)``.
        dtype, device: of the returned tensors (default float64; computed in float64 regardless).
        cache: read/write the disk cache (:mod:`torchfmap.cache`). A cached basis with more
            eigenpairs is truncated instead of recomputed.
        cache_dir: cache directory override.

    Returns:
        :class:`~torchfmap.SpectralBasis` with ``evals`` ``[k]``, ``evecs`` ``[n, k]``, ``mass`` ``[n]``.
    """
    p = PreparedShape(shape, normalize=False, clean=False, laplacian=laplacian, cache=cache, cache_dir=cache_dir)
    return p.basis(k, mass=mass, potential=potential, dtype=dtype, device=device)


def compute_bases(shapes: Sequence[Shape], k: int, *, laplacian: str = "cotan", dtype: "torch.dtype | None" = None,
                  device: "torch.device | str | None" = None, cache: bool = True,
                  cache_dir: str | os.PathLike | None = None) -> list["SpectralBasis"]:
    """:func:`compute_basis` of each shape (lumped mass), two shapes at a time where possible
    (:func:`ensure_bases`). Returns one :class:`~torchfmap.SpectralBasis` per shape, in order."""
    prepared = [PreparedShape(s, normalize=False, clean=False, laplacian=laplacian, cache=cache, cache_dir=cache_dir)
                for s in shapes]
    by_key = {p.key: p for p in prepared}  # a shape given twice is one prepared shape
    ensure_bases(list(by_key.values()), k)
    return [by_key[p.key].basis(k, dtype=dtype, device=device) for p in prepared]


def diffusion_operators(shape: Shape, k_eig: int = 128, cache: bool = True, cache_dir: str | os.PathLike | None = None,
                        *, laplacian: str = "cotan", k_neighbors: int = _K_NEIGHBORS, dtype: "torch.dtype | None" = None,
                        device: "torch.device | str | None" = None) -> "DiffusionOperators":
    """:meth:`PreparedShape.diffusion_operators` of ``shape`` as it is (no rescaling): ``mass`` ``[n]``,
    ``evals`` ``[k_eig]``, ``evecs`` ``[n, k_eig]``, sparse CSR ``gradX``/``gradY`` ``[n, n]``
    (units 1/length), ``frames`` ``[n, 3, 3]``; float32 by default."""
    p = PreparedShape(shape, normalize=False, clean=False, laplacian=laplacian, cache=cache, cache_dir=cache_dir)
    return p.diffusion_operators(k_eig, k_neighbors=k_neighbors, dtype=dtype, device=device)
