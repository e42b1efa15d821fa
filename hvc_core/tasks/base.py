"""A task and the control-step environment that runs it on hvc's fast path.

A `Task` (one small class per task, after dm_control's composer) takes its definition from
dm_control's `basic_cmu_2019`: the composer task object built there gives the arena, the
props and their random distributions (`initialize_episode_mjcf`), so hvc's MJCF is
dm_control's. What happens while stepping — rewards, terminations, target activation — is
the hvc task's own NumPy code over the raw model and data, tested equal to dm_control's
(tests/test_tasks_parity.py).

`TaskEnv` puts a task, a body and (for the vision tasks) the 64×64 egocentric camera
together: `reset(seed)` lays out a new arena (recompiling only when the layout changed the
model; the camera's GL context and textures are reused), places the body in its start
state, and `step(action)` is one control step.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from hvc_core.sim.humanoid import CONTROL_TIMESTEP, PHYSICS_TIMESTEP
from hvc_core.tasks.bodies import Body, BodySim
from hvc_core.tasks.starts import StartStates


@dataclasses.dataclass
class TaskStep:
    observation: dict
    reward: float
    terminated: bool  # a disallowed contact (a fall) or the task's own end (all balls found)
    truncated: bool  # the time limit
    fell: bool = False  # terminated by a disallowed contact (or a drop below the floor)


class Task:
    """One task: its dm_control definition, and its rewards and terminations in NumPy."""

    name = ""
    vision = False
    time_limit = 30.0  # seconds
    recompile_each_episode = True  # the layout changes the model (walls, platforms, mazes)
    substeps_matter = False  # a prop reacts after every physics step (target spheres)
    measure_name = ""
    texture_size: int | None = None  # image textures downsampled to at most this many texels a side
    skybox_size: int | None = None  # … and the skybox's (the agent camera never draws it)
    # Later episodes' layouts drawn by hvc itself: dm_control's random draws in dm_control's
    # order, kept as numbers (`draw_layout`) and written into the compiled spec
    # (`apply_layout`) instead of rebuilding dm_control's MJCF in Python and serialising it;
    # each such task is tested to compile to dm_control's model (tests/test_fast_layouts.py).
    fast_layout = False
    _layout = None  # this episode's drawn layout, until the spec has it
    _spec_ready = False

    def mjcf_compiled(self) -> None:
        """The model was just compiled from the definition's MJCF (not from an edited spec)."""
        self._layout = None
        self._spec_ready = True

    def definition(self, walker):
        """The dm_control composer task of basic_cmu_2019 for this walker."""
        raise NotImplementedError

    def regenerate(self, definition, rs: np.random.RandomState) -> None:
        """A new arena layout: drawn by hvc once a spec exists (`fast_layout`), else in the
        definition's MJCF by dm_control's own distributions."""
        self._layout = self.draw_layout(definition, rs) if self.fast_layout and self._spec_ready else None
        if self._layout is None:
            definition.initialize_episode_mjcf(rs)

    def draw_layout(self, definition, rs: np.random.RandomState):
        """dm_control's draws of a new layout, as numbers (tasks with `fast_layout`), or
        None, having drawn nothing, where this arena's layout is not one hvc draws."""
        raise NotImplementedError

    def apply_layout(self, spec: mujoco.MjSpec, layout) -> None:
        """Write a drawn layout into the compiled spec (tasks with `fast_layout`)."""
        raise NotImplementedError

    def needs_recompile(self, definition, model: mujoco.MjModel) -> bool:
        """Whether the new layout in `definition` needs a fresh compile of the model."""
        return self.recompile_each_episode

    def edit_spec(self, definition, spec: mujoco.MjSpec) -> bool:
        """Bring the compiled spec up to the new layout in place, if this task knows how
        (True), instead of converting dm_control's whole MJCF again (False)."""
        if self._layout is None:
            return False
        self.apply_layout(spec, self._layout)
        return True

    def bind(self, definition, model: mujoco.MjModel, body: BodySim) -> None:
        """Index tables of this layout's compiled model."""
        self.body = body
        self._pair_mask = None
        self.ground_geom_mask = np.zeros(model.ngeom, bool)
        for name in self.ground_geom_names(definition):
            self.ground_geom_mask[_geom_id(model, name)] = True

    def ground_geom_names(self, definition) -> list[str]:
        """The arena's ground geoms (a walker geom other than the feet must not touch them)."""
        root = definition.root_entity
        return [g.full_identifier for g in root.ground_geoms] if hasattr(root, "ground_geoms") else []

    def spawn(self, definition, rs: np.random.RandomState, data: mujoco.MjData) -> tuple[np.ndarray, float | None]:
        """Where the body starts this episode: position (x, y, z offset) and yaw (or None)."""
        raise NotImplementedError

    def initialize_episode(self, data: mujoco.MjData) -> None:
        """Reset the task's own state once the body is placed."""

    def substep(self, data: mujoco.MjData) -> None:
        """After every physics step (only called when `substeps_matter`)."""

    def disallowed_contact(self, data: mujoco.MjData) -> bool:
        """A walker geom other than the feet touches the ground (dm_control's rule)."""
        n = data.ncon
        if n == 0:
            return False
        if getattr(self, "_pair_mask", None) is None or self._pair_mask.shape[0] != len(self.ground_geom_mask):
            a, b = self.body.nonfoot_geom_mask, self.ground_geom_mask
            self._pair_mask = np.outer(a, b) | np.outer(b, a)  # (ngeom, ngeom): a disallowed pair
        g = data.contact.geom[:n]
        return bool(self._pair_mask[g[:, 0], g[:, 1]].any())

    def after_step(self, data: mujoco.MjData) -> bool:
        """Whether the episode ends with this step (a fall); called before `reward`."""
        return self.disallowed_contact(data)

    def reward(self, data: mujoco.MjData) -> float:
        raise NotImplementedError

    def observation(self, data: mujoco.MjData) -> dict:
        """Task observations beyond proprioception and the camera."""
        return {}

    def measure(self, data: mujoco.MjData) -> float:
        """The task's own measure of an episode so far (`measure_name`)."""
        raise NotImplementedError


def _geom_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise KeyError(f"compiled model has no geom {name!r}")
    return i


def compile_mjcf(root, texture_size: int | None = None, skybox_size: int | None = None) -> mujoco.MjModel:
    """Compile a dm_control MJCF root with the SPEC's physics time step (as
    `mjcf.Physics.from_mjcf_model` does, tested equal)."""
    return mjcf_spec(root, texture_size, skybox_size).compile()


SKYBOX_FILES = ("file", "fileback", "filedown", "filefront", "fileleft", "fileright", "fileup")


def mjcf_spec(root, texture_size: int | None = None, skybox_size: int | None = None) -> mujoco.MjSpec:
    """The MuJoCo spec of a dm_control MJCF root (its XML and assets), its PNG textures
    downsampled to at most `texture_size` texels a side when given, the skybox's to
    `skybox_size` (default: as the others)."""
    root.option.timestep = PHYSICS_TIMESTEP
    assets = root.get_assets()
    if texture_size or skybox_size:
        sky = {getattr(t, k).get_vfs_filename() for t in root.find_all("texture") if t.type == "skybox"
               for k in SKYBOX_FILES if getattr(t, k, None) is not None}
        size = lambda k: (skybox_size or texture_size) if k in sky else texture_size
        assets = {k: _downsampled_png(k, v, size(k)) if k.endswith(".png") and size(k) else v for k, v in assets.items()}
    return mujoco.MjSpec.from_string(root.to_xml_string(), assets=assets)


_DOWNSAMPLED: dict = {}


def _downsampled_png(name: str, data: bytes, size: int) -> bytes:
    """A PNG shrunk by the integer factor that brings its width to at most `size` (box
    filter, i.e. what the coarser mipmap levels hold). The 64×64 agent camera never sees
    more than a few hundred texels of a 1024² wall texture; the full ones make every new
    GL context upload 64 MB (0.25 s a reset in forage). Cached by asset name (dm_control
    names assets by content hash)."""
    key = (name, size)
    if key not in _DOWNSAMPLED:
        import io

        from PIL import Image
        image = Image.open(io.BytesIO(data))
        factor = max(1, image.width // size)
        if factor > 1:
            image = image.resize((image.width // factor, image.height // factor), Image.BOX)
            buf = io.BytesIO()
            image.save(buf, "PNG")
            data = buf.getvalue()
        _DOWNSAMPLED[key] = data
    return _DOWNSAMPLED[key]


class TaskEnv:
    """A task driven at the control step (0.03 s) by one body, observations as NumPy.

    Observation dict: `proprioception` always; the task's own (`target` for go-to-target);
    `egocentric` (64×64×3 uint8) when vision is on; `depth` (64×64 float32, metres) when
    asked for. `camera()` gives the intrinsics and the pose of the camera now."""

    def __init__(self, task: Task, body: str = "humanoid", vision: bool | None = None, depth: bool = False,
                 start: str = "reference", start_clips: tuple[str, ...] | None = None, image_size: int = 64,
                 seed: int = 0, definition=None):
        self.task, self.body = task, Body(body)
        self.vision = task.vision if vision is None else vision
        self.depth = depth
        self.image_size = image_size
        self.starts = StartStates(start, body, start_clips)
        self.definition = definition if definition is not None else task.definition(self.body.build_walker())
        self.rs = np.random.RandomState(seed)
        self.model: mujoco.MjModel | None = None
        self.sim: BodySim | None = None
        self.camera_renderer = None
        self.steps = 0
        self.max_steps = int(round(task.time_limit / CONTROL_TIMESTEP))

    # --- layout ----------------------------------------------------------------------------
    def _compile(self, edited: bool = False) -> None:
        """Compile this episode's layout: from dm_control's MJCF, or (`edited`) from the spec
        the task has just brought up to date (no XML round trip: ~3 ms instead of ~50)."""
        if not edited:
            self.spec = mjcf_spec(self.definition.root_entity.mjcf_model, self.task.texture_size, self.task.skybox_size)
        self.model = self.spec.compile()
        if not edited:
            self.task.mjcf_compiled()
        self.sim = self.body.bind(self.model)
        self.task.bind(self.definition, self.model, self.sim)
        if self.vision or self.depth:
            from hvc_core.sim.render import egocentric_camera
            if self.camera_renderer is None:
                self.camera_renderer = egocentric_camera(self.model, self.sim.camera, self.image_size)
            else:
                self.camera_renderer.rebind(self.model, self.sim.camera)

    @property
    def data(self) -> mujoco.MjData:
        return self.sim.data

    def reset(self, seed: int | None = None, regenerate: bool = True) -> dict:
        """A new episode: a new layout (unless `regenerate` is False: the definition's current
        MJCF as it is, e.g. one laid out by dm_control), then the start state."""
        if seed is not None:
            self.rs = np.random.RandomState(seed)
        if regenerate:
            self.task.regenerate(self.definition, self.rs)
        if self.model is None or not regenerate:
            self._compile()
        elif self.task.needs_recompile(self.definition, self.model):
            self._compile(edited=self.task.edit_spec(self.definition, self.spec))
        else:  # the layout lives in model parameters (a target, wall boxes): no recompile
            self.task.bind(self.definition, self.model, self.sim)
            uploads = getattr(self.task, "texture_uploads", ())
            if uploads and self.camera_renderer is not None:
                self.camera_renderer.upload_textures(uploads)
        qpos, qvel = self.starts.sample(self.rs, self.model, self.sim)
        self.sim.set_state(qpos, qvel)
        position, yaw = self.task.spawn(self.definition, self.rs, self.data)
        qpos, qvel = self.starts.placed(self.model, self.sim, self.data.qpos.copy(), self.data.qvel.copy(), position, yaw)
        self.sim.set_state(qpos, qvel)
        self.task.initialize_episode(self.data)
        self.steps = 0
        return self.observation()

    def set_physics_state(self, qpos, qvel, act=None, ctrl=None, warmstart=None) -> dict:
        """Put the simulator in a given state exactly (parity tests, re-simulation)."""
        d = self.data
        d.qpos[:], d.qvel[:] = qpos, qvel
        if act is not None:
            d.act[:] = act
        if ctrl is not None:
            d.ctrl[:] = ctrl
        if warmstart is not None:
            d.qacc_warmstart[:] = warmstart
        mujoco.mj_forward(self.model, d)
        self.task.initialize_episode(d)
        return self.observation()

    # --- stepping --------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> TaskStep:
        hook = self.task.substep if self.task.substeps_matter else None
        self.sim.step(action, hook)
        self.steps += 1
        fell = self.task.after_step(self.data)
        reward = self.task.reward(self.data)
        terminated = fell or self.task_done()
        truncated = not terminated and self.steps >= self.max_steps
        return TaskStep(self.observation(), float(reward), bool(terminated), bool(truncated), bool(fell))

    def task_done(self) -> bool:
        return bool(getattr(self.task, "done", lambda: False)())

    def observation(self) -> dict:
        obs = {"proprioception": self.sim.proprioception(), **self.task.observation(self.data)}
        if self.vision:
            obs["egocentric"] = self.camera_renderer.render(self.data).copy()
        if self.depth:
            obs["depth"] = self.camera_renderer.render_depth(self.data).copy()
        return obs

    def camera(self) -> dict:
        """Intrinsics (pinhole, pixels) and world pose of the egocentric camera now."""
        from hvc_core.sim.render import camera_intrinsics, camera_pose
        return {"intrinsics": camera_intrinsics(self.model, self.sim.camera, self.image_size, self.image_size),
                **camera_pose(self.data, self.sim.camera)}

    def measure(self) -> float:
        return float(self.task.measure(self.data))

    def close(self) -> None:
        if self.camera_renderer is not None:
            self.camera_renderer.close()
            self.camera_renderer = None
