"""Retargeting BVH motion onto the humanoid by inverse kinematics on body positions (SPEC §2).

Pipeline for one clip:
1. Per-segment retargeting of the skeleton: every bone chain between two mapped BVH joints
   is scaled and minimally rotated so that in the rest pose it spans the humanoid's segment
   (subjects differ in proportions, and the cgspeed shoulders sit ~15 cm lower relative to
   the hips than the humanoid's); root translation is scaled by the leg-length ratio.
2. Axis change (BVH is Y-up, MuJoCo Z-up), a vertical shift that puts the feet on the floor,
   and resampling of the joint positions to the output frame rate.
3. Frame by frame, a bounded damped Gauss–Newton (Levenberg–Marquardt) solve for root pose
   and the 56 joint angles: joint limits are handled inside the solver (an active set fixes
   joints pushed against a bound), and the redundant degrees of freedom that body positions
   leave free (bone twist) are regularised towards the previous frame and the neutral pose.
   Each frame is warm-started from the previous one.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from hvc_core.mocap.bvh import Bvh
from hvc_core.mocap.mapping import CMU_MAPPING, check_mapping
from hvc_core.sim.humanoid import Humanoid, floor_model

# BVH (x, y, z) with Y up -> MuJoCo world with Z up (a proper rotation).
BVH_TO_WORLD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
UPRIGHT_QUAT = np.array([0.859, 1.0, 1.0, 0.859]) / np.linalg.norm([0.859, 1.0, 1.0, 0.859])
UPRIGHT_HEIGHT = 0.94
_FOOT_BODIES = ("lfoot", "ltoes", "rfoot", "rtoes")
_TORSO_BODIES = ("root", "lfemur", "rfemur", "upperback", "thorax", "lowerneck", "lhumerus", "rhumerus")


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    frame_rate: float = 30.0  # output frames per second
    reg_prev: float = 0.03  # weight (metres per radian) pulling joints towards the previous frame
    reg_neutral: float = 0.01  # weight pulling joints towards the neutral (zero) pose
    iters_first: int = 200
    iters: int = 30
    tol: float = 1e-7  # stop when the cost improves by less than this (m²)


@dataclasses.dataclass
class RetargetResult:
    times: np.ndarray  # (T,) seconds
    qpos: np.ndarray  # (T, nq)
    targets: np.ndarray  # (T, B, 3) scaled BVH joint positions in the world (metres)
    bodies: tuple[str, ...]  # the humanoid bodies matched to `targets`
    body_error: np.ndarray  # (T, B) position error, metres
    segment_scale: dict  # BVH joint -> scale applied to its bone chain
    global_scale: float

    @property
    def fit_error_mean(self) -> float:
        return float(self.body_error.mean())

    @property
    def fit_error_max(self) -> float:
        return float(self.body_error.max())


class Retargeter:
    """Fits humanoid poses to BVH joint positions; build once, retarget many clips."""

    def __init__(self, mapping: dict[str, str] | None = None, config: RetargetConfig = RetargetConfig(),
                 model: mujoco.MjModel | None = None):
        self.mapping = dict(CMU_MAPPING if mapping is None else mapping)
        self.builtin_mapping = mapping is None
        self.config = config
        self.model = model if model is not None else floor_model()
        self.humanoid = Humanoid.from_model(self.model)
        self.data = mujoco.MjData(self.model)
        h = self.humanoid
        self.neutral_qpos = self.model.qpos0.copy()
        self.neutral_qpos[h.root_qpos] = np.r_[0.0, 0.0, UPRIGHT_HEIGHT, UPRIGHT_QUAT]
        lo, hi = h.joint_range.T
        self.neutral_qpos[h.joint_qpos] = np.clip(0.0, lo, hi)
        self._kinematics(self.neutral_qpos)
        self.neutral_xpos = {name: self.data.xpos[b].copy() for name, b in h.body_ids.items()}
        self._nv = self.model.nv

    # --- kinematics helpers ----------------------------------------------------------------
    def _kinematics(self, qpos):
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)

    def body_positions(self, qpos: np.ndarray, bodies: tuple[str, ...]) -> np.ndarray:
        """World positions (T, B, 3) of the named bodies for each pose in qpos (T, nq)."""
        ids = [self.humanoid.body_ids[b] for b in bodies]
        out = np.empty((len(qpos), len(ids), 3))
        for t, q in enumerate(qpos):
            self._kinematics(q)
            out[t] = self.data.xpos[ids]
        return out

    # --- targets from BVH ------------------------------------------------------------------
    def match_segments(self, bvh: Bvh) -> tuple[np.ndarray, dict, float]:
        """Per-segment retargeting of the skeleton: rest offsets (J, 3) re-shaped to the humanoid.

        Each bone chain between two mapped joints is rotated (minimal rotation) and scaled so
        that, in the rest pose, it spans the same vector as the corresponding humanoid
        segment; the joint rotations of the motion are kept. Returns the new offsets, the
        scale per mapped joint, and the scale of the root translation (leg-length ratio).
        """
        names = bvh.names
        index = {n: i for i, n in enumerate(names)}
        mapped = {index[j]: body for j, body in self.mapping.items()}
        offsets = np.array([j.offset for j in bvh.joints]) @ BVH_TO_WORLD.T
        rest = np.zeros_like(offsets)
        for j, joint in enumerate(bvh.joints):
            rest[j] = offsets[j] + (rest[joint.parent] if joint.parent >= 0 else 0.0)
        root_body = mapped[0] if 0 in mapped else "root"
        hum = {b: self.neutral_xpos[b] - self.neutral_xpos[root_body] for b in mapped.values()}
        ids = list(mapped)
        align, _ = Rotation.align_vectors(np.array([hum[mapped[j]] for j in ids]), rest[ids] - rest[0])
        new = offsets.copy()
        per_joint = {}
        for j, body in mapped.items():
            parent = bvh.joints[j].parent
            chain = [j]
            while parent >= 0 and parent not in mapped:
                chain.append(parent)
                parent = bvh.joints[parent].parent
            if parent < 0:
                continue
            v_b = rest[j] - rest[parent]
            v_h = align.inv().apply(hum[body] - hum[mapped[parent]])
            if np.linalg.norm(v_b) < 1e-9 or np.linalg.norm(v_h) < 1e-6:
                continue
            s = np.linalg.norm(v_h) / np.linalg.norm(v_b)
            rot, _ = Rotation.align_vectors(v_h[None], v_b[None])
            new[chain] = s * rot.apply(offsets[chain])
            per_joint[names[j]] = float(s)
        if not per_joint:
            raise ValueError(f"{bvh.path}: no mapped bone chain has a length; cannot retarget")
        feet_b = [index[j] for j, b in self.mapping.items() if b in _FOOT_BODIES]
        feet_h = [b for b in mapped.values() if b in _FOOT_BODIES]
        if feet_b and feet_h:
            leg_b = (align.apply(rest[0] - rest[feet_b]))[:, 2].max()
            leg_h = (-np.array([hum[b] for b in feet_h]))[:, 2].max()
            root_scale = float(leg_h / leg_b) if leg_b > 1e-9 else float(np.median(list(per_joint.values())))
        else:
            root_scale = float(np.median(list(per_joint.values())))
        return new @ BVH_TO_WORLD, per_joint, root_scale

    def targets(self, bvh: Bvh) -> tuple[np.ndarray, np.ndarray, dict, float]:
        """Times (T,) and world target positions (T, B, 3) of the mapped joints, resampled."""
        check_mapping(self.mapping, bvh.names, self.humanoid.body_ids, bvh.path, builtin=self.builtin_mapping)
        offsets, per_joint, g = self.match_segments(bvh)
        # Root translation channels are scaled globally; FK with scaled offsets.
        scaled = dataclasses.replace(bvh, motion=bvh.motion.copy())
        root = bvh.joints[0]
        for k, ch in enumerate(root.channels):
            if ch.endswith("position"):
                scaled.motion[:, root.channel_start + k] *= g
        world = scaled.forward_kinematics(offsets) @ BVH_TO_WORLD.T  # (F, J, 3)
        cols = [bvh.index(j) for j in self.mapping]
        world = world[:, cols]
        # Resample to the output rate by linear interpolation of positions.
        src_t = np.arange(bvh.num_frames) * bvh.frame_time
        n_out = int(np.floor(src_t[-1] * self.config.frame_rate + 1e-6)) + 1
        times = np.arange(n_out) / self.config.frame_rate
        flat = world.reshape(len(src_t), -1)
        out = np.stack([np.interp(times, src_t, flat[:, c]) for c in range(flat.shape[1])], axis=1)
        out = out.reshape(n_out, len(cols), 3)
        # Put the feet on the floor: the low percentile of the lowest foot joint meets the
        # humanoid's standing foot height.
        bodies = list(self.mapping.values())
        feet = [bodies.index(b) for b in _FOOT_BODIES if b in bodies]
        if feet:
            ref = min(self.neutral_xpos[b][2] for b in _FOOT_BODIES if b in bodies)
            lowest = out[:, feet, 2].min(axis=1)
            out[..., 2] += ref - np.percentile(lowest, 5)
        return times, out, per_joint, g

    # --- the solver ------------------------------------------------------------------------
    def _initial_pose(self, target: np.ndarray, bodies: list[str]) -> np.ndarray:
        """Neutral pose rigidly aligned (Kabsch) to the torso targets."""
        q = self.neutral_qpos.copy()
        torso = [i for i, b in enumerate(bodies) if b in _TORSO_BODIES]
        root_i = bodies.index("root")
        a = np.array([self.neutral_xpos[bodies[i]] - self.neutral_xpos["root"] for i in torso])
        b = target[torso] - target[root_i]
        rot, _ = Rotation.align_vectors(b, a)
        quat_xyzw = (rot * Rotation.from_quat(np.r_[UPRIGHT_QUAT[1:], UPRIGHT_QUAT[0]])).as_quat()
        h = self.humanoid
        q[h.root_qpos] = np.r_[target[root_i], quat_xyzw[3], quat_xyzw[:3]]
        return q

    def _cost(self, q, ids, target, q_prev, w_prev, w_neu):
        self._kinematics(q)
        e = self.data.xpos[ids] - target
        jq = q[self.humanoid.joint_qpos]
        rp = w_prev * (jq - q_prev[self.humanoid.joint_qpos]) if q_prev is not None else 0.0
        rn = w_neu * jq
        return float(np.sum(e * e) + np.sum(rp * rp) + np.sum(rn * rn)), e

    def solve_frame(self, q: np.ndarray, target: np.ndarray, ids: list[int], q_prev: np.ndarray | None,
                    iters: int) -> np.ndarray:
        """One frame of bounded Levenberg–Marquardt from the warm start q."""
        m, d, h, cfg = self.model, self.data, self.humanoid, self.config
        lo, hi = h.joint_range.T
        jd = h.joint_qvel  # joint dofs
        jq = h.joint_qpos
        w_prev = cfg.reg_prev if q_prev is not None else 0.0
        w_neu = cfg.reg_neutral
        jac = np.zeros((len(ids), 3, self._nv))
        mu = 1e-3
        q = q.copy()
        q[jq] = np.clip(q[jq], lo, hi)
        cost, e = self._cost(q, ids, target, q_prev, w_prev, w_neu)
        for _ in range(iters):
            mujoco.mj_comPos(m, d)
            for k, b in enumerate(ids):
                mujoco.mj_jacBody(m, d, jac[k], None, b)
            J = jac.reshape(-1, self._nv)
            H = J.T @ J
            g = J.T @ e.ravel()
            reg_w = w_prev ** 2 + w_neu ** 2
            H[jd, jd] += reg_w
            g[jd] += w_neu ** 2 * q[jq]
            if q_prev is not None:
                g[jd] += w_prev ** 2 * (q[jq] - q_prev[jq])
            # Active set: joints at a bound whose descent direction points outwards stay fixed.
            free = np.ones(self._nv, bool)
            at_lo = (q[jq] <= lo + 1e-9) & (g[jd] > 0)
            at_hi = (q[jq] >= hi - 1e-9) & (g[jd] < 0)
            free[jd[at_lo | at_hi]] = False
            Hf, gf = H[np.ix_(free, free)], g[free]
            improved = False
            for _ in range(8):
                delta = np.zeros(self._nv)
                delta[free] = np.linalg.solve(Hf + mu * (np.diag(np.diag(Hf)) + 1e-6 * np.eye(len(gf))), -gf)
                q_new = q.copy()
                mujoco.mj_integratePos(m, q_new, delta, 1.0)
                q_new[jq] = np.clip(q_new[jq], lo, hi)
                cost_new, e_new = self._cost(q_new, ids, target, q_prev, w_prev, w_neu)
                if cost_new < cost:
                    improved = True
                    mu = max(mu * 0.3, 1e-7)
                    break
                mu *= 10.0
            if not improved:
                self._kinematics(q)
                break
            gain = cost - cost_new
            q, cost, e = q_new, cost_new, e_new
            if gain < cfg.tol:
                break
        return q

    def retarget(self, bvh: Bvh) -> RetargetResult:
        times, targets, per_joint, g = self.targets(bvh)
        bodies = list(self.mapping.values())
        ids = [self.humanoid.body_ids[b] for b in bodies]
        qpos = np.empty((len(times), self.model.nq))
        q = self._initial_pose(targets[0], bodies)
        q_prev = None
        for t in range(len(times)):
            if t > 0:  # warm start: previous solution, root moved with its target
                q = qpos[t - 1].copy()
                q[self.humanoid.root_qpos][:3] += targets[t, bodies.index("root")] - targets[t - 1, bodies.index("root")]
            q = self.solve_frame(q, targets[t], ids, q_prev, self.config.iters_first if t == 0 else self.config.iters)
            qpos[t] = q
            q_prev = q
        err = np.linalg.norm(self.body_positions(qpos, tuple(bodies)) - targets, axis=-1)
        return RetargetResult(times, qpos, targets, tuple(bodies), err, per_joint, g)
