"""The high-level agent (SPEC §7, paper §2.3 and appendix A).

Core: proprioception (with the task's own vector, e.g. go-to-target's egocentric target) →
one linear layer; the 64×64 egocentric frame → a ResNet encoder; both concatenated with the
previous reward and the previous action → an LSTM shared by actor and critic. Heads, one per
approach of the paper's Fig. 6:

- `categorical` (controllers `fragments`, `switching`): LSTM state → linear → logits (the
  switching head masks the behaviours the graph does not permit);
- `gaussian` (`steerable` 1-D, `end_to_end` 56-D, `ball` 2-D): μ through tanh scaled to the
  action range, σ = softplus clipped to [0.1, 1] (in units of that range);
- `query` (Wolpertinger over a fragment library, A.3.3): a diagonal-Gaussian query in the
  space of the (standardised) fragment keys; the k nearest keys are scored by Q(h, key) and
  one is drawn ∝ exp(Q / T).

The value V(h) (discrete heads) and, for the continuous and query heads, Q(h, a) are MLPs
on the LSTM state (`value_hidden`, Table 1).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

from hvc_core.skills.networks import mlp

HEADS = {"fragments": "categorical", "switching": "categorical", "query": "query", "steerable": "gaussian",
         "end_to_end": "gaussian", "ball": "gaussian"}


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    controller: str = "fragments"
    proprio_size: int = 139  # proprioception + the task's vector
    vision: bool = False
    image_size: int = 64
    encoder_channels: tuple[int, ...] = (16, 32, 32)  # ResNet sections (IMPALA-style)
    encoder_out: int = 256
    proprio_out: int = 128
    lstm: int = 128
    value_hidden: tuple[int, ...] = (128,)
    num_actions: int = 0  # categorical: choices; gaussian: dimensions
    action_low: float = -1.0
    action_high: float = 1.0
    sigma_min: float = 0.1
    sigma_max: float = 1.0
    key_size: int = 0  # query head: the fragment keys' dimension
    query_k: int = 10
    query_temperature: float = 1.0

    @property
    def head(self) -> str:
        return HEADS[self.controller]

    @property
    def prev_action_size(self) -> int:
        if self.head == "categorical":
            return self.num_actions
        return self.key_size if self.head == "query" else self.num_actions


class ResidualBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(c, c, 3, padding=1), nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return x + self.c2(torch.relu(self.c1(torch.relu(x))))


class ResNetEncoder(nn.Module):
    """Sections of conv 3×3 → max-pool 3×3/2 → two residual blocks (IMPALA), then a linear
    layer; uint8 frames in (…, H, W, 3), features out."""

    def __init__(self, channels=(16, 32, 32), image_size: int = 64, out: int = 256):
        super().__init__()
        layers, c_in, size = [], 3, image_size
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1),
                       ResidualBlock(c), ResidualBlock(c)]
            c_in, size = c, (size + 1) // 2
        self.body = nn.Sequential(*layers)
        self.fc = nn.Linear(c_in * size * size, out)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        x = frames.reshape(-1, *frames.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0
        x = torch.relu(self.body(x)).flatten(1)
        return torch.relu(self.fc(x)).reshape(*lead, -1)


class Agent(nn.Module):
    """Torso + LSTM core + the controller's head and critic."""

    def __init__(self, cfg: AgentConfig, keys: np.ndarray | None = None):
        super().__init__()
        self.cfg = cfg
        self.proprio = nn.Linear(cfg.proprio_size, cfg.proprio_out)
        self.encoder = ResNetEncoder(cfg.encoder_channels, cfg.image_size, cfg.encoder_out) if cfg.vision else None
        core_in = cfg.proprio_out + (cfg.encoder_out if cfg.vision else 0) + 1 + cfg.prev_action_size
        self.core = nn.LSTM(core_in, cfg.lstm)
        h = cfg.lstm
        self.value = mlp([h, *cfg.value_hidden, 1])
        if cfg.head == "categorical":
            self.logits = nn.Linear(h, cfg.num_actions)
        elif cfg.head == "gaussian":
            self.policy = nn.Linear(h, 2 * cfg.num_actions)
            self.q = mlp([h + cfg.num_actions, *cfg.value_hidden, 1])
        else:  # query
            if keys is None:
                raise ValueError("the query head needs the fragment keys")
            keys = torch.as_tensor(np.asarray(keys, np.float32))
            self.register_buffer("key_mean", keys.mean(0))
            self.register_buffer("key_std", keys.std(0).clamp(min=1e-3))
            self.register_buffer("keys", (keys - self.key_mean) / self.key_std)  # standardised
            self.policy = nn.Linear(h, 2 * cfg.key_size)
            self.q = mlp([h + cfg.key_size, *cfg.value_hidden, 1])

    # --- core -------------------------------------------------------------------------------
    def initial_state(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(1, batch, self.cfg.lstm)
        return z, z.clone()

    def torso(self, proprio, frames, prev_reward, prev_action) -> torch.Tensor:
        """(T, B, …) inputs → (T, B, core_in) features, the image encoded in one batch."""
        parts = [torch.relu(self.proprio(proprio))]
        if self.encoder is not None:
            parts.append(self.encoder(frames))
        parts += [prev_reward.unsqueeze(-1), prev_action]
        return torch.cat(parts, dim=-1)

    def unroll(self, proprio, frames, prev_reward, prev_action, state, resets=None):
        """LSTM over (T, B) steps from `state`; where resets[t] (a new episode starts at t)
        the state is zeroed first. Returns (T, B, lstm) outputs and the final state."""
        x = self.torso(proprio, frames, prev_reward, prev_action)
        if resets is None or not bool(resets.any()):
            out, state = self.core(x, state)
            return out, state
        outs = []
        h, c = state[0][0], state[1][0]
        for t in range(x.shape[0]):
            keep = (1.0 - resets[t].float()).view(-1, 1)
            h, c = self.cell(x[t], (h * keep, c * keep))
            outs.append(h)
        return torch.stack(outs), (h.unsqueeze(0), c.unsqueeze(0))

    def cell(self, x, state: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the core, (B, core_in) and (B, lstm) states → new (h, c): the same
        weights and equations as `self.core`, without nn.LSTM's per-call overhead (≈ 3× faster
        for the single steps of acting and of unrolls with episode starts)."""
        core = self.core
        return torch.lstm_cell(x, state, core.weight_ih_l0, core.weight_hh_l0, core.bias_ih_l0, core.bias_hh_l0)

    def step(self, proprio, frames, prev_reward, prev_action, state):
        """`unroll` for one step of one episode (acting): (1, 1, …) inputs → (1, lstm), state."""
        h, c = self.cell(self.torso(proprio, frames, prev_reward, prev_action)[0], (state[0][0], state[1][0]))
        return h, (h.unsqueeze(0), c.unsqueeze(0))

    # --- heads ------------------------------------------------------------------------------
    def masked_logits(self, h, mask=None) -> torch.Tensor:
        logits = self.logits(h)
        if mask is not None:
            logits = logits.masked_fill(~mask.bool(), -1e9)
        return logits

    def gaussian(self, h) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ, σ) in action units: μ = tanh(·) scaled to the range, σ clipped to [0.1, 1] of
        the half-range."""
        cfg = self.cfg
        mu_raw, s_raw = self.policy(h).chunk(2, dim=-1)
        half, mid = (cfg.action_high - cfg.action_low) / 2, (cfg.action_high + cfg.action_low) / 2
        if cfg.head == "query":
            half, mid = 1.0, 0.0  # the query lives in standardised key units
            mu = mu_raw
        else:
            mu = mid + half * torch.tanh(mu_raw)
        sigma = half * torch.clamp(nn.functional.softplus(s_raw), cfg.sigma_min, cfg.sigma_max)
        return mu, sigma

    def q_value(self, h, a) -> torch.Tensor:
        return self.q(torch.cat([h, a], dim=-1)).squeeze(-1)

    def v(self, h) -> torch.Tensor:
        return self.value(h).squeeze(-1)

    def nearest_keys(self, query: torch.Tensor, k: int | None = None) -> torch.Tensor:
        """Indices (…, k) of the k fragment keys nearest the query (standardised units)."""
        k = min(k or self.cfg.query_k, len(self.keys))
        d = torch.cdist(query.reshape(-1, query.shape[-1]), self.keys)
        return d.topk(k, largest=False).indices.reshape(*query.shape[:-1], k)


def gaussian_log_prob(x, mu, sigma) -> torch.Tensor:
    """log N(x; μ, diag σ²), summed over the last axis."""
    return (-0.5 * ((x - mu) / sigma) ** 2 - torch.log(sigma) - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(sigma) -> torch.Tensor:
    return (torch.log(sigma) + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)


class Policy:
    """Acting with an agent one control step at a time (actors, evaluation): keeps the LSTM
    state and the previous reward and action; `observe` advances the core on every step,
    `act` samples (or takes the mode of) the head on decision steps."""

    def __init__(self, agent: Agent, seed: int = 0, greedy: bool = False):
        self.agent, self.greedy = agent, greedy
        self.gen = torch.Generator().manual_seed(seed)
        self.reset()

    def reset(self):
        self.state = self.agent.initial_state(1)
        self.prev_reward = 0.0
        self.prev_action = np.zeros(self.agent.cfg.prev_action_size, np.float32)
        self.h = None

    @torch.no_grad()
    def observe(self, obs: dict) -> tuple:
        """Feed one control step's observation; returns the LSTM state before it."""
        before = (self.state[0].clone(), self.state[1].clone())
        p = torch.as_tensor(agent_proprio(obs)).view(1, 1, -1)
        f = torch.as_tensor(obs["egocentric"]).unsqueeze(0).unsqueeze(0) if self.agent.encoder is not None else None
        r = torch.tensor([[self.prev_reward]], dtype=torch.float32)
        a = torch.as_tensor(self.prev_action).view(1, 1, -1)
        out, self.state = self.agent.step(p, f, r, a, self.state)
        self.h = out[0]
        return before

    @torch.no_grad()
    def act(self, mask: np.ndarray | None = None) -> dict:
        """A new action from the current LSTM output: the env action, its log-probability,
        what the previous-action input records, and the head's diagnostics."""
        ag, h, cfg = self.agent, self.h, self.agent.cfg
        out = {"value": float(ag.v(h))}
        if cfg.head == "categorical":
            m = None if mask is None else torch.as_tensor(mask)
            logits = ag.masked_logits(h, m)
            probs = torch.softmax(logits, -1)
            a = int(probs.argmax()) if self.greedy else int(torch.multinomial(probs, 1, generator=self.gen))
            out.update(action=a, log_prob=float(torch.log(probs[a] + 1e-12)), probs=probs.numpy(),
                       entropy=float(-(probs * torch.log(probs + 1e-12)).sum()))
            prev = np.zeros(cfg.num_actions, np.float32)
            prev[a] = 1.0
        elif cfg.head == "gaussian":
            mu, sigma = ag.gaussian(h)
            a = mu if self.greedy else mu + sigma * torch.randn(mu.shape, generator=self.gen)
            a = a.clamp(cfg.action_low, cfg.action_high)
            out.update(action=a.numpy(), log_prob=float(gaussian_log_prob(a, mu, sigma)), mean=mu.numpy(),
                       sigma=sigma.numpy(), entropy=float(gaussian_entropy(sigma)), q=float(ag.q_value(h, a)))
            prev = a.numpy().astype(np.float32)
        else:
            mu, sigma = ag.gaussian(h)
            query = mu if self.greedy else mu + sigma * torch.randn(mu.shape, generator=self.gen)
            cand = ag.nearest_keys(query)
            keys = ag.keys[cand]
            q = ag.q_value(h.expand(len(cand), -1), keys)
            p = torch.softmax(q / cfg.query_temperature, -1)
            j = int(p.argmax()) if self.greedy else int(torch.multinomial(p, 1, generator=self.gen))
            a = int(cand[j])
            out.update(action=a, query=query.numpy(), candidates=cand.numpy(), candidate_q=q.numpy(),
                       selected_key=keys[j].numpy(), log_prob=float(torch.log(p[j] + 1e-12)),
                       entropy=float(gaussian_entropy(sigma)), q=float(q[j]))
            prev = keys[j].numpy().astype(np.float32)
        out["prev_action"] = prev
        return out

    def record(self, reward: float, prev_action: np.ndarray | None) -> None:
        """After a control step: its reward, and (on a decision) the action now running."""
        self.prev_reward = float(reward)
        if prev_action is not None:
            self.prev_action = prev_action


def agent_proprio(obs: dict) -> np.ndarray:
    """The proprioceptive input: proprioception and the task's vector (go-to-target)."""
    p = obs["proprioception"]
    return np.concatenate([p, obs["target"]]).astype(np.float32) if "target" in obs else p.astype(np.float32)
