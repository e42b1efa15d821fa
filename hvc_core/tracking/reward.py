"""The tracking reward of eqs. 1–2 (SPEC §3), as a pure function of walker and reference
features that also returns every energy term."""
from __future__ import annotations

import dataclasses

import numpy as np

TERMS = ("qpos", "qvel", "ori", "ee", "vel", "gyro")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    w_qpos: float = 5.0
    w_qvel: float = 1.0
    w_ori: float = 20.0
    w_ee: float = 2.0
    w_vel: float = 1.0
    w_gyro: float = 1.0
    beta: float = 10.0

    @property
    def w_total(self) -> float:
        return self.w_qpos + self.w_qvel + self.w_ori + self.w_ee + self.w_vel + self.w_gyro

    def weight(self, term: str) -> float:
        return getattr(self, f"w_{term}")


@dataclasses.dataclass
class TrackingFeatures:
    """What the reward compares, for the walker or the reference at one time."""

    joints_pos: np.ndarray  # (56,)
    joints_vel: np.ndarray  # (56,)
    root_quat: np.ndarray  # (4,) w, x, y, z (global)
    end_effectors: np.ndarray  # (4, 3) root-to-end-effector vectors in the root frame
    body_vel: np.ndarray  # (3,) global translational velocity of the root
    gyro: np.ndarray  # (3,) root angular velocity


def quat_log_distance(q: np.ndarray, q_ref: np.ndarray) -> float:
    """‖log(q · q_ref⁻¹)‖₂ of eq. 2: the norm of the quaternion logarithm of the relative
    rotation, which is half its rotation angle (in [0, π/2]); the same value as dm_control's
    `transformations.quat_dist`, made sign-invariant (q and −q are one rotation)."""
    # The scalar part of q · conj(q_ref) is the dot product; |·| picks the short way round.
    dot = min(1.0, abs(float(np.dot(q, q_ref))))
    return float(np.arccos(dot))


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _yaw_difference(q: np.ndarray, q_ref: np.ndarray) -> float:
    """yaw(q) − yaw(q_ref), wrapped into [−π, π)."""
    return float((_yaw(q) - _yaw(q_ref) + np.pi) % (2.0 * np.pi) - np.pi)


def heading_error(q: np.ndarray, q_ref: np.ndarray) -> float:
    """|yaw(q) − yaw(q_ref)| in [0, π], yaw being the heading of the root's x axis projected
    onto the ground: the heading part of the root orientation error.
    Not a reward term: a diagnostic, since no global heading reaches the policy (SPEC §4),
    so heading drift is the part of E_ori a tracker cannot see (a pure heading error ψ gives
    E_ori = ψ/2)."""
    return abs(_yaw_difference(q, q_ref))


def heading_offset(walker: TrackingFeatures, ref: TrackingFeatures) -> float:
    """The turn about the vertical, in [−π, π), that puts the walker's heading on the
    reference's (minus the signed heading error)."""
    return _yaw_difference(ref.root_quat, walker.root_quat)


def turned(walker: TrackingFeatures, angle: float) -> TrackingFeatures:
    """The walker turned about the vertical by `angle` (root orientation and global velocity
    rotated; joints, the egocentric end effectors and the root-frame gyro unchanged)."""
    c, s = np.cos(angle), np.sin(angle)
    w, x, y, z = walker.root_quat
    hw, hz = np.cos(angle / 2.0), np.sin(angle / 2.0)  # (hw, 0, 0, hz) ⊗ q: a turn about world z
    quat = np.array([hw * w - hz * z, hw * x - hz * y, hw * y + hz * x, hw * z + hz * w])
    v = walker.body_vel
    vel = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    return dataclasses.replace(walker, root_quat=quat, body_vel=vel)


def heading_aligned(walker: TrackingFeatures, ref: TrackingFeatures) -> TrackingFeatures:
    """The walker turned onto the reference's heading (`turned` by `heading_offset`): what
    the reward would see without heading drift, the one part of the error that no policy
    input shows. Not what RL trains on: a diagnostic, and what refine-ll's heading-aligned
    search scores."""
    return turned(walker, heading_offset(walker, ref))


def energies(walker: TrackingFeatures, ref: TrackingFeatures) -> dict[str, float]:
    """Every energy term of eq. 2 (before weighting)."""
    return {
        "qpos": float(np.mean(np.abs(walker.joints_pos - ref.joints_pos))),
        "qvel": float(np.mean(np.abs(walker.joints_vel - ref.joints_vel))),
        "ori": quat_log_distance(walker.root_quat, ref.root_quat),
        "ee": float(np.mean(np.linalg.norm(walker.end_effectors - ref.end_effectors, axis=-1))),
        "vel": 0.1 * float(np.mean(np.abs(walker.body_vel - ref.body_vel))),
        "gyro": 0.1 * float(np.linalg.norm(walker.gyro - ref.gyro)),
    }


def tracking_reward(walker: TrackingFeatures, ref: TrackingFeatures,
                    cfg: RewardConfig = RewardConfig()) -> tuple[float, dict[str, float]]:
    """r = exp(−β·E_total / w_total) ∈ (0, 1], and the energy terms with E_total."""
    e = energies(walker, ref)
    total = sum(cfg.weight(k) * e[k] for k in TERMS)
    e["total"] = total
    return float(np.exp(-cfg.beta * total / cfg.w_total)), e
