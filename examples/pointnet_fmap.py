"""torchfmap's layers and losses inside a network written here: a small PointNet over xyz + normals,
trained unsupervised on generated bodies, then evaluated on bodies it never saw.

    python examples/pointnet_fmap.py [STEPS]
"""
import sys

import numpy as np
import torch
from torch import nn

import torchfmap as tfm
from torchfmap.data import shape_family
from torchfmap.fmap import fmap_to_pointmap
from torchfmap.gradients import vertex_normals
from torchfmap.nn import functional as F
from torchfmap.nn import losses


class PointNet(nn.Module):
    """Per-point MLP, max-pooled into a global code that every point sees again (Qi et al. 2017)."""

    def __init__(self, width: int = 64, out: int = 32):
        super().__init__()
        self.local = nn.Sequential(nn.Linear(6, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU(), nn.Linear(width, out))

    def forward(self, x):  # [B, n, 6] -> [B, n, out]
        h = self.local(x)
        return self.head(torch.cat([h, h.max(1, keepdim=True).values.expand_as(h)], -1))


def side(shape, k=30):
    """Input (xyz + normals) and eigenbasis of one body, batched as [1, ...]."""
    p = tfm.PreparedShape(shape)
    b = p.basis(k)
    feat = torch.tensor(np.hstack([p.verts, vertex_normals(p.verts, p.faces)]), dtype=torch.float32)
    return dict(feat=feat[None], evecs=b.evecs.float()[None], evals=b.evals.float()[None], mass=b.mass.float()[None])


def loss_and_map(net, x, y):
    """Unsupervised loss of the pair, and C_xy [1, k, k] from the regularised solve."""
    fx, fy = net(x["feat"]), net(y["feat"])
    ax, ay = F.spectral_projection(fx, x["evecs"], x["mass"]), F.spectral_projection(fy, y["evecs"], y["mass"])
    C_xy, C_yx = F.regularized_fmap_pair(ax, ay, x["evals"], y["evals"], lam=1e-3)
    soft_xy = F.soft_fmap(fy, fx, x["evecs"], y["evecs"], y["mass"])  # the soft point map's functional map
    soft_yx = F.soft_fmap(fx, fy, y["evecs"], x["evecs"], x["mass"])
    loss = (losses.orthogonality_loss(C_xy) + losses.orthogonality_loss(C_yx) + losses.bijectivity_loss(C_xy, C_yx)
            + losses.coupling_loss(C_xy, soft_xy) + losses.coupling_loss(C_yx, soft_yx))
    return loss, C_xy


def mean_error(net, sides, shapes):
    """Mean geodesic error (x100) on consecutive pairs; the bodies share vertices: identity ground truth."""
    errs = []
    with torch.no_grad():
        for i in range(len(sides) - 1):
            C_xy = loss_and_map(net, sides[i], sides[i + 1])[1][0]
            p2p_yx = fmap_to_pointmap(C_xy, sides[i]["evecs"][0], sides[i + 1]["evecs"][0]).numpy()
            ids = np.arange(len(p2p_yx))
            errs.append(100 * tfm.geodesic_error(shapes[i], p2p_yx, ids, ids).mean())
    return float(np.mean(errs))


def main(steps: int = 300, seed: int = 0) -> tuple[float, float]:
    torch.manual_seed(seed)
    bodies = shape_family(14, seed=seed, resolution=1)  # 730 vertices each: seconds a hundred steps
    sides = [side(s) for s in bodies]
    net = PointNet()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    before = mean_error(net, sides[10:], bodies[10:])
    rng = np.random.default_rng(seed)
    for step in range(steps):
        i, j = rng.choice(10, 2, replace=False)  # bodies 0-9 train, 10-13 are held out
        loss = loss_and_map(net, sides[i], sides[j])[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            print(f"step {step:4d}  unsupervised loss {loss.item():8.3f}", flush=True)
    after = mean_error(net, sides[10:], bodies[10:])
    print(f"held-out bodies, mean geodesic error x100: {before:.2f} untrained -> {after:.2f} after {steps} steps")
    return before, after


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
