"""A new forage maze written straight into the compiled spec, without dm_control's MJCF.

dm_control lays out a new maze by rebuilding its MJCF in Python (walls, texturing planes,
floor tiles, one composer entity per target sphere), and hvc would then write that MJCF out
as XML and parse it again: ≈ 0.35 s of every reset. `draw_layout` makes the same random
draws in the same order as `MazeWithTargets.regenerate` and
`ManyHeterogeneousGoalsMaze.initialize_episode_mjcf` (labmaze's maze, NumPy's global RNG for
the textures, the episode's random state for the target order) and keeps only the numbers;
`apply_layout` replaces the layout's elements of the spec with them, in dm_control's order,
so that the compiled model is the one dm_control's MJCF compiles to (tests/test_maze_layout.py
compares them field by field).
"""
from __future__ import annotations

import dataclasses
import string

import mujoco
import numpy as np

from hvc_core.tasks.spec_edit import set_texture, sync

WALL_GEOM_GROUP = 3  # dm_control.locomotion.arenas.mazes._WALL_GEOM_GROUP
DEFAULT_FLOOR_CHAR = "."
XYAXES = {"x": {-1: [0, -1, 0, 0, 0, 1], 1: [0, 1, 0, 0, 0, 1]},
          "y": {-1: [1, 0, 0, 0, 0, 1], 1: [-1, 0, 0, 0, 0, 1]},
          "z": {-1: [-1, 0, 0, 0, 1, 0], 1: [1, 0, 0, 0, 1, 0]}}  # of the texturing planes


@dataclasses.dataclass
class Plane:
    name: str
    pos: np.ndarray
    size: np.ndarray
    quat: np.ndarray
    material: str


@dataclasses.dataclass
class MazeLayout:
    """One episode's maze: wall boxes, the planes that texture walls and floor, the
    materials those use, and the target spheres (name prefix, position, colours)."""

    walls: list = dataclasses.field(default_factory=list)  # (name, pos, size)
    planes: list = dataclasses.field(default_factory=list)  # Plane, in worldbody order
    materials: list = dataclasses.field(default_factory=list)  # (name, texture, texrepeat)
    targets: list = dataclasses.field(default_factory=list)  # (prefix, pos, rgb1, rgb2, radius)


def _quat(xyaxes) -> np.ndarray:
    x, y = np.asarray(xyaxes[:3], float), np.asarray(xyaxes[3:], float)
    x /= np.linalg.norm(x)
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.column_stack([x, y, np.cross(x, y)]).ravel())
    return q


QUATS = {(axis, sign): _quat(v) for axis, signs in XYAXES.items() for sign, v in signs.items()}


def _cover(layer, char):
    from dm_control.locomotion.arenas import covering
    return covering.make_walls(layer, wall_char=char, make_odd_sized_walls=True)


def _box(arena, block, z: float):
    """Centre and half-size of a covering block, in world metres (dm_control's formulas)."""
    mid_y, mid_x = (block.start.y + block.end.y - 1) / 2, (block.start.x + block.end.x - 1) / 2
    s = arena._xy_scale
    pos = np.array([(mid_x - arena._x_offset) * s, -(mid_y - arena._y_offset) * s, z])
    size = np.array([(block.end.x - mid_x - 0.5) * s, (block.end.y - mid_y - 0.5) * s, 0.0])
    return pos, size


def draw_layout(definition, rs: np.random.RandomState) -> MazeLayout:
    """A new maze with dm_control's draws; NumPy's global RNG must be seeded by the caller
    (as `MazeTask.regenerate` does for the slow path)."""
    arena = definition._maze_arena
    arena._maze.regenerate()
    arena._find_spawn_and_target_positions()
    out = MazeLayout()
    texture = {c: np.random.choice(t) for c, t in arena._wall_textures.items()}
    s, zh = arena._xy_scale, arena._z_height
    for c in arena._wall_textures:
        for i, wall in enumerate(_cover(arena._maze.entity_layer, c)):
            pos, size = _box(arena, wall, zh / 2)
            size[2] = zh / 2
            out.walls.append((f"wall{c}_{i}", pos, size))
            for d, axis in enumerate("xyz"):
                index = [k for k in range(3) if k != d]
                mat = f"wall{c}_{i}_{axis}"
                out.materials.append((mat, texture[c].full_identifier, 2 * size[index] / s))
                delta = np.eye(3)[d]
                for sign, sign_name in ((-1, "neg"), (1, "pos")):
                    if axis == "z" and sign == -1:
                        continue
                    out.planes.append(Plane(f"wall{c}_{i}_texturing_{sign_name}_{axis}", pos + sign * delta * size,
                                            np.r_[size[index], s], QUATS[axis, sign], mat))
    _draw_floor(arena, out)
    positions = list(arena.target_positions)
    rs.shuffle(positions)
    for pos, (prefix, kw) in zip(positions, _target_builders(definition, len(positions), rs)):
        out.targets.append((prefix, np.asarray(pos, float), kw["rgb1"], kw["rgb2"], kw["radius"]))
    return out


def _draw_floor(arena, out: MazeLayout) -> None:
    floors = arena._floor_textures
    main = np.random.choice(floors)
    variations = arena._maze.variations_layer
    for v in DEFAULT_FLOOR_CHAR + string.ascii_uppercase:
        if v not in variations:
            break
        tiles = _cover(variations, v)
        tex = main
        if v != DEFAULT_FLOOR_CHAR:
            if len(floors) == 1:
                return
            while tex is main:
                tex = np.random.choice(floors)
        for i, tile in enumerate(tiles):
            pos, size = _box(arena, tile, 0.0)
            size[2] = arena._xy_scale
            name = f"floor_{i}" if v == DEFAULT_FLOOR_CHAR else f"floor_{v}_{i}"
            out.materials.append((name, tex.full_identifier, 2 * size[:2] / arena._xy_scale))
            out.planes.append(Plane(name, pos, size, np.array([1.0, 0, 0, 0]), name))


def _target_builders(definition, count: int, rs) -> list:
    """(name prefix, builder keywords) of each target, as `_get_targets` makes them (the
    builder shuffle included), without building the entities."""
    fractions = definition._target_type_fractions
    numbers = np.array([int(f * count) for f in fractions])
    errors = fractions - numbers / float(count)
    order = list(np.argsort(errors))
    while numbers.sum() < count:
        numbers[order.pop()] += 1
    if definition._shuffle_target_builders:
        rs.shuffle(definition._target_builders)
    return [(f"target_{kind}_{i}/", definition._target_builders[kind].keywords)
            for kind, n in enumerate(numbers) for i in range(n)]


def _is_layout(name: str) -> bool:
    return name.startswith("wall") or name.startswith("floor_")


def apply_layout(spec: mujoco.MjSpec, layout: MazeLayout) -> None:
    """Bring the spec's walls, texturing/floor planes, their materials and the target
    spheres to `layout`'s."""
    arena = spec.find_default("/")  # dm_control's class of the arena's own elements
    maze_body = spec.body("maze_body")

    def material(m, w):
        m.name, m.texrepeat = w[0], np.asarray(w[2], float)
        set_texture(m, w[1])

    def plane(g, p):
        g.name, g.pos, g.size, g.quat, g.material = p.name, p.pos, p.size, p.quat, p.material
        g.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT  # a plane parsed with xyaxes keeps them

    def wall(g, w):
        g.name, g.pos, g.size = w

    sync(spec, [m for m in spec.materials if _is_layout(m.name)], layout.materials,
          lambda: spec.add_material(default=arena), material)
    sync(spec, [g for g in spec.worldbody.geoms if _is_layout(g.name)], layout.planes,
          lambda: spec.worldbody.add_geom(default=arena, type=mujoco.mjtGeom.mjGEOM_PLANE, contype=0, conaffinity=0),
          plane)
    sync(spec, list(maze_body.geoms), layout.walls,
          lambda: maze_body.add_geom(default=arena, type=mujoco.mjtGeom.mjGEOM_BOX, group=WALL_GEOM_GROUP), wall)

    bodies = [b for b in spec.worldbody.bodies if b.name.startswith("target_")]
    existing = [(b, spec.texture(b.name + "target_sphere"), spec.material(b.name + "target_sphere")) for b in bodies]

    def add_target():
        return (spec.worldbody.add_body(), spec.add_texture(type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                                                            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                                                            width=100, height=100), spec.add_material())

    def target(elements, t):
        body, texture, mat = elements
        prefix, pos, rgb1, rgb2, radius = t
        body.name, body.pos = prefix, pos
        texture.name, texture.rgb1, texture.rgb2 = prefix + "target_sphere", rgb1, rgb2
        mat.name = prefix + "target_sphere"
        set_texture(mat, mat.name)
        geom = body.geoms[0] if body.geoms else body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=[0, 0, 1])
        geom.name, geom.size, geom.material = prefix + "geom", [radius, 0, 0], mat.name
        geom.margin, geom.gap = -2 * radius, 2 * radius

    sync(spec, existing, layout.targets, add_target, target)
