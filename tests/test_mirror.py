"""Left–right mirrored clips and skills (hvc_core.mocap.mirror, hvc_core.skills.mirrored)."""
import json

import numpy as np
import pytest
import torch

from hvc_core.cli import main
from hvc_core.mocap.clip_library import load_library, save_library
from hvc_core.mocap.mirror import ClipMirror, mirror_category, mirror_id
from hvc_core.tracking.env import root_heading as _heading
from hvc_core.skills.zoo import ZOO_DIR

IMPORTED = ("16_41", "09_04", "16_49", "77_02")  # left turn, run (cyclic), right turn, stand


@pytest.fixture(scope="module")
def mirror():
    return ClipMirror()


@pytest.fixture(scope="module")
def maps(mirror):
    return mirror.maps


@pytest.fixture(scope="module")
def imported(mocap_dir, importer):
    return {c: importer.import_mirrored(mocap_dir / f"{c}.bvh") for c in IMPORTED}


@pytest.fixture(scope="module")
def mirror_library(tmp_path_factory, shipped_library, mirror):
    """The shipped clips plus the mirror of the left turn, in a copy (never the shipped file)."""
    path = tmp_path_factory.mktemp("mirror") / "clips.h5"
    save_library(path, {**shipped_library, "16_41_mirror": mirror.mirror_clip(shipped_library["16_41"])})
    return path


def _violation(qpos, h):
    lo, hi = h.joint_range.T
    j = qpos[:, h.joint_qpos]
    return np.maximum(lo - j, 0) + np.maximum(j - hi, 0)


def _turn(qpos):
    return float(np.degrees(np.unwrap([_heading(q) for q in qpos[:, 3:7]])[[0, -1]] @ [-1, 1]))


# --- the maps ------------------------------------------------------------------------------
def test_maps_from_the_model(maps):
    h = maps.humanoid
    assert maps.lateral_axis == 0  # the CMU root frame: x to the left, y up, z forward
    assert maps.max_axis_mismatch < 1e-6  # counterpart axes are exact mirror images
    assert set(np.unique(maps.joint_sign)) == {-1.0, 1.0}
    names = h.joint_names
    assert np.array_equal(maps.joint_perm[maps.joint_perm], np.arange(len(names)))
    for a, b in (("lfemurrz", "rfemurrz"), ("rradiusrx", "lradiusrx"), ("lowerbackrz", "lowerbackrz"),
                 ("lowerneckry", "lowerneckry"), ("headrx", "headrx")):
        assert names[maps.joint_perm[names.index(a)]] == b
    for i, n in enumerate(names):  # every left joint has a right one and the centre ones stay
        k = names[maps.joint_perm[i]]
        assert k == n or {n[0], k[0]} == {"l", "r"} and n[1:] == k[1:]
    # a reflected rotation turns the other way: twist (ry) and lean (rz) of the spine change
    # sign, its flexion (rx) does not
    for n, s in (("lowerbackrz", -1), ("lowerbackry", -1), ("lowerbackrx", 1), ("ltibiarx", 1)):
        assert maps.joint_sign[names.index(n)] == s, n
    lo, hi = h.joint_range.T  # counterpart ranges are mirror images (checked when built, too)
    m = maps.joints(np.stack([lo, hi]))
    assert np.allclose(np.minimum(*m), lo) and np.allclose(np.maximum(*m), hi)


def test_maps_are_involutions(maps, shipped_library):
    rng = np.random.default_rng(0)
    c = shipped_library["16_41"]
    assert np.allclose(maps.qpos(maps.qpos(c.qpos)), c.qpos, atol=1e-12)
    assert np.allclose(maps.qvel(maps.qvel(c.qvel)), c.qvel, atol=1e-12)
    a = rng.uniform(-1, 1, (5, len(maps.actuator_perm)))
    assert np.array_equal(maps.action(maps.action(a)), a)
    o = rng.normal(size=(5, len(maps.obs_perm)))
    assert np.array_equal(maps.observation(maps.observation(o)), o)
    t = torch.as_tensor(o, dtype=torch.float32)
    assert torch.equal(maps.observation(t), torch.as_tensor(maps.observation(o), dtype=torch.float32))
    assert np.allclose(np.linalg.norm(maps.qpos(c.qpos)[:, 3:7], axis=1), 1.0)


def test_action_map_is_the_joint_map_through_the_actuators(maps):
    """The position each actuator drives to (zero force) for a mirrored action is the
    mirror of the target of the action: gains and range centres of counterparts agree."""
    h, m = maps.humanoid, maps.humanoid.model
    a = np.random.default_rng(1).uniform(-1, 1, (8, len(h.actuators)))
    assert np.allclose(h.ctrl_to_pose(maps.action(a)), maps.joints(h.ctrl_to_pose(a)))
    gain, b0, b1 = m.actuator_gainprm[h.actuators, 0], m.actuator_biasprm[h.actuators, 0], m.actuator_biasprm[h.actuators, 1]
    held = (gain * a + b0) / -b1  # actuator order
    as_joints = np.empty_like(held)
    as_joints[:, h.actuator_joint] = held
    mirrored = np.empty_like(held)
    mirrored[:, h.actuator_joint] = (gain * maps.action(a) + b0) / -b1
    assert np.allclose(mirrored, maps.joints(as_joints), atol=1e-9)


def test_names_and_categories():
    assert mirror_id("16_41") == "16_41_mirror" and mirror_id("16_41_mirror") == "16_41"
    assert mirror_category("turn_left") == "turn_right" and mirror_category("turn_right") == "turn_left"
    assert mirror_category("run") == "run"


# --- mirrored clips ------------------------------------------------------------------------
def test_mirrored_bodies_are_the_reflection_within_1mm(mirror, shipped_library):
    """FK of every mirrored clip puts every walker body within 1 mm of the reflection of its
    counterpart, at every frame; the exact joint map alone leaves ~5 mm (the model's spine
    and neck sit up to 3.3 mm off its centre line)."""
    worst, worst_exact = 0.0, 0.0
    for cid, clip in shipped_library.items():
        m = mirror.mirror_clip(clip)
        gap = mirror.discrepancy(clip.qpos, m.qpos)
        worst = max(worst, gap.max())
        worst_exact = max(worst_exact, mirror.discrepancy(clip.qpos, mirror.maps.qpos(clip.qpos)).max())
        assert gap.max() <= 1e-3, (cid, gap.max())
        # root pose is the exact reflection; the correction only touches joints
        assert np.allclose(m.qpos[:, :7], mirror.maps.qpos(clip.qpos)[:, :7], atol=1e-12)
        # in range wherever the original is (a limit the original already exceeds is kept
        # exceeded by as much, mirrored)
        assert (_violation(m.qpos, mirror.maps.humanoid).max(axis=1)
                <= _violation(clip.qpos, mirror.maps.humanoid).max(axis=1) + 1e-9).all(), cid
    print(f"worst FK mirror error: {worst * 1e3:.3f} mm corrected, {worst_exact * 1e3:.2f} mm exact map")
    assert 2e-3 < worst_exact < 6e-3


def test_mirroring_twice_gives_the_clip_back(mirror, shipped_library):
    for cid in ("16_41", "09_04", "16_06"):
        c = shipped_library[cid]
        back = mirror.mirror_clip(mirror.mirror_clip(c))
        assert back.id == cid and back.category == c.category and back.source == c.source
        assert np.allclose(back.qpos[:, :7], c.qpos[:, :7], atol=1e-12)  # root: exact
        assert np.abs(back.qpos[:, 7:] - c.qpos[:, 7:]).max() < 0.05  # joints: the correction's null space
        pos = np.linalg.norm(mirror.body_positions(back.qpos) - mirror.body_positions(c.qpos), axis=-1)
        assert pos.max() < 1e-3
        assert np.allclose(back.cycle_displacement, c.cycle_displacement)
        assert back.cyclic == c.cyclic and back.num_frames == c.num_frames


def test_imported_mirror_fit_error_and_ranges(imported, mirror):
    h = mirror.maps.humanoid
    for cid, (c, m) in imported.items():
        assert m.id == f"{cid}_mirror" and m.num_frames == c.num_frames and m.cyclic == c.cyclic
        ratio = m.fit_error_mean / c.fit_error_mean, m.fit_error_max / c.fit_error_max
        print(f"{cid}: fit error mean {c.fit_error_mean:.5f} -> {m.fit_error_mean:.5f} (x{ratio[0]:.4f}), "
              f"max {c.fit_error_max:.5f} -> {m.fit_error_max:.5f} (x{ratio[1]:.4f})")
        assert max(ratio) <= 1.1
        assert m.fit_error_per_frame.shape == (m.num_frames,)
        assert mirror.discrepancy(c.qpos, m.qpos).max() <= 1e-3
        assert (_violation(m.qpos, h).max(axis=1) <= _violation(c.qpos, h).max(axis=1) + 1e-9).all()
        assert np.allclose(m.cycle_displacement, c.cycle_displacement * [1, -1, 1])
        # velocities are finite differences of the mirrored poses (the root's: the exact
        # map of the original's, its angular velocity a pseudovector), features from posing
        assert np.allclose(m.qvel[:, :6], mirror.maps.qvel(c.qvel)[:, :6], atol=1e-6)
        for k in ("body_pos", "end_effectors", "gyro", "velocimeter"):
            assert m.features[k].shape == c.features[k].shape
    run, run_m = imported["09_04"]
    assert run_m.cyclic and abs(run_m.cycle_displacement[0]) > 1.0


def test_library_mirror_fit_error_is_an_upper_bound(imported, mirror):
    """Without the BVH, a mirror's fit error is the original's plus its distance from the
    exact reflection: no less than the one measured against the mirrored BVH joints."""
    for c, measured in imported.values():
        bound = mirror.mirror_clip(c)
        assert bound.fit_error_mean >= measured.fit_error_mean - 1e-9
        assert bound.fit_error_max >= measured.fit_error_max - 1e-9
        assert np.allclose(bound.qpos, measured.qpos)


def test_left_turn_mirrored_turns_right_by_the_same_angle(imported, shipped_library, mirror):
    c, m = imported["16_41"]
    turn, turn_m = _turn(c.qpos), _turn(m.qpos)
    print(f"16_41 turns {turn:.2f} deg, its mirror {turn_m:.2f} deg")
    assert turn > 60 and turn_m == pytest.approx(-turn, abs=0.01)
    assert m.category == mirror_category(c.category)
    shipped = shipped_library["16_41"]
    assert _turn(mirror.mirror_clip(shipped).qpos) == pytest.approx(-_turn(shipped.qpos), abs=0.01)
    assert shipped.category == "turn_left" and mirror.mirror_clip(shipped).category == "turn_right"


def test_observation_map_matches_the_mirrored_state(maps, shipped_library):
    """obs_map(observation of a reference state) = observation of the mirrored state; what
    remains is the model's asymmetry (the head sits 1.3 mm off the centre line; masses of the
    crooked spine move the accelerometer)."""
    from hvc_core.skills.mirrored import observation_gap
    from hvc_core.tracking.env import TrackingEnv
    worst = {}
    for cid in ("16_41", "09_04"):
        c = shipped_library[cid]
        env = TrackingEnv(c)
        for t in range(0, c.num_frames, 4):
            for k, v in observation_gap(maps, env, c.qpos[t], c.qvel[t]).items():
                worst[k] = max(worst.get(k, 0.0), v)
    print("observation map gap:", {k: round(v, 5) for k, v in worst.items()})
    for k in ("joints_pos", "joints_vel", "velocimeter", "gyro", "world_zaxis"):
        assert worst[k] < 1e-5, k
    assert worst["appendages_pos"] < 4e-3
    assert worst["accelerometer"] < 1.0  # of ~10 m/s²; a wrong sign would give several


# --- mirrored skills -----------------------------------------------------------------------
def test_mirrored_policy_baked_equals_wrapper(maps):
    from hvc_core.skills.mirrored import MirroredPolicy, mirrored_q
    from hvc_core.skills.networks import GaussianPolicy, NumpyPolicyMean, QNetwork
    torch.manual_seed(0)
    n, a = len(maps.obs_perm), len(maps.actuator_perm)
    p = GaussianPolicy(n, a, (32, 16))
    p.norm.set(torch.randn(n), torch.rand(n) + 0.5)
    obs = torch.randn(6, n) * 3
    wrapped = MirroredPolicy(p, maps)
    baked = wrapped.baked()
    assert torch.allclose(baked(obs), wrapped(obs), atol=1e-6)
    assert torch.allclose(wrapped(obs), maps.action(p(maps.observation(obs))))
    with torch.no_grad():
        assert np.allclose(NumpyPolicyMean(baked)(obs[0].numpy()), wrapped(obs[0]).numpy(), atol=1e-5)
    assert torch.allclose(MirroredPolicy(baked, maps).baked()(obs), p(obs), atol=1e-6)  # twice: itself
    q = QNetwork(n, a, (32, 16))
    q.norm.set(torch.randn(n), torch.rand(n) + 0.5)
    act = torch.rand(6, a) * 2 - 1
    assert torch.allclose(mirrored_q(q, maps)(obs, act), q(maps.observation(obs), maps.action(act)), atol=1e-5)
    with pytest.raises(ValueError, match="single-clip"):
        MirroredPolicy(GaussianPolicy(n + 4, a, (8,)), maps)


def _evaluate_mirror(skill, library, tmp_path, maps):
    from hvc_core.runs.checkpoint import load_checkpoint
    from hvc_core.skills.mirrored import MirroredPolicy, save_mirrored_skill
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.skills.evaluation import evaluate
    src = ZOO_DIR / f"{skill}.pt"
    out = save_mirrored_skill(src, tmp_path / f"{skill}_mirror.pt", library, maps)
    data = load_checkpoint(out)
    assert data["mirror_of"] == str(src)
    policy, cfg = load_policy(out)
    original, ocfg = load_policy(src)
    assert cfg["clip"] == mirror_id(ocfg["clip"]) and cfg["held_out_every"] == ocfg["held_out_every"]
    env = make_env(cfg, "eval")
    obs = torch.as_tensor(env.reset(start_frame=int(env.start_frames[0])))
    assert torch.allclose(policy(obs), MirroredPolicy(original, maps)(obs), atol=1e-5)
    res = evaluate(policy, env, len(env.start_frames))
    base = evaluate(original, make_env(ocfg, "eval"), len(env.start_frames))
    print(f"{skill}: mirrored skill on {cfg['clip']} held-out starts {res['start_frames']}: fraction tracked "
          f"{res['fraction_tracked']:.3f}, mean reward {res['mean_reward']:.3f} (the skill on its own clip: "
          f"{base['fraction_tracked']:.3f}, {base['mean_reward']:.3f})")
    return out, res


def test_wrapped_left_turn_tracks_its_mirror(mirror_library, tmp_path, maps, capsys):
    out, res = _evaluate_mirror("left_turn", mirror_library, tmp_path, maps)
    assert res["fraction_tracked"] >= 0.9
    # an ordinary skill checkpoint for the CLI and the fragment builder
    capsys.readouterr()
    assert main(["eval-ll", str(out), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["clip"] == "16_41_mirror" and row["fraction_tracked"] >= 0.9
    from hvc_core.skills.fragments import build_fragments
    frags = build_fragments([out], length=3)
    assert {f["clip"] for f in frags["fragments"]} == {"16_41_mirror"}


def test_wrapped_run_tracks_its_mirror(shipped_library, mirror, tmp_path, maps):
    lib = tmp_path / "clips.h5"
    save_library(lib, {"09_04_mirror": mirror.mirror_clip(shipped_library["09_04"])})
    _, res = _evaluate_mirror("run", lib, tmp_path, maps)
    assert res["fraction_tracked"] >= 0.9


def test_cli_zoo_mirror(mirror_library, tmp_path, capsys):
    """`hvc zoo mirror` writes the wrapped skill (the same weights as the function's) and
    refuses a skill whose mirrored clip the library lacks, writing nothing."""
    from hvc_core.runs.checkpoint import load_checkpoint
    from hvc_core.skills.mirrored import save_mirrored_skill
    out = tmp_path / "lt_mirror.pt"
    assert main(["zoo", "mirror", str(ZOO_DIR / "left_turn.pt"), "--library", str(mirror_library), "--out", str(out)]) == 0
    ref = load_checkpoint(save_mirrored_skill(ZOO_DIR / "left_turn.pt", tmp_path / "ref.pt", mirror_library))
    got = load_checkpoint(out)
    assert got["config"]["clip"] == "16_41_mirror"
    for k, v in ref["learner"]["policy"].items():
        assert torch.equal(got["learner"]["policy"][k], v), k
    assert main(["zoo", "mirror", str(ZOO_DIR / "left_turn.pt"), "--library", str(mirror_library), "--out", str(out)]) == 2
    capsys.readouterr()
    bad = tmp_path / "rt_mirror.pt"
    assert main(["zoo", "mirror", str(ZOO_DIR / "right_turn.pt"), "--library", str(mirror_library), "--out", str(bad)]) == 2
    assert "16_49_mirror" in capsys.readouterr().err and not bad.exists()


def test_save_mirrored_skill_refuses(tmp_path, maps, mirror_library):
    from hvc_core.runs.checkpoint import CheckpointError
    from hvc_core.skills.mirrored import save_mirrored_skill
    with pytest.raises(KeyError, match="16_49_mirror"):
        save_mirrored_skill(ZOO_DIR / "right_turn.pt", tmp_path / "x.pt", mirror_library, maps)
    with pytest.raises(CheckpointError, match="single-clip"):
        save_mirrored_skill(ZOO_DIR / "switching.pt", tmp_path / "x.pt", mirror_library, maps)
    assert not (tmp_path / "x.pt").exists()


# --- CLI -----------------------------------------------------------------------------------
def test_cli_import_mirror(tmp_path, mocap_dir, capsys):
    lib = tmp_path / "lib.h5"
    assert main(["mocap", "import", str(mocap_dir / "82_18.bvh"), "--mirror", "--library", str(lib), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == ["82_18", "82_18_mirror"]
    assert rows[1]["fit_error_mean_m"] <= 1.1 * rows[0]["fit_error_mean_m"]
    assert sorted(load_library(lib)) == ["82_18", "82_18_mirror"]
    before = lib.read_bytes()
    assert main(["mocap", "import", str(mocap_dir / "82_18.bvh"), "--mirror", "--library", str(lib)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already exist" in err
    assert lib.read_bytes() == before


def test_cli_mirror_from_library(tmp_path, mocap_dir, capsys):
    lib = tmp_path / "lib.h5"
    assert main(["mocap", "import", str(mocap_dir / "82_18.bvh"), "--library", str(lib)]) == 0
    capsys.readouterr()
    assert main(["mocap", "mirror", "82_18", "--library", str(lib), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == ["82_18_mirror"]
    clips = load_library(lib)
    assert sorted(clips) == ["82_18", "82_18_mirror"]
    before = lib.read_bytes()
    for args, msg in ((["82_18"], "already exist"), (["99_99"], "no clip '99_99'"),
                      (["82_18_mirror"], "already exist"),  # the mirror's mirror is 82_18
                      (["82_18", "82_18_mirror"], "together with their mirrors")):
        assert main(["mocap", "mirror", *args, "--library", str(lib)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("hvc: error: ") and err.count("\n") == 1 and msg in err, err
    assert lib.read_bytes() == before
    assert main(["mocap", "mirror", "82_18", "--library", str(tmp_path / "none.h5")]) == 2
    assert "library file not found" in capsys.readouterr().err
    assert main(["mocap", "mirror", "82_18", "--library", str(lib), "--overwrite"]) == 0
