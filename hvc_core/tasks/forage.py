"""forage and heterogeneous_forage (SPEC §6): dm_control's goal mazes as basic_cmu_2019
builds them, with hvc's fast step.

forage: a random 11×11 labmaze (cells of 3 m, up to 4 rooms of 4–5 cells, one spawn and 3
targets per room); every target sphere (radius 0.4, 1 m up) the walker touches pays +50
once and disappears; the episode ends on a disallowed contact (a walker geom other than the
feet on a floor tile), when every sphere is found, or after 30 s. The spawn heading is
random, biased away from the nearest wall as dm_control does (10 rays).
heterogeneous_forage: a fixed 7×7 room with 6 spheres, 3 green and 3 red; per episode one
colour pays +30 and the other −10 (dm_control shuffles the builders), 0.01 per step for
staying alive, 25 s, no spawn rotation.

A sphere is touched when MuJoCo reports a contact with it (its margin −2r and gap 2r make
that a deep overlap), checked after every physics step as dm_control's `after_substep`.

From the second episode on, forage lays out its maze without dm_control's MJCF: the same
random draws written into the compiled spec (`maze_layout`, tested equal to compiling
dm_control's MJCF). Both mazes keep their image textures at 256 texels a side (the agent
camera sees 64×64; docs/tasks.md).
"""
from __future__ import annotations

import contextlib
import functools
import itertools

import mujoco
import numpy as np

from hvc_core.tasks.base import Task

NUM_RAYS = 10  # dm_control random_goal_maze._NUM_RAYS


@contextlib.contextmanager
def _numpy_global_seed(seed: int):
    """dm_control's maze picks textures with NumPy's global RNG: seed it from the episode's
    random state for the duration, then put the caller's global state back."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _textures():
    from dm_control.locomotion.arenas import labmaze_textures
    return (labmaze_textures.SkyBox(style="sky_03"), labmaze_textures.WallTextures(style="style_01"),
            labmaze_textures.FloorTextures(style="style_01"))


class MazeTask(Task):
    vision = True
    substeps_matter = True
    measure_name = "balls_collected"
    randomize_spawn_rotation = True
    texture_size = 256
    skybox_size = 64  # seen only by the third-person video camera

    def regenerate(self, definition, rs):
        """A new maze whose layout, textures and targets all follow the episode's random
        state (dm_control seeds labmaze once per arena; hvc reseeds it per episode)."""
        arena = definition._maze_arena
        maze = arena._maze
        if hasattr(maze, "_random_seed_for_hvc"):
            import labmaze
            arena._maze = labmaze.RandomMaze(random_seed=int(rs.randint(2 ** 31)), **maze._random_seed_for_hvc)
            arena._maze._random_seed_for_hvc = maze._random_seed_for_hvc
        with _numpy_global_seed(int(rs.randint(2 ** 31))):
            super().regenerate(definition, rs)

    def draw_layout(self, definition, rs):
        from hvc_core.tasks.maze_layout import draw_layout
        return draw_layout(definition, rs)

    def apply_layout(self, spec, layout):
        from hvc_core.tasks.maze_layout import apply_layout
        apply_layout(spec, layout)

    def ground_geom_names(self, definition) -> list[str]:
        """The maze's ground is one plane under the floor tiles, the same every episode."""
        if getattr(self, "_ground_names", None) is None:
            self._ground_names = super().ground_geom_names(definition)
        return self._ground_names

    def _target_names(self, definition) -> list[tuple[str, str, int]]:
        """(geom, material, kind) of this episode's target spheres."""
        if self._layout is not None:
            return [(p + "geom", p + "target_sphere", int(p.split("_")[1])) for p, *_ in self._layout.targets]
        return [(t.geom.full_identifier, t.material.full_identifier, kind)
                for kind, group in enumerate(definition._active_targets) for t in group]

    def bind(self, definition, model, body):
        super().bind(definition, model, body)
        self.targets = []  # (geom id, material id, reward, kind)
        rewards = definition._target_type_rewards
        for geom, material, kind in self._target_names(definition):
            g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
            m = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, material)
            self.targets.append((g, m, float(rewards[kind]), kind))
        self.target_geoms = np.array([t[0] for t in self.targets])
        self.target_of_geom = np.full(model.ngeom, -1)  # geom id → target index, or −1
        self.target_of_geom[self.target_geoms] = np.arange(len(self.targets))
        self.target_rewards = np.array([t[2] for t in self.targets])
        self.target_kinds = np.array([t[3] for t in self.targets])
        self.model = model
        self.aliveness_reward = float(definition._aliveness_reward)
        self.activated = np.zeros(len(self.targets), bool)
        self.rewarded = np.zeros(len(self.targets), bool)

    def spawn(self, definition, rs, data):
        arena = definition._maze_arena
        spawns = arena.spawn_positions
        pos = np.array(spawns[rs.randint(0, len(spawns))], float)
        if not self.randomize_spawn_rotation:
            return np.array([pos[0], pos[1], 0.0]), None
        # rays from the spawn point (the walker lifted out of the way, as dm_control does)
        m = self.model
        saved = data.qpos.copy()
        _lift_walker(self.body, data, 100.0)
        mujoco.mj_kinematics(m, data)
        geomid = np.array([-1], np.int32)
        dists = []
        for i in range(NUM_RAYS):
            th = 2 * np.pi * i / NUM_RAYS
            dists.append(mujoco.mj_ray(m, data, np.array([pos[0], pos[1], 0.1]), np.array([np.cos(th), np.sin(th), 0.0]),
                                       None, 1, -1, geomid))
        data.qpos[:] = saved
        mujoco.mj_kinematics(m, data)
        bias = float(definition._rotation_bias_factor)
        remap = lambda x: np.tanh((1 + bias) * np.arctanh(x))
        rotation = 2 * np.pi * int(np.argmax(dists)) / NUM_RAYS + np.pi * (1 + remap(rs.uniform(-1, 1)))
        return np.array([pos[0], pos[1], 0.0]), float(rotation)

    def initialize_episode(self, data):
        self.activated[:] = False
        self.rewarded[:] = False
        for _, mat, _, _ in self.targets:
            self.model.mat_rgba[mat, 3] = 1.0
        self.substep(data)  # dm_control checks activation once at episode start

    def substep(self, data):
        n = data.ncon
        if n == 0 or self.activated.all():
            return
        touched = self.target_of_geom[data.contact.geom[:n]]
        if touched.max() < 0:  # the common case, checked after every physics step
            return
        new = np.zeros(len(self.targets), bool)
        new[touched[touched >= 0]] = True
        new &= ~self.activated
        if new.any():
            self.activated |= new
            for i in np.flatnonzero(new):
                self.model.mat_rgba[self.targets[i][1], 3] = 0.0  # a found sphere vanishes

    def reward(self, data):
        new = self.activated & ~self.rewarded
        self.rewarded |= new
        return self.aliveness_reward + float(self.target_rewards[new].sum())

    def done(self) -> bool:
        return bool(self.activated.all())

    def measure(self, data):
        return float(self.rewarded.sum())


def _lift_walker(body, data, dz: float):
    """Raise the walker's root by dz in qpos (humanoid free joint or ball slide z)."""
    if hasattr(body, "humanoid"):
        data.qpos[body.humanoid.root_qpos.start + 2] += dz
    else:
        data.qpos[body.model.jnt_qposadr[body.slides[2]]] += dz


class Forage(MazeTask):
    name = "forage"
    time_limit = 30.0
    fast_layout = True

    def definition(self, walker):
        import labmaze
        from dm_control.locomotion.arenas import mazes
        from dm_control.locomotion.props import target_sphere
        from dm_control.locomotion.tasks import random_goal_maze
        sky, walls, floors_ = _textures()
        maze_args = dict(height=11, width=11, max_rooms=4, room_min_size=4, room_max_size=5,
                         max_variations=labmaze.defaults.MAX_VARIATIONS, spawns_per_room=1, objects_per_room=3,
                         simplify=labmaze.defaults.SIMPLIFY)
        arena = mazes.RandomMazeWithTargets(x_cells=11, y_cells=11, xy_scale=3, max_rooms=4, room_min_size=4,
                                            room_max_size=5, spawns_per_room=1, targets_per_room=3,
                                            skybox_texture=sky, wall_textures=walls, floor_textures=floors_)
        arena._maze._random_seed_for_hvc = maze_args
        assert isinstance(arena._maze, labmaze.RandomMaze)
        return random_goal_maze.ManyGoalsMaze(
            walker=walker, maze_arena=arena,
            target_builder=functools.partial(target_sphere.TargetSphere, radius=0.4, rgb1=(0, 0, 0.4), rgb2=(0, 0, 0.7)),
            target_reward_scale=50.0, physics_timestep=0.005, control_timestep=0.03)


class HeterogeneousForage(MazeTask):
    name = "heterogeneous_forage"
    time_limit = 25.0
    randomize_spawn_rotation = False
    LEVEL = ("*******\n" "*     *\n" "*  P  *\n" "*     *\n" "*  G  *\n" "*     *\n" "*******\n")

    def definition(self, walker):
        from dm_control.locomotion.arenas import mazes
        from dm_control.locomotion.props import target_sphere
        from dm_control.locomotion.tasks import random_goal_maze
        from labmaze import fixed_maze
        sky, walls, floors_ = _textures()
        maze = fixed_maze.FixedMazeWithRandomGoals(entity_layer=self.LEVEL, variations_layer=None, num_spawns=1,
                                                   num_objects=6)
        arena = mazes.MazeWithTargets(maze=maze, xy_scale=3.0, z_height=2.0, skybox_texture=sky, wall_textures=walls,
                                      floor_textures=floors_)
        # dm_control builds this task with its default physics step (0.001 s); hvc steps every
        # task at the SPEC's 0.005 s (docs/tasks.md lists the difference).
        return random_goal_maze.ManyHeterogeneousGoalsMaze(
            walker=walker, maze_arena=arena,
            target_builders=[
                functools.partial(target_sphere.TargetSphere, radius=0.4, rgb1=(0, 0.4, 0), rgb2=(0, 0.7, 0)),
                functools.partial(target_sphere.TargetSphere, radius=0.4, rgb1=(0.4, 0, 0), rgb2=(0.7, 0, 0))],
            randomize_spawn_rotation=False, target_type_rewards=[30.0, -10.0], target_type_proportions=[1, 1],
            shuffle_target_builders=True, aliveness_reward=0.01, physics_timestep=0.005, control_timestep=0.03)

    # The room is fixed: a new episode moves the six spheres, swaps which colour pays and
    # redraws the wall and floor textures, all of which live in model parameters. They are
    # written into the compiled model (tested equal to a fresh compile, field by field), and
    # the sphere textures whose colour changed are uploaded to the camera again.
    recompile_each_episode = False

    def needs_recompile(self, definition, model) -> bool:
        if getattr(self, "_sphere_textures", None) is None or self._compiled is not model:
            return True
        names = [t.geom.full_identifier for t in itertools.chain(*definition._active_targets)]
        return any(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) < 0 for n in names)

    def bind(self, definition, model, body):
        from dm_control import mjcf
        fresh = getattr(self, "_compiled", None) is not model
        self.texture_uploads = []
        if fresh:  # keep each sphere colour's texture image, by colour
            self._compiled = model
            self._sphere_textures = {}
            for t in itertools.chain(*definition._active_targets):
                i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, t._texture.full_identifier)
                key = _colour(t._texture)
                a, n = model.tex_adr[i], model.tex_width[i] * model.tex_height[i] * model.tex_nchannel[i]
                self._sphere_textures[key] = model.tex_data[a:a + n].copy()
        else:
            for t in itertools.chain(*definition._active_targets):
                frame = mjcf.get_attachment_frame(t.mjcf_model)
                model.body_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame.full_identifier)] = frame.pos
                i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, t._texture.full_identifier)
                image = self._sphere_textures[_colour(t._texture)]
                a = model.tex_adr[i]
                if not np.array_equal(model.tex_data[a:a + len(image)], image):
                    model.tex_data[a:a + len(image)] = image
                    self.texture_uploads.append(int(i))
            rgb = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
            for mat in definition.root_entity.mjcf_model.find_all("material"):
                if mat.texture is not None:
                    m = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, mat.full_identifier)
                    model.mat_texid[m, rgb] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE,
                                                                mat.texture.full_identifier)
            mujoco.mj_setConst(model, body.data)  # derived constants of the moved bodies
        super().bind(definition, model, body)
        # which colour pays this episode: builders are shuffled, type 0 always pays +30
        self.good_colour = "green" if definition._target_builders[0].keywords["rgb1"][1] > 0 else "red"


def _colour(texture) -> tuple:
    return tuple(np.round(np.r_[texture.rgb1, texture.rgb2], 6))
