import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from hvc_core.sim.humanoid import N_SUBSTEPS, PHYSICS_TIMESTEP, Humanoid, floor_model
from hvc_core.sim.physics import HumanoidSim, physics_steps
from hvc_core.sim.render import egocentric_camera


@pytest.fixture(scope="module")
def dmc_env():
    from dm_control.locomotion.examples import basic_cmu_2019
    env = basic_cmu_2019.cmu_humanoid_go_to_target(random_state=0)
    env.reset()
    yield env
    env.close()


def test_model_matches_spec():
    m = floor_model()
    h = Humanoid.from_model(m)
    assert m.opt.timestep == PHYSICS_TIMESTEP and N_SUBSTEPS == 6
    assert h.num_joints == 56 and m.nu == 56
    assert np.all(m.actuator_ctrlrange == [-1, 1])


def test_fast_step_equals_raw_mj_step(dmc_env):
    m = dmc_env.physics.model.ptr
    q0, v0 = dmc_env.physics.data.qpos.copy(), dmc_env.physics.data.qvel.copy()
    sim = HumanoidSim(m)
    sim.set_state(q0, v0)
    raw = mujoco.MjData(m)
    raw.qpos[:], raw.qvel[:] = q0, v0
    mujoco.mj_forward(m, raw)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 56)
        sim.step(a)
        raw.ctrl[:] = a
        mujoco.mj_step(m, raw, N_SUBSTEPS)
    assert np.array_equal(sim.data.qpos, raw.qpos) and np.array_equal(sim.data.qvel, raw.qvel)


@pytest.mark.parametrize("n", [1, 2, 6])
def test_physics_steps_skip_only_unread_sensors(dmc_env, n):
    """Sensors computed only where read: the same trajectory, warm start and final sensor
    readings (touch and torque included: the body falls and lands) as every sensor every
    step; with sensors=False the same trajectory too. The model's flags are left as found."""
    m = dmc_env.physics.model.ptr
    full, fast, blind = (mujoco.MjData(m) for _ in range(3))
    for d in (full, fast, blind):
        d.qpos[:] = dmc_env.physics.data.qpos
        mujoco.mj_forward(m, d)
    rng = np.random.default_rng(1)
    touched = False
    for _ in range(120 // n):
        a = rng.uniform(-1, 1, m.nu)
        for d in (full, fast, blind):
            d.ctrl[:] = a
        mujoco.mj_step2(m, full)
        if n > 1:
            mujoco.mj_step(m, full, n - 1)
        mujoco.mj_step1(m, full)
        physics_steps(m, fast, n)
        physics_steps(m, blind, n, sensors=False)
        assert np.array_equal(fast.sensordata, full.sensordata)
        touched |= bool(np.any(full.sensordata[m.sensor_adr[m.sensor_type == mujoco.mjtSensor.mjSENS_TOUCH]] > 0))
    for d in (fast, blind):
        for field in ("qpos", "qvel", "qacc_warmstart", "act"):
            assert np.array_equal(getattr(d, field), getattr(full, field)), field
    assert touched and full.ncon > 0 and m.opt.disableflags == 0


def test_proprioception_matches_dm_control_observables(dmc_env):
    """hvc's NumPy proprioception equals the composer observables for the same state."""
    physics = dmc_env.physics
    walker = dmc_env.task._walker
    rng = np.random.default_rng(1)
    for _ in range(5):
        dmc_env.step(rng.uniform(-1, 1, 56))
    sim = HumanoidSim(physics.model.ptr)
    sim.set_state(physics.data.qpos.copy(), physics.data.qvel.copy())
    # Sensor values need the same forward pass in both.
    physics.forward()
    p = sim.proprioception()
    s = sim.proprio_slices
    obs = walker.observables
    # dm_control lists joints in actuator order; hvc in model order.
    order = sim.humanoid.actuator_joint
    assert np.allclose(p[s["joints_pos"]][order], obs.joints_pos(physics), atol=1e-5)
    assert np.allclose(p[s["joints_vel"]][order], obs.joints_vel(physics), atol=1e-4)
    assert np.allclose(p[s["appendages_pos"]], obs.appendages_pos(physics), atol=1e-5)
    assert np.allclose(p[s["velocimeter"]], obs.sensors_velocimeter(physics), atol=1e-4)
    assert np.allclose(p[s["gyro"]], obs.sensors_gyro(physics), atol=1e-4)
    assert np.allclose(p[s["world_zaxis"]], obs.world_zaxis(physics), atol=1e-5)


def test_egocentric_frame_fast_path(dmc_env):
    m = dmc_env.physics.model.ptr
    sim = HumanoidSim(m)
    sim.set_state(dmc_env.physics.data.qpos.copy())
    cam = egocentric_camera(m, sim.humanoid.camera_egocentric)
    f0 = cam.render(sim.data).copy()
    assert f0.shape == (64, 64, 3) and f0.dtype == np.uint8 and f0.std() > 5
    q = sim.data.qpos.copy()
    q[2] += 0.5
    sim.set_state(q)
    f1 = cam.render(sim.data)
    assert np.abs(f1.astype(int) - f0).mean() > 1  # the view moves with the body
    # A second renderer created and closed must not break the first one.
    other = egocentric_camera(m, sim.humanoid.camera_egocentric)
    other.close()
    assert np.array_equal(cam.render(sim.data), f1)
    cam.close()


def test_gl_backend_respects_explicit_setting():
    code = "import os, hvc_core; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, MUJOCO_GL="osmesa"),
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == "osmesa"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out in ("egl", "osmesa")


def test_bench_env_json_keys():
    out = subprocess.run([sys.executable, "-m", "hvc_core", "bench", "env", "--json", "--steps", "40",
                          "--vision-steps", "4"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    import json
    res = json.loads(out.stdout)
    for k in ("raw_ctl_steps_per_s", "hvc_ctl_steps_per_s", "dmc_ctl_steps_per_s", "proprio_ratio_vs_raw",
              "hvc_vision_steps_per_s", "dmc_vision_steps_per_s", "vision_ratio_vs_dmc", "render_fps_fast",
              "render_fps_default"):
        assert res[k] > 0, k
    assert res["same_states"] is True
    assert res["proprio_ratio_vs_raw"] == pytest.approx(res["hvc_ctl_steps_per_s"] / res["raw_ctl_steps_per_s"])


def test_set_state_forgets_what_ran_before():
    """After set_state, the proprioception and the next steps depend on the state alone: a
    simulator that ran another episode first gives bit-identical results to a fresh one."""
    model = floor_model()
    fresh, used = HumanoidSim(model), HumanoidSim(model)
    rng = np.random.default_rng(0)
    for _ in range(10):
        used.step(rng.uniform(-1, 1, len(used.humanoid.actuators)))
    qpos = fresh.data.qpos.copy()
    qpos[2] += 0.05
    qvel = rng.normal(0, 0.5, model.nv)
    actions = rng.uniform(-1, 1, (5, len(fresh.humanoid.actuators)))
    for sim in (fresh, used):
        sim.set_state(qpos, qvel)
    np.testing.assert_array_equal(fresh.proprioception(), used.proprioception())
    for a in actions:
        fresh.step(a)
        used.step(a)
    np.testing.assert_array_equal(fresh.data.qpos, used.data.qpos)
