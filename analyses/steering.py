"""Does the steerable controller turn as it is told? (the steerable controller, SPEC §5)

The shipped steerable controller is trained to turn at `turn_rate_per_unit`·u rad/s for a
held input u. Here it drives the humanoid on the go-to-target floor (its reward ignored),
started from its own gait cycle in phase (`start="controller"`), with one constant u for up
to `cycles` gait cycles per trial. Per input: the yaw rate reached (mean over the cycles run,
with a bootstrap 95 % CI over the trials), the speed over the ground, the fraction of
trials that fell, and the least-squares gain of yaw rate on u against the commanded one."""
from __future__ import annotations

import numpy as np

DEFAULT_INPUTS = (-1.5, -0.75, 0.0, 0.75, 1.5)


def steering_response(inputs=DEFAULT_INPUTS, trials: int = 8, cycles: int = 6, seed: int = 0) -> dict:
    from hvc_core.highlevel.controllers import STEER_RANGE, make_controller
    from hvc_core.tasks import TaskEnv, make_task
    from hvc_core.tasks.starts import heading
    from hvc_core.highlevel.play import bootstrap_ci, repo_relative
    from hvc_core.sim.humanoid import CONTROL_TIMESTEP
    if trials < 1 or cycles < 1:
        raise ValueError(f"trials and cycles must be at least 1 (got {trials}, {cycles})")
    bad = [u for u in inputs if not abs(u) <= STEER_RANGE]
    if bad:
        raise ValueError(f"steering inputs {bad} outside [-{STEER_RANGE}, {STEER_RANGE}]")
    env = TaskEnv(make_task("go_to_target"), start="controller", vision=False, seed=seed)
    ctl = make_controller("steerable", env)
    gain = float(ctl.turn_rate_per_unit)
    root = env.sim.humanoid.root_qpos
    rows = []
    for u in inputs:
        rates, speeds, fell = [], [], []
        for t in range(trials):
            ctl.reset(seed * 10_000 + t)
            yaw = [heading(env.data.qpos[root][3:7])]
            xy0, steps, terminated = env.data.qpos[root][:2].copy(), 0, False
            for _ in range(cycles):
                d = ctl.step([u])
                steps += d.steps
                yaw.append(heading(env.data.qpos[root][3:7]))
                if d.done:
                    terminated = d.terminated
                    break
            seconds = steps * CONTROL_TIMESTEP
            rates.append(float(np.unwrap(yaw)[-1] - yaw[0]) / seconds)
            speeds.append(float(np.linalg.norm(env.data.qpos[root][:2] - xy0)) / seconds)
            fell.append(terminated)
        rows.append({"u": float(u), "commanded_rad_s": gain * float(u), "yaw_rate_rad_s": float(np.mean(rates)),
                     "yaw_rate_ci95": bootstrap_ci(rates, seed=seed), "speed_m_s": float(np.mean(speeds)),
                     "fell_fraction": float(np.mean(fell))})
    us = np.array([r["u"] for r in rows])
    ys = np.array([r["yaw_rate_rad_s"] for r in rows])
    fitted = float(np.polyfit(us, ys, 1)[0]) if len(set(us.tolist())) > 1 else None  # one input: no slope
    return {"rows": rows, "commanded_gain": gain, "fitted_gain": fitted, "trials": trials, "cycles": cycles,
            "cycle_steps": ctl.clip.num_frames, "checkpoint": repo_relative(ctl.checkpoint), "seed": seed}
