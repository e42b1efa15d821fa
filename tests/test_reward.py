import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hvc_core.tracking.reward import (RewardConfig, TrackingFeatures, energies, heading_error, quat_log_distance,
                                     tracking_reward)


def _features(seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    return TrackingFeatures(rng.normal(size=56), rng.normal(size=56), q / np.linalg.norm(q),
                            rng.normal(size=(4, 3)), rng.normal(size=3), rng.normal(size=3))


def test_weights_are_the_paper_values():
    c = RewardConfig()
    assert (c.w_qpos, c.w_qvel, c.w_ori, c.w_gyro, c.w_vel, c.w_ee, c.beta) == (5, 1, 20, 1, 1, 2, 10)
    assert c.w_total == 30


def test_perfect_tracking_gives_exactly_one():
    f = _features()
    r, e = tracking_reward(f, dataclasses.replace(f))
    assert r == 1.0
    assert all(v == 0.0 for v in e.values())


@pytest.mark.parametrize("field, term", [("joints_pos", "qpos"), ("joints_vel", "qvel"), ("root_quat", "ori"),
                                         ("end_effectors", "ee"), ("body_vel", "vel"), ("gyro", "gyro")])
def test_each_term_moves_energy_the_right_way(field, term):
    ref = _features()
    small, big = dataclasses.replace(ref), dataclasses.replace(ref)
    if field == "root_quat":
        rot = Rotation.from_quat(ref.root_quat[[1, 2, 3, 0]])
        for obj, ang in ((small, 0.1), (big, 0.4)):
            q = (Rotation.from_rotvec([0, 0, ang]) * rot).as_quat()
            obj.root_quat = q[[3, 0, 1, 2]]
    else:
        setattr(small, field, getattr(ref, field) + 0.1)
        setattr(big, field, getattr(ref, field) + 0.4)
    r0, e0 = tracking_reward(ref, ref)
    r1, e1 = tracking_reward(small, ref)
    r2, e2 = tracking_reward(big, ref)
    assert 0 == e0[term] < e1[term] < e2[term]
    assert r0 > r1 > r2 > 0
    others = [k for k in e1 if k not in (term, "total")]
    assert all(e1[k] == 0 for k in others)


def test_hand_computed_case():
    z56 = np.zeros(56)
    ref = TrackingFeatures(z56, z56, np.array([1.0, 0, 0, 0]), np.zeros((4, 3)), np.zeros(3), np.zeros(3))
    ang = 1.0  # rotation about x by 1 rad: the quaternion log has norm ang/2
    walker = TrackingFeatures(
        joints_pos=np.full(56, 0.2),                       # E_qpos = 0.2
        joints_vel=np.r_[np.full(28, 1.0), np.full(28, -3.0)],  # E_qvel = mean |.| = 2.0
        root_quat=np.array([math.cos(ang / 2), math.sin(ang / 2), 0, 0]),  # E_ori = 0.5
        end_effectors=np.array([[0.3, 0.4, 0], [0, 0, 0], [0, 0, 0], [0, 0, 1.0]]),  # E_ee = (0.5+1)/4
        body_vel=np.array([1.0, -2.0, 3.0]),               # E_vel = 0.1 · 2 = 0.2
        gyro=np.array([3.0, 4.0, 0.0]))                    # E_gyro = 0.1 · 5 = 0.5
    r, e = tracking_reward(walker, ref)
    expect = {"qpos": 0.2, "qvel": 2.0, "ori": 0.5, "ee": 0.375, "vel": 0.2, "gyro": 0.5}
    for k, v in expect.items():
        assert e[k] == pytest.approx(v, abs=1e-12), k
    total = 5 * 0.2 + 1 * 2.0 + 20 * 0.5 + 2 * 0.375 + 1 * 0.2 + 1 * 0.5  # = 14.45
    assert e["total"] == pytest.approx(total)
    assert r == pytest.approx(math.exp(-10 * 14.45 / 30))


def test_quat_log_distance_sign_invariant():
    q = np.array([0.9, 0.1, 0.3, 0.2])
    q /= np.linalg.norm(q)
    assert quat_log_distance(q, -q) == pytest.approx(0.0, abs=1e-7)
    assert quat_log_distance(np.array([1.0, 0, 0, 0]), np.array([0.0, 0, 0, 1])) == pytest.approx(math.pi / 2)
    assert energies(_features(1), _features(1))["ori"] == pytest.approx(0.0, abs=1e-7)


def test_heading_error_separates_yaw_from_tilt():
    def axis_angle(axis, angle):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        return np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
    upright = np.array([1.0, 0, 0, 0])
    assert heading_error(axis_angle([0, 0, 1], 0.3), upright) == pytest.approx(0.3)
    assert heading_error(axis_angle([0, 0, 1], -3.0), axis_angle([0, 0, 1], 3.0)) == pytest.approx(2 * np.pi - 6.0)
    assert heading_error(axis_angle([1, 0, 0], 0.4), upright) == pytest.approx(0.0, abs=1e-12)  # pure tilt
    assert quat_log_distance(axis_angle([1, 0, 0], 0.4), upright) == pytest.approx(0.2)


def test_quat_log_distance_matches_dm_control_quat_dist():
    from dm_control.utils import transformations as tr
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, q_ref = rng.normal(size=(2, 4))
        q, q_ref = q / np.linalg.norm(q), q_ref / np.linalg.norm(q_ref)
        if np.dot(q, q_ref) < 0:  # dm_control's value is the long way round for these
            q_ref = -q_ref
        expected = float(tr.quat_dist(q, q_ref)[0])
        assert quat_log_distance(q, q_ref) == pytest.approx(expected, abs=1e-5)
        assert quat_log_distance(q, -q_ref) == pytest.approx(expected, abs=1e-5)


def test_heading_aligned_removes_only_the_heading():
    from hvc_core.tracking.reward import heading_aligned
    def axis_angle(axis, angle):
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        return np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]
    def quat_mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    ref = _features(2)
    ref.root_quat = axis_angle([0, 0, 1], 0.7)
    ref.body_vel = np.array([3.0, 0.0, 0.5])
    yawed = dataclasses.replace(ref, root_quat=quat_mul(axis_angle([0, 0, 1], 0.3), ref.root_quat),
                                body_vel=np.array([3.0 * np.cos(0.3), 3.0 * np.sin(0.3), 0.5]))
    r, e = tracking_reward(yawed, ref)
    assert e["ori"] == pytest.approx(0.15) and r < 1.0  # a pure heading error of 0.3 rad costs E_ori = 0.15
    aligned = heading_aligned(yawed, ref)
    np.testing.assert_allclose(aligned.root_quat, ref.root_quat, atol=1e-12)
    np.testing.assert_allclose(aligned.body_vel, ref.body_vel, atol=1e-12)
    assert tracking_reward(aligned, ref)[0] == pytest.approx(1.0)
    # a tilt stays: the walker pitched by 0.4 and yawed by 0.3 keeps E_ori = 0.2 once aligned
    tilted = dataclasses.replace(yawed, root_quat=quat_mul(yawed.root_quat, axis_angle([0, 1, 0], 0.4)))
    assert energies(heading_aligned(tilted, ref), ref)["ori"] == pytest.approx(0.2, abs=1e-9)
    np.testing.assert_array_equal(heading_aligned(tilted, ref).joints_pos, tilted.joints_pos)


def test_turning_by_an_earlier_offset_leaves_only_the_heading_added_since():
    """The heading-increment score: the walker turned by the offset it had one step earlier
    keeps as heading error only its yaw change minus the reference's over that step."""
    from hvc_core.tracking.reward import heading_offset, turned
    def yawed(features, yaw):
        return dataclasses.replace(features, root_quat=np.r_[np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    base = _features(3)
    walker0, ref0 = yawed(base, 0.50), yawed(base, 0.20)  # walker 0.3 rad left of the reference
    walker1, ref1 = yawed(base, 0.58), yawed(base, 0.25)  # walker turns 0.08, reference 0.05
    offset = heading_offset(walker0, ref0)
    assert offset == pytest.approx(-0.3)
    assert heading_error(turned(walker1, offset).root_quat, ref1.root_quat) == pytest.approx(0.03)
    assert heading_error(walker1.root_quat, ref1.root_quat) == pytest.approx(0.33)
    # offsets wrap: the short way round across ±π
    assert heading_offset(yawed(base, 3.0), yawed(base, -3.0)) == pytest.approx(2 * np.pi - 6.0)
    moving = dataclasses.replace(walker1, body_vel=np.array([2.0, 0.0, 0.1]))
    np.testing.assert_allclose(turned(moving, np.pi / 2).body_vel, [0.0, 2.0, 0.1], atol=1e-12)
