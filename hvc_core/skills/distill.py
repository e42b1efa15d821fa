"""Expert initialisation of the switching controller: DAgger distillation of single-clip skills.

The switching policy must do what the four single-clip skills already do, plus cross the
seams between them. Before its RL, it can be initialised by DAgger (Ross, Gordon & Bagnell,
2011) from those skills: roll the switching env, label every visited state with the action
of the expert for the behaviour the 1-of-k input names (the expert sees the same
proprioception and clip time, without the 1-of-k part), and regress the student onto the
aggregated labels. The first iteration lets the experts drive (with the policy noise σ);
later ones let the student drive, so the labels cover the states the student reaches.
Optional: `DistillConfig.experts` empty means the controller starts from pre-training only.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from hvc_core.skills.networks import GaussianPolicy


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    experts: str = ""  # "zoo" (the shipped skills) or a folder of <behaviour>.pt; empty: off
    iterations: int = 6
    steps_per_iteration: int = 10_000  # env steps collected per iteration
    updates_per_iteration: int = 2_000  # minibatch regression steps on the aggregate
    batch_size: int = 256


def expert_paths(spec: str, behaviours: list[str]) -> dict[str, Path]:
    """The checkpoint of each behaviour's expert: the shipped zoo or `<folder>/<behaviour>.pt`."""
    from hvc_core.skills.zoo import ZOO_DIR
    folder = ZOO_DIR if spec == "zoo" else Path(spec)
    paths = {b: folder / f"{b}.pt" for b in behaviours}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"distill.experts={spec!r}: no expert checkpoint {', '.join(missing)} "
                                f"(expected one <behaviour>.pt per behaviour {behaviours})")
    return paths


class ExpertMixture:
    """Labels a switching-env observation with the mean action of the active behaviour's expert."""

    def __init__(self, experts: dict[str, GaussianPolicy], behaviours: list[str]):
        self.experts = [experts[b] for b in behaviours]
        self.k = len(behaviours)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        b = int(np.argmax(obs[-self.k:]))
        with torch.no_grad():
            return self.experts[b](torch.as_tensor(obs[:-self.k], dtype=torch.float32)).numpy()


def dagger(student: GaussianPolicy, label, env, cfg: DistillConfig, fit, seed: int = 0,
           on_iteration=None) -> list[dict]:
    """Run `cfg.iterations` DAgger iterations; `label(obs)` gives the expert action and
    `fit(obs, act, updates, batch_size)` regresses the student. Returns per-iteration stats:
    who drove, states collected, the fraction of the episode budget the driver tracked, and
    the regression loss; `on_iteration(history)` is called after each (progress, partial files)."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    obs_all, act_all, history = [], [], []
    for it in range(cfg.iterations):
        experts_drive = it == 0
        fracs, n = [], 0
        while n < cfg.steps_per_iteration:
            obs = env.reset(start_frame=int(rng.choice(env.start_frames)))
            budget, steps = env.episode_budget, 0
            while True:
                a_expert = label(obs)
                obs_all.append(obs)
                act_all.append(a_expert)
                if experts_drive:
                    a = a_expert + student.sigma * rng.standard_normal(a_expert.shape)
                else:
                    with torch.no_grad():
                        a = student.sample(torch.as_tensor(obs), generator=gen).numpy()
                res = env.step(a.astype(np.float32))
                obs, steps, n = res.observation, steps + 1, n + 1
                if res.done:
                    break
            fracs.append(min(1.0, steps / max(budget, 1)))
        loss = fit(np.asarray(obs_all, np.float32), np.asarray(act_all, np.float32),
                   cfg.updates_per_iteration, cfg.batch_size)
        history.append({"iteration": it, "driver": "experts" if experts_drive else "student",
                        "states": len(obs_all), "fraction_tracked": float(np.mean(fracs)), "loss": loss})
        if on_iteration is not None:
            on_iteration(history)
    return history
