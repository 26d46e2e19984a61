"""DiffusionNet (Sharp, Attaiki, Crane, Ovsjanikov, "DiffusionNet: Discretization Agnostic Learning
on Surfaces", ACM TOG 2022): per-vertex features from learned heat diffusion, tangent-gradient
features and per-vertex MLPs.

Shapes throughout: ``B`` batch, ``n`` vertices, ``k`` eigenpairs, ``C`` channels. Every module
takes batched tensors ``x`` ``[B, n, C]``, ``mass`` ``[B, n]``, ``evals`` ``[B, k]``, ``evecs``
``[B, n, k]``; :class:`DiffusionNet` also accepts unbatched ones (``[n, C]``, ``[n]``, ``[k]``,
``[n, k]``). The gradient operators ``gradX``/``gradY`` are torch sparse ``[n, n]`` matrices (CSR is
fastest on CPU; COO and dense also work), either one matrix shared by the whole batch or a list of
``B`` of them. Operators come from :meth:`torchfmap.PreparedShape.diffusion_operators`; nothing here
computes or reads them.
"""
from __future__ import annotations

import warnings
from typing import Callable, Sequence, Union

import torch
import torch.utils.weak
from torch import nn

__all__ = [
    "spectral_diffusion",
    "LearnedTimeDiffusion",
    "SpatialGradientFeatures",
    "MiniMLP",
    "DiffusionNetBlock",
    "DiffusionNet",
]

GradOp = Union[torch.Tensor, Sequence[torch.Tensor]]


def spectral_diffusion(
    x: torch.Tensor,
    evals: torch.Tensor,
    evecs: torch.Tensor,
    mass: torch.Tensor,
    t: torch.Tensor,
    evecs_t_mass: torch.Tensor | None = None,
) -> torch.Tensor:
    """Heat diffusion of each channel for its own time, in the truncated eigenbasis.

    ``Φ (exp(−λ t) ⊙ Φᵀ M x)``: ``x`` ``[B, n, C]``, ``evals`` ``[B, k]``, ``evecs`` ``[B, n, k]``,
    ``mass`` ``[B, n]``, ``t`` ``[C]`` (units area, like ``1/λ``) → ``[B, n, C]``; or the same
    without the batch dimension. ``evecs_t_mass``, if given, is ``Φᵀ M`` ``[B, k, n]`` precomputed
    (shared by the blocks of a network).
    """
    if evecs_t_mass is None:
        coefs = evecs.transpose(-1, -2) @ (mass.unsqueeze(-1) * x)  # [B, k, C]
    else:
        coefs = evecs_t_mass @ x
    decay = torch.exp(-evals.unsqueeze(-1) * t)  # [B, k, C]
    return evecs @ (decay * coefs)


class LearnedTimeDiffusion(nn.Module):
    """Diffuses each of ``channels`` features for a learned time ``t_c ≥ 0``.

    The times start at 0 (identity) and are kept non-negative by projection: at each forward they
    are clamped in place to ``min_time``, so a time pushed below zero by an optimiser step keeps a
    non-zero gradient (a functional clamp would freeze it).
    """

    def __init__(self, channels: int, min_time: float = 1e-8, init_time: float = 0.0) -> None:
        super().__init__()
        self.channels = channels
        self.min_time = min_time
        self.diffusion_time = nn.Parameter(torch.full((channels,), float(init_time)))

    def forward(self, x: torch.Tensor, evals: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor, evecs_t_mass: torch.Tensor | None = None) -> torch.Tensor:
        """``x`` ``[B, n, C]`` (or ``[n, C]``) → diffused, same shape (see :func:`spectral_diffusion`)."""
        if x.shape[-1] != self.channels:
            raise ValueError(f"expected {self.channels} channels, got {x.shape[-1]}")
        with torch.no_grad():
            self.diffusion_time.clamp_(min=self.min_time)
        return spectral_diffusion(x, evals, evecs, mass, self.diffusion_time, evecs_t_mass)


class SpatialGradientFeatures(nn.Module):
    """Rotation-invariant features from tangent gradients (DiffusionNet's "gradient features").

    Treating each channel's gradient as a complex number ``g = gx + i·gy`` (in the vertex's
    tangent frame), learns a complex linear map ``A = A_re + i·A_im`` across channels and returns
    ``tanh(Re(conj(g) ⊙ A g))`` — the inner product of each gradient with a learned combination of
    all gradients. Complex-linear maps commute with rotations of the tangent frame, so the result
    does not depend on the (arbitrary) choice of ``basisX``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.A_re = nn.Linear(channels, channels, bias=False)
        self.A_im = nn.Linear(channels, channels, bias=False)

    def forward(self, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
        """``gx``, ``gy`` ``[..., C]`` gradient components → ``[..., C]`` features in ``(−1, 1)``."""
        C = self.channels
        re, im = self.A_re.weight.T, self.A_im.weight.T
        # [b_re, b_im] = [gx, gy] @ [[A_reᵀ, A_imᵀ], [−A_imᵀ, A_reᵀ]]: one GEMM instead of four.
        W = torch.cat([torch.cat([re, im], 1), torch.cat([-im, re], 1)], 0)  # [2C, 2C]
        g = torch.cat([gx, gy], -1)  # [..., 2C]
        b_re, b_im = (g @ W).split(C, dim=-1)  # split: its backward is one cat, not two zero-filled slices
        return torch.tanh(torch.addcmul(gx * b_re, gy, b_im))  # gx·b_re + gy·b_im


class _Dropout(nn.Dropout):
    """:class:`torch.nn.Dropout` with a mask from ``rand_like`` (≈3× faster than ``bernoulli_`` on CPU)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.p >= 1.0:
            return torch.zeros_like(x)
        mask = torch.rand_like(x).ge_(self.p).mul_(1.0 / (1.0 - self.p))  # 0 or 1/(1-p), in place
        return x * mask


class MiniMLP(nn.Sequential):
    """Per-vertex MLP ``layer_sizes[0] → … → layer_sizes[-1]`` with ``activation`` between layers and
    dropout (``p = 0.5``) before every linear layer but the first."""

    def __init__(self, layer_sizes: Sequence[int], dropout: bool = False, activation: type[nn.Module] = nn.ReLU, p: float = 0.5) -> None:
        layers: list[nn.Module] = []
        for i in range(len(layer_sizes) - 1):
            if dropout and i > 0:
                layers.append(_Dropout(p))
            layers.append(nn.Linear(layer_sizes[i], layer_sizes[i + 1]))
            if i + 2 < len(layer_sizes):
                layers.append(activation())
        super().__init__(*layers)


class _CSRMatmul(torch.autograd.Function):
    """``A @ x`` for a constant sparse CSR ``A`` whose transpose ``At`` (CSR) is supplied, so the
    backward is one CSR product instead of a transpose-and-sort per call."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, A: torch.Tensor, At: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.At = At
        return A @ x

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        return ctx.At @ grad, None, None


# CSR transposes of the operators seen, kept while the operator tensor lives: an operator reused
# across steps (e.g. held by a dataset) is transposed once, not at every forward.
_TRANSPOSES = torch.utils.weak.WeakIdKeyDictionary()


def _csr_transpose(A: torch.Tensor) -> torch.Tensor:
    At = _TRANSPOSES.get(A)
    if At is None:
        At = A.t().to_sparse_csr()
        _TRANSPOSES[A] = At
    return At


class _PreparedOp:
    """A sparse CSR operator with its CSR transpose, for a backward that is one CSR product (the
    operator is a constant: no gradient flows to its values)."""

    __slots__ = ("A", "At")

    def __init__(self, A: torch.Tensor) -> None:
        self.A = A
        self.At = _csr_transpose(A)

    def __matmul__(self, x: torch.Tensor) -> torch.Tensor:
        return _CSRMatmul.apply(x, self.A, self.At)


def _prepare(G):
    """Wrap CSR operators (or lists of them) as :class:`_PreparedOp` when gradients are needed."""
    if G is None or not torch.is_grad_enabled():
        return G
    if isinstance(G, (list, tuple)):
        return [_prepare(g) for g in G]
    if isinstance(G, torch.Tensor) and G.layout == torch.sparse_csr and G.dim() == 2:
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            return _PreparedOp(G)
    return G


def _autocast_on(device_type: str) -> bool:
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4
        return torch.is_autocast_cpu_enabled() if device_type == "cpu" else torch.is_autocast_enabled()


def _apply_sparse(G, x: torch.Tensor) -> torch.Tensor:
    """``G @ x`` per batch element: ``G`` one ``[n, n]`` operator (sparse, dense or prepared) for
    all ``B``, a list of ``B`` of them, or a dense ``[B, n, n]``; ``x`` ``[B, n, C]`` → ``[B, n, C]``
    (or ``[n, C]`` → ``[n, C]``)."""
    g0 = G[0] if isinstance(G, (list, tuple)) else G
    op_dtype = g0.A.dtype if isinstance(g0, _PreparedOp) else g0.dtype
    if x.dtype != op_dtype or _autocast_on(x.device.type):
        # Sparse products have no reduced-precision kernels: run them in the operator's dtype.
        with torch.autocast(x.device.type, enabled=False):
            return _apply_sparse_impl(G, x.to(op_dtype))
    return _apply_sparse_impl(G, x)


def _apply_sparse_impl(G, x: torch.Tensor) -> torch.Tensor:
    if x.dim() == 2:  # one shape
        return (G[0] if isinstance(G, (list, tuple)) else G) @ x
    if isinstance(G, (list, tuple)):
        if len(G) != x.shape[0]:
            raise ValueError(f"{len(G)} gradient operators for a batch of {x.shape[0]}")
        return torch.stack([g @ xb for g, xb in zip(G, x)])
    if isinstance(G, torch.Tensor) and G.dim() == 3:
        if G.layout != torch.strided:
            return torch.stack([G[b] @ x[b] for b in range(x.shape[0])])
        return G @ x
    B, n, C = x.shape
    if B == 1:
        return (G @ x[0]).unsqueeze(0)
    # One operator for the whole batch: a single sparse product on [n, B·C].
    return (G @ x.transpose(0, 1).reshape(n, B * C)).reshape(n, B, C).transpose(0, 1)


class DiffusionNetBlock(nn.Module):
    """Diffusion → (gradient features) → MLP on ``[x, diffused x, gradient features]``, plus ``x``."""

    def __init__(self, width: int, mlp_hidden_dims: Sequence[int], dropout: bool = True, with_gradient_features: bool = True) -> None:
        super().__init__()
        self.width = width
        self.with_gradient_features = with_gradient_features
        self.diffusion = LearnedTimeDiffusion(width)
        n_in = 3 * width if with_gradient_features else 2 * width
        if with_gradient_features:
            self.gradient_features = SpatialGradientFeatures(width)
        self.mlp = MiniMLP([n_in, *mlp_hidden_dims, width], dropout=dropout)

    def forward(
        self,
        x: torch.Tensor,
        mass: torch.Tensor,
        evals: torch.Tensor,
        evecs: torch.Tensor,
        gradX: GradOp,
        gradY: GradOp,
        evecs_t_mass: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x`` ``[B, n, width]`` (or ``[n, width]`` with unbatched operators) → same shape."""
        x_diffuse = self.diffusion(x, evals, evecs, mass, evecs_t_mass)
        if self.with_gradient_features:
            gx = _apply_sparse(gradX, x_diffuse)
            gy = _apply_sparse(gradY, x_diffuse)
            feats = torch.cat([x, x_diffuse, self.gradient_features(gx, gy)], -1)
        else:
            feats = torch.cat([x, x_diffuse], -1)
        return self.mlp(feats) + x


class DiffusionNet(nn.Module):
    """DiffusionNet: ``in_channels`` per-vertex features → ``out_channels``.

    Linear lift to ``width`` channels, ``n_blocks`` :class:`DiffusionNetBlock` (each with an MLP of
    two hidden layers of ``width``), linear projection to ``out_channels``, then
    ``last_activation`` if given (e.g. ``torch.nn.functional.log_softmax`` partial, or
    ``torch.tanh``).

    Args:
        in_channels: input features per vertex (3 for xyz, 16+ for HKS/WKS).
        out_channels: output features per vertex.
        width: channels inside the blocks.
        n_blocks: number of blocks.
        dropout: dropout (``p = 0.5``) inside the block MLPs during training.
        last_activation: callable applied to the output, or ``None``.
        with_gradient_features: use :class:`SpatialGradientFeatures` (needs ``gradX``/``gradY``).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        width: int = 128,
        n_blocks: int = 4,
        dropout: bool = True,
        last_activation: Callable[[torch.Tensor], torch.Tensor] | None = None,
        with_gradient_features: bool = True,
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.width = width
        self.n_blocks = n_blocks
        self.last_activation = last_activation
        self.with_gradient_features = with_gradient_features
        self.first_lin = nn.Linear(in_channels, width)
        self.blocks = nn.ModuleList(
            DiffusionNetBlock(width, [width, width], dropout=dropout, with_gradient_features=with_gradient_features) for _ in range(n_blocks)
        )
        self.last_lin = nn.Linear(width, out_channels)

    def forward(
        self,
        x: torch.Tensor,
        mass: torch.Tensor,
        evals: torch.Tensor,
        evecs: torch.Tensor,
        gradX: GradOp | None = None,
        gradY: GradOp | None = None,
    ) -> torch.Tensor:
        """Per-vertex features.

        Args:
            x: ``[B, n, in_channels]`` or ``[n, in_channels]``.
            mass: ``[B, n]`` / ``[n]`` lumped vertex areas.
            evals: ``[B, k]`` / ``[k]``.
            evecs: ``[B, n, k]`` / ``[n, k]`` (mass-orthonormal).
            gradX, gradY: sparse ``[n, n]`` (shared by the batch) or a list of ``B``; may be
                ``None`` when ``with_gradient_features=False``.

        Returns:
            ``[B, n, out_channels]`` (``[n, out_channels]`` for unbatched input).
        """
        if x.dim() not in (2, 3) or x.shape[-1] != self.in_channels:
            raise ValueError(f"DiffusionNet expects x of shape [B, n, {self.in_channels}] or [n, {self.in_channels}], got {list(x.shape)}")
        batched = x.dim() == 3
        if not batched:
            x, mass, evals, evecs = x.unsqueeze(0), mass.unsqueeze(0), evals.unsqueeze(0), evecs.unsqueeze(0)
        if evecs.shape[-2] != x.shape[-2] or mass.shape[-1] != x.shape[-2]:
            raise ValueError(f"features have {x.shape[-2]} vertices but evecs {list(evecs.shape)} and mass {list(mass.shape)}")
        if self.with_gradient_features and (gradX is None or gradY is None):
            raise ValueError("gradX and gradY are required when with_gradient_features=True")
        single = x.shape[0] == 1
        if single:  # one shape: run on 2D tensors (plain GEMMs, no batched-matmul copies)
            x, mass, evals, evecs = x[0], mass[0], evals[0], evecs[0]
            if isinstance(gradX, (list, tuple)):
                gradX, gradY = gradX[0], gradY[0]
        gradX, gradY = _prepare(gradX), _prepare(gradY)
        evecs_t_mass = (evecs * mass.unsqueeze(-1)).transpose(-1, -2)  # Φᵀ M, once for all blocks
        h = self.first_lin(x)
        for block in self.blocks:
            h = block(h, mass, evals, evecs, gradX, gradY, evecs_t_mass)
        out = self.last_lin(h)
        if self.last_activation is not None:
            out = self.last_activation(out)
        return out.unsqueeze(0) if single and batched else out
