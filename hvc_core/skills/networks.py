"""Policy and critic networks of the low-level skills.

The policy is π(a | s) = N(μ_θ(s), σ²I) with a tanh mean and a *fixed* σ = 0.1 (SPEC §4);
observations are normalised by statistics of the reference states, stored as buffers so a
checkpoint alone rebuilds the policy.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ELU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class ObsNormalizer(nn.Module):
    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def set(self, mean, std) -> None:
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.std.copy_(torch.clamp(torch.as_tensor(std, dtype=torch.float32), min=1e-2))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp((obs - self.mean) / self.std, -10.0, 10.0)


class GaussianPolicy(nn.Module):
    """Deterministic mean μ_θ(s) ∈ [−1, 1]^A; the noise σ is a constant, not a parameter."""

    def __init__(self, obs_size: int, action_size: int, hidden: tuple[int, ...] = (512, 256), sigma: float = 0.1):
        super().__init__()
        self.sigma = sigma
        self.norm = ObsNormalizer(obs_size)
        self.net = mlp([obs_size, *hidden, action_size], nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(obs))

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        mean = self(obs)
        return mean + self.sigma * torch.randn(mean.shape, generator=generator)


class QNetwork(nn.Module):
    """Q(s, a) on normalised observations and actions."""

    def __init__(self, obs_size: int, action_size: int, hidden: tuple[int, ...] = (512, 256)):
        super().__init__()
        self.norm = ObsNormalizer(obs_size)
        self.net = mlp([obs_size + action_size, *hidden, 1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.norm(obs), action], dim=-1)).squeeze(-1)


class NumpyPolicyMean:
    """μ_θ(s) of a `GaussianPolicy` evaluated in NumPy float32 for one observation at a
    time: the high level's low-level controllers call a skill every control step, where
    torch's per-call overhead (~0.17 ms here) would cost more than the matmuls (tested
    equal to the torch forward)."""

    def __init__(self, policy: GaussianPolicy):
        self.mean = policy.norm.mean.detach().numpy().astype(np.float32)
        self.inv_std = (1.0 / policy.norm.std.detach().numpy()).astype(np.float32)
        lin = [m for m in policy.net if isinstance(m, nn.Linear)]
        self.weights = [np.ascontiguousarray(m.weight.detach().numpy().T, dtype=np.float32) for m in lin]
        self.biases = [m.bias.detach().numpy().astype(np.float32) for m in lin]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.clip((np.asarray(obs, np.float32) - self.mean) * self.inv_std, -10.0, 10.0)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if i < last:
                x = np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))  # ELU
        return np.tanh(x)
