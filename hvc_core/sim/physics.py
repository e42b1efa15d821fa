"""The hot path: one control step of the humanoid and its egocentric proprioception.

`HumanoidSim.step` runs the SPEC's 6 physics substeps with raw `mujoco` calls, split as
mj_step2 / mj_step / mj_step1 so that positions, velocities and sensors in `data` are those
of the new state without an extra mj_forward (`physics_steps`). Proprioception is NumPy
indexing into `data`.
"""
from __future__ import annotations

import mujoco
import numpy as np

from hvc_core.sim.humanoid import N_SUBSTEPS, Humanoid


_NO_SENSORS = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


def physics_steps(model: mujoco.MjModel, data: mujoco.MjData, n: int, sensors: bool = True) -> None:
    """`n` physics steps from a state whose mj_step1 is done (dm_control's Physics.step
    split: mj_step2, then mj_step1 of the new state), computing sensors only where they are
    read: the acceleration stage of the last step (accelerometer, touch, torque) and the
    position/velocity stage of the new state. The intermediate states' sensors feed nothing
    in the dynamics, so the trajectory and the final `sensordata` are bit-identical to
    computing them all (tests/test_sim.py); it saves ~7–9 % of the physics' time.
    `sensors=False` skips them in the last step too (a substep whose sensors no one reads)."""
    flags = int(model.opt.disableflags)
    try:
        model.opt.disableflags = flags | _NO_SENSORS
        if n > 1:
            mujoco.mj_step2(model, data)  # step 1 ends
            if n > 2:
                mujoco.mj_step(model, data, n - 2)  # steps 2 … n−1
            mujoco.mj_step1(model, data)  # step n begins
        if sensors:
            model.opt.disableflags = flags
        mujoco.mj_step2(model, data)  # step n ends: the acceleration-stage sensors
        mujoco.mj_step1(model, data)  # the new state: position- and velocity-stage sensors
    finally:
        model.opt.disableflags = flags


class HumanoidSim:
    """A model, its data and the walker's index tables; one instance per environment."""

    def __init__(self, model: mujoco.MjModel, humanoid: Humanoid | None = None):
        self.model = model
        self.data = mujoco.MjData(model)
        self.humanoid = humanoid or Humanoid.from_model(model)
        h = self.humanoid
        nj = h.num_joints
        n_app = len(h.appendage_bodies)
        # Layout of the proprioception vector, fixed for the lifetime of the sim.
        sizes = {"joints_pos": nj, "joints_vel": nj, "appendages_pos": 3 * n_app,
                 "velocimeter": 3, "gyro": 3, "accelerometer": 3, "world_zaxis": 3}
        self.proprio_slices, start = {}, 0
        for k, n in sizes.items():
            self.proprio_slices[k] = slice(start, start + n)
            start += n
        self.proprio_size = start
        mujoco.mj_forward(model, self.data)

    # Typical spread of each proprioceptive group in motion (used as a floor under the
    # standard deviation of reference states when normalising policy inputs).
    PROPRIO_SCALE = {"joints_pos": 0.3, "joints_vel": 3.0, "appendages_pos": 0.1, "velocimeter": 1.0,
                     "gyro": 1.5, "accelerometer": 5.0, "world_zaxis": 0.2}

    def proprio_scale(self) -> np.ndarray:
        out = np.empty(self.proprio_size, np.float32)
        for k, s in self.proprio_slices.items():
            out[s] = self.PROPRIO_SCALE[k]
        return out

    # --- state -----------------------------------------------------------------------------
    def set_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Set the walker's generalized state (root + joints) and recompute derived quantities.
        The actuators are set to hold the new pose and the solver's warm start is cleared, so
        what follows (from the first accelerometer reading on, which sees actuator forces)
        depends on the state alone, not on what this simulator ran before: episodes are
        reproducible one by one."""
        d, h = self.data, self.humanoid
        d.qpos[:] = qpos
        d.qvel[:] = 0.0 if qvel is None else qvel
        d.act[:] = 0.0
        d.ctrl[h.actuators] = h.pose_to_ctrl(d.qpos[h.joint_qpos])
        d.qacc_warmstart[:] = 0.0
        d.time = 0.0
        mujoco.mj_forward(self.model, d)

    # --- dynamics --------------------------------------------------------------------------
    def step(self, ctrl: np.ndarray) -> None:
        """One control step (N_SUBSTEPS physics steps) with the given normalized action."""
        m, d = self.model, self.data
        d.ctrl[self.humanoid.actuators] = ctrl
        physics_steps(m, d, N_SUBSTEPS)

    # --- observation -----------------------------------------------------------------------
    def proprioception(self, out: np.ndarray | None = None) -> np.ndarray:
        """Egocentric proprioception (SPEC §1) as one float32 vector; see `proprio_slices`."""
        h, d, s = self.humanoid, self.data, self.proprio_slices
        if out is None:
            out = np.empty(self.proprio_size, np.float32)
        rot = d.xmat[h.root_body].reshape(3, 3)
        out[s["joints_pos"]] = d.qpos[h.joint_qpos]
        out[s["joints_vel"]] = d.qvel[h.joint_qvel]
        out[s["appendages_pos"]] = ((d.xpos[h.appendage_bodies] - d.xpos[h.root_body]) @ rot).ravel()
        out[s["velocimeter"]] = d.sensordata[h.sensor_velocimeter]
        out[s["gyro"]] = d.sensordata[h.sensor_gyro]
        out[s["accelerometer"]] = d.sensordata[h.sensor_accelerometer]
        out[s["world_zaxis"]] = rot[2]
        return out

    def end_effectors_egocentric(self) -> np.ndarray:
        """Root-to-end-effector vectors in the root frame, (4, 3)."""
        h, d = self.humanoid, self.data
        rot = d.xmat[h.root_body].reshape(3, 3)
        return (d.xpos[h.end_effector_bodies] - d.xpos[h.root_body]) @ rot

    def fatal_contact(self) -> bool:
        return self.humanoid.fatal_contact(self.data)
