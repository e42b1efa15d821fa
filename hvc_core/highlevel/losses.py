"""The high-level learners' losses on one batch of unrolls (SPEC §7, appendix A).

Time base: control steps. An unroll holds T control steps (time on axis 0, batch on axis 1)
and the observation after the last one; `decision[t]` marks the steps where the high level
sampled a new action (elsewhere the running action goes on, and the behaviour and target
policies' probabilities are taken as equal: log ρ_t = 0); `mask[t]` is 0 on the padding
after an episode ended inside the unroll; `discount[t]` = γ·(1 − terminal_t) (a fall cuts
the bootstrap, a time-limit end keeps it).

- `vtrace_loss` (discrete heads): V-trace (ρ̄ = c̄ = 1) value targets on every step, the
  policy gradient with the V-trace advantages and the entropy bonus on decision steps only.
- `retrace_critic_loss` / `svg0_loss` (continuous heads): Q(h_t, a_t) by TD towards Retrace
  targets (c_t = λ·min(1, π/μ) on decisions, λ elsewhere); the actor by SVG(0), the
  reparameterised gradient of Q, on decision steps, with an entropy bonus.
- `query_losses` (Wolpertinger): Q(h_d, ·) of a decision regressed on its one-decision
  return — the discounted rewards of the decision's control steps plus the bootstrapped
  value where the next decision starts (or where the unroll ends) — for both the query and
  the selected key; V(h) on the same returns; the query actor by SVG(0) through Q.
"""
from __future__ import annotations

import torch

from hvc_core.rl.returns import retrace_targets, vtrace

PADDED_LOG_RHO = -60.0  # ρ = c = 0 on padding: V-trace passes nothing through it


def vtrace_loss(logits, actions, log_mu, values, bootstrap, rewards, discounts, decision, mask,
                entropy_cost: float = 0.01, baseline_cost: float = 0.5) -> tuple[torch.Tensor, dict]:
    """logits (T, B, n); actions (T, B) int; log_mu, rewards, discounts, decision, mask (T, B);
    values (T, B); bootstrap (B,) = V(x_T)."""
    log_pi_all = torch.log_softmax(logits, -1)
    log_pi = log_pi_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    dec = decision.float() * mask
    log_rhos = torch.where(dec > 0, log_pi.detach() - log_mu, torch.zeros_like(log_mu))
    log_rhos = torch.where(mask > 0, log_rhos, torch.full_like(log_rhos, PADDED_LOG_RHO))
    vs, pg_adv = vtrace(rewards * mask, discounts * mask, values.detach(), bootstrap.detach(), log_rhos)
    value_loss = 0.5 * ((vs.detach() - values) ** 2 * mask).sum()
    policy_loss = -(log_pi * pg_adv.detach() * dec).sum()
    entropy = -(torch.exp(log_pi_all) * log_pi_all).sum(-1)
    entropy_loss = -(entropy * dec).sum()
    n = mask.sum().clamp(min=1.0)
    loss = (policy_loss + baseline_cost * value_loss + entropy_cost * entropy_loss) / n
    return loss, {"policy_loss": float(policy_loss.detach() / n), "value_loss": float(value_loss.detach() / n),
                  "entropy": float((entropy.detach() * dec).sum() / dec.sum().clamp(min=1.0))}


def retrace_critic_loss(q_taken, q_target_taken, v_next_target, log_pi, log_mu, rewards, discounts, decision, mask,
                        lam: float = 0.95) -> tuple[torch.Tensor, dict]:
    """q_taken (T, B) online Q(h_t, a_t); q_target_taken (T, B) target Q(h_t, a_t);
    v_next_target (T, B): target E_π Q(h_{t+1}, ·) (the running action's Q where t+1 is no
    decision); log_pi, log_mu (T, B) of a_t (used on decision steps)."""
    dec = decision.float() * mask
    ratio = torch.where(dec > 0, torch.exp(log_pi - log_mu).clamp(max=1.0), torch.ones_like(log_pi))
    traces = lam * ratio * mask
    target = retrace_targets(rewards * mask, discounts * mask, q_target_taken, v_next_target, traces)
    loss = 0.5 * (((target.detach() - q_taken) ** 2) * mask).sum() / mask.sum().clamp(min=1.0)
    return loss, {"q_loss": float(loss.detach()), "q": float((q_taken.detach() * mask).sum() / mask.sum().clamp(min=1.0))}


def svg0_loss(q_of_sampled, entropy, decision, mask, entropy_cost: float = 1e-5) -> tuple[torch.Tensor, dict]:
    """−Q(h, μ + σε) − entropy_cost·H on decision steps (the gradient flows through the
    reparameterised action into the policy; Q's own parameters are not stepped by this loss)."""
    dec = decision.float() * mask
    n = dec.sum().clamp(min=1.0)
    loss = -((q_of_sampled + entropy_cost * entropy) * dec).sum() / n
    return loss, {"actor_q": float((q_of_sampled.detach() * dec).sum() / n)}


def decision_returns(rewards, discounts, decision, mask, bootstrap_values) -> tuple[torch.Tensor, torch.Tensor]:
    """One-decision returns G_t for every step t: the discounted rewards from t until the
    next decision step (exclusive) or the unroll's end, plus the discounted value there.
    bootstrap_values (T+1, B): V(h_{t}) for t = 0..T (row T: after the unroll). Returns
    (G (T, B), whether the return of t ends at a decision or the unroll's end)."""
    T = rewards.shape[0]
    out = torch.empty_like(rewards)
    acc = bootstrap_values[T]
    for t in range(T - 1, -1, -1):
        if t + 1 < T:  # the return of t continues into t+1 unless a new decision starts there,
            ends = (decision[t + 1] > 0) | (mask[t + 1] == 0)  # or the episode ended at t
        else:  # or the unroll ends
            ends = torch.ones_like(decision[t], dtype=torch.bool)
        cont = torch.where(ends, bootstrap_values[t + 1], acc)
        acc = rewards[t] * mask[t] + discounts[t] * mask[t] * cont
        out[t] = acc
    return out, decision


def query_losses(q_query, q_selected, v, v_boot_target, q_of_actor_query, rewards, discounts, decision, mask,
                 baseline_cost: float = 0.5, entropy=None, entropy_cost: float = 1e-5) -> tuple[torch.Tensor, dict]:
    """q_query, q_selected, v (T, B): Q(h_t, query_t), Q(h_t, key_t), V(h_t) (online);
    v_boot_target (T+1, B): the target V; q_of_actor_query (T, B): Q(h_t, μ+σε) for SVG(0)."""
    G, _ = decision_returns(rewards, discounts, decision, mask, v_boot_target)
    G = G.detach()
    dec = decision.float() * mask
    n = dec.sum().clamp(min=1.0)
    q_loss = 0.5 * (((G - q_query) ** 2 + (G - q_selected) ** 2) * dec).sum() / n
    v_loss = 0.5 * (((G - v) ** 2) * dec).sum() / n
    ent = torch.zeros_like(q_of_actor_query) if entropy is None else entropy
    actor_loss = -((q_of_actor_query + entropy_cost * ent) * dec).sum() / n
    loss = q_loss + baseline_cost * v_loss + actor_loss
    return loss, {"q_loss": float(q_loss.detach()), "value_loss": float(v_loss.detach()),
                  "actor_q": float((q_of_actor_query.detach() * dec).sum() / n)}
