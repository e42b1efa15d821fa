"""Single-clip tracking environment (SPEC §4): the low-level trainer's world.

Observation = egocentric proprioception + normalized clip time (a sawtooth per gait cycle
for cyclic clips) + any controller inputs. Episodes start at a random reference time in the
reference pose and velocity, and end when a body other than hands/feet touches the ground,
or at clip end (cyclic clips: after `cycles_per_episode` loops). The reference is the clip
resampled to the control step, so reference frame k is the target after k control steps.

At reset the env lays out the episode's reference as arrays (`EpisodeReference`); the
steerable and switching controllers only change how that reference is built.

Handover starts (optional, not the paper's): a share of the episodes begins in a state that
another skill left the walker in (`handover`, e.g. `hvc_core.skills.handover.HandoverStarts`),
with this clip's reference laid out from the walker's root position and heading at a random
start time: what a cold switch into the clip (a control fragment) hands the policy.
"""
from __future__ import annotations

import contextlib
import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from hvc_core.mocap.clip import Clip, ReferencePoser
from hvc_core.sim.humanoid import CONTROL_TIMESTEP, floor_model
from hvc_core.sim.physics import HumanoidSim
from hvc_core.tracking.reward import (RewardConfig, TrackingFeatures, heading_aligned, heading_offset, tracking_reward,
                                      turned)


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


@dataclasses.dataclass
class EpisodeReference:
    """Per-step reference of one episode; index 0 is the start state."""

    qpos: np.ndarray
    qvel: np.ndarray
    end_effectors: np.ndarray
    gyro: np.ndarray
    body_vel: np.ndarray
    phase: np.ndarray  # the normalized time input
    inputs: np.ndarray  # extra policy inputs (turn rate, behaviour one-hot …), (N+1, k)

    def __len__(self) -> int:
        return len(self.qpos)


def clip_phase(clip: Clip, frames):
    """The policy's normalized time input at clip frames: frame/(T−1), or for a cyclic clip
    the sawtooth phase (frame mod T)/T."""
    if clip.cyclic:
        return (frames % clip.num_frames) / clip.num_frames
    return frames / max(clip.num_frames - 1, 1)


def loop_clip(clip: Clip, start: int, n_frames: int) -> dict[str, np.ndarray]:
    """Frames start..start+n_frames−1 of a clip, looping cyclic clips with their displacement."""
    idx = np.arange(start, start + n_frames)
    k = idx % clip.num_frames if clip.cyclic else idx
    cycles = idx // clip.num_frames if clip.cyclic else np.zeros_like(idx)
    qpos = clip.qpos[k].copy()
    qpos[:, :3] += cycles[:, None] * clip.cycle_displacement
    f = clip.features
    phase = np.asarray(clip_phase(clip, k))
    return {"qpos": qpos, "qvel": clip.qvel[k], "end_effectors": f["end_effectors"][k], "gyro": f["gyro"][k],
            "body_vel": f["body_vel"][k], "phase": phase.astype(np.float64), "k": k}


def root_heading(quat_wxyz: np.ndarray) -> float:
    """Yaw of the root's forward axis (its local z, as the CMU humanoid faces)."""
    fwd = Rotation.from_quat(np.asarray(quat_wxyz)[[1, 2, 3, 0]]).apply([0.0, 0.0, 1.0])
    return float(np.arctan2(fwd[1], fwd[0]))


def rotate_reference(d: dict, yaw: np.ndarray, origin: np.ndarray, new_origin: np.ndarray,
                     yaw_rate: np.ndarray | None = None) -> dict:
    """Rotate a reference segment (qpos, qvel, body_vel, gyro) about z by a per-frame yaw,
    re-integrating root positions from the segment's own displacements so that the path
    bends with the heading; it starts at `new_origin` (height: shifted by its z − origin's)."""
    q = d["qpos"].copy()
    rz = Rotation.from_rotvec(np.outer(yaw, [0.0, 0.0, 1.0]))
    steps = np.diff(d["qpos"][:, :3], axis=0, prepend=d["qpos"][:1, :3])
    steps[:, 2] = 0.0
    rotated = rz.apply(steps)
    xy = new_origin[:2] + np.cumsum(rotated, axis=0)[:, :2]
    q[:, :2] = xy
    q[:, 2] = d["qpos"][:, 2] - origin[2] + new_origin[2]
    root = Rotation.from_quat(d["qpos"][:, [4, 5, 6, 3]])
    new_root = rz * root
    q[:, 3:7] = new_root.as_quat()[:, [3, 0, 1, 2]]
    qvel = d["qvel"].copy()
    qvel[:, :3] = rz.apply(d["qvel"][:, :3])
    body_vel = rz.apply(d["body_vel"])
    gyro = d["gyro"].copy()
    if yaw_rate is not None:  # extra turning, seen in the root frame
        gyro = gyro + new_root.inv().apply(np.outer(yaw_rate, [0.0, 0.0, 1.0]))
        qvel[:, 3:6] = d["qvel"][:, 3:6] + new_root.inv().apply(np.outer(yaw_rate, [0.0, 0.0, 1.0]))
    return {**d, "qpos": q, "qvel": qvel, "body_vel": body_vel, "gyro": gyro}


def anchored_reference(ref: EpisodeReference, position_xy: np.ndarray, heading: float) -> EpisodeReference:
    """The reference moved and turned about z so that it starts at `position_xy` facing
    `heading`, its heights, joint angles and egocentric features as they were."""
    origin = ref.qpos[0, :3]
    yaw = np.full(len(ref), heading - root_heading(ref.qpos[0, 3:7]))
    d = rotate_reference({"qpos": ref.qpos, "qvel": ref.qvel, "body_vel": ref.body_vel, "gyro": ref.gyro}, yaw,
                         origin, np.array([position_xy[0], position_xy[1], origin[2]]))
    return dataclasses.replace(ref, qpos=d["qpos"], qvel=d["qvel"], body_vel=d["body_vel"])


class TrackingEnv:
    """Tracks one reference clip with the position-controlled humanoid on a floor."""

    num_inputs = 0  # extra policy inputs beyond proprioception and time

    def __init__(self, clip: Clip, config: TrackingConfig = TrackingConfig(), seed: int = 0,
                 model=None, start_frames: list[int] | None = None):
        self.config = config
        self.sim = HumanoidSim(model if model is not None else floor_model())
        self.humanoid = self.sim.humanoid
        rate = 1.0 / CONTROL_TIMESTEP
        self.poser = ReferencePoser(self.sim.model)
        self.clip = clip if abs(clip.frame_rate - rate) < 1e-9 else clip.resampled(rate, self.poser)
        self.rng = np.random.default_rng(seed)
        self._n = self.clip.num_frames
        self.observation_size = self.sim.proprio_size + 1 + self.num_inputs
        self.action_size = len(self.humanoid.actuator_joint)
        self.frame = self.start_frame = 0
        self.ref: EpisodeReference | None = None
        self._obs = np.empty(self.observation_size, np.float32)
        self.start_frames = np.arange(self.num_start_frames) if start_frames is None else np.asarray(start_frames)
        self._saved = None  # scratch MjData of `peek`
        # Handover starts: an object with `fraction` and `sample(rng) -> (qpos, qvel) | None`
        self.handover = None
        self.handed_over = False  # whether this episode began as a handover

    # --- the episode's reference -----------------------------------------------------------
    @property
    def last_frame(self) -> int:
        return self._n * self.config.cycles_per_episode if self.clip.cyclic else self._n - 1

    @property
    def num_start_frames(self) -> int:
        """Start frames that leave at least one step to take."""
        return self._n if self.clip.cyclic else self._n - 1

    def episode_reference(self, start_frame: int) -> EpisodeReference:
        """The reference from `start_frame` to the clip end (override for controllers)."""
        d = loop_clip(self.clip, start_frame, self.last_frame - start_frame + 1)
        return EpisodeReference(d["qpos"], d["qvel"], d["end_effectors"], d["gyro"], d["body_vel"], d["phase"],
                                np.zeros((len(d["qpos"]), 0)))

    def _t(self, frame: int) -> int:
        return frame - self.start_frame

    def reference_qpos(self, frame: int) -> np.ndarray:
        return self.ref.qpos[self._t(frame)]

    def reference_features(self, frame: int) -> TrackingFeatures:
        t, h, r = self._t(frame), self.humanoid, self.ref
        return TrackingFeatures(r.qpos[t, h.joint_qpos], r.qvel[t, h.joint_qvel], r.qpos[t, 3:7],
                                r.end_effectors[t], r.body_vel[t], r.gyro[t])

    def walker_features(self) -> TrackingFeatures:
        h, d = self.humanoid, self.sim.data
        return TrackingFeatures(d.qpos[h.joint_qpos], d.qvel[h.joint_qvel], d.qpos[3:7],
                                self.sim.end_effectors_egocentric(), d.qvel[0:3],
                                d.sensordata[h.sensor_gyro])

    def heading_offset(self) -> float:
        """The turn that puts the walker onto the reference's heading now (`heading_offset`)."""
        return heading_offset(self.walker_features(), self.reference_features(self.frame))

    def heading_aligned_reward(self, turn: float | None = None) -> float:
        """The tracking reward of the current state with the walker turned onto the reference's
        heading (`heading_aligned`): the reward without the heading drift no input shows. With
        `turn`, the walker is turned by that angle instead (e.g. the offset of an earlier step,
        which leaves the heading error added since)."""
        walker, ref = self.walker_features(), self.reference_features(self.frame)
        aligned = heading_aligned(walker, ref) if turn is None else turned(walker, turn)
        return tracking_reward(aligned, ref, self.config.reward)[0]

    def clip_time(self, frame: int) -> float:
        """Normalized time input: frame/(T−1), or the sawtooth phase for cyclic clips."""
        return float(self.ref.phase[self._t(frame)])

    def reference_dataset(self) -> tuple[np.ndarray, np.ndarray]:
        """(s*_t, a*_{t+1}) for every start frame: the observation in the reference state and
        the normalized action that targets the next reference pose (pre-training data)."""
        obs, act = [], []
        for f in range(self.num_start_frames):
            obs.append(self.reset(start_frame=f))
            act.append(self.humanoid.pose_to_ctrl(self.reference_qpos(f + 1)[self.humanoid.joint_qpos]))
        return np.array(obs), np.array(act, np.float32)

    def perturbed_dataset(self, episodes: int, noise: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """States visited by the noisy open-loop reference (a*_{t+1} + σ·ε), labelled with a*_{t+1}:
        pre-training data that covers the neighbourhood of the reference, not just its states."""
        rng = np.random.default_rng(seed)
        obs, act = [], []
        for _ in range(episodes):
            o = self.reset()
            while True:
                target = self.humanoid.pose_to_ctrl(self.reference_qpos(self.frame + 1)[self.humanoid.joint_qpos])
                obs.append(o)
                act.append(target)
                res = self.step(target + noise * rng.normal(size=self.action_size))
                o = res.observation
                if res.done:
                    break
        return np.array(obs), np.array(act, np.float32)

    @property
    def episode_budget(self) -> int:
        """Steps from the episode's start to its end (denominator of fraction tracked)."""
        return len(self.ref) - 1 if self.ref is not None else self.last_frame

    # --- episode ---------------------------------------------------------------------------
    def observation(self) -> np.ndarray:
        p = self.sim.proprio_size
        self.sim.proprioception(self._obs[:p])
        t = self._t(self.frame)
        self._obs[p] = self.ref.phase[t]
        self._obs[p + 1:] = self.ref.inputs[t]
        return self._obs.copy()

    def reset(self, start_frame: int | None = None) -> np.ndarray:
        """Start in the reference pose and velocity at a random (or given) reference time."""
        self.handed_over = False
        if start_frame is None:
            start_frame = int(self.rng.choice(self.start_frames))
            if self.handover is not None and self.rng.random() < self.handover.fraction:
                state = self.handover.sample(self.rng)
                if state is not None:  # None: the other skill fell before handing over
                    return self.reset_into(state[0], state[1], start_frame)
        if not 0 <= start_frame < self.num_start_frames:
            raise ValueError(f"start_frame must be in [0, {self.num_start_frames}), got {start_frame}")
        self.frame = self.start_frame = start_frame
        self.ref = self.episode_reference(start_frame)
        self.sim.set_state(self.ref.qpos[0], self.ref.qvel[0])
        return self.observation()

    def reset_into(self, qpos: np.ndarray, qvel: np.ndarray, start_frame: int) -> np.ndarray:
        """Start from a state the walker is already in (another skill's), tracking this clip
        from `start_frame` with its reference placed at the walker's root position and
        heading: a cold switch into the clip at that time."""
        if not 0 <= start_frame < self.num_start_frames:
            raise ValueError(f"start_frame must be in [0, {self.num_start_frames}), got {start_frame}")
        self.frame = self.start_frame = start_frame
        self.ref = anchored_reference(self.episode_reference(start_frame), qpos[:2], root_heading(qpos[3:7]))
        self.sim.set_state(qpos, qvel)
        self.handed_over = True
        return self.observation()

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray | None = None, frame: int = 0) -> np.ndarray:
        """Place the humanoid in an arbitrary state (tests, analyses)."""
        self.frame = self.start_frame = frame
        self.ref = self.episode_reference(frame)
        self.sim.set_state(qpos, qvel)
        return self.observation()

    @contextlib.contextmanager
    def peeking(self):
        """Whatever is stepped or read inside the block, the env is put back as it was on
        leaving it (for searches over actions; the whole simulator state is copied and
        restored)."""
        m, d = self.sim.model, self.sim.data
        if self._saved is None:
            self._saved = mujoco.MjData(m)
        mujoco.mj_copyData(self._saved, m, d)
        frame = self.frame
        try:
            yield self
        finally:
            mujoco.mj_copyData(d, m, self._saved)
            self.frame = frame

    def peek(self, action: np.ndarray) -> StepResult:
        """What `step(action)` would give from the current state, leaving the env as it was."""
        with self.peeking():
            return self.step(action)

    def step(self, action: np.ndarray) -> StepResult:
        self.sim.step(np.clip(action, -1.0, 1.0))
        self.frame += 1
        reward, energies = tracking_reward(self.walker_features(), self.reference_features(self.frame),
                                           self.config.reward)
        fell = self.sim.fatal_contact()
        done = fell or self._t(self.frame) >= len(self.ref) - 1
        return StepResult(self.observation(), reward, done, fell, energies, self.frame)
