"""`hvc bench hl`: does the high-level learner keep up with its actors (SPEC §10)?

For each task/controller, actors of the shipped config (the shipped agent's,
`hvc_core/data/agents/<task>-<controller>.pt`, where one ships; else the task's preset) run
as Ray actors (1, then 2) while the learner, in this process, updates as fast as it can on
the replay they fill. Measured over `seconds` of wall time after a warm-up: the actors' env
steps per second (all actors together) and the learner's transitions per second (updates ×
batch × unroll). The learner
keeps up when learner_over_actor ≥ 1: it can consume every transition the actors produce.
`scaling_2_over_1` is the actors' throughput with 2 Ray actors over 1.
"""
from __future__ import annotations

import dataclasses
import time

import torch

from hvc_core.highlevel.actor import build_agent, build_env
from hvc_core.highlevel.config import config_to_dict, preset_config
from hvc_core.highlevel.learner import HLLearner
from hvc_core.highlevel.trainer import ray_pool, replay_spec
from hvc_core.rl.replay import TrajectoryReplay

ROWS = (("go_to_target", "fragments"), ("walls", "fragments"))


def _measure(cfg, actors: int, seconds: float, warmup: float) -> dict:
    cfg_dict = config_to_dict(cfg)
    env, dec = build_env(cfg, cfg.seed)
    agent = build_agent(cfg, env, dec, cfg.seed)
    env.close()
    learner = HLLearner(agent, cfg)
    pool = ray_pool(cfg_dict, actors, cfg.seed, None)
    pool.publish(0, {k: v.detach().clone() for k, v in agent.state_dict().items()})
    replay, steps, updates = None, 0, 0
    t_start, t0 = time.perf_counter(), None
    try:
        while True:
            now = time.perf_counter()
            if t0 is None and replay is not None and now - t_start >= warmup:
                t0, steps, updates = now, 0, 0
            if t0 is not None and now - t0 >= seconds:
                break
            for out in pool.poll(cfg.trajectories_per_call):
                if replay is None:
                    replay = TrajectoryReplay(cfg.replay_capacity, replay_spec(out["trajectories"][0]), 0)
                replay.add_many(out["trajectories"])
                steps += out["env_steps"]
            if replay is not None:
                learner.update(replay.sample(cfg.batch_size))
                updates += 1
            else:
                time.sleep(0.01)
        dt = time.perf_counter() - t0
    finally:
        pool.close()
    return {"actor_env_steps_per_s": steps / dt, "learner_transitions_per_s": updates * cfg.batch_size * cfg.unroll / dt,
            "updates": updates, "env_steps": steps, "seconds": dt}


def shipped_config(task: str, controller: str):
    """(config, where it came from): the shipped agent's, else the task's preset."""
    from hvc_core.highlevel.evaluate import AGENTS_DIR
    from hvc_core.highlevel.trainer import hl_config_of
    from hvc_core.runs.checkpoint import load_checkpoint
    path = AGENTS_DIR / f"{task}-{controller}.pt"
    if path.is_file():
        return dataclasses.replace(hl_config_of(load_checkpoint(path), path), init_from="", critic_warmup=0), \
            f"shipped agent {path.name}"
    return preset_config(task, controller), "preset"


def bench_hl(seconds: float = 30.0, warmup: float = 10.0, rows=ROWS) -> dict:
    torch.set_num_threads(1)
    out = []
    for task, controller in rows:
        cfg, source = shipped_config(task, controller)
        one = _measure(cfg, 1, seconds, warmup)
        two = _measure(cfg, 2, seconds, warmup)
        out.append({"task": task, "controller": controller, "config": source, "encoder_channels": list(cfg.encoder_channels),
                    "batch_size": cfg.batch_size, "unroll": cfg.unroll,
                    "actor_env_steps_per_s": one["actor_env_steps_per_s"],
                    "learner_transitions_per_s": one["learner_transitions_per_s"],
                    "learner_over_actor": one["learner_transitions_per_s"] / max(one["actor_env_steps_per_s"], 1e-9),
                    "actor_env_steps_per_s_2_actors": two["actor_env_steps_per_s"],
                    "learner_transitions_per_s_2_actors": two["learner_transitions_per_s"],
                    "scaling_2_over_1": two["actor_env_steps_per_s"] / max(one["actor_env_steps_per_s"], 1e-9)})
    return {"rows": out, "seconds": seconds}
