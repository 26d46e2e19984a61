"""A generated, licence-clean family of articulated bodies with exact dense ground truth.

One template mesh is built once per ``resolution``: a coarse quad cage (a box torso with legs,
arms, neck and head, feet, a nose, a tail and a single ear grown by face extrusion, so the surface
is closed, manifold and genus 0 by construction) refined by Catmull–Clark subdivision and
triangulated. Poses are linear-blend-skinning bends of that template: every body part turns
rigidly about its joint and the skinning weights blend smoothly (by diffusion over the surface)
across each joint, so bends are near-isometric. All poses share the template's connectivity:
vertex ``i`` of one pose is vertex ``i`` of every other (identity ground truth).

Frame of the rest pose (a T-pose): ``+z`` up, the body faces ``+y``, its right side is ``+x``.
The nose (front/back), the feet (front/back) and the one ear on the right side of the head
(left/right) break every intrinsic symmetry, so the correspondence is well defined.
The rest pose is about 1 unit tall, like FAUST_r.

Everything here is generated from code: no data files, no licences attached.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from ..shape import Shape, save_shape

__all__ = [
    "JOINT_NAMES",
    "JOINT_PARENTS",
    "articulated_body",
    "random_pose",
    "shape_family",
    "remesh_variant",
    "write_dataset",
    "body_template",
    "BodyTemplate",
]

#: Body parts, each turning about its own joint; ``pose`` arrays are ``[len(JOINT_NAMES), 3]``.
JOINT_NAMES: tuple[str, ...] = (
    "pelvis",      # 0 root: global orientation about the pelvis
    "spine",       # 1 chest, about the waist
    "neck",        # 2 head (with nose and ear)
    "r_shoulder",  # 3 upper arm on +x
    "r_elbow",     # 4 forearm and hand on +x
    "l_shoulder",  # 5 upper arm on -x
    "l_elbow",     # 6 forearm and hand on -x
    "r_hip",       # 7 thigh on +x
    "r_knee",      # 8 shin and foot on +x
    "l_hip",       # 9 thigh on -x
    "l_knee",      # 10 shin and foot on -x
    "tail",        # 11
)
#: Parent of each part in the kinematic tree (-1 for the root).
JOINT_PARENTS: tuple[int, ...] = (-1, 0, 1, 1, 3, 1, 5, 0, 7, 0, 9, 0)
_J = {name: i for i, name in enumerate(JOINT_NAMES)}


# ----------------------------------------------------------------------------------------------
# the quad cage
# ----------------------------------------------------------------------------------------------
def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation taking unit vector ``a`` to unit vector ``b`` (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        raise ValueError("cannot extrude straight back into the face")
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


class _Cage:
    """A closed quad mesh under construction (faces counter-clockwise seen from outside)."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.faces: list[list[int]] = []

    def add_vert(self, p: np.ndarray) -> int:
        self.verts.append(np.asarray(p, dtype=np.float64))
        return len(self.verts) - 1

    def add_box(self, xs: Sequence[float], ys: Sequence[float], zs: Sequence[float]) -> None:
        """A box whose faces are the quad grids of ``xs × ys × zs`` (every lattice point on the surface)."""
        grid = [np.asarray(xs, float), np.asarray(ys, float), np.asarray(zs, float)]
        sizes = [len(g) for g in grid]
        index: dict[tuple[int, int, int], int] = {}

        def vid(ijk: tuple[int, int, int]) -> int:
            if ijk not in index:
                index[ijk] = self.add_vert([grid[a][ijk[a]] for a in range(3)])
            return index[ijk]

        # (fixed axis, side, in-plane axes p, q with e_p x e_q = outward normal)
        sides = [(0, 1, 1, 2), (0, 0, 2, 1), (1, 1, 2, 0), (1, 0, 0, 2), (2, 1, 0, 1), (2, 0, 1, 0)]
        for axis, side, p, q in sides:
            fixed = sizes[axis] - 1 if side else 0
            for i in range(sizes[p] - 1):
                for j in range(sizes[q] - 1):
                    corners = []
                    for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        ijk = [0, 0, 0]
                        ijk[axis], ijk[p], ijk[q] = fixed, i + di, j + dj
                        corners.append(vid(tuple(ijk)))
                    self.faces.append(corners)

    def center(self, fi: int) -> np.ndarray:
        return np.mean([self.verts[v] for v in self.faces[fi]], axis=0)

    def normal(self, fi: int) -> np.ndarray:
        """Unit outward normal of face ``fi`` (Newell's method)."""
        pts = np.array([self.verts[v] for v in self.faces[fi]])
        n = np.zeros(3)
        for k in range(len(pts)):
            a, b = pts[k], pts[(k + 1) % len(pts)]
            n += np.array([(a[1] - b[1]) * (a[2] + b[2]), (a[2] - b[2]) * (a[0] + b[0]), (a[0] - b[0]) * (a[1] + b[1])])
        return n / np.linalg.norm(n)

    def find_face(self, point: Sequence[float], normal: Sequence[float]) -> int:
        """The face facing ``normal`` (within 45°) whose centre is nearest ``point``."""
        point, normal = np.asarray(point, float), np.asarray(normal, float)
        best, best_d = -1, np.inf
        for fi in range(len(self.faces)):
            if np.dot(self.normal(fi), normal) < 0.7:
                continue
            d = np.linalg.norm(self.center(fi) - point)
            if d < best_d:
                best, best_d = fi, d
        if best < 0:
            raise RuntimeError("no cage face faces that way")
        return best

    def extrude(self, fi: int, advance: float, direction: Sequence[float] | None = None,
                scale: float | Sequence[float] = 1.0) -> tuple[int, list[int], np.ndarray]:
        """Push face ``fi`` out by ``advance`` along ``direction`` (default: its normal).

        The new ring is the old one with its offsets from the centre scaled by ``scale`` (a number, or
        per world axis ``[3]``), then turned from the old normal to ``direction``. The face becomes
        the cap; four side quads join the rings. Returns (cap index, side indices, new ring centre).
        """
        face = list(self.faces[fi])
        c_old, n_old = self.center(fi), self.normal(fi)
        d = n_old if direction is None else np.asarray(direction, float) / np.linalg.norm(direction)
        R = _rotation_between(n_old, d)
        s = np.broadcast_to(np.asarray(scale, float), (3,))
        c_new = c_old + advance * d
        new = [self.add_vert(c_new + R @ (s * (self.verts[v] - c_old))) for v in face]
        self.faces[fi] = new
        sides = []
        for k in range(4):
            p, q = face[k], face[(k + 1) % 4]
            self.faces.append([p, q, new[(k + 1) % 4], new[k]])
            sides.append(len(self.faces) - 1)
        return fi, sides, c_new

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.verts), np.array(self.faces, dtype=np.int64)


def _side_facing(cage: _Cage, sides: list[int], direction: Sequence[float]) -> int:
    d = np.asarray(direction, float)
    return max(sides, key=lambda fi: float(np.dot(cage.normal(fi), d)))


def _build_cage() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, np.ndarray, np.ndarray]]]:
    """The coarse body cage.

    Returns:
        verts ``[c, 3]``, quads ``[q, 4]``, joints ``[len(JOINT_NAMES), 3]`` (rest positions the parts
        turn about) and bones: ``(part, p0 [3], p1 [3])`` segments for the skinning weights.
    """
    cage = _Cage()
    xs, ys, zs = [-0.15, -0.05, 0.05, 0.15], [-0.08, 0.08], [0.0, 0.14, 0.30, 0.42]
    cage.add_box(xs, ys, zs)
    # narrow the waist a little
    for v in cage.verts:
        if abs(v[2] - 0.14) < 1e-9:
            v[0] *= 0.88
    bones: list[tuple[int, np.ndarray, np.ndarray]] = []
    joints = np.zeros((len(JOINT_NAMES), 3))

    def seg(part: str, a, b) -> None:
        bones.append((_J[part], np.asarray(a, float), np.asarray(b, float)))

    # legs: down from the outer bottom quads
    for sx, hip, knee in ((1, "r_hip", "r_knee"), (-1, "l_hip", "l_knee")):
        fi = cage.find_face([sx * 0.10, 0, 0], [0, 0, -1])
        rings = []
        for adv, sc in ((0.06, (1, 0.85, 1)), (0.11, 0.95), (0.11, 0.85), (0.12, (0.95, 0.9, 1)),
                        (0.12, 0.75), (0.05, (1.05, 1.0, 1))):
            fi, sides, c = cage.extrude(fi, adv, (0, 0, -1), sc)
            rings.append(c)
        foot = _side_facing(cage, sides, (0, 1, 0))
        _, _, toe = cage.extrude(foot, 0.10, (0, 1, 0), (0.95, 1, 0.8))
        hip_p = np.array([sx * 0.10, 0, -0.03])
        joints[_J[hip]] = hip_p
        joints[_J[knee]] = rings[2]
        seg(hip, hip_p, rings[2])
        seg(knee, rings[2], rings[4])
        seg(knee, rings[4], np.array([toe[0], rings[4][1], rings[4][2]]))
        seg(knee, np.array([toe[0], rings[4][1], rings[4][2]]), toe)
    # arms: out from the upper side quads
    for sx, sh, el in ((1, "r_shoulder", "r_elbow"), (-1, "l_shoulder", "l_elbow")):
        fi = cage.find_face([sx * 0.15, 0, 0.36], [sx, 0, 0])
        rings = []
        for adv, sc in ((0.05, (1, 0.6, 0.8)), (0.10, 0.95), (0.09, 0.9), (0.10, 0.95), (0.09, 0.8),
                        (0.09, (1, 1.1, 0.55))):
            fi, _, c = cage.extrude(fi, adv, (sx, 0, 0), sc)
            rings.append(c)
        shoulder = np.array([sx * 0.19, 0, 0.36])
        joints[_J[sh]] = shoulder
        joints[_J[el]] = rings[2]
        seg(sh, shoulder, rings[2])
        seg(el, rings[2], rings[-1])
    # neck and head: up from the top middle quad
    fi = cage.find_face([0, 0, 0.42], [0, 0, 1])
    rings, head_sides = [], []
    for adv, sc in ((0.05, (0.9, 0.55, 1)), (0.04, (1.5, 1.6, 1)), (0.08, 1.1), (0.07, 0.95), (0.04, 0.6)):
        fi, sides, c = cage.extrude(fi, adv, (0, 0, 1), sc)
        rings.append(c)
        head_sides.append(sides)
    nose_face = _side_facing(cage, head_sides[2], (0, 1, 0))
    _, _, nose = cage.extrude(nose_face, 0.045, (0, 1, 0), 0.35)
    ear_face = _side_facing(cage, head_sides[3], (1, 0, 0))
    _, _, ear = cage.extrude(ear_face, 0.04, (1, 0, 0.3), 0.5)
    _, _, ear = cage.extrude(ear_face, 0.04, (1, 0, 0.6), (0.6, 1.0, 0.8))
    joints[_J["neck"]] = np.array([0, 0, 0.43])
    seg("neck", [0, 0, 0.43], rings[-1])
    head_c = 0.5 * (rings[2] + rings[3])
    seg("neck", head_c, nose)
    seg("neck", head_c, ear)
    # tail: back from the bottom middle back quad
    fi = cage.find_face([0, -0.08, 0.07], [0, -1, 0])
    tail = [cage.center(fi)]
    for adv, d, sc in ((0.05, (0, -1, 0), 0.6), (0.08, (0, -1, -0.5), 0.85), (0.08, (0, -0.6, -1), 0.75),
                       (0.05, (0, -0.3, -1), 0.6)):
        fi, _, c = cage.extrude(fi, adv, d, sc)
        tail.append(c)
    joints[_J["tail"]] = tail[0]
    for a, b in zip(tail[:-1], tail[1:]):
        seg("tail", a, b)
    # torso
    joints[_J["pelvis"]] = np.array([0, 0, 0.07])
    joints[_J["spine"]] = np.array([0, 0, 0.16])
    seg("pelvis", [0, 0, -0.03], [0, 0, 0.16])
    seg("pelvis", [-0.10, 0, -0.03], [0.10, 0, -0.03])
    seg("spine", [0, 0, 0.16], [0, 0, 0.43])
    seg("spine", [-0.19, 0, 0.36], [0.19, 0, 0.36])
    v, f = cage.arrays()
    return v, f, joints, bones


# ----------------------------------------------------------------------------------------------
# Catmull–Clark subdivision of a closed quad mesh
# ----------------------------------------------------------------------------------------------
def _catmull_clark(verts: np.ndarray, quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Catmull–Clark step of a closed, consistently oriented quad mesh.

    Args:
        verts: ``[n, 3]``; quads: ``[q, 4]`` (every edge in exactly two quads).

    Returns:
        ``[n + e + q, 3]`` vertices (old vertices first, then edge points, then face points) and
        ``[4q, 4]`` quads with the same orientation.
    """
    n, q = len(verts), len(quads)
    he = np.stack([quads, np.roll(quads, -1, axis=1)], axis=-1).reshape(-1, 2)  # [4q, 2] directed
    key = np.sort(he, axis=1)
    edges, he_edge = np.unique(key, axis=0, return_inverse=True)
    he_edge = he_edge.reshape(-1)
    e = len(edges)
    he_face = np.repeat(np.arange(q), 4)
    counts = np.bincount(he_edge, minlength=e)
    if not np.all(counts == 2):
        raise ValueError("Catmull–Clark needs a closed manifold quad mesh")
    fp = verts[quads].mean(axis=1)  # [q, 3]
    edge_face_sum = np.zeros((e, 3))
    np.add.at(edge_face_sum, he_edge, fp[he_face])
    ep = (verts[edges[:, 0]] + verts[edges[:, 1]] + edge_face_sum) / 4.0
    # vertex rule: (Q + 2R + (k - 3) P) / k
    val = np.bincount(edges.ravel(), minlength=n).astype(np.float64)
    Q = np.zeros((n, 3))
    np.add.at(Q, quads.ravel(), np.repeat(fp, 4, axis=0))
    Q /= val[:, None]  # closed mesh: as many faces as edges around a vertex
    mid = 0.5 * (verts[edges[:, 0]] + verts[edges[:, 1]])
    R = np.zeros((n, 3))
    np.add.at(R, edges[:, 0], mid)
    np.add.at(R, edges[:, 1], mid)
    R /= val[:, None]
    vp = (Q + 2 * R + (val[:, None] - 3) * verts) / val[:, None]
    new_verts = np.concatenate([vp, ep, fp])
    eidx = (n + he_edge).reshape(q, 4)  # edge point of edge (k, k+1) of each quad
    fidx = n + e + np.arange(q)
    out = []
    for k in range(4):
        out.append(np.stack([quads[:, k], eidx[:, k], fidx, eidx[:, (k - 1) % 4]], axis=1))
    return new_verts, np.concatenate(out)


def _triangulate(verts: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """``[2q, 3]`` triangles, each quad split along its shorter diagonal."""
    a, b, c, d = quads.T
    d02 = np.linalg.norm(verts[a] - verts[c], axis=1)
    d13 = np.linalg.norm(verts[b] - verts[d], axis=1)
    use02 = d02 <= d13
    t1 = np.where(use02[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(use02[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.concatenate([t1, t2]).astype(np.int64)


# ----------------------------------------------------------------------------------------------
# template and skinning
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BodyTemplate:
    """The rest body of one resolution.

    Attributes:
        verts: ``[n, 3]`` rest (T-pose) vertex positions, about 1 unit tall.
        faces: ``[m, 3]`` triangles, outward oriented.
        joints: ``[len(JOINT_NAMES), 3]`` rest joint positions.
        weights: ``[n, len(JOINT_NAMES)]`` skinning weights (non-negative, rows sum to 1).
    """

    verts: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[n]`` distances of points ``p`` ``[n, 3]`` to segment ``a``–``b``."""
    ab = b - a
    t = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _skinning_weights(verts: np.ndarray, faces: np.ndarray, bones, n_parts: int,
                      blend: float) -> np.ndarray:
    """Nearest-bone labels diffused over the surface graph by ``blend`` units (one implicit heat step)."""
    dist = np.stack([_segment_distance(verts, a, b) for _, a, b in bones], axis=1)
    part_of_bone = np.array([p for p, _, _ in bones])
    label = part_of_bone[np.argmin(dist, axis=1)]
    n = len(verts)
    W0 = np.zeros((n, n_parts))
    W0[np.arange(n), label] = 1.0
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    L = sp.diags(np.asarray(A.sum(1)).ravel()) - A
    h = float(np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1).mean())
    t = (blend / h) ** 2 / 2.0
    solve = spla.factorized((sp.eye(n) + t * L).tocsc())
    W = np.stack([solve(W0[:, k]) for k in range(n_parts)], axis=1)
    W = np.clip(W, 0.0, None)
    return W / W.sum(1, keepdims=True)


@functools.lru_cache(maxsize=8)
def _template(resolution: int) -> BodyTemplate:
    v, q, joints, bones = _build_cage()
    for _ in range(resolution):
        v, q = _catmull_clark(v, q)
    f = _triangulate(v, q)
    # scale so the rest pose is 1 tall, feet at z = 0
    z0, height = v[:, 2].min(), np.ptp(v[:, 2])
    shift = np.array([0.0, 0.0, z0])
    v = (v - shift) / height
    joints = (joints - shift) / height
    bones = [(p, (a - shift) / height, (b - shift) / height) for p, a, b in bones]
    W = _skinning_weights(v, f, bones, len(JOINT_NAMES), blend=0.035)
    for arr in (v, f, joints, W):
        arr.setflags(write=False)
    return BodyTemplate(v, f, joints, W)


def body_template(resolution: int = 2) -> BodyTemplate:
    """The (cached, read-only) rest template of ``resolution`` Catmull–Clark levels."""
    if not isinstance(resolution, (int, np.integer)) or resolution < 0:
        raise ValueError(f"resolution must be a non-negative integer, got {resolution!r}")
    return _template(int(resolution))


def _global_transforms(joints: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics: ``[P, 3, 3]`` rotations and ``[P, 3]`` translations, world from rest."""
    P = len(JOINT_NAMES)
    Rl = Rotation.from_rotvec(pose).as_matrix()
    Rg = np.zeros((P, 3, 3))
    tg = np.zeros((P, 3))
    for p in range(P):  # parents come first in JOINT_NAMES
        j = joints[p]
        R_loc, t_loc = Rl[p], j - Rl[p] @ j  # rotate about the joint
        par = JOINT_PARENTS[p]
        if par < 0:
            Rg[p], tg[p] = R_loc, t_loc
        else:
            Rg[p] = Rg[par] @ R_loc
            tg[p] = Rg[par] @ t_loc + tg[par]
    return Rg, tg


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------
# sampling ranges in degrees: (about x, about y, about z); see random_pose
_RANGES = {
    "spine": ((-15, 20), (-12, 12), (-25, 25)),
    "neck": ((-25, 25), (-15, 15), (-40, 40)),
    "shoulder": ((-20, 20), (-35, 50), (-30, 35)),   # twist, down (+) / up (-), forward (+)
    "elbow": ((0, 0), (0, 0), (0, 85)),              # forward bend
    "hip": ((-25, 60), (-25, 4), (-15, 15)),         # forward (+), outward (-), twist
    "knee": ((-90, 0), (0, 0), (0, 0)),              # backward bend
    "tail": ((-35, 35), (-15, 15), (-40, 40)),
}


def random_pose(seed: int | np.random.Generator | None = None, amount: float = 1.0,
                global_rotation: bool = False) -> np.ndarray:
    """A random plausible pose.

    Args:
        seed: an integer seed or a :class:`numpy.random.Generator`.
        amount: scales every joint range (0 gives the rest pose, 1 the full ranges).
        global_rotation: also turn the whole body by a uniformly random rotation.

    Returns:
        ``[len(JOINT_NAMES), 3]`` float64 rotation vectors (radians), one per part, each about the
        part's joint, expressed in the parent's rest frame (see :data:`JOINT_NAMES`).
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    pose = np.zeros((len(JOINT_NAMES), 3))

    def sample(kind: str, mirror: bool = False) -> np.ndarray:
        ang = np.array([rng.uniform(lo, hi) for lo, hi in _RANGES[kind]]) * amount
        if mirror:  # reflect x -> -x: rotations about y and z change sign
            ang[1:] *= -1
        return Rotation.from_euler("zyx", np.deg2rad(ang[::-1])).as_rotvec()

    pose[_J["spine"]] = sample("spine")
    pose[_J["neck"]] = sample("neck")
    pose[_J["r_shoulder"]] = sample("shoulder")
    pose[_J["l_shoulder"]] = sample("shoulder", mirror=True)
    pose[_J["r_elbow"]] = sample("elbow")
    pose[_J["l_elbow"]] = sample("elbow", mirror=True)
    pose[_J["r_hip"]] = sample("hip")
    pose[_J["l_hip"]] = sample("hip", mirror=True)
    pose[_J["r_knee"]] = sample("knee")
    pose[_J["l_knee"]] = sample("knee", mirror=True)
    pose[_J["tail"]] = sample("tail")
    if global_rotation:
        pose[_J["pelvis"]] = Rotation.random(random_state=rng).as_rotvec()
    return pose


def articulated_body(pose: np.ndarray | None = None, resolution: int = 2,
                     seed: int | np.random.Generator | None = None, name: str | None = None) -> Shape:
    """A closed, manifold, genus-0, single-component triangle mesh of a posed body.

    Args:
        pose: ``[len(JOINT_NAMES), 3]`` rotation vectors (radians) per part, about its joint, in the
            parent's rest frame; ``None`` for ``random_pose(seed)`` when ``seed`` is given, else the
            rest T-pose.
        resolution: Catmull–Clark levels of the template: 1 → 730 vertices, 2 → 2914 (default),
            3 → 11650. Every pose of one resolution has the same faces.
        seed: seed of the random pose when ``pose`` is ``None``.
        name: the shape's name (default ``"body"``).

    Returns:
        A :class:`~torchfmap.shape.Shape` with ``verts`` ``[n, 3]`` float64 and ``faces`` ``[m, 3]``
        int64 (``m = 2n - 4``); vertex ``i`` is the same body point in every pose.
    """
    tpl = body_template(resolution)
    if pose is None:
        pose = random_pose(seed) if seed is not None else np.zeros((len(JOINT_NAMES), 3))
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (len(JOINT_NAMES), 3):
        raise ValueError(f"pose must be [{len(JOINT_NAMES)}, 3] rotation vectors, got {list(pose.shape)}")
    Rg, tg = _global_transforms(tpl.joints, pose)
    per_part = np.einsum("pij,nj->npi", Rg, tpl.verts) + tg[None]  # [n, P, 3]
    verts = np.einsum("np,npi->ni", tpl.weights, per_part)
    return Shape(verts, tpl.faces.copy(), name=name or "body")


def shape_family(n_shapes: int, seed: int = 0, resolution: int = 2, amount: float = 1.0,
                 include_rest: bool = False, prefix: str = "body") -> list[Shape]:
    """``n_shapes`` bodies in random poses (same connectivity, identity ground truth).

    Args:
        n_shapes: how many.
        seed: the family's seed; shape ``k`` depends only on ``(seed, k)``, so a longer family
            starts with the shorter one.
        resolution: see :func:`articulated_body`.
        amount: pose range scale, see :func:`random_pose`.
        include_rest: make shape 0 the rest T-pose.
        prefix: names are ``f"{prefix}_{k:03d}"``.
    """
    children = np.random.SeedSequence(seed).spawn(n_shapes)
    out = []
    for k, ss in enumerate(children):
        if include_rest and k == 0:
            pose = np.zeros((len(JOINT_NAMES), 3))
        else:
            pose = random_pose(np.random.default_rng(ss), amount=amount)
        out.append(articulated_body(pose, resolution=resolution, name=f"{prefix}_{k:03d}"))
    return out


def _flip_edges(verts: np.ndarray, faces: np.ndarray, fraction: float, rng: np.random.Generator,
                max_dihedral_deg: float = 25.0, min_angle_deg: float = 15.0) -> np.ndarray:
    """Randomly flip about ``fraction`` of the edges where the surface is nearly flat.

    A flip keeps the mesh closed and manifold (it is skipped where the new edge exists, where a
    vertex would drop to valence 3, where the two triangles bend more than ``max_dihedral_deg``, or
    where a new triangle would have an angle under ``min_angle_deg``). Vertex positions never move.
    """
    faces = [list(map(int, f)) for f in faces]
    owner: dict[tuple[int, int], int] = {}
    for fi, (a, b, c) in enumerate(faces):
        owner[(a, b)], owner[(b, c)], owner[(c, a)] = fi, fi, fi
    valence = np.bincount(np.asarray(faces).ravel(), minlength=len(verts))  # faces = edges (closed)
    undirected = sorted({(min(a, b), max(a, b)) for a, b in owner})
    order = rng.permutation(len(undirected))
    target = int(round(fraction * len(undirected)))
    cos_dih = np.cos(np.deg2rad(max_dihedral_deg))

    def tri_normal(i, j, k):
        n = np.cross(verts[j] - verts[i], verts[k] - verts[i])
        return n / (np.linalg.norm(n) + 1e-300)

    def min_angle(i, j, k):
        p = verts[[i, j, k]]
        ang = []
        for t in range(3):
            u, w = p[(t + 1) % 3] - p[t], p[(t + 2) % 3] - p[t]
            ang.append(np.arccos(np.clip(u @ w / (np.linalg.norm(u) * np.linalg.norm(w)), -1, 1)))
        return np.rad2deg(min(ang))

    flipped = 0
    for idx in order:
        if flipped >= target:
            break
        a, b = undirected[idx]
        if (a, b) not in owner or (b, a) not in owner:
            continue  # this edge was flipped away already
        f1, f2 = owner[(a, b)], owner[(b, a)]
        c = next(v for v in faces[f1] if v not in (a, b))
        d = next(v for v in faces[f2] if v not in (a, b))
        if (c, d) in owner or (d, c) in owner or valence[a] <= 4 or valence[b] <= 4:
            continue
        n1, n2 = tri_normal(a, b, c), tri_normal(b, a, d)
        if n1 @ n2 < cos_dih:
            continue
        m1, m2 = tri_normal(c, a, d), tri_normal(d, b, c)
        if m1 @ m2 < cos_dih or m1 @ (n1 + n2) <= 0 or m2 @ (n1 + n2) <= 0:
            continue
        if min(min_angle(c, a, d), min_angle(d, b, c)) < min_angle_deg:
            continue
        for e in ((a, b), (b, c), (c, a), (b, a), (a, d), (d, b)):
            owner.pop(e, None)
        faces[f1], faces[f2] = [c, a, d], [d, b, c]
        for fi in (f1, f2):
            i, j, k = faces[fi]
            owner[(i, j)], owner[(j, k)], owner[(k, i)] = fi, fi, fi
        valence[a] -= 1
        valence[b] -= 1
        valence[c] += 1
        valence[d] += 1
        flipped += 1
    return np.asarray(faces, dtype=np.int64)


def remesh_variant(shape: Shape, seed: int = 0, flip_fraction: float = 0.1,
                   name: str | None = None) -> tuple[Shape, np.ndarray]:
    """A differently triangulated, randomly renumbered copy of ``shape``, with its ground truth.

    The vertex positions are kept (so the ground truth is exact); the vertices are shuffled by a
    random permutation and about ``flip_fraction`` of the edges are flipped where the surface is
    nearly flat, so neither vertex ids nor connectivity can be matched trivially. The result stays
    closed and manifold with the same genus.

    Args:
        shape: a triangle mesh.
        seed: seed of the permutation and the flips.
        flip_fraction: fraction of edges to try to flip (0 keeps the triangulation, up to renumbering).
        name: the new shape's name (default ``shape.name + "_remeshed"``).

    Returns:
        ``(new_shape, corr)`` with ``corr`` ``[n]`` int64: vertex ``i`` of ``shape`` is vertex
        ``corr[i]`` of ``new_shape`` (``new_shape.verts[corr] == shape.verts``).
    """
    if shape.faces is None:
        raise ValueError("remesh_variant needs a triangle mesh")
    rng = np.random.default_rng(seed)
    faces = shape.faces
    if flip_fraction > 0:
        faces = _flip_edges(shape.verts, faces, flip_fraction, rng)
    n = shape.n_verts
    perm = rng.permutation(n)  # new vertex j is old vertex perm[j]
    corr = np.empty(n, dtype=np.int64)
    corr[perm] = np.arange(n)
    new = Shape(shape.verts[perm], corr[faces], name=name or f"{shape.name}_remeshed")
    return new, corr


def write_dataset(root: str | os.PathLike, shapes: Sequence[Shape],
                  gt: Sequence[np.ndarray] | Mapping[str, np.ndarray] | None = None,
                  pairs: Sequence[tuple[str, str]] | None = None) -> Path:
    """Write shapes in the FAUST_r layout: ``root/off/NAME.off`` and ``root/corres/NAME.vts``.

    Args:
        root: the dataset folder (created).
        shapes: shapes with distinct, non-empty names.
        gt: per shape, the ``[p]`` 0-based vertex ids such that row ``i`` is the same body point in
            every shape (a list in the order of ``shapes`` or a dict by name). ``None``: identity,
            ``arange(n)``, which needs every shape to have the same vertex count.
        pairs: optionally, ``(name_a, name_b)`` pairs written tab-separated to ``root/test_pairs.txt``.

    Returns:
        ``Path(root)``. Written ``.vts`` files are 1-based, one id per line.
    """
    root = Path(root)
    names = [s.name for s in shapes]
    if any(not n for n in names) or len(set(names)) != len(names):
        raise ValueError("write_dataset needs distinct, non-empty shape names")
    if gt is None:
        sizes = {s.n_verts for s in shapes}
        if len(sizes) > 1:
            raise ValueError(f"identity ground truth needs equal vertex counts, got {sorted(sizes)}")
        corrs = [np.arange(s.n_verts, dtype=np.int64) for s in shapes]
    elif isinstance(gt, Mapping):
        corrs = [np.asarray(gt[n], dtype=np.int64) for n in names]
    else:
        corrs = [np.asarray(c, dtype=np.int64) for c in gt]
        if len(corrs) != len(shapes):
            raise ValueError(f"gt has {len(corrs)} arrays for {len(shapes)} shapes")
    if len({len(c) for c in corrs}) > 1:
        raise ValueError("every gt array must have the same length (row i is one body point)")
    for s, c in zip(shapes, corrs):
        if c.ndim != 1 or (c.size and (c.min() < 0 or c.max() >= s.n_verts)):
            raise ValueError(f"{s.name}: ground-truth ids out of range for {s.n_verts} vertices")
    (root / "corres").mkdir(parents=True, exist_ok=True)
    for s, c in zip(shapes, corrs):
        save_shape(s, root / "off" / f"{s.name}.off")
        np.savetxt(root / "corres" / f"{s.name}.vts", c + 1, fmt="%d")
    if pairs is not None:
        with open(root / "test_pairs.txt", "w") as fh:
            for a, b in pairs:
                fh.write(f"{a}\t{b}\n")
    return root
