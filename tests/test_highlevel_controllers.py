"""The low-level controllers as decision-level environments over the tasks: how long a
decision runs, what the body receives, the flags, masks and refused actions; depth and
camera geometry of the task observations."""
from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from hvc_core.highlevel.controllers import ActionError, _policy_action, make_controller
from hvc_core.sim.render import depth_to_points
from hvc_core.tasks import make_task_env


@pytest.fixture(scope="module")
def gtt():
    return make_task_env("go_to_target", seed=0)


def test_fragment_runs_its_skill_for_k_steps_from_its_tau(gtt):
    dec = make_controller("fragments", gtt)
    dec.reset(3)
    i = next(j for j, f in enumerate(dec.fragments) if f["skill"] == "run" and f["index"] == 2)
    f = dec.fragments[i]
    skill = dec.skills["run"]
    proprio = gtt.sim.proprioception()
    expected_first = _policy_action(skill.policy, proprio, skill.phase(f["start_frame"]))
    d = dec.step(i)
    assert d.steps == f["length"] == 3 or d.done
    np.testing.assert_allclose(d.low_level_actions[0], np.clip(expected_first, -1, 1), atol=1e-6)
    assert d.decision_next == [False] * (d.steps - 1) + [True]
    assert len(d.observations) == d.steps and "target" in d.observations[-1]
    with pytest.raises(ActionError, match="out of range"):
        dec.step(len(dec.fragments))


def test_switching_mask_and_refused_behaviour(gtt):
    dec = make_controller("switching", gtt, start_behaviour="stand")
    dec.reset(1)
    assert dec.current == "stand"
    mask = dec.action_mask()
    assert mask.tolist() == [b in dec.graph["transitions"]["stand"] for b in dec.behaviours]
    refused = dec.behaviours.index("left_turn")
    assert not mask[refused]
    with pytest.raises(ActionError, match="not permitted after 'stand'"):
        dec.step(refused)
    from hvc_core.skills.controllers import segment_steps
    run = dec.behaviours.index("run")
    exit_, entry, _ = dec.cuts[("stand", "run")]
    want = segment_steps(dec.segments["stand"], dec.frame, exit_)
    d = dec.step(run)
    assert d.steps == want or d.done
    assert dec.current == "run" and dec.frame == entry


def test_steerable_holds_u_for_a_cycle_and_refuses_out_of_range(gtt):
    dec = make_controller("steerable", gtt)
    dec.reset(2)
    with pytest.raises(ActionError, match="outside"):
        dec.step(1.6)
    d = dec.step(0.5)
    assert d.steps == dec.clip.num_frames or d.done


def test_controller_starts_are_frames_of_the_controllers_own_reference_entered_in_phase():
    """`start="controller"`: the start pose is a frame of the controller's own reference and
    the controller enters it there, so the steerable run cycle (which falls within its first
    cycle from most core-clip poses) runs on from its start."""
    from hvc_core.tasks import TaskEnv, make_task
    env = TaskEnv(make_task("go_to_target"), start="controller", seed=0)
    steer = make_controller("steerable", env)
    root = env.sim.humanoid.joint_qpos
    lengths = []
    for seed in range(3):
        steer.reset(seed)
        name, k = env.starts.last
        assert name == steer.clip.id and steer.frame == k
        # the joints are those of frame k of the gait cycle (the root is moved to the spawn)
        np.testing.assert_allclose(env.data.qpos[root], steer.clip.qpos[k, 7:], atol=1e-9)
        n = 0
        while n < 150:
            d = steer.step([0.0])
            n += d.steps
            if d.done:
                break
        lengths.append(n if not d.terminated else -n)
    assert all(n >= 150 for n in lengths), lengths

    env = TaskEnv(make_task("go_to_target"), start="controller", seed=0)
    sw = make_controller("switching", env)
    seen = set()
    for seed in range(12):
        sw.reset(seed)
        name, k = env.starts.last
        seen.add(name)
        assert sw.current == name and sw.frame == k
        assert k < sw.segments[name].num_frames - (0 if sw.segments[name].cyclic else 1)
        np.testing.assert_allclose(env.data.qpos[root], sw.segments[name].qpos[k, 7:], atol=1e-9)
    assert len(seen) > 1  # drawn across the behaviours


def test_end_to_end_and_ball_are_one_step_per_decision():
    env = make_task_env("go_to_target", seed=0)
    dec = make_controller("end_to_end", env)
    dec.reset(0)
    d = dec.step(np.zeros(56))
    assert d.steps == 1 and d.decision_next == [True]
    with pytest.raises(ActionError, match="56"):
        dec.step(np.zeros(3))
    ball = make_task_env("go_to_target", body="ball", seed=0)
    bdec = make_controller("ball", ball)
    o = bdec.reset(0)
    x0 = ball.data.xpos[ball.sim.root_body].copy()
    for _ in range(40):
        d = bdec.step(np.array([1.0, 0.0]))
    assert d.steps == 1 and o["proprioception"].shape == (ball.sim.proprio_size,)
    assert np.linalg.norm(ball.data.xpos[ball.sim.root_body][:2] - x0[:2]) > 0.1  # it rolled
    with pytest.raises(ValueError, match="drives the humanoid"):
        make_controller("fragments", ball)


def test_depth_reads_back_a_wall_at_a_known_distance():
    env = make_task_env("walls", depth=True, start="upright", seed=0)
    env.reset(0)
    m, d = env.model, env.data
    cam = env.camera()
    axis = -cam["rotation"][:, 2]  # the optical axis in the world
    # move wall 0 across the corridor, 2.5 m ahead of the camera along its view direction
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wall_0")
    ahead = cam["position"][0] + 2.5
    m.geom_pos[g] = [ahead + m.geom_size[g][0], cam["position"][1], 1.5]
    m.geom_size[g][1] = 5.0
    m.geom_rbound[g] = np.linalg.norm(m.geom_size[g])
    m.geom_aabb[g][3:] = m.geom_size[g]
    mujoco.mj_forward(m, d)
    obs = env.observation()
    pts = depth_to_points(obs["depth"], cam["intrinsics"], cam["position"], cam["rotation"]).reshape(64, 64, 3)
    centre = pts[28:36, 28:36].reshape(-1, 3)
    assert abs(axis[0]) > 0.8  # the walker looks down the corridor
    np.testing.assert_allclose(centre[:, 0], ahead, atol=0.01)
    assert obs["depth"].dtype == np.float32 and obs["depth"].shape == (64, 64)


def _hvc(*args):
    return subprocess.run([sys.executable, "-m", "hvc_core", *args], capture_output=True, text=True, timeout=300)


def test_cli_play_json_and_bad_input(tmp_path):
    r = _hvc("tasks", "play", "--task", "go_to_target", "--controller", "end_to_end", "--episodes", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["episodes"] == 2 and out["task"] == "go_to_target" and out["start"] == "reference"
    lo, hi = out["return_ci95"]
    assert lo <= out["mean_return"] <= hi and "target_reached_fraction" in out and out["decisions_per_episode"] > 0
    r = _hvc("tasks", "play", "--task", "go_to_target", "--controller", "jump", "--episodes", "1")
    assert r.returncode == 2 and "valid: fragments, switching, steerable, end_to_end, ball" in r.stderr
    lib = json.loads(open("hvc_core/data/fragments.json").read())
    lib["skills"][0]["checkpoint"] = str(tmp_path / "gone.pt")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(lib))
    r = _hvc("tasks", "play", "--task", "walls", "--controller", "fragments", "--fragments", str(bad), "--episodes", "1")
    assert r.returncode == 2 and "does not exist" in r.stderr and r.stderr.count("\n") == 1
    r = _hvc("tasks", "play", "--task", "go_to_target", "--controller", "steerable", "--start", "nowhere")
    assert r.returncode == 2 and "invalid choice: 'nowhere'" in r.stderr
