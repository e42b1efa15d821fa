"""walls and gaps (SPEC §6): dm_control's `RunThroughCorridor` as basic_cmu_2019 builds it.

A 10 m wide, 100 m long corridor, the walker spawned at x = 0.5 facing down it; reward
max(0, 1 − |v_x − 3| / 3) for the root subtree's forward velocity v_x (dm_control's
`tolerance` with bounds (3, 3), margin 3, linear); the episode ends when a walker geom
other than the feet touches the ground, when an end effector drops below −0.5 m (into a
gap) or after 30 s. Walls: a wall every 4 m, 1–7 m wide, 3 m high, on alternating sides.
Gaps: platforms 0.3–2.5 m long separated by gaps of 0.5–1.25 m. Both with 64×64 vision.
"""
from __future__ import annotations

import mujoco
import numpy as np

from hvc_core.tasks.base import Task
from hvc_core.tasks.spec_edit import sync

CORRIDOR_X_PADDING = 2.0  # dm_control.locomotion.arenas.corridors._CORRIDOR_X_PADDING
WALL_THICKNESS = 0.16  # … _WALL_THICKNESS


def _evaluate(value, rs):
    from dm_control.composer import variation
    return variation.evaluate(value, random_state=rs)


def _fixed_corridor(arena) -> bool:
    """Whether the corridor's own size is fixed (then a new layout moves only the boxes
    inside it, and the planes, which the camera's GL context bakes in, stay)."""
    return all(isinstance(v, (int, float)) for v in (arena._corridor_width, arena._corridor_length))


class RunThroughCorridor(Task):
    vision = True
    time_limit = 30.0
    measure_name = "mean_distance_m"
    target_velocity = 3.0
    terminate_at_height = -0.5
    spawn_x = 0.5

    def arena(self):
        raise NotImplementedError

    def definition(self, walker):
        from dm_control.locomotion.tasks import corridors as corr_tasks
        return corr_tasks.RunThroughCorridor(walker=walker, arena=self.arena(), walker_spawn_position=(0.5, 0, 0),
                                             target_velocity=3.0, physics_timestep=0.005, control_timestep=0.03)

    def spawn(self, definition, rs, data):
        return np.array([self.spawn_x, 0.0, 0.0]), None

    def after_step(self, data):
        if self.disallowed_contact(data):
            return True
        return bool(np.any(data.xpos[self.body.end_effector_bodies, 2] < self.terminate_at_height))

    def reward(self, data):
        mujoco.mj_subtreeVel(self.body.model, data)  # not kept current by the split step
        v = data.subtree_linvel[self.body.root_body, 0]
        return max(0.0, 1.0 - abs(v - self.target_velocity) / self.target_velocity)

    def measure(self, data):
        """Distance travelled down the corridor (root x minus the spawn's), metres."""
        return float(data.xpos[self.body.root_body, 0] - self.spawn_x)


def _set_geom(g, el) -> None:
    """Copy a dm_control geom element's layout attributes onto a spec geom."""
    g.pos = np.asarray(el.pos, float)
    g.size = np.r_[np.asarray(el.size, float), np.zeros(3 - len(el.size))]
    if el.rgba is not None:
        g.rgba = np.asarray(el.rgba, float)


def _sync_boxes(body, spec, boxes) -> None:
    """Bring a body's box geoms to `boxes` [(name, pos, size, rgba)] in place."""
    def update(geom, box):
        geom.name, geom.pos, geom.size, geom.rgba = box

    sync(spec, list(body.geoms), boxes, lambda: body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX), update)


class Walls(RunThroughCorridor):
    """A new layout moves and resizes the 25 wall boxes (one every 4 m from x = 2): the spec
    already compiled is edited and compiled again (the compiler rebuilds the collision
    bounding volumes a moved box needs; tested equal to compiling dm_control's MJCF). From
    the second episode on the boxes are drawn as `WallsCorridor.regenerate` draws them,
    without its MJCF."""

    name = "walls"

    fast_layout = True

    def draw_layout(self, definition, rs):
        """[(name, pos, size, rgba)] of the wall boxes, in dm_control's order of draws."""
        a = definition.root_entity
        if not _fixed_corridor(a):
            return None
        width, length = _evaluate(a._corridor_width, rs), _evaluate(a._corridor_length, rs)
        x = _evaluate(a._wall_gap, rs) - CORRIDOR_X_PADDING
        if a._include_initial_padding:
            x += 2 * CORRIDOR_X_PADDING
        side, walls = 0, []
        while x < length:
            w, h = _evaluate(a._wall_width, rs), _evaluate(a._wall_height, rs)
            rgba = _evaluate(a._wall_rgba, rs)
            if _evaluate(a._swap_wall_side, rs):
                side = 1 - side
            walls.append((f"wall_{len(walls)}", np.array([x, (2 * side - 1) * (width - w) / 2, h / 2]),
                          np.array([WALL_THICKNESS / 2, w / 2, h / 2]), np.asarray(rgba, float)))
            x += _evaluate(a._wall_gap, rs)
        return walls

    def apply_layout(self, spec, layout):
        _sync_boxes(spec.body("walls"), spec, layout)

    def edit_spec(self, definition, spec) -> bool:
        if self._layout is not None:
            return super().edit_spec(definition, spec)
        walls = list(definition.root_entity._walls_body.geom)
        geoms = [spec.geom(w.full_identifier) for w in walls]
        if any(g is None for g in geoms) or len(spec.body("walls").geoms) != len(walls):
            return False
        for g, w in zip(geoms, walls):
            _set_geom(g, w)
        return True

    def arena(self):
        from dm_control.composer.variation import distributions
        from dm_control.locomotion.arenas import corridors as corr_arenas
        return corr_arenas.WallsCorridor(wall_gap=4.0, wall_width=distributions.Uniform(1, 7), wall_height=3.0,
                                         corridor_width=10, corridor_length=100, include_initial_padding=False)


class Gaps(RunThroughCorridor):
    """A new layout has other platforms (their number changes): the ground body's boxes in
    the compiled spec are replaced by the new ones and the spec compiled again (tested
    equal to compiling dm_control's MJCF)."""

    name = "gaps"
    fast_layout = True

    def draw_layout(self, definition, rs):
        """[(name, pos, size, rgba)] of the platforms, in dm_control's order of draws."""
        a = definition.root_entity
        if not _fixed_corridor(a) or a._aesthetic != "default":
            return None
        width, length = _evaluate(a._corridor_width, rs), _evaluate(a._corridor_length, rs)
        first = 3.0 * CORRIDOR_X_PADDING
        boxes = [("start_floor", np.array([first / 2, 0, -WALL_THICKNESS]),
                  np.array([first / 2, width / 2, WALL_THICKNESS]), np.asarray(_evaluate(a._ground_rgba, rs), float))]
        x = first
        while x < length:
            n = _evaluate(a._platform_length, rs)
            pos, size = np.array([x + n / 2, 0, -WALL_THICKNESS]), np.array([n / 2, width / 2, WALL_THICKNESS])
            boxes.append((f"floor_{len(boxes) - 1}", pos, size, np.asarray(_evaluate(a._ground_rgba, rs), float)))
            x += n + _evaluate(a._gap_length, rs)
        return boxes

    def apply_layout(self, spec, layout):
        _sync_boxes(spec.body("ground"), spec, layout)

    def ground_geom_names(self, definition) -> list[str]:
        if self._layout is None:
            return super().ground_geom_names(definition)
        return [definition.root_entity._ground_plane.full_identifier] + [b[0] for b in self._layout]

    def edit_spec(self, definition, spec) -> bool:
        if self._layout is not None:
            return super().edit_spec(definition, spec)
        arena = definition.root_entity
        body = spec.body("ground")
        if body is None:
            return False
        for g in list(body.geoms):
            spec.delete(g)
        for el in arena._ground_body.geom:
            g = body.add_geom(name=el.full_identifier, type=mujoco.mjtGeom.mjGEOM_BOX)
            _set_geom(g, el)
        return True  # the ground plane dm_control moves is the same every layout

    def arena(self):
        from dm_control.composer.variation import distributions
        from dm_control.locomotion.arenas import corridors as corr_arenas
        return corr_arenas.GapsCorridor(platform_length=distributions.Uniform(0.3, 2.5),
                                        gap_length=distributions.Uniform(0.5, 1.25), corridor_width=10,
                                        corridor_length=100)
