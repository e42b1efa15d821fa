"""`hvc bench env`: the step loop against a raw mj_step loop and dm_control, on the same
model and the same states and actions (SPEC §10)."""
from __future__ import annotations

import time

import mujoco
import numpy as np

from hvc_core.sim.humanoid import N_SUBSTEPS
from hvc_core.sim.render import egocentric_camera
from hvc_core.sim.walker_env import WalkerEnv


def _actions(n: int, nu: int, seed: int) -> np.ndarray:
    # Smooth random actions around the neutral pose: the body moves and makes contacts.
    rng = np.random.default_rng(seed)
    return np.clip(np.cumsum(rng.normal(0, 0.1, (n, nu)), axis=0) * 0.3, -1, 1)


def _rate(fn, n: int) -> float:
    t = time.perf_counter()
    fn(n)
    return n / (time.perf_counter() - t)


def bench_env(steps: int = 1000, vision_steps: int = 100, render_frames: int = 300, seed: int = 0,
              rounds: int = 3) -> dict:
    """Every loop runs the same number of steps from the same state with the same actions."""
    from dm_control.locomotion.examples import basic_cmu_2019

    out: dict = {}
    # --- proprioceptive: raw mj_step vs hvc vs dm_control, go-to-target -------------------
    dmc = basic_cmu_2019.cmu_humanoid_go_to_target(random_state=seed)
    dmc.reset()
    physics = dmc.physics
    model = physics.model.ptr
    qpos0, qvel0 = physics.data.qpos.copy(), physics.data.qvel.copy()
    acts = _actions(steps, model.nu, seed)

    raw = mujoco.MjData(model)
    raw.qpos[:], raw.qvel[:] = qpos0, qvel0
    mujoco.mj_forward(model, raw)

    def run_raw(n):
        for i in range(n):
            raw.ctrl[:] = acts[i]
            mujoco.mj_step(model, raw, N_SUBSTEPS)

    env = WalkerEnv(model)
    env.set_state(qpos0, qvel0)

    def run_hvc(n):
        for i in range(n):
            env.step(acts[i])

    def run_dmc(n):
        for i in range(n):
            dmc.step(acts[i])

    def restart():
        raw.qpos[:], raw.qvel[:], raw.act[:], raw.time = qpos0, qvel0, 0.0, 0.0
        mujoco.mj_forward(model, raw)
        env.set_state(qpos0, qvel0)

    # Raw and hvc alternate over a few rounds from the same state (the median of each is
    # reported), so that clock-frequency drift does not favour whichever runs first.
    raw_rates, hvc_rates = [], []
    same = True
    for _ in range(rounds):
        restart()
        raw_rates.append(_rate(run_raw, steps))
        hvc_rates.append(_rate(run_hvc, steps))
        same &= bool(np.array_equal(raw.qpos, env.sim.data.qpos))
    out["raw_ctl_steps_per_s"] = float(np.median(raw_rates))
    out["hvc_ctl_steps_per_s"] = float(np.median(hvc_rates))
    out["dmc_ctl_steps_per_s"] = _rate(run_dmc, steps)
    out["same_states"] = same
    out["proprio_ratio_vs_raw"] = out["hvc_ctl_steps_per_s"] / out["raw_ctl_steps_per_s"]
    out["dmc_ratio_vs_raw"] = out["dmc_ctl_steps_per_s"] / out["raw_ctl_steps_per_s"]
    dmc.close()

    # --- vision: hvc vs dm_control's run-through-walls ----------------------------------
    # dm_control is measured first and closed before hvc builds its GL context: the two
    # renderers share the process's EGL display.
    dmc_v = basic_cmu_2019.cmu_humanoid_run_walls(random_state=seed)
    dmc_v.reset()
    vmodel = dmc_v.physics.model.ptr
    vq, vv = dmc_v.physics.data.qpos.copy(), dmc_v.physics.data.qvel.copy()
    vacts = _actions(vision_steps, vmodel.nu, seed + 1)
    frames = []

    def run_dmc_v(n):
        for i in range(n):
            frames.append(dmc_v.step(vacts[i]).observation["walker/egocentric_camera"])

    out["dmc_vision_steps_per_s"] = _rate(run_dmc_v, vision_steps)
    out["dmc_frame_mean"] = float(np.mean(frames[-1]))
    dmc_v.close()

    venv = WalkerEnv(vmodel, vision=True)
    venv.set_state(vq, vv)

    def run_hvc_v(n):
        for i in range(n):
            venv.step(vacts[i])

    run_hvc_v(2)
    venv.set_state(vq, vv)
    out["hvc_vision_steps_per_s"] = _rate(run_hvc_v, vision_steps)
    out["vision_ratio_vs_dmc"] = out["hvc_vision_steps_per_s"] / out["dmc_vision_steps_per_s"]

    # --- render rate of the agent camera: fast path vs default scene options ------------
    data = venv.sim.data
    n_default = max(render_frames // 10, 5)
    variants = (("render_fps_fast", dict(fast=True), render_frames),
                ("render_fps_fast_flags_only", dict(fast=True, quality={}), render_frames),
                ("render_fps_default", dict(fast=False), n_default))
    for key, kwargs, n in variants:
        cam = egocentric_camera(vmodel, venv.sim.humanoid.camera_egocentric, **kwargs)
        cam.render(data)

        def run_render(k, cam=cam):
            for _ in range(k):
                cam.render(data)
        out[key] = _rate(run_render, n)
        out[key.replace("render_fps", "frame_mean")] = float(cam.render(data).mean())  # not blank
        cam.close()
    out["render_speedup_fast_over_default"] = out["render_fps_fast"] / out["render_fps_default"]
    out["mujoco_gl"] = __import__("os").environ.get("MUJOCO_GL", "")
    return out
