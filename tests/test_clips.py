import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hvc_core.mocap.clip import Clip, blend_cycle, finite_difference_qvel
from hvc_core.mocap.importer import drop_tpose
from hvc_core.mocap.bvh import parse_bvh


def test_finite_differences_match_analytic_trajectory(importer):
    """Joints q = a·sin(ωt), root moving at constant velocity and spinning about z."""
    r = importer.retargeter
    model, h = r.model, r.humanoid
    dt, n = 1 / 30, 40
    t = np.arange(n) * dt
    omega, amp, v_lin, yaw_rate = 2.0, 0.3, np.array([1.0, -0.5, 0.2]), 0.8
    qpos = np.tile(r.neutral_qpos, (n, 1))
    qpos[:, :3] = r.neutral_qpos[:3] + t[:, None] * v_lin
    base = Rotation.from_quat(r.neutral_qpos[[4, 5, 6, 3]])
    rots = Rotation.from_rotvec(np.outer(t * yaw_rate, [0, 0, 1])) * base
    qpos[:, 3:7] = rots.as_quat()[:, [3, 0, 1, 2]]
    qpos[:, h.joint_qpos] = amp * np.sin(omega * t)[:, None]
    qvel = finite_difference_qvel(model, qpos, dt)
    inner = slice(1, n - 1)
    assert np.allclose(qvel[inner, :3], v_lin, atol=1e-9)
    # Angular velocity in the root frame = base⁻¹ applied to the world z rate.
    local = (rots[inner].inv()).apply(np.array([0, 0, yaw_rate]))
    assert np.allclose(qvel[inner, 3:6], local, atol=1e-9)
    # Central difference of a sine: exact value a·ω·cos(ωt)·sinc-factor; O(dt²) error.
    analytic = amp * omega * np.cos(omega * t[inner])
    assert np.abs(qvel[inner][:, h.joint_qvel] - analytic[:, None]).max() < amp * omega ** 3 * dt ** 2 / 6 + 1e-9


def test_tpose_detected_and_dropped(mocap_dir):
    full = parse_bvh(mocap_dir / "09_04.bvh")
    dropped, was = drop_tpose(full)
    assert was and dropped.num_frames == full.num_frames - 1
    window = parse_bvh(mocap_dir / "91_53.bvh")  # starts with real motion, no T-pose
    assert not drop_tpose(window)[1]
    # A whole file of a static pose still starts with the T-pose; the rest is kept.
    static, was = drop_tpose(parse_bvh(mocap_dir / "82_18.bvh"))
    assert was and static.num_frames == 10
    assert not drop_tpose(static)[1]  # the calibration pose itself is not mistaken for one


def test_cycles_isolated_for_gaits_only(shipped_library):
    for cid, clip in shipped_library.items():
        if clip.category in ("walk", "run"):
            assert clip.cyclic, cid
            assert 0.45 <= clip.duration_s <= 1.6, cid
        if clip.category in ("stand", "pose", "jump", "turn_left", "turn_right", "about_face"):
            assert not clip.cyclic, cid


def test_blended_cycle_is_seamless(shipped_library):
    clip = shipped_library["09_04"]
    q = clip.qpos
    step = np.abs(np.diff(q[:, 7:], axis=0)).max(axis=1)
    seam = np.abs(q[0, 7:] - q[-1, 7:]).max()
    assert seam <= 1.5 * step.max()
    # Velocities wrap: the first frame's velocity is a central difference across the seam.
    assert np.linalg.norm(clip.qvel[0] - clip.qvel[1]) < 3 * np.linalg.norm(clip.qvel[1] - clip.qvel[2]) + 1.0


def test_blend_cycle_removes_mismatch_exactly():
    n = 10
    q = np.zeros((n + 1, 63))
    q[:, 3] = 1.0
    q[:, 7:] = np.linspace(0, 1, n + 1)[:, None]  # drifts by 1 over the cycle
    q[:, 0] = np.arange(n + 1) * 0.1
    loop, disp = blend_cycle(q, 0, n)
    assert loop.shape == (n, 63)
    assert np.allclose(loop[:, 7:], 0.0)  # the drift is exactly the mismatch
    assert np.allclose(disp, [1.0, 0, 0])


def test_library_round_trip(tmp_path, shipped_library):
    from hvc_core.mocap.clip_library import load_library, save_library
    sub = {k: shipped_library[k] for k in ("09_04", "77_02")}
    save_library(tmp_path / "lib.h5", sub)
    back = load_library(tmp_path / "lib.h5")
    assert set(back) == set(sub)
    for k in sub:
        assert np.array_equal(back[k].qpos, sub[k].qpos)
        assert np.allclose(back[k].qvel, sub[k].qvel, atol=1e-5)
        assert back[k].summary() == sub[k].summary()
        assert set(back[k].features) == set(sub[k].features)


def test_reference_features_come_from_posing(importer, shipped_library):
    clip = shipped_library["12_01"]
    feats = importer.poser.features(clip.qpos[:3], clip.qvel[:3])
    assert np.allclose(feats["end_effectors"], clip.features["end_effectors"][:3], atol=1e-5)
    # Feet are near the floor at some point of a walk cycle.
    foot = [importer.retargeter.humanoid.body_ids[b] for b in ("lfoot", "rfoot")]
    ids = sorted(importer.retargeter.humanoid.body_ids.values())
    z = clip.features["body_pos"][:, [ids.index(f) for f in foot], 2]
    assert 0.0 < z.min() < 0.15


def test_resampled_clip_keeps_motion(importer, shipped_library):
    clip = shipped_library["09_04"]
    fast = clip.resampled(100 / 3, importer.poser)
    assert fast.num_frames == int(np.floor(clip.duration_s * 100 / 3 + 1e-6))
    assert fast.frame_rate == pytest.approx(100 / 3)
    # Same start pose, and mean joint speed preserved within 10 %.
    assert np.allclose(fast.qpos[0], clip.qpos[0])
    h = importer.retargeter.humanoid
    s0 = np.abs(clip.qvel[:, h.joint_qvel]).mean()
    s1 = np.abs(fast.qvel[:, h.joint_qvel]).mean()
    assert s1 == pytest.approx(s0, rel=0.1)


def test_summary_mean_joint_speed_leaves_the_root_out():
    qvel = np.zeros((2, 6 + 3))
    qvel[:, :6] = 100.0  # root velocities: not joints
    qvel[0, 6:] = [1.0, -2.0, 3.0]
    clip = Clip("c", "c.bvh", "run", 30.0, np.zeros((2, 7 + 3)), qvel)
    assert clip.summary()["mean_joint_speed_rad_s"] == 1.0  # (1 + 2 + 3 + 0 + 0 + 0) / 6
