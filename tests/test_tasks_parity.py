"""Parity with dm_control (issue: tasks): for each task, dm_control's composer environment
and hvc's TaskEnv, started from the same arena layout and physics state and driven by the
same open-loop actions, give the same rewards and terminations. dm_control runs without
its camera so that the test stays fast."""
from __future__ import annotations

import numpy as np
import pytest

from hvc_core.tasks import TASK_NAMES, TaskEnv, make_task


def _actions(hvc, n: int, seed: int) -> np.ndarray:
    """Hold the start pose with small smooth perturbations: the walker stays up for a while,
    moves, and sometimes falls."""
    rng = np.random.default_rng(seed)
    h = hvc.sim.humanoid
    hold = h.pose_to_ctrl(hvc.data.qpos[h.joint_qpos])
    return np.clip(hold + np.cumsum(rng.normal(0, 0.02, (n, 56)), axis=0) * 0.3, -1, 1)


def _pair(name: str, seed: int):
    """dm_control's env (camera off) and hvc's on the very same task definition."""
    from dm_control import composer
    from hvc_core.tasks.bodies import Body
    task = make_task(name)
    walker = Body("humanoid").build_walker()
    definition = task.definition(walker)
    walker.observables.egocentric_camera.enabled = False
    dmc = composer.Environment(task=definition, time_limit=task.time_limit, random_state=seed,
                               strip_singleton_obs_buffer_dim=True)
    hvc = TaskEnv(task, start="upright", vision=False, definition=definition)
    return dmc, hvc, definition


def _new_episode(dmc, hvc) -> None:
    """dm_control lays out an episode; hvc adopts its MJCF and its physics state."""
    dmc.reset()
    hvc.reset(regenerate=False)
    d = dmc.physics.data
    hvc.set_physics_state(d.qpos, d.qvel, d.act, d.ctrl, d.qacc_warmstart)
    hvc.data.time = d.time
    assert np.array_equal(d.qpos, hvc.data.qpos)


def _run(dmc, hvc, definition, total: int, seed: int):
    """Episodes until `total` control steps: rewards and (step, fell) of every ending."""
    r_d, r_h, ends_d, ends_h = [], [], [], []
    steps = 0
    while steps < total:
        _new_episode(dmc, hvc)
        for a in _actions(hvc, total - steps, seed + steps):
            ts, res = dmc.step(a), hvc.step(a)
            steps += 1
            r_d.append(ts.reward)
            r_h.append(res.reward)
            if ts.last():
                ends_d.append((steps, bool(definition._failure_termination)))
            if res.terminated or res.truncated:
                ends_h.append((steps, res.fell))
            if ts.last() or res.terminated or res.truncated:
                break
    return np.array(r_d), np.array(r_h), ends_d, ends_h


@pytest.mark.parametrize("name", TASK_NAMES)
def test_same_rewards_and_terminations_as_dm_control(name):
    dmc, hvc, definition = _pair(name, seed=3)
    r_d, r_h, ends_d, ends_h = _run(dmc, hvc, definition, total=300, seed=1)
    np.testing.assert_allclose(r_h, r_d, rtol=1e-9, atol=1e-9)
    assert ends_h == ends_d
    np.testing.assert_allclose(hvc.data.qpos, dmc.physics.data.qpos, atol=1e-9)
    print(name, "episodes", len(ends_d), "ends", ends_d, "reward sum", r_d.sum())
    dmc.close()


def _arrays(model) -> dict:
    out = {}
    for k in dir(model):
        if not k.startswith("_"):
            try:
                v = getattr(model, k)
            except Exception:
                continue
            if isinstance(v, np.ndarray):
                out[k] = v
    return out


@pytest.mark.parametrize("name", TASK_NAMES)
def test_each_new_layout_is_the_model_dm_control_compiles(name):
    """However hvc brings a new layout in (go-to-target's target and the heterogeneous room
    written into the model, walls and gaps by editing the compiled spec, forage compiled
    afresh), the model equals, in every array, what `mjcf.Physics` compiles dm_control's
    MJCF of that layout to (the image textures aside where the task keeps them smaller);
    and the camera sees what a camera on that model sees. forage runs its dm_control path
    here: tests/test_maze_layout.py checks its fast path against this one."""
    import mujoco
    from dm_control import mjcf
    from hvc_core.sim.render import egocentric_camera
    from hvc_core.tasks.base import compile_mjcf
    task = make_task(name)
    task.fast_layout = False
    env = TaskEnv(task, seed=0)
    env.reset(seed=0)
    first = env.model.body_pos.copy(), env.model.geom_pos.copy(), env.model.site_pos.copy()
    obs = env.reset(seed=5)
    now = env.model.body_pos, env.model.geom_pos, env.model.site_pos
    assert any(a.shape != b.shape or np.abs(a - b).max() > 0.1 for a, b in zip(first, now))  # a new layout
    fresh = mjcf.Physics.from_mjcf_model(env.definition.root_entity.mjcf_model).model.ptr
    a, b = _arrays(env.model), _arrays(fresh)
    textures = ("tex_data", "tex_width", "tex_height", "tex_adr") if task.texture_size else ()
    differ = [k for k in a if k in b and k not in textures and (a[k].shape != b[k].shape or not np.allclose(a[k], b[k]))]
    assert differ == []
    if task.texture_size:
        assert env.model.tex_width.max() <= task.texture_size < fresh.tex_width.max()
        fresh = compile_mjcf(env.definition.root_entity.mjcf_model, task.texture_size, task.skybox_size)
        assert [k for k in textures if not np.array_equal(getattr(env.model, k), getattr(fresh, k))] == []
    if env.vision:
        data = mujoco.MjData(fresh)
        data.qpos[:], data.qvel[:] = env.data.qpos, env.data.qvel
        mujoco.mj_forward(fresh, data)
        cam = egocentric_camera(fresh, env.sim.camera)
        np.testing.assert_array_equal(obs["egocentric"], cam.render(data))
        cam.close()
    env.close()
