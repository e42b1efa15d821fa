"""The layouts hvc draws itself (forage's maze, hvc_core/tasks/maze_layout.py; the walls and
the gaps corridors) against dm_control's own: for the same seeds the spec edited in place
compiles to the model that dm_control's MJCF compiles to, spawns the walker in the same
place, renders the same frame and steps to the same rewards."""
import mujoco
import numpy as np
import pytest

from hvc_core.tasks import TaskEnv, make_task

SEEDS = (0, 1, 2, 3)


FAST = ("forage", "walls", "gaps")


def _env(name: str, fast: bool) -> TaskEnv:
    task = make_task(name)
    task.fast_layout = fast
    return TaskEnv(task, start="upright", seed=0)


def _names(model, kind, n):
    return [mujoco.mj_id2name(model, kind, i) for i in range(n)]


def _material_table(model):
    rgb = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
    out = {}
    for i in range(model.nmat):
        t = model.mat_texid[i, rgb]
        out[model.material(i).name] = (tuple(np.round(model.mat_texrepeat[i], 12)), model.texture(t).name if t >= 0 else "",
                                       tuple(model.mat_rgba[i]))
    return out


@pytest.fixture(scope="module", params=FAST)
def envs(request):
    fast, slow = _env(request.param, True), _env(request.param, False)
    yield fast, slow
    fast.close()
    slow.close()


def test_fast_layout_compiles_to_dm_controls_model(envs):
    fast, slow = envs
    edited = 0
    for seed in SEEDS:
        of, os_ = fast.reset(seed), slow.reset(seed)
        a, b = fast.model, slow.model
        edited += fast.task._layout is not None
        assert slow.task._layout is None
        assert _names(a, mujoco.mjtObj.mjOBJ_GEOM, a.ngeom) == _names(b, mujoco.mjtObj.mjOBJ_GEOM, b.ngeom)
        assert _names(a, mujoco.mjtObj.mjOBJ_BODY, a.nbody) == _names(b, mujoco.mjtObj.mjOBJ_BODY, b.nbody)
        for field in ("geom_type", "geom_contype", "geom_conaffinity", "geom_group", "geom_bodyid", "geom_condim",
                      "body_parentid"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        for field in ("geom_size", "geom_pos", "geom_quat", "geom_margin", "geom_gap", "geom_friction", "geom_rgba",
                      "geom_rbound", "geom_aabb", "body_pos", "body_quat", "body_mass"):
            np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=1e-12, err_msg=field)
        mat = lambda m: [m.material(j).name if j >= 0 else "" for j in m.geom_matid]
        assert mat(a) == mat(b)
        assert _material_table(a) == _material_table(b)
        assert sorted(_names(a, mujoco.mjtObj.mjOBJ_TEXTURE, a.ntex)) == sorted(_names(b, mujoco.mjtObj.mjOBJ_TEXTURE, b.ntex))
        np.testing.assert_array_equal(fast.data.qpos, slow.data.qpos)  # the same spawn and heading
        np.testing.assert_array_equal(fast.task.ground_geom_mask, slow.task.ground_geom_mask)
        assert fast.task.ground_geom_mask.sum() >= 1
        if hasattr(slow.task, "targets"):
            assert len(fast.task.targets) == len(slow.task.targets) > 0
        np.testing.assert_array_equal(of["egocentric"], os_["egocentric"])
    assert edited == len(SEEDS) - 1  # every episode after the first took the fast path


def test_fast_layout_steps_like_dm_controls_model(envs):
    fast, slow = envs
    rs = np.random.RandomState(7)
    for seed in (5, 6):
        fast.reset(seed), slow.reset(seed)
        assert fast.task._layout is not None
        actions = rs.uniform(-0.3, 0.3, (120, fast.sim.action_size))
        for a in actions:
            sf, ss = fast.step(a), slow.step(a)
            assert sf.reward == ss.reward
            assert (sf.terminated, sf.truncated) == (ss.terminated, ss.truncated)
            np.testing.assert_array_equal(fast.data.qpos, slow.data.qpos)
            if sf.terminated:
                break
        assert fast.measure() == slow.measure()


def test_a_moved_target_pays_where_it_stands():
    """Put the walker's root on the last target of a fast-path maze: that sphere, and only
    it, is found and pays its reward."""
    fast = _env("forage", True)
    fast.reset(0)
    fast.reset(9)
    d, m = fast.data, fast.model
    geom, _, reward, _ = fast.task.targets[-1]
    assert not fast.task.activated.any()
    root = fast.sim.humanoid.root_qpos.start
    d.qpos[root:root + 3] += d.geom_xpos[geom] - d.xpos[fast.sim.root_body]
    mujoco.mj_forward(m, d)
    fast.task.substep(d)
    assert fast.task.activated[-1] and fast.task.activated.sum() == 1
    assert fast.task.reward(d) == pytest.approx(reward)
    fast.close()
