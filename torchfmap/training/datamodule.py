"""Shape-pair data for unsupervised functional-map training (Lightning ``LightningDataModule``).

A dataset is a folder in the standard layout (``off/`` + ``corres/``, see
:mod:`torchfmap.data.datasets`) or the embedded synthetic family (``dataset: synthetic``), which is
generated once, deterministically from its parameters, under ``cache_dir()/datasets/``.

Every shape is a :class:`~torchfmap.prepared.PreparedShape` (centred and scaled to unit area
once); its operators (``k_eig`` eigenpairs, gradients) and, when used as input, its WKS are computed once in ``prepare_data`` — in a pool of
spawned worker processes when ``num_workers > 1`` — and stored in the disk cache
(:mod:`torchfmap.cache`); shapes already prepared are skipped, so an interrupted run resumes.
``setup`` loads them into memory. Ground truth indexes vertices and is unaffected by the
normalisation; the centre and scale used are kept per shape (``norm_center``, ``norm_scale``:
``normalised = (original − center) / scale``).

Items are pairs ``{"x": side, "y": side}`` where a side is a dict of tensors of one shape:
``feat`` (network input), ``verts``, ``mass``, ``evals``, ``evecs``, ``gradX``, ``gradY``
(sparse CSR) and, for validation, ``faces`` and ``corr`` (ground-truth rows); plus ``name``;
with ``teacher``, a training side also holds ``teacher``: that model's features of the mesh the
shape's vertices come from (the targets of the distillation term, ``model.refine_with: teacher``).
Batches hold one pair (:func:`collate_pair`): dense per-vertex tensors get a leading batch
dimension of 1, sparse operators are passed through untouched.
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..cache import cache_dir
from ..data.datasets import ShapeDataset, faust_split, names_in_range
from ..data.partial import check_part_kind, part_ground_truth, random_part
from ..features import axis_index, batch_side, elastic_side, input_channels, input_features, random_rotation
from ..operators import CLOUD_NEIGHBORS
from ..prepared import PreparedShape
from ..shape import load_shape

__all__ = ["PairDataModule", "PairDataset", "collate_pair", "prepare_shape", "synthetic_dataset_root", "resolve_names"]


# --------------------------------------------------------------------------------- precomputation
def prepare_shape(path: str, k_eig: int, n_wks: int | None, directory: str | None = None,
                  full: str | None = None, cloud_neighbors: int | None = None,
                  cloud_contacts: bool = False, k_elastic: int = 0) -> PreparedShape:
    """Compute and cache everything training needs for the shape file ``path`` (idempotent):
    ``k_eig`` eigenpairs, the gradient operators and (if ``n_wks``) the WKS input, of the
    normalised shape (:class:`~torchfmap.prepared.PreparedShape`). ``full``: ``path`` is a part
    of this shape file, prepared at its scale and with its WKS energy grid
    (:meth:`~torchfmap.prepared.PreparedShape.wks_input`). ``cloud_neighbors``, ``cloud_contacts``:
    the point-cloud Laplacian's neighbours and whether its contacts are cut
    (:class:`~torchfmap.prepared.PreparedShape`). ``k_elastic``: that many functions of the elastic
    basis too (a hybrid model's). Returns the prepared shape."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ref = None if full is None else PreparedShape(load_shape(full), cache_dir=directory,
                                                      cloud_neighbors=cloud_neighbors, cloud_contacts=cloud_contacts)
        shape = PreparedShape(load_shape(path), cache_dir=directory, scale=None if ref is None else ref.scale,
                              cloud_neighbors=cloud_neighbors, cloud_contacts=cloud_contacts)
        shape.basis_arrays(k_eig)
        shape.gradient_arrays()
        if n_wks:
            shape.wks_input(n_wks, k_eig, ref)
        if k_elastic:
            shape.elastic_arrays(k_elastic)
    return shape


def _pool_init() -> None:
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")


def _prepare_star(args: tuple) -> str:
    prepare_shape(*args)
    return args[0]


def _prepare_all(paths: Sequence[str], k_eig: int, n_wks: int | None, num_workers: int, directory: str | None,
                 progress: bool = True, fulls: Mapping[str, str] | None = None,
                 cloud_neighbors: int | None = None, cloud_contacts: bool = False, k_elastic: int = 0) -> None:
    """Prepare every shape not cached yet, in ``num_workers`` spawned processes (inline for ≤ 1);
    ``fulls``: part path → the file of its full shape (see :func:`prepare_shape`)."""
    from tqdm.auto import tqdm

    fulls = dict(fulls or {})
    # The full shapes first: a part's preparation reads its full shape's basis.
    paths = sorted(paths, key=lambda p: p in fulls)

    def cached(p: str) -> bool:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            cloud = dict(cloud_neighbors=cloud_neighbors, cloud_contacts=cloud_contacts)
            ref = (PreparedShape(load_shape(fulls[p], validate=False), cache_dir=directory, **cloud)
                   if p in fulls else None)
            shape = PreparedShape(load_shape(p, validate=False), cache_dir=directory, scale=ref and ref.scale, **cloud)
        return shape.in_cache(k_eig, gradients=True, wks=n_wks, reference=ref, elastic=k_elastic)

    todo = [p for p in paths if not cached(p)]
    if not todo:
        return
    desc = f"precomputing operators (k_eig={k_eig}{', wks' if n_wks else ''})"
    bar = tqdm(total=len(todo), desc=desc, disable=not progress, dynamic_ncols=True)
    jobs = [(p, k_eig, n_wks, directory, fulls.get(p), cloud_neighbors, cloud_contacts, k_elastic) for p in todo]
    if num_workers <= 1 or len(todo) == 1:
        for job in jobs:
            _prepare_star(job)
            bar.update(1)
    else:
        import multiprocessing as mp

        # One BLAS/OpenMP thread per worker: the children read these when they import numpy/torch.
        saved = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        os.environ.update({v: "1" for v in saved})
        try:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(num_workers, len(todo)), initializer=_pool_init) as pool:
                for _ in pool.imap_unordered(_prepare_star, jobs):
                    bar.update(1)
        finally:
            for v, val in saved.items():
                if val is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = val
    bar.close()


#: Discretisations a training shape can also be given in (``data.discretizations``): what scans,
#: remeshers and point clouds change while the surface stays the same. ``"decimate+pointcloud"``:
#: the decimated mesh's vertices as a point cloud, denser where the surface curves (as scanners'
#: clouds are), which the uniform FAUST_r clouds do not teach.
DISCRETIZATIONS = ("decimate", "subdivide", "decimate+subdivide", "pointcloud", "decimate+pointcloud")


def _is_cloud(kind: str) -> bool:
    return kind.endswith("pointcloud")


def _check_discretization(kind: str) -> None:
    if kind not in DISCRETIZATIONS:
        raise ValueError(f"unknown discretization {kind!r} (expected one of {', '.join(DISCRETIZATIONS)})")


def _derived_file(path: Path, folder: str, tag: str) -> Path:
    """Where a shape generated from the file ``path`` lives: ``cache_dir()/folder``, keyed by the
    file's content and ``tag``."""
    digest = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    return cache_dir() / folder / f"{path.stem}-{digest}-{tag}.ply"


def discretization_file(path: str | os.PathLike, kind: str) -> Path:
    """The shape file ``path`` in another discretisation (one of :data:`DISCRETIZATIONS`: quadric
    decimation to half the faces, midpoint subdivision, both, or the vertices alone as a point
    cloud), generated once into ``cache_dir()/discretizations`` (keyed by the file's content,
    written atomically) and reused."""
    from ..data.remesh import remesh_manifold
    from ..shape import Shape, save_shape

    _check_discretization(kind)
    path = Path(path)
    out = _derived_file(path, "discretizations", kind.replace("+", "_"))
    if not out.exists():
        shape = load_shape(path)
        if kind == "pointcloud":
            new = Shape(shape.verts, None, name=shape.name)
        else:
            new = remesh_manifold(shape, kind.removesuffix("+pointcloud"))
            if _is_cloud(kind):
                new = Shape(new.verts, None, name=shape.name)
        save_shape(new, out)
    return out


def _to_core(shape: PreparedShape, corr: np.ndarray) -> np.ndarray:
    """Ground-truth vertex indices of the file (``-1``: none) as indices of the prepared shape."""
    corr = np.asarray(corr, dtype=np.int64)
    return np.where(corr >= 0, shape.to_core[np.maximum(corr, 0)], -1).astype(np.int64)


def part_file(path: str | os.PathLike, kind: str, seed: int = 0) -> tuple[Path, np.ndarray]:
    """``(file, kept)``: a random part of the shape file ``path``
    (:func:`torchfmap.data.partial.random_part`, kinds :data:`~torchfmap.data.partial.PARTS`),
    generated once into ``cache_dir()/parts`` (keyed by the file's content, kind and seed) and
    reused; ``kept`` ``[n_part]``: the original index of each part vertex."""
    from ..shape import save_shape

    path = Path(path)
    out = _derived_file(path, "parts", f"{kind}{int(seed)}")
    kept_file = out.with_suffix(".kept.npy")
    if not (out.exists() and kept_file.exists()):
        part = random_part(load_shape(path), kind, seed=int(seed))
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = kept_file.with_name(f".{kept_file.name}.{os.getpid()}.tmp.npy")
        np.save(tmp, part.kept)
        os.replace(tmp, kept_file)
        save_shape(part.shape, out)  # last: its presence says the pair of files is complete
    return out, np.load(kept_file)


# ---------------------------------------------------------------------------------- the datasets
def synthetic_dataset_root(params: Mapping[str, Any]) -> Path:
    """Where the synthetic family with these parameters lives (``cache_dir()/datasets/synthetic-<hash>``)."""
    p = _synthetic_params(params)
    digest = hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest()[:16]
    return cache_dir() / "datasets" / f"synthetic-{digest}"


def _synthetic_params(params: Mapping[str, Any]) -> dict[str, Any]:
    p = {"n_shapes": 20, "seed": 0, "resolution": 2, "amount": 1.0, "remesh": True, "flip_fraction": 0.1, "prefix": "body"}
    unknown = set(params) - set(p)
    if unknown:
        raise ValueError(f"unknown synthetic dataset options {sorted(unknown)} (known: {sorted(p)})")
    p.update(params)
    return p


def make_synthetic_dataset(params: Mapping[str, Any]) -> Path:
    """Generate (once) the synthetic family in the standard layout and return its root.

    ``remesh: true`` gives every shape its own triangulation and vertex numbering
    (:func:`~torchfmap.data.synthetic.remesh_variant`), so vertex ids carry no correspondence.
    """
    from ..data.synthetic import remesh_variant, shape_family, write_dataset

    p = _synthetic_params(params)
    root = synthetic_dataset_root(p)
    if (root / ".complete").exists():
        return root
    shapes = shape_family(p["n_shapes"], seed=p["seed"], resolution=p["resolution"], amount=p["amount"], prefix=p["prefix"])
    gt = None
    if p["remesh"]:
        out, gt = [], []
        for k, s in enumerate(shapes):
            new, corr = remesh_variant(s, seed=int(p["seed"]) * 100003 + k, flip_fraction=p["flip_fraction"], name=s.name)
            out.append(new)
            gt.append(corr)
        shapes = out
    tmp = root.with_name(f".{root.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    write_dataset(tmp, shapes, gt)
    (tmp / "params.json").write_text(json.dumps(p, indent=1, sort_keys=True))
    (tmp / ".complete").write_text("")
    if root.exists():
        shutil.rmtree(root, ignore_errors=True)
    try:
        os.replace(tmp, root)
    except OSError:  # another process won the race: use its copy
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def resolve_names(spec: Any, all_names: Sequence[str] | None = None, default_format: str = "tr_reg_{:03d}") -> list[str]:
    """Shape names from a config value.

    ``spec`` is a list of names, a FAUST split name (``"train"``, ``"test"``, ``"all"``), or a dict
    ``{start, stop[, format]}`` (``stop`` excluded; ``format`` defaults to ``default_format``).
    ``None``: every name of ``all_names``.
    """
    if spec is None:
        if all_names is None:
            raise ValueError("no names given")
        return list(all_names)
    if isinstance(spec, str):
        return faust_split(spec, default_format)
    if isinstance(spec, Mapping):
        return names_in_range(spec.get("format", default_format), int(spec["start"]), int(spec["stop"]))
    return [str(n) for n in spec]


class PairDataset(Dataset):
    """Pairs of prepared shapes; items are ``{"x": side, "y": side}`` (see the module docstring).

    Args:
        store: name → per-shape record (tensors) from :class:`PairDataModule`.
        pairs: ``(name_x, name_y)`` list.
        input: network input kind.
        augment: ``{"rotation": "none"|"up"|"so3", "up_axis": "x"|"y"|"z", "scale": s, "noise": σ}``
            applied to the xyz input of each shape independently (scale factor uniform in
            ``[1 − s, 1 + s]``, Gaussian noise of std σ); ``None`` for none.
        with_gt: add ``faces`` and ``corr`` (ground-truth rows, optionally the ``rows`` subset) to the sides.
    """

    def __init__(self, store: dict, pairs: Sequence[tuple[str, str]], input: str = "xyz", augment: Mapping | None = None,
                 with_gt: bool = False, rows: np.ndarray | None = None) -> None:
        self.store, self.pairs, self.input = store, list(pairs), input
        self.augment = dict(augment or {})
        self.with_gt = with_gt
        self.rows = None if rows is None else torch.as_tensor(rows, dtype=torch.int64)

    def __len__(self) -> int:
        return len(self.pairs)

    def _side(self, name: str) -> dict[str, Any]:
        rec = self.store[name]
        xyz = rec["verts"]
        aug = self.augment
        if aug and self.input != "wks":
            R = random_rotation(aug.get("rotation", "none"), axis_index(aug.get("up_axis", "z"))).to(xyz.dtype)
            s = float(aug.get("scale", 0.0) or 0.0)
            factor = 1.0 + s * (2 * float(torch.rand(())) - 1) if s else 1.0
            xyz = (xyz @ R.T) * factor
            sigma = float(aug.get("noise", 0.0) or 0.0)
            if sigma:
                xyz = xyz + sigma * torch.randn_like(xyz)
        side = {
            "name": name,
            "feat": input_features(self.input, xyz, rec.get("wks")),
            "verts": rec["verts"],
            "mass": rec["mass"],
            "evals": rec["evals"],
            "evecs": rec["evecs"],
            "gradX": rec["gradX"],
            "gradY": rec["gradY"],
            "partial": rec.get("partial", False),
        }
        for key in ("teacher", "elastic_evals", "elastic_evecs"):
            if key in rec:
                side[key] = rec[key]
        if self.with_gt:
            side["faces"] = rec["faces"]
            corr = rec["corr"]
            side["corr"] = corr if self.rows is None else corr[self.rows]
        return side

    def __getitem__(self, i: int) -> dict[str, Any]:
        a, b = self.pairs[i]
        return {"x": self._side(a), "y": self._side(b)}


def collate_pair(items: Sequence[dict]) -> dict[str, Any]:
    """Batch of one pair: dense per-vertex tensors get a leading dimension of 1; sparse operators,
    faces, ground truth and names are passed through as they are (batch size must be 1)."""
    if len(items) != 1:
        raise ValueError(f"pairs are batched one at a time (batch_size=1), got {len(items)}")
    return {side: batch_side(v) for side, v in items[0].items()}


class PairDataModule(L.LightningDataModule):
    """Training pairs (all ordered pairs of the train shapes, reshuffled each epoch) and validation
    pairs (a fixed, seeded subset of the ordered pairs of the val shapes).

    Args:
        dataset: a folder in the standard layout, or ``"synthetic"``.
        synthetic: options of the synthetic family (``n_shapes``, ``seed``, ``resolution``, ``amount``,
            ``remesh``, ``flip_fraction``, ``prefix``).
        train, val: the shape names (see :func:`resolve_names`); by default the first 80 % (in
            name order) / the rest; with only one given, the other is every remaining shape.
        name_format: format of ``{start, stop}`` name ranges (default ``tr_reg_{:03d}``, or
            ``<prefix>_{:03d}`` for the synthetic family).
        n_val_pairs: how many validation pairs (``None``: all ordered pairs).
        val_points: evaluate on this many evenly spaced ground-truth rows (``None``: all).
        k_eig: eigenpairs per shape. input: ``"xyz"``, ``"wks"`` or ``"xyz+wks"``. n_wks: WKS energies.
        augment: training augmentation of the xyz input (see :class:`PairDataset`).
        discretizations: kinds of :data:`DISCRETIZATIONS`; every training shape is also trained on
            in each (as shape ``<name>~<kind>``, paired with every other training shape and
            variant), so that the model does not learn one mesher's triangulation. Validation
            stays on the shapes as given.
        shapes_as: one kind of :data:`DISCRETIZATIONS`: every shape, training and validation, is
            given in it instead of as its file (``"pointcloud"``: a model for point clouds, trained
            and validated on the Laplacian it will read). Only ``"pointcloud"``: it keeps every
            vertex, so ground truth still holds. It combines with point-cloud ``discretizations``
            only (``"decimate+pointcloud"``), so that every training shape is a cloud.
        cloud_neighbors: neighbours per point of the point-cloud Laplacian, for the point clouds
            among the shapes (recorded in the model's checkpoint, so that matching reads the same).
        cloud_contacts: cut the point clouds' Laplacian edges between surfaces that only touch
            (:func:`~torchfmap.contacts.cut_contacts`; recorded in the checkpoint likewise).
        partial: kinds of :data:`~torchfmap.data.partial.PARTS` (learned partial matching): every
            training shape also gives one random part of each kind listed, a kind listed twice two
            different parts (as shapes ``<name>~<kind>``, ``<name>~<kind>2``, …,
            prepared at its full shape's scale, so that it keeps its area fraction), and each part
            is paired, as ``y``, with every other full training shape as ``x``; such pairs carry
            ``y["partial"] = True`` and train the partial loss. Validation then uses parts of the
            validation shapes (ground truth on the part's remaining vertices, ``-1`` elsewhere).
        full_pairs: with ``partial``, keep the full-to-full pairs in training too.
        k_elastic: give every side that many functions of its elastic basis too
            (``elastic_evecs``, ``elastic_evals``; :func:`~torchfmap.bases.elastic_basis`), for a
            hybrid model (``model.k_elastic``, which defaults to this). Meshes only.
        teacher: a model (``"pretrained"`` or a checkpoint) whose features of each training
            shape's mesh (for a point cloud, the mesh its points are the vertices of; for a
            variant ``decimate+pointcloud``, the decimated mesh) each training side carries as
            ``teacher``: distillation from a model that reads another discretisation of the same
            surface (``model.refine_with: teacher``). Not for parts.
        num_workers: processes computing the operators (``≤ 1``: in this process).
        seed: seed of the validation pair subset.
        progress: show the precomputation progress bar.
    """

    def __init__(
        self,
        dataset: str = "synthetic",
        synthetic: Mapping[str, Any] | None = None,
        train: Any = None,
        val: Any = None,
        name_format: str | None = None,
        n_val_pairs: int | None = 20,
        val_points: int | None = None,
        k_eig: int = 128,
        input: str = "xyz",
        n_wks: int = 128,
        augment: Mapping[str, Any] | None = None,
        discretizations: Sequence[str] = (),
        shapes_as: str | None = None,
        cloud_neighbors: int = CLOUD_NEIGHBORS,
        cloud_contacts: bool = False,
        partial: Sequence[str] = (),
        full_pairs: bool = True,
        teacher: str | None = None,
        k_elastic: int = 0,
        num_workers: int = 1,
        seed: int = 0,
        progress: bool = True,
        dtype: str = "float32",
    ) -> None:
        super().__init__()
        input_channels(input, n_wks)  # validates
        self.dataset, self.synthetic = dataset, dict(synthetic or {})
        self.train_spec, self.val_spec = train, val
        self.name_format = name_format
        self.n_val_pairs, self.val_points = n_val_pairs, val_points
        self.k_eig, self.input, self.n_wks = int(k_eig), input, int(n_wks)
        self.augment = dict(augment or {})
        self.discretizations = list(discretizations or ())
        for kind in self.discretizations:
            _check_discretization(kind)
        if shapes_as is not None and shapes_as != "pointcloud":
            # only the point cloud keeps every vertex where it was, so that ground truth still holds
            raise ValueError(f"data.shapes_as={shapes_as!r}: only 'pointcloud' keeps the vertices that ground truth indexes")
        if shapes_as is not None and (partial or not all(_is_cloud(k) for k in self.discretizations)):
            raise ValueError("data.shapes_as replaces every shape with a point cloud; it combines only with point-cloud "
                             "discretizations, and not with partial")
        self.shapes_as = shapes_as
        self.cloud_neighbors, self.cloud_contacts = int(cloud_neighbors), bool(cloud_contacts)
        self._cloud = dict(cloud_neighbors=self.cloud_neighbors, cloud_contacts=self.cloud_contacts)
        self.partial = list(partial or ())
        for kind in self.partial:
            check_part_kind(kind)
        self.full_pairs = bool(full_pairs)
        if teacher and self.partial:
            raise ValueError("data.teacher gives whole shapes their teacher's features; "
                             "it does not combine with partial")
        self.teacher = teacher
        self._teacher_net = None
        self.k_elastic = int(k_elastic)
        if self.k_elastic and (shapes_as or partial or any(_is_cloud(k) for k in self.discretizations)):
            raise ValueError(f"data.k_elastic={self.k_elastic}: the elastic basis is a thin shell's, for whole "
                             "meshes; it does not combine with point clouds (shapes_as, point-cloud "
                             "discretizations) or partial")
        self.num_workers, self.seed, self.progress = int(num_workers), int(seed), progress
        self.dtype = getattr(torch, dtype)
        self.store: dict[str, dict[str, Any]] = {}
        self.train_names: list[str] = []
        self.val_names: list[str] = []
        self.val_pairs: list[tuple[str, str]] = []
        self.parts: dict[str, str] = {}  # part name -> the full shape it was cut from

    # ------------------------------------------------------------------ names and files
    @property
    def uses_wks(self) -> bool:
        return "wks" in self.input

    def root(self) -> Path:
        if self.dataset == "synthetic":
            return synthetic_dataset_root(self.synthetic)
        return Path(self.dataset)

    def _shape_dataset(self) -> ShapeDataset:
        root = self.root()
        same = self.dataset == "synthetic" and not _synthetic_params(self.synthetic)["remesh"]
        return ShapeDataset(root, same_connectivity=same, validate=False, cache=False)

    def _split(self, ds: ShapeDataset) -> tuple[list[str], list[str]]:
        fmt = self.name_format
        if fmt is None:
            fmt = f"{_synthetic_params(self.synthetic)['prefix']}_{{:03d}}" if self.dataset == "synthetic" else "tr_reg_{:03d}"
        names = ds.names
        if self.train_spec is None and self.val_spec is None:  # first 80 % / the rest, in name order
            cut = min(max(2, int(round(0.8 * len(names)))), len(names))
            return names[:cut], names[cut:]
        if self.train_spec is None:
            val = resolve_names(self.val_spec, names, fmt)
            train = [n for n in names if n not in set(val)]
        else:
            train = resolve_names(self.train_spec, names, fmt)
            val = resolve_names(self.val_spec, [n for n in names if n not in set(train)], fmt)
        for n in train + val:
            if n not in ds:
                raise FileNotFoundError(f"{ds.shape_root}: no shape named {n!r}")
        overlap = set(train) & set(val)
        if overlap:
            warnings.warn(f"{len(overlap)} shapes are in both the train and val sets (e.g. {sorted(overlap)[0]!r})", stacklevel=2)
        return train, val

    # ------------------------------------------------------------------ Lightning hooks
    def prepare_data(self) -> None:
        """Generate the synthetic family if needed and precompute/cache every shape's operators
        (called on one process per node)."""
        if self.dataset == "synthetic":
            make_synthetic_dataset(self.synthetic)
        ds = self._shape_dataset()
        train, val = self._split(ds)
        names = list(dict.fromkeys(train + val))
        paths = [str(self._file(ds, n)) for n in names]
        paths += [str(discretization_file(ds.files[n], kind)) for n in train for kind in self.discretizations]
        fulls = {}
        for n in (train + val if self.partial else []):
            for j, kind in enumerate(self.partial):
                fulls[str(part_file(ds.files[n], kind, self._part_seed(n, j))[0])] = str(ds.files[n])
        _prepare_all(paths + list(fulls), self.k_eig, self.n_wks if self.uses_wks else None, self.num_workers, None,
                     self.progress, fulls, self.cloud_neighbors, self.cloud_contacts, self.k_elastic)
        if self.teacher:  # the teacher's meshes too, in the same pool, with the teacher's sizes
            cfg = self._teacher().config
            keys = train + [f"{n}~{kind}" for n in train for kind in self.discretizations]
            meshes = list(dict.fromkeys(str(self._teacher_mesh(ds, key)) for key in keys))
            _prepare_all(meshes, cfg["k_eig"], cfg["n_wks"] if "wks" in cfg["input"] else None, self.num_workers,
                         None, self.progress, {}, cfg["cloud_neighbors"], cfg["cloud_contacts"])

    def _file(self, ds: ShapeDataset, name: str) -> Path:
        """The file a shape is read from: as given, or its ``shapes_as`` discretisation."""
        return ds.files[name] if self.shapes_as is None else discretization_file(ds.files[name], self.shapes_as)

    def _part_seed(self, name: str, j: int) -> int:
        return int(hashlib.sha1(f"{name}/{j}/{self.seed}".encode()).hexdigest()[:8], 16)

    def setup(self, stage: str | None = None) -> None:
        if self.store:
            return
        ds = self._shape_dataset()
        self.train_names, self.val_names = self._split(ds)
        prepared = {}
        for name in dict.fromkeys(self.train_names + self.val_names):
            if self.shapes_as is None:
                item = ds[name]
            else:  # its ground truth without reading the mesh it replaces
                item = {"shape": load_shape(self._file(ds, name)), "corr": ds.corr(name)}
            prepared[name] = PreparedShape(item["shape"], **self._cloud)
            self.store[name] = self._load(prepared[name], item["corr"])
            for j, kind in enumerate(self.partial):
                file, kept = part_file(ds.files[name], kind, self._part_seed(name, j))
                corr = None if item["corr"] is None else part_ground_truth(item["corr"], kept, item["shape"].n_verts)
                part = PreparedShape(load_shape(file), scale=prepared[name].scale, **self._cloud)
                repeat = self.partial[:j].count(kind)  # a kind listed again: another random part of it
                key = f"{name}~{kind}" + (str(repeat + 1) if repeat else "")
                self.store[key] = self._load(part, corr, full=prepared[name])
                self.parts[key] = name
        variants = []
        for name in self.train_names:
            for kind in self.discretizations:
                variants.append(f"{name}~{kind}")
                shape = PreparedShape(load_shape(discretization_file(ds.files[name], kind)), **self._cloud)
                self.store[variants[-1]] = self._load(shape, None)
                prepared[variants[-1]] = shape
        if self.teacher:
            self._add_teacher(ds, prepared, self.train_names + variants)
        self.train_names += variants
        if self.partial:
            val_parts = [p for p, n in self.parts.items() if n in set(self.val_names)]
            all_val = [(a, p) for a in self.val_names for p in val_parts if self.parts[p] != a]
        else:
            all_val = [(a, b) for a in self.val_names for b in self.val_names if a != b]
        if self.n_val_pairs is not None and self.n_val_pairs < len(all_val):
            rng = random.Random(self.seed)
            all_val = sorted(rng.sample(all_val, int(self.n_val_pairs)))
        self.val_pairs = all_val

    def _load(self, shape: PreparedShape, corr: np.ndarray | None,
              full: PreparedShape | None = None) -> dict[str, Any]:
        """One prepared shape (and its ground-truth rows) as tensors (computing what the cache lacks);
        ``full``: ``shape`` is a part of this shape, prepared at its scale (see :func:`prepare_shape`)."""
        n_wks = self.n_wks if self.uses_wks else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            ops = shape.diffusion_operators(self.k_eig, dtype=self.dtype)
        rec = {
            "verts": torch.as_tensor(shape.verts, dtype=self.dtype),
            "faces": None if shape.faces is None else torch.as_tensor(shape.faces),
            "mass": ops.mass, "evals": ops.evals, "evecs": ops.evecs, "gradX": ops.gradX, "gradY": ops.gradY,
            # Ground truth indexes the file's vertices; cleaning (a merged duplicate) may re-index them.
            "corr": None if corr is None else torch.as_tensor(_to_core(shape, corr)),
            "norm_center": torch.as_tensor(shape.center), "norm_scale": float(shape.scale),
            "partial": full is not None,
        }
        if n_wks:
            rec["wks"] = shape.wks_input(n_wks, self.k_eig, full).to(self.dtype)
        if self.k_elastic:
            rec.update(elastic_side(shape, self.k_elastic, dtype=self.dtype))
        return rec

    def _teacher(self):
        """The ``teacher`` model (:class:`~torchfmap.nn.FMapNet`, eval mode), loaded once."""
        if self._teacher_net is None:
            from ..checkpoints import checkpoint_path
            from ..nn.fmapnet import FMapNet

            self._teacher_net = FMapNet.from_checkpoint(checkpoint_path(self.teacher))
        return self._teacher_net

    def _teacher_mesh(self, ds: ShapeDataset, key: str) -> Path:
        """The mesh whose vertices the training shape ``key`` has: its file, or for a variant
        ``name~kind`` the same discretisation before its faces were dropped (the same remeshing,
        so the same vertices: checked by :meth:`_add_teacher`)."""
        name, _, kind = key.partition("~")
        mesh_kind = kind.removesuffix("pointcloud").removesuffix("+")
        return ds.files[name] if not mesh_kind else discretization_file(ds.files[name], mesh_kind)

    def _add_teacher(self, ds: ShapeDataset, prepared: dict[str, PreparedShape], keys: Sequence[str]) -> None:
        """``teacher`` ``[n, d]`` float32 for each training shape: the teacher model's features of
        the mesh its vertices come from, read through the teacher's own inputs (a mesh model sees
        the mesh's Laplacian where the student sees the cloud's). Unsupervised: no ground truth."""
        from tqdm.auto import tqdm

        from ..features import network_side

        net = self._teacher()
        cfg = net.config
        for key in tqdm(keys, desc="teacher features", disable=not self.progress):
            shape, file = prepared[key], self._teacher_mesh(ds, key)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                mesh = PreparedShape(load_shape(file), cloud_neighbors=cfg["cloud_neighbors"],
                                     cloud_contacts=cfg["cloud_contacts"])
                if mesh.n_original != shape.n_original or not np.allclose(mesh.original.verts, shape.original.verts):
                    raise ValueError(f"data.teacher: {file} has other vertices than training shape {key!r} "
                                     f"({mesh.n_original} against {shape.n_original}); the teacher's features "
                                     "must be of the same points")
                with torch.no_grad():
                    feat = net.features(network_side(mesh, cfg["input"], cfg["n_wks"], cfg["k_eig"]))[0]
            self.store[key]["teacher"] = feat[torch.as_tensor(mesh.to_core[shape.from_core])].float()

    def val_rows(self) -> np.ndarray | None:
        """The ground-truth rows evaluated (evenly spaced), or ``None`` for all."""
        if self.val_points is None or not self.val_pairs:
            return None
        p = min(int(self.store[n]["corr"].shape[0]) for n in self.val_names)
        if self.val_points >= p:
            return None
        return np.unique(np.linspace(0, p - 1, int(self.val_points)).round().astype(np.int64))

    def train_dataset(self) -> PairDataset:
        pairs = []
        if self.full_pairs or not self.partial:
            pairs = [(a, b) for a in self.train_names for b in self.train_names if a != b]
        train = set(self.train_names)
        pairs += [(a, p) for p, n in self.parts.items() if n in train for a in self.train_names if a.split("~")[0] != n]
        return PairDataset(self.store, pairs, self.input, self.augment)

    def val_dataset(self) -> PairDataset:
        return PairDataset(self.store, self.val_pairs, self.input, None, with_gt=True, rows=self.val_rows())

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.train_dataset(), batch_size=1, shuffle=True, collate_fn=collate_pair, num_workers=0)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_dataset(), batch_size=1, shuffle=False, collate_fn=collate_pair, num_workers=0)
