"""`hvc train-hl`: the high-level agent trained on the actor–learner system (SPEC §8).

Actors (`HLActor`, in process with `serial`, else Ray actors on a local Ray or a cluster)
write unrolls into a trajectory replay; the learner samples batches of unrolls and updates
(`updates_per_trajectory` per unroll written); actors pull parameters every `pull_every`
unrolls. Metrics (JSONL + TensorBoard) against learner steps (transitions processed =
updates × batch × unroll, the paper's x-axis) and env steps: episode return, length, the
task's measure, entropy, value loss, decisions per episode, distinct actions (fragments)
used, throughput. Checkpoints hold agent, target, optimiser, counters and the replay, so
`--resume` continues exactly; `--init-from` starts a new run from another run's agent.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from hvc_core.highlevel.actor import HLActor, build_agent, build_env
from hvc_core.highlevel.config import HLConfig, config_differences, config_from_dict, config_to_dict
from hvc_core.highlevel.learner import HLLearner
from hvc_core.io import file_sha256, write_json_atomic
from hvc_core.rl.replay import TrajectoryReplay
from hvc_core.runs.checkpoint import (CheckpointError, latest_checkpoint, load_checkpoint, read_counters,
                                      remove_partial_writes,
                                      resolve_checkpoint, save_checkpoint)
from hvc_core.runs.metrics import POSITIONS_KEY, MetricsWriter, positions, resume_point
from hvc_core.training.stopping import StopOnSignals

KIND = "highlevel"


def serial_pool(cfg_dict: dict, n: int, seed: int):
    """`n` high-level actors in this process, taking turns (tests, debugging, sweeps' workers)."""
    from hvc_core.training.system import SerialPool
    return SerialPool(n, lambda i, source: HLActor(cfg_dict, seed * 1000 + i + 1, source))


def ray_pool(cfg_dict: dict, n: int, seed: int, address: str | None):
    """`n` high-level actors as Ray actors (seeded as `serial_pool`'s), on a local Ray or a cluster."""
    from hvc_core.training.system import RayPool
    return RayPool(n, lambda i: (cfg_dict, seed * 1000 + i + 1), {}, address, actor_cls=HLActor)


def hl_config_of(data: dict, path) -> HLConfig:
    """The run config inside a loaded checkpoint, which must be a high-level one."""
    cfg = dict(data["config"])
    if cfg.pop("kind", None) != KIND:
        raise CheckpointError(f"{path}: not a high-level agent's checkpoint (a low-level skill?)")
    try:
        return config_from_dict(cfg)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable high-level config ({e})") from None


def export_agent(run_or_checkpoint: str | Path, out: str | Path) -> Path:
    """Copy a run's latest checkpoint without its replay to `out` (atomically), and its
    metrics log beside it (`<out stem>.metrics.jsonl`)."""
    import shutil
    from hvc_core.io import atomic_path
    src = resolve_checkpoint(run_or_checkpoint)
    data = torch.load(src, map_location="cpu", weights_only=True)
    hl_config_of(load_checkpoint(src), src)
    data.pop("replay", None)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        torch.save(data, tmp)
    metrics = src.parent.parent / "metrics.jsonl"
    if metrics.is_file():
        with atomic_path(out.with_suffix(".metrics.jsonl")) as tmp:
            shutil.copyfile(metrics, tmp)
    return out


def replay_spec(sample: dict) -> dict:
    return {k: (np.asarray(v).shape, np.asarray(v).dtype) for k, v in sample.items()}


def with_library(cfg: HLConfig) -> HLConfig:
    """The config as a run saves it: for the fragment heads the library's path (the default
    named) and sha256 filled in."""
    if cfg.controller not in ("fragments", "query"):
        return cfg
    from hvc_core.highlevel.controllers import DEFAULT_FRAGMENTS, resolve_data_path
    frag = resolve_data_path(cfg.fragments or DEFAULT_FRAGMENTS)
    if not frag.is_file():
        raise FileNotFoundError(f"--fragments {cfg.fragments}: no such fragment library")
    return HLConfig(**{**config_to_dict(cfg), "value_hidden": tuple(cfg.value_hidden),
                       "encoder_channels": tuple(cfg.encoder_channels),
                       "fragments": cfg.fragments or str(DEFAULT_FRAGMENTS.relative_to(DEFAULT_FRAGMENTS.parents[2])),
                       "fragments_sha256": file_sha256(frag)})


def saved_config(cfg: HLConfig) -> dict:
    """What a run with this config writes as its `config.json`."""
    return {"kind": KIND, **config_to_dict(with_library(cfg))}


class HLTrainer(StopOnSignals):
    def __init__(self, cfg: HLConfig, run_dir: str | Path, resume: bool = False, serial: bool = False,
                 ray_address: str | None = None, progress: bool = True):
        self.run_dir, self.progress = Path(run_dir), progress
        cfg = with_library(cfg)
        existing = latest_checkpoint(self.run_dir, replay=True) if resume else None
        if resume:
            remove_partial_writes(self.run_dir)
        ck_dir = self.run_dir / "checkpoints"
        if not resume and ck_dir.exists() and any(ck_dir.iterdir()):
            raise CheckpointError(f"{self.run_dir}: run already has checkpoints (use --resume to continue it)")
        if existing is not None:
            saved = hl_config_of(existing[1], existing[0])
            diffs = config_differences(saved, cfg)
            if diffs:
                raise CheckpointError(f"{existing[0]}: config differs from the checkpoint's in {diffs}; "
                                      "resume with the same config")
            cfg = HLConfig(**{**config_to_dict(saved), "steps": cfg.steps, "actors": cfg.actors,
                              "value_hidden": tuple(saved.value_hidden), "encoder_channels": tuple(saved.encoder_channels)})
        init = self._init_source(cfg) if cfg.init_from and existing is None else None
        self.cfg, self.cfg_dict = cfg, config_to_dict(cfg)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.run_dir / "config.json", {"kind": KIND, **self.cfg_dict})
        torch.set_num_threads(1)
        env, dec = build_env(cfg, cfg.seed)
        self.agent = build_agent(cfg, env, dec, cfg.seed)
        env.close()
        self.learner = HLLearner(self.agent, cfg)
        self.counters = {"env_steps": 0, "episodes": 0, "updates": 0, "learner_steps": 0, "last_log": 0,
                         "last_ckpt": 0, "wall_seconds": 0.0}
        replay_state = None
        if existing is not None:
            data = existing[1]
            self.learner.load_state(data["learner"])
            self.counters.update(read_counters(data["counters"]))
            replay_state = data.get("replay")
        elif init is not None:  # a run continued from another's agent (e.g. a shipped one): its
            # agent, target and optimiser, and its counters so that the curves carry on; no replay
            self.learner.load_state(init["learner"], optimizer=True)
            self.learner.updates = 0  # the critic warm-up counts from here
            src = read_counters(init["counters"])
            for k in ("env_steps", "episodes", "updates", "learner_steps", "wall_seconds"):
                self.counters[k] = src.get(k, self.counters[k])
            self.counters["last_log"] = self.counters["last_ckpt"] = self.counters["env_steps"]
        n_actors = max(1, cfg.actors)
        self.pool = serial_pool(self.cfg_dict, n_actors, cfg.seed + self.counters["env_steps"]) if serial else \
            ray_pool(self.cfg_dict, n_actors, cfg.seed + self.counters["env_steps"], ray_address)
        self.version = 0
        self.pool.publish(self.version, self._params())
        self.replay = None
        self._replay_state = replay_state
        at = existing[1] if existing is not None else None
        self.metrics = MetricsWriter(self.run_dir, resume_at=resume_point(at, "metrics"))
        self.stop_requested = False
        self._update_credit = 0.0

    def _init_source(self, cfg: HLConfig) -> dict:
        path = resolve_checkpoint(cfg.init_from)
        data = load_checkpoint(path)
        src = hl_config_of(data, path)
        must = ("task", "controller", "fragments_sha256", "lstm", "value_hidden", "encoder_channels", "start")
        diffs = [k for k in must if config_to_dict(src)[k] != config_to_dict(cfg)[k]]
        if diffs:
            raise CheckpointError(f"{cfg.init_from}: its agent was trained for another task/controller/network "
                                  f"(differs in {diffs})")
        return data

    def _params(self) -> dict:
        return {k: v.detach().clone() for k, v in self.agent.state_dict().items()}

    # --- the loop -----------------------------------------------------------------------------
    def _insert(self, trajs: list) -> None:
        if self.replay is None:
            self.replay = TrajectoryReplay(self.cfg.replay_capacity, replay_spec(trajs[0]), self.cfg.seed)
            if self._replay_state is not None:
                st = self._replay_state
                self.replay.load_state({"data": {k: v.numpy() for k, v in st["data"].items()},
                                        **{k: int(st[k]) for k in ("size", "cursor", "added")}})
        self.replay.add_many(trajs)

    def _train(self) -> dict:
        from tqdm import tqdm
        cfg, c = self.cfg, self.counters
        bar = tqdm(total=cfg.steps, initial=min(c["env_steps"], cfg.steps), unit="step", desc="train-hl",
                   disable=not self.progress, dynamic_ncols=True)
        w = {"episodes": [], "losses": [], "env_steps": 0, "actor_s": 0.0, "t0": time.perf_counter(),
             "l0": c["learner_steps"]}
        t_start = time.perf_counter() - c["wall_seconds"]
        while c["env_steps"] < cfg.steps and not self.stop_requested:
            for out in self.pool.gather(cfg.trajectories_per_call):
                self._insert(out["trajectories"])
                c["env_steps"] += out["env_steps"]
                c["episodes"] += len(out["episodes"])
                w["episodes"] += out["episodes"]
                w["env_steps"] += out["env_steps"]
                w["actor_s"] += out["seconds"]
                bar.update(out["env_steps"])
                if self.replay.size >= cfg.min_replay:
                    self._update_credit += cfg.updates_per_trajectory * len(out["trajectories"])
            while self._update_credit >= 1.0:
                self._update_credit -= 1.0
                w["losses"].append(self.learner.update(self.replay.sample(cfg.batch_size)))
                c["updates"] += 1
                c["learner_steps"] += cfg.batch_size * cfg.unroll
                if c["updates"] % 10 == 0:
                    self.version += 1
                    self.pool.publish(self.version, self._params())
            if c["env_steps"] - c["last_log"] >= cfg.log_every:
                c["wall_seconds"] = time.perf_counter() - t_start
                self._log(w, bar)
                c["last_log"] = c["env_steps"]
            if c["env_steps"] - c["last_ckpt"] >= cfg.checkpoint_every:
                c["wall_seconds"] = time.perf_counter() - t_start
                c["last_ckpt"] = c["env_steps"]
                self.checkpoint()
        bar.close()
        c["wall_seconds"] = time.perf_counter() - t_start
        if w["episodes"] or w["losses"]:
            self._log(w, bar)
        c["last_ckpt"] = c["env_steps"]
        path = self.checkpoint()
        return {"env_steps": c["env_steps"], "learner_steps": c["learner_steps"], "updates": c["updates"],
                "episodes": c["episodes"], "wall_seconds": c["wall_seconds"], "checkpoint": str(path),
                "stopped_early": c["env_steps"] < cfg.steps}

    def _log(self, w: dict, bar) -> None:
        c, now = self.counters, time.perf_counter()
        row = {"learner_steps": c["learner_steps"], "env_steps": c["env_steps"], "episodes": c["episodes"],
               "updates": c["updates"], "wall_seconds": c["wall_seconds"]}  # training time so far, resumes included
        eps = w["episodes"]
        if eps:
            row["episode_return"] = float(np.mean([e["return"] for e in eps]))
            row["episode_length"] = float(np.mean([e["length"] for e in eps]))
            row["task_measure"] = float(np.mean([e["measure"] for e in eps]))
            row["decisions_per_episode"] = float(np.mean([e["decisions"] for e in eps]))
            row["distinct_actions_per_episode"] = float(np.mean([e["distinct_actions"] for e in eps]))
            row["fell_fraction"] = float(np.mean([e["fell"] for e in eps]))
        for k in (w["losses"][0] if w["losses"] else {}):
            row[k] = float(np.mean([x[k] for x in w["losses"]]))
        dt = max(now - w["t0"], 1e-9)
        row["actor_env_steps_per_s"] = w["env_steps"] / max(w["actor_s"], 1e-9)
        row["env_steps_per_s"] = w["env_steps"] / dt
        row["learner_transitions_per_s"] = (c["learner_steps"] - w["l0"]) / dt
        row["replay_size"] = self.replay.size if self.replay is not None else 0
        self.metrics.write(row)
        if "episode_return" in row:
            bar.set_postfix_str(f"R={row['episode_return']:.2f} len={row['episode_length']:.0f} "
                                f"{row['env_steps_per_s']:.0f} env/s {row['learner_transitions_per_s']:.0f} lt/s")
        w.update(episodes=[], losses=[], env_steps=0, actor_s=0.0, t0=now, l0=c["learner_steps"])

    def checkpoint(self, with_replay: bool = True) -> Path:
        payload = {"learner": self.learner.state(), "counters": dict(self.counters),
                   "learner_steps": self.counters["learner_steps"], "agent_config": self._agent_cfg(),
                   POSITIONS_KEY: positions(self.metrics)}
        if with_replay and self.replay is not None:
            rs = self.replay.state()
            payload["replay"] = {"data": {k: torch.from_numpy(v) for k, v in rs["data"].items()},
                                 "size": rs["size"], "cursor": rs["cursor"], "added": rs["added"]}
        return save_checkpoint(self.run_dir, self.counters["env_steps"], payload, {"kind": KIND, **self.cfg_dict},
                               keep=self.cfg.keep_checkpoints)

    def export(self, path: str | Path) -> Path:
        """The agent without its replay (policy, critic, target, optimiser, counters): what
        ships in hvc_core/data/agents/ and what `--init-from` continues from."""
        return export_agent(self.run_dir, path)

    def _agent_cfg(self) -> dict:
        import dataclasses
        import json
        return json.loads(json.dumps(dataclasses.asdict(self.agent.cfg)))

    def close(self) -> None:
        self.pool.close()
        self.metrics.close()
