"""go_to_target (SPEC §6): dm_control's `GoToTarget` as basic_cmu_2019 builds it — the
walker and a fixed target (`moving_target` False) spawned uniformly on the 8×8 floor;
reward 1 on every step the root is within 1 m of the target (horizontally); the episode
ends on a disallowed contact (any walker geom but the feet touching the floor) or after
30 s. The target reaches the agent as an egocentric vector (no vision)."""
from __future__ import annotations

import mujoco
import numpy as np
from dm_control.composer import variation

from hvc_core.tasks.base import Task


class GoToTarget(Task):
    name = "go_to_target"
    vision = False
    time_limit = 30.0
    recompile_each_episode = False  # the target's position is a model parameter
    measure_name = "target_reached_fraction"
    distance_tolerance = 1.0

    def definition(self, walker):
        from dm_control.locomotion.arenas import floors
        from dm_control.locomotion.tasks import go_to_target
        return go_to_target.GoToTarget(walker=walker, arena=floors.Floor(), physics_timestep=0.005,
                                       control_timestep=0.03)

    def bind(self, definition, model, body):
        super().bind(definition, model, body)
        self.target_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, definition._target.full_identifier)
        model.site_pos[self.target_site] = definition._target.pos
        # dm_control adds the target *site's* id to its set of ground geom ids; kept so
        # terminations match (that id names the floor plane or nothing a walker touches).
        if self.target_site < model.ngeom:
            self.ground_geom_mask[self.target_site] = True
        self.target_xy = np.array(model.site_pos[self.target_site][:2])
        self.reached = False

    def spawn(self, definition, rs, data):
        x, y = variation.evaluate(definition._walker_spawn_position, random_state=rs)
        return np.array([x, y, 0.0]), None

    def initialize_episode(self, data):
        self.reached = False

    def reward(self, data):
        d = np.linalg.norm(self.target_xy - data.xpos[self.body.root_body][:2])
        if d < self.distance_tolerance:
            self.reached = True
            return 1.0
        return 0.0

    def observation(self, data):
        rot = data.xmat[self.body.root_body].reshape(3, 3)
        vec = (data.site_xpos[self.target_site] - data.xpos[self.body.root_body]) @ rot
        return {"target": vec.astype(np.float32)}

    def measure(self, data):
        return float(self.reached)
