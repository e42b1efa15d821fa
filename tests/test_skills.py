"""Skill training runs, fragments, evaluation, eval-ll, the zoo and the skill CLI."""
import json
import os

import numpy as np
import pytest

from hvc_core.cli import main
from hvc_core.skills.build import SkillConfig
from hvc_core.skills.learner import LearnerConfig
from hvc_core.skills.tracker import SkillTrainer
from hvc_core.skills.zoo import ZOO_DIR
from hvc_core.tracking.env import TrackingConfig
from hvc_core.training.system import SystemConfig
from tests.test_ll_controllers import _ConstantExpert

TINY = dict(steps=200, eval_every=200, checkpoint_every=200, log_every=100, eval_episodes=1,
            learner=LearnerConfig(hidden=(32, 32), pretrain_steps=10, pretrain_episodes=1, batch_size=4),
            system=SystemConfig(min_replay=4, replay_capacity=100))


@pytest.fixture(scope="module")
def skill_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("skills")
    for clip in ("09_04", "77_02"):
        tr = SkillTrainer(SkillConfig(clip=clip, **TINY), root / clip, serial=True, progress=False)
        tr.train()
        tr.close()
    return root


def test_fragments_build_and_list(skill_runs, tmp_path, capsys):
    out = tmp_path / "frags.json"
    assert main(["fragments", "build", "--skills", str(skill_runs / "09_04"), str(skill_runs / "77_02"),
                 "--length", "3", "--out", str(out), "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    # 09_04: a 24-frame cycle at the control rate → 8 fragments; 77_02: 86 steps → 28
    assert counts["per_clip"] == {"09_04": 8, "77_02": 28} and counts["total"] == 36
    lib = json.loads(out.read_text())
    f = lib["fragments"][1]
    assert f["tau_start"] == pytest.approx(3 / 24) and f["tau_end"] == pytest.approx(6 / 24)
    assert len(f["start_key"]) == len(f["end_key"]) == 18
    # redundant copies are added without retraining
    assert main(["fragments", "build", "--skills", str(skill_runs / "09_04"), "--duplicate", "3", "--out",
                 str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["total"] == 24
    assert main(["fragments", "list", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["per_clip"] == {"09_04": 24}


def test_fragment_start_key_is_the_reference_pose(skill_runs):
    from hvc_core.skills.fragments import build_fragments
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.runs.checkpoint import resolve_checkpoint
    lib = build_fragments([skill_runs / "09_04"], length=3)
    _, cfg = load_policy(resolve_checkpoint(skill_runs / "09_04"))
    env = make_env(cfg, "all")
    env.reset(start_frame=6)
    key = lib["fragments"][2]["start_key"]
    assert np.allclose(key[3:6], env.sim.data.xmat[env.humanoid.root_body].reshape(3, 3)[2], atol=1e-4)
    assert np.allclose(key[6:], env.sim.end_effectors_egocentric().ravel(), atol=1e-4)


def test_eval_ll_json(skill_runs, capsys):
    assert main(["eval-ll", str(skill_runs / "09_04"), "--episodes", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"clip", "episodes", "fraction_tracked", "mean_reward", "energy_qpos", "energy_ori"} <= set(res)
    assert res["clip"] == "09_04" and res["episodes"] == 2 and 0 < res["fraction_tracked"] <= 1
    # the heading is part of the root error: a pure heading error ψ gives E_ori = ψ/2 (an
    # upright walker's x axis stays near the ground, so half its heading error bounds E_ori)
    assert 0 <= res["heading_error"] / 2 <= res["energy_ori"] + 1e-9
    # turning the walker onto the reference's heading can only remove error
    assert res["mean_reward"] <= res["mean_reward_heading_aligned"] <= 1.0
    from hvc_core.runs.checkpoint import resolve_checkpoint
    from hvc_core.skills.build import load_policy, make_env
    cfg = load_policy(resolve_checkpoint(skill_runs / "09_04"))[1]
    held_out, every = list(make_env(cfg, "eval").start_frames), list(make_env(cfg, "all").start_frames)
    assert set(res["start_frames"]) <= set(held_out) and len(res["start_frames"]) == 2
    assert main(["eval-ll", str(skill_runs / "09_04"), "--episodes", str(len(every)), "--starts", "all", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["start_frames"] == sorted(int(f) for f in every)


def test_eval_ll_sampled_drives_with_the_policys_gaussian_seeded(capsys):
    def run(*extra):
        assert main(["eval-ll", "hvc_core/data/skills/run.pt", "--episodes", "2", "--json", *extra]) == 0
        return json.loads(capsys.readouterr().out)
    mean, sampled, again, other = run(), run("--sampled"), run("--sampled"), run("--sampled", "--seed", "1")
    assert mean["actions"] == "mean" and sampled["actions"] == "sampled"
    assert sampled["start_frames"] == mean["start_frames"]  # the same starts, other actions
    assert sampled["mean_reward"] == again["mean_reward"]  # seeded
    assert sampled["mean_reward"] != mean["mean_reward"] and sampled["mean_reward"] != other["mean_reward"]
    # σ = 0.1 on every joint target costs tracking reward against the mean action
    assert sampled["mean_reward"] < mean["mean_reward"]
    assert main(["eval-ll", "hvc_core/data/skills/run.pt", "--sampled", "--search-iterations", "1"]) == 2
    assert "--sampled" in capsys.readouterr().err


def test_eval_ll_missing_checkpoint(tmp_path, capsys):
    assert main(["eval-ll", str(tmp_path / "nothing.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_zoo_export_and_eval_zoo(skill_runs, tmp_path, monkeypatch, capsys):
    from hvc_core.skills import zoo
    from hvc_core.runs.checkpoint import load_checkpoint
    monkeypatch.setattr(zoo, "ZOO_DIR", tmp_path / "zoo")
    p = zoo.export_skill(skill_runs / "09_04", "run", tmp_path / "zoo")
    data = load_checkpoint(p)
    assert "replay" not in data and "opt_actor" not in data["learner"]
    assert p.stat().st_size < 200_000
    assert data["source_run"] == "09_04"
    one = sorted((skill_runs / "77_02" / "checkpoints").glob("ckpt_*.pt"))[0]  # one checkpoint: its run named too
    stand = load_checkpoint(zoo.export_skill(one, "stand", tmp_path / "zoo"))
    assert stand["source_run"] == f"77_02/checkpoints/{one.name}"
    assert main(["eval-ll", "--zoo", "--episodes", "1", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["skill"] for r in rows] == ["run", "stand"]
    assert [r["clip"] for r in rows] == ["09_04", "77_02"]
    assert all({"episodes", "fraction_tracked", "mean_reward", "energy_qvel"} <= set(r) for r in rows)


def test_bench_train_json_keys():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "hvc_core", "bench", "train", "--json", "--ray-seconds", "3"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    for k in ("actor_env_steps_per_s", "learner_transitions_per_s", "learner_over_actor", "scaling_2_over_1"):
        assert res[k] > 0, k
    assert res["learner_over_actor"] == pytest.approx(res["learner_transitions_per_s"] / res["actor_env_steps_per_s"])


def test_zoo_report_gives_steps_to_tracked(skill_runs):
    from analyses.zoo import markdown_table, steps_to_tracked
    evals = [{"env_steps": 100, "fraction_tracked": 0.5}, {"env_steps": 200, "fraction_tracked": 0.91},
             {"env_steps": 300, "fraction_tracked": 0.7}]
    assert steps_to_tracked(evals) == 200
    assert steps_to_tracked(evals, 0.95) is None
    table = markdown_table([skill_runs / "09_04"]).splitlines()
    assert len(table) == 3 and table[2].startswith("| 09_04 | clip | 09_04 |")
    assert table[0].count("|") == table[2].count("|")  # every column filled


def test_zoo_report_of_a_continued_run(tmp_path):
    from analyses.zoo import markdown_table, skill_summary
    run = tmp_path / "zoo-run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"controller": "clip", "clip": "09_04", "init_from": "x/run.pt"}))
    rows = [{"env_steps": 1000, "fraction_tracked": 0.95, "mean_reward": 0.4},
            {"env_steps": 2000, "fraction_tracked": 1.0, "mean_reward": 0.5}]
    (run / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    s = skill_summary(run)
    assert s["reached_before"] and s["steps_to_tracked"] is None and s["mean_reward"] == 0.5
    assert "| zoo-run (from run.pt) | clip | 09_04 |" in markdown_table([run]) and "in its source run" in markdown_table([run])
    rows[0]["fraction_tracked"] = 0.5  # not yet tracked when it was continued: reached in this run
    (run / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert skill_summary(run)["steps_to_tracked"] == 2000


def test_evaluation_splits_joint_velocity_error_by_body_part(shipped_library):
    from hvc_core.skills.evaluation import evaluate
    from hvc_core.tracking.env import TrackingEnv
    env = TrackingEnv(shipped_library["09_04"], TrackingConfig())
    parts = env.humanoid.joint_parts()
    assert {p: len(i) for p, i in parts.items()} == {"legs": 12, "arms": 12, "trunk": 18, "hands_toes": 14}
    names = {p: [env.humanoid.joint_names[j] for j in i] for p, i in parts.items()}
    assert "ltibiarx" in names["legs"] and "rhumerusry" in names["arms"] and "rthumbrx" in names["hands_toes"]
    env.start_frames = env.start_frames[:3]
    res = evaluate(_ConstantExpert(0.0, env.action_size), env, episodes=3)
    shares = [res[f"energy_qvel_{p}"] for p in parts]
    assert min(shares) > 0
    assert sum(shares) == pytest.approx(res["energy_qvel"], rel=1e-9)


def test_evaluation_reports_joint_speeds_of_walker_and_reference():
    """The reference's joint speed is the looped clip's own at the frames stepped to; E_qvel
    bounds the gap."""
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.skills.evaluation import evaluate
    policy, cfg = load_policy("hvc_core/data/skills/run.pt")
    env = make_env(cfg, "eval")
    env.start_frames = env.start_frames[:1]  # a held-out start, where the shipped run tracks to the end
    res = evaluate(policy, env, episodes=1)
    start, n, T = int(env.start_frames[0]), int(res["episode_length"]), env.clip.num_frames
    assert res["fraction_tracked"] == 1.0 and n > 3 * T  # the cycle looped, past three times
    frames = np.arange(start + 1, start + n + 1) % T
    clip_speed = np.abs(env.clip.qvel[frames][:, env.humanoid.joint_qvel]).mean()
    assert res["reference_joint_speed"] == pytest.approx(clip_speed, rel=1e-9)
    assert res["joint_speed"] > 0
    assert res["energy_qvel"] >= abs(res["joint_speed"] - res["reference_joint_speed"]) - 1e-12


def test_demo_runs_every_step_on_the_shipped_default(tmp_path, capsys):
    """The main command end to end (small budgets): each step it runs through the parser."""
    assert main(["demo", "--steps", "20", "--vision-steps", "5", "--episodes", "1", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    jumps = [f"jump_{c}{m}" for c in ("13_11", "13_32", "16_06", "16_07") for m in ("", "_mirror")]
    others = ["about_face_91_53", "about_face_91_53_mirror", "turn_left_16_51", "turn_right_16_53", "walk_12_01",
              "walk_turn_16_20", "walk_turn_16_27"]
    names = sorted(jumps + others + ["left_turn", "right_turn", "run", "stand", "steerable", "switching"])
    table = [line.split() for line in out.split("== shipped skills")[1].splitlines()[2:2 + len(names)]]
    assert [row[0] for row in table] == names
    assert all(0 < float(row[-2]) <= 1 for row in table)  # mean reward (the clip column may be empty)
    frags = json.loads((tmp_path / "fragments.json").read_text())
    assert len(frags["fragments"]) == 61
    assert (tmp_path / "run_rollout.mp4").stat().st_size > 1000
    assert "of the run skill from held-out start 2:" in out  # the first of the run cycle's held-out starts
    assert "hvc app" in out


def test_skill_view_is_kept_on_disk_and_redone_when_the_checkpoint_changes(tmp_path, monkeypatch):
    """The Skills page's view of a skill: rendered once, then read back from the disk cache;
    a changed checkpoint file (new mtime) is rendered again."""
    import shutil

    import analyses.skills as skills_mod
    ck = tmp_path / "run.pt"
    shutil.copy(ZOO_DIR / "run.pt", ck)
    calls = []
    real = skills_mod.rollout

    def counted(*a, **k):
        calls.append(a)
        return real(*a, **k)

    monkeypatch.setattr(skills_mod, "rollout", counted)
    first = skills_mod.skill_view(ck, 2, max_steps=4, cache=tmp_path / "cache")
    assert len(calls) == 1 and first["steps"] == 4 and first["clip"]["id"] == "09_04"
    assert first["physics"][4:8] == b"ftyp" and first["reference"][4:8] == b"ftyp"
    again = skills_mod.skill_view(ck, 2, max_steps=4, cache=tmp_path / "cache")
    assert len(calls) == 1 and again["rewards"] == first["rewards"] and again["physics"] == first["physics"]
    skills_mod.skill_view(ck, 3, max_steps=4, cache=tmp_path / "cache")  # another start frame: a new view
    assert len(calls) == 2
    os.utime(ck, ns=(ck.stat().st_atime_ns, ck.stat().st_mtime_ns + 10**9))
    skills_mod.skill_view(ck, 2, max_steps=4, cache=tmp_path / "cache")
    assert len(calls) == 3
    for p in (tmp_path / "cache" / "skills").glob("*.pkl"):
        p.write_bytes(b"x")  # a damaged entry is rendered again, not an error
    assert skills_mod.skill_view(ck, 2, max_steps=4, cache=tmp_path / "cache")["steps"] == 4
    assert len(calls) == 4
