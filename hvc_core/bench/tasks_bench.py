"""`hvc bench tasks`: control steps per second of every task, hvc against dm_control, the
same low-level policy call on both sides, resets included.

hvc: the task's `TaskEnv` driven by the `fragments` controller, always choosing the run
skill's next fragment (the shipped library), i.e. the run skill cut in fragments.
dm_control: basic_cmu_2019's environment (its default egocentric camera on for the vision
tasks), the same run policy evaluated on its observations (the same proprioception,
rebuilt from the composer observables, and the same time input). Both reset whenever an
episode ends; every reset (a new maze, new walls) is inside the timing.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from hvc_core.highlevel.controllers import FragmentsController, _policy_action
from hvc_core.tasks import TASK_NAMES, TaskEnv, make_task

DMC_BUILDERS = {"go_to_target": "cmu_humanoid_go_to_target", "walls": "cmu_humanoid_run_walls",
                "gaps": "cmu_humanoid_run_gaps", "forage": "cmu_humanoid_maze_forage",
                "heterogeneous_forage": "cmu_humanoid_heterogeneous_forage"}
PROPRIO_KEYS = ("joints_pos", "joints_vel", "appendages_pos", "sensors_velocimeter", "sensors_gyro",
                "sensors_accelerometer", "world_zaxis")


def _run_fragments(frag: FragmentsController) -> list[int]:
    return [i for i, f in enumerate(frag.fragments) if f["skill"] == "run"]


def bench_hvc(task: str, steps: int, seed: int = 0) -> dict:
    t = make_task(task)
    env = TaskEnv(t, start="upright", seed=seed)  # as dm_control starts, like for like
    env.reset(seed)
    frag = FragmentsController(env)
    run = _run_fragments(frag)
    n = episodes = 0
    t0 = time.perf_counter()
    frag.reset(seed)
    j = 0
    while n < steps:
        d = frag.step(run[j % len(run)])
        j += 1
        n += d.steps
        if d.done:
            episodes += 1
            frag.reset(seed + episodes)
            j = 0
    dt = time.perf_counter() - t0
    env.close()
    return {"steps": n, "episodes": episodes, "seconds": dt, "steps_per_s": n / dt}


def bench_dmc(task: str, steps: int, seed: int = 0) -> dict:
    """dm_control's environment stepped by the run skill on its own observations."""
    from dm_control.locomotion.examples import basic_cmu_2019
    from hvc_core.skills.zoo import ZOO_DIR
    from hvc_core.highlevel.controllers import _Skill
    skill = _Skill(ZOO_DIR / "run.pt")
    env = getattr(basic_cmu_2019, DMC_BUILDERS[task])(random_state=seed)
    # hvc orders joints as the model does; dm_control's observables in actuator order
    from hvc_core.sim.humanoid import Humanoid
    ts = env.reset()
    order = Humanoid.from_model(env.physics.model.ptr).actuator_joint
    n_j = len(order)

    def proprio(obs):
        parts = [np.asarray(obs[f"walker/{k}"], np.float32).ravel() for k in PROPRIO_KEYS]
        for i in (0, 1):
            p = np.empty(n_j, np.float32)
            p[order] = parts[i]
            parts[i] = p
        return np.concatenate(parts)

    n = episodes = frame = 0
    t0 = time.perf_counter()
    while n < steps:
        a = _policy_action(skill.policy, proprio(ts.observation), skill.phase(frame))
        ts = env.step(a)
        frame += 1
        n += 1
        if ts.last():
            episodes += 1
            ts = env.reset()
            frame = 0
    dt = time.perf_counter() - t0
    env.close()
    return {"steps": n, "episodes": episodes, "seconds": dt, "steps_per_s": n / dt}


def bench_tasks(steps: int = 600, vision_steps: int = 150, tasks: list[str] | None = None, seed: int = 0) -> dict:
    """One row per task; dm_control runs `vision_steps` on the vision tasks (it renders at
    ~14 frames/s here), `steps` otherwise; hvc runs `steps` everywhere."""
    torch.set_num_threads(1)
    rows = []
    for task in tasks or TASK_NAMES:
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r} (valid: {', '.join(TASK_NAMES)})")
        vision = make_task(task).vision
        d = bench_dmc(task, vision_steps if vision else steps, seed)
        h = bench_hvc(task, steps, seed)
        rows.append({"task": task, "controller": "fragments", "vision": vision,
                     "hvc_steps_per_s": h["steps_per_s"], "dmc_steps_per_s": d["steps_per_s"],
                     "ratio_vs_dmc": h["steps_per_s"] / d["steps_per_s"],
                     "hvc_steps": h["steps"], "hvc_episodes": h["episodes"],
                     "dmc_steps": d["steps"], "dmc_episodes": d["episodes"]})
    return {"rows": rows, "policy": "shipped run skill (fragments of the run clip in sequence)",
            "resets_included": True}
