"""Start states of task episodes (SPEC §6, paper §3.1).

hvc's default for the humanoid is the paper's: a random frame (pose and velocity) of a
subset of the reference data, by default the four clips the core skills track (stand
77_02, run 09_04, left turn 16_41, right turn 16_49), placed at the task's spawn point and
turned to its spawn heading. `controller` draws instead from the reference of the low-level
controller that drives the body (the steerable controller's gait cycle, the switching
controller's behaviour segments, the fragment library's clips), which the controller then
enters in phase; a controller without a reference of its own (end-to-end) keeps the default
clips. `upright` is dm_control's `UprightInitializer` (the walker's declared upright pose
at rest), used by the parity tests. The ball always starts at rest.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

START_KINDS = ("reference", "controller", "upright")
DEFAULT_START_CLIPS = ("77_02", "09_04", "16_41", "16_49")
UPRIGHT_POS = (0.0, 0.0, 0.94)  # dm_control cmu_humanoid._UPRIGHT_POS
UPRIGHT_QUAT = (0.859, 1.0, 1.0, 0.859)  # its _UPRIGHT_QUAT (w, x, y, z), normalised on use


def heading(quat_wxyz: np.ndarray) -> float:
    """Yaw of the humanoid root's forward axis (its local z, as the skills use)."""
    fwd = Rotation.from_quat(np.asarray(quat_wxyz)[[1, 2, 3, 0]]).apply([0.0, 0.0, 1.0])
    return float(np.arctan2(fwd[1], fwd[0]))


def _unit(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


class StartStates:
    """Draws a start state and places it at a spawn point."""

    def __init__(self, kind: str = "reference", body: str = "humanoid", clips: tuple[str, ...] | None = None):
        if kind not in START_KINDS:
            raise ValueError(f"unknown start {kind!r} (valid: {', '.join(START_KINDS)})")
        self.kind = kind if body == "humanoid" else "upright"
        self.body = body
        self.clips = tuple(clips or DEFAULT_START_CLIPS)
        self._frames = None  # (qpos, qvel) of every frame of the start clips
        self.last: tuple[str, int] = ("", 0)  # the clip and frame of the last reference start
        self.last_frames = 0  # that clip's frame count

    def use_reference(self, sources: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
        """Draw `controller` starts from these (name, qpos, qvel) frame arrays (full humanoid
        qpos and qvel per frame); `last` then names the source and its frame."""
        if self.kind != "controller":
            return
        if not sources:
            raise ValueError("use_reference needs at least one (name, qpos, qvel) source")
        self.clips = tuple(name for name, _, _ in sources)
        self._frames = [(np.asarray(q), np.asarray(v)) for _, q, v in sources]

    def _reference_frames(self):
        if self._frames is None:
            from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
            lib = load_library(DEFAULT_LIBRARY)
            missing = [c for c in self.clips if c not in lib]
            if missing:
                raise KeyError(f"start clips {missing} are not in {DEFAULT_LIBRARY}")
            self._frames = [(lib[c].qpos, lib[c].qvel) for c in self.clips]
        return self._frames

    def sample(self, rs: np.random.RandomState, model, sim) -> tuple[np.ndarray, np.ndarray]:
        """Full-model (qpos, qvel) with the body in its start state at the origin."""
        qpos, qvel = model.qpos0.copy(), np.zeros(model.nv)
        self.last, self.last_frames = ("", 0), 0
        if self.body != "humanoid":
            return qpos, qvel
        h = sim.humanoid
        root_q, root_v = h.root_qpos, h.root_qvel
        if self.kind == "upright":
            qpos[root_q] = np.r_[UPRIGHT_POS, _unit(UPRIGHT_QUAT)]
            return qpos, qvel
        frames = self._reference_frames()
        c = rs.randint(len(frames))
        clip_q, clip_v = frames[c]
        k = rs.randint(len(clip_q))
        self.last, self.last_frames = (self.clips[c], int(k)), len(clip_q)
        qpos[root_q], qvel[root_v] = clip_q[k, :7], clip_v[k, :6]
        qpos[h.joint_qpos], qvel[h.joint_qvel] = clip_q[k, 7:], clip_v[k, 6:]
        return qpos, qvel

    def placed(self, model, sim, qpos, qvel, position, yaw) -> tuple[np.ndarray, np.ndarray]:
        """The start state moved to `position` (x, y, z offset) and, for the humanoid, turned
        so that it faces `yaw` more than the upright pose does (reference starts always face
        the spawn heading; an upright start is turned only when a yaw is given, as
        dm_control's `shift_pose`)."""
        qpos, qvel = qpos.copy(), qvel.copy()
        position = np.asarray(position, float)
        if self.body != "humanoid":
            slides = sim.model.jnt_qposadr[sim.slides]
            qpos[slides] = position
            steer = sim.hinge_qpos[0]
            qpos[steer] = 0.0 if yaw is None else yaw
            return qpos, qvel
        r = sim.humanoid.root_qpos
        q = qpos[r]
        if self.kind != "upright" or yaw is not None:
            target = heading(_unit(UPRIGHT_QUAT)) + (0.0 if yaw is None else yaw)
            turn = Rotation.from_rotvec([0.0, 0.0, target - heading(q[3:7])])
            q[3:7] = (turn * Rotation.from_quat(q[[4, 5, 6, 3]])).as_quat()[[3, 0, 1, 2]]
            v = sim.humanoid.root_qvel
            qvel[v.start:v.start + 3] = turn.apply(qvel[v.start:v.start + 3])  # angular part is local
        if self.kind != "upright":
            q[:2] = position[:2]
            q[2] += position[2]
        else:
            q[:3] += position
        qpos[r] = q
        return qpos, qvel
