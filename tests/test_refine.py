"""Refinement by DAgger from the one-step action search (hvc_core/skills/refine.py)."""
import json

import numpy as np
import pytest
import torch

from hvc_core.cli import main
from hvc_core.skills.networks import GaussianPolicy
from hvc_core.skills.labelling import OneStepSearch
from hvc_core.skills.refine import RefineConfig, regress
from hvc_core.skills.build import load_policy, make_env
from hvc_core.skills.zoo import ZOO_DIR

STAND = ZOO_DIR / "stand.pt"


@pytest.fixture(scope="module")
def stand():
    policy, cfg = load_policy(STAND)
    return policy, make_env(cfg, "train", seed=0)


def test_peek_gives_the_step_and_leaves_the_env_as_it_was(stand):
    _, env = stand
    env.reset(start_frame=5)
    a = np.random.default_rng(0).uniform(-0.3, 0.3, env.action_size).astype(np.float32)
    env.step(a)  # mid-episode: warm-started solver, actuator state
    before = env.observation()
    qpos, frame = env.sim.data.qpos.copy(), env.frame
    peeked = env.peek(a)
    assert env.frame == frame
    np.testing.assert_array_equal(env.sim.data.qpos, qpos)
    np.testing.assert_array_equal(env.observation(), before)
    stepped = env.step(a)
    np.testing.assert_array_equal(peeked.observation, stepped.observation)
    assert peeked.reward == stepped.reward and peeked.frame == stepped.frame


def test_one_step_search_beats_the_policy_on_the_next_step(stand):
    policy, env = stand
    search = OneStepSearch(env, policy, RefineConfig(search_iterations=2))
    obs = env.reset(start_frame=10)
    gains = []
    for _ in range(4):
        a = search(obs)
        with torch.no_grad():
            a0 = policy(torch.as_tensor(obs)).numpy()
        r, r0 = env.peek(a).reward, env.peek(a0).reward
        assert np.all(np.abs(a) <= 1.0)
        assert r >= r0 - 1e-9
        assert r - r0 == pytest.approx(search.last_gain, abs=1e-9)
        gains.append(r - r0)
        obs = env.step(a0).observation
    assert np.mean(gains) > 1e-3  # the search does find better actions, not only the policy's own
    assert search.sim_steps > 4 * 57  # at least one finite-difference gradient (56 actions + 1) per state


def test_search_horizon_scores_the_candidate_then_the_policy(stand):
    """With horizon 3 a candidate's score is the mean reward of its step and of two more steps
    driven by the policy's mean action, computed here by hand; the env is left as it was and
    each score costs three simulated steps."""
    policy, env = stand
    obs = env.reset(start_frame=10)
    qpos = env.sim.data.qpos.copy()
    search = OneStepSearch(env, policy, RefineConfig(search_iterations=1, horizon=3))
    candidate = np.random.default_rng(1).uniform(-0.2, 0.2, env.action_size)
    score = search._reward(candidate)
    np.testing.assert_array_equal(env.sim.data.qpos, qpos)
    assert search.sim_steps == 3
    with env.peeking() as e:
        rewards = [e.step(candidate.astype(np.float32)).reward]
        for _ in range(2):
            with torch.no_grad():
                a = policy(torch.as_tensor(e.observation())).numpy()
            rewards.append(e.step(a).reward)
    assert score == pytest.approx(np.mean(rewards), abs=1e-12)
    assert score != pytest.approx(env.peek(candidate.astype(np.float32)).reward, abs=1e-6)  # not the first step alone
    label = search(obs)
    assert search.last_gain >= 0.0 and np.all(np.abs(label) <= 1.0)
    with pytest.raises(ValueError, match="horizon must be at least 1"):
        RefineConfig(horizon=0)


def test_regress_moves_the_policy_onto_its_labels():
    torch.manual_seed(0)
    policy = GaussianPolicy(6, 3, (16,))
    obs = np.random.default_rng(0).normal(size=(64, 6)).astype(np.float32)
    with torch.no_grad():
        labels = (policy(torch.as_tensor(obs)) + 0.2).clamp(-0.99, 0.99).numpy()
    def mse():
        with torch.no_grad():
            return float(((policy(torch.as_tensor(obs)) - torch.as_tensor(labels)) ** 2).sum(-1).mean())
    start = mse()
    assert start == pytest.approx(3 * 0.2 ** 2, rel=0.2)
    regress(policy, torch.optim.Adam(policy.parameters(), lr=1e-2), obs, labels, 200, 32, torch.Generator().manual_seed(0))
    assert mse() < 0.1 * start


def test_refine_ll_writes_evaluations_and_checkpoints_and_resumes(tmp_path, capsys):
    run = tmp_path / "refine-stand"
    tiny = ["--steps-per-iteration", "12", "--search-iterations", "1", "--updates-per-iteration", "5",
            "--eval-episodes", "1"]
    assert main(["refine-ll", str(STAND), "--run", str(run), "--iterations", "1", *tiny]) == 0
    ckpts = sorted((run / "checkpoints").glob("ckpt_*.pt"))
    assert len(ckpts) == 1
    data = torch.load(ckpts[0], weights_only=True)
    src = torch.load(STAND, weights_only=True)
    assert data["refine"]["obs"].shape == (12, int(src["obs_size"]))
    assert data["refine"]["act"].shape == (12, int(src["action_size"]))
    assert data["counters"]["env_steps"] == src["counters"]["env_steps"] + 12
    assert data["counters"]["search_env_steps"] >= 12 * 58
    assert data["learner_steps"] == src["learner_steps"] + 5 * 128
    assert json.loads(data["config_json"]) == json.loads(src["config_json"])  # still the skill's own config
    # changing how states are visited or labelled on resume is refused, with the key named
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny,
                 "--driver-noise", "0.5"]) == 2
    assert "'driver_noise'" in capsys.readouterr().err
    # the fit and the labellers may change (recorded per iteration)
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny,
                 "--batch-size", "64", "--actors", "2", "--serial"]) == 0
    rows = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    last = torch.load(sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)
    assert last["refine"]["obs"].shape[0] == 24 and len(last["refine"]["history"]) == 2
    assert [h["batch_size"] for h in last["refine"]["history"]] == [128, 64]
    assert [h["actors"] for h in last["refine"]["history"]] == [1, 2]
    assert last["learner_steps"] == data["learner_steps"] + 5 * 64
    np.testing.assert_array_equal(last["refine"]["obs"][:12].numpy(), data["refine"]["obs"].numpy())
    capsys.readouterr()
    assert main(["eval-ll", str(run), "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["clip"] == "77_02"
    from analyses.zoo import markdown_table
    row = markdown_table([run]).splitlines()[-1]
    searched = int(last["counters"]["search_env_steps"])
    assert row.startswith("| refine-stand (refined from stand.pt) | clip | 77_02 |")
    assert f"{int(last['counters']['env_steps']):,} + {searched:,} in searches" in row
    assert "in its source run" in row


def test_eval_ll_with_the_search_driving_scores_above_the_policy(capsys):
    scores = {}
    for k in ("0", "1"):
        assert main(["eval-ll", str(STAND), "--episodes", "1", "--search-iterations", k, "--json"]) == 0
        scores[k] = json.loads(capsys.readouterr().out)
    assert scores["1"]["fraction_tracked"] == 1.0
    assert scores["1"]["mean_reward"] > scores["0"]["mean_reward"] + 0.01


def test_eval_ll_passes_the_search_options_to_the_search(monkeypatch, capsys):
    from hvc_core.skills import labelling
    searches = []

    def record(search):  # the search as built by eval-ll; the policy itself drives (fast)
        searches.append(search)
        return search.policy
    monkeypatch.setattr(labelling, "SearchDriver", record)
    assert main(["eval-ll", str(STAND), "--episodes", "1", "--search-iterations", "3", "--search-horizon", "2",
                 "--search-objective", "heading_increment", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
    (cfg,) = [s.cfg for s in searches]
    assert (cfg.search_iterations, cfg.horizon, cfg.objective) == (3, 2, "heading_increment")


def test_split_steps_shares_out_the_remainder_first():
    from hvc_core.skills.labelling import split_steps
    assert split_steps(7, 3) == [3, 2, 2]
    assert split_steps(800, 1) == [800]
    assert split_steps(2, 4) == [1, 1, 0, 0]


def test_labellers_on_ray_label_the_same_states_as_in_process():
    """Two labellers as real Ray actors and the same two in process: same seeds, same states,
    same labels, in labeller order; each labeller's states are its own (not copies)."""
    from hvc_core.skills.labelling import LabellerPool
    policy, cfg = load_policy(STAND)
    src = torch.load(STAND, weights_only=True)
    rcfg = RefineConfig(search_iterations=1, actors=2, seed=4)
    params = {k: v.clone() for k, v in policy.state_dict().items()}
    out = {}
    for serial in (True, False):
        pool = LabellerPool(cfg, int(src["obs_size"]), int(src["action_size"]), rcfg, serial=serial)
        try:
            out[serial] = pool.label(params, 7, iteration=3)
        finally:
            pool.close()
    local, remote = out[True], out[False]
    assert local["obs"].shape == (7, int(src["obs_size"])) and local["act"].shape == (7, int(src["action_size"]))
    np.testing.assert_array_equal(local["obs"], remote["obs"])
    np.testing.assert_array_equal(local["act"], remote["act"])
    assert local["stats"] == remote["stats"] and local["search_env_steps"] == remote["search_env_steps"]
    assert local["search_env_steps"] >= 7 * 58
    assert not np.array_equal(local["obs"][0], local["obs"][4])  # labeller 1 starts elsewhere
    assert np.all(np.abs(local["act"]) <= 1.0)
    # fewer states than labellers: the idle ones are left out, not averaged in
    pool = LabellerPool(cfg, int(src["obs_size"]), int(src["action_size"]), RefineConfig(search_iterations=1, actors=3),
                        serial=True)
    one = pool.label(params, 1, iteration=0)
    assert one["obs"].shape == (1, int(src["obs_size"])) and all(np.isfinite(v) for v in one["stats"].values())


def test_bench_refine_json_keys():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "hvc_core", "bench", "refine", "--json", "--skill", "stand",
                          "--states", "3", "--search-iterations", "1", "--horizon", "2"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    for k in ("labelled_states_per_s", "ray_1_labeller_states_per_s", "ray_2_labellers_states_per_s",
              "scaling_2_over_1", "regression_labels_per_s"):
        assert res[k] > 0, k
    assert res["scaling_2_over_1"] == pytest.approx(res["ray_2_labellers_states_per_s"] / res["ray_1_labeller_states_per_s"])
    # the policy's action + one gradient of 56 + at least one trial, each scored over 2 steps
    assert res["horizon"] == 2 and res["search_env_steps_per_state"] >= 2 * 58


def test_refine_ll_refuses_a_bad_config_before_writing_anything(tmp_path, capsys):
    run = tmp_path / "bad"
    assert main(["refine-ll", str(STAND), "--run", str(run), "--actors", "0"]) == 2
    assert "actors must be at least 1, got 0" in capsys.readouterr().err
    assert main(["refine-ll", str(STAND), "--run", str(run), "--driver-noise", "-0.1"]) == 2
    assert "driver_noise must be non-negative" in capsys.readouterr().err
    assert not run.exists()
    assert main(["bench", "refine", "--skill", "walk"]) == 2
    assert "--skill walk: no such shipped skill" in capsys.readouterr().err


def test_heading_aligned_search_ignores_the_heading_the_policy_cannot_see(stand):
    """From the reference pose turned by 0.2 rad about the vertical (so the observation is the
    reference's own), the reward search spends effort turning back; the heading-aligned search
    scores the next step as if the heading were right, never below the policy's action."""
    from hvc_core.tracking.reward import heading_aligned, tracking_reward
    policy, env = stand
    env.reset(start_frame=10)
    qpos, qvel = env.sim.data.qpos.copy(), env.sim.data.qvel.copy()
    c, s = np.cos(0.1), np.sin(0.1)  # the root quaternion pre-multiplied by a 0.2 rad turn about z
    w, x, y, z = qpos[3:7]
    qpos[3:7] = [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]
    obs = env.set_state(qpos, qvel, frame=10)

    def aligned_reward(a):
        with env.peeking() as e:
            e.step(a)
            ref = e.reference_features(e.frame)
            return tracking_reward(heading_aligned(e.walker_features(), ref), ref, e.config.reward)[0]
    with torch.no_grad():
        a0 = policy(torch.as_tensor(obs)).numpy()
    searches = {k: OneStepSearch(env, policy, RefineConfig(search_iterations=2, objective=k))
                for k in ("reward", "heading_aligned")}
    labels = {k: search(obs) for k, search in searches.items()}
    np.testing.assert_array_equal(env.sim.data.qpos, qpos)  # searching leaves the env where it was
    assert aligned_reward(labels["heading_aligned"]) >= aligned_reward(a0) - 1e-9
    assert aligned_reward(labels["heading_aligned"]) - aligned_reward(a0) == pytest.approx(
        searches["heading_aligned"].last_gain, abs=1e-9)
    assert env.peek(a0).reward < aligned_reward(a0) - 0.02  # the turn costs the true reward …
    assert not np.allclose(labels["reward"], labels["heading_aligned"])  # … and the two searches differ
    with pytest.raises(ValueError, match="objective must be one of"):
        RefineConfig(objective="heading")


def test_heading_increment_search_scores_only_the_drift_the_step_adds(stand):
    """From the reference state the heading-increment score is the reward itself (no drift
    yet); from the same state turned by 0.2 rad about the vertical (positions and velocities
    turned consistently, so the physics is the same) it is the unturned state's reward again,
    where the plain reward pays for the turn: the drift already there does not count."""
    policy, env = stand
    obs = env.reset(start_frame=10)
    qpos, qvel = env.sim.data.qpos.copy(), env.sim.data.qvel.copy()
    search = OneStepSearch(env, policy, RefineConfig(search_iterations=1, objective="heading_increment"))
    with torch.no_grad():
        a0 = policy(torch.as_tensor(obs)).numpy()

    def scores():
        search._turn = env.heading_offset()
        return search._reward(a0.astype(np.float64)), env.peek(a0).reward
    increment, reward = scores()
    assert env.heading_offset() == pytest.approx(0.0, abs=1e-9)
    assert increment == pytest.approx(reward, abs=1e-9)
    c, s = np.cos(0.1), np.sin(0.1)  # a 0.2 rad turn about z: root quaternion, position, velocity
    w, x, y, z = qpos[3:7]
    turned_qpos, turned_qvel = qpos.copy(), qvel.copy()
    turned_qpos[3:7] = [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]
    cz, sz = np.cos(0.2), np.sin(0.2)
    turned_qpos[0:2] = [cz * qpos[0] - sz * qpos[1], sz * qpos[0] + cz * qpos[1]]
    turned_qvel[0:2] = [cz * qvel[0] - sz * qvel[1], sz * qvel[0] + cz * qvel[1]]  # angular part is local
    obs_turned = env.set_state(turned_qpos, turned_qvel, frame=10)
    np.testing.assert_allclose(obs_turned, obs, atol=1e-5)  # the policy sees the same state
    assert env.heading_offset() == pytest.approx(-0.2, abs=1e-6)
    increment_turned, reward_turned = scores()
    assert increment_turned == pytest.approx(reward, abs=1e-4)
    assert reward_turned < reward - 0.02
    label = search(obs_turned)
    np.testing.assert_array_equal(env.sim.data.qpos, turned_qpos)  # searching leaves the env where it was
    assert search.last_gain >= 0.0 and label.shape == a0.shape


def test_refine_ll_heading_aligned_objective_is_saved_and_kept_on_resume(tmp_path, capsys):
    run = tmp_path / "refine-stand-ha"
    tiny = ["--steps-per-iteration", "6", "--search-iterations", "1", "--updates-per-iteration", "2",
            "--eval-episodes", "1"]
    assert main(["refine-ll", str(STAND), "--run", str(run), "--iterations", "1", "--objective", "heading_aligned",
                 *tiny]) == 0
    assert json.loads((run / "config.json").read_text())["refine"]["objective"] == "heading_aligned"
    # labels come from another search under another objective: refused on resume, the key named
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny,
                 "--objective", "reward"]) == 2
    assert "'objective'" in capsys.readouterr().err
    # a run written before a config field existed (here: horizon) resumes with its default
    config = json.loads((run / "config.json").read_text())
    del config["refine"]["horizon"]
    (run / "config.json").write_text(json.dumps(config))
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny,
                 "--horizon", "2"]) == 2
    assert "'horizon'" in capsys.readouterr().err
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny]) == 0
    last = torch.load(sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)
    assert last["refine"]["obs"].shape[0] == 12
    assert json.loads((run / "config.json").read_text())["refine"]["objective"] == "heading_aligned"


def test_the_cli_offers_exactly_the_search_objectives():
    from hvc_core.cli import SEARCH_OBJECTIVES
    from hvc_core.skills.refine import OBJECTIVES
    assert set(SEARCH_OBJECTIVES) == OBJECTIVES and len(SEARCH_OBJECTIVES) == len(OBJECTIVES)


@pytest.mark.parametrize("weight, expected", [(0.0, 0.5), (1.0, 0.0), (3.0, -0.25)])
def test_regress_with_an_anchor_fits_the_weighted_mean_of_labels_and_anchor(weight, expected):
    """Labels +0.5 and anchor actions −0.5 on the same states: the least-squares fit of
    (p − 0.5)² + w·(p + 0.5)² is p = (0.5 − 0.5·w) / (1 + w)."""
    torch.manual_seed(0)
    policy = GaussianPolicy(4, 2, (16,))
    obs = np.random.default_rng(1).normal(size=(32, 4)).astype(np.float32)
    labels, anchored = np.full((32, 2), 0.5, np.float32), np.full((32, 2), -0.5, np.float32)
    regress(policy, torch.optim.Adam(policy.parameters(), lr=1e-2), obs, labels, 1500, 32,
            torch.Generator().manual_seed(0), (obs, anchored, weight))
    with torch.no_grad():
        np.testing.assert_allclose(policy(torch.as_tensor(obs)).numpy(), expected, atol=0.02)


def test_perturbed_states_are_the_drivers_seeded_noisy_path(stand):
    from hvc_core.skills.refine import perturbed_states
    policy, env = stand
    env.start_frames = np.array([10])
    clean = perturbed_states(policy, env, 6, 0.0, np.random.default_rng(0))
    env.reset(start_frame=10)
    by_hand = [env.observation()]
    for _ in range(5):
        with torch.no_grad():
            by_hand.append(env.step(policy(torch.as_tensor(by_hand[-1])).numpy()).observation)
    np.testing.assert_allclose(clean, np.array(by_hand), atol=1e-6)
    noisy = perturbed_states(policy, env, 6, 0.1, np.random.default_rng(0))
    again = perturbed_states(policy, env, 6, 0.1, np.random.default_rng(0))
    np.testing.assert_array_equal(noisy, again)
    assert noisy.shape == clean.shape and np.allclose(noisy[0], clean[0]) and not np.allclose(noisy[1:], clean[1:])
    env.start_frames = make_env(load_policy(STAND)[1], "train").start_frames


def test_refine_ll_with_an_anchor_and_labels_from_another_run(tmp_path, capsys):
    tiny = ["--steps-per-iteration", "8", "--search-iterations", "1", "--updates-per-iteration", "5",
            "--eval-episodes", "1", "--serial"]
    first = tmp_path / "first"
    assert main(["refine-ll", str(STAND), "--run", str(first), "--iterations", "1", *tiny]) == 0
    theirs = torch.load(sorted((first / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)["refine"]
    run = tmp_path / "anchored"
    anchored = ["--anchor-weight", "1", "--anchor-steps", "10", "--labels-from", str(first)]
    assert main(["refine-ll", str(STAND), "--run", str(run), "--iterations", "1", *tiny, *anchored]) == 0
    data = torch.load(sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)["refine"]
    # the aggregate starts with the other run's labels, then this iteration's 8
    assert data["obs"].shape[0] == 16
    np.testing.assert_array_equal(data["obs"][:8].numpy(), theirs["obs"].numpy())
    # first iteration: 10 perturbed states from the policy and 10 from the anchor (the source),
    # each labelled with the anchor's mean action
    assert data["anchor_obs"].shape[0] == 20 and data["history"][-1]["anchor_states"] == 20
    counters = torch.load(sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)["counters"]
    assert counters["anchor_env_steps"] == 20  # the perturbed rollouts are counted apart from the labelled steps
    anchor = load_policy(STAND)[0]
    with torch.no_grad():
        np.testing.assert_allclose(anchor(data["anchor_obs"]).numpy(), data["anchor_act"].numpy(), atol=1e-6)
    assert main(["refine-ll", str(STAND), "--run", str(run), "--resume", "--iterations", "2", *tiny, *anchored]) == 0
    last = torch.load(sorted((run / "checkpoints").glob("ckpt_*.pt"))[-1], weights_only=True)["refine"]
    assert last["anchor_obs"].shape[0] == 30  # the policy's 10 more; the aggregate kept
    np.testing.assert_array_equal(last["anchor_obs"][:20].numpy(), data["anchor_obs"].numpy())
    capsys.readouterr()
    # labels searched for another objective are refused, the field named; so is another skill's anchor
    assert main(["refine-ll", str(STAND), "--run", str(tmp_path / "other"), "--iterations", "1", *tiny,
                 "--labels-from", str(first), "--objective", "heading_aligned"]) == 2
    assert "refine.objective" in capsys.readouterr().err
    assert main(["refine-ll", str(STAND), "--run", str(tmp_path / "other2"), "--iterations", "1", *tiny,
                 "--anchor-weight", "1", "--anchor", str(ZOO_DIR / "run.pt")]) == 2
    assert "anchor" in capsys.readouterr().err
