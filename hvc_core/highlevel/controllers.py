"""The low-level controllers as decision-level environments (SPEC §5, §7).

Each wraps a `TaskEnv`; its `step(action)` is one *high-level decision*, run for as many
control steps as the behaviour lasts, and returns every control step inside it
(`Decision`): the observations and rewards the high level sees at every step, the
low-level actions applied, and `decision_next`, True on the step after which the next
decision is taken ("receives input every step, acts when the behaviour ends", SPEC §7).

- `fragments`: action = a fragment index of a fragment library; runs that fragment's skill
  for its k steps with its time input started at the fragment's τ (cold switching).
- `switching`: action = the next behaviour of the shipped switching controller's graph;
  the current behaviour runs on to the measured exit cut of (current → next), then the
  next starts at its entry cut. Not permitted by the graph → `ActionError`; `action_mask()`.
- `steerable`: action = the steering input u ∈ [−1.5, 1.5], held for one gait cycle.
- `end_to_end`: the 56 joint targets, one control step per decision.
- `ball`: the rolling ball's own actions (roll, steer), one control step per decision.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from hvc_core.skills.controllers import STEER_RANGE  # the steerable skill's input range, one definition
from hvc_core.tasks.base import TaskEnv
from hvc_core.tracking.env import clip_phase

CONTROLLERS = ("fragments", "switching", "steerable", "end_to_end", "ball")
REPO_ROOT = Path(__file__).resolve().parents[2]
DATA = REPO_ROOT / "hvc_core" / "data"
DEFAULT_FRAGMENTS = DATA / "fragments.json"


class ActionError(ValueError):
    """An action outside the controller's range, or not permitted now."""


@dataclasses.dataclass
class Decision:
    observations: list  # one observation dict after every control step
    rewards: list
    low_level_actions: np.ndarray  # (steps, action size) what the body received
    decision_next: list  # True on the step after which the next decision is taken
    terminated: bool
    truncated: bool
    snapshots: list = dataclasses.field(default_factory=list)  # after each step, when `snapshot` is set

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    @property
    def steps(self) -> int:
        return len(self.rewards)


def resolve_data_path(path: str | Path) -> Path:
    """A path as given, else relative to the repository (shipped files name themselves so)."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    return REPO_ROOT / p


class DecisionEnv:
    """Common part: the task env, the decision loop and the per-step record."""

    controller = ""
    discrete = True

    def __init__(self, env: TaskEnv):
        self.env = env
        self.last_observation: dict | None = None
        self.snapshot = None  # a callable () -> dict run after every control step (evaluation records)

    @property
    def num_actions(self) -> int:
        raise NotImplementedError

    def action_mask(self) -> np.ndarray:
        return np.ones(self.num_actions, bool)

    def reset(self, seed: int | None = None) -> dict:
        self.last_observation = self.env.reset(seed)
        self._start_behaviour()
        return self.last_observation

    def _start_behaviour(self) -> None:
        """Controller state at an episode start."""

    def _plan(self, action) -> list:
        """The control steps of one decision: a list of callables obs → low-level action."""
        raise NotImplementedError

    def step(self, action) -> Decision:
        if self.last_observation is None:
            raise RuntimeError("reset() before step()")
        plan = self._plan(action)
        obs_list, rewards, acts, flags, snaps = [], [], [], [], []
        terminated = truncated = False
        proprio = self.last_observation["proprioception"]
        for i, act_fn in enumerate(plan):
            a = np.asarray(act_fn(proprio), np.float64)
            res = self.env.step(a)
            if self.snapshot is not None:
                snaps.append(self.snapshot())
            obs_list.append(res.observation)
            proprio = res.observation["proprioception"]
            rewards.append(res.reward)
            acts.append(a)
            terminated, truncated = res.terminated, res.truncated
            last = i == len(plan) - 1
            flags.append(last or terminated or truncated)
            if terminated or truncated:
                break
        self._after(len(rewards))
        self.last_observation = obs_list[-1]
        return Decision(obs_list, rewards, np.array(acts), flags, terminated, truncated, snaps)

    def _after(self, steps: int) -> None:
        """Controller state after a decision ran `steps` control steps."""


def _policy_action(policy, proprio: np.ndarray, phase: float, inputs=()) -> np.ndarray:
    """A skill's mean action for proprioception + time input (+ controller inputs); `policy`
    is a torch module or its `NumpyPolicyMean`."""
    obs = np.concatenate([proprio, [phase], np.asarray(inputs, np.float32)]).astype(np.float32)
    if not isinstance(policy, torch.nn.Module):
        return policy(obs)
    with torch.no_grad():
        return policy(torch.as_tensor(obs)).numpy()


class _Skill:
    """A single-clip skill as the fragments controller drives it: policy and its clip at
    the control rate (for the time input)."""

    def __init__(self, checkpoint: Path):
        from hvc_core.skills.build import load_policy, make_env
        from hvc_core.skills.networks import NumpyPolicyMean
        self.torch_policy, self.config = load_policy(checkpoint)
        self.policy = NumpyPolicyMean(self.torch_policy)
        env = make_env(self.config, "all")
        self.clip = env.clip
        self.obs_size = env.observation_size

    def phase(self, frame: int) -> float:
        return float(clip_phase(self.clip, frame))


class FragmentsController(DecisionEnv):
    controller = "fragments"

    def __init__(self, env: TaskEnv, fragments: str | Path = DEFAULT_FRAGMENTS):
        super().__init__(env)
        from hvc_core.skills.fragments import load_fragments
        if env.body.name != "humanoid":
            raise ValueError(f"controller 'fragments' drives the humanoid, not the {env.body.name!r} body")
        path = resolve_data_path(fragments)
        if not path.is_file():
            raise FileNotFoundError(f"{fragments}: no such fragment library")
        self.path = path
        self.library = load_fragments(path)
        self.fragments = self.library["fragments"]
        self.skills: dict[str, _Skill] = {}
        proprio = env.sim.proprio_size if env.sim is not None else None
        for row in self.library["skills"]:
            ckpt = resolve_data_path(row["checkpoint"])
            if not ckpt.is_file():
                raise FileNotFoundError(f"{path}: skill {row['skill']!r} names checkpoint {row['checkpoint']!r}, "
                                        f"which does not exist")
            skill = _Skill(ckpt)
            if skill.config.get("controller") != "clip":
                raise ValueError(f"{path}: skill {row['skill']!r} is a {skill.config.get('controller')!r} "
                                 f"controller, fragments are cut from single-clip skills")
            if proprio is not None and skill.obs_size != proprio + 1:
                raise ValueError(f"{path}: skill {row['skill']!r} observes {skill.obs_size} numbers, the "
                                 f"humanoid of this task gives {proprio} + 1 (cut for another body)")
            self.skills[row["skill"]] = skill
        env.starts.use_reference([(sk.clip.id, sk.clip.qpos, sk.clip.qvel) for sk in self.skills.values()])

    @property
    def num_actions(self) -> int:
        return len(self.fragments)

    def _plan(self, action):
        i = int(action)
        if not 0 <= i < len(self.fragments) or int(action) != action:
            raise ActionError(f"fragment index {action!r} out of range [0, {len(self.fragments)})")
        f = self.fragments[i]
        skill = self.skills[f["skill"]]
        return [lambda p, fr=f["start_frame"] + t: _policy_action(skill.policy, p, skill.phase(fr))
                for t in range(f["length"])]


def _load_controller(env: TaskEnv, name: str, checkpoint: str | Path | None):
    """A trained switching or steerable controller for the humanoid: its checkpoint path (the
    shipped `skills/<name>.pt` by default), its policy's mean action (NumPy) and the controller
    environment its config builds (graph, segments and cuts; or the steered clip)."""
    from hvc_core.skills.build import load_policy, make_env
    from hvc_core.skills.networks import NumpyPolicyMean
    if env.body.name != "humanoid":
        raise ValueError(f"controller {name!r} drives the humanoid, not the {env.body.name!r} body")
    path = resolve_data_path(checkpoint or DATA / "skills" / f"{name}.pt")
    torch_policy, cfg = load_policy(path)
    if cfg.get("controller") != name:
        raise ValueError(f"{path}: not a {name} controller (controller {cfg.get('controller')!r})")
    return path, NumpyPolicyMean(torch_policy), make_env(cfg, "all")


class SwitchingController(DecisionEnv):
    controller = "switching"

    def __init__(self, env: TaskEnv, checkpoint: str | Path | None = None, start_behaviour: str | None = None):
        super().__init__(env)
        self.checkpoint, self.policy, sw = _load_controller(env, "switching", checkpoint)
        self.behaviours = list(sw.behaviours)
        self.graph, self.segments, self.cuts = sw.graph, sw.segments, sw.cuts
        if start_behaviour is not None and start_behaviour not in self.behaviours:
            raise ValueError(f"start behaviour {start_behaviour!r} is not one of {self.behaviours}")
        self.start_behaviour = start_behaviour
        self.current, self.frame = self.behaviours[0], 0
        # frames a behaviour can be entered at (a segment that does not loop: all but its last)
        enter = {b: slice(None) if seg.cyclic else slice(0, seg.num_frames - 1) for b, seg in self.segments.items()}
        env.starts.use_reference([(b, self.segments[b].qpos[enter[b]], self.segments[b].qvel[enter[b]])
                                  for b in ([start_behaviour] if start_behaviour else self.behaviours)])

    @property
    def num_actions(self) -> int:
        return len(self.behaviours)

    def _start_behaviour(self):
        """The stated behaviour (or the one whose clip the start pose came from), entered at
        the start pose's frame when it came from that clip, else at its first frame."""
        clip, frame = self.env.starts.last
        if self.env.starts.kind == "controller":  # a frame of a behaviour's segment
            self.current, self.frame = clip, frame
            return
        by_clip = {self.graph["behaviours"][b]: b for b in self.behaviours}
        b = self.start_behaviour or by_clip.get(clip, "stand" if "stand" in self.behaviours else self.behaviours[0])
        n = self.segments[b].num_frames
        self.current = b
        self.frame = int(frame * n / max(self.env.starts.last_frames, 1)) if by_clip.get(clip) == b else 0
        self.frame = min(self.frame, n - 2 if not self.segments[b].cyclic else n - 1)

    def action_mask(self) -> np.ndarray:
        row = self.graph["transitions"][self.current]
        return np.array([row.get(b, 0) > 0 for b in self.behaviours])

    def _plan(self, action):
        from hvc_core.skills.controllers import segment_steps
        i = int(action)
        if not 0 <= i < len(self.behaviours) or int(action) != action:
            raise ActionError(f"behaviour index {action!r} out of range [0, {len(self.behaviours)})")
        nxt = self.behaviours[i]
        if not self.action_mask()[i]:
            allowed = [b for b, ok in zip(self.behaviours, self.action_mask()) if ok]
            raise ActionError(f"behaviour {nxt!r} is not permitted after {self.current!r} (permitted: {allowed})")
        exit_, entry, _ = self.cuts[(self.current, nxt)]
        clip = self.segments[self.current]
        steps = max(1, segment_steps(clip, self.frame, exit_))
        one_hot = np.eye(len(self.behaviours))[self.behaviours.index(self.current)]
        start = self.frame
        self._pending = (nxt, entry)
        return [lambda p, fr=start + t: _policy_action(self.policy, p, float(clip_phase(clip, fr)), one_hot)
                for t in range(steps)]

    def _after(self, steps):
        self.current, self.frame = self._pending


class SteerableController(DecisionEnv):
    controller = "steerable"
    discrete = False

    def __init__(self, env: TaskEnv, checkpoint: str | Path | None = None):
        super().__init__(env)
        self.checkpoint, self.policy, steer = _load_controller(env, "steerable", checkpoint)
        self.clip = steer.clip
        self.turn_rate_per_unit = steer.turn_rate_per_unit  # rad/s per unit of u, as it was trained
        self.frame = 0
        self.low, self.high = -STEER_RANGE, STEER_RANGE
        env.starts.use_reference([(self.clip.id, self.clip.qpos, self.clip.qvel)])

    @property
    def num_actions(self) -> int:
        return 1

    def _start_behaviour(self):
        """The gait cycle from its first frame, or (`controller` starts) from the start pose's."""
        self.frame = self.env.starts.last[1] if self.env.starts.kind == "controller" else 0

    def _plan(self, action):
        u = float(np.asarray(action, float).reshape(-1)[0])
        if not np.isfinite(u) or abs(u) > STEER_RANGE + 1e-9:
            raise ActionError(f"steering input {u!r} outside [-{STEER_RANGE}, {STEER_RANGE}]")
        n, start = self.clip.num_frames, self.frame
        return [lambda p, fr=start + t: _policy_action(self.policy, p, float(clip_phase(self.clip, fr)), [u / STEER_RANGE])
                for t in range(n)]

    def _after(self, steps):
        self.frame = (self.frame + steps) % self.clip.num_frames


class DirectController(DecisionEnv):
    """`end_to_end` (the humanoid's 56 joint targets) or `ball` (its roll and steer): the
    action goes to the body, one control step per decision."""

    discrete = False

    def __init__(self, env: TaskEnv, controller: str):
        super().__init__(env)
        body = "ball" if controller == "ball" else "humanoid"
        if env.body.name != body:
            raise ValueError(f"controller {controller!r} drives the {body} body, not the {env.body.name!r} body")
        self.controller = controller
        self.low, self.high = -1.0, 1.0

    @property
    def num_actions(self) -> int:
        return self.env.sim.action_size

    def _plan(self, action):
        a = np.asarray(action, float).reshape(-1)
        if a.shape != (self.num_actions,):
            raise ActionError(f"{self.controller} action has {a.size} numbers, expected {self.num_actions}")
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1 + 1e-9):
            raise ActionError(f"{self.controller} action outside [-1, 1]")
        return [lambda p: a]


def make_controller(controller: str, env: TaskEnv, fragments: str | Path | None = None, **kw) -> DecisionEnv:
    """The decision-level environment of a controller over a task env."""
    if env.sim is None:
        env.reset(0)  # binds the model (the fragment checks need the body's sizes)
    if controller == "fragments":
        return FragmentsController(env, fragments or DEFAULT_FRAGMENTS)
    if controller == "switching":
        return SwitchingController(env, **kw)
    if controller == "steerable":
        return SteerableController(env, **kw)
    if controller in ("end_to_end", "ball"):
        return DirectController(env, controller)
    raise ValueError(f"unknown controller {controller!r} (valid: {', '.join(CONTROLLERS)})")


def body_of(controller: str) -> str:
    return "ball" if controller == "ball" else "humanoid"
