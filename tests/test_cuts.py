"""Measured transition cuts: the switch rollout, the choice of cut, and the graph file."""
import json

import numpy as np
import pytest

from hvc_core.cli import main
from hvc_core.skills.controllers import (DEFAULT_TRANSITIONS, SwitchingEnv, gait_pose, load_transitions,
                                         transition_cut)
from hvc_core.skills.cuts import CutSearchConfig, LeadIn, SwitchTrial, graph_with_measured_cuts, measure_cut, start_frames
from hvc_core.skills.build import load_policy
from hvc_core.skills.zoo import ZOO_DIR
from hvc_core.tracking.env import TrackingConfig, TrackingEnv


@pytest.fixture(scope="module")
def segments(shipped_library):
    graph = load_transitions(DEFAULT_TRANSITIONS)
    return SwitchingEnv(shipped_library, graph, TrackingConfig()).segments


def test_a_skill_handed_over_to_itself_at_the_same_frame_rolls_on_unchanged(shipped_library):
    """Switching the run skill to itself at the frame it is at must be the uninterrupted
    rollout of the tracking env: same time inputs, same states, bit for bit."""
    policy = load_policy(ZOO_DIR / "run.pt")[0]
    env = TrackingEnv(shipped_library["09_04"], TrackingConfig())
    clip, n = env.clip, env.clip.num_frames
    import torch
    obs = env.reset(start_frame=3)
    for _ in range(n // 2 + n):
        with torch.no_grad():
            obs = env.step(policy(torch.as_tensor(obs)).numpy()).observation
    expected = env.sim.data.qpos.copy()

    trial = SwitchTrial(env.sim, clip, clip, policy, policy)
    exit_ = (3 + n // 2) % n
    assert trial.steps_to_exit(3, exit_) == n // 2 and trial.steps_after(exit_, 1.0) == n
    assert trial((-1, 3), exit_, exit_, 1.0) is True
    np.testing.assert_array_equal(env.sim.data.qpos, expected)
    # the same through a lead-in: run from frame 3 for half a cycle, into run at that frame,
    # on for a cycle (back to the same frame), into run again for a cycle
    obs = env.reset(start_frame=3)
    for _ in range(n // 2 + 2 * n):
        with torch.no_grad():
            obs = env.step(policy(torch.as_tensor(obs)).numpy()).observation
    expected = env.sim.data.qpos.copy()
    chained = SwitchTrial(env.sim, clip, clip, policy, policy, leads=(LeadIn(clip, policy, exit_, exit_),))
    assert (0, 3) in chained.starts(exit_, 12, 0.3) and chained.steps_to_exit(exit_, exit_) == n
    assert chained((0, 3), exit_, exit_, 1.0) is True
    np.testing.assert_array_equal(env.sim.data.qpos, expected)
    # a second entry from the same exit starts from the stored state at the switch: the same
    # as rolling there afresh
    chained((0, 3), exit_, (exit_ + 1) % n, 1.0)
    after_cached = env.sim.data.qpos.copy()
    fresh = SwitchTrial(env.sim, clip, clip, policy, policy, leads=(LeadIn(clip, policy, exit_, exit_),))
    fresh((0, 3), exit_, (exit_ + 1) % n, 1.0)
    np.testing.assert_array_equal(env.sim.data.qpos, after_cached)
    assert not np.array_equal(after_cached, expected)


def test_start_frames_reach_the_exit_as_a_segment_does(segments):
    run, turn = segments["run"], segments["left_turn"]
    n = run.num_frames
    starts = start_frames(run, 5, 10, 0.3)
    assert len(starts) >= 8
    from hvc_core.sim.humanoid import floor_model
    from hvc_core.sim.physics import HumanoidSim
    trial = SwitchTrial(HumanoidSim(floor_model()), run, turn, None, None)
    assert all(n // 2 <= trial.steps_to_exit(s, 5) < n + n // 2 for s in starts)
    exit_ = turn.num_frames - 3
    entries = start_frames(turn, exit_, 4, 0.3)
    w = int(round(0.3 * (turn.num_frames - 1)))
    assert len(entries) == 4 and all(0 <= e <= w for e in entries) and entries[0] == 0 and entries[-1] == w


class FakeTrial:
    """Survival decided by a table: (exit, entry) → set of starts that survive; exit 3: a falls."""

    def __init__(self, a, b, table):
        self.a, self.b, self.table, self.calls = a, b, table, 0

    def starts(self, exit_, count, window):
        return [(-1, s) for s in start_frames(self.a, exit_, count, window)]

    def __call__(self, start, exit_, entry, cycles_after):
        self.calls += 1
        if exit_ == 3:
            return None
        return start[1] in self.table.get((exit_, entry), ())


def test_measure_cut_keeps_the_pair_survived_most_often_then_the_closest_pose(segments):
    run, turn = segments["run"], segments["left_turn"]
    everyone = set(range(run.num_frames))
    d = lambda x, e: float(np.abs(gait_pose(run, x) - gait_pose(turn, e)).mean())
    # two pairs always survive, one survives every other start; the closer of the two wins
    table = {(19, 13): everyone, (20, 10): everyone, (8, 4): {s for s in everyone if s % 2}}
    closer = min([(19, 13), (20, 10)], key=lambda p: d(*p))
    cfg = CutSearchConfig(screen_starts=2, confirm_top=3, confirm_starts=6)
    cut = measure_cut(FakeTrial(run, turn, table), 0.3, cfg)
    assert (cut["exit"], cut["entry"]) == closer
    assert cut["survived"] == cut["switches"] >= 5
    assert cut["pose_distance"] == pytest.approx(d(*closer), abs=1e-4)
    px, pe, pd = transition_cut(run, turn, False, 0.3)
    pm = cut["pose_matched"]
    assert (pm["exit"], pm["entry"]) == (px, pe) and pm["pose_distance"] == pytest.approx(pd, abs=1e-4)
    assert pm["survived"] == (pm["switches"] if (px, pe) in table else 0)


def test_measure_cut_refuses_when_every_exit_falls(segments):
    run, turn = segments["run"], segments["left_turn"]
    class AlwaysFalls(FakeTrial):
        def __call__(self, *a):
            return None
    with pytest.raises(ValueError, match="falls before every exit"):
        measure_cut(AlwaysFalls(run, turn, {}), 0.3, CutSearchConfig(screen_starts=1))


def test_measured_cuts_are_written_and_used_by_the_switching_env(shipped_library, tmp_path):
    graph = load_transitions(DEFAULT_TRANSITIONS)
    small = {k: v for k, v in graph.items() if k != "cuts"}
    small["transitions"] = {"right_turn": {"run": 1}}
    out = graph_with_measured_cuts(small, "zoo", cfg=CutSearchConfig(screen_starts=1, confirm_top=1, confirm_starts=2))
    cut = out["cuts"]["right_turn->run"]
    assert set(out["cuts"]) == {"right_turn->run"}
    assert cut["switches"] == 2 and 0 <= cut["survived"] <= 2 and "pose_matched" in cut
    path = tmp_path / "g.json"
    path.write_text(json.dumps({**out, "transitions": graph["transitions"]}))
    env = SwitchingEnv(shipped_library, load_transitions(path), TrackingConfig())
    assert env.cuts[("right_turn", "run")][:2] == (cut["exit"], cut["entry"])
    # transitions without a measured cut keep the pose-matched one
    assert env.cuts[("run", "left_turn")] == transition_cut(env.segments["run"], env.segments["left_turn"], False, 0.3)


def test_cuts_field_errors(tmp_path):
    graph = {k: v for k, v in load_transitions(DEFAULT_TRANSITIONS).items() if k != "cuts"}
    path = tmp_path / "g.json"
    path.write_text(json.dumps({**graph, "cuts": {"stand->left_turn": {"exit": 1, "entry": 2}}}))
    with pytest.raises(ValueError, match=r"g.json: field 'cuts.stand->left_turn' names no permitted transition"):
        load_transitions(path)
    path.write_text(json.dumps({**graph, "cuts": {"run->stand": {"exit": 1.5, "entry": 2}}}))
    with pytest.raises(ValueError, match=r"field 'cuts.run->stand' needs non-negative integer"):
        load_transitions(path)
    path.write_text(json.dumps({**graph, "cuts": {"run->stand": {"exit": 99, "entry": 2}}}))
    from hvc_core.mocap.clip_library import load_library
    with pytest.raises(ValueError, match=r"'cuts.run->stand' \(exit 99, entry 2\) must lie within"):
        SwitchingEnv(load_library(), load_transitions(path), TrackingConfig())


def test_transitions_cut_cli_names_the_missing_expert(tmp_path, capsys):
    assert main(["transitions", "cut", "--experts", str(tmp_path), "--out", str(tmp_path / "g.json")]) == 2
    err = capsys.readouterr().err
    assert "stand.pt" in err and "expected one <behaviour>.pt per behaviour" in err
    assert not (tmp_path / "g.json").exists()


def test_chained_measurement_enters_each_segment_through_its_switches(segments, monkeypatch):
    """With lead cuts, a → b trials also start in every p that may switch into a (a cyclic a
    continuing itself is its own reference, not a lead-in), at the given cuts."""
    import hvc_core.skills.cuts as cuts_module
    seen = {}
    name = {id(c): b for b, c in segments.items()}
    monkeypatch.setattr(cuts_module, "measure_cut", lambda trial, window, cfg: seen.setdefault(
        (name[id(trial.a)], name[id(trial.b)]), [(name[id(lead.clip)], lead.exit, lead.entry) for lead in trial.leads]))
    graph = load_transitions(DEFAULT_TRANSITIONS)
    lead_cuts = {("stand", "run"): (60, 5, 0.0), ("left_turn", "run"): (38, 7, 0.0), ("run", "run"): (0, 0, 0.0),
                 ("run", "left_turn"): (19, 13, 0.0)}
    from hvc_core.sim.humanoid import floor_model
    from hvc_core.sim.physics import HumanoidSim
    cuts_module.measure_cuts(graph, segments, {b: None for b in segments}, HumanoidSim(floor_model()), 0.3,
                             lead_cuts=lead_cuts)
    assert seen[("run", "left_turn")] == [("left_turn", 38, 7), ("stand", 60, 5)]
    assert seen[("left_turn", "run")] == [("run", 19, 13)]
    assert seen[("stand", "run")] == []


def test_transitions_cut_cli_keeps_the_order_of_behaviours(tmp_path, monkeypatch, capsys):
    """The behaviours' order is the order of the 1-of-k input: the written graph keeps it."""
    import hvc_core.skills.cuts as cuts_module
    graph = load_transitions(DEFAULT_TRANSITIONS)
    cut = {"exit": 1, "entry": 2, "survived": 1, "switches": 1, "pose_distance": 0.1,
           "pose_matched": {"exit": 1, "entry": 2, "survived": 1, "switches": 1, "pose_distance": 0.1}}
    monkeypatch.setattr(cuts_module, "graph_with_measured_cuts",
                        lambda g, *a, **k: {**g, "cuts": {"run->stand": cut}})
    monkeypatch.setattr(cuts_module, "experts_along_graph",
                        lambda path, *a: {"fraction_tracked": 0.5 if "out" in str(path) else 0.25})
    out = tmp_path / "out.json"
    assert main(["transitions", "cut", "--out", str(out), "--json"]) == 0
    written = json.loads(out.read_text())
    assert list(written["behaviours"]) == list(graph["behaviours"]) == ["stand", "run", "left_turn", "right_turn"]
    printed = json.loads(capsys.readouterr().out)
    assert printed["experts_fraction_tracked_before"] == 0.25 and printed["experts_fraction_tracked_after"] == 0.5
