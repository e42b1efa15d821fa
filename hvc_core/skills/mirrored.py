"""Mirrored skills without training: a single-clip policy wrapped with the left–right maps
of its observation and action (hvc_core.mocap.mirror) tracks the mirrored clip.

    mirrored_policy(obs) = action_map(policy(observation_map(obs)))

Both maps are signed permutations, so the wrapped policy is again a `GaussianPolicy`: the
observation map folds into the input normalisation and first layer, the action map into the
last layer (tanh is odd), and the fixed isotropic noise is unchanged. `save_mirrored_skill`
writes it as an ordinary policy checkpoint — config clip `<id>_mirror` in the library that
holds the mirror, plus a `mirror_of` field naming the source — that `load_policy`,
`hvc eval-ll`, `hvc fragments build` and `train-ll --init-from` take like any other (the
critic, where the source has one, is mirrored the same way).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hvc_core.io import atomic_path, portable_path
from hvc_core.mocap.mirror import MirrorMaps, mirror_id
from hvc_core.runs.checkpoint import FORMAT, CheckpointError, load_checkpoint, resolve_checkpoint
from hvc_core.skills.networks import GaussianPolicy, QNetwork


def _linears(net: nn.Sequential) -> list[nn.Linear]:
    return [m for m in net if isinstance(m, nn.Linear)]


def _fold_observation(norm, first: nn.Linear, maps: MirrorMaps, columns: slice | None = None) -> None:
    """Fold the observation map into a normaliser and the first layer's observation columns
    (in place): with o' = s·o[π], (o'_i − m_i)/σ_i = s_i (o_π(i) − s_i m_i)/σ_i."""
    perm = torch.as_tensor(maps.obs_perm)
    sign = torch.as_tensor(maps.obs_sign, dtype=torch.float32)
    mean, std = norm.mean.clone(), norm.std.clone()
    norm.mean[perm] = sign * mean
    norm.std[perm] = std
    cols = columns or slice(0, len(perm))
    w = first.weight.data[:, cols].clone()
    first.weight.data[:, cols.start + perm] = w * sign


class MirroredPolicy(nn.Module):
    """A skill's policy driving the mirrored body: observation mirrored in, action mirrored
    out. Only for single-clip skills (proprioception + time input)."""

    def __init__(self, policy: GaussianPolicy, maps: MirrorMaps | None = None):
        super().__init__()
        self.maps = maps if maps is not None else MirrorMaps.from_model()
        if policy.norm.mean.numel() != len(self.maps.obs_perm):
            raise ValueError(f"policy observes {policy.norm.mean.numel()} numbers; a mirrored skill needs a "
                             f"single-clip policy ({len(self.maps.obs_perm)}: proprioception + time)")
        self.policy = policy
        self.sigma = policy.sigma

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.maps.action(self.policy(self.maps.observation(obs)))

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.maps.action(self.policy.sample(self.maps.observation(obs), generator))

    def baked(self) -> GaussianPolicy:
        """An ordinary `GaussianPolicy` equal to this one (the maps folded into its weights)."""
        out = copy.deepcopy(self.policy)
        lin = _linears(out.net)
        with torch.no_grad():
            _fold_observation(out.norm, lin[0], self.maps)
            a_perm = torch.as_tensor(self.maps.actuator_perm)
            a_sign = torch.as_tensor(self.maps.actuator_sign, dtype=torch.float32)
            last = lin[-1]
            last.weight.data = a_sign[:, None] * last.weight.data[a_perm]
            last.bias.data = a_sign * last.bias.data[a_perm]
        out.requires_grad_(False)
        return out


def mirrored_q(q: QNetwork, maps: MirrorMaps) -> QNetwork:
    """The critic of the mirrored task: Q'(o, a) = Q(observation_map(o), action_map(a))."""
    out = copy.deepcopy(q)
    first = _linears(out.net)[0]
    n_obs = len(maps.obs_perm)
    with torch.no_grad():
        _fold_observation(out.norm, first, maps, slice(0, n_obs))
        a_perm = torch.as_tensor(maps.actuator_perm)
        a_sign = torch.as_tensor(maps.actuator_sign, dtype=torch.float32)
        w = first.weight.data[:, n_obs:].clone()
        first.weight.data[:, n_obs + a_perm] = w * a_sign
    return out


def save_mirrored_skill(source: str | Path, out: str | Path, library: str | Path,
                        maps: MirrorMaps | None = None) -> Path:
    """Write the mirror of a single-clip skill (checkpoint or run folder) as a policy
    checkpoint at `out` (atomically): config clip `<clip>_mirror` in `library`, which must
    hold that clip; `mirror_of` names the source checkpoint."""
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
    from hvc_core.skills.build import config_from_dict, config_to_dict, make_policy

    src = resolve_checkpoint(source)
    data = load_checkpoint(src)
    cfg = data["config"]
    if cfg.get("controller") != "clip":
        raise CheckpointError(f"{src}: only single-clip skills are mirrored, this is a {cfg.get('controller')!r} controller")
    clip_id = mirror_id(cfg["clip"])
    lib = load_library(library)
    if clip_id not in lib:
        raise KeyError(f"{library}: no clip {clip_id!r} (add it with: hvc mocap mirror {cfg['clip']} --library {library})")
    original = load_library(cfg.get("library") or DEFAULT_LIBRARY).get(cfg["clip"])
    if original is not None and original.num_frames != lib[clip_id].num_frames:
        raise ValueError(f"{library}: clip {clip_id!r} has {lib[clip_id].num_frames} frames, the skill's clip "
                         f"{cfg['clip']!r} {original.num_frames}: not its mirror")
    maps = maps if maps is not None else MirrorMaps.from_model()
    obs_size, act_size = int(data["obs_size"]), int(data["action_size"])
    policy = make_policy(cfg, obs_size, act_size)
    policy.load_state_dict(data["learner"]["policy"])
    learner = {"policy": MirroredPolicy(policy, maps).baked().state_dict()}
    if "q" in data["learner"]:
        q = QNetwork(obs_size, act_size, config_from_dict(cfg).learner.hidden)
        q.load_state_dict(data["learner"]["q"])
        learner["q"] = mirrored_q(q, maps).state_dict()
    new_cfg = config_to_dict(config_from_dict({**cfg, "clip": clip_id, "library": portable_path(Path(library))}))
    payload = {"format": FORMAT, "config_json": json.dumps(new_cfg, sort_keys=True), "obs_size": obs_size,
               "action_size": act_size, "learner_steps": data.get("learner_steps", 0),
               "counters": data["counters"], "learner": learner, "mirror_of": str(source)}
    out = Path(out)
    with atomic_path(out) as tmp:
        torch.save(payload, tmp)
    return out


def observation_gap(maps: MirrorMaps, env, qpos: np.ndarray, qvel: np.ndarray) -> dict[str, float]:
    """Per proprioceptive group, the largest |observation_map(obs(state)) − obs(mirrored state)|
    with the env placed in a state and then in its exact mirror: what the model's asymmetry
    leaves of the map (zero for a symmetric body)."""
    obs = env.set_state(qpos, qvel)
    mirrored = env.set_state(maps.qpos(qpos), maps.qvel(qvel))
    diff = np.abs(maps.observation(obs) - mirrored)
    return {k: float(diff[s].max()) for k, s in env.sim.proprio_slices.items()}
