"""The actor–learner system: serial and through a real local Ray, checkpoints, resume,
faults."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from hvc_core.runs.checkpoint import (CheckpointError, latest_checkpoint, list_checkpoints, load_checkpoint,
                                     read_counters, replay_path)
from hvc_core.skills.learner import LearnerConfig
from hvc_core.skills.build import SkillConfig, load_policy
from hvc_core.skills.tracker import SkillTrainer
from hvc_core.training.system import SystemConfig

SMALL = dict(steps=600, eval_every=300, checkpoint_every=300, log_every=100, eval_episodes=2,
             learner=LearnerConfig(hidden=(64, 64), pretrain_steps=50, pretrain_episodes=2, batch_size=8),
             system=SystemConfig(min_replay=8, replay_capacity=200))


def _cfg(**kw):
    return SkillConfig(clip="09_04", **{**SMALL, **kw})


def test_serial_training_writes_run_folder(tmp_path):
    tr = SkillTrainer(_cfg(), tmp_path / "run", serial=True, progress=False)
    res = tr.train()
    tr.close()
    run = tmp_path / "run"
    assert res["env_steps"] >= 600 and res["learner_steps"] > 0
    assert json.loads((run / "config.json").read_text())["clip"] == "09_04"
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("reward_mean" in r and "energy_qpos" in r and "fraction_tracked" in r for r in rows)
    assert all("learner_steps" in r for r in rows)
    assert (run / "tb").is_dir() and any((run / "tb").iterdir())
    evals = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines()]
    assert evals and {"fraction_tracked", "mean_reward", "energy_ori"} <= set(evals[-1])
    # learner steps = updates × batch × unroll
    data = load_checkpoint(list_checkpoints(run)[-1])
    assert data["learner_steps"] == data["learner"]["steps"] * 8 * 10


def test_checkpoint_is_plain_and_rebuilds_policy_without_trainer(tmp_path):
    tr = SkillTrainer(_cfg(steps=300), tmp_path / "run", serial=True, progress=False)
    tr.train()
    tr.close()
    ck = list_checkpoints(tmp_path / "run")[-1]
    raw = torch.load(ck, weights_only=True)  # tensors and plain data only
    cfg = json.loads(raw["config_json"])
    assert cfg["clip"] == "09_04" and cfg["learner"]["hidden"] == [64, 64]
    policy, _ = load_policy(ck)
    obs = torch.zeros(raw["obs_size"])
    assert policy(obs).shape == (56,)
    assert torch.equal(policy.state_dict()["net.0.weight"], raw["learner"]["policy"]["net.0.weight"])


def test_last_k_checkpoints_kept(tmp_path):
    tr = SkillTrainer(_cfg(steps=1200, checkpoint_every=200, keep_checkpoints=2), tmp_path / "run", serial=True,
                      progress=False)
    tr.train()
    tr.close()
    kept = list_checkpoints(tmp_path / "run")
    assert len(kept) == 2
    # one replay, the newest checkpoint's, in its own file; the checkpoints themselves hold none
    assert sorted((tmp_path / "run" / "checkpoints").glob("replay_*.pt")) == [replay_path(kept[-1])]
    assert all("replay" not in torch.load(p, weights_only=True) for p in kept)
    assert "replay" not in load_checkpoint(kept[-1])
    assert int(load_checkpoint(kept[-1], replay=True)["replay"]["size"]) > 0
    assert "replay" not in load_checkpoint(kept[0], replay=True)  # older checkpoints: their replay is gone


def test_unreadable_replay_resumes_with_an_empty_one(tmp_path):
    """A damaged replay file costs the replay, never the checkpoint: resume warns and goes on."""
    run = tmp_path / "run"
    tr = SkillTrainer(_cfg(steps=300), run, serial=True, progress=False)
    tr.train()
    tr.close()
    last = list_checkpoints(run)[-1]
    replay_path(last).write_bytes(b"not a torch file")
    (run / "checkpoints" / ".replay_000000000300.abc.tmp.pt").write_bytes(b"partial")  # a killed write
    with pytest.warns(UserWarning, match="replay not readable"):
        tr = SkillTrainer(_cfg(steps=600), run, resume=True, serial=True, progress=False)
    assert tr.counters["env_steps"] == read_counters(load_checkpoint(last)["counters"])["env_steps"]
    assert tr.system.replay.size == 0
    assert not list((run / "checkpoints").glob(".*.tmp.pt"))
    tr.close()


def test_resume_continues_and_refuses_other_config(tmp_path):
    run = tmp_path / "run"
    tr = SkillTrainer(_cfg(steps=300), run, serial=True, progress=False)
    tr.train()
    tr.close()
    before = load_checkpoint(list_checkpoints(run)[-1], replay=True)
    with pytest.raises(CheckpointError, match="already has checkpoints"):
        SkillTrainer(_cfg(steps=600), run, serial=True, progress=False)
    tr = SkillTrainer(_cfg(steps=600), run, resume=True, serial=True, progress=False)
    assert tr.counters["env_steps"] == before["counters"]["env_steps"]
    assert tr.learner.steps == before["learner"]["steps"]
    assert tr.system.replay.size == int(before["replay"]["size"])
    assert torch.equal(tr.learner.policy.state_dict()["net.0.weight"], before["learner"]["policy"]["net.0.weight"])
    res = tr.train()
    tr.close()
    assert res["env_steps"] >= 600 and res["learner_steps"] > before["learner_steps"]
    with pytest.raises(CheckpointError) as e:
        SkillTrainer(_cfg(steps=900, learner=LearnerConfig(hidden=(32,), batch_size=8)), run, resume=True,
                     serial=True, progress=False)
    assert "learner.hidden" in str(e.value)


def test_bare_resume_keeps_the_runs_budget_and_schedule(tmp_path):
    """`train-ll --resume` without --steps/--actors/--eval-every continues the run's own budget
    and intervals; given again, they change (the resumable keys)."""
    from hvc_core.cli import build_parser
    from hvc_core.cli_skills import DEFAULT_TRAIN_STEPS, train_config
    from hvc_core.skills.build import config_to_dict

    run = tmp_path / "run"
    run.mkdir()
    started = dataclasses.replace(_cfg(steps=5_000_000, eval_every=300, checkpoint_every=300, log_every=30),
                                  system=SystemConfig(actors=3))
    (run / "config.json").write_text(json.dumps({"kind": "skill", **config_to_dict(started)}))
    parse = build_parser().parse_args
    cfg = train_config(parse(["train-ll", "--clip", "09_04", "--run", str(run), "--resume"]))
    assert (cfg.steps, cfg.system.actors, cfg.eval_every, cfg.checkpoint_every, cfg.log_every) == (
        5_000_000, 3, 300, 300, 30)
    cfg = train_config(parse(["train-ll", "--clip", "09_04", "--run", str(run), "--resume", "--steps", "7000000",
                              "--actors", "2", "--eval-every", "1000"]))
    assert (cfg.steps, cfg.system.actors, cfg.eval_every, cfg.checkpoint_every, cfg.log_every) == (
        7_000_000, 2, 1000, 1000, 100)
    fresh = train_config(parse(["train-ll", "--clip", "09_04", "--run", str(tmp_path / "new")]))
    assert (fresh.steps, fresh.system.actors, fresh.eval_every) == (DEFAULT_TRAIN_STEPS, 1, SkillConfig().eval_every)
    (run / "config.json").write_text("{not json")
    from hvc_core.cli import CliError
    with pytest.raises(CliError, match="config.json: not valid JSON"):
        train_config(parse(["train-ll", "--clip", "09_04", "--run", str(run), "--resume"]))


def test_bad_checkpoints_get_clear_errors(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_checkpoint(missing)
    trunc = tmp_path / "trunc.pt"
    tr = SkillTrainer(_cfg(steps=300), tmp_path / "run", serial=True, progress=False)
    tr.train()
    tr.close()
    good = list_checkpoints(tmp_path / "run")[-1]
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    with pytest.raises(CheckpointError, match=f"{trunc}: not a readable hvc checkpoint"):
        load_checkpoint(trunc)
    other = tmp_path / "other.pt"
    torch.save({"hello": torch.zeros(1)}, other)
    with pytest.raises(CheckpointError, match="expected format"):
        load_checkpoint(other)
    # weights that do not match the config
    data = torch.load(good, weights_only=True)
    data["config_json"] = data["config_json"].replace('"hidden": [64, 64]', '"hidden": [32, 32]')
    mism = tmp_path / "mismatch.pt"
    torch.save(data, mism)
    with pytest.raises(CheckpointError, match="do not match its config"):
        load_policy(mism)


def test_training_through_local_ray(tmp_path):
    """A real local Ray: replay fills, the learner steps, actors receive new parameters."""
    cfg = _cfg(steps=800, system=SystemConfig(actors=2, min_replay=8, replay_capacity=200, pull_every=2,
                                              publish_every=2, trajectories_per_call=2))
    tr = SkillTrainer(cfg, tmp_path / "run", serial=False, progress=False)
    try:
        assert tr.system.mode == "ray"
        pulls = 0
        while tr.system.env_steps < 800:
            out = tr.system.iterate()
            pulls = max(pulls, out["actor_pulls"])
        import ray
        src_version, _ = ray.get(tr.system.pool.source_handle.get.remote(-2))
        assert tr.system.replay.size > 8
        assert tr.learner.steps > 0
        assert src_version == tr.learner.steps - tr.learner.steps % 2  # published by the learner
        assert pulls >= 2  # actors pulled parameters more than once (initial + new ones)
    finally:
        tr.close()
        import ray
        ray.shutdown()


def _train_cmd(run, steps, extra=()):
    return [sys.executable, "-m", "hvc_core", "train-ll", "--clip", "09_04", "--run", str(run), "--serial",
            "--steps", str(steps), "--eval-every", "200", "--json", *extra]


def test_sigkill_while_writing_leaves_last_good_checkpoint_and_resume_continues(tmp_path):
    run = tmp_path / "run"
    ckdir = run / "checkpoints"
    proc = subprocess.Popen(_train_cmd(run, 100000), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed_mid_write = False
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            if ckdir.is_dir():
                names = os.listdir(ckdir)
                done = [n for n in names if n.startswith("ckpt_") and n.endswith(".pt")]
                if done and any(n.startswith(".") for n in names):
                    proc.send_signal(signal.SIGKILL)  # a temp file is being written right now
                    killed_mid_write = True
                    break
            time.sleep(0.0005)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert killed_mid_write, "never caught the trainer writing a checkpoint"
    found = latest_checkpoint(run)
    assert found is not None
    path, data = found
    steps_before = int(data["counters"]["env_steps"])
    out = subprocess.run(_train_cmd(run, steps_before + 400, ["--resume"]), capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    assert res["env_steps"] >= steps_before + 400
    assert res["learner_steps"] > int(data["learner_steps"])
    assert not [n for n in os.listdir(ckdir) if n.startswith(".")]  # the torn temp file was cleared


def test_sigterm_stops_with_a_final_checkpoint(tmp_path):
    """A stop request ends training cleanly: exit 0, and the last checkpoint holds every step run."""
    run = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(run, 100000), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    metrics = run / "metrics.jsonl"  # its first row is written inside the training loop
    while time.time() < deadline and not (metrics.exists() and metrics.stat().st_size > 0) and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "trainer exited before it was asked to stop"
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr[-2000:]
    res = json.loads(stdout)
    assert res["stopped_early"] is True
    assert 0 < res["env_steps"] < 100000
    _, data = latest_checkpoint(run)
    assert int(data["counters"]["env_steps"]) == res["env_steps"]
    assert data["learner_steps"] == res["learner_steps"]


def _random_batch(seed: int, B: int, T: int, O: int, A: int) -> dict[str, np.ndarray]:
    """A replay batch of B windows of T steps with random observations, actions and rewards."""
    rng = np.random.default_rng(seed)
    return {"obs": rng.normal(size=(B, T + 1, O)).astype(np.float32),
            "action": rng.uniform(-1, 1, (B, T, A)).astype(np.float32),
            "reward": rng.uniform(0, 1, (B, T)).astype(np.float32),
            "discount": np.full((B, T), 0.9, np.float32), "mask": np.ones((B, T), np.float32),
            "log_mu": np.zeros((B, T), np.float32)}


def test_learner_fits_q_on_a_fixed_batch():
    """A short run that must improve a measured number: the critic's TD error on replay."""
    from hvc_core.skills.learner import TrackingLearner
    B, T, O, A = 16, 5, 12, 4
    batch = _random_batch(0, B, T, O, A)
    lr = TrackingLearner(O, A, LearnerConfig(hidden=(64, 64), unroll=T, target_period=50), seed=0)
    first = lr.update(batch)["critic_loss"]
    for _ in range(300):
        last = lr.update(batch)["critic_loss"]
    assert last < 0.5 * first


def test_train_ll_distill_flags_are_checked(tmp_path, capsys):
    from hvc_core.cli import main
    run = str(tmp_path / "r")
    assert main(["train-ll", "--controller", "switching", "--run", run, "--distill-iterations", "3"]) == 2
    assert "--distill-iterations: give --experts too" in capsys.readouterr().err
    assert main(["train-ll", "--controller", "switching", "--run", run, "--experts", "zoo",
                 "--distill-iterations", "0"]) == 2
    assert "at least 1, got 0" in capsys.readouterr().err
    assert main(["train-ll", "--clip", "09_04", "--run", run, "--experts", "zoo"]) == 2
    assert "only the switching controller" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # refused before anything is written


def test_learner_critic_warmup_counts_from_where_the_steps_carry_on():
    from hvc_core.skills.learner import TrackingLearner
    B, T, O, A = 4, 3, 6, 2
    batch = _random_batch(1, B, T, O, A)
    cfg = LearnerConfig(hidden=(16,), unroll=T, critic_warmup=3, target_period=500)
    trained = TrackingLearner(O, A, cfg, seed=0)
    lr = TrackingLearner(O, A, cfg, seed=5)
    lr.start_from_policy(trained.policy.state_dict())
    assert torch.equal(lr.target_policy.target.state_dict()["net.0.weight"], trained.policy.state_dict()["net.0.weight"])
    lr.set_steps(1000)  # past the config's warm-up, yet the fresh critic still gets its 3 updates
    w0 = lr.policy.state_dict()["net.0.weight"].clone()
    q0 = lr.q.state_dict()["net.0.weight"].clone()
    for _ in range(3):
        assert lr.update(batch)["actor_loss"] == 0.0
    assert torch.equal(lr.policy.state_dict()["net.0.weight"], w0)
    assert not torch.equal(lr.q.state_dict()["net.0.weight"], q0)
    lr.update(batch)
    assert not torch.equal(lr.policy.state_dict()["net.0.weight"], w0)
    assert lr.steps == 1004 and lr.state()["actor_from"] == 1003
    assert not torch.equal(lr.q.state_dict()["net.0.weight"], trained.q.state_dict()["net.0.weight"])  # fresh
    with_q = TrackingLearner(O, A, cfg, seed=6)
    with_q.start_from_policy(trained.policy.state_dict(), trained.q.state_dict())
    assert torch.equal(with_q.target_q.target.state_dict()["net.0.weight"], trained.q.state_dict()["net.0.weight"])


def test_init_from_a_zoo_skill_carries_its_counters_on(tmp_path):
    from hvc_core.skills.zoo import export_skill
    tr = SkillTrainer(_cfg(steps=300), tmp_path / "src", serial=True, progress=False)
    tr.train()
    tr.close()
    skill = export_skill(tmp_path / "src", "run", out_dir=tmp_path)  # policy and critic: no replay, no optimizers
    src = load_checkpoint(skill)
    with pytest.raises(CheckpointError) as e:  # another clip's policy is refused before anything is written
        SkillTrainer(SkillConfig(clip="16_49", **{**SMALL, "init_from": str(skill)}), tmp_path / "other",
                     serial=True, progress=False)
    assert "['clip']" in str(e.value) and str(skill) in str(e.value)
    assert not (tmp_path / "other").exists()
    warm = dataclasses.replace(SMALL["learner"], critic_warmup=10**6)  # the actor waits all run long
    tr = SkillTrainer(_cfg(steps=600, init_from=str(skill), learner=warm), tmp_path / "run", serial=True,
                      progress=False)
    assert tr.pretrain_nll is None
    assert tr.counters["env_steps"] == src["counters"]["env_steps"]
    assert tr.counters["wall_seconds"] == pytest.approx(src["counters"]["wall_seconds"])
    assert tr.system.learner_transitions == src["learner_steps"]
    w = src["learner"]["policy"]["net.0.weight"]
    assert torch.equal(tr.learner.policy.state_dict()["net.0.weight"], w)
    q0 = tr.learner.q.state_dict()["net.0.weight"].clone()
    assert torch.equal(q0, src["learner"]["q"]["net.0.weight"])  # the zoo file carries the critic on too
    res = tr.train()
    tr.close()
    assert res["env_steps"] >= 600 and res["learner_steps"] > src["learner_steps"]
    assert torch.equal(tr.learner.policy.state_dict()["net.0.weight"], w)  # critic-only updates
    assert not torch.equal(tr.learner.q.state_dict()["net.0.weight"], q0)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["init_from"] == str(skill)
    evals = [json.loads(x) for x in (tmp_path / "run" / "eval.jsonl").read_text().splitlines()]
    assert evals[0]["env_steps"] == src["counters"]["env_steps"]  # the curve starts with the source's score
    # resumed with the same config, it continues from its own checkpoint, not from the source
    last = load_checkpoint(list_checkpoints(tmp_path / "run")[-1])
    tr = SkillTrainer(_cfg(steps=900, init_from=str(skill), learner=warm), tmp_path / "run", resume=True,
                      serial=True, progress=False)
    assert tr.counters["env_steps"] == last["counters"]["env_steps"] > src["counters"]["env_steps"]
    assert torch.equal(tr.learner.q.state_dict()["net.0.weight"], last["learner"]["q"]["net.0.weight"])
    tr.close()


def test_train_ll_init_from_flags_are_checked(tmp_path, capsys):
    from hvc_core.cli import main
    assert main(["train-ll", "--controller", "switching", "--run", str(tmp_path / "r"), "--experts", "zoo",
                 "--init-from", "hvc_core/data/skills/switching.pt"]) == 2
    assert "does not go with --experts" in capsys.readouterr().err
    assert main(["train-ll", "--clip", "09_04", "--run", str(tmp_path / "r"),
                 "--init-from", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt: checkpoint not found" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("warmup, per_traj", [(10**6, 2.0), (0, 0.5)])
def test_learner_updates_per_trajectory_while_the_critic_warms_up(tmp_path, warmup, per_traj):
    cfg = _cfg(steps=400, learner=dataclasses.replace(SMALL["learner"], critic_warmup=warmup),
               system=dataclasses.replace(SMALL["system"], updates_per_trajectory=0.5,
                                          warmup_updates_per_trajectory=2.0, trajectories_per_call=4))
    tr = SkillTrainer(cfg, tmp_path / "run", serial=True, progress=False)
    tr.train()
    tr.close()
    added = tr.system.replay.added
    # the first call's 4 trajectories leave replay below min_replay = 8: no updates owed for them
    assert tr.learner.steps == int(per_traj * (added - 4))


def test_init_from_a_switching_controller_on_another_graph_over_the_same_behaviours(tmp_path):
    """Other transition weights keep the policy's task (its 1-of-k input names the same
    behaviours); another behaviour set is refused, naming both, before anything is written."""
    graph = json.loads(open("hvc_core/data/transitions.json").read())
    graph["transitions"]["run"] = {"run": 1, "left_turn": 1, "right_turn": 1, "stand": 3}
    (tmp_path / "stops.json").write_text(json.dumps(graph))
    shipped = "hvc_core/data/skills/switching.pt"
    cfg = SkillConfig(controller="switching", transitions=str(tmp_path / "stops.json"), init_from=shipped,
                      **{**SMALL, "learner": LearnerConfig(critic_warmup=10**6)})
    tr = SkillTrainer(cfg, tmp_path / "run", serial=True, progress=False)
    assert torch.equal(tr.learner.policy.state_dict()["net.0.weight"],
                       load_checkpoint(shipped)["learner"]["policy"]["net.0.weight"])
    tr.close()
    graph["behaviours"]["run"] = "16_36"
    (tmp_path / "other.json").write_text(json.dumps(graph))
    with pytest.raises(CheckpointError) as e:
        SkillTrainer(dataclasses.replace(cfg, transitions=str(tmp_path / "other.json")), tmp_path / "other",
                     serial=True, progress=False)
    assert "transitions (behaviours" in str(e.value) and "16_36" in str(e.value) and shipped in str(e.value)
    assert not (tmp_path / "other").exists()
