"""A high-level actor: one task environment with its low-level controller and a copy of the
agent. It writes fixed-length unrolls of control steps (with the LSTM state at their start)
for the replay, and pulls parameters from a variable source at a fixed interval.

Step t of an unroll holds what the agent saw and did at control step t: its inputs (the
proprioceptive vector, the frame, the previous reward and action), whether it sampled a new
action there (`decision`), the action running, its log-probability under the acting policy
(on decisions), the permitted-action mask, the reward of the step and its discount. Slot T
holds the inputs after the last step, for the bootstrap. An episode that ends inside an
unroll is followed by padding (mask 0) holding its final observation.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from hvc_core.highlevel.agent import Agent, AgentConfig, Policy, agent_proprio
from hvc_core.highlevel.config import HLConfig, config_from_dict
from hvc_core.highlevel.controllers import STEER_RANGE, body_of, make_controller
from hvc_core.highlevel.play import episode_seed
from hvc_core.tasks import TaskEnv, make_task


def build_env(cfg: HLConfig, seed: int = 0):
    """The task env and the decision-level controller of a config (query uses fragments)."""
    task = make_task(cfg.task)
    env = TaskEnv(task, body=body_of(cfg.controller), start=cfg.start, seed=seed)
    env.reset(seed)
    name = "fragments" if cfg.controller == "query" else cfg.controller
    dec = make_controller(name, env, fragments=cfg.fragments or None)
    return env, dec


def fragment_keys_of(dec) -> np.ndarray:
    """Each fragment's key: its start and end pose features side by side (36 numbers)."""
    return np.array([np.r_[f["start_key"], f["end_key"]] for f in dec.fragments], np.float32)


def agent_config(cfg: HLConfig, env, dec) -> AgentConfig:
    obs = env.observation()
    proprio = len(agent_proprio(obs))
    kw = dict(controller=cfg.controller, proprio_size=proprio, vision=env.vision, lstm=cfg.lstm,
              value_hidden=tuple(cfg.value_hidden), encoder_channels=tuple(cfg.encoder_channels),
              query_k=cfg.query_k, query_temperature=cfg.query_temperature)
    if cfg.controller == "query":
        kw.update(num_actions=len(dec.fragments), key_size=fragment_keys_of(dec).shape[1])
    elif cfg.controller in ("fragments", "switching"):
        kw.update(num_actions=dec.num_actions)
    else:
        rng = STEER_RANGE if cfg.controller == "steerable" else 1.0
        kw.update(num_actions=dec.num_actions, action_low=-rng, action_high=rng)
    return AgentConfig(**kw)


def build_agent(cfg: HLConfig, env, dec, seed: int = 0) -> Agent:
    torch.manual_seed(seed)
    keys = fragment_keys_of(dec) if cfg.controller == "query" else None
    return Agent(agent_config(cfg, env, dec), keys)


class HLActor:
    def __init__(self, cfg_dict: dict, seed: int, source):
        torch.set_num_threads(1)
        self.cfg = cfg = config_from_dict(cfg_dict)
        self.env, self.dec = build_env(cfg, seed)
        self.agent = build_agent(cfg, self.env, self.dec, seed)
        self.agent.requires_grad_(False)
        self.policy = Policy(self.agent, seed)
        self.source, self.version, self.pulls = source, -1, 0
        self.seed, self.episodes_started = seed, 0
        self.trajectories = 0
        self._steps = self._control_steps()
        self._carry = None  # the first record of the next unroll

    def pull(self) -> None:
        version, params = self.source.get(self.version)
        if params is not None:
            self.agent.load_state_dict(params)
            self.version = version
            self.pulls += 1

    def close(self) -> None:
        self.env.close()

    # --- control steps ----------------------------------------------------------------------
    def _control_steps(self):
        """Records of control steps, episode after episode; after an episode's last step a
        record with `final` set holds the inputs of its final observation."""
        cfg, dec, pol = self.cfg, self.dec, self.policy
        while True:
            obs = dec.reset(episode_seed(self.seed, self.episodes_started))
            self.episodes_started += 1
            pol.reset()
            episode = {"return": 0.0, "length": 0, "decisions": 0, "actions": set()}
            queue, act, need = [], None, True
            while True:
                inputs = self._inputs(obs)
                h, c = pol.observe(obs)
                mask = dec.action_mask() if dec.discrete else None
                new = need
                if new:
                    act = pol.act(mask)
                    d = dec.step(act["action"])
                    queue = list(zip(d.observations, d.rewards, d.decision_next,
                                     [False] * (d.steps - 1) + [d.terminated], [False] * (d.steps - 1) + [d.truncated]))
                    episode["decisions"] += 1
                    if cfg.controller in ("fragments", "query", "switching"):
                        episode["actions"].add(int(act["action"]))
                nxt, r, flag, term, trunc = queue.pop(0)
                rec = {**inputs, "h": h[0, 0].numpy(), "c": c[0, 0].numpy(), "decision": new,
                       "action": act["action"], "log_mu": act["log_prob"] if new else 0.0,
                       "mask": mask, "reward": r, "discount": 0.0 if term else cfg.gamma, "final": False}
                if cfg.controller == "query":
                    rec["query"], rec["key"] = act["query"], act["selected_key"]
                pol.record(r, act["prev_action"] if new else None)
                episode["return"] += r
                episode["length"] += 1
                need = flag
                if term or trunc:
                    rec["episode"] = {"return": episode["return"], "length": episode["length"],
                                      "decisions": episode["decisions"], "distinct_actions": len(episode["actions"]),
                                      "measure": self.env.measure(), "fell": bool(term)}
                    yield rec
                    yield {**self._inputs(nxt), "final": True}
                    break
                yield rec
                obs = nxt

    def _inputs(self, obs: dict) -> dict:
        pol = self.policy
        out = {"proprio": agent_proprio(obs), "prev_reward": pol.prev_reward, "prev_action": pol.prev_action.copy()}
        if self.agent.encoder is not None:
            out["frame"] = obs["egocentric"]
        return out

    # --- unrolls ----------------------------------------------------------------------------
    def _unroll(self) -> tuple[dict, list]:
        T = self.cfg.unroll
        recs, episodes = [], []
        first = self._carry if self._carry is not None else next(self._steps)
        while first.get("final"):
            first = next(self._steps)
        recs.append(first)
        self._carry = None
        while len(recs) < T + 1:
            r = next(self._steps)
            if r.get("final"):
                recs.append(r)
                break
            recs.append(r)
        if not recs[-1].get("final") and len(recs) == T + 1:
            self._carry = recs[-1]  # it starts the next unroll
        steps = [r for r in recs if not r.get("final")][:T]
        episodes = [s["episode"] for s in steps if "episode" in s]
        boot = recs[len(steps)] if len(steps) < len(recs) else recs[-1]
        return self._pack(steps, boot), episodes

    def _pack(self, steps: list, boot: dict) -> dict:
        T, n = self.cfg.unroll, len(steps)
        slots = steps + [boot] * (T + 1 - n)  # inputs of T+1 slots; padding repeats the final inputs
        out = {"proprio": np.stack([s["proprio"] for s in slots]).astype(np.float32),
               "prev_reward": np.array([s["prev_reward"] for s in slots], np.float32),
               "prev_action": np.stack([s["prev_action"] for s in slots]).astype(np.float32),
               "h0": steps[0]["h"].astype(np.float32), "c0": steps[0]["c"].astype(np.float32)}
        if "frame" in steps[0]:
            out["frame"] = np.stack([s["frame"] for s in slots]).astype(np.uint8)
        pad = T - n
        out["mask"] = np.r_[np.ones(n), np.zeros(pad)].astype(np.float32)
        out["decision"] = np.r_[[float(s["decision"]) for s in steps], np.zeros(pad)].astype(np.float32)
        out["reward"] = np.r_[[s["reward"] for s in steps], np.zeros(pad)].astype(np.float32)
        out["discount"] = np.r_[[s["discount"] for s in steps], np.zeros(pad)].astype(np.float32)
        out["log_mu"] = np.r_[[s["log_mu"] for s in steps], np.zeros(pad)].astype(np.float32)
        a0 = np.asarray(steps[0]["action"])
        acts = [np.asarray(s["action"]) for s in steps] + [np.zeros_like(a0)] * pad
        out["action"] = np.stack(acts).astype(np.float32 if a0.dtype.kind == "f" else np.int64)
        if steps[0]["mask"] is not None:
            m = [s["mask"] for s in steps] + [np.ones_like(steps[0]["mask"])] * pad
            out["action_mask"] = np.stack(m).astype(np.float32)
        if "query" in steps[0]:
            out["query"] = np.stack([s["query"] for s in steps] + [np.zeros_like(steps[0]["query"])] * pad).astype(np.float32)
            out["key"] = np.stack([s["key"] for s in steps] + [np.zeros_like(steps[0]["key"])] * pad).astype(np.float32)
        return out

    def collect(self, n: int) -> dict:
        """n unrolls, with the episodes that finished in them."""
        t0 = time.perf_counter()
        trajs, episodes, steps = [], [], 0
        for _ in range(n):
            if self.trajectories % self.cfg.pull_every == 0:
                self.pull()
            u, eps = self._unroll()
            trajs.append(u)
            episodes += eps
            steps += int(u["mask"].sum())
            self.trajectories += 1
        return {"trajectories": trajs, "episodes": episodes, "env_steps": steps,
                "seconds": time.perf_counter() - t0, "version": self.version, "pulls": self.pulls}
