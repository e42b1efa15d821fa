"""Losses shared by the actor-critic learners."""
from __future__ import annotations

import math

import torch


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, sigma: float) -> torch.Tensor:
    """log N(x; mean, σ²I) for a scalar σ, summed over the last axis."""
    d = x.shape[-1]
    return -0.5 * ((x - mean) ** 2).sum(-1) / sigma ** 2 - d * (math.log(sigma) + 0.5 * math.log(2 * math.pi))


def kl_fixed_sigma(mean_p: torch.Tensor, mean_q: torch.Tensor, sigma: float) -> torch.Tensor:
    """KL[N(μ_p, σ²I) ‖ N(μ_q, σ²I)] = ‖μ_p − μ_q‖² / (2σ²)."""
    return ((mean_p - mean_q) ** 2).sum(-1) / (2.0 * sigma ** 2)


def svg0_actor_loss(q_fn, obs: torch.Tensor, mean: torch.Tensor, target_mean: torch.Tensor, sigma: float,
                    eta: float, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Negative of eq. 3: −E_{a~π}[Q(s, a)] + η·KL[π ‖ π_target], reparameterised.

    a = μ_θ(s) + σ·ε, so ∂Q/∂θ flows through the action (SVG(0)); `noise` fixes ε (tests).
    """
    if noise is None:
        noise = torch.randn_like(mean)
    action = mean + sigma * noise
    q = q_fn(obs, action)
    kl = kl_fixed_sigma(mean, target_mean.detach(), sigma)
    loss = (-q + eta * kl).mean()
    return loss, {"actor_q": q.mean().item(), "kl": kl.mean().item()}
