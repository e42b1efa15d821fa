"""Single-clip tracking environment (SPEC §4): the low-level trainer's world.

Observation = egocentric proprioception + normalized clip time (a sawtooth per gait cycle
for cyclic clips). Episodes start at a random reference time in the reference pose and
velocity, and end when a body other than hands/feet touches the ground, or at clip end
(cyclic clips: after `cycles_per_episode` loops). The reference is the clip resampled to
the control step, so reference frame k is the target after k control steps.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from hvc_core.mocap.clip import Clip, ReferencePoser
from hvc_core.sim.humanoid import CONTROL_TIMESTEP, floor_model
from hvc_core.sim.physics import HumanoidSim
from hvc_core.tracking.reward import RewardConfig, TrackingFeatures, tracking_reward


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    reward: RewardConfig = RewardConfig()
    cycles_per_episode: int = 4  # cyclic clips only


@dataclasses.dataclass
class StepResult:
    observation: np.ndarray
    reward: float
    done: bool
    terminated: bool  # True for a fall (fatal contact), False for clip end
    energies: dict
    frame: int


class TrackingEnv:
    """Tracks one reference clip with the position-controlled humanoid on a floor."""

    def __init__(self, clip: Clip, config: TrackingConfig = TrackingConfig(), seed: int = 0,
                 model=None):
        self.config = config
        self.sim = HumanoidSim(model if model is not None else floor_model())
        self.humanoid = self.sim.humanoid
        rate = 1.0 / CONTROL_TIMESTEP
        poser = ReferencePoser(self.sim.model)
        self.clip = clip if abs(clip.frame_rate - rate) < 1e-9 else clip.resampled(rate, poser)
        self.rng = np.random.default_rng(seed)
        self._n = self.clip.num_frames
        self._last_frame = self._n * config.cycles_per_episode if self.clip.cyclic else self._n - 1
        f = self.clip.features
        self._ref_q, self._ref_v = self.clip.qpos, self.clip.qvel
        self._ref_ee, self._ref_gyro, self._ref_vel = f["end_effectors"], f["gyro"], f["body_vel"]
        self.observation_size = self.sim.proprio_size + 1
        self.action_size = len(self.humanoid.actuator_joint)
        self.frame = 0
        self._obs = np.empty(self.observation_size, np.float32)

    # --- reference -------------------------------------------------------------------------
    def _index(self, frame: int) -> tuple[int, int]:
        """(frame within the clip, completed cycles) for an episode frame."""
        if self.clip.cyclic:
            return frame % self._n, frame // self._n
        return frame, 0

    def reference_qpos(self, frame: int) -> np.ndarray:
        k, c = self._index(frame)
        q = self._ref_q[k].copy()
        q[:3] += c * self.clip.cycle_displacement
        return q

    def reference_features(self, frame: int) -> TrackingFeatures:
        k, _ = self._index(frame)
        h = self.humanoid
        return TrackingFeatures(self._ref_q[k, h.joint_qpos], self._ref_v[k, h.joint_qvel],
                                self._ref_q[k, 3:7], self._ref_ee[k], self._ref_vel[k], self._ref_gyro[k])

    def walker_features(self) -> TrackingFeatures:
        h, d = self.humanoid, self.sim.data
        return TrackingFeatures(d.qpos[h.joint_qpos], d.qvel[h.joint_qvel], d.qpos[3:7],
                                self.sim.end_effectors_egocentric(), d.qvel[0:3],
                                d.sensordata[h.sensor_gyro])

    def clip_time(self, frame: int) -> float:
        """Normalized time input: frame/(T−1), or the sawtooth phase for cyclic clips."""
        if self.clip.cyclic:
            return (frame % self._n) / self._n
        return frame / max(self._n - 1, 1)

    @property
    def num_start_frames(self) -> int:
        """Start frames that leave at least one step to take."""
        return self._n if self.clip.cyclic else self._n - 1

    # --- episode ---------------------------------------------------------------------------
    def observation(self) -> np.ndarray:
        self.sim.proprioception(self._obs[:-1])
        self._obs[-1] = self.clip_time(self.frame)
        return self._obs.copy()

    def reset(self, start_frame: int | None = None) -> np.ndarray:
        """Start in the reference pose and velocity at a random (or given) reference time."""
        if start_frame is None:
            start_frame = int(self.rng.integers(0, self.num_start_frames))
        if not 0 <= start_frame < self.num_start_frames:
            raise ValueError(f"start_frame must be in [0, {self.num_start_frames}), got {start_frame}")
        self.frame = start_frame
        k, _ = self._index(start_frame)
        self.sim.set_state(self.reference_qpos(start_frame), self._ref_v[k])
        return self.observation()

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None, frame: int = 0) -> np.ndarray:
        """Place the humanoid in an arbitrary state (tests, analyses)."""
        self.frame = frame
        self.sim.set_state(qpos, qvel)
        return self.observation()

    def step(self, action: np.ndarray) -> StepResult:
        self.sim.step(np.clip(action, -1.0, 1.0))
        self.frame += 1
        reward, energies = tracking_reward(self.walker_features(), self.reference_features(self.frame),
                                           self.config.reward)
        fell = self.sim.fatal_contact()
        done = fell or self.frame >= self._last_frame
        return StepResult(self.observation(), reward, done, fell, energies, self.frame)
