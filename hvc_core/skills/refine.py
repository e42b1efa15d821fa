"""Refining a trained skill by DAgger from a one-step search over its actions.

Not part of the paper's method: a stage after its RL (SPEC §4), for skills whose reward per
step stays below target. From any state the simulator can be copied, so the action that
maximises the *next* step's tracking reward can be searched for directly: L-BFGS-B over the
normalised target pose, started at the policy's own action, with finite-difference
gradients (`OneStepSearch`; `horizon` scores a candidate over a few more steps driven by the
policy, `objective` chooses what is scored). Driving with that search in the loop scored about 0.1 reward
per step above the RL turns alone (README; the search only keeps an action that beats the
policy's on that step). The search is
then distilled into the policy by DAgger (Ross et al., 2011): the policy drives (its mean
action plus a little noise), every state it visits is labelled with the searched action,
and the policy regresses onto all labels so far, hundreds of small Adam steps per
iteration so that it moves in small steps from what RL gave it.

Labels that each correct the next step make a high-gain policy that falls once perturbed
(README, "Robustness"). With an anchor the regression also fits the RL policy's own actions
on states reached under the RL noise, so the refined policy keeps RL's recovery off its path
while the search sharpens it on the path; `labels_from` reuses another run's search labels.

Labelling (nearly all of the cost) is done by `Labeller`s, each with its own env, policy copy
and search, that drive with the learner's latest parameters: one in process for
`--actors 1`, otherwise Ray actors (a local Ray sized to the machine or a cluster by
address), the same code either way; the learner only regresses.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hvc_core.io import write_json_atomic
from hvc_core.runs.metrics import POSITIONS_KEY, MetricsWriter, positions, resume_point
from hvc_core.skills.labelling import LabellerPool
from hvc_core.skills.networks import GaussianPolicy


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    iterations: int = 12
    steps_per_iteration: int = 800  # env steps driven (and labelled) per iteration
    search_iterations: int = 5  # L-BFGS-B iterations of the one-step search, per state
    # What the search maximises: the next step's tracking reward ("reward"); that reward with
    # the walker turned onto the reference's heading ("heading_aligned"), so that labels do not
    # carry heading corrections the policy cannot observe the need for (no global inputs); or
    # with the walker turned by the heading offset it had before the step ("heading_increment"),
    # so that only the heading error the step itself adds counts (a yaw-rate error, which the
    # gyro shows), the drift already there does not.
    objective: str = "reward"
    # Control steps each candidate action is scored over: the candidate, then the policy's own
    # mean actions; the objective averaged over them, so that an action whose cost comes a few
    # steps later (a stumble, a fall) is not chosen for the next step's gain alone.
    horizon: int = 1
    fd_step: float = 1e-4  # finite-difference step of the search's gradient
    driver_noise: float = 0.02  # Gaussian noise on the policy's mean action while it drives
    updates_per_iteration: int = 600  # regression minibatches on the aggregate, per iteration
    batch_size: int = 128
    lr: float = 1e-4
    actors: int = 1  # labellers, each driving steps_per_iteration / actors env steps per iteration
    # Anchor (0 = none): the regression also fits, with this weight, the mean action of an anchor
    # policy (`anchor`, a checkpoint; "" = the source skill, typically its RL policy) on states
    # reached driving with the RL noise σ, so that the policy keeps the anchor's recovery from
    # perturbed states while the search labels sharpen it on its own path. Each iteration adds
    # `anchor_steps` such states from the policy as it is; the first also from the anchor itself.
    anchor_weight: float = 0.0
    anchor: str = ""
    anchor_steps: int = 800
    # A refine run (or one of its checkpoints) whose search labels start the aggregate, so that
    # labels already paid for are not searched again; same clip, objective and horizon.
    labels_from: str = ""
    seed: int = 0

    def __post_init__(self):
        for name in ("iterations", "steps_per_iteration", "search_iterations", "horizon", "updates_per_iteration",
                     "batch_size", "actors", "anchor_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"refine config: {name} must be at least 1, got {getattr(self, name)}")
        for name in ("fd_step", "lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"refine config: {name} must be positive, got {getattr(self, name)}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"refine config: objective must be one of {sorted(OBJECTIVES)}, got {self.objective!r}")
        for name in ("driver_noise", "anchor_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"refine config: {name} must be non-negative, got {getattr(self, name)}")


OBJECTIVES = {"reward", "heading_aligned", "heading_increment"}

def written_refine_config(run_config: dict) -> dict:
    """The refine config a run was written with, from its config.json: a field it lacks was
    added since, so the run ran with that field's default."""
    return {**dataclasses.asdict(RefineConfig()), **run_config.get("refine", {})}


# What may change on --resume: the budget, how hard the policy is fitted to the labels and
# how many labellers share the driving, not how states are labelled (every iteration records
# the fit and the labellers it used).
RESUMABLE_CHANGES = {"iterations", "updates_per_iteration", "batch_size", "lr", "actors"}


def label_error(policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Mean over states of the squared distance, summed over actions, from the policy mean to
    the labels (clamped inside tanh's range, as the regression sees them)."""
    return ((policy(obs) - act.clamp(-0.999, 0.999)) ** 2).sum(-1).mean()


def regress(policy: GaussianPolicy, opt: torch.optim.Optimizer, obs: np.ndarray, act: np.ndarray,
            updates: int, batch_size: int, gen: torch.Generator,
            anchor: tuple[np.ndarray, np.ndarray, float] | None = None) -> float:
    """Minibatch least squares of the policy mean onto labelled actions (the log-likelihood of
    a fixed-σ Gaussian, up to scale); returns the last minibatch's mean squared error per state
    (of the labels alone). With `anchor` (states, actions, weight), each update adds the weight
    times the same error on an equal minibatch of the anchor's states and actions."""
    o = torch.as_tensor(obs, dtype=torch.float32)
    a = torch.as_tensor(act, dtype=torch.float32)
    if anchor is not None:
        ao, aa = torch.as_tensor(anchor[0], dtype=torch.float32), torch.as_tensor(anchor[1], dtype=torch.float32)
    loss = torch.tensor(0.0)
    for _ in range(updates):
        idx = torch.randint(len(o), (min(batch_size, len(o)),), generator=gen)
        loss = label_error(policy, o[idx], a[idx])
        total = loss
        if anchor is not None and len(ao):
            j = torch.randint(len(ao), (min(batch_size, len(ao)),), generator=gen)
            total = loss + anchor[2] * label_error(policy, ao[j], aa[j])
        opt.zero_grad()
        total.backward()
        opt.step()
    return float(loss.item())


def perturbed_states(driver: GaussianPolicy, env, steps: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """States `driver` visits from the env's start frames with Gaussian noise σ on its mean
    action (whole episodes, the last cut at `steps`): where the anchor's actions are fitted."""
    states, n = [], 0
    while n < steps:
        obs = env.reset(start_frame=int(rng.choice(env.start_frames)))
        while n < steps:
            states.append(obs)
            with torch.no_grad():
                a = driver(torch.as_tensor(obs)).numpy()
            res = env.step(a + sigma * rng.standard_normal(a.shape).astype(np.float32))
            obs, n = res.observation, n + 1
            if res.done:
                break
    return np.asarray(states, np.float32)


class SkillRefiner:
    """`hvc refine-ll`: refine a skill checkpoint into a run folder (config.json, eval.jsonl
    with one held-out evaluation per iteration, the source's as iteration 0, and one
    checkpoint per iteration carrying the aggregate so far); `--resume` continues after the
    last complete iteration. Checkpoints keep the skill's own config, so `eval-ll`,
    `zoo export` and `fragments build` take them like any skill's."""

    def __init__(self, source: str | Path, run_dir: str | Path, cfg: RefineConfig, resume: bool = False,
                 eval_episodes: int = 10, progress: bool = True, serial: bool | None = None,
                 ray_address: str | None = None):
        from hvc_core.runs.checkpoint import (CheckpointError, latest_checkpoint, load_checkpoint, read_counters,
                                             resolve_checkpoint)
        from hvc_core.skills.build import config_differences, make_env, policy_from_checkpoint

        self.cfg, self.run_dir, self.progress, self.eval_episodes = cfg, Path(run_dir), progress, eval_episodes
        existing = latest_checkpoint(self.run_dir) if resume else None
        if not resume and (self.run_dir / "checkpoints").exists() and any((self.run_dir / "checkpoints").iterdir()):
            raise CheckpointError(f"{self.run_dir}: run already has checkpoints (use --resume to continue it)")
        if existing is not None:
            saved = json.loads((self.run_dir / "config.json").read_text())
            written = written_refine_config(saved)
            diffs = [k for k in config_differences(written, dataclasses.asdict(cfg))
                     if k not in RESUMABLE_CHANGES]
            if diffs:
                raise CheckpointError(f"{existing[0]}: refine config differs from the run's in {diffs}; "
                                      "resume with the same config")
            source = saved["source"]
        self.source_path = resolve_checkpoint(source)
        src = load_checkpoint(self.source_path)
        self.policy, self.skill_cfg = policy_from_checkpoint(src, self.source_path)
        self.policy.requires_grad_(True)
        self.critic = src["learner"].get("q")
        self.obs_size, self.action_size = int(src["obs_size"]), int(src["action_size"])
        self.eval_env = make_env(self.skill_cfg, "eval", seed=cfg.seed + 999)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr)
        self.counters = read_counters(src["counters"])
        self.counters.update(iteration=0, search_env_steps=0)
        self.learner_steps = int(src.get("learner_steps", 0))
        self.obs = np.zeros((0, self.obs_size), np.float32)
        self.act = np.zeros((0, self.action_size), np.float32)
        self.history: list[dict] = []
        self.anchor_obs = np.zeros((0, self.obs_size), np.float32)
        self.anchor_act = np.zeros((0, self.action_size), np.float32)
        self.anchor_policy = self._anchor_policy() if cfg.anchor_weight > 0 else None
        self.anchor_env = make_env(self.skill_cfg, "train", seed=cfg.seed + 7) if self.anchor_policy is not None else None
        if existing is None and cfg.labels_from:
            self.obs, self.act = self._labels_from(cfg.labels_from)
        if existing is not None:
            data = existing[1]
            self.policy.load_state_dict(data["learner"]["policy"])
            self.opt.load_state_dict(data["refine"]["optimizer"])
            for group in self.opt.param_groups:
                group["lr"] = cfg.lr
            self.counters.update(read_counters(data["counters"]))
            self.learner_steps = int(data["learner_steps"])
            self.obs, self.act = data["refine"]["obs"].numpy(), data["refine"]["act"].numpy()
            if "anchor_obs" in data["refine"]:
                self.anchor_obs = data["refine"]["anchor_obs"].numpy()
                self.anchor_act = data["refine"]["anchor_act"].numpy()
            self.history = list(data["refine"]["history"])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.run_dir / "config.json", {"kind": "refine", **self.skill_cfg,
                                                         "source": str(source), "refine": dataclasses.asdict(cfg)})
        # evaluations an earlier process logged past its last checkpoint are made again
        self.evals = MetricsWriter(self.run_dir, "eval", tensorboard=False,
                                   resume_at=resume_point(existing[1] if existing is not None else None, "eval"))
        self.labellers = LabellerPool(self.skill_cfg, self.obs_size, self.action_size, cfg, serial, ray_address)

    def _anchor_policy(self) -> GaussianPolicy:
        """The anchor of the regression: `cfg.anchor`, or the source skill; the same skill's policy."""
        from hvc_core.runs.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
        from hvc_core.skills.build import policy_from_checkpoint
        path = resolve_checkpoint(self.cfg.anchor) if self.cfg.anchor else self.source_path
        data = load_checkpoint(path)
        policy, cfg = policy_from_checkpoint(data, path)
        mine = (self.skill_cfg.get("controller"), self.skill_cfg.get("clip"), self.obs_size, self.action_size)
        theirs = (cfg.get("controller"), cfg.get("clip"), int(data["obs_size"]), int(data["action_size"]))
        if mine != theirs:
            raise CheckpointError(f"{path}: anchor is a (controller, clip, obs size, action size) {theirs} skill, "
                                  f"expected {mine} as refined")
        policy.requires_grad_(False)
        return policy

    def _labels_from(self, target: str) -> tuple[np.ndarray, np.ndarray]:
        """The search labels aggregated by another refine run (or one of its checkpoints) of the
        same skill, labelled by the same objective and horizon."""
        from hvc_core.runs.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
        path = resolve_checkpoint(target)
        data = load_checkpoint(path)
        if "refine" not in data:
            raise CheckpointError(f"{path}: labels_from: not a refine-ll checkpoint (no 'refine' labels)")
        run_config = path.parent.parent / "config.json"
        if not run_config.is_file():
            raise CheckpointError(f"{path}: labels_from: no {run_config.name} beside its checkpoints folder")
        theirs = json.loads(run_config.read_text())
        written = written_refine_config(theirs)
        diffs = [f"refine.{k}" for k in ("objective", "horizon") if written[k] != getattr(self.cfg, k)]
        diffs += [k for k in ("controller", "clip") if theirs.get(k) != self.skill_cfg.get(k)]
        if diffs or data["refine"]["obs"].shape[1] != self.obs_size:
            raise CheckpointError(f"{path}: labels_from: its labels differ from this run's in "
                                  f"{diffs or ['obs size']}")
        return data["refine"]["obs"].numpy(), data["refine"]["act"].numpy()

    def _add_anchor_states(self, iteration: int) -> None:
        """This iteration's perturbed states (`perturbed_states` with the policy's own σ), from the
        policy and, in the first iteration, from the anchor too, labelled with the anchor's mean."""
        rng = np.random.default_rng([self.cfg.seed, iteration, 7])
        drivers = [self.policy] + ([self.anchor_policy] if iteration == 0 else [])
        states = np.concatenate([perturbed_states(d, self.anchor_env, self.cfg.anchor_steps, self.policy.sigma, rng)
                                 for d in drivers])
        with torch.no_grad():
            actions = self.anchor_policy(torch.as_tensor(states)).numpy()
        self.anchor_obs = np.concatenate([self.anchor_obs, states])
        self.anchor_act = np.concatenate([self.anchor_act, actions])
        self.counters["anchor_env_steps"] = self.counters.get("anchor_env_steps", 0) + len(states)

    def _say(self, msg: str) -> None:
        if self.progress:
            print(msg, file=sys.stderr, flush=True)

    def evaluate(self) -> dict:
        from hvc_core.skills.evaluation import evaluate
        with torch.no_grad():
            res = evaluate(self.policy, self.eval_env, self.eval_episodes)
        row = {"learner_steps": self.learner_steps, "env_steps": self.counters["env_steps"],
               "iteration": self.counters["iteration"], **res}
        self.evals.write(row)
        return row

    def checkpoint(self) -> Path:
        from hvc_core.runs.checkpoint import save_checkpoint
        learner = {"policy": self.policy.state_dict(), **({"q": self.critic} if self.critic is not None else {})}
        payload = {"learner": learner, "counters": dict(self.counters), "obs_size": self.obs_size,
                   "action_size": self.action_size, "learner_steps": self.learner_steps,
                   "refine": {"obs": torch.from_numpy(self.obs), "act": torch.from_numpy(self.act),
                              "anchor_obs": torch.from_numpy(self.anchor_obs),
                              "anchor_act": torch.from_numpy(self.anchor_act),
                              "optimizer": self.opt.state_dict(), "history": self.history},
                   POSITIONS_KEY: positions(self.evals)}
        return save_checkpoint(self.run_dir, self.learner_steps, payload, self.skill_cfg, keep=self.cfg.iterations + 1)

    def refine(self) -> dict:
        """Run the remaining iterations; returns the last held-out evaluation."""
        torch.set_num_threads(1)
        cfg = self.cfg
        row = self.evaluate() if self.counters["iteration"] == 0 else None
        if row is not None:
            self._say(f"refine: source {self.source_path}: tracked {row['fraction_tracked']:.3f}, "
                      f"reward {row['mean_reward']:.3f}")
        while self.counters["iteration"] < cfg.iterations:
            it = self.counters["iteration"]
            t0 = time.perf_counter()
            gen = torch.Generator().manual_seed(cfg.seed * 1000 + it)
            params = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
            labelled = self.labellers.label(params, cfg.steps_per_iteration, it)
            obs, act, stats = labelled["obs"], labelled["act"], labelled["stats"]
            self.obs, self.act = np.concatenate([self.obs, obs]), np.concatenate([self.act, act])
            anchor = None
            if self.anchor_policy is not None:
                self._add_anchor_states(it)
                anchor = (self.anchor_obs, self.anchor_act, cfg.anchor_weight)
            with torch.no_grad():  # how far the policy is from the labels before this iteration's fit
                before = float(label_error(self.policy, torch.as_tensor(self.obs), torch.as_tensor(self.act)))
            loss = regress(self.policy, self.opt, self.obs, self.act, cfg.updates_per_iteration, cfg.batch_size, gen,
                           anchor)
            if anchor is not None:
                with torch.no_grad():
                    stats = {**stats, "anchor_states": len(self.anchor_obs),
                             "anchor_loss": float(label_error(self.policy, torch.as_tensor(self.anchor_obs),
                                                              torch.as_tensor(self.anchor_act)))}
            self.learner_steps += cfg.updates_per_iteration * cfg.batch_size
            self.counters["env_steps"] += len(obs)
            self.counters["search_env_steps"] += labelled["search_env_steps"]
            self.counters["iteration"] = it + 1
            self.counters["wall_seconds"] = self.counters.get("wall_seconds", 0.0) + time.perf_counter() - t0
            self.history.append({"iteration": it + 1, "states": len(self.obs), "loss_before": before, "loss": loss,
                                 "updates": cfg.updates_per_iteration, "batch_size": cfg.batch_size, "lr": cfg.lr,
                                 "actors": cfg.actors, **stats})
            row = self.evaluate()
            self.checkpoint()
            self._say(f"refine: iteration {it + 1}/{cfg.iterations}: {len(self.obs)} states, label gain "
                      f"{stats['label_reward_gain']:.3f}, loss {before:.4f} -> {loss:.4f}, held-out tracked {row['fraction_tracked']:.3f}, "
                      f"reward {row['mean_reward']:.3f}")
        return row if row is not None else self.history[-1]

    def close(self) -> None:
        self.labellers.close()
        self.evals.close()
