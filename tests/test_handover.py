"""Handover starts: a skill's episode begun in another skill's state, its reference laid out
from the walker's root position and heading."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hvc_core.skills.handover import HandoverConfig, HandoverStarts
from hvc_core.skills.build import SkillConfig, config_from_dict, config_to_dict, make_env
from hvc_core.tracking.env import TrackingEnv, root_heading
from hvc_core.tracking.reward import tracking_reward


def _turned(q, v, yaw, shift):
    """A humanoid state turned about z by `yaw` and moved by `shift` (world-frame velocities
    turned with it; the free joint's angular velocity is in the body frame and stays)."""
    rz = Rotation.from_rotvec([0.0, 0.0, yaw])
    q, v = q.copy(), v.copy()
    q[:3] = rz.apply(q[:3]) + [shift[0], shift[1], 0.0]
    q[3:7] = (rz * Rotation.from_quat(q[[4, 5, 6, 3]])).as_quat()[[3, 0, 1, 2]]
    v[:3] = rz.apply(v[:3])
    return q, v


def test_reset_into_lays_the_reference_out_from_the_walker(shipped_library):
    env = TrackingEnv(shipped_library["09_04"], seed=0)
    env.reset(start_frame=6)
    plain = env.ref
    q, v = _turned(plain.qpos[0], plain.qvel[0], 1.1, (3.0, -2.0))
    obs = env.reset_into(q, v, 6)
    assert env.handed_over and env.frame == env.start_frame == 6
    ref = env.ref
    assert np.allclose(ref.qpos[0, :2], q[:2]) and ref.qpos[0, 2] == pytest.approx(plain.qpos[0, 2])
    assert root_heading(ref.qpos[0, 3:7]) == pytest.approx(root_heading(q[3:7]))
    # the whole path turned by the same 1.1 rad about its start, joint angles untouched
    rz = Rotation.from_rotvec([0.0, 0.0, 1.1])
    assert np.allclose(ref.qpos[:, :2] - ref.qpos[0, :2], rz.apply(plain.qpos[:, :3] - plain.qpos[0, :3])[:, :2], atol=1e-9)
    assert np.array_equal(ref.qpos[:, 7:], plain.qpos[:, 7:]) and np.array_equal(ref.end_effectors, plain.end_effectors)
    assert np.allclose(ref.body_vel, rz.apply(plain.body_vel))
    # the walker is exactly on its (laid out) reference: a perfect reward, as at a plain start
    r, _ = tracking_reward(env.walker_features(), env.reference_features(6))
    assert r == pytest.approx(1.0, abs=1e-4)
    assert obs[-1] == pytest.approx(6 / env.clip.num_frames)
    env.reset(start_frame=6)
    assert not env.handed_over and np.allclose(env.ref.qpos, plain.qpos)


def test_handover_starts_come_from_the_donor_skill_and_are_seeded():
    cfg = config_to_dict(dataclasses.replace(SkillConfig(clip="09_04"), handover=HandoverConfig(
        skills=("stand",), fraction=1.0, min_steps=4, max_steps=8)))
    assert config_from_dict(cfg).handover.skills == ("stand",)  # round trip, a tuple again
    a, b = make_env(cfg, "train", seed=5), make_env(cfg, "train", seed=5)
    starts = []
    for _ in range(3):
        oa, ob = a.reset(), b.reset()
        assert a.handed_over and np.array_equal(oa, ob)
        d = a.sim.data
        assert np.allclose(a.ref.qpos[0, :2], d.qpos[:2])  # laid out from where stand left the walker
        assert root_heading(a.ref.qpos[0, 3:7]) == pytest.approx(root_heading(d.qpos[3:7]))
        starts.append(a.start_frame)
        r, _ = tracking_reward(a.walker_features(), a.reference_features(a.frame))
        assert r < 0.9  # standing is not running: the run skill starts off its reference
    donor = a.handover.donors[0][1]
    assert donor.clip.id == "77_02" and a.handover.drawn == 3 and a.handover.fallen == 0
    assert make_env(cfg, "eval", seed=5).handover is None  # held-out evaluation starts plainly
    off = make_env({**cfg, "handover": {**cfg["handover"], "fraction": 0.0}}, "train", seed=5)
    off.reset()
    assert not off.handed_over


@pytest.mark.parametrize("flags, message", [
    (["--handover-from", "no_such_skill"], "no zoo file no_such_skill.pt"),
    (["--handover-from", "stand", "--handover-fraction", "1.5"], "must be in [0, 1]"),
    (["--handover-fraction", "0.3"], "give --handover-from too"),
])
def test_bad_handover_flags_are_one_line(tmp_path, flags, message):
    run = tmp_path / "r"
    r = subprocess.run([sys.executable, "-m", "hvc_core", "train-ll", "--clip", "09_04", "--run", str(run),
                        "--steps", "10", "--serial", *flags], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not run.exists()


def test_a_donor_that_is_not_a_single_clip_skill_is_refused():
    with pytest.raises(ValueError, match="donors are single-clip skills"):
        HandoverStarts(HandoverConfig(skills=("steerable",)))
