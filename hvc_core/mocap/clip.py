"""Reference clips: retargeted poses at a fixed rate, their finite-difference velocities,
the features that need the humanoid posed, and gait-cycle isolation for cyclic clips (SPEC §2).
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hvc_core.sim.humanoid import Humanoid
from hvc_core.sim.physics import HumanoidSim


@dataclasses.dataclass(frozen=True)
class CycleConfig:
    min_period_s: float = 0.45
    max_period_s: float = 1.6
    max_mismatch: float = 0.06  # RMS pose difference (rad) between the cycle's ends
    max_turn_deg: float = 30.0  # heading change over one cycle above which a clip is not cyclic
    min_joint_speed: float = 0.25  # mean |joint velocity| (rad/s) below which a clip is static


@dataclasses.dataclass
class Clip:
    """One reference clip on the humanoid. Arrays are per frame at `frame_rate`."""

    id: str
    source: str
    category: str
    frame_rate: float
    qpos: np.ndarray  # (T, nq): root position, root quaternion (w, x, y, z), joint angles
    qvel: np.ndarray  # (T, nv): root linear velocity (world), root angular velocity (local), joints
    cyclic: bool = False
    cycle_displacement: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    source_frames: tuple[int, int] = (0, 0)  # frame range of the (resampled) source used
    fit_error_mean: float = float("nan")
    fit_error_max: float = float("nan")
    fit_error_per_frame: np.ndarray | None = None
    features: dict = dataclasses.field(default_factory=dict)  # filled by `pose_features`

    @property
    def num_frames(self) -> int:
        return self.qpos.shape[0]

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.frame_rate

    def summary(self) -> dict:
        return {"id": self.id, "source": self.source, "category": self.category,
                "frames": self.num_frames, "frame_rate": self.frame_rate,
                "duration_s": round(self.duration_s, 4), "cyclic": bool(self.cyclic),
                "fit_error_mean_m": round(float(self.fit_error_mean), 5),
                "fit_error_max_m": round(float(self.fit_error_max), 5),
                # mean |joint velocity| over frames and joints (the free root's 6 dofs left out)
                "mean_joint_speed_rad_s": round(float(np.abs(self.qvel[:, 6:]).mean()), 3)}

    def resampled(self, rate: float, poser: "ReferencePoser") -> "Clip":
        """The same motion at another frame rate (poses interpolated, velocities and features
        re-derived). Cyclic clips interpolate across the loop seam."""
        n = self.num_frames
        src_t = np.arange(n) / self.frame_rate
        qpos = self.qpos
        if self.cyclic:  # append the first frame one cycle later so the seam interpolates
            nxt = qpos[:1].copy()
            nxt[0, :3] += self.cycle_displacement
            qpos = np.concatenate([qpos, nxt])
            src_t = np.arange(n + 1) / self.frame_rate
            end = n / self.frame_rate
            new_t = np.arange(int(np.floor(end * rate + 1e-6))) / rate
        else:
            new_t = np.arange(int(np.floor(src_t[-1] * rate + 1e-6)) + 1) / rate
        new = interpolate_qpos(src_t, qpos, new_t)
        clip = dataclasses.replace(self, frame_rate=rate, qpos=new, features={},
                                   fit_error_per_frame=None)
        clip.qvel = finite_difference_qvel(poser.model, new, 1.0 / rate,
                                           self.cycle_displacement if self.cyclic else None)
        clip.features = poser.features(clip.qpos, clip.qvel)
        return clip


def interpolate_qpos(src_t: np.ndarray, qpos: np.ndarray, new_t: np.ndarray) -> np.ndarray:
    """Linear interpolation of positions and joint angles, slerp of the root quaternion."""
    out = np.empty((len(new_t), qpos.shape[1]))
    for c in list(range(3)) + list(range(7, qpos.shape[1])):
        out[:, c] = np.interp(new_t, src_t, qpos[:, c])
    rots = Rotation.from_quat(qpos[:, [4, 5, 6, 3]])
    q = Slerp(src_t, rots)(np.clip(new_t, src_t[0], src_t[-1])).as_quat()
    out[:, 3:7] = q[:, [3, 0, 1, 2]]
    return out


def finite_difference_qvel(model: mujoco.MjModel, qpos: np.ndarray, dt: float,
                           cycle_displacement: np.ndarray | None = None) -> np.ndarray:
    """Central differences of poses (one-sided at the ends; periodic for cyclic clips).

    Uses mj_differentiatePos, so root angular velocity is in the root frame (like qvel and
    the gyro) and root linear velocity in the world frame.
    """
    n = len(qpos)
    if cycle_displacement is not None and n > 1:
        before = qpos[-1:].copy()
        before[0, :3] -= cycle_displacement
        after = qpos[:1].copy()
        after[0, :3] += cycle_displacement
        ext = np.concatenate([before, qpos, after])
        lo, hi, span = np.arange(0, n), np.arange(2, n + 2), np.full(n, 2.0)
    else:
        ext = qpos
        lo = np.clip(np.arange(n) - 1, 0, n - 1)
        hi = np.clip(np.arange(n) + 1, 0, n - 1)
        span = (hi - lo).astype(float)
    qvel = np.zeros((n, model.nv))
    for t in range(n):
        if span[t] > 0:
            mujoco.mj_differentiatePos(model, qvel[t], span[t] * dt, ext[lo[t]], ext[hi[t]])
    return qvel


class ReferencePoser:
    """Computes reference features by setting the humanoid to each reference state."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.sim = HumanoidSim(model)

    @property
    def humanoid(self) -> Humanoid:
        return self.sim.humanoid

    def features(self, qpos: np.ndarray, qvel: np.ndarray) -> dict:
        h, d = self.humanoid, self.sim.data
        n = len(qpos)
        bodies = np.array(sorted(h.body_ids.values()))
        out = {"body_pos": np.empty((n, len(bodies), 3)),
               "end_effectors": np.empty((n, len(h.end_effector_bodies), 3)),
               "appendages": np.empty((n, len(h.appendage_bodies), 3)),
               "velocimeter": np.empty((n, 3)), "gyro": np.empty((n, 3)),
               "body_vel": np.empty((n, 3))}
        for t in range(n):
            self.sim.set_state(qpos[t], qvel[t])
            rot = d.xmat[h.root_body].reshape(3, 3)
            out["body_pos"][t] = d.xpos[bodies]
            out["end_effectors"][t] = (d.xpos[h.end_effector_bodies] - d.xpos[h.root_body]) @ rot
            out["appendages"][t] = (d.xpos[h.appendage_bodies] - d.xpos[h.root_body]) @ rot
            out["velocimeter"][t] = d.sensordata[h.sensor_velocimeter]
            out["gyro"][t] = d.sensordata[h.sensor_gyro]
            out["body_vel"][t] = qvel[t, h.root_qvel][:3]
        return out


def _heading(quat_wxyz: np.ndarray) -> np.ndarray:
    """Yaw of the humanoid's forward axis for each root quaternion."""
    r = Rotation.from_quat(quat_wxyz[:, [1, 2, 3, 0]])
    fwd = r.apply(np.array([0.0, 0.0, 1.0]))  # the CMU body's local z points forward
    return np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))


def find_cycle(qpos: np.ndarray, qvel: np.ndarray, humanoid: Humanoid, rate: float,
               cfg: CycleConfig = CycleConfig()) -> tuple[int, int, float] | None:
    """(start, end, mismatch) of the best single gait cycle, or None if the clip is not cyclic.

    The cycle is the frame pair, at least `min_period_s` apart, whose heading-free poses
    (joint angles, root height, root tilt) match best; the shortest near-best pair wins so
    that two cycles are not taken for one.
    """
    n = len(qpos)
    if np.abs(qvel[:, humanoid.joint_qvel]).mean() < cfg.min_joint_speed:
        return None
    zaxis = Rotation.from_quat(qpos[:, [4, 5, 6, 3]]).inv().apply(np.array([0.0, 0.0, 1.0]))
    feats = np.concatenate([qpos[:, humanoid.joint_qpos], qpos[:, 2:3] * 5, zaxis * 2], axis=1)
    lo, hi = int(round(cfg.min_period_s * rate)), int(round(cfg.max_period_s * rate))
    speed = np.abs(qvel[:, humanoid.joint_qvel]).mean(axis=1)
    cum = np.concatenate([[0.0], np.cumsum(speed)])
    best = []
    for i in range(n):
        for j in range(i + lo, min(i + hi, n - 1) + 1):
            if (cum[j] - cum[i]) / (j - i) < cfg.min_joint_speed:
                continue  # a still stretch (e.g. standing before a jump) is not a gait cycle
            d = float(np.sqrt(np.mean((feats[i] - feats[j]) ** 2)))
            best.append((d, j - i, i, j))
    if not best:
        return None
    d_min = min(b[0] for b in best)
    near = [b for b in best if b[0] <= 1.15 * d_min + 1e-9]
    d, _, i, j = min(near, key=lambda b: (b[1], b[0]))
    heading = _heading(qpos[:, 3:7])
    turn = np.degrees(abs(heading[j] - heading[i]))
    if d > cfg.max_mismatch or turn > cfg.max_turn_deg:
        return None
    return i, j, d


def blend_cycle(qpos: np.ndarray, start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
    """One seamless loop from frames [start, end): the mismatch between frame `end` and
    `start` is removed by a weighted linear blend that grows from 0 at the start to 1 at the
    end. Returns the cycle's poses and its root displacement per cycle (horizontal)."""
    cyc = qpos[start:end].copy()
    n = end - start
    w = np.arange(n) / n
    last, first = qpos[end], qpos[start]
    cyc[:, 7:] -= w[:, None] * (last[7:] - first[7:])
    cyc[:, 2] -= w * (last[2] - first[2])
    r_first = Rotation.from_quat(first[[4, 5, 6, 3]])
    r_last = Rotation.from_quat(last[[4, 5, 6, 3]])
    err = (r_last * r_first.inv()).as_rotvec()  # world-frame rotation from first to last
    rots = Rotation.from_quat(cyc[:, [4, 5, 6, 3]])
    fixed = Rotation.from_rotvec(-w[:, None] * err) * rots
    q = fixed.as_quat()
    cyc[:, 3:7] = q[:, [3, 0, 1, 2]]
    disp = np.zeros(3)
    disp[:2] = last[:2] - first[:2]
    return cyc, disp
