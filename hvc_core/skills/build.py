"""A skill from its config: the typed config (and its JSON form), the environment it trains
and is evaluated in, its policy network, and its policy rebuilt from a checkpoint."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from hvc_core.runs.checkpoint import CheckpointError, load_checkpoint
from hvc_core.skills.distill import DistillConfig
from hvc_core.skills.handover import HandoverConfig
from hvc_core.skills.learner import LearnerConfig
from hvc_core.skills.networks import GaussianPolicy
from hvc_core.tracking.env import TrackingConfig, TrackingEnv
from hvc_core.training.system import SystemConfig

CONTROLLERS = ("clip", "steerable", "switching")


@dataclasses.dataclass(frozen=True)
class SkillConfig:
    controller: str = "clip"
    clip: str = ""
    library: str = ""  # empty: the shipped library
    transitions: str = ""  # switching controller: the transition-graph file
    steps: int = 200_000  # env steps to train for
    seed: int = 0
    held_out_every: int = 5  # every k-th start frame is held out for evaluation
    eval_every: int = 20_000
    eval_episodes: int = 10
    checkpoint_every: int = 20_000
    log_every: int = 2_000
    keep_checkpoints: int = 3
    learner: LearnerConfig = LearnerConfig()
    system: SystemConfig = SystemConfig()
    tracking: TrackingConfig = TrackingConfig()
    distill: DistillConfig = DistillConfig()  # switching controller: expert initialisation
    handover: HandoverConfig = HandoverConfig()  # training episodes started from other skills' states
    # A policy checkpoint (shipped skill or run) whose actor starts this run in place of
    # pre-training/distillation; its env steps, episodes, wall time and learner steps carry on.
    init_from: str = ""


def config_to_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> SkillConfig:
    from hvc_core.tracking.reward import RewardConfig
    d = dict(d)
    d["learner"] = LearnerConfig(**{**d.get("learner", {}), "hidden": tuple(d.get("learner", {}).get("hidden", (512, 256)))})
    d["system"] = SystemConfig(**d.get("system", {}))
    tr = dict(d.get("tracking", {}))
    tr["reward"] = RewardConfig(**tr.get("reward", {}))
    d["tracking"] = TrackingConfig(**tr)
    d["distill"] = DistillConfig(**d.get("distill", {}))
    h = dict(d.get("handover") or {})
    d["handover"] = HandoverConfig(**{**h, "skills": tuple(h.get("skills", ()))})
    return SkillConfig(**d)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: dict, b: dict) -> list[str]:
    fa, fb = _flatten(a), _flatten(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


# --- environments --------------------------------------------------------------------------
def _library(cfg_library: str):
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
    return load_library(cfg_library or DEFAULT_LIBRARY)


def make_env(cfg_dict: dict, split: str = "train", seed: int = 0):
    """The training (or held-out evaluation) environment of a skill config (picklable args)."""
    cfg = config_from_dict(cfg_dict)
    lib = _library(cfg_dict.get("library", ""))
    if cfg.controller == "clip":
        if cfg.clip not in lib:
            raise KeyError(f"clip {cfg.clip!r} is not in the library (have: {', '.join(sorted(lib))})")
        env = TrackingEnv(lib[cfg.clip], cfg.tracking, seed=seed)
    else:
        from hvc_core.skills.controllers import make_controller_env
        env = make_controller_env(cfg, lib, seed)
    starts = np.arange(env.num_start_frames)
    held = starts[starts % cfg.held_out_every == cfg.held_out_every // 2]
    if split != "all":
        env.start_frames = held if split == "eval" else np.setdiff1d(starts, held)
    if split == "train" and cfg.handover.skills:
        from hvc_core.skills.handover import HandoverStarts
        env.handover = HandoverStarts(cfg.handover, seed=seed)
    return env


def make_policy(cfg_dict: dict, obs_size: int, action_size: int) -> GaussianPolicy:
    lc = config_from_dict(cfg_dict).learner
    return GaussianPolicy(obs_size, action_size, lc.hidden, lc.sigma)


class _PolicyFactory:
    """Picklable policy constructor for the actors."""

    def __init__(self, cfg_dict):
        self.cfg_dict = cfg_dict

    def __call__(self, obs_size, action_size):
        return make_policy(self.cfg_dict, obs_size, action_size)


def load_policy(checkpoint_path: str | Path) -> tuple[GaussianPolicy, dict]:
    """Rebuild a skill's policy from a checkpoint alone (config JSON + weights)."""
    return policy_from_checkpoint(load_checkpoint(checkpoint_path), checkpoint_path)


def policy_from_checkpoint(data: dict, checkpoint_path: str | Path) -> tuple[GaussianPolicy, dict]:
    """The policy (frozen) and config of an already loaded checkpoint; errors name its file."""
    cfg = data["config"]
    policy = make_policy(cfg, int(data["obs_size"]), int(data["action_size"]))
    try:
        policy.load_state_dict(data["learner"]["policy"])
    except (RuntimeError, KeyError) as e:
        raise CheckpointError(f"{checkpoint_path}: policy weights do not match its config ({str(e)[:160]})") from None
    policy.requires_grad_(False)
    return policy, cfg
