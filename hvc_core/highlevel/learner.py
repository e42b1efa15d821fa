"""The high-level learner: one update on a batch of unrolls, by the controller's head.

The agent runs over the T+1 slots of each unroll from the LSTM state the actor recorded at
its start (the image encoder inside, so the RL loss trains it). Then:
- categorical heads: `vtrace_loss`;
- Gaussian heads: Q by Retrace towards the target networks' values (the running action's
  Q where no decision follows, a sample of the target policy where one does), the policy by
  SVG(0) through a frozen copy of Q;
- the query head: `query_losses` (one-decision returns bootstrapped from the target V).
One Adam over all parameters; target networks refreshed every `target_period` updates.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch.func import functional_call

from hvc_core.highlevel.agent import Agent, gaussian_entropy, gaussian_log_prob
from hvc_core.highlevel.config import HLConfig
from hvc_core.highlevel.losses import query_losses, retrace_critic_loss, svg0_loss, vtrace_loss


def time_major(batch: dict) -> dict:
    """(B, T, …) replay arrays → (T, B, …) tensors."""
    out = {}
    for k, v in batch.items():
        t = torch.as_tensor(np.asarray(v))
        out[k] = t if k in ("h0", "c0") else t.transpose(0, 1)
    return out


class HLLearner:
    def __init__(self, agent: Agent, cfg: HLConfig):
        self.agent, self.cfg = agent, cfg
        self.target = copy.deepcopy(agent).requires_grad_(False)
        self.opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr)
        self.updates = 0
        self.gen = torch.Generator().manual_seed(cfg.seed + 17)

    def _core(self, agent: Agent, b: dict) -> torch.Tensor:
        state = (b["h0"].unsqueeze(0), b["c0"].unsqueeze(0))
        out, _ = agent.unroll(b["proprio"], b.get("frame"), b["prev_reward"], b["prev_action"], state)
        return out  # (T+1, B, H)

    def _frozen_q(self, h, a):
        params = {k: v.detach() for k, v in self.agent.q.named_parameters()}
        return functional_call(self.agent.q, params, (torch.cat([h, a], dim=-1),)).squeeze(-1)

    def update(self, batch: dict) -> dict:
        cfg, ag = self.cfg, self.agent
        b = time_major(batch)
        T = b["reward"].shape[0]
        out = self._core(ag, b)
        head = ag.cfg.head
        if head == "categorical":
            logits = ag.masked_logits(out[:T], b.get("action_mask"))
            if self.updates < cfg.critic_warmup:  # warm-up: only the value learns
                logits = logits.detach()
            values = ag.v(out)
            loss, info = vtrace_loss(logits, b["action"], b["log_mu"], values[:T], values[T], b["reward"],
                                     b["discount"], b["decision"], b["mask"], cfg.entropy_cost, cfg.baseline_cost)
        else:
            with torch.no_grad():
                out_t = self._core(self.target, b)
            if head == "gaussian":
                loss, info = self._gaussian_losses(out, out_t, b, T)
            else:
                loss, info = self._query_losses(out, out_t, b, T)
        self.opt.zero_grad()
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(ag.parameters(), 40.0)
        self.opt.step()
        self.updates += 1
        if self.updates % cfg.target_period == 0:
            self.target.load_state_dict(ag.state_dict())
        info.update(loss=float(loss.detach()), grad_norm=float(grad_norm))
        return info

    def sampled_action(self, mu, sigma) -> torch.Tensor:
        """μ + σε, reparameterised, clamped to the controller's range as the actor clamps it:
        Q is only ever trained on actions inside the range, so the SVG(0) gradient must not
        follow Q's extrapolation beyond it (a sample past the bound contributes none, and μ
        is not pulled onto the bound of its tanh)."""
        eps = torch.randn(mu.shape, generator=self.gen)
        return (mu + sigma * eps).clamp(self.agent.cfg.action_low, self.agent.cfg.action_high)

    def _gaussian_losses(self, out, out_t, b, T):
        cfg, ag, tg = self.cfg, self.agent, self.target
        a = b["action"].float()
        mu, sigma = ag.gaussian(out[:T])
        log_pi = gaussian_log_prob(a, mu, sigma).detach()
        q_taken = ag.q_value(out[:T], a)
        with torch.no_grad():
            q_t_taken = tg.q_value(out_t[:T], a)
            mu_t, sig_t = tg.gaussian(out_t[1:])
            a_next = self.sampled_action(mu_t, sig_t)
            q_sample = tg.q_value(out_t[1:], a_next)
            q_running = tg.q_value(out_t[1:], a)
            dec_next = torch.cat([b["decision"][1:], torch.ones_like(b["decision"][:1])]) > 0
            v_next = torch.where(dec_next, q_sample, q_running)
        critic, info = retrace_critic_loss(q_taken, q_t_taken, v_next, log_pi, b["log_mu"], b["reward"], b["discount"],
                                           b["decision"], b["mask"], cfg.retrace_lambda)
        q_s = self._frozen_q(out[:T].detach(), self.sampled_action(mu, sigma))
        actor, ainfo = svg0_loss(q_s, gaussian_entropy(sigma), b["decision"], b["mask"], cfg.entropy_cost)
        info.update(ainfo, entropy=float((gaussian_entropy(sigma).detach() * b["decision"]).sum()
                                         / b["decision"].sum().clamp(min=1)))
        if self.updates < cfg.critic_warmup:
            return critic, info
        return critic + actor, info

    def _query_losses(self, out, out_t, b, T):
        cfg, ag, tg = self.cfg, self.agent, self.target
        mu, sigma = ag.gaussian(out[:T])
        h = out[:T]
        q_query = ag.q_value(h, b["query"])
        q_sel = ag.q_value(h, b["key"])
        v = ag.v(h)
        with torch.no_grad():
            v_boot = tg.v(out_t)
        eps = torch.randn(mu.shape, generator=self.gen)
        q_actor = self._frozen_q(h.detach(), mu + sigma * eps)
        if self.updates < cfg.critic_warmup:
            q_actor = q_actor.detach() * 0.0
        loss, info = query_losses(q_query, q_sel, v, v_boot, q_actor, b["reward"], b["discount"], b["decision"],
                                  b["mask"], cfg.baseline_cost, gaussian_entropy(sigma), cfg.entropy_cost)
        info["entropy"] = float((gaussian_entropy(sigma).detach() * b["decision"]).sum() / b["decision"].sum().clamp(min=1))
        return loss, info

    def state(self) -> dict:
        return {"agent": self.agent.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.opt.state_dict(), "updates": self.updates}

    def load_state(self, st: dict, optimizer: bool = True) -> None:
        self.agent.load_state_dict(st["agent"])
        self.target.load_state_dict(st.get("target", st["agent"]))
        if optimizer and "optimizer" in st:
            self.opt.load_state_dict(st["optimizer"])
        self.updates = int(st.get("updates", 0))
