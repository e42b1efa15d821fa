"""Left–right mirrors of humanoid motion: states, clips, observations and actions.

The world is reflected across the vertical plane y = 0 (M = diag(1, −1, 1)). A state maps
exactly and linearly (`MirrorMaps`): root position p → M p; root orientation R → M R M_b,
where M_b reflects the humanoid's own lateral axis in the root frame (found from the model:
the axis along which the left and right hips lie); every hinge joint takes the angle of its
left/right counterpart (names l…/r… swapped, centre joints themselves) times a sign
s = −(M_b a_j)·a_k of their neutral-pose axes (a reflected rotation turns the other way);
velocities alike, the root's angular velocity as a pseudovector (ω → −M_b ω, root frame).
Proprioception and the normalised joint targets map through the same tables.

The CMU body is not quite symmetric: its spine and neck bodies sit up to 3.3 mm off the
centre line (the subject's skeleton), so the exact map leaves the upper body up to ~5 mm from
the reflected positions. A mirrored *clip* (`ClipMirror`) therefore starts from the exact map
and, frame by frame, corrects the joint angles by a bounded damped Gauss–Newton like the
importer's on the positions of every walker body (root pose kept exactly mirrored; a constant
lean of the spine and neck as prior), which brings the bodies within 1 mm of the reflection; velocities are finite differences of the mirrored poses and
features come from posing the humanoid, as for an imported clip.
"""
from __future__ import annotations

import dataclasses
import re

import mujoco
import numpy as np

from hvc_core.mocap.clip import Clip, ReferencePoser, finite_difference_qvel
from hvc_core.sim.humanoid import APPENDAGES, Humanoid, floor_model

WORLD_REFLECTION = np.diag([1.0, -1.0, 1.0])  # across the vertical plane y = 0
MIRROR_SUFFIX = "_mirror"
_WORLD_NORMAL_QUAT = np.array([0.0, 0.0, 1.0, 0.0])  # (w, x, y, z): half-turn about world y


def counterpart(name: str, names) -> str:
    """The left/right counterpart of a joint or body name (l… ↔ r…); a centre name itself."""
    if name[:1] in ("l", "r"):
        other = {"l": "r", "r": "l"}[name[0]] + name[1:]
        if other in names:
            return other
    return name


def mirror_id(clip_id: str) -> str:
    """`<id>_mirror`, and back: mirroring is its own inverse, so are the names."""
    return clip_id[: -len(MIRROR_SUFFIX)] if clip_id.endswith(MIRROR_SUFFIX) else clip_id + MIRROR_SUFFIX


def mirror_category(category: str) -> str:
    """turn_left ↔ turn_right; other categories unchanged."""
    return "".join({"left": "right", "right": "left"}.get(w, w) for w in re.split(r"(left|right)", category))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (…, 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


@dataclasses.dataclass(frozen=True)
class MirrorMaps:
    """The exact left–right maps of one compiled humanoid model (build once)."""

    humanoid: Humanoid
    lateral_axis: int  # root-frame axis from the right side of the body to its left
    body_reflection: np.ndarray  # M_b (3, 3): the root frame's own sagittal reflection
    joint_perm: np.ndarray  # (56,): mirrored angle k = joint_sign[k] * angle[joint_perm[k]]
    joint_sign: np.ndarray
    actuator_perm: np.ndarray  # the same for normalised actions (actuator order)
    actuator_sign: np.ndarray
    body_names: tuple[str, ...]  # every walker body, model order
    body_perm: np.ndarray  # index into body_names of each body's counterpart
    obs_perm: np.ndarray  # proprioception + time input: mirrored obs = obs_sign * obs[obs_perm]
    obs_sign: np.ndarray
    max_axis_mismatch: float  # max over joints of 1 − |(M_b a_j)·a_k| (0: exact counterparts)

    @classmethod
    def from_model(cls, model: mujoco.MjModel | None = None, humanoid: Humanoid | None = None) -> "MirrorMaps":
        from hvc_core.sim.physics import HumanoidSim
        model = model if model is not None else floor_model()
        h = humanoid or Humanoid.from_model(model)
        d = mujoco.MjData(model)
        d.qpos[:] = model.qpos0
        d.qpos[h.root_qpos] = np.r_[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        d.qpos[h.joint_qpos] = np.clip(0.0, *h.joint_range.T)
        mujoco.mj_kinematics(model, d)
        root_rot = d.xmat[h.root_body].reshape(3, 3)
        # lateral axis: from the right hip to the left one, in the root frame
        side = root_rot.T @ (d.xpos[h.body_ids["lfemur"]] - d.xpos[h.body_ids["rfemur"]])
        axis = int(np.argmax(np.abs(side)))
        if abs(side[axis]) < 0.99 * np.linalg.norm(side):
            raise ValueError(f"the hips are not side by side along a root-frame axis (right to left: {side})")
        mb = np.eye(3)
        mb[axis, axis] = -1.0
        names = h.joint_names
        index = {n: i for i, n in enumerate(names)}
        perm = np.array([index[counterpart(n, index)] for n in names])
        prefix = "walker/"
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + n) for n in names]
        axes = (d.xaxis[jids] @ root_rot)  # world axes at the neutral pose, in the root frame
        dots = -np.einsum("ij,ij->i", axes @ mb.T, axes[perm])
        if np.any(np.abs(np.abs(dots) - 1.0) > 1e-3):
            bad = [names[i] for i in np.flatnonzero(np.abs(np.abs(dots) - 1.0) > 1e-3)]
            raise ValueError(f"joints {bad} have no mirror-image counterpart axis")
        sign = np.round(dots)
        lo, hi = h.joint_range.T
        m_lo, m_hi = np.minimum(sign * lo[perm], sign * hi[perm]), np.maximum(sign * lo[perm], sign * hi[perm])
        if not (np.allclose(m_lo, lo, atol=1e-6) and np.allclose(m_hi, hi, atol=1e-6)):
            bad = [names[i] for i in np.flatnonzero(~(np.isclose(m_lo, lo, atol=1e-6) & np.isclose(m_hi, hi, atol=1e-6)))]
            raise ValueError(f"joint ranges of {bad} are not mirror images of their counterparts'")
        aj = h.actuator_joint
        act_of_joint = np.empty(len(names), int)
        act_of_joint[aj] = np.arange(len(aj))
        a_perm = act_of_joint[perm[aj]]
        a_sign = sign[aj]
        bnames = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)[len(prefix):]
                       for b in sorted(h.body_ids.values()))
        bindex = {n: i for i, n in enumerate(bnames)}
        b_perm = np.array([bindex[counterpart(n, bindex)] for n in bnames])
        # observation: proprioception groups (see HumanoidSim.proprio_slices), then time
        sim_slices = HumanoidSim(model, h).proprio_slices
        size = max(s.stop for s in sim_slices.values()) + 1
        o_perm, o_sign = np.arange(size), np.ones(size)
        for k in ("joints_pos", "joints_vel"):
            s = sim_slices[k]
            o_perm[s], o_sign[s] = s.start + perm, sign
        s = sim_slices["appendages_pos"]
        app = list(APPENDAGES)
        for i, n in enumerate(app):
            j = app.index(counterpart(n, app))
            o_perm[s.start + 3 * i: s.start + 3 * i + 3] = s.start + 3 * j + np.arange(3)
            o_sign[s.start + 3 * i: s.start + 3 * i + 3] = np.diag(mb)
        for k, pseudo in (("velocimeter", False), ("gyro", True), ("accelerometer", False), ("world_zaxis", False)):
            s = sim_slices[k]
            o_sign[s] = -np.diag(mb) if pseudo else np.diag(mb)
        return cls(humanoid=h, lateral_axis=axis, body_reflection=mb, joint_perm=perm, joint_sign=sign,
                   actuator_perm=a_perm, actuator_sign=a_sign, body_names=bnames, body_perm=b_perm,
                   obs_perm=o_perm, obs_sign=o_sign, max_axis_mismatch=float(np.max(1.0 - np.abs(dots))))

    # --- states --------------------------------------------------------------------------
    def joints(self, angles: np.ndarray) -> np.ndarray:
        """Hinge angles or velocities (…, 56), model order."""
        return self.joint_sign * np.asarray(angles)[..., self.joint_perm]

    def qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Generalised positions (…, nq): the exact mirror (no symmetry correction)."""
        h = self.humanoid
        out = np.array(qpos, dtype=np.float64, copy=True)
        r = h.root_qpos
        out[..., r.start:r.start + 3] = out[..., r.start:r.start + 3] @ WORLD_REFLECTION
        q_body = np.zeros(4)
        q_body[1 + self.lateral_axis] = 1.0  # half-turn about the lateral axis
        # M R M_b = R_y(π) R R_lat(π): the two reflections are minus half-turns
        out[..., r.start + 3:r.stop] = _quat_mul(_quat_mul(_WORLD_NORMAL_QUAT, out[..., r.start + 3:r.stop]), q_body)
        out[..., h.joint_qpos] = self.joints(np.asarray(qpos)[..., h.joint_qpos])
        return out

    def qvel(self, qvel: np.ndarray) -> np.ndarray:
        """Generalised velocities (…, nv): root linear velocity (world) as a vector, root
        angular velocity (root frame) as a pseudovector, joints like their angles."""
        h = self.humanoid
        out = np.array(qvel, dtype=np.float64, copy=True)
        r = h.root_qvel
        out[..., r.start:r.start + 3] = out[..., r.start:r.start + 3] @ WORLD_REFLECTION
        out[..., r.start + 3:r.stop] = -(out[..., r.start + 3:r.stop] @ self.body_reflection)
        out[..., h.joint_qvel] = self.joints(np.asarray(qvel)[..., h.joint_qvel])
        return out

    def world_points(self, points: np.ndarray, names: tuple[str, ...] | list[str]) -> np.ndarray:
        """Reflected world positions (…, B, 3) of the named bodies, each column taking its
        counterpart's point: the positions the mirrored motion should give those bodies."""
        names = list(names)
        swap = [names.index(counterpart(n, names)) for n in names]
        return np.asarray(points)[..., swap, :] @ WORLD_REFLECTION

    # --- policy inputs and outputs -------------------------------------------------------
    def observation(self, obs: np.ndarray) -> np.ndarray:
        """Proprioception (139) + time input, mirrored; works on NumPy arrays or tensors."""
        if obs.shape[-1] != len(self.obs_perm):
            raise ValueError(f"mirror map is for observations of {len(self.obs_perm)} numbers "
                             f"(proprioception + time), got {obs.shape[-1]}")
        return _signed_permutation(obs, self.obs_perm, self.obs_sign)

    def action(self, action: np.ndarray) -> np.ndarray:
        """Normalised joint targets (…, 56), actuator order."""
        return _signed_permutation(action, self.actuator_perm, self.actuator_sign)


def _signed_permutation(x, perm: np.ndarray, sign: np.ndarray):
    """sign * x[..., perm] for a NumPy array or a torch tensor (keeping its type)."""
    if type(x).__module__.startswith("torch"):
        import torch
        return x[..., torch.as_tensor(perm)] * torch.as_tensor(sign, dtype=x.dtype)
    x = np.asarray(x)
    return x[..., perm] * sign.astype(x.dtype if x.dtype.kind == "f" else np.float64)


@dataclasses.dataclass(frozen=True)
class SymmetryConfig:
    """The per-frame correction of the exact map for the model's asymmetry."""

    reg: float = 0.01  # weight (metres per radian) keeping joints near the exact mirror + lean prior
    iters: int = 40
    tol: float = 1e-12  # stop when the cost improves by less than this (m²)


class ClipMirror:
    """Mirrors clips of one model: the exact map, then a joint correction per frame so that
    every body lies at the reflection of its counterpart (build once, mirror many)."""

    def __init__(self, model: mujoco.MjModel | None = None, config: SymmetryConfig = SymmetryConfig()):
        self.model = model if model is not None else floor_model()
        self.maps = MirrorMaps.from_model(self.model)
        self.config = config
        self.poser = ReferencePoser(self.model)
        self.data = mujoco.MjData(self.model)
        h = self.maps.humanoid
        self.body_ids = np.array(sorted(h.body_ids.values()))
        self._jac = np.zeros((len(self.body_ids), 3, self.model.nv))
        self.lean_prior = self._lean_prior()

    # --- kinematics ----------------------------------------------------------------------
    def body_positions(self, qpos: np.ndarray) -> np.ndarray:
        """World positions (T, B, 3) of every walker body (order `maps.body_names`)."""
        out = np.empty((len(qpos), len(self.body_ids), 3))
        for t, q in enumerate(qpos):
            self.data.qpos[:] = q
            mujoco.mj_kinematics(self.model, self.data)
            out[t] = self.data.xpos[self.body_ids]
        return out

    def discrepancy(self, qpos: np.ndarray, mirrored_qpos: np.ndarray) -> np.ndarray:
        """(T, B) distance of each body of the mirrored poses from the reflection of its
        counterpart in the original poses, metres."""
        want = self.maps.world_points(self.body_positions(qpos), self.maps.body_names)
        return np.linalg.norm(self.body_positions(mirrored_qpos) - want, axis=-1)

    def _lean_prior(self) -> np.ndarray:
        """A constant correction of the centre joints whose mirror is its negative (so the
        prior is symmetric): the lean that puts the off-centre spine and neck bodies onto
        their reflections at the neutral pose; the per-frame solve then only refines it."""
        from scipy.optimize import least_squares
        maps, h = self.maps, self.maps.humanoid
        centre = np.flatnonzero((maps.joint_perm == np.arange(h.num_joints)) & (maps.joint_sign < 0))
        q0 = self.model.qpos0.copy()
        q0[h.root_qpos] = np.r_[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        q0[h.joint_qpos] = np.clip(0.0, *h.joint_range.T)
        want = maps.world_points(self.body_positions(q0[None]), maps.body_names)[0]
        base = maps.qpos(q0)

        def residual(u):
            q = base.copy()
            q[h.joint_qpos[centre]] += u
            return np.r_[(self.body_positions(q[None])[0] - want).ravel(), 1e-3 * u]

        u = least_squares(residual, np.zeros(len(centre))).x
        prior = np.zeros(h.num_joints)
        prior[centre] = u
        return prior

    # --- the correction ------------------------------------------------------------------
    def _solve(self, q: np.ndarray, target: np.ndarray, prior: np.ndarray, lo: np.ndarray,
               hi: np.ndarray) -> np.ndarray:
        """Bounded Levenberg–Marquardt on the joint angles (root fixed) from q."""
        m, d, cfg, h = self.model, self.data, self.config, self.maps.humanoid
        jq, jd = h.joint_qpos, h.joint_qvel
        w2 = cfg.reg ** 2

        def cost(qq):
            d.qpos[:] = qq
            mujoco.mj_kinematics(m, d)
            e = d.xpos[self.body_ids] - target
            r = qq[jq] - prior
            return float(np.sum(e * e) + w2 * np.sum(r * r)), e

        q = q.copy()
        q[jq] = np.clip(q[jq], lo, hi)
        c, e = cost(q)
        mu = 1e-3
        for _ in range(cfg.iters):
            mujoco.mj_comPos(m, d)
            for k, b in enumerate(self.body_ids):
                mujoco.mj_jacBody(m, d, self._jac[k], None, b)
            J = self._jac.reshape(-1, m.nv)[:, jd]
            H = J.T @ J + w2 * np.eye(len(jd))
            g = J.T @ e.ravel() + w2 * (q[jq] - prior)
            free = ~(((q[jq] <= lo + 1e-12) & (g > 0)) | ((q[jq] >= hi - 1e-12) & (g < 0)))
            Hf, gf = H[np.ix_(free, free)], g[free]
            for _ in range(8):
                step = np.zeros(len(jd))
                step[free] = np.linalg.solve(Hf + mu * np.diag(np.diag(Hf)), -gf)
                q_new = q.copy()
                q_new[jq] = np.clip(q[jq] + step, lo, hi)
                c_new, e_new = cost(q_new)
                if c_new < c:
                    mu = max(mu * 0.3, 1e-7)
                    break
                mu *= 10.0
            else:
                cost(q)  # leave data at q
                break
            gain = c - c_new
            q, c, e = q_new, c_new, e_new
            if gain < cfg.tol:
                break
        return q

    def mirror_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Mirrored poses (T, nq): the exact map, corrected frame by frame for the model's
        asymmetry. Joints stay in range wherever the original's are (a limit of the original
        that is already exceeded is kept exceeded by as much, mirrored, not clipped)."""
        maps, h = self.maps, self.maps.humanoid
        lo, hi = h.joint_range.T
        exact = maps.qpos(qpos)
        targets = maps.world_points(self.body_positions(qpos), maps.body_names)
        out = exact.copy()
        for t in range(len(qpos)):
            j = exact[t, h.joint_qpos]
            prior = np.clip(j + self.lean_prior, np.minimum(lo, j), np.maximum(hi, j))
            start = exact[t].copy()
            start[h.joint_qpos] = prior
            out[t] = self._solve(start, targets[t], prior, np.minimum(lo, j), np.maximum(hi, j))
        return out

    # --- clips ---------------------------------------------------------------------------
    def mirror_clip(self, clip: Clip, fit_error: tuple[np.ndarray, float, float] | None = None) -> Clip:
        """The clip reflected left↔right, named `mirror_id(clip.id)`. Cycle displacement is
        reflected with the poses; velocities are finite differences of the mirrored poses and
        features come from posing, as for an imported clip. `fit_error` (per-frame mean, mean,
        max) is the mirror's own, measured against the reflected BVH joints (the importer's
        `import_mirrored`); without it, the original's fit error plus the mirror's distance
        from the exact reflection (mean per frame, max): an upper bound on the mirror's."""
        qpos = self.mirror_qpos(clip.qpos)
        disp = np.asarray(clip.cycle_displacement, np.float64) @ WORLD_REFLECTION
        rate = clip.frame_rate
        qvel = finite_difference_qvel(self.model, qpos, 1.0 / rate, disp if clip.cyclic else None)
        if fit_error is None:
            gap = self.discrepancy(clip.qpos, qpos)
            per = clip.fit_error_per_frame
            per_frame = (np.asarray(per) + gap.mean(axis=1)) if per is not None else None
            fit_error = (per_frame, float(clip.fit_error_mean + gap.mean()), float(clip.fit_error_max + gap.max()))
        source = clip.source[: -len(" (mirrored)")] if clip.source.endswith(" (mirrored)") else clip.source + " (mirrored)"
        out = dataclasses.replace(
            clip, id=mirror_id(clip.id), source=source, category=mirror_category(clip.category),
            qpos=qpos, qvel=qvel, cycle_displacement=disp, fit_error_per_frame=fit_error[0],
            fit_error_mean=fit_error[1], fit_error_max=fit_error[2], features={})
        out.features = self.poser.features(out.qpos, out.qvel)
        return out
