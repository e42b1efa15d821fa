"""The humanoid in any arena as a bare environment: action in, proprioception (and,
with vision, the 64×64 egocentric frame) out, fall detection. Tasks build on this."""
from __future__ import annotations

import mujoco
import numpy as np

from hvc_core.sim.physics import HumanoidSim
from hvc_core.sim.render import egocentric_camera


class WalkerEnv:
    def __init__(self, model: mujoco.MjModel, vision: bool = False, image_size: int = 64):
        self.sim = HumanoidSim(model)
        self.camera = egocentric_camera(model, self.sim.humanoid.camera_egocentric, image_size) if vision else None
        self._proprio = np.empty(self.sim.proprio_size, np.float32)
        self._image = np.empty((image_size, image_size, 3), np.uint8) if vision else None

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> dict:
        self.sim.set_state(qpos, qvel)
        return self.observation()

    def observation(self) -> dict:
        obs = {"proprioception": self.sim.proprioception(self._proprio).copy()}
        if self.camera is not None:
            obs["egocentric"] = self.camera.render(self.sim.data, out=self._image).copy()
        return obs

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        """One control step; returns the observation and whether the walker fell."""
        self.sim.step(action)
        return self.observation(), self.sim.fatal_contact()
