"""Uncertainty scores of the sample-based baselines: predictive entropy (APE/FPE) and NMaP (Sec. IV-C)."""

from __future__ import annotations

import torch




SIGMA0 = 0.1  # m, entropy floor of gaussian_entropy


def gaussian_entropy(pos: torch.Tensor, weights: torch.Tensor | None = None, sigma0: float = SIGMA0) -> torch.Tensor:
    """Per-step predictive entropy of S sample trajectories (nats).

    At each step t a 2-D Gaussian is fitted to the S (weighted) positions:
    mean mu_t = sum_s w_s p_st, covariance Sigma_t = sum_s w_s (p_st - mu_t)(p_st - mu_t)^T
    (weights sum to 1; uniform when ``weights`` is None). The entropy used is

        H_t = 0.5 * log det(I + Sigma_t / sigma0^2),

    the entropy of N(mu_t, Sigma_t + sigma0^2 I) minus that of N(0, sigma0^2 I)
    (sigma0 = 0.1 m): 0 when all samples coincide, growing with their spread.
    APE = mean_t H_t, FPE = H_{T_f}.

    Args:
        pos: (N, S, T, 2) positions (m).
        weights: (N, S) non-negative, or None.

    Returns: (N, T) float64.
    """
    p = pos.double()
    N, S = p.shape[:2]
    w = (torch.full((N, S), 1.0 / S, dtype=p.dtype, device=p.device) if weights is None
         else weights.double() / weights.double().sum(1, keepdim=True))
    w = w[:, :, None, None]
    mu = (w * p).sum(1, keepdim=True)
    d = p - mu
    a = (w[..., 0] * d[..., 0] ** 2).sum(1) / sigma0**2
    c = (w[..., 0] * d[..., 1] ** 2).sum(1) / sigma0**2
    b = (w[..., 0] * d[..., 0] * d[..., 1]).sum(1) / sigma0**2
    det = (1 + a) * (1 + c) - b**2
    return 0.5 * torch.log(det.clamp(min=1.0))


def nmap(logits: torch.Tensor) -> torch.Tensor:
    """(N, K) logits -> (N,) negative maximum softmax probability, in [-1, -1/K]."""
    return -torch.softmax(logits.double(), dim=1).max(1).values
