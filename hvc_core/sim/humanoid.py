"""The position-controlled CMU humanoid as a compiled MuJoCo model with the index tables
that the fast step path needs (SPEC §1).

The model is built once from dm_control's walker and arena definitions; everything in the
hot loop afterwards is plain `mujoco` calls and NumPy indexing, no composer observables.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np



PHYSICS_TIMESTEP = 0.005
CONTROL_TIMESTEP = 0.03
N_SUBSTEPS = round(CONTROL_TIMESTEP / PHYSICS_TIMESTEP)
PREFIX = "walker/"

# Bodies whose contact with the ground does not end an episode (hands and feet).
CONTACT_ALLOWED_BODIES = ("lfoot", "ltoes", "rfoot", "rtoes", "lhand", "lfingers", "lthumb",
                          "rhand", "rfingers", "rthumb", "lwrist", "rwrist")
END_EFFECTORS = ("rradius", "lradius", "rfoot", "lfoot")  # dm_control's end effectors
# Body parts for per-part diagnostics: the name stems of the hinge joints in each.
BODY_PARTS = {
    "legs": ("femur", "tibia", "foot"),
    "arms": ("clavicle", "humerus", "radius"),
    "trunk": ("lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head"),
    "hands_toes": ("wrist", "hand", "fingers", "thumb", "toes"),
}
APPENDAGES = END_EFFECTORS + ("head",)


def build_walker():
    """dm_control's position-controlled CMU humanoid (the body of basic_cmu_2019)."""
    from dm_control.locomotion.walkers import cmu_humanoid
    return cmu_humanoid.CMUHumanoidPositionControlled()


def floor_model() -> mujoco.MjModel:
    """The humanoid on dm_control's plain floor, compiled with the SPEC time step."""
    from dm_control import mjcf
    from dm_control.locomotion.arenas import floors
    arena = floors.Floor()
    walker = build_walker()
    walker.create_root_joints(arena.attach(walker))
    arena.mjcf_model.option.timestep = PHYSICS_TIMESTEP
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    return physics.model.ptr


@dataclasses.dataclass(frozen=True)
class Humanoid:
    """Index tables of the walker inside a compiled model (any arena)."""

    model: mujoco.MjModel
    root_qpos: slice  # free joint: position (3) and quaternion (4)
    root_qvel: slice  # free joint: linear (3, world frame) and angular (3, local) velocity
    joint_qpos: np.ndarray  # qpos addresses of the 56 hinge joints, model order
    joint_qvel: np.ndarray
    joint_names: tuple[str, ...]
    joint_range: np.ndarray  # (56, 2)
    actuators: np.ndarray  # the walker's actuator ids (indices into data.ctrl)
    actuator_joint: np.ndarray  # for actuator i, the index (into joint_*) of its joint
    root_body: int
    appendage_bodies: np.ndarray  # APPENDAGES
    end_effector_bodies: np.ndarray  # END_EFFECTORS
    body_ids: dict
    sensor_velocimeter: slice
    sensor_gyro: slice
    sensor_accelerometer: slice
    walker_geom_mask: np.ndarray  # (ngeom,) bool: geom belongs to the walker
    fatal_geom_mask: np.ndarray  # walker geoms whose ground contact ends an episode
    camera_egocentric: int

    @classmethod
    def from_model(cls, model: mujoco.MjModel, prefix: str = PREFIX) -> "Humanoid":
        def jid(name):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if i < 0:
                raise KeyError(f"model has no joint {name!r}")
            return i

        def bid(name):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + name)
            if i < 0:
                raise KeyError(f"model has no body {prefix + name!r}")
            return i

        root_joint = next(j for j in range(model.njnt)
                          if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                          and mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j).startswith(prefix))
        hinges = [j for j in range(model.njnt)
                  if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
                  and mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j).startswith(prefix)]
        qa, va = model.jnt_qposadr[root_joint], model.jnt_dofadr[root_joint]
        names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)[len(prefix):] for j in hinges)
        walker_acts = [a for a in range(model.nu)
                       if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a).startswith(prefix)]
        hinge_index = {j: i for i, j in enumerate(hinges)}
        actuator_joint = np.array([hinge_index[model.actuator_trnid[a, 0]] for a in walker_acts])

        def sensor(name):
            s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, prefix + name)
            adr = model.sensor_adr[s]
            return slice(adr, adr + model.sensor_dim[s])

        root = bid("root")
        # Walker geoms: every geom of a body below the walker's root.
        walker_bodies = np.zeros(model.nbody, bool)
        for b in range(model.nbody):
            p = b
            while p > 0 and p != root:
                p = model.body_parentid[p]
            walker_bodies[b] = p == root
        walker_geoms = walker_bodies[model.geom_bodyid]
        allowed = np.isin(model.geom_bodyid, [bid(n) for n in CONTACT_ALLOWED_BODIES])
        body_ids = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)[len(prefix):]: b
                    for b in np.flatnonzero(walker_bodies)}
        return cls(
            model=model,
            root_qpos=slice(qa, qa + 7), root_qvel=slice(va, va + 6),
            joint_qpos=model.jnt_qposadr[hinges].copy(), joint_qvel=model.jnt_dofadr[hinges].copy(),
            joint_names=names, joint_range=model.jnt_range[hinges].copy(),
            actuators=np.array(walker_acts), actuator_joint=actuator_joint,
            root_body=root,
            appendage_bodies=np.array([bid(n) for n in APPENDAGES]),
            end_effector_bodies=np.array([bid(n) for n in END_EFFECTORS]),
            body_ids=body_ids,
            sensor_velocimeter=sensor("sensor_root_veloc"),
            sensor_gyro=sensor("sensor_root_gyro"),
            sensor_accelerometer=sensor("sensor_root_accel"),
            walker_geom_mask=walker_geoms,
            fatal_geom_mask=walker_geoms & ~allowed,
            camera_egocentric=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, prefix + "egocentric"),
        )

    @property
    def num_joints(self) -> int:
        return len(self.joint_qpos)

    def joint_parts(self) -> dict[str, np.ndarray]:
        """Indices (into the hinge joints) of each body part of `BODY_PARTS`; every joint in one."""
        parts = {p: np.array([i for i, n in enumerate(self.joint_names) if any(s in n for s in stems)], int)
                 for p, stems in BODY_PARTS.items()}
        covered = np.sort(np.concatenate(list(parts.values())))
        if not np.array_equal(covered, np.arange(self.num_joints)):
            missing = sorted(set(range(self.num_joints)) - set(covered.tolist()))
            raise ValueError(f"joints in no body part: {[self.joint_names[i] for i in missing]}")
        return parts

    def pose_to_ctrl(self, joint_angles: np.ndarray) -> np.ndarray:
        """Normalized action in [-1, 1] (actuator order) that targets the given joint angles."""
        lo, hi = self.joint_range[self.actuator_joint].T
        q = joint_angles[..., self.actuator_joint]
        return np.clip((2 * q - (hi + lo)) / (hi - lo), -1, 1)

    def ctrl_to_pose(self, ctrl: np.ndarray) -> np.ndarray:
        """Joint angles (model joint order) targeted by a normalized action."""
        lo, hi = self.joint_range[self.actuator_joint].T
        q = np.empty(ctrl.shape[:-1] + (self.num_joints,))
        q[..., self.actuator_joint] = 0.5 * (ctrl * (hi - lo) + hi + lo)
        return q

    def fatal_contact(self, data: mujoco.MjData) -> bool:
        """True when a walker body other than hands/feet touches a non-walker geom."""
        n = data.ncon
        if n == 0:
            return False
        g = data.contact.geom[:n]
        fatal, walker = self.fatal_geom_mask, self.walker_geom_mask
        return bool(np.any((fatal[g[:, 0]] & ~walker[g[:, 1]]) | (fatal[g[:, 1]] & ~walker[g[:, 0]])))
