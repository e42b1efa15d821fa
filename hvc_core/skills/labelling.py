"""Labelling states for refinement: the expert (`OneStepSearch`, a one-step search over the
action from a copied simulator state), and the actors that drive the policy and label every
state it visits with the expert (`Labeller`, in process or as Ray actors in a `LabellerPool`)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.optimize import minimize

from hvc_core.skills.networks import GaussianPolicy

if TYPE_CHECKING:
    from hvc_core.skills.refine import RefineConfig


class OneStepSearch:
    """The expert: from the env's current state, the action (in [−1, 1]) that maximises the
    tracking reward of the next control step (or its heading-aligned or heading-increment
    version, `objective`), searched from the policy's mean action; the policy's action when no
    better one is found. With `horizon` H > 1 a candidate is scored by the objective averaged
    over H steps, the policy's mean action driving after the candidate. Counts the simulated
    steps it spends."""

    def __init__(self, env, policy: GaussianPolicy, cfg: RefineConfig):
        self.env, self.policy, self.cfg = env, policy, cfg
        self.sim_steps = 0
        self.last_gain = 0.0  # score of the searched action minus the policy's, last call
        self._turn = None  # the heading offset before the step searched over (heading_increment)

    def _score(self, env, res) -> float:
        if self.cfg.objective == "reward":
            return res.reward
        return env.heading_aligned_reward(self._turn)

    def _reward(self, action: np.ndarray) -> float:
        scores, a = [], action.astype(np.float32)
        with self.env.peeking() as env:
            for h in range(self.cfg.horizon):
                if h:  # after the candidate, the policy drives
                    with torch.no_grad():
                        a = self.policy(torch.as_tensor(res.observation)).numpy()
                res = env.step(a)
                self.sim_steps += 1
                scores.append(self._score(env, res))
                if res.done:
                    break
        score = float(np.mean(scores))
        return score if not res.terminated else score - 1.0  # a fall is never "better"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self._turn = self.env.heading_offset() if self.cfg.objective == "heading_increment" else None
        with torch.no_grad():
            a0 = self.policy(torch.as_tensor(obs)).numpy().astype(np.float64)
        r0 = self._reward(a0)
        res = minimize(lambda a: -self._reward(a), a0, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * len(a0),
                       options={"maxiter": self.cfg.search_iterations, "eps": self.cfg.fd_step})
        better = -res.fun > r0
        self.last_gain = float(-res.fun - r0) if better else 0.0
        return (res.x if better else a0).astype(np.float32)


class SearchDriver:
    """The search as a policy for `evaluate`: what the expert scores when it drives itself."""

    def __init__(self, search: OneStepSearch):
        self.search = search

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.search(obs.numpy()))


def collect(policy: GaussianPolicy, env, expert: OneStepSearch, steps: int, noise: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """One DAgger iteration's data: the policy drives for `steps` env steps (whole episodes,
    the last one cut at the budget), every visited state labelled by the search. Also the
    driver's fraction tracked and reward, and the labels' mean one-step reward gain."""
    obs_list, act_list, fracs, rewards, gains = [], [], [], [], []
    n = 0
    while n < steps:
        obs = env.reset(start_frame=int(rng.choice(env.start_frames)))
        budget, k = env.episode_budget, 0
        while n < steps:
            obs_list.append(obs)
            act_list.append(expert(obs))
            gains.append(expert.last_gain)
            with torch.no_grad():
                a = policy(torch.as_tensor(obs)).numpy()
            res = env.step(a + noise * rng.standard_normal(a.shape).astype(np.float32))
            obs, n, k = res.observation, n + 1, k + 1
            rewards.append(res.reward)
            if res.done:
                break
        fracs.append(min(1.0, k / max(budget, 1)))
    stats = {"driver_fraction_tracked": float(np.mean(fracs)), "driver_reward": float(np.mean(rewards)),
             "label_reward_gain": float(np.mean(gains))}
    return np.asarray(obs_list, np.float32), np.asarray(act_list, np.float32), stats


class Labeller:
    """A refinement actor: its own env (seeded by its index), a copy of the policy and the
    one-step search over it. `collect` loads the learner's parameters, drives and labels."""

    def __init__(self, skill_cfg: dict, obs_size: int, action_size: int, cfg: RefineConfig, index: int):
        from hvc_core.skills.build import make_env, make_policy
        torch.set_num_threads(1)
        self.cfg, self.index = cfg, index
        self.env = make_env(skill_cfg, "train", seed=cfg.seed + 3 + 1000 * index)
        self.policy = make_policy(skill_cfg, obs_size, action_size)
        self.policy.requires_grad_(False)
        self.expert = OneStepSearch(self.env, self.policy, cfg)

    def collect(self, params: dict, steps: int, iteration: int) -> dict:
        """`steps` labelled states of DAgger iteration `iteration` (its noise seeded by both)."""
        self.policy.load_state_dict(params)
        seed = [self.cfg.seed, iteration] if self.index == 0 else [self.cfg.seed, iteration, self.index]
        sims = self.expert.sim_steps
        obs, act, stats = collect(self.policy, self.env, self.expert, steps, self.cfg.driver_noise,
                                  np.random.default_rng(seed))
        return {"obs": obs, "act": act, "stats": stats, "search_env_steps": self.expert.sim_steps - sims}


def split_steps(steps: int, actors: int) -> list[int]:
    """The iteration's env steps shared out over the labellers, the first ones taking the remainder."""
    return [steps // actors + (i < steps % actors) for i in range(actors)]


class LabellerPool:
    """`actors` labellers, in process (`serial`; by default when there is one) or as Ray
    actors; `label` hands each its share of an iteration and returns their states in labeller
    order, so a seeded refinement labels the same states on either engine."""

    def __init__(self, skill_cfg: dict, obs_size: int, action_size: int, cfg: RefineConfig,
                 serial: bool | None = None, ray_address: str | None = None):
        args = (skill_cfg, obs_size, action_size, cfg)
        self.ray = None
        if serial or (serial is None and cfg.actors == 1):
            self.labellers = [Labeller(*args, i) for i in range(cfg.actors)]
        else:
            from hvc_core.training.system import init_ray
            self.ray = init_ray(ray_address)
            remote = self.ray.remote(num_cpus=1)(Labeller)
            self.labellers = [remote.remote(*args, i) for i in range(cfg.actors)]

    def label(self, params: dict, steps: int, iteration: int) -> dict:
        """Drive and label `steps` states in all; their stats are per-state means over labellers."""
        busy = [(lab, n) for lab, n in zip(self.labellers, split_steps(steps, len(self.labellers))) if n > 0]
        if self.ray is None:
            parts = [lab.collect(params, n, iteration) for lab, n in busy]
        else:
            ref = self.ray.put(params)
            parts = self.ray.get([lab.collect.remote(ref, n, iteration) for lab, n in busy])
        weights = np.asarray([len(p["obs"]) for p in parts], np.float64)
        stats = {k: float(np.average([p["stats"][k] for p in parts], weights=weights)) for k in parts[0]["stats"]}
        return {"obs": np.concatenate([p["obs"] for p in parts]), "act": np.concatenate([p["act"] for p in parts]),
                "stats": stats, "search_env_steps": int(sum(p["search_env_steps"] for p in parts))}

    def close(self) -> None:
        if self.ray is not None:
            for lab in self.labellers:
                self.ray.kill(lab)
