"""Off-policy return targets, computed backwards over one trajectory (time on axis 0).

Conventions: `discounts[t]` = γ·(1 − terminal_t) for the transition t → t+1, so a fall
(terminal) cuts both the bootstrap and the trace; a time-limit end keeps γ and bootstraps
from the value of the last observation.
"""
from __future__ import annotations

import torch


def retrace_targets(rewards: torch.Tensor, discounts: torch.Tensor, q_taken: torch.Tensor,
                    v_next: torch.Tensor, traces: torch.Tensor) -> torch.Tensor:
    """Retrace (Munos et al., 2016) targets for Q(x_t, a_t), t = 0..T−1.

    Q_ret_t = r_t + d_t · [V_{t+1} + c_{t+1} · (Q_ret_{t+1} − Q(x_{t+1}, a_{t+1}))],
    with the bracket's correction absent at the last step (bootstrap from V_T).

    rewards, discounts, q_taken: (T, ...);  v_next: (T, ...) with v_next[t] = E_π Q(x_{t+1}, ·);
    traces: (T, ...) with traces[t] = c_t = λ·min(1, π(a_t|x_t)/μ(a_t|x_t)) (traces[0] unused).
    """
    T = rewards.shape[0]
    out = torch.empty_like(rewards)
    nxt = v_next[T - 1]
    out[T - 1] = rewards[T - 1] + discounts[T - 1] * nxt
    for t in range(T - 2, -1, -1):
        correction = traces[t + 1] * (out[t + 1] - q_taken[t + 1])
        out[t] = rewards[t] + discounts[t] * (v_next[t] + correction)
    return out


def truncated_traces(log_pi: torch.Tensor, log_mu: torch.Tensor, lam: float = 1.0) -> torch.Tensor:
    """c_t = λ · min(1, π/μ), from log-probabilities."""
    return lam * torch.clamp(torch.exp(log_pi - log_mu), max=1.0)


def vtrace(rewards: torch.Tensor, discounts: torch.Tensor, values: torch.Tensor, bootstrap: torch.Tensor,
           log_rhos: torch.Tensor, rho_bar: float = 1.0, c_bar: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """V-trace targets v_s and policy-gradient advantages (Espeholt et al., 2018).

    values: (T, ...) V(x_t); bootstrap: (...) V(x_T). Returns (vs, pg_advantages).
    """
    rhos = torch.exp(log_rhos)
    clipped_rhos = torch.clamp(rhos, max=rho_bar)
    cs = torch.clamp(rhos, max=c_bar)
    values_next = torch.cat([values[1:], bootstrap.unsqueeze(0)], dim=0)
    deltas = clipped_rhos * (rewards + discounts * values_next - values)
    acc = torch.zeros_like(bootstrap)
    vs_minus_v = torch.empty_like(values)
    for t in range(values.shape[0] - 1, -1, -1):
        acc = deltas[t] + discounts[t] * cs[t] * acc
        vs_minus_v[t] = acc
    vs = vs_minus_v + values
    vs_next = torch.cat([vs[1:], bootstrap.unsqueeze(0)], dim=0)
    pg_adv = clipped_rhos * (rewards + discounts * vs_next - values)
    return vs, pg_adv


def n_step_returns(rewards: torch.Tensor, discounts: torch.Tensor, bootstrap: torch.Tensor) -> torch.Tensor:
    """Bootstrapped returns G_t = r_t + d_t·G_{t+1}, G_T = bootstrap."""
    out = torch.empty_like(rewards)
    acc = bootstrap
    for t in range(rewards.shape[0] - 1, -1, -1):
        acc = rewards[t] + discounts[t] * acc
        out[t] = acc
    return out
