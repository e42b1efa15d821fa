"""An actor: one environment and a policy copy. It writes fixed-length trajectories (padded
with a mask at episode ends) and pulls parameters from the variable source every
`pull_every` trajectories."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from hvc_core.rl.losses import gaussian_log_prob


class VariableSource:
    """Latest policy parameters with a version number (a Ray actor in distributed mode)."""

    def __init__(self):
        self.version, self.params = -1, None

    def set(self, version: int, params: dict) -> None:
        self.version, self.params = version, params

    def get(self, have_version: int = -2):
        """(version, params), or (version, None) if the caller is already current."""
        return (self.version, None) if have_version == self.version else (self.version, self.params)


class Actor:
    def __init__(self, env_fn: Callable, env_args: tuple, policy_fn: Callable, unroll: int, seed: int,
                 source, pull_every: int = 10, gamma: float = 0.95):
        torch.set_num_threads(1)
        self.env = env_fn(*env_args, seed=seed)
        self.policy = policy_fn(self.env.observation_size, self.env.action_size)
        self.policy.requires_grad_(False)
        self.unroll, self.gamma, self.pull_every = unroll, gamma, pull_every
        self.source = source
        self.version = -1
        self.generator = torch.Generator().manual_seed(seed)
        self.obs = self.env.reset()
        self._episode = self._new_episode()
        self.trajectories = 0
        self.pulls = 0

    def _new_episode(self):
        return {"return": 0.0, "length": 0, "budget": self.env.episode_budget, "energies": {}}

    def pull(self) -> None:
        version, params = self.source.get(self.version)
        if params is not None:
            self.policy.load_state_dict(params)
            self.version = version
            self.pulls += 1

    def close(self) -> None:
        """Nothing to release: a tracking env holds no renderer (the pools call it on every actor)."""

    def collect(self, n: int) -> dict:
        """Run until n trajectories are written; returns them with finished-episode stats."""
        t0 = time.perf_counter()
        trajs, episodes, steps = [], [], 0
        T, env = self.unroll, self.env
        for _ in range(n):
            if self.trajectories % self.pull_every == 0:
                self.pull()
            obs = np.zeros((T + 1, env.observation_size), np.float32)
            act = np.zeros((T, env.action_size), np.float32)
            rew, disc, mask, log_mu = (np.zeros(T, np.float32) for _ in range(4))
            obs[0] = self.obs
            for t in range(T):
                with torch.no_grad():
                    o = torch.as_tensor(self.obs)
                    mean = self.policy(o)
                    a = mean + self.policy.sigma * torch.randn(mean.shape, generator=self.generator)
                    log_mu[t] = gaussian_log_prob(a, mean, self.policy.sigma).item()
                res = env.step(a.numpy())
                steps += 1
                act[t], rew[t], mask[t] = a.numpy(), res.reward, 1.0
                disc[t] = 0.0 if res.terminated else self.gamma
                obs[t + 1] = res.observation
                ep = self._episode
                ep["return"] += res.reward
                ep["length"] += 1
                for k, v in res.energies.items():
                    ep["energies"][k] = ep["energies"].get(k, 0.0) + v
                self.obs = res.observation
                if res.done:
                    episodes.append(self._finish(ep))
                    self.obs = env.reset()
                    self._episode = self._new_episode()
                    obs[t + 2:] = obs[t + 1]
                    break
            trajs.append({"obs": obs, "action": act, "reward": rew, "discount": disc, "mask": mask,
                          "log_mu": log_mu})
            self.trajectories += 1
        return {"trajectories": trajs, "episodes": episodes, "env_steps": steps,
                "seconds": time.perf_counter() - t0, "version": self.version, "pulls": self.pulls}

    @staticmethod
    def _finish(ep: dict) -> dict:
        n = max(ep["length"], 1)
        return {"return": ep["return"], "length": ep["length"], "reward_mean": ep["return"] / n,
                "fraction_tracked": min(1.0, ep["length"] / max(ep["budget"], 1)),
                **{f"energy_{k}": v / n for k, v in ep["energies"].items()}}
