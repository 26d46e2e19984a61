"""Spectral point descriptors: heat and wave kernel signatures and their landmark variants.

All take ``evals`` ``[..., k]`` and ``evecs`` ``[..., n, k]`` (any leading batch dimensions) and
return ``[..., n, d]``. Zero eigenvalues (constant modes) are skipped where they would make a
logarithm or a scale undefined.
"""
from __future__ import annotations

import math

import torch

__all__ = ["hks", "wks", "landmark_hks", "landmark_wks", "hks_times", "wks_energies", "spectral_descriptors"]


def _positive(evals: torch.Tensor) -> torch.Tensor:
    # Eigenvalues that are zero up to the solver's accuracy.
    return evals > 1e-8 * evals.abs().amax(-1, keepdim=True)


def hks_times(evals: torch.Tensor, n_times: int) -> torch.Tensor:
    """Log-spaced times ``[..., n_times]`` from ``4 ln 10 / λ_max`` to ``4 ln 10 / λ_1`` (Sun et al. 2009)."""
    pos = _positive(evals)
    lam_min = torch.where(pos, evals, torch.full_like(evals, float("inf"))).amin(-1)
    lam_max = evals.amax(-1)
    c = 4 * math.log(10)
    u = torch.linspace(0, 1, n_times, dtype=evals.dtype, device=evals.device)
    lo, hi = torch.log(c / lam_max), torch.log(c / lam_min)
    return torch.exp(lo[..., None] + (hi - lo)[..., None] * u)


def hks(evals: torch.Tensor, evecs: torch.Tensor, n_times: int = 16, times: torch.Tensor | None = None, scaled: bool = True,
        *, reference_evals: torch.Tensor | None = None) -> torch.Tensor:
    """Heat kernel signature ``Σ_i exp(−λ_i t) φ_i(x)²`` → ``[..., n, n_times]``.

    Args:
        times: ``[..., T]`` times (units area); default :func:`hks_times`.
        scaled: divide by the heat trace ``Σ_i exp(−λ_i t)`` (scale-invariant values).
        reference_evals: ``[..., k_r]`` eigenvalues of another shape at the same scale (e.g. the
            full shape a part is matched to): the default times and the heat trace of ``scaled`` are
            then that shape's, so that the two shapes' signatures are comparable values (a part's
            own trace would grow them by the inverse area fraction).
    """
    ref = evals if reference_evals is None else reference_evals
    if times is None:
        times = hks_times(ref, n_times)
    coefs = torch.exp(-evals[..., None, :] * times[..., :, None])  # [..., T, k]
    out = (evecs**2) @ coefs.transpose(-1, -2)  # [..., n, T]
    if scaled:
        trace = coefs if reference_evals is None else torch.exp(-ref[..., None, :] * times[..., :, None])
        out = out / trace.sum(-1)[..., None, :]
    return out


def wks_energies(evals: torch.Tensor, n_energies: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-energies ``[..., E]`` and bandwidth σ ``[...]`` of the WKS (Aubry et al. 2011)."""
    pos = _positive(evals)
    log_e = torch.log(torch.where(pos, evals, torch.ones_like(evals)))
    e_min = torch.where(pos, log_e, torch.full_like(log_e, float("inf"))).amin(-1)
    e_max = log_e.amax(-1)
    sigma = 7.0 * (e_max - e_min) / n_energies
    u = torch.linspace(0, 1, n_energies, dtype=evals.dtype, device=evals.device)
    lo, hi = e_min + 2 * sigma, e_max - 2 * sigma
    return lo[..., None] + (hi - lo)[..., None] * u, sigma


def _wks_filters(evals: torch.Tensor, n_energies: int, reference_evals: torch.Tensor | None = None) -> torch.Tensor:
    ref = evals if reference_evals is None else reference_evals
    energies, sigma = wks_energies(ref, n_energies)
    pos = _positive(evals)
    if reference_evals is not None:
        # Beyond the reference's spectrum the reference has no eigenvalues: keeping this shape's
        # there would make the top energies disagree between the two.
        pos = pos & (evals <= reference_evals.amax(-1, keepdim=True) * (1 + 1e-12))
    log_e = torch.log(torch.where(pos, evals, torch.ones_like(evals)))
    g = torch.exp(-((energies[..., :, None] - log_e[..., None, :]) ** 2) / (2 * sigma[..., None, None] ** 2))
    return g * pos[..., None, :]  # [..., E, k]


def wks(evals: torch.Tensor, evecs: torch.Tensor, n_energies: int = 100, scaled: bool = True,
        *, reference_evals: torch.Tensor | None = None) -> torch.Tensor:
    """Wave kernel signature → ``[..., n, n_energies]``.

    ``WKS(x, e) = Σ_i φ_i(x)² g_e(λ_i)`` with ``g_e(λ) = exp(−(e − log λ)² / 2σ²)``, energies
    log-spaced over the spectrum and ``σ = 7 δ`` (δ the energy step), normalised by ``Σ_i g_e(λ_i)``.

    ``reference_evals`` ``[..., k_r]``: eigenvalues of another shape at the same scale (the full
    shape a part is matched to). Energies, σ and the normalisation are then that shape's, and this
    shape's eigenvalues above the reference's largest are left out, so that a part and its full
    shape get the same values at corresponding interior points (``Σ_i φ_i(x)² g_e(λ_i)`` is a local
    density of states, independent of the area; a part's own normaliser is smaller by its area fraction).
    """
    g = _wks_filters(evals, n_energies, reference_evals)
    out = (evecs**2) @ g.transpose(-1, -2)
    if scaled:
        norm = g if reference_evals is None else _wks_filters(reference_evals, n_energies, reference_evals)
        out = out / norm.sum(-1).clamp_min(torch.finfo(g.dtype).tiny)[..., None, :]
    return out


def _landmark(evecs: torch.Tensor, coefs: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
    # coefs [..., T, k]; kernel(x, l) = Σ_i c_i φ_i(x) φ_i(l)
    lm = landmarks.to(evecs.device).long()
    phi_l = evecs[..., lm, :]  # [..., L, k]
    out = torch.einsum("...nk,...tk,...lk->...nlt", evecs, coefs, phi_l)
    return out.flatten(-2)  # [..., n, L*T]


def landmark_hks(evals: torch.Tensor, evecs: torch.Tensor, landmarks: torch.Tensor, n_times: int = 8) -> torch.Tensor:
    """Heat kernels centred at ``landmarks`` ``[L]`` (vertex indices) → ``[..., n, L * n_times]``.

    Column ``l * n_times + t`` is ``k_t(x, landmark_l)``, normalised by the heat trace.
    """
    times = hks_times(evals, n_times)
    coefs = torch.exp(-evals[..., None, :] * times[..., :, None])
    coefs = coefs / coefs.sum(-1, keepdim=True)
    return _landmark(evecs, coefs, landmarks)


def landmark_wks(evals: torch.Tensor, evecs: torch.Tensor, landmarks: torch.Tensor, n_energies: int = 16) -> torch.Tensor:
    """Wave kernels centred at ``landmarks`` ``[L]`` → ``[..., n, L * n_energies]``."""
    g = _wks_filters(evals, n_energies)
    g = g / g.sum(-1, keepdim=True).clamp_min(torch.finfo(g.dtype).tiny)
    return _landmark(evecs, g, landmarks)


def spectral_descriptors(basis, kind: str = "wks", n_descr: int = 100, step: int = 5, *, reference=None) -> torch.Tensor:
    """Descriptors ``[n, ⌈n_descr/step⌉]`` of a :class:`~torchfmap.SpectralBasis` (``"wks"``,
    ``"hks"`` or ``"wks+hks"``: every ``step``-th of ``n_descr`` energies or times), each column
    scaled to unit M-norm, in the basis's dtype.

    ``reference``: the :class:`~torchfmap.SpectralBasis` of another shape at the same scale (for a
    part, its full shape): energies, times and normalisations are that shape's, and each column
    is divided by the M-norm of the reference's column instead of its own, so that a part's
    descriptors equal the full shape's at corresponding interior points (see :func:`wks`).
    """
    def columns(b, ref_evals):
        parts = []
        for name in kind.split("+"):
            if name == "wks":
                parts.append(wks(b.evals, b.evecs, n_descr, reference_evals=ref_evals)[:, ::step])
            elif name == "hks":
                parts.append(hks(b.evals, b.evecs, n_descr, reference_evals=ref_evals)[:, ::step])
            else:
                raise ValueError(f"unknown descriptor {name!r} (expected 'wks', 'hks' or 'wks+hks')")
        return torch.cat(parts, 1)

    d = columns(basis, None if reference is None else reference.evals.to(basis.evals))
    if reference is None:
        norm = torch.sqrt((basis.mass[:, None] * d**2).sum(0))
    else:
        r = columns(reference, None).to(d)
        norm = torch.sqrt((reference.mass.to(d)[:, None] * r**2).sum(0))
    return d / norm.clamp_min(torch.finfo(d.dtype).tiny)
