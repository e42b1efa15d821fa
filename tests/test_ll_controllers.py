"""The low-level controllers: the steerable reference, the switching controller's transition
graph, cuts and seams, where it falls, and its distillation from the single-clip experts."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from scipy.spatial.transform import Rotation

from hvc_core.cli import main
from hvc_core.skills.build import SkillConfig
from hvc_core.skills.controllers import DEFAULT_TRANSITIONS, STEER_RANGE, SteerableEnv, SwitchingEnv, load_transitions
from hvc_core.skills.learner import LearnerConfig
from hvc_core.skills.tracker import SkillTrainer
from hvc_core.tracking.env import TrackingConfig, TrackingEnv
from hvc_core.tracking.reward import tracking_reward


def _yaw(q):
    f = Rotation.from_quat(q[[4, 5, 6, 3]]).apply([0, 0, 1.0])
    return np.arctan2(f[1], f[0])


def test_steerable_reference_turns_at_the_commanded_rate(shipped_library):
    env = SteerableEnv(shipped_library["09_04"], TrackingConfig(), seed=0)
    env.fixed_steering = 1.0
    obs = env.reset(start_frame=0)
    assert obs[-1] == pytest.approx(1.0 / STEER_RANGE)
    dt = 1 / env.clip.frame_rate
    n = env.clip.num_frames
    turned = np.unwrap([_yaw(env.ref.qpos[i]) for i in range(0, 2 * n)])
    assert turned[n] - turned[0] == pytest.approx(1.0 * env.turn_rate_per_unit * n * dt, rel=0.1)
    # joint angles are the clip's, untouched
    assert np.allclose(env.ref.qpos[:n, 7:], env.clip.qpos[:, 7:])
    # starting in the reference state tracks perfectly
    r, _ = tracking_reward(env.walker_features(), env.reference_features(env.frame))
    assert r == pytest.approx(1.0, abs=1e-4)
    env.fixed_steering = 0.0
    env.reset(0)
    straight = np.unwrap([_yaw(env.ref.qpos[i]) for i in range(0, 2 * n)])
    assert abs(straight[n] - straight[0]) < 0.05


def test_steerable_needs_a_gait_cycle(shipped_library):
    with pytest.raises(ValueError, match="needs a cyclic clip"):
        SteerableEnv(shipped_library["77_02"], TrackingConfig())


def test_switching_follows_the_transition_graph(shipped_library):
    graph = load_transitions(DEFAULT_TRANSITIONS)
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=3)
    seen = set()
    for _ in range(10):
        obs = env.reset()
        seq = env.sequence
        for a, b in zip(seq, seq[1:]):
            assert graph["transitions"][a].get(b, 0) > 0, (a, b)
            seen.add((a, b))
        one_hot = obs[-len(env.behaviours):]
        assert one_hot.sum() == 1 and env.behaviours[int(one_hot.argmax())] == seq[0]
        # segments continue each other: no jump in root position between frames
        jumps = np.linalg.norm(np.diff(env.ref.qpos[:, :2], axis=0), axis=1)
        assert jumps.max() < 0.3
    assert len(seen) >= 4


def test_switching_starts_anywhere_in_any_behaviour(shipped_library):
    graph = load_transitions(DEFAULT_TRANSITIONS)
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=0)
    lengths = {b: c.num_frames for b, c in env.segments.items()}
    expected = sum(n if env.segments[b].cyclic else n - 1 for b, n in lengths.items())
    assert env.num_start_frames == expected
    run_first = sum(n - 1 if not env.segments[b].cyclic else n for b, n in list(lengths.items())[:1])
    assert env.behaviours[:2] == ["stand", "run"]
    b, j = env.start_of(run_first + 5)  # the sixth frame of the run cycle
    assert (b, j) == ("run", 5)
    env.reset(start_frame=run_first + 5)
    assert env.sequence[0] == "run"
    run = env.segments["run"]
    np.testing.assert_allclose(env.ref.qpos[0, 7:], run.qpos[5, 7:])  # starts in that pose
    np.testing.assert_allclose(env.sim.data.qvel, run.qvel[5])  # and velocity
    # the first segment runs from frame 5 round the cycle to the exit frame of its transition
    nxt = env.sequence[1]
    exit_ = env.cuts[("run", nxt)][0]
    switch = env.segment_frames("run", 5, exit_)
    assert env.seams[0] == (switch, "run", nxt)
    assert run.num_frames // 2 <= switch < 3 * run.num_frames // 2
    assert env.ref.inputs[switch - 1, env.behaviours.index("run")] == 1
    assert env.ref.inputs[switch, env.behaviours.index(nxt)] == 1
    assert env.ref.phase[switch - 1] == pytest.approx(((5 + switch - 1) % run.num_frames) / run.num_frames)


def _toy_clip(qpos_joints, cyclic):
    from types import SimpleNamespace
    q = np.zeros((len(qpos_joints), 8))
    q[:, 7] = qpos_joints
    v = np.zeros((len(qpos_joints), 7))
    v[:, 6] = np.gradient(qpos_joints) * 10.0
    return SimpleNamespace(qpos=q, qvel=v, num_frames=len(q), cyclic=cyclic)


def test_transition_cut_finds_the_matching_gait_points():
    from hvc_core.skills.controllers import transition_cut
    n = 20
    cycle = _toy_clip(np.sin(2 * np.pi * np.arange(n) / n), cyclic=True)
    # a turn clip that begins a quarter cycle in (frame 5's pose and velocity) and ends at frame 13's
    turn = _toy_clip(np.sin(2 * np.pi * (np.arange(11) + 5) / n + 0.0), cyclic=False)
    turn.qvel[:, 6] = cycle.qvel[(np.arange(11) + 5) % n, 6]
    exit_, entry, d = transition_cut(cycle, turn)
    assert (exit_, entry) == (5, 0) and d == pytest.approx(0.0, abs=1e-12)
    exit_, entry, d = transition_cut(turn, cycle)  # left within its last 30 %: frames 7..10
    assert 7 <= exit_ <= 10 and entry == exit_ + 5 and d == pytest.approx(0.0, abs=1e-12)
    exit_, entry, _ = transition_cut(turn, turn)  # a clip into itself: its end into its start
    assert exit_ >= 7 and entry <= 3
    assert transition_cut(cycle, cycle, same=True) == (0, 0, 0.0)  # a cycle continues its loop


def test_switching_seams_join_matched_gait_points(shipped_library):
    from hvc_core.skills.controllers import gait_pose
    graph = {k: v for k, v in load_transitions(DEFAULT_TRANSITIONS).items() if k != "cuts"}  # pose-matched cuts
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=0)
    for (a, b), (exit_, entry, d) in env.cuts.items():
        ca, cb = env.segments[a], env.segments[b]
        assert d == pytest.approx(np.abs(gait_pose(ca, exit_) - gait_pose(cb, entry)).mean())
        # no worse than cutting at the clip boundaries (cycle end / clip end into clip start)
        naive = np.abs(gait_pose(ca, 0 if ca.cyclic else ca.num_frames - 1) - gait_pose(cb, 0)).mean()
        assert d <= naive + 1e-12
        assert (exit_, entry) == (0, 0) or a != b or not ca.cyclic


def test_transition_file_errors(tmp_path):
    bad = tmp_path / "g.json"
    bad.write_text('{"behaviours": {"a": "09_04"}, "transitions": {"a": {"b": 1}}}')
    with pytest.raises(ValueError, match="transitions.a"):
        load_transitions(bad)
    bad.write_text('{"behaviours": {')
    with pytest.raises(ValueError, match="g.json:1: not valid JSON"):
        load_transitions(bad)


class _ConstantExpert(torch.nn.Module):
    def __init__(self, value: float, action_size: int):
        super().__init__()
        self.value, self.action_size = value, action_size

    def forward(self, obs):
        return torch.full(obs.shape[:-1] + (self.action_size,), self.value)


def test_dagger_labels_each_state_with_the_active_behaviours_expert(shipped_library):
    from hvc_core.skills.distill import DistillConfig, ExpertMixture, dagger
    from hvc_core.skills.learner import TrackingLearner
    graph = load_transitions(DEFAULT_TRANSITIONS)
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=0)
    values = {"stand": -0.5, "run": 0.5, "left_turn": 0.2, "right_turn": -0.2}
    label = ExpertMixture({b: _ConstantExpert(v, env.action_size) for b, v in values.items()}, env.behaviours)
    obs = env.reset(start_frame=0)
    assert env.sequence[0] == "stand" and np.all(label(obs) == -0.5)
    learner = TrackingLearner(env.observation_size, env.action_size, LearnerConfig(hidden=(64,), pretrain_lr=3e-3))
    seen = []

    def fit(o, a, updates, batch):
        seen.append((o.copy(), a.copy()))
        return learner.pretrain(o, a, steps=updates, batch_size=batch)

    cfg = DistillConfig(experts="test", iterations=2, steps_per_iteration=150, updates_per_iteration=400, batch_size=64)
    calls = []
    history = dagger(learner.policy, label, env, cfg, fit, seed=0, on_iteration=lambda h: calls.append(len(h)))
    assert [h["driver"] for h in history] == ["experts", "student"]
    assert calls == [1, 2]  # told after every iteration, with the history so far
    assert history[0]["states"] >= 150 and history[1]["states"] >= history[0]["states"] + 150
    o, a = seen[-1]  # the aggregate: every label is the constant of the state's behaviour
    active = np.array([values[env.behaviours[i]] for i in o[:, -len(env.behaviours):].argmax(1)])
    np.testing.assert_allclose(a, np.repeat(active[:, None], env.action_size, 1), rtol=1e-6)
    with torch.no_grad():
        pred = learner.policy(torch.as_tensor(o)).numpy()
    assert np.abs(pred.mean(1) - active).max() < 0.1  # the student learnt the mixture


def test_distill_needs_an_expert_per_behaviour(tmp_path):
    from hvc_core.skills.distill import expert_paths
    (tmp_path / "stand.pt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="run.pt"):
        expert_paths(str(tmp_path), ["stand", "run"])


def test_blend_seam_hand_computed():
    from hvc_core.skills.controllers import blend_seam
    nq = 7 + 2
    prev = np.zeros((2, nq))
    prev[:, 3] = 1.0  # identity orientation
    prev[0, 0], prev[1, 0] = -0.1, 0.0  # moving 0.1 per frame along x
    prev[:, 2], prev[:, 7:] = 1.0, 1.0
    seg = np.zeros((6, nq))  # standing still at the seam, lower, turned 0.4 rad, joints at 0
    seg[:, 2] = 0.8
    seg[:, 3:7] = [np.cos(0.2), 0, 0, np.sin(0.2)]
    q = blend_seam(prev, seg, frames=3)  # weights 1/4, 2/4, 3/4
    np.testing.assert_allclose(np.diff(q[:, 0]), [0.075, 0.05, 0.025, 0, 0])
    np.testing.assert_allclose(q[:, 1], 0.0)
    np.testing.assert_allclose(q[:, 2], [0.95, 0.9, 0.85, 0.8, 0.8, 0.8])
    np.testing.assert_allclose(q[:, 7:], np.repeat([[0.75], [0.5], [0.25], [0], [0], [0]], 2, 1))
    angles = 2 * np.arctan2(q[:, 6], q[:, 3])
    np.testing.assert_allclose(angles, [0.1, 0.2, 0.3, 0.4, 0.4, 0.4])


def test_switching_seams_keep_root_speed_continuous(shipped_library):
    graph = load_transitions(DEFAULT_TRANSITIONS)
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=2)
    run_start = env.num_start_frames - 1  # any start; check every seam of several episodes
    worst = 0.0
    for f in (0, 100, run_start):
        env.reset(start_frame=f)
        speed = np.linalg.norm(env.ref.qvel[:, :2], axis=1)
        worst = max(worst, np.abs(np.diff(speed)).max())
        # the reference velocity is consistent with its poses around the seams
        dt = 1.0 / env.clip.frame_rate
        central = (env.ref.qpos[2:, :2] - env.ref.qpos[:-2, :2]) / (2 * dt)
        assert np.abs(central - env.ref.qvel[1:-1, :2]).max() < 0.5
    within = max(np.abs(np.diff(np.linalg.norm(c.qvel[:, :2], axis=1))).max() for c in env.segments.values())
    assert worst <= within + 0.05  # m/s per frame: seams change speed no faster than the clips do


def test_trainer_distills_from_the_zoo_and_counts_its_steps(tmp_path):
    from hvc_core.skills.distill import DistillConfig
    cfg = SkillConfig(controller="switching", steps=1, eval_episodes=2,
                      distill=DistillConfig(experts="zoo", iterations=1, steps_per_iteration=60, updates_per_iteration=5))
    tr = SkillTrainer(cfg, tmp_path / "sw", serial=True, progress=False)
    try:
        history = json.loads((tmp_path / "sw" / "distill.json").read_text())
        assert history == tr.distill_history and history[0]["driver"] == "experts"
        assert tr.counters["env_steps"] == history[0]["states"] >= 60
        res = tr.train()
    finally:
        tr.close()
    assert res["env_steps"] == history[0]["states"]  # no RL step was asked for
    rows = [json.loads(line) for line in (tmp_path / "sw" / "metrics.jsonl").read_text().splitlines()]
    assert any(r.get("distill_iteration") == 0 for r in rows)
    with pytest.raises(ValueError, match="switching controller"):
        SkillTrainer(SkillConfig(controller="clip", clip="09_04", steps=1,
                                 distill=DistillConfig(experts="zoo", iterations=1, steps_per_iteration=10)),
                     tmp_path / "clip", serial=True, progress=False)


def test_switching_evaluation_says_where_it_falls(shipped_library):
    from hvc_core.skills.evaluation import evaluate
    graph = load_transitions(DEFAULT_TRANSITIONS)
    env = SwitchingEnv(shipped_library, graph, TrackingConfig(), seed=1)
    env.start_frames = env.start_frames[::9]
    limp = _ConstantExpert(0.0, env.action_size)  # holds every joint at mid-range: falls soon
    res = evaluate(limp, env, episodes=len(env.start_frames))
    seg = res["segments"]
    starts = sum(v["entered"] for k, v in seg.items() if k.startswith("start->"))
    assert starts == len(env.start_frames)  # every episode enters its first segment
    for k, v in seg.items():
        a, b = k.split("->")
        assert a == "start" or graph["transitions"][a].get(b, 0) > 0
        assert 0 <= v["fell"] <= v["entered"]
    falls = sum(v["fell"] for v in seg.values())
    assert falls >= 1 and res["fraction_tracked"] < 1.0
    assert falls <= len(env.start_frames)


def test_eval_ll_on_another_transition_graph(tmp_path, capsys):
    """--transitions evaluates a switching controller on another graph over its behaviours
    (here every segment leads to stand), and refuses other skills and other behaviours."""
    graph = json.loads(DEFAULT_TRANSITIONS.read_text())
    graph["transitions"] = {b: {"stand": 1} for b in graph["behaviours"]}
    graph["cuts"] = {k: v for k, v in graph["cuts"].items() if k.endswith("->stand")}
    (tmp_path / "stops.json").write_text(json.dumps(graph))
    shipped = "hvc_core/data/skills/switching.pt"
    assert main(["eval-ll", shipped, "--episodes", "3", "--json", "--transitions", str(tmp_path / "stops.json")]) == 0
    ways = json.loads(capsys.readouterr().out)["segments"]
    assert sum(w.startswith("start->") for w in ways) >= 1
    assert all(w.endswith("->stand") for w in ways if not w.startswith("start->"))
    assert main(["eval-ll", shipped, "--episodes", "3", "--json"]) == 0  # its own graph goes on into the run
    assert any(w.endswith("->run") for w in json.loads(capsys.readouterr().out)["segments"])
    assert main(["eval-ll", "hvc_core/data/skills/run.pt", "--transitions", str(tmp_path / "stops.json")]) == 2
    assert "only a switching controller" in capsys.readouterr().err
    graph["behaviours"]["stand"] = "82_18"
    (tmp_path / "other.json").write_text(json.dumps(graph))
    assert main(["eval-ll", shipped, "--transitions", str(tmp_path / "other.json")]) == 2
    assert "82_18" in capsys.readouterr().err


def test_blend_seam_cross_fades_out_of_the_continued_motion():
    from hvc_core.skills.controllers import blend_seam
    nq = 7 + 1
    motion = np.zeros((10, nq))
    motion[:, 3] = 1.0
    motion[:, 0] = 0.1 * np.arange(10)  # 0.1 per frame along x
    motion[:, 2] = 1.0
    motion[:, 7] = 0.2 * np.arange(10)  # a joint moving on
    prev, tail = motion[2:4], motion[3:]
    # a motion cross-faded into its own continuation is that motion
    np.testing.assert_allclose(blend_seam(prev, motion[3:], 4, tail), motion[3:], atol=1e-12)
    # into a still, lower pose: joints and height fade out of the moving tail, hand-computed
    seg = np.zeros((6, nq))
    seg[:, 3], seg[:, 0], seg[:, 2] = 1.0, 0.3, 0.8
    q = blend_seam(prev, seg, 3, tail)  # weights 1/4, 2/4, 3/4 at tail frames 3, 4, 5
    np.testing.assert_allclose(q[:4, 7], [0.75 * 0.6, 0.5 * 0.8, 0.25 * 1.0, 0.0])
    np.testing.assert_allclose(q[:4, 2], [0.95, 0.9, 0.85, 0.8])
    np.testing.assert_allclose(np.diff(q[:, 0]), [0.075, 0.05, 0.025, 0, 0])
    held = blend_seam(prev, seg, 3)  # holding prev[-1]: the joint stays at 0.6 while fading
    np.testing.assert_allclose(held[:4, 7], [0.75 * 0.6, 0.5 * 0.6, 0.25 * 0.6, 0.0])
    short = blend_seam(prev, seg, 3, tail[:2])  # a continuation shorter than the blend is held at its end
    np.testing.assert_allclose(short[:4, 7], [0.75 * 0.6, 0.5 * 0.8, 0.25 * 0.8, 0.0])


def test_switching_cross_fade_keeps_a_run_continuing_itself(shipped_library, tmp_path):
    """With seam 'crossfade' a run → run seam (same cycle, cut (0, 0)) leaves the looped run
    as it is; with 'hold' its blend fades out of a frozen pose."""
    graph = load_transitions(DEFAULT_TRANSITIONS)
    graph["transitions"] = {b: {"run": 1} for b in graph["behaviours"]}
    graph["cuts"] = {k: v for k, v in graph["cuts"].items() if k.endswith("->run")}
    refs = {}
    for seam in ("hold", "crossfade"):
        env = SwitchingEnv(shipped_library, {**graph, "seam": seam}, TrackingConfig(), seed=0)
        run_start = int(env._segment_starts()[env.behaviours.index("run")])
        assert env.start_of(run_start) == ("run", 0)
        env.reset(start_frame=run_start)
        assert env.sequence == ["run"] * env.segments_per_episode
        refs[seam] = env.ref
    loop = TrackingEnv(shipped_library["09_04"], TrackingConfig())
    loop.config = dataclasses.replace(loop.config, cycles_per_episode=20)
    n = len(refs["crossfade"])
    looped = loop.episode_reference(0).qpos[:n]
    np.testing.assert_allclose(refs["crossfade"].qpos, looped, atol=1e-9)
    assert np.abs(refs["hold"].qpos[:, 7:] - looped[:, 7:]).max() > 0.1
    (tmp_path / "bad.json").write_text(json.dumps({**graph, "seam": "morph"}))
    with pytest.raises(ValueError, match="field 'seam' must be one of"):
        load_transitions(tmp_path / "bad.json")


def test_transition_graph_file_on_a_base_graph(tmp_path):
    """'base' takes another graph file (relative path) and puts this file's fields in place of its own."""
    shipped = load_transitions(DEFAULT_TRANSITIONS)
    xf = load_transitions("hvc_core/data/graphs/crossfade.json")
    assert xf["seam"] == "crossfade" and xf["cuts"] == shipped["cuts"] and xf["transitions"] == shipped["transitions"]
    stops = load_transitions("hvc_core/data/graphs/crossfade_stop_heavy.json")
    assert stops["seam"] == "crossfade" and stops["transitions"]["run"]["stand"] == 3
    (tmp_path / "self.json").write_text(json.dumps({"base": "self.json"}))
    with pytest.raises(ValueError, match="field 'base' names the file itself"):
        load_transitions(tmp_path / "self.json")
    (tmp_path / "missing.json").write_text(json.dumps({"base": "nothing.json"}))
    with pytest.raises(FileNotFoundError, match="nothing.json"):
        load_transitions(tmp_path / "missing.json")
