"""torchfmap's layers as a training loss on top of a feature extractor you already have: the
extractor stays yours, and the functional-map head (spectral projection, regularised solve, soft
point map, unsupervised losses) supervises it without any correspondence.

    python examples/fmap_loss_head.py [STEPS]
"""
import sys

import numpy as np
import torch
from torch import nn

import torchfmap as tfm
from torchfmap.data import shape_family
from torchfmap.fmap import fmap_to_pointmap
from torchfmap.gradients import vertex_normals
from torchfmap.nn import RegularizedFMap, SoftPointMap, SpectralProjection
from torchfmap.nn.losses import FMapLoss


def your_extractor() -> nn.Module:
    """Your model: anything that gives per-vertex features [B, n, d]. Here an MLP over coordinates,
    normals and heat kernel signatures."""
    return nn.Sequential(nn.Linear(22, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 32))


class FMapHead(nn.Module):
    """Unsupervised functional-map loss of two shapes' features; a drop-in extra loss term."""

    def __init__(self):
        super().__init__()
        self.project, self.solve, self.soft = SpectralProjection(), RegularizedFMap(lam=1e-3), SoftPointMap()
        self.loss = FMapLoss(w_bij=1.0, w_orth=1.0, w_couple=1.0)

    def forward(self, fx, fy, x, y):
        C_xy, C_yx = self.solve(self.project(fx, x["evecs"], x["mass"]), self.project(fy, y["evecs"], y["mass"]),
                                x["evals"], y["evals"])
        soft_xy = self.soft.fmap(fy, fx, x["evecs"], y["evecs"], y["mass"])
        soft_yx = self.soft.fmap(fx, fy, y["evecs"], x["evecs"], x["mass"])
        return self.loss(C_xy, C_yx, C_soft_xy=soft_xy, C_soft_yx=soft_yx)[0], C_xy


def side(shape, k=30):
    p = tfm.PreparedShape(shape)
    b = p.basis(k)
    hks = p.descriptors("hks", n_descr=16, step=1, k=k).float()
    hks = hks / hks.norm(dim=0, keepdim=True) * hks.shape[0] ** 0.5
    xyz_n = torch.tensor(np.hstack([p.verts, vertex_normals(p.verts, p.faces)]), dtype=torch.float32)
    feat = torch.cat([xyz_n, hks], 1)
    return dict(feat=feat[None], evecs=b.evecs.float()[None], evals=b.evals.float()[None], mass=b.mass.float()[None])


def mean_error(extractor, head, sides, shapes):
    """Mean geodesic error (x100) on consecutive held-out pairs (same vertices: identity ground truth)."""
    errs = []
    with torch.no_grad():
        for i in range(len(sides) - 1):
            x, y = sides[i], sides[i + 1]
            C_xy = head(extractor(x["feat"]), extractor(y["feat"]), x, y)[1][0]
            p2p_yx = fmap_to_pointmap(C_xy, x["evecs"][0], y["evecs"][0]).numpy()
            ids = np.arange(len(p2p_yx))
            errs.append(100 * tfm.geodesic_error(shapes[i], p2p_yx, ids, ids).mean())
    return float(np.mean(errs))


def main(steps: int = 300, seed: int = 0) -> tuple[float, float]:
    torch.manual_seed(seed)
    bodies = shape_family(14, seed=seed, resolution=1)
    sides = [side(s) for s in bodies]
    extractor, head = your_extractor(), FMapHead()
    opt = torch.optim.Adam([*extractor.parameters(), *head.parameters()], lr=1e-3)
    before = mean_error(extractor, head, sides[10:], bodies[10:])
    rng = np.random.default_rng(seed)
    for step in range(steps):
        i, j = rng.choice(10, 2, replace=False)
        x, y = sides[i], sides[j]
        loss = head(extractor(x["feat"]), extractor(y["feat"]), x, y)[0]  # + your own task loss, if any
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            print(f"step {step:4d}  functional-map loss {loss.item():8.3f}", flush=True)
    after = mean_error(extractor, head, sides[10:], bodies[10:])
    print(f"held-out bodies, mean geodesic error x100: {before:.2f} untrained -> {after:.2f} after {steps} steps")
    return before, after


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
