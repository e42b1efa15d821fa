"""Measured transition cuts of the switching controller: where the skills survive a switch.

`transition_cut` picks, for a transition a → b, the exit frame of a and the entry frame of b
whose poses match best. Pose match is a proxy: what a switching controller needs is that the
state a's skill leaves at its exit is one b's skill can carry on from. This module measures
that directly with the single-clip skills themselves: for every candidate (exit, entry) pair
(the same candidate frames as `transition_cut`), roll a's skill from its reference to the
exit, hand the body to b's skill at the entry frame (its clip time), and count whether b's
segment is completed without a fall. Pairs are screened on a few starts of a, the best ones
confirmed on more, and the cut kept is the one b survives most often (ties: closest pose).
The result goes into the transition-graph file (`cuts`), which the switching env then uses.

Rollouts use the mean action (as in evaluation), so a trial is a deterministic function of
where a starts; different starts give different states at the exit.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import torch

from hvc_core.sim.physics import HumanoidSim
from hvc_core.skills.controllers import cut_frames, gait_pose, segment_steps, transition_cut
from hvc_core.tracking.env import clip_phase


@dataclasses.dataclass(frozen=True)
class CutSearchConfig:
    screen_starts: int = 2  # starts of a per candidate pair in the screening pass
    confirm_top: int = 8  # best screened pairs rolled again on more starts
    confirm_starts: int = 10
    cycles_after: float = 1.5  # a cyclic b must run this many cycles after the switch


@dataclasses.dataclass(frozen=True)
class LeadIn:
    """A way into a: skill p from its reference to p's exit frame, then a from `entry` on."""

    clip: object
    policy: object
    exit: int
    entry: int


class SwitchTrial:
    """Rolls skill a to an exit frame, then skill b from an entry frame, on one simulator.
    a starts either in its own reference (a start frame) or, through a `LeadIn`, from the
    state another skill leaves at its switch into a (how a segment of a is entered in an
    episode after the first)."""

    def __init__(self, sim: HumanoidSim, clip_a, clip_b, policy_a, policy_b, leads: tuple[LeadIn, ...] = ()):
        self.sim, self.a, self.b = sim, clip_a, clip_b
        self.pa, self.pb = policy_a, policy_b
        self.leads = leads
        self._obs = np.empty(sim.proprio_size + 1, np.float32)
        # The body's full simulator state at the switch, per start, for the latest exit frame:
        # the pairs (exit, entry) of one exit share the way there, so it is rolled once.
        self._exit, self._at_switch = None, {}

    def _act(self, policy, t: float) -> np.ndarray:
        p = self.sim.proprio_size
        self.sim.proprioception(self._obs[:p])
        self._obs[p] = t
        with torch.no_grad():
            return np.clip(policy(torch.as_tensor(self._obs)).numpy(), -1.0, 1.0)

    def _roll(self, clip, policy, first: int, steps: int) -> bool:
        """Roll a skill from clip frame `first` for `steps`; False if it fell."""
        for i in range(steps):
            self.sim.step(self._act(policy, clip_phase(clip, first + i)))
            if self.sim.fatal_contact():
                return False
        return True

    def steps_to_exit(self, start: int, exit_: int) -> int:
        """Steps of a from `start` to `exit_`, as a segment of a runs (`segment_steps`)."""
        return segment_steps(self.a, start, exit_)

    def steps_after(self, entry: int, cycles_after: float) -> int:
        return int(round(cycles_after * self.b.num_frames)) if self.b.cyclic else self.b.num_frames - 1 - entry

    def starts(self, exit_: int, count: int, window: float) -> list[tuple[int, int]]:
        """Starts as (lead, frame): lead −1 is a's reference at `frame`; lead i starts skill
        `leads[i]` at `frame` of its own reference. `count` frames per way in."""
        out = [(-1, s) for s in start_frames(self.a, exit_, count, window)]
        for i, lead in enumerate(self.leads):
            out += [(i, s) for s in start_frames(lead.clip, lead.exit, count, window)]
        return out

    def __call__(self, start: tuple[int, int], exit_: int, entry: int, cycles_after: float) -> bool | None:
        """True: b completed its segment; False: fell after the switch; None: fell before it."""
        if exit_ != self._exit:
            self._exit, self._at_switch = exit_, {}
        if start not in self._at_switch:
            state = None
            if self._roll_to_exit(start, exit_):
                state = mujoco.MjData(self.sim.model)
                mujoco.mj_copyData(state, self.sim.model, self.sim.data)
            self._at_switch[start] = state
        state = self._at_switch[start]
        if state is None:
            return None
        mujoco.mj_copyData(self.sim.data, self.sim.model, state)
        return self._roll(self.b, self.pb, entry, self.steps_after(entry, cycles_after))

    def _roll_to_exit(self, start: tuple[int, int], exit_: int) -> bool:
        """Place the body at a start and roll it (through the lead-in, if any) to a's exit."""
        lead_index, frame = start
        if lead_index < 0:
            k = frame % self.a.num_frames
            self.sim.set_state(self.a.qpos[k], self.a.qvel[k])
            a_from = frame
        else:
            lead = self.leads[lead_index]
            k = frame % lead.clip.num_frames
            self.sim.set_state(lead.clip.qpos[k], lead.clip.qvel[k])
            if not self._roll(lead.clip, lead.policy, frame, segment_steps(lead.clip, frame, lead.exit)):
                return False
            a_from = lead.entry
        return self._roll(self.a, self.pa, a_from, self.steps_to_exit(a_from, exit_))


def start_frames(clip, exit_: int, count: int, window: float) -> list[int]:
    """Starts of a clip that reach `exit_` the way a segment does: a cyclic clip from ½ to 1½
    cycles before it; a non-cyclic one from frames within its entry window."""
    n = clip.num_frames
    if clip.cyclic:
        offsets = np.linspace(n // 2, n + n // 2 - 1, count).round().astype(int)
        return sorted({int((exit_ - o) % n) for o in offsets})
    entries = [int(e) for e in cut_frames(clip, False, window) if e < exit_]
    if not entries:
        return []
    idx = np.linspace(0, len(entries) - 1, min(count, len(entries))).round().astype(int)
    return sorted({entries[i] for i in idx})


def survival(trial: SwitchTrial, exit_: int, entry: int, starts: list, cycles_after: float) -> tuple[int, int]:
    """(switches survived, switches made) over the given starts (`SwitchTrial.starts`)."""
    results = [trial(s, exit_, entry, cycles_after) for s in starts]
    made = [r for r in results if r is not None]
    return int(sum(made)), len(made)


def measure_cut(trial: SwitchTrial, window: float, cfg: CutSearchConfig = CutSearchConfig()) -> dict:
    """The (exit, entry) pair of a → b that b's skill survives most often, with its measured
    survival and that of the pose-matched cut of `transition_cut` for comparison."""
    clip_a, clip_b = trial.a, trial.b
    xs, es = cut_frames(clip_a, True, window), cut_frames(clip_b, False, window)
    dist = np.abs(gait_pose(clip_a, xs)[:, None, :] - gait_pose(clip_b, es)[None, :, :]).mean(-1)
    screened = []
    for i, x in enumerate(xs):
        starts = trial.starts(int(x), cfg.screen_starts, window)
        for j, e in enumerate(es):
            ok, made = survival(trial, int(x), int(e), starts, cfg.cycles_after)
            if made:
                screened.append((ok / made, -dist[i, j], int(x), int(e), float(dist[i, j])))
    if not screened:
        raise ValueError(f"{clip_a.id} -> {clip_b.id}: skill of {clip_a.id} falls before every exit frame")
    screened.sort(reverse=True)

    def confirm(x: int, e: int) -> tuple[int, int]:
        return survival(trial, x, e, trial.starts(x, cfg.confirm_starts, window), cfg.cycles_after)

    best = None
    for _, _, x, e, d in screened[: cfg.confirm_top]:
        ok, made = confirm(x, e)
        key = (ok / max(made, 1), -d)
        if best is None or key > best[0]:
            best = (key, {"exit": x, "entry": e, "survived": ok, "switches": made, "pose_distance": round(d, 4)})
    px, pe, pd = transition_cut(clip_a, clip_b, False, window)
    ok, made = confirm(px, pe)
    return {**best[1], "pose_matched": {"exit": px, "entry": pe, "survived": ok, "switches": made,
                                        "pose_distance": round(pd, 4)}}


def measure_cuts(graph: dict, clips: dict, experts: dict, sim: HumanoidSim, window: float,
                 cfg: CutSearchConfig = CutSearchConfig(), on_cut=None, lead_cuts: dict | None = None) -> dict:
    """Measured cuts for every permitted transition a → b of a graph ("a->b" → cut); a cyclic
    clip continuing itself keeps its seamless loop and is not measured. `clips` maps a
    behaviour to its clip (at the control rate), `experts` to its single-clip skill. With
    `lead_cuts` ((p, a) → (exit, entry, …), e.g. a switching env's `cuts`), a is also entered
    through every permitted p → a at those cuts, not only from its reference."""
    cuts = {}
    for a, row in graph["transitions"].items():
        leads = ()
        if lead_cuts is not None:
            leads = tuple(LeadIn(clips[p], experts[p], int(c[0]), int(c[1])) for (p, q), c in sorted(lead_cuts.items())
                          if q == a and not (p == a and clips[a].cyclic))
        for b, w in row.items():
            if w <= 0 or (a == b and clips[a].cyclic):
                continue
            trial = SwitchTrial(sim, clips[a], clips[b], experts[a], experts[b], leads)
            cuts[f"{a}->{b}"] = measure_cut(trial, window, cfg)
            if on_cut is not None:
                on_cut(f"{a}->{b}", cuts[f"{a}->{b}"])
    return cuts


def graph_with_measured_cuts(graph: dict, experts: str, library: str = "", cfg: CutSearchConfig = CutSearchConfig(),
                             on_cut=None, chained: bool = False) -> dict:
    """A copy of a transition graph with its `cuts` measured by the skills `experts` ("zoo" or
    a folder of <behaviour>.pt), replacing any it had. `chained`: a segment of a is also
    entered the ways an episode enters it, through each permitted p → a at the input graph's
    cuts (its measured ones, else the pose-matched ones)."""
    from hvc_core.skills.controllers import CUT_WINDOW, SwitchingEnv
    from hvc_core.skills.distill import expert_paths
    from hvc_core.skills.build import _library, load_policy
    from hvc_core.tracking.env import TrackingConfig

    plain = {k: v for k, v in graph.items() if k not in ("cuts", "cuts_description")}
    env = SwitchingEnv(_library(library), graph if chained else plain, TrackingConfig())
    policies = {b: load_policy(p)[0] for b, p in expert_paths(experts, env.behaviours).items()}
    window = float(graph.get("cut_window", CUT_WINDOW))
    cuts = measure_cuts(plain, env.segments, policies, env.sim, window, cfg, on_cut,
                        lead_cuts=env.cuts if chained else None)
    how = ("from a's reference and through every permitted p -> a at the previous cuts (chained)" if chained
           else "from a's reference")
    return {**plain, "cuts_description": (
        "Measured by `hvc transitions cut`: for each transition a -> b, the exit frame of a and entry frame of b "
        "(among the cut_window candidates) at which b's single-clip skill, taking over from a's, most often "
        f"completes its segment without a fall (experts: {experts}; a started {how}); 'survived' of 'switches' "
        "over those starts; 'pose_matched' is the same measure for the best pose match."), "cuts": cuts}


class _MixturePolicy:
    """An `ExpertMixture` behind the policy interface `evaluate` calls (tensor in, tensor out)."""

    def __init__(self, mixture):
        self.mixture = mixture

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.mixture(obs.numpy()))


def experts_along_graph(transitions: str, experts: str, episodes: int = 34, library: str = "") -> dict:
    """The single-clip skills themselves switching along a graph file (the one the 1-of-k input
    names drives), evaluated like a switching controller on its held-out starts: the level a
    controller distilled from them starts at."""
    from hvc_core.skills.distill import ExpertMixture, expert_paths
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.skills.evaluation import evaluate

    env = make_env({"controller": "switching", "transitions": str(transitions), "library": library}, "eval")
    policies = {b: load_policy(p)[0] for b, p in expert_paths(experts, env.behaviours).items()}
    return evaluate(_MixturePolicy(ExpertMixture(policies, env.behaviours)), env, episodes)
