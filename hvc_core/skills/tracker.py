"""Training and evaluating a single-clip tracking skill (and the controller varieties that
share its learner): config, environment factory, reference data, evaluation, the loop
with metrics, checkpoints and resume."""
from __future__ import annotations

import contextlib
import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from hvc_core.io import write_json_atomic
from hvc_core.runs.checkpoint import (CheckpointError, latest_checkpoint, load_checkpoint, read_counters,
                                     resolve_checkpoint, save_checkpoint)
from hvc_core.runs.metrics import POSITIONS_KEY, MetricsWriter, positions, resume_point
from hvc_core.skills.distill import DistillConfig, ExpertMixture, dagger, expert_paths
from hvc_core.skills.handover import HandoverConfig
from hvc_core.skills.learner import LearnerConfig, TrackingLearner
from hvc_core.skills.networks import GaussianPolicy
from hvc_core.tracking.env import TrackingConfig, TrackingEnv
from hvc_core.tracking.reward import heading_error
from hvc_core.training.system import ActorLearnerSystem, SystemConfig

CONTROLLERS = ("clip", "steerable", "switching")
# Keys that may differ on --resume: budget and resources, not the experiment.
RESUMABLE_CHANGES = {"steps", "system.actors", "eval_every", "checkpoint_every", "log_every", "eval_episodes"}
# Keys that must agree with an --init-from source: the task and the network shapes.
INIT_FROM_MUST_MATCH = ("controller", "clip", "library", "held_out_every", "tracking.",
                        "learner.hidden", "learner.sigma")


@dataclasses.dataclass(frozen=True)
class SkillConfig:
    controller: str = "clip"
    clip: str = ""
    library: str = ""  # empty: the shipped library
    transitions: str = ""  # switching controller: the transition-graph file
    steps: int = 200_000  # env steps to train for
    seed: int = 0
    held_out_every: int = 5  # every k-th start frame is held out for evaluation
    eval_every: int = 20_000
    eval_episodes: int = 10
    checkpoint_every: int = 20_000
    log_every: int = 2_000
    keep_checkpoints: int = 3
    learner: LearnerConfig = LearnerConfig()
    system: SystemConfig = SystemConfig()
    tracking: TrackingConfig = TrackingConfig()
    distill: DistillConfig = DistillConfig()  # switching controller: expert initialisation
    handover: HandoverConfig = HandoverConfig()  # training episodes started from other skills' states
    # A policy checkpoint (shipped skill or run) whose actor starts this run in place of
    # pre-training/distillation; its env steps, episodes, wall time and learner steps carry on.
    init_from: str = ""


def config_to_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> SkillConfig:
    from hvc_core.tracking.reward import RewardConfig
    d = dict(d)
    d["learner"] = LearnerConfig(**{**d.get("learner", {}), "hidden": tuple(d.get("learner", {}).get("hidden", (512, 256)))})
    d["system"] = SystemConfig(**d.get("system", {}))
    tr = dict(d.get("tracking", {}))
    tr["reward"] = RewardConfig(**tr.get("reward", {}))
    d["tracking"] = TrackingConfig(**tr)
    d["distill"] = DistillConfig(**d.get("distill", {}))
    h = dict(d.get("handover") or {})
    d["handover"] = HandoverConfig(**{**h, "skills": tuple(h.get("skills", ()))})
    return SkillConfig(**d)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def config_differences(a: dict, b: dict) -> list[str]:
    fa, fb = _flatten(a), _flatten(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


# --- environments --------------------------------------------------------------------------
def _library(cfg_library: str):
    from hvc_core.mocap.clip_library import DEFAULT_LIBRARY, load_library
    return load_library(cfg_library or DEFAULT_LIBRARY)


def make_env(cfg_dict: dict, split: str = "train", seed: int = 0):
    """The training (or held-out evaluation) environment of a skill config (picklable args)."""
    cfg = config_from_dict(cfg_dict)
    lib = _library(cfg_dict.get("library", ""))
    if cfg.controller == "clip":
        if cfg.clip not in lib:
            raise KeyError(f"clip {cfg.clip!r} is not in the library (have: {', '.join(sorted(lib))})")
        env = TrackingEnv(lib[cfg.clip], cfg.tracking, seed=seed)
    else:
        from hvc_core.skills.controllers import make_controller_env
        env = make_controller_env(cfg, lib, seed)
    starts = np.arange(env.num_start_frames)
    held = starts[starts % cfg.held_out_every == cfg.held_out_every // 2]
    if split != "all":
        env.start_frames = held if split == "eval" else np.setdiff1d(starts, held)
    if split == "train" and cfg.handover.skills:
        from hvc_core.skills.handover import HandoverStarts
        env.handover = HandoverStarts(cfg.handover, seed=seed)
    return env


def make_policy(cfg_dict: dict, obs_size: int, action_size: int) -> GaussianPolicy:
    lc = config_from_dict(cfg_dict).learner
    return GaussianPolicy(obs_size, action_size, lc.hidden, lc.sigma)


class _PolicyFactory:
    """Picklable policy constructor for the actors."""

    def __init__(self, cfg_dict):
        self.cfg_dict = cfg_dict

    def __call__(self, obs_size, action_size):
        return make_policy(self.cfg_dict, obs_size, action_size)


def observation_stats(env, ref_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread for input normalisation: reference-state statistics, with the spread
    floored at each group's typical scale in motion (reference states of a near-static clip
    vary far less than the states a policy visits)."""
    floor = np.full(env.observation_size, 0.3, np.float32)  # time and controller inputs
    floor[: env.sim.proprio_size] = env.sim.proprio_scale()
    return ref_obs.mean(0), np.maximum(ref_obs.std(0), floor)


# --- evaluation ----------------------------------------------------------------------------
def evaluate(policy: GaussianPolicy, env, episodes: int, deterministic: bool = True, record: bool = False) -> dict:
    """Mean fraction tracked, per-step reward and energies over held-out starts (spread
    evenly over the env's start frames; `start_frames` lists those used), with E_qvel split into the shares of the body parts
    (`energy_qvel_legs` …, summing to `energy_qvel`) and the mean joint speed |q_vel| of the
    walker and of its reference (`joint_speed`, `reference_joint_speed`: a walker that moves
    its joints faster than the reference shows it here), and `mean_reward_heading_aligned`: the
    same reward with the walker turned onto the reference's heading each step, i.e. what the
    unobservable heading drift (`heading_error`) costs. For an env with seams (the switching controller),
    also `segments`: for each way into a segment ("start->b" or "a->b"), how many segments
    were entered that way and how many of them ended in a fall, i.e. where it falls."""
    starts = list(env.start_frames)
    if episodes < len(starts):
        starts = [starts[(i * len(starts)) // episodes] for i in range(episodes)]
    fracs, rewards, lengths, energies, logs, headings, aligned = [], [], [], {}, [], [], []
    segments: dict[str, dict[str, int]] = {}
    parts = env.humanoid.joint_parts()
    qvel_parts = {p: [] for p in parts}  # each part's share of E_qvel (the shares sum to it)
    speeds, ref_speeds = [], []  # mean |joint velocity| of the walker and of its reference
    used = set()  # the start frames evaluated
    for i in range(episodes):
        obs = env.reset(start_frame=int(starts[i % len(starts)]))
        used.add(int(env.start_frame))
        ep_r, ep_aligned, n, budget = [], [], 0, env.episode_budget
        ep_log = {"start_frame": int(env.start_frame), "rewards": [], "energies": [], "qpos": []}
        while True:
            with torch.no_grad():
                o = torch.as_tensor(obs)
                a = policy(o) if deterministic else policy.sample(o)
            res = env.step(a.numpy())
            n += 1
            ep_r.append(res.reward)
            ref = env.reference_features(env.frame)
            headings.append(heading_error(env.sim.data.qpos[3:7], ref.root_quat))
            ep_aligned.append(env.heading_aligned_reward())
            qvel = env.sim.data.qvel[env.humanoid.joint_qvel]
            dv = np.abs(qvel - ref.joints_vel)
            speeds.append(np.abs(qvel).mean())
            ref_speeds.append(np.abs(ref.joints_vel).mean())
            for p, idx in parts.items():
                qvel_parts[p].append(dv[idx].sum() / len(dv))
            for k, v in res.energies.items():
                energies.setdefault(k, []).append(v)
            if record:
                ep_log["rewards"].append(res.reward)
                ep_log["energies"].append(res.energies)
                ep_log["qpos"].append(env.sim.data.qpos.tolist())
            obs = res.observation
            if res.done:
                break
        fracs.append(min(1.0, n / max(budget, 1)))
        if getattr(env, "seams", None) is not None:
            ways = [f"start->{env.sequence[0]}"] + [f"{a}->{b}" for t, a, b in env.seams if t < n]
            for w in ways:
                segments.setdefault(w, {"entered": 0, "fell": 0})["entered"] += 1
            segments[ways[-1]]["fell"] += int(res.terminated)
        rewards.append(float(np.mean(ep_r)))
        aligned.append(float(np.mean(ep_aligned)))
        lengths.append(n)
        logs.append(ep_log)
    out = {"episodes": episodes, "start_frames": sorted(used),
           "fraction_tracked": float(np.mean(fracs)), "mean_reward": float(np.mean(rewards)),
           "episode_length": float(np.mean(lengths)),
           **{f"energy_{k}": float(np.mean(v)) for k, v in energies.items()},
           **{f"energy_qvel_{p}": float(np.mean(v)) for p, v in qvel_parts.items()},
           "heading_error": float(np.mean(headings)), "mean_reward_heading_aligned": float(np.mean(aligned)),
           "joint_speed": float(np.mean(speeds)), "reference_joint_speed": float(np.mean(ref_speeds))}
    if segments:
        out["segments"] = dict(sorted(segments.items()))
    if record:
        out["logs"] = logs
    return out


# --- the training loop ---------------------------------------------------------------------
class SkillTrainer:
    """`hvc train-ll`: pre-train, then actor–learner RL with metrics, evaluation and
    checkpoints in a run folder; resumable."""

    def __init__(self, cfg: SkillConfig, run_dir: str | Path, resume: bool = False, serial: bool = False,
                 ray_address: str | None = None, progress: bool = True):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        if cfg.distill.experts and cfg.controller != "switching":
            raise ValueError(f"distill.experts is for the switching controller, not {cfg.controller!r}")
        self.cfg_dict = config_to_dict(cfg)
        self.progress = progress
        existing = latest_checkpoint(self.run_dir) if resume else None
        if resume:  # a process killed mid-write leaves its temp file behind; the rename never happened
            for stale in (self.run_dir / "checkpoints").glob(".ckpt_*.tmp.pt"):
                stale.unlink()
        if not resume and (self.run_dir / "checkpoints").exists() and any((self.run_dir / "checkpoints").iterdir()):
            raise CheckpointError(f"{self.run_dir}: run already has checkpoints (use --resume to continue it)")
        if existing is not None:
            saved = config_to_dict(config_from_dict(existing[1]["config"]))  # fields added since: defaults
            diffs = [k for k in config_differences(saved, self.cfg_dict) if k not in RESUMABLE_CHANGES]
            if diffs:
                raise CheckpointError(f"{existing[0]}: config differs from the checkpoint's in {diffs}; "
                                      "resume with the same config")
        init_source = self._init_source() if cfg.init_from and existing is None else None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.run_dir / "config.json", {"kind": "skill", **self.cfg_dict})
        torch.set_num_threads(1)
        self.eval_env = make_env(self.cfg_dict, "eval", seed=cfg.seed + 999)
        obs_size, act_size = self.eval_env.observation_size, self.eval_env.action_size
        ref_obs, ref_act = self.eval_env.reference_dataset()
        self.learner = TrackingLearner(obs_size, act_size, cfg.learner, *observation_stats(self.eval_env, ref_obs),
                                       seed=cfg.seed)
        self.counters = {"env_steps": 0, "episodes": 0, "last_eval": 0, "last_ckpt": 0, "last_log": 0,
                         "wall_seconds": 0.0}
        self.pretrain_nll = None
        self.continuing_from_policy = init_source is not None
        self.distill_history: list[dict] = []
        self.stop_requested = False
        replay_state = None
        if existing is not None:
            data = existing[1]
            self.learner.load_state(data["learner"])
            self.counters.update(read_counters(data["counters"]))
            replay_state = data.get("replay")
        elif init_source is not None:
            self._start_from_policy(init_source)
        else:
            p_obs, p_act = self.eval_env.perturbed_dataset(cfg.learner.pretrain_episodes, cfg.learner.sigma, cfg.seed)
            self.pretrain_nll = self.learner.pretrain(np.concatenate([ref_obs, p_obs]), np.concatenate([ref_act, p_act]))
            if cfg.distill.experts:
                t0 = time.perf_counter()
                self.distill_history = self._distill_from_experts()
                # distillation's env interaction and time count like any other training
                self.counters["env_steps"] = self.distill_history[-1]["states"]
                self.counters["wall_seconds"] = time.perf_counter() - t0
        self.system = ActorLearnerSystem(cfg.system, make_env, (self.cfg_dict, "train"), _PolicyFactory(self.cfg_dict),
                                         self.learner, cfg.learner.unroll, cfg.learner.gamma, obs_size, act_size,
                                         seed=cfg.seed + self.counters["env_steps"], serial=serial,
                                         ray_address=ray_address)
        if replay_state is not None:
            self.system.replay.load_state({"data": {k: v.numpy() for k, v in replay_state["data"].items()},
                                           **{k: int(replay_state[k]) for k in ("size", "cursor", "added")}})
        self.system.env_steps = self.counters["env_steps"]
        # rows an earlier process wrote past the checkpoint (or before any) are written again
        at = existing[1] if existing is not None else None
        self.metrics = MetricsWriter(self.run_dir, resume_at=resume_point(at, "metrics"))
        self.evals = MetricsWriter(self.run_dir, "eval", tensorboard=False, resume_at=resume_point(at, "eval"))

    def _init_source(self) -> dict:
        """The --init-from checkpoint, checked to be a policy for this run's task and network."""
        path = self.cfg.init_from
        data = load_checkpoint(resolve_checkpoint(path))
        src = config_to_dict(config_from_dict(data["config"]))
        diffs = [k for k in config_differences(src, self.cfg_dict)
                 if any(k == m or (m.endswith(".") and k.startswith(m)) for m in INIT_FROM_MUST_MATCH)]
        if src.get("transitions", "") != self.cfg_dict.get("transitions", "") and self.cfg.controller == "switching":
            # another graph over the same behaviours (e.g. other transition weights) is the same
            # policy's task: its 1-of-k input means the same behaviour in both
            from hvc_core.skills.controllers import behaviour_mismatch
            try:
                why = behaviour_mismatch(src.get("transitions", ""), self.cfg_dict.get("transitions", ""))
            except (FileNotFoundError, ValueError) as e:
                raise CheckpointError(f"{path}: cannot compare its transition graph with this run's ({e})") from None
            if why:
                diffs.append(f"transitions ({why}: the source's, this run's)")
        if diffs:
            raise CheckpointError(f"{path}: --init-from source differs from this run in {diffs}; "
                                  "it must be a policy for the same task and network")
        return data

    def _start_from_policy(self, data: dict) -> None:
        """Continue a skill from its policy (and its critic where the source has one, as a
        zoo export does; no replay, no optimizer state); `learner.critic_warmup` counts from here."""
        try:
            self.learner.start_from_policy(data["learner"]["policy"], data["learner"].get("q"))
        except (RuntimeError, KeyError) as e:
            raise CheckpointError(f"{self.cfg.init_from}: policy weights do not fit this run ({str(e)[:160]})") from None
        self.learner.set_steps(int(data.get("learner_steps", 0)) // (self.cfg.learner.batch_size * self.cfg.learner.unroll))
        steps = int(data["counters"].get("env_steps", 0))
        self.counters.update(env_steps=steps, episodes=int(data["counters"].get("episodes", 0)), last_eval=steps,
                             last_ckpt=steps, last_log=steps,
                             wall_seconds=float(data["counters"].get("wall_seconds", 0.0)))

    def _distill_from_experts(self) -> list[dict]:
        """DAgger from the single-clip skills of the switching controller's behaviours."""
        cfg = self.cfg
        env = make_env(self.cfg_dict, "train", seed=cfg.seed + 7)
        experts = {}
        for b, path in expert_paths(cfg.distill.experts, env.behaviours).items():
            policy, _ = load_policy(path)
            if policy.norm.mean.numel() != env.observation_size - len(env.behaviours):
                raise CheckpointError(f"{path}: expert observes {policy.norm.mean.numel()} numbers, the switching "
                                      f"env gives {env.observation_size - len(env.behaviours)} without its 1-of-k input")
            experts[b] = policy
        def progress(history):  # distill.json grows as it goes, and says so
            write_json_atomic(self.run_dir / "distill.json", history)
            if self.progress:
                h = history[-1]
                print(f"distill: iteration {h['iteration'] + 1}/{cfg.distill.iterations} ({h['driver']} drove, "
                      f"tracked {h['fraction_tracked']:.2f}, {h['states']} states)", file=sys.stderr, flush=True)

        return dagger(self.learner.policy, ExpertMixture(experts, env.behaviours), env, cfg.distill,
                      lambda o, a, n, b: self.learner.pretrain(o, a, steps=n, batch_size=b), seed=cfg.seed,
                      on_iteration=progress)

    def checkpoint(self) -> Path:
        rs = self.system.replay.state()
        payload = {"learner": self.learner.state(),
                   "counters": dict(self.counters),
                   "replay": {"data": {k: torch.from_numpy(v) for k, v in rs["data"].items()},
                              "size": rs["size"], "cursor": rs["cursor"], "added": rs["added"]},
                   "obs_size": self.eval_env.observation_size, "action_size": self.eval_env.action_size,
                   "learner_steps": self.system.learner_transitions,
                   POSITIONS_KEY: positions(self.metrics, self.evals)}
        return save_checkpoint(self.run_dir, self.system.learner_transitions, payload, self.cfg_dict,
                               keep=self.cfg.keep_checkpoints)

    def evaluate(self) -> dict:
        res = evaluate(self.learner.policy, self.eval_env, self.cfg.eval_episodes)
        row = {"learner_steps": self.system.learner_transitions, "env_steps": self.counters["env_steps"], **res}
        self.evals.write(row)
        self.metrics.write({"learner_steps": row["learner_steps"], "eval_fraction_tracked": res["fraction_tracked"],
                            "eval_mean_reward": res["mean_reward"]})
        return res

    def request_stop(self, *_signal_args) -> None:
        """Finish the current iteration, then evaluate, checkpoint and return (SIGINT/SIGTERM)."""
        self.stop_requested = True

    @contextlib.contextmanager
    def _stop_on_signals(self):
        """SIGINT/SIGTERM call `request_stop` while training (main thread only)."""
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {sig: signal.signal(sig, self.request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)

    def train(self) -> dict:
        """Train until `cfg.steps` env steps or a stop request; always ends on a checkpoint."""
        with self._stop_on_signals():
            return self._train()

    def _train(self) -> dict:
        from tqdm import tqdm
        cfg, c, sysm = self.cfg, self.counters, self.system
        bar = tqdm(total=cfg.steps, initial=min(c["env_steps"], cfg.steps), unit="step", desc="train-ll",
                   disable=not self.progress, dynamic_ncols=True)
        window = {"episodes": [], "losses": [], "env_steps": 0, "actor_s": 0.0, "t0": time.perf_counter(),
                  "lt0": sysm.learner_transitions, "pulls": 0}
        t_start = time.perf_counter() - c["wall_seconds"]
        if self.pretrain_nll is not None:
            self.metrics.write({"learner_steps": 0, "pretrain_nll": self.pretrain_nll})
        if self.continuing_from_policy:  # the curve starts with what the source policy scores
            self.evaluate()
        for row in self.distill_history:
            self.metrics.write({"learner_steps": 0, "distill_iteration": row["iteration"],
                                "distill_fraction_tracked": row["fraction_tracked"], "distill_loss": row["loss"]})
        while c["env_steps"] < cfg.steps and not self.stop_requested:
            out = sysm.iterate()
            c["env_steps"] = sysm.env_steps
            c["episodes"] += len(out["episodes"])
            window["episodes"] += out["episodes"]
            window["losses"] += out["losses"]
            window["env_steps"] += out["env_steps"]
            window["actor_s"] += out["actor_seconds"]
            window["pulls"] = out["actor_pulls"]
            bar.update(out["env_steps"])
            if c["env_steps"] - c["last_log"] >= cfg.log_every:
                self._log(window, bar)
                c["last_log"] = c["env_steps"]
            if c["env_steps"] - c["last_eval"] >= cfg.eval_every:
                res = self.evaluate()
                c["last_eval"] = c["env_steps"]
                bar.set_postfix(eval_tracked=f"{res['fraction_tracked']:.2f}", eval_r=f"{res['mean_reward']:.2f}")
            if c["env_steps"] - c["last_ckpt"] >= cfg.checkpoint_every:
                c["wall_seconds"] = time.perf_counter() - t_start
                c["last_ckpt"] = c["env_steps"]
                self.checkpoint()
        bar.close()
        res = self.evaluate()
        c["last_eval"] = c["last_ckpt"] = c["env_steps"]
        c["wall_seconds"] = time.perf_counter() - t_start
        self.checkpoint()
        return {"env_steps": c["env_steps"], "learner_steps": sysm.learner_transitions,
                "wall_seconds": c["wall_seconds"], "stopped_early": c["env_steps"] < cfg.steps, **res}

    def _log(self, w: dict, bar) -> None:
        now = time.perf_counter()
        eps, losses = w["episodes"], w["losses"]
        row = {"learner_steps": self.system.learner_transitions, "env_steps": self.counters["env_steps"],
               "episodes": self.counters["episodes"]}
        if eps:
            for k in eps[0]:
                row[k if k.startswith("energy_") else f"episode_{k}" if k in ("return", "length") else k] = \
                    float(np.mean([e[k] for e in eps]))
        if losses:
            for k in losses[0]:
                row[k] = float(np.mean([x[k] for x in losses]))
        dt = max(now - w["t0"], 1e-9)
        row["actor_env_steps_per_s"] = w["env_steps"] / max(w["actor_s"], 1e-9)  # per actor, while collecting
        row["env_steps_per_s"] = w["env_steps"] / dt  # all actors, wall clock
        row["learner_transitions_per_s"] = (self.system.learner_transitions - w["lt0"]) / dt
        row["replay_size"] = self.system.replay.size
        row["actor_param_pulls"] = w["pulls"]
        self.metrics.write(row)
        if "reward_mean" in row:
            bar.set_postfix_str(f"r={row['reward_mean']:.2f} tracked={row.get('fraction_tracked', 0):.2f} "
                                f"{row['env_steps_per_s']:.0f} env/s {row['learner_transitions_per_s']:.0f} lt/s")
        w.update(episodes=[], losses=[], env_steps=0, actor_s=0.0, t0=now, lt0=self.system.learner_transitions)

    def close(self) -> None:
        self.system.close()
        self.metrics.close()
        self.evals.close()


def load_policy(checkpoint_path: str | Path) -> tuple[GaussianPolicy, dict]:
    """Rebuild a skill's policy from a checkpoint alone (config JSON + weights)."""
    return policy_from_checkpoint(load_checkpoint(checkpoint_path), checkpoint_path)


def policy_from_checkpoint(data: dict, checkpoint_path: str | Path) -> tuple[GaussianPolicy, dict]:
    """The policy (frozen) and config of an already loaded checkpoint; errors name its file."""
    cfg = data["config"]
    policy = make_policy(cfg, int(data["obs_size"]), int(data["action_size"]))
    try:
        policy.load_state_dict(data["learner"]["policy"])
    except (RuntimeError, KeyError) as e:
        raise CheckpointError(f"{checkpoint_path}: policy weights do not match its config ({str(e)[:160]})") from None
    policy.requires_grad_(False)
    return policy, cfg
