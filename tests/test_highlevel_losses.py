"""The high-level losses against independent explicit-sum computations on hand-made unrolls
with mixed decision flags, a fall (terminal) and a time-limit truncation."""
from __future__ import annotations

import math

import numpy as np
import torch

from hvc_core.highlevel.losses import decision_returns, query_losses, retrace_critic_loss, svg0_loss, vtrace_loss

G = 0.9
# One unroll of T = 6 control steps, batch 2.
#  column 0: decisions at 0, 3; a fall at step 4 (terminal), step 5 padding.
#  column 1: decisions at 0, 2, 5; a time-limit end at step 5 (bootstrap kept), no padding.
DEC = torch.tensor([[1, 1], [0, 0], [0, 1], [1, 0], [0, 0], [0, 1]], dtype=torch.float32)
MASK = torch.tensor([[1, 1], [1, 1], [1, 1], [1, 1], [1, 1], [0, 1]], dtype=torch.float32)
DISC = torch.tensor([[G, G], [G, G], [G, G], [G, G], [0.0, G], [0.0, G]])
REW = torch.tensor([[0.5, 1.0], [0.0, -1.0], [1.0, 0.0], [2.0, 0.5], [0.3, 0.0], [0.0, 1.5]])


def _explicit_vtrace(values, boot, rewards, discounts, rhos, mask):
    """v_s = V(x_s) + Σ_{t≥s} (Π_{i<t} γ_i c_i) ρ_t δ_t, by the definition (per column)."""
    T = len(rewards)
    vnext = [values[t + 1] if t + 1 < T else boot for t in range(T)]
    vs = []
    for s in range(T):
        acc, prod = values[s], 1.0
        for t in range(s, T):
            if mask[t] == 0:
                break
            delta = min(rhos[t], 1.0) * (rewards[t] + discounts[t] * vnext[t] - values[t])
            acc += prod * delta
            prod *= discounts[t] * min(rhos[t], 1.0)
        vs.append(acc)
    return vs


def test_vtrace_loss_equals_explicit_sums():
    torch.manual_seed(0)
    T, B, n = 6, 2, 4
    logits = torch.randn(T, B, n, requires_grad=True)
    actions = torch.randint(0, n, (T, B))
    log_mu = torch.log(torch.full((T, B), 0.3))
    values = torch.randn(T, B, requires_grad=True)
    boot = torch.randn(B)
    loss, info = vtrace_loss(logits, actions, log_mu, values, boot, REW, DISC, DEC, MASK, entropy_cost=0.01,
                             baseline_cost=0.5)
    lp = torch.log_softmax(logits, -1).detach().numpy()
    expected = 0.0
    for b in range(B):
        logpi = [lp[t, b, actions[t, b]] for t in range(T)]
        rhos = [math.exp(logpi[t] - log_mu[t, b].item()) if DEC[t, b] else 1.0 for t in range(T)]
        v = values[:, b].detach().numpy().tolist()
        vs = _explicit_vtrace(v, boot[b].item(), REW[:, b].tolist(), DISC[:, b].tolist(), rhos, MASK[:, b].tolist())
        for t in range(T):
            if MASK[t, b] == 0:
                continue
            expected += 0.5 * 0.5 * (vs[t] - v[t]) ** 2
            if DEC[t, b]:
                vs_next = vs[t + 1] if t + 1 < T else boot[b].item()
                adv = min(rhos[t], 1.0) * (REW[t, b].item() + DISC[t, b].item() * vs_next - v[t])
                ent = -(np.exp(lp[t, b]) * lp[t, b]).sum()
                expected += -logpi[t] * adv - 0.01 * ent
    expected /= MASK.sum().item()
    assert abs(loss.item() - expected) < 1e-5, (loss.item(), expected)
    loss.backward()
    # the policy (and entropy) gradient reaches the logits on decision steps only
    g = logits.grad.abs().sum(-1)
    assert torch.all(g[(DEC == 0)] == 0) and torch.all(g[(DEC == 1)] > 0)


def test_retrace_critic_loss_equals_explicit_sums():
    torch.manual_seed(1)
    T, B = 6, 2
    q = torch.randn(T, B, requires_grad=True)
    q_t = torch.randn(T, B)
    v_next = torch.randn(T, B)
    log_pi, log_mu = torch.randn(T, B) * 0.3, torch.randn(T, B) * 0.3
    lam = 0.95
    loss, _ = retrace_critic_loss(q, q_t, v_next, log_pi, log_mu, REW, DISC, DEC, MASK, lam=lam)
    expected = 0.0
    for b in range(B):
        c = [lam * (min(1.0, math.exp(log_pi[t, b] - log_mu[t, b])) if DEC[t, b] else 1.0) * MASK[t, b].item()
             for t in range(T)]
        for s in range(T):
            if MASK[s, b] == 0:
                continue
            # Q_ret_s = r_s + γ_s (V_{s+1} + c_{s+1}(Q_ret_{s+1} − Q_{s+1})), expanded as a sum
            tot, prod = 0.0, 1.0
            for t in range(s, T):
                r = REW[t, b].item() * MASK[t, b].item()
                d = DISC[t, b].item() * MASK[t, b].item()
                tot += prod * (r + d * v_next[t, b].item())
                if t + 1 < T:
                    tot -= prod * d * c[t + 1] * q_t[t + 1, b].item()
                    prod *= d * c[t + 1]
            expected += 0.5 * (tot - q[s, b].item()) ** 2
    expected /= MASK.sum().item()
    assert abs(loss.item() - expected) < 1e-5, (loss.item(), expected)


def test_svg0_loss_only_on_decisions():
    T, B = 6, 2
    qs = torch.randn(T, B, requires_grad=True)
    ent = torch.ones(T, B)
    loss, _ = svg0_loss(qs, ent, DEC, MASK, entropy_cost=1e-5)
    dec = DEC * MASK
    expected = -((qs.detach() + 1e-5) * dec).sum() / dec.sum()
    assert abs(loss.item() - expected.item()) < 1e-6
    loss.backward()
    assert torch.all(qs.grad[dec == 0] == 0) and torch.all(qs.grad[dec == 1] < 0)


def test_decision_returns_and_query_losses_equal_explicit_sums():
    T, B = 6, 2
    vb = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8], [0.9, 1.0], [1.1, 1.2], [1.3, 1.4]])
    G_, _ = decision_returns(REW, DISC, DEC, MASK, vb)
    # column 0: decision at 0 covers steps 0..2, then V(h_3); decision at 3 covers 3..4, falls at 4
    g0 = 0.5 + G * 0.0 + G * G * 1.0 + G ** 3 * 0.7
    g3 = 2.0 + G * (0.3 + 0.0 * vb[5, 0].item())
    # column 1: decision at 0 covers 0..1 then V(h_2); at 2 covers 2..4 then V(h_5); at 5: the
    # time-limit step, bootstrapped from V after the unroll
    h0 = 1.0 + G * (-1.0) + G * G * 0.6
    h2 = 0.0 + G * 0.5 + G * G * 0.0 + G ** 3 * 1.2
    h5 = 1.5 + G * 1.4
    assert abs(G_[0, 0] - g0) < 1e-6 and abs(G_[3, 0] - g3) < 1e-6
    assert abs(G_[0, 1] - h0) < 1e-6 and abs(G_[2, 1] - h2) < 1e-6 and abs(G_[5, 1] - h5) < 1e-6
    torch.manual_seed(2)
    qq, qs, v, qa = (torch.randn(T, B, requires_grad=True) for _ in range(4))
    loss, _ = query_losses(qq, qs, v, vb, qa, REW, DISC, DEC, MASK, baseline_cost=0.5)
    dec = DEC * MASK
    n = dec.sum()
    Gd = G_.detach()
    exp = (0.5 * ((Gd - qq) ** 2 + (Gd - qs) ** 2) * dec).sum() / n + 0.5 * (0.5 * (Gd - v) ** 2 * dec).sum() / n \
        - (qa * dec).sum() / n
    assert abs(loss.item() - exp.item()) < 1e-5


def test_the_agents_core_steps_equal_its_lstm_with_resets_and_gradients():
    """`Agent.cell` (acting, unrolls with episode starts) is the nn.LSTM core's own equations:
    the same outputs, states and weight gradients as the LSTM run segment by segment."""
    from hvc_core.highlevel.agent import Agent, AgentConfig
    torch.manual_seed(0)
    agent = Agent(AgentConfig(proprio_size=7, num_actions=5, lstm=16, proprio_out=8, value_hidden=(8,)))
    T, B = 6, 2
    p, r, a = torch.randn(T, B, 7), torch.randn(T, B), torch.randn(T, B, 5)
    state = (torch.randn(1, B, 16), torch.randn(1, B, 16))
    resets = torch.zeros(T, B, dtype=torch.bool)
    resets[3, 0] = True  # column 0 starts a new episode at step 3
    out, (h, c) = agent.unroll(p, None, r, a, state, resets)
    x = agent.torso(p, None, r, a)
    ref_out = []
    for b in range(B):  # per column, nn.LSTM over each episode segment
        s = (state[0][:, b:b + 1], state[1][:, b:b + 1])
        cuts = [0, 3, T] if b == 0 else [0, T]
        for lo, hi in zip(cuts, cuts[1:]):
            if lo:
                s = (torch.zeros_like(s[0]), torch.zeros_like(s[1]))
            o, s = agent.core(x[lo:hi, b:b + 1], s)
            ref_out.append((b, lo, o))
        assert torch.allclose(h[0, b], s[0][0, 0], atol=1e-6) and torch.allclose(c[0, b], s[1][0, 0], atol=1e-6)
    for b, lo, o in ref_out:
        assert torch.allclose(out[lo:lo + len(o), b], o[:, 0], atol=1e-6)
    g = torch.autograd.grad(out.sum(), agent.core.weight_hh_l0)[0]
    x = agent.torso(p, None, r, a)
    o1, s1 = agent.core(x[:3], state)
    o2a, _ = agent.core(x[3:, 1:], (s1[0][:, 1:], s1[1][:, 1:]))
    o2b, _ = agent.core(x[3:, :1], (torch.zeros(1, 1, 16), torch.zeros(1, 1, 16)))
    g_ref = torch.autograd.grad(o1.sum() + o2a.sum() + o2b.sum(), agent.core.weight_hh_l0)[0]
    assert torch.allclose(g, g_ref, atol=1e-5)
    assert g.abs().sum() > 0
    # one acting step equals a one-step unroll
    h1, (hs, cs) = agent.step(p[:1, :1], None, r[:1, :1], a[:1, :1], (state[0][:, :1], state[1][:, :1]))
    o_ref, (h_ref, c_ref) = agent.core(x[:1, :1], (state[0][:, :1], state[1][:, :1]))
    assert torch.allclose(h1, o_ref[0], atol=1e-6) and torch.allclose(cs, c_ref, atol=1e-6)


def test_svg0_samples_stay_in_the_controllers_range_and_carry_no_gradient_past_it():
    """The learner's reparameterised action is clamped as the actor clamps it: inside the
    range d a / d μ = 1, past the bound 0 (Q is never trained out there)."""
    from hvc_core.highlevel.agent import Agent, AgentConfig
    from hvc_core.highlevel.config import HLConfig
    from hvc_core.highlevel.learner import HLLearner
    agent = Agent(AgentConfig(controller="steerable", proprio_size=5, num_actions=1, action_low=-1.5,
                              action_high=1.5, lstm=8, proprio_out=4, value_hidden=(4,)))
    learner = HLLearner(agent, HLConfig(task="go_to_target", controller="steerable"))
    mu = torch.full((400, 1), 1.3, requires_grad=True)
    a = learner.sampled_action(mu, torch.full((400, 1), 0.5))
    assert float(a.detach().max()) == 1.5 and float(a.detach().min()) >= -1.5
    inside = (a.detach() < 1.5).float()
    assert 0 < float(inside.sum()) < 400  # some samples past the bound, some inside
    (g,) = torch.autograd.grad(a.sum(), mu)
    assert torch.equal(g, inside)
