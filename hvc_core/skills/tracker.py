"""`hvc train-ll`: the training loop of a single-clip tracking skill (and of the controller
varieties that share its learner): pre-training or distillation, actor–learner RL, metrics,
evaluation, checkpoints and resume."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from hvc_core.io import write_json_atomic
from hvc_core.runs.checkpoint import (CheckpointError, latest_checkpoint, load_checkpoint, read_counters,
                                     remove_partial_writes,
                                     resolve_checkpoint, save_checkpoint)
from hvc_core.runs.metrics import POSITIONS_KEY, MetricsWriter, positions, resume_point
from hvc_core.skills.build import (SkillConfig, _PolicyFactory, config_differences, config_from_dict, config_to_dict,
                                   load_policy, make_env)
from hvc_core.skills.distill import ExpertMixture, dagger, expert_paths
from hvc_core.skills.evaluation import evaluate
from hvc_core.skills.learner import TrackingLearner
from hvc_core.training.stopping import StopOnSignals
from hvc_core.training.system import ActorLearnerSystem

# Keys that may differ on --resume: budget and resources, not the experiment.
RESUMABLE_CHANGES = {"steps", "system.actors", "eval_every", "checkpoint_every", "log_every", "eval_episodes"}
# Keys that must agree with an --init-from source: the task and the network shapes.
INIT_FROM_MUST_MATCH = ("controller", "clip", "library", "held_out_every", "tracking.",
                        "learner.hidden", "learner.sigma")


def observation_stats(env, ref_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread for input normalisation: reference-state statistics, with the spread
    floored at each group's typical scale in motion (reference states of a near-static clip
    vary far less than the states a policy visits)."""
    floor = np.full(env.observation_size, 0.3, np.float32)  # time and controller inputs
    floor[: env.sim.proprio_size] = env.sim.proprio_scale()
    return ref_obs.mean(0), np.maximum(ref_obs.std(0), floor)


# --- the training loop ---------------------------------------------------------------------
class SkillTrainer(StopOnSignals):
    """`hvc train-ll`: pre-train, then actor–learner RL with metrics, evaluation and
    checkpoints in a run folder; resumable."""

    def __init__(self, cfg: SkillConfig, run_dir: str | Path, resume: bool = False, serial: bool = False,
                 ray_address: str | None = None, progress: bool = True):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        if cfg.distill.experts and cfg.controller != "switching":
            raise ValueError(f"distill.experts is for the switching controller, not {cfg.controller!r}")
        self.cfg_dict = config_to_dict(cfg)
        self.progress = progress
        existing = latest_checkpoint(self.run_dir, replay=True) if resume else None
        if resume:
            remove_partial_writes(self.run_dir)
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
