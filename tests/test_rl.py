"""Exact-value tests of the learner building blocks against hand-computed cases."""
import math

import numpy as np
import pytest
import torch

from hvc_core.rl.losses import gaussian_log_prob, kl_fixed_sigma, svg0_actor_loss
from hvc_core.rl.replay import TrajectoryReplay
from hvc_core.rl.returns import n_step_returns, retrace_targets, truncated_traces, vtrace
from hvc_core.rl.target import TargetNetwork


def test_retrace_three_steps_with_truncated_traces_and_episode_end():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    discounts = torch.tensor([0.9, 0.9, 0.0])  # the episode ends (fall) after step 2
    q_taken = torch.tensor([0.5, 1.0, 1.5])
    v_next = torch.tensor([2.0, 3.0, 4.0])  # v_next[2] must be ignored: discount 0
    ratios = torch.tensor([7.0, 2.0, 0.5])
    log_mu = torch.zeros(3)
    c = truncated_traces(torch.log(ratios), log_mu, lam=0.9)
    assert torch.allclose(c, torch.tensor([0.9, 0.9, 0.45]))
    out = retrace_targets(rewards, discounts, q_taken, v_next, c)
    # Hand computation:
    q2 = 3.0
    q1 = 2.0 + 0.9 * (3.0 + 0.45 * (q2 - 1.5))           # 5.3075
    q0 = 1.0 + 0.9 * (2.0 + 0.9 * (q1 - 1.0))            # 6.289075
    assert out.tolist() == pytest.approx([q0, q1, q2], abs=1e-6)
    assert q0 == pytest.approx(6.289075)


def test_retrace_episode_end_in_the_middle_cuts_the_trace():
    out = retrace_targets(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.9, 0.0, 0.9]),
                          torch.tensor([0.5, 1.0, 1.5]), torch.tensor([2.0, 3.0, 4.0]), torch.ones(3))
    assert out.tolist() == pytest.approx([1 + 0.9 * (2.0 + 1.0 * (2.0 - 1.0)), 2.0, 3 + 0.9 * 4.0])


def test_retrace_with_zero_traces_is_one_step_td():
    r, d = torch.tensor([1.0, 0.5]), torch.tensor([0.9, 0.9])
    v = torch.tensor([2.0, 4.0])
    out = retrace_targets(r, d, torch.tensor([9.0, 9.0]), v, torch.zeros(2))
    assert out.tolist() == pytest.approx([1 + 0.9 * 2.0, 0.5 + 0.9 * 4.0])


def test_retrace_batched_time_major():
    r = torch.tensor([[1.0, 0.0], [2.0, 1.0]])
    out = retrace_targets(r, torch.full((2, 2), 0.5), torch.zeros(2, 2), torch.ones(2, 2), torch.ones(2, 2))
    # column 0: q1 = 2 + .5*1 = 2.5; q0 = 1 + .5*(1 + 2.5) = 2.75
    assert out[:, 0].tolist() == pytest.approx([2.75, 2.5])


def test_vtrace_on_policy_equals_n_step_returns():
    r = torch.tensor([1.0, 2.0, 3.0])
    d = torch.tensor([0.9, 0.9, 0.9])
    values = torch.tensor([0.3, 0.2, 0.1])
    boot = torch.tensor(5.0)
    vs, adv = vtrace(r, d, values, boot, torch.zeros(3))
    g = n_step_returns(r, d, boot)
    assert torch.allclose(vs, g)
    assert g.tolist() == pytest.approx([1 + 0.9 * (2 + 0.9 * (3 + 0.9 * 5)), 2 + 0.9 * (3 + 0.9 * 5), 3 + 0.9 * 5])
    assert torch.allclose(adv, r + d * torch.cat([vs[1:], boot[None]]) - values)


def test_vtrace_clips_importance_weights():
    r, d = torch.tensor([1.0]), torch.tensor([0.5])
    vs, adv = vtrace(r, d, torch.tensor([0.0]), torch.tensor(2.0), torch.log(torch.tensor([3.0])))
    assert vs.item() == pytest.approx(1.0 * (1 + 0.5 * 2.0))  # rho clipped to 1


def test_kl_fixed_sigma_closed_form_and_gaussian_log_prob():
    m1, m2 = torch.tensor([[0.0, 0.3]]), torch.tensor([[0.1, -0.1]])
    assert kl_fixed_sigma(m1, m2, 0.1).item() == pytest.approx((0.01 + 0.16) / (2 * 0.01))
    x = torch.tensor([0.2, -0.1])
    expect = sum(-0.5 * ((xi - mi) / 0.1) ** 2 - math.log(0.1) - 0.5 * math.log(2 * math.pi)
                 for xi, mi in zip(x.tolist(), m1[0].tolist()))
    assert gaussian_log_prob(x, m1[0], 0.1).item() == pytest.approx(expect, rel=1e-6)
    # KL from samples agrees with the closed form.
    torch.manual_seed(0)
    s = m1 + 0.1 * torch.randn(200000, 2)
    mc = (gaussian_log_prob(s, m1, 0.1) - gaussian_log_prob(s, m2, 0.1)).mean()
    assert mc.item() == pytest.approx(8.5, rel=0.02)


def test_svg0_gradient_on_1d_quadratic_q():
    theta = torch.tensor([1.0], requires_grad=True)
    q_fn = lambda s, a: -((a - 2.0) ** 2).sum(-1)  # noqa: E731
    loss, info = svg0_actor_loss(q_fn, torch.zeros(1, 1), theta.view(1, 1), torch.tensor([[0.8]]), sigma=0.1,
                                 eta=0.01, noise=torch.tensor([[0.5]]))
    loss.backward()
    # a = θ + σε = 1.05; d(−Q)/dθ = 2(a − 2) = −1.9; d(η·KL)/dθ = η(θ − θ_t)/σ² = 0.2
    assert theta.grad.item() == pytest.approx(-1.7)
    assert info["kl"] == pytest.approx(0.04 / 0.02)


def test_target_network_unchanged_until_refresh():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    tgt = TargetNetwork(net, period=3)
    before = {k: v.clone() for k, v in tgt.target.state_dict().items()}
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    for i in range(1, 4):
        opt.zero_grad()
        net(torch.ones(1, 3)).sum().backward()
        opt.step()
        refreshed = tgt.step()
        same = all(torch.equal(before[k], v) for k, v in tgt.target.state_dict().items())
        if i < 3:
            assert not refreshed and same
    assert refreshed and not same
    assert all(torch.equal(net.state_dict()[k], v) for k, v in tgt.target.state_dict().items())
    assert not any(p.requires_grad for p in tgt.target.parameters())


def test_replay_ring_buffer_and_shapes():
    rb = TrajectoryReplay(3, {"x": ((2,), np.float32)}, seed=0)
    for i in range(5):
        rb.add({"x": np.full(2, i, np.float32)})
    assert rb.size == 3 and rb.added == 5
    assert sorted(rb.data["x"][:, 0].tolist()) == [2.0, 3.0, 4.0]
    assert rb.sample(10)["x"].shape == (10, 2)
    with pytest.raises(ValueError, match="expected shape"):
        rb.add({"x": np.zeros(3)})
    st = rb.state()
    rb2 = TrajectoryReplay(3, {"x": ((2,), np.float32)})
    rb2.load_state(st)
    assert np.array_equal(rb2.data["x"], rb.data["x"]) and rb2.cursor == rb.cursor


def test_critic_warmup_holds_the_actor_still():
    from hvc_core.skills.learner import LearnerConfig, TrackingLearner
    rng = np.random.default_rng(0)
    B, T, O, A = 4, 3, 5, 2
    batch = {"obs": rng.normal(size=(B, T + 1, O)).astype(np.float32),
             "action": rng.uniform(-0.5, 0.5, size=(B, T, A)).astype(np.float32),
             "reward": rng.uniform(size=(B, T)).astype(np.float32),
             "discount": np.full((B, T), 0.9, np.float32), "mask": np.ones((B, T), np.float32),
             "log_mu": np.zeros((B, T), np.float32)}
    learner = TrackingLearner(O, A, LearnerConfig(hidden=(8,), critic_warmup=2, target_period=100))
    pi0 = [p.detach().clone() for p in learner.policy.parameters()]
    q0 = [p.detach().clone() for p in learner.q.parameters()]
    for _ in range(2):
        info = learner.update(batch)
        assert info["actor_loss"] == 0.0
    assert all(torch.equal(a, b) for a, b in zip(pi0, learner.policy.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(q0, learner.q.parameters()))
    learner.update(batch)  # the third update moves the actor
    assert not all(torch.equal(a, b) for a, b in zip(pi0, learner.policy.parameters()))
