import numpy as np
import pytest

from hvc_core.tracking.env import TrackingEnv


@pytest.fixture(scope="module")
def run_env(shipped_library):
    return TrackingEnv(shipped_library["09_04"], seed=3)


def _rollout(env, seed, steps=15):
    rng = np.random.default_rng(seed)
    obs = [env.reset()]
    rewards = []
    for _ in range(steps):
        res = env.step(rng.uniform(-1, 1, env.action_size) * 0.2)
        obs.append(res.observation)
        rewards.append(res.reward)
        if res.done:
            break
    return np.array(obs), np.array(rewards)


def test_seeded_determinism(shipped_library):
    a = TrackingEnv(shipped_library["09_04"], seed=7)
    b = TrackingEnv(shipped_library["09_04"], seed=7)
    oa, ra = _rollout(a, 1)
    ob, rb = _rollout(b, 1)
    assert np.array_equal(oa, ob) and np.array_equal(ra, rb)
    starts_a = [a.reset() for _ in range(8)]
    c = TrackingEnv(shipped_library["09_04"], seed=8)
    starts_c = [c.reset() for _ in range(8)]
    assert not all(np.array_equal(x, y) for x, y in zip(starts_a, starts_c))


def test_observation_layout_and_time(run_env):
    env = run_env
    obs = env.reset(start_frame=5)
    assert obs.shape == (env.observation_size,) == (56 + 56 + 15 + 3 + 3 + 3 + 3 + 1,)
    assert obs[-1] == pytest.approx(5 / env.clip.num_frames)  # sawtooth phase of a cyclic clip
    s = env.sim.proprio_slices
    h = env.humanoid
    assert np.allclose(obs[s["joints_pos"]], env.reference_qpos(5)[h.joint_qpos], atol=1e-6)
    assert np.allclose(obs[s["world_zaxis"]], env.sim.data.xmat[h.root_body].reshape(3, 3)[2], atol=1e-6)


def test_reset_in_reference_pose_gives_perfect_features(run_env):
    env = run_env
    env.reset(start_frame=4)
    from hvc_core.tracking.reward import tracking_reward
    r, e = tracking_reward(env.walker_features(), env.reference_features(4))
    assert r == pytest.approx(1.0, abs=1e-4)


def test_termination_when_lying_on_the_ground(run_env):
    env = run_env
    env.reset(start_frame=0)
    q = env.sim.data.qpos.copy()
    q[2] = 0.12  # root just above the floor, body horizontal (neutral quaternion lies flat)
    q[3:7] = [1, 0, 0, 0]
    env.set_state(q, np.zeros(env.sim.model.nv))
    res = env.step(np.zeros(env.action_size))
    assert res.done and res.terminated


def test_standing_start_does_not_terminate_at_once(shipped_library):
    env = TrackingEnv(shipped_library["77_02"], seed=0)
    env.reset(start_frame=0)
    res = env.step(env.humanoid.pose_to_ctrl(env.reference_qpos(1)[env.humanoid.joint_qpos]))
    assert not res.done
    assert res.reward > 0.3


def test_clip_end_ends_episode_without_termination(shipped_library):
    env = TrackingEnv(shipped_library["82_18"], seed=0)
    env.reset(start_frame=env.num_start_frames - 1)
    res = env.step(env.humanoid.pose_to_ctrl(env.reference_qpos(env.frame)[env.humanoid.joint_qpos]))
    assert res.done and not res.terminated


def test_pose_ctrl_round_trip(run_env):
    h = run_env.humanoid
    lo, hi = h.joint_range.T
    q = lo + (hi - lo) * np.random.default_rng(0).uniform(size=56)
    assert np.allclose(h.ctrl_to_pose(h.pose_to_ctrl(q)), q)
