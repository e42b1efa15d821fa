"""The typed configuration of a high-level run (saved as `config.json` with every run) and
the paper's Table 1 presets.

Time base: `unroll`, `gamma` and `steps` count control steps (0.03 s). Table 1 gives, per
task, the unroll length, the LSTM size, the value MLP, γ and the replay size (in control
steps; hvc's replay holds unrolls, so its capacity is replay / unroll). The switching and
steerable controllers decide only when a behaviour ends (a gait cycle or a clip segment:
up to 25 and 79 control steps with the shipped controllers), so their unroll is at least
`MIN_UNROLL[controller]` steps, which covers a whole decision.
"""
from __future__ import annotations

import dataclasses
import json

from hvc_core.highlevel.controllers import CONTROLLERS

HL_CONTROLLERS = CONTROLLERS + ("query",)

# Table 1: unroll, LSTM, value MLP hidden layers, γ, replay (control steps)
PRESETS = {
    "go_to_target": dict(unroll=10, lstm=128, value_hidden=(128,), gamma=0.99, replay_steps=1_000_000),
    "walls": dict(unroll=20, lstm=128, value_hidden=(128,), gamma=0.99, replay_steps=10_000),
    "gaps": dict(unroll=20, lstm=128, value_hidden=(128,), gamma=0.99, replay_steps=10_000),
    "forage": dict(unroll=50, lstm=256, value_hidden=(200, 200), gamma=0.995, replay_steps=10_000),
    "heterogeneous_forage": dict(unroll=200, lstm=256, value_hidden=(200, 200), gamma=0.99, replay_steps=100_000),
}
MIN_UNROLL = {"steerable": 30, "switching": 80}
DISCRETE = ("fragments", "switching")


@dataclasses.dataclass(frozen=True)
class HLConfig:
    task: str = "go_to_target"
    controller: str = "fragments"
    fragments: str = ""  # fragments/query: the fragment library (empty: the shipped one)
    fragments_sha256: str = ""
    preset: str = ""  # the Table 1 preset applied (default: the task's own)
    steps: int = 2_000_000  # env (control) steps to train for
    seed: int = 0
    unroll: int = 10
    gamma: float = 0.99
    lstm: int = 128
    value_hidden: tuple[int, ...] = (128,)
    replay_steps: int = 1_000_000
    batch_size: int = 16
    lr: float = 1e-4
    entropy_cost: float = 0.01  # discrete heads; the continuous ones use 1e-5 (SPEC §7)
    baseline_cost: float = 0.5
    target_period: int = 100  # learner updates between target-network refreshes
    retrace_lambda: float = 0.95
    query_k: int = 10
    query_temperature: float = 1.0
    encoder_channels: tuple[int, ...] = (16, 32, 32)
    start: str = "reference"
    actors: int = 1
    updates_per_trajectory: float = 0.25
    min_replay: int = 32  # unrolls before the learner starts
    pull_every: int = 4  # unrolls an actor writes between parameter pulls
    trajectories_per_call: int = 4
    log_every: int = 5_000  # env steps
    checkpoint_every: int = 50_000
    keep_checkpoints: int = 3
    critic_warmup: int = 0  # learner updates training only the critic (after --init-from)
    init_from: str = ""

    @property
    def discrete(self) -> bool:
        return self.controller in DISCRETE

    @property
    def replay_capacity(self) -> int:
        return max(self.min_replay, self.replay_steps // self.unroll)


def preset_config(task: str, controller: str, preset: str | None = None, **overrides) -> HLConfig:
    """The task's Table 1 preset (or another task's, `preset`), the controller's minimum
    unroll and entropy cost, then explicit overrides."""
    name = preset or task
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (valid: {', '.join(PRESETS)})")
    p = dict(PRESETS[name])
    p["unroll"] = max(p["unroll"], MIN_UNROLL.get(controller, 0))
    if controller not in DISCRETE:
        p["entropy_cost"] = 1e-5
    p.update({k: v for k, v in overrides.items() if v is not None})
    return HLConfig(task=task, controller=controller, preset=name, **p)


def config_to_dict(cfg: HLConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> HLConfig:
    known = {f.name: f for f in dataclasses.fields(HLConfig)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"config has unknown keys {unknown}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    return HLConfig(**kw)


def config_differences(a: HLConfig, b: HLConfig, allowed=("steps", "actors", "log_every", "checkpoint_every")) -> list[str]:
    da, db = config_to_dict(a), config_to_dict(b)
    return sorted(k for k in da if da[k] != db.get(k) and k not in allowed)
