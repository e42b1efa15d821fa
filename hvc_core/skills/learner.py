"""The low-level learner (SPEC §4), readable top to bottom.

Critic: Q by TD towards importance-weighted Retrace targets computed with the target
networks (c_t = λ·min(1, π_target/μ)). Actor: SVG(0) — the reparameterised gradient of the
online Q — with the KL term of eq. 3 towards the target policy, η fixed. Fixed Gaussian
σ = 0.1. Target networks refresh every `target_period` learner steps. Adam for both.
Supervised pre-training maximises log π(q*_{t+1} | s*_t, t) on the reference.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from hvc_core.rl.losses import gaussian_log_prob, svg0_actor_loss
from hvc_core.rl.returns import retrace_targets, truncated_traces
from hvc_core.rl.target import TargetNetwork
from hvc_core.skills.networks import GaussianPolicy, QNetwork


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    hidden: tuple[int, ...] = (512, 256)
    sigma: float = 0.1
    gamma: float = 0.95
    retrace_lambda: float = 0.95
    eta: float = 0.1  # KL weight of eq. 3
    lr_actor: float = 1e-4
    lr_critic: float = 3e-4
    batch_size: int = 32
    unroll: int = 10
    target_period: int = 500
    pretrain_steps: int = 1000
    pretrain_episodes: int = 40  # noisy open-loop rollouts added to the reference states
    pretrain_lr: float = 1e-3
    critic_warmup: int = 0  # learner updates that train only Q (a pre-trained actor waits for its critic)


class TrackingLearner:
    """Holds the networks and optimizers; `update(batch)` is one learner step."""

    def __init__(self, obs_size: int, action_size: int, cfg: LearnerConfig, obs_mean=None, obs_std=None,
                 seed: int = 0):
        torch.manual_seed(seed)
        self.cfg = cfg
        self.policy = GaussianPolicy(obs_size, action_size, cfg.hidden, cfg.sigma)
        self.q = QNetwork(obs_size, action_size, cfg.hidden)
        if obs_mean is not None:
            self.policy.norm.set(obs_mean, obs_std)
            self.q.norm.set(obs_mean, obs_std)
        self.target_policy = TargetNetwork(self.policy, cfg.target_period)
        self.target_q = TargetNetwork(self.q, cfg.target_period)
        self.opt_actor = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam(self.q.parameters(), lr=cfg.lr_critic)
        self.steps = 0  # learner updates
        self.actor_from = cfg.critic_warmup  # the actor moves from this learner update on

    # --- supervised pre-training ----------------------------------------------------------
    def pretrain(self, ref_obs: np.ndarray, ref_next_action: np.ndarray, steps: int | None = None,
                 batch_size: int | None = None) -> float:
        """Maximise log π(a* | s*) where a* is the next reference pose as a normalised action
        (or any other labelled action, e.g. an expert's); full batch unless `batch_size`."""
        steps = self.cfg.pretrain_steps if steps is None else steps
        obs = torch.as_tensor(ref_obs, dtype=torch.float32)
        target = torch.as_tensor(ref_next_action, dtype=torch.float32).clamp(-0.999, 0.999)
        opt = torch.optim.Adam(self.policy.parameters(), lr=self.cfg.pretrain_lr)
        gen = torch.Generator().manual_seed(self.steps)
        nll = torch.tensor(0.0)
        for _ in range(steps):
            idx = slice(None) if batch_size is None else torch.randint(len(obs), (batch_size,), generator=gen)
            nll = -gaussian_log_prob(target[idx], self.policy(obs[idx]), self.cfg.sigma).mean()
            opt.zero_grad()
            nll.backward()
            opt.step()
        self.target_policy.target.load_state_dict(self.policy.state_dict())
        return nll.item()

    # --- one RL update --------------------------------------------------------------------
    def update(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        cfg = self.cfg
        obs = torch.as_tensor(batch["obs"])  # (B, T+1, O)
        act = torch.as_tensor(batch["action"])  # (B, T, A)
        rew = torch.as_tensor(batch["reward"]).T  # time-major (T, B)
        disc = torch.as_tensor(batch["discount"]).T
        mask = torch.as_tensor(batch["mask"]).T
        log_mu = torch.as_tensor(batch["log_mu"]).T
        obs_t = obs[:, :-1]

        with torch.no_grad():
            tgt_mean = self.target_policy(obs)  # (B, T+1, A)
            next_a = tgt_mean[:, 1:] + cfg.sigma * torch.randn_like(tgt_mean[:, 1:])
            v_next = self.target_q(obs[:, 1:], next_a).T  # one-sample E_π Q(x_{t+1}, ·)
            q_taken = self.target_q(obs_t, act).T
            log_pi = gaussian_log_prob(act, tgt_mean[:, :-1], cfg.sigma).T
            c = truncated_traces(log_pi, log_mu, cfg.retrace_lambda) * mask
            target = retrace_targets(rew * mask, disc * mask, q_taken, v_next, c)

        q = self.q(obs_t, act).T
        n_valid = mask.sum().clamp(min=1.0)
        critic_loss = (((q - target) ** 2) * mask).sum() / n_valid
        self.opt_critic.zero_grad()
        critic_loss.backward()
        self.opt_critic.step()

        info = {"critic_loss": critic_loss.item(), "q_mean": q.mean().item(),
                "target_mean": target.mean().item(), "trace_mean": c.mean().item(), "actor_loss": 0.0, "kl": 0.0}
        if self.steps >= self.actor_from:
            mean = self.policy(obs_t)
            flat_mask = mask.T.reshape(-1)
            valid = flat_mask > 0
            actor_loss, kl_info = svg0_actor_loss(self.q, obs_t.reshape(-1, obs.shape[-1])[valid],
                                                  mean.reshape(-1, mean.shape[-1])[valid],
                                                  tgt_mean[:, :-1].reshape(-1, mean.shape[-1])[valid],
                                                  cfg.sigma, cfg.eta)
            self.opt_actor.zero_grad()
            actor_loss.backward()
            self.opt_actor.step()
            self.q.zero_grad(set_to_none=True)  # the actor loss left gradients on Q; never applied
            info.update(actor_loss=actor_loss.item(), kl=kl_info["kl"])
        self.steps += 1
        self.target_policy.step()
        self.target_q.step()
        return info

    @property
    def warming_up(self) -> bool:
        """True while only the critic learns (the first `critic_warmup` updates of a run)."""
        return self.steps < self.actor_from

    # --- continuing from a policy alone -------------------------------------------------
    def start_from_policy(self, policy_state: dict, q_state: dict | None = None) -> None:
        """Actor and target actor from a trained policy; the critic from its trained critic
        when there is one, else fresh (on the policy's observation normalisation)."""
        self.policy.load_state_dict(policy_state)
        self.target_policy.target.load_state_dict(self.policy.state_dict())
        if q_state is not None:
            self.q.load_state_dict(q_state)
        else:
            self.q.norm.load_state_dict(self.policy.norm.state_dict())
        self.target_q.target.load_state_dict(self.q.state_dict())

    def set_steps(self, steps: int) -> None:
        """Carry a learner-step count on (the x-axis); the critic warm-up starts here."""
        self.steps = self.target_policy.steps = self.target_q.steps = int(steps)
        self.actor_from = self.steps + self.cfg.critic_warmup

    # --- state ------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"policy": self.policy.state_dict(), "q": self.q.state_dict(),
                "target_policy": self.target_policy.target.state_dict(), "target_q": self.target_q.target.state_dict(),
                "opt_actor": self.opt_actor.state_dict(), "opt_critic": self.opt_critic.state_dict(),
                "steps": self.steps, "target_steps": self.target_q.steps, "actor_from": self.actor_from}

    def load_state(self, st: dict) -> None:
        self.policy.load_state_dict(st["policy"])
        self.q.load_state_dict(st["q"])
        self.target_policy.target.load_state_dict(st["target_policy"])
        self.target_q.target.load_state_dict(st["target_q"])
        self.opt_actor.load_state_dict(st["opt_actor"])
        self.opt_critic.load_state_dict(st["opt_critic"])
        self.steps = int(st["steps"])
        self.target_policy.steps = self.target_q.steps = int(st["target_steps"])
        self.actor_from = int(st.get("actor_from", self.cfg.critic_warmup))
