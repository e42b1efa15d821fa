"""Handover starts: training a skill on the states other skills hand it (not the paper's method).

A control fragment switches cold: the next fragment's policy takes over the walker in
whatever state the last one left it, at the fragment's own clip time. A skill trained only
from its own reference states falls after such a switch about half the time (`hvc analyse
switches`). With handover starts, a share of the training episodes begins the same way:
another zoo skill (the donor) tracks its own clip from a random time for a random number of
control steps, and this skill takes over from the state it reaches, its reference laid out
from the walker's root position and heading (`TrackingEnv.reset_into`). Held-out evaluation
keeps the plain reference starts, so its figures compare with every other skill's.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class HandoverConfig:
    skills: tuple[str, ...] = ()  # donor zoo skills (names, or checkpoint paths); empty: off
    fraction: float = 0.5  # share of training episodes that start as a handover
    min_steps: int = 3  # control steps the donor drives before it hands over: uniform in
    max_steps: int = 45  # [min_steps, max_steps]


def check_handover(cfg: HandoverConfig) -> None:
    """Bad values and donors that are not single-clip skills are refused naming the field
    or the skill (before a run folder is made)."""
    from hvc_core.runs.checkpoint import load_checkpoint
    if not 0.0 <= cfg.fraction <= 1.0:
        raise ValueError(f"handover.fraction must be in [0, 1], got {cfg.fraction}")
    if not 1 <= cfg.min_steps <= cfg.max_steps:
        raise ValueError(f"handover steps must satisfy 1 <= min_steps <= max_steps, got {cfg.min_steps}, {cfg.max_steps}")
    for name in cfg.skills:
        controller = load_checkpoint(_donor_path(name))["config"].get("controller", "clip")
        if controller != "clip":
            raise ValueError(f"handover skill {name!r}: a {controller} controller; donors are single-clip skills")


def _donor_path(name: str):
    from pathlib import Path
    from hvc_core.skills.zoo import ZOO_DIR
    p = Path(name)
    if p.suffix == ".pt" or p.exists():
        return p
    path = ZOO_DIR / f"{name}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"handover skill {name!r}: no zoo file {path.name} in the shipped zoo")
    return path


class HandoverStarts:
    """Draws walker states from donor skills driving their own clips with their mean action."""

    def __init__(self, cfg: HandoverConfig, seed: int = 0):
        from hvc_core.skills.networks import NumpyPolicyMean
        from hvc_core.skills.build import load_policy, make_env
        check_handover(cfg)
        self.cfg = cfg
        self.fraction = cfg.fraction
        self.donors = []
        for i, name in enumerate(cfg.skills):
            policy, donor_cfg = load_policy(_donor_path(name))
            env = make_env({**donor_cfg, "handover": {}}, split="all", seed=seed + 7919 * (i + 1))
            self.donors.append((name, env, NumpyPolicyMean(policy)))
        if not self.donors:
            raise ValueError("handover.skills is empty: name at least one donor skill")
        self.drawn = 0
        self.fallen = 0  # donor runs that fell before handing over (the episode then starts plainly)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
        """(qpos, qvel) after a random donor ran a random number of steps, or None if it fell."""
        _, env, act = self.donors[int(rng.integers(len(self.donors)))]
        obs = env.reset(start_frame=int(rng.choice(env.start_frames)))
        self.drawn += 1
        for _ in range(int(rng.integers(self.cfg.min_steps, self.cfg.max_steps + 1))):
            res = env.step(act(obs))
            if res.terminated:
                self.fallen += 1
                return None
            obs = res.observation
            if res.done:  # clip end: hand over where it ended
                break
        d = env.sim.data
        return d.qpos.copy(), d.qvel.copy()
