"""The high level end to end on small budgets: actors' unrolls, a learner update that
trains the image encoder, train-hl with metrics and resume, eval-hl records that hold every
field and re-simulate, and bad input refused."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from hvc_core.highlevel.actor import HLActor
from hvc_core.highlevel.config import config_to_dict, preset_config
from hvc_core.highlevel.learner import HLLearner
from hvc_core.training.actor import VariableSource


def _hvc(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "hvc_core", *args], capture_output=True, text=True, timeout=timeout)


def test_unrolls_hold_decisions_states_and_padding():
    cfg = preset_config("go_to_target", "fragments")
    actor = HLActor(config_to_dict(cfg), 1, VariableSource())
    out = actor.collect(8)
    T = cfg.unroll
    for u in out["trajectories"]:
        assert u["proprio"].shape == (T + 1, 142) and u["action"].shape == (T,) and u["h0"].shape == (128,)
        n = int(u["mask"].sum())
        assert set(np.unique(u["mask"][n:])) <= {0.0} and u["mask"][:n].all()  # padding only at the end
        assert u["decision"][0] == 1 or n < T or u["decision"].sum() >= 1
        # fragments last 3 steps: decisions are 3 steps apart within an episode
        d = np.flatnonzero(u["decision"][:n])
        assert np.all(np.diff(d) == 3)
        assert np.all(u["log_mu"][u["decision"] == 0] == 0) and np.all(u["log_mu"][u["decision"] == 1] < 0)
    assert out["episodes"] and all(e["length"] > 0 for e in out["episodes"])


def test_learner_update_trains_the_image_encoder():
    cfg = preset_config("walls", "fragments", batch_size=4)
    actor = HLActor(config_to_dict(cfg), 2, VariableSource())
    res = actor.collect(4)
    batch = {k: np.stack([t[k] for t in res["trajectories"]]) for k in res["trajectories"][0]}
    assert batch["frame"].shape[1:] == (cfg.unroll + 1, 64, 64, 3) and batch["frame"].dtype == np.uint8
    learner = HLLearner(actor.agent.__class__(actor.agent.cfg), cfg)
    before = [p.detach().clone() for p in learner.agent.encoder.parameters()]
    for _ in range(2):
        info = learner.update(batch)
    changed = [not torch.equal(a, b) for a, b in zip(before, learner.agent.encoder.parameters())]
    assert all(changed) and np.isfinite(info["loss"])


def test_train_resume_eval_record_resimulate(tmp_path):
    run = tmp_path / "gtt"
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(run), "--steps", "1200",
             "--serial", "--log-every", "300", "--checkpoint-every", "600", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    first = json.loads(r.stdout)
    assert first["env_steps"] >= 1200 and first["learner_steps"] > 0
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(run), "--steps", "2000",
             "--serial", "--resume", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    second = json.loads(r.stdout)
    assert second["env_steps"] >= 2000 and second["learner_steps"] > first["learner_steps"]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [row["learner_steps"] for row in rows]
    assert steps == sorted(steps) and all(k in rows[-1] for k in ("episode_return", "entropy", "value_loss",
                                                                   "decisions_per_episode", "env_steps"))
    walls = [row["wall_seconds"] for row in rows]  # training time so far, carried over the resume
    assert walls == sorted(walls) and walls[0] > 0 and abs(walls[-1] - second["wall_seconds"]) < 1e-6
    # another task's run may not be resumed with this one's config
    r = _hvc("train-hl", "--task", "walls", "--controller", "fragments", "--run", str(run), "--steps", "3000",
             "--serial", "--resume")
    assert r.returncode == 2 and "differs" in r.stderr and "task" in r.stderr
    # a shipped-style export (no replay) continues in a new run with its counters carried on
    from hvc_core.highlevel.trainer import export_agent
    shipped = export_agent(run, tmp_path / "agents" / "gtt.pt")
    assert "replay" not in torch.load(shipped, weights_only=True)
    assert (tmp_path / "agents" / "gtt.metrics.jsonl").is_file()
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(tmp_path / "cont"),
             "--init-from", str(shipped), "--critic-warmup", "5", "--steps", str(second["env_steps"] + 300),
             "--serial", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    cont = json.loads(r.stdout)
    assert cont["env_steps"] >= second["env_steps"] + 300 and cont["learner_steps"] > second["learner_steps"]
    r = _hvc("eval-hl", str(run), "--episodes", "2", "--record", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["fragments_used"].endswith("/61") and out["episodes"] == 2
    from hvc_core.highlevel.evaluate import resimulate
    from hvc_core.runs.records import list_records, read_record
    recs = list_records(run)
    assert len(recs) == 2
    from hvc_core.highlevel.play import episode_seed
    assert sorted(read_record(p)["attrs"]["seed"] for p in recs) == [episode_seed(0, 0), episode_seed(0, 1)]
    rec = read_record(recs[0])
    st, dc = rec["steps"], rec["decisions"]
    for k in ("decision", "action", "reward", "proprio", "prev_reward", "prev_action", "h", "c", "qpos", "qvel",
              "body_pos", "camera_pos", "camera_rot", "low_level_action"):
        assert k in st and len(st[k]) == rec["attrs"]["length"], k
    for k in ("value", "entropy", "probs", "log_prob", "step"):
        assert k in dc and len(dc[k]) == int(st["decision"].sum()), k
    assert len(rec["attrs"]["checkpoint_sha256"]) == 64 and len(rec["attrs"]["fragments_sha256"]) == 64
    assert np.allclose(dc["probs"].sum(1), 1.0, atol=1e-5)
    again = resimulate(rec)
    assert again["same_start"]
    np.testing.assert_allclose(again["rewards"], st["reward"], atol=1e-9)


def test_bad_input_is_one_clear_line(tmp_path):
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(tmp_path / "x"),
             "--preset", "nope")
    assert r.returncode == 2 and "valid: go_to_target" in r.stderr and not (tmp_path / "x").exists()
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fly", "--run", str(tmp_path / "x"))
    assert r.returncode == 2 and "query" in r.stderr and not (tmp_path / "x").exists()
    r = _hvc("eval-hl", "hvc_core/data/skills/run.pt", "--episodes", "1")
    assert r.returncode == 2 and "not a high-level" in r.stderr and r.stderr.count("\n") == 1
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(tmp_path / "y"),
             "--init-from", "hvc_core/data/skills/run.pt", "--serial")
    assert r.returncode == 2 and "not a high-level" in r.stderr
    r = _hvc("train-hl", "--task", "walls", "--controller", "fragments", "--run", str(tmp_path / "z"),
             "--encoder-channels", "8,x,16")
    assert r.returncode == 2 and "--encoder-channels 8,x,16: expected positive integers" in r.stderr
    r = _hvc("train-hl", "--task", "walls", "--controller", "fragments", "--run", str(tmp_path / "z"),
             "--updates-per-trajectory", "0")
    assert r.returncode == 2 and "--updates-per-trajectory must be positive" in r.stderr
    assert not (tmp_path / "z").exists()
    # an agent trained from the core clips' starts is not continued on the controller's own
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "steerable", "--run", str(tmp_path / "s"),
             "--init-from", "hvc_core/data/agents/go_to_target-steerable.pt", "--start", "controller", "--serial")
    assert r.returncode == 2 and "start" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "s" / "checkpoints").exists()


@pytest.mark.parametrize("controller", ["query", "switching", "steerable", "end_to_end", "ball"])
def test_every_head_trains_and_its_loss_is_finite(tmp_path, controller):
    """A few hundred control steps of train-hl (serial) for each head: the learner updates,
    its parameters move and every logged loss is finite."""
    from hvc_core.highlevel.trainer import HLTrainer
    cfg = preset_config("go_to_target", controller, steps=400, log_every=200, checkpoint_every=10_000, min_replay=4,
                        batch_size=4, updates_per_trajectory=1.0, target_period=5)
    tr = HLTrainer(cfg, tmp_path / controller, serial=True, progress=False)
    before = {k: v.clone() for k, v in tr.agent.state_dict().items()}
    res = tr.train()
    tr.close()
    assert res["updates"] > 0 and res["env_steps"] >= 400
    moved = [k for k, v in tr.agent.state_dict().items() if v.dtype.is_floating_point and not torch.equal(v, before[k])]
    assert any(k.startswith("core.") for k in moved) and any(k.startswith(("logits", "policy")) for k in moved)
    rows = [json.loads(line) for line in (tmp_path / controller / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert losses and all(np.isfinite(losses))


def test_a_changed_fragment_library_is_refused(tmp_path):
    """An agent is tied to its fragment library by sha256: evaluating it after the library
    changed, or continuing it on another library, is refused with one line."""
    import shutil
    lib = tmp_path / "lib.json"
    shutil.copyfile("hvc_core/data/fragments/core_len3.json", lib)
    run = tmp_path / "r"
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--fragments", str(lib), "--run",
             str(run), "--steps", "200", "--serial", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    r = _hvc("train-hl", "--task", "go_to_target", "--controller", "fragments", "--run", str(tmp_path / "other"),
             "--fragments", "hvc_core/data/fragments/core_len5.json", "--init-from", str(run), "--serial")
    assert r.returncode == 2 and "fragments_sha256" in r.stderr and not (tmp_path / "other" / "checkpoints").exists()
    data = json.loads(lib.read_text())
    data["fragments"][0]["rollout_reward"] = 0.123
    lib.write_text(json.dumps(data))
    r = _hvc("eval-hl", str(run), "--episodes", "1")
    assert r.returncode == 2 and "another library" in r.stderr and r.stderr.count("\n") == 1


def test_a_controller_start_agent_records_its_start_and_resimulates(tmp_path):
    """`start="controller"` travels with the run: its evaluation starts there, the records
    name it, and re-simulation from the record's seed rebuilds the same start and rewards."""
    from hvc_core.highlevel.evaluate import evaluate, resimulate
    from hvc_core.highlevel.trainer import HLTrainer
    from hvc_core.runs.records import list_records, read_record
    cfg = preset_config("go_to_target", "steerable", steps=200, log_every=100, checkpoint_every=10_000, min_replay=4,
                        batch_size=4, updates_per_trajectory=1.0, start="controller")
    tr = HLTrainer(cfg, tmp_path / "run", serial=True, progress=False)
    tr.train()
    tr.close()
    out = evaluate(tmp_path / "run", episodes=1, seed=5, record=True, progress=False)
    assert out["start"] == "controller"
    rec = read_record(list_records(tmp_path / "run")[0])
    assert rec["attrs"]["start"] == "controller"
    again = resimulate(rec)
    assert again["same_start"]
    np.testing.assert_allclose(again["rewards"], rec["steps"]["reward"], atol=1e-9)
    # the start pose is a frame of the run cycle: its joints are those of one of its frames
    from hvc_core.highlevel.controllers import make_controller
    from hvc_core.tasks import TaskEnv, make_task
    env = TaskEnv(make_task("go_to_target"), start="controller", seed=0)
    cycle = make_controller("steerable", env).clip.qpos[:, 7:]
    joints = rec["initial"]["qpos"][env.sim.humanoid.joint_qpos]
    assert np.abs(cycle - joints).max(axis=1).min() < 1e-9


def test_eval_zoo_rows_every_shipped_agent_beside_its_floor():
    from hvc_core.highlevel.evaluate import AGENTS_DIR
    r = _hvc("eval-hl", "--zoo", "--episodes", "1", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(r.stdout)["rows"]
    assert sorted(row["agent"] for row in rows) == sorted(p.stem for p in AGENTS_DIR.glob("*.pt"))
    for row in rows:
        assert row["agent"] == f"{row['task']}-{row['controller']}" and row["episodes"] == 1
        assert row["env_steps"] > 0 and row["wall_seconds"] > 0
        (lo, hi), (flo, fhi) = row["return_ci95"], row["floor_return_ci95"]
        assert lo <= row["mean_return"] <= hi and flo <= row["floor_mean_return"] <= fhi
        assert row["ci_above_floor"] == (lo > fhi) and "floor_measure" in row
        if row["controller"] in ("fragments", "query"):  # the floor plays the agent's own library
            from hvc_core.highlevel.trainer import hl_config_of
            from hvc_core.runs.checkpoint import load_checkpoint
            path = AGENTS_DIR / f"{row['agent']}.pt"
            lib = hl_config_of(load_checkpoint(path), path).fragments or "hvc_core/data/fragments.json"
            assert row["fragments"] == lib


def test_eval_zoo_only_some_agents_and_unknown_names_refused():
    r = _hvc("eval-hl", "--zoo", "--only", "go_to_target-ball", "--episodes", "1", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert [row["agent"] for row in json.loads(r.stdout)["rows"]] == ["go_to_target-ball"]
    bad = _hvc("eval-hl", "--zoo", "--only", "go_to_target-ball,walls-teleport", "--episodes", "1")
    assert bad.returncode == 2 and "walls-teleport" in bad.stderr and "go_to_target-fragments" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    bad = _hvc("eval-hl", "hvc_core/data/agents/go_to_target-ball.pt", "--only", "go_to_target-ball")
    assert bad.returncode == 2 and "--zoo" in bad.stderr


def test_bench_hl_measures_the_shipped_agents_config():
    from hvc_core.bench.hl_bench import shipped_config
    from hvc_core.highlevel.evaluate import AGENTS_DIR
    from hvc_core.highlevel.trainer import hl_config_of
    from hvc_core.runs.checkpoint import load_checkpoint
    for task in ("go_to_target", "walls"):
        path = AGENTS_DIR / f"{task}-fragments.pt"
        shipped = hl_config_of(load_checkpoint(path), path)
        cfg, source = shipped_config(task, "fragments")
        assert source == f"shipped agent {path.name}"
        assert (cfg.encoder_channels, cfg.fragments, cfg.unroll) == (shipped.encoder_channels, shipped.fragments, shipped.unroll)
        assert cfg.init_from == "" and cfg.critic_warmup == 0
    cfg, source = shipped_config("gaps", "fragments")  # no gaps agent ships: the task's preset
    assert source == "preset" and cfg == preset_config("gaps", "fragments")
