"""The two bodies that act in the tasks (SPEC §6): dm_control's position-controlled CMU
humanoid and its rolling ball with a head (`jumping_ball.RollingBallWithHead`, the paper's
"rolling ball" baseline).

A body builds its dm_control walker (for the task's MJCF) and, once the task's model is
compiled, binds to it: `bind(model)` returns a `BodySim` with the fast step (raw
`mj_step`), egocentric proprioception as NumPy indexing, its root, camera and the geoms
that may touch the ground (dm_control's `ground_contact_geoms`).
"""
from __future__ import annotations

import mujoco
import numpy as np

from hvc_core.sim.humanoid import N_SUBSTEPS, PREFIX
from hvc_core.sim.physics import HumanoidSim, physics_steps


def _walker_geoms(model: mujoco.MjModel, root_body: int) -> np.ndarray:
    """(ngeom,) bool: geoms of bodies in the subtree of `root_body`."""
    inside = np.zeros(model.nbody, bool)
    for b in range(model.nbody):
        p = b
        while p > 0 and p != root_body:
            p = model.body_parentid[p]
        inside[b] = p == root_body
    return inside[model.geom_bodyid]


def _body_id(model, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PREFIX + name)
    if i < 0:
        raise KeyError(f"model has no body {PREFIX + name!r}")
    return i


class BodySim:
    """A body bound to one compiled task model: step, proprioception, geoms and camera."""

    name: str
    model: mujoco.MjModel
    data: mujoco.MjData
    root_body: int
    camera: int
    walker_geom_mask: np.ndarray  # (ngeom,) geoms of the walker
    nonfoot_geom_mask: np.ndarray  # walker geoms whose ground contact is disallowed
    end_effector_bodies: np.ndarray
    action_size: int
    proprio_size: int

    def step(self, action: np.ndarray, substep_hook=None) -> None:
        """One control step; `substep_hook(data)` (if given) runs after every physics step,
        as composer's `after_substep` does (mj_step2/mj_step1 split as dm_control's
        Physics.step, so each state's positions, contacts and sensors are current)."""
        m, d = self.model, self.data
        self.set_action(action)
        if substep_hook is None:
            physics_steps(m, d, N_SUBSTEPS)
            return
        for i in range(N_SUBSTEPS):  # hooks read contacts and positions, never sensors
            physics_steps(m, d, 1, sensors=i == N_SUBSTEPS - 1)
            substep_hook(d)

    def set_action(self, action: np.ndarray) -> None:
        raise NotImplementedError

    def proprioception(self) -> np.ndarray:
        raise NotImplementedError

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        raise NotImplementedError


class HumanoidSim56(BodySim):
    """The CMU humanoid in a task model, on hvc's fast `HumanoidSim`."""

    name = "humanoid"

    def __init__(self, model: mujoco.MjModel):
        self.sim = HumanoidSim(model)
        h = self.sim.humanoid
        self.humanoid = h
        self.model, self.data = model, self.sim.data
        self.root_body = h.root_body
        self.camera = h.camera_egocentric
        self.walker_geom_mask = h.walker_geom_mask
        feet = _walker_geoms(model, _body_id(model, "lfoot")) | _walker_geoms(model, _body_id(model, "rfoot"))
        self.nonfoot_geom_mask = h.walker_geom_mask & ~feet
        self.end_effector_bodies = h.end_effector_bodies
        self.action_size = len(h.actuators)
        self.proprio_size = self.sim.proprio_size
        self._proprio = np.empty(self.proprio_size, np.float32)

    def set_action(self, action):
        self.data.ctrl[self.humanoid.actuators] = np.clip(action, -1.0, 1.0)

    def proprioception(self):
        return self.sim.proprioception(self._proprio).copy()

    def set_state(self, qpos, qvel):
        self.sim.set_state(qpos, qvel)


class BallSim(BodySim):
    """dm_control's rolling ball with head: roll and steer actuators; proprioception is its
    hinge angles and velocities, velocimeter, gyro, accelerometer and the world z-axis in
    the head frame (its slide joints are global positions, which no policy sees)."""

    name = "ball"

    def __init__(self, model: mujoco.MjModel):
        self.model, self.data = model, mujoco.MjData(model)
        self.root_body = _body_id(model, "head_body")
        self.camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, PREFIX + "egocentric")
        top = _body_id(model, "")
        self.walker_geom_mask = _walker_geoms(model, top)
        shell = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, PREFIX + "shell")
        self.nonfoot_geom_mask = self.walker_geom_mask.copy()
        self.nonfoot_geom_mask[shell] = False
        self.end_effector_bodies = np.array([self.root_body])
        name = lambda kind, i: mujoco.mj_id2name(model, kind, i) or ""
        self.actuators = np.array([a for a in range(model.nu) if name(mujoco.mjtObj.mjOBJ_ACTUATOR, a).startswith(PREFIX)])
        hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
                  and name(mujoco.mjtObj.mjOBJ_JOINT, j).startswith(PREFIX)]
        self.slides = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
                       and name(mujoco.mjtObj.mjOBJ_JOINT, j).startswith(PREFIX)]
        self.hinge_qpos, self.hinge_qvel = model.jnt_qposadr[hinges], model.jnt_dofadr[hinges]
        sensors = []
        for s in ("sensor_torso_vel", "sensor_torso_gyro", "sensor_torso_accel"):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, PREFIX + s)
            sensors.extend(range(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i]))
        self.sensors = np.array(sensors)
        self.walker_qpos = np.r_[model.jnt_qposadr[self.slides], self.hinge_qpos]
        self.walker_qvel = np.r_[model.jnt_dofadr[self.slides], self.hinge_qvel]
        self.action_size = len(self.actuators)
        self.proprio_size = 2 * len(hinges) + len(sensors) + 3
        mujoco.mj_forward(model, self.data)

    def set_action(self, action):
        self.data.ctrl[self.actuators] = np.clip(action, -1.0, 1.0)

    def proprioception(self):
        d = self.data
        z = d.xmat[self.root_body].reshape(3, 3)[2]
        return np.concatenate([d.qpos[self.hinge_qpos], d.qvel[self.hinge_qvel], d.sensordata[self.sensors], z]).astype(np.float32)

    def set_state(self, qpos, qvel):
        d = self.data
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.act[:] = 0.0
        d.ctrl[:] = 0.0
        d.qacc_warmstart[:] = 0.0
        d.time = 0.0
        mujoco.mj_forward(self.model, d)


class Body:
    """A body kind: builds its dm_control walker and binds to compiled models."""

    def __init__(self, name: str):
        if name not in BODIES:
            raise ValueError(f"unknown body {name!r} (valid: {', '.join(BODIES)})")
        self.name = name

    def build_walker(self):
        if self.name == "humanoid":
            from dm_control.locomotion.walkers import cmu_humanoid
            return cmu_humanoid.CMUHumanoidPositionControlled()
        from dm_control.locomotion.walkers import jumping_ball
        return jumping_ball.RollingBallWithHead()

    def bind(self, model: mujoco.MjModel) -> BodySim:
        return HumanoidSim56(model) if self.name == "humanoid" else BallSim(model)


BODIES = ("humanoid", "ball")
