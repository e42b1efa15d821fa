"""`hvc bench train`: actor env steps/s and learner transitions/s on this machine, and the
throughput of 2 Ray actors over 1 (SPEC §10)."""
from __future__ import annotations

import time

import torch

from hvc_core.skills.learner import TrackingLearner
from hvc_core.skills.build import SkillConfig, _PolicyFactory, config_to_dict, make_env
from hvc_core.training.actor import Actor, VariableSource
from hvc_core.training.system import ActorLearnerSystem, SystemConfig


def bench_train(clip: str = "09_04", actor_trajectories: int = 60, learner_updates: int = 60,
                ray_seconds: float = 12.0) -> dict:
    cfg = SkillConfig(clip=clip)
    cd = config_to_dict(cfg)
    torch.set_num_threads(1)
    env = make_env(cd, "train")
    learner = TrackingLearner(env.observation_size, env.action_size, cfg.learner)
    source = VariableSource()
    source.set(0, learner.policy.state_dict())
    actor = Actor(make_env, (cd, "train"), _PolicyFactory(cd), cfg.learner.unroll, 1, source)
    actor.collect(5)
    r = actor.collect(actor_trajectories)
    actor_rate = r["env_steps"] / r["seconds"]

    sysm = ActorLearnerSystem(SystemConfig(actors=1, min_replay=1), make_env, (cd, "train"), _PolicyFactory(cd),
                              learner, cfg.learner.unroll, cfg.learner.gamma, env.observation_size,
                              env.action_size, serial=True)
    for _ in range(10):
        sysm.iterate()
    batch = sysm.replay.sample(cfg.learner.batch_size)
    learner.update(batch)
    t = time.perf_counter()
    for _ in range(learner_updates):
        learner.update(sysm.replay.sample(cfg.learner.batch_size))
    dt = time.perf_counter() - t
    learner_rate = learner_updates * cfg.learner.batch_size * cfg.learner.unroll / dt
    sysm.close()

    def ray_throughput(n_actors: int) -> float:
        """Env steps/s of n Ray actors collecting concurrently (learner idle)."""
        from hvc_core.training.system import RayPool
        pool = RayPool(n_actors, lambda i: (make_env, (cd, "train"), _PolicyFactory(cd), cfg.learner.unroll, i + 1),
                       {"pull_every": 10, "gamma": cfg.learner.gamma}, None)
        pool.publish(0, {k: v.clone() for k, v in learner.policy.state_dict().items()})
        pool.gather(4)  # warm up: actors built
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < ray_seconds:
            steps += sum(r["env_steps"] for r in pool.gather(4))
        rate = steps / (time.perf_counter() - t0)
        pool.close()
        return rate

    r1 = ray_throughput(1)
    r2 = ray_throughput(2)
    return {"actor_env_steps_per_s": actor_rate, "learner_transitions_per_s": learner_rate,
            "learner_over_actor": learner_rate / actor_rate, "ray_1_actor_env_steps_per_s": r1,
            "ray_2_actors_env_steps_per_s": r2, "scaling_2_over_1": r2 / r1,
            "batch_size": cfg.learner.batch_size, "unroll": cfg.learner.unroll}
