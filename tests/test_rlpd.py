"""The RLPD agent: the averaged policy (published, persisted, restored) and the actor warm-up."""

from __future__ import annotations

from dataclasses import replace

import torch

from hil.config import LearnerConfig
from hil.learner.rlpd import RLPDAgent


def _batch(n: int = 32, d: int = 6, a: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(n, d, generator=g), "action": torch.rand(n, a, generator=g) * 2 - 1,
            "reward": torch.randn(n, generator=g), "next_obs": torch.randn(n, d, generator=g),
            "terminated": torch.zeros(n)}


def test_the_published_policy_is_the_actor_unless_averaging_is_on():
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1)
    plain = RLPDAgent(6, 2, cfg)
    assert plain.published_policy is plain.actor
    avg = RLPDAgent(6, 2, replace(cfg, policy_ema=0.1))
    assert avg.published_policy is not avg.actor


def test_the_average_trails_the_actor_by_its_rate_and_survives_a_restart():
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1, policy_ema=0.1)
    agent = RLPDAgent(6, 2, cfg)
    before = [p.detach().clone() for p in agent.policy_ema.parameters()]
    agent.update(lambda: _batch(seed=agent.critic_updates))
    after_actor = list(agent.actor.parameters())
    for b, p, ema in zip(before, after_actor, agent.policy_ema.parameters()):
        assert torch.allclose(ema, b + 0.1 * (p - b), atol=1e-6)  # one lerp step of rate 0.1
    assert any(not torch.equal(p, ema) for p, ema in zip(after_actor, agent.policy_ema.parameters()))
    tensors, meta = agent.state_tensors()
    resumed = RLPDAgent(6, 2, cfg, seed=5)
    resumed.load_state_tensors(tensors, meta)
    for ema, back in zip(agent.policy_ema.parameters(), resumed.policy_ema.parameters()):
        assert torch.equal(ema, back)
    # A state saved without the average (averaging switched on later) starts it from the actor.
    plain_tensors, plain_meta = RLPDAgent(6, 2, replace(cfg, policy_ema=0.0)).state_tensors()
    late = RLPDAgent(6, 2, cfg, seed=7)
    late.load_state_tensors(plain_tensors, plain_meta)
    for p, ema in zip(late.actor.parameters(), late.policy_ema.parameters()):
        assert torch.equal(p, ema)


def test_the_actor_waits_for_its_warmup_of_critic_updates():
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=2, actor_warmup_updates=4)
    agent = RLPDAgent(6, 2, cfg)
    start = [p.detach().clone() for p in agent.actor.parameters()]
    critic_start = [p.detach().clone() for p in agent.critic.parameters()]
    out = agent.update(lambda: _batch(seed=agent.critic_updates))  # 2 critic updates: still warming up
    assert "actor_loss" not in out and "critic_loss" in out
    assert all(torch.equal(a, b) for a, b in zip(start, agent.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic_start, agent.critic.parameters()))
    out = agent.update(lambda: _batch(seed=agent.critic_updates))  # 4 critic updates: the actor moves
    assert "actor_loss" in out
    assert any(not torch.equal(a, b) for a, b in zip(start, agent.actor.parameters()))


def test_the_critic_bootstraps_with_the_batch_discount():
    """discount 0 (as a k-step row with nothing left to bootstrap would carry) fits Q to the reward."""
    cfg = replace(LearnerConfig(), hidden=(32, 32), batch_size=16, utd=1, lr=3e-3)
    agent = RLPDAgent(6, 2, cfg)
    b = _batch(n=16) | {"discount": torch.zeros(16)}
    for _ in range(400):
        agent.critic_step(b)
    q = agent._q(agent.critic, b["obs"], b["action"]).mean(0)
    assert torch.allclose(q, b["reward"], atol=0.1)
    b["discount"] = torch.full((16,), 0.95)
    assert agent.critic_step(b) > 10 * agent.critic_step(b | {"discount": torch.zeros(16)})
