"""The RLPD agent: the averaged policy (published, persisted, restored) and the actor warm-up."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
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


def _twins(cfg):
    """An eager and a compiled agent with the same weights."""
    eager = RLPDAgent(6, 2, replace(cfg, compile=False), seed=3)
    compiled = RLPDAgent(6, 2, replace(cfg, compile=True, compile_min_speedup=0.0), seed=3)  # kept even if slower
    tensors, meta = eager.state_tensors()
    compiled.load_state_tensors(tensors, meta)
    return eager, compiled


def _one_update_each(eager, compiled, caplog):
    """One update of each agent on the same batch and noise; the compiled one's log captured."""
    import logging

    b = _batch()
    torch.manual_seed(7)
    out_e = eager.update(lambda: b)
    with caplog.at_level(logging.WARNING, logger="hil.learner"):
        torch.manual_seed(7)
        out_c = compiled.update(lambda: b)
    return out_e, out_c


@pytest.mark.slow  # two real compilations, ~35 s: in the full suite, not the fast tier
def test_compiled_and_eager_updates_give_the_same_numbers_on_a_fixed_batch():
    import pytest

    from hil.learner.compiled import compiler_missing

    if compiler_missing():
        pytest.skip(compiler_missing())  # the fallback test below covers that machine
    cfg = replace(LearnerConfig(), hidden=(32, 32), batch_size=32, utd=2, ensemble=4, subset=2)
    eager, compiled = _twins(cfg)

    def still_compiled():
        assert compiled.critic_loss.active and compiled.actor_loss.active, compiled.critic_loss.fallback

    # The learner warms the compiled losses up before its first update (while the actors start):
    # nothing of the agent's may change, neither weights nor gradients nor a random stream.
    rng, weights = torch.get_rng_state(), [p.detach().clone() for p in compiled.critic.parameters()]
    generator = compiled.generator.get_state()
    assert compiled.compiles
    compiled.warm_up()
    assert not compiled.compiles and compiled.critic_loss.probed and compiled.actor_loss.probed
    assert torch.equal(torch.get_rng_state(), rng) and torch.equal(compiled.generator.get_state(), generator)
    assert all(torch.equal(a, b) for a, b in zip(weights, compiled.critic.parameters()))
    assert all(p.grad is None for p in [*compiled.critic.parameters(), *compiled.actor.parameters()])
    assert all(p.requires_grad for p in compiled.critic.parameters())
    _assert_same_updates(eager, compiled, steps=3, noise_seed=100, after_each=still_compiled)


def _assert_same_updates(a: RLPDAgent, b: RLPDAgent, steps: int, noise_seed: int, after_each=lambda: None) -> None:
    """`steps` updates of each agent on the same batches and noise give the same losses and
    leave the same critic and actor weights."""
    for step in range(steps):
        batch = _batch(seed=step)
        torch.manual_seed(noise_seed + step)  # the same noise for both
        out_a = a.update(lambda: batch)
        torch.manual_seed(noise_seed + step)
        out_b = b.update(lambda: batch)
        after_each()
        for k in ("critic_loss", "actor_loss", "alpha", "entropy"):
            assert abs(out_a[k] - out_b[k]) <= 1e-4 * (1 + abs(out_a[k])), (step, k, out_a[k], out_b[k])
    for (name, pa), pb in zip(a.critic.named_parameters(), b.critic.parameters()):
        assert torch.allclose(pa, pb, atol=1e-5), name
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.allclose(pa, pb, atol=1e-5)


def test_without_a_compiler_the_learner_runs_eager_with_one_warning(monkeypatch, caplog):
    import logging

    monkeypatch.setenv("PATH", "/nonexistent")  # no g++, c++ or clang++ to be found
    monkeypatch.delenv("CXX", raising=False)
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1)
    with caplog.at_level(logging.WARNING, logger="hil.learner"):
        agent = RLPDAgent(6, 2, replace(cfg, compile=True))
        out = agent.update(lambda: _batch())
    assert not agent.critic_loss.active and "no C++ compiler" in agent.critic_loss.fallback
    warnings = [r for r in caplog.records if "fell back to eager" in r.getMessage()]
    assert len(warnings) == 2 and all("\n" not in r.getMessage() for r in warnings)  # one line per loss
    assert all(v == v for v in out.values())  # the update ran (no NaN)


def test_a_compilation_that_fails_falls_back_to_eager_and_the_update_goes_on(monkeypatch, caplog):

    def broken(*args, **kwargs):
        def fails(*a, **k):
            raise RuntimeError("inductor exploded\nwith a long traceback")
        return fails

    monkeypatch.setattr(torch, "compile", broken)
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1)
    eager, compiled = _twins(cfg)
    out_e, out_c = _one_update_each(eager, compiled, caplog)
    assert not compiled.critic_loss.active and compiled.critic_loss.fallback == "RuntimeError: inductor exploded"
    assert abs(out_e["critic_loss"] - out_c["critic_loss"]) < 1e-6  # the probe left no trace in the update
    assert sum("fell back to eager" in r.getMessage() for r in caplog.records) == 2


@pytest.mark.slow  # two real compilations, ~25 s: in the full suite, not the fast tier
def test_a_first_compilation_that_fails_is_retried_once_in_a_fresh_inductor_cache(monkeypatch, tmp_path, caplog):
    """A shared inductor cache can hold kernels that no longer build; the second try, from an
    empty cache, compiles, and nothing is logged as a fallback."""
    import logging
    import os

    real_compile, calls = torch.compile, []

    def flaky(fn, **kwargs):
        calls.append(os.environ.get("TORCHINDUCTOR_CACHE_DIR"))
        if len(calls) == 1:
            def fails(*a, **k):
                raise RuntimeError("C++ compile error: 'at::vec' has not been declared")
            return fails
        return real_compile(fn, **kwargs)

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "poisoned"))
    monkeypatch.setattr(torch, "compile", flaky)
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1, compile_min_speedup=0.0)
    from hil.learner.compiled import compiler_missing

    if compiler_missing():
        import pytest
        pytest.skip(compiler_missing())
    agent = RLPDAgent(6, 2, replace(cfg, compile=True))
    with caplog.at_level(logging.WARNING, logger="hil.learner"):
        agent.critic_step(_batch())
    assert agent.critic_loss.active, agent.critic_loss.fallback
    fresh = os.environ["TORCHINDUCTOR_CACHE_DIR"]
    assert agent.critic_loss.fresh_cache == fresh and os.path.basename(fresh).startswith("hil-inductor-")
    assert calls[:3] == [str(tmp_path / "poisoned"), str(tmp_path / "poisoned"), fresh]  # critic, actor, retry
    assert not [r for r in caplog.records if "fell back" in r.getMessage()]


def test_compiled_losses_slower_than_eager_are_dropped_with_the_measured_reason(monkeypatch, tmp_path, caplog):
    import json
    import time

    from hil.learner.compiled import decisions_file

    monkeypatch.setenv("HIL_DATA_DIR", str(tmp_path))
    calls = []

    def slow(fn, **kwargs):  # a "compilation" that makes every call 20 ms slower
        def slower(*a, **k):
            calls.append(1)
            time.sleep(0.02)
            return fn(*a, **k)
        return slower

    monkeypatch.setattr(torch, "compile", slow)
    cfg = replace(LearnerConfig(), hidden=(16, 16), batch_size=32, utd=1)  # compile_min_speedup 1.05
    eager = RLPDAgent(6, 2, cfg, seed=3)
    compiled = RLPDAgent(6, 2, replace(cfg, compile=True), seed=3)  # the same weights (same seed)
    out_e, out_c = _one_update_each(eager, compiled, caplog)
    reason = compiled.critic_loss.fallback
    assert not compiled.critic_loss.active and reason.startswith("slower than needed on this machine"), reason
    assert 0 < compiled.critic_loss.speedup < 1.05 and "compile_min_speedup 1.05" in reason
    assert abs(out_e["critic_loss"] - out_c["critic_loss"]) < 1e-6  # the timing left no trace in the update
    assert sum("fell back to eager" in r.getMessage() for r in caplog.records) == 2
    # The host remembers: the next learner of these sizes never calls the compiled losses ...
    assert len(json.loads(decisions_file().read_text())) == 2 and calls
    calls.clear()
    again = RLPDAgent(6, 2, replace(cfg, compile=True), seed=3)
    _one_update_each(eager, again, caplog)
    assert not calls and not again.critic_loss.active and "measured" in again.critic_loss.fallback
    assert abs(again.critic_loss.speedup - compiled.critic_loss.speedup) < 1e-3
    # ... while other sizes are measured afresh
    other = RLPDAgent(6, 2, replace(cfg, compile=True, hidden=(8, 8)), seed=3)
    _one_update_each(RLPDAgent(6, 2, replace(cfg, hidden=(8, 8)), seed=3), other, caplog)
    assert calls and len(json.loads(decisions_file().read_text())) == 4


def test_openblas_and_torch_products_give_the_same_updates_on_a_fixed_batch():
    cfg = replace(LearnerConfig(), hidden=(32, 32), batch_size=32, utd=2, ensemble=4, subset=2, compile=False)
    mkl, blas = RLPDAgent(6, 2, replace(cfg, gemm="torch"), seed=3), RLPDAgent(6, 2, replace(cfg, gemm="openblas"), seed=3)
    assert (mkl.gemm.name, blas.gemm.name) == ("torch", "openblas")
    assert blas.critic.baddbmm is not torch.baddbmm and mkl.critic.baddbmm is torch.baddbmm
    _assert_same_updates(mkl, blas, steps=4, noise_seed=200)


def test_the_openblas_product_has_torch_gradients_for_every_input():
    from hil.learner.gemm import openblas_baddbmm

    g = torch.Generator().manual_seed(0)
    args = [torch.randn(3, 1, 5, generator=g, dtype=torch.float64, requires_grad=True),
            torch.randn(3, 4, 6, generator=g, dtype=torch.float64, requires_grad=True),
            torch.randn(3, 6, 5, generator=g, dtype=torch.float64, requires_grad=True)]
    assert torch.autograd.gradcheck(openblas_baddbmm, args)
    x = torch.randn(4, 6, generator=g).unsqueeze(0).expand(3, -1, -1)  # the critic's first layer: a stride-0 view
    w, b = torch.randn(3, 6, 5, generator=g), torch.zeros(3, 1, 5)
    assert torch.allclose(openblas_baddbmm(b, x, w), torch.baddbmm(b, x, w), atol=1e-6)


def test_the_openblas_product_stays_an_opaque_call_under_compile_and_eager_learners_skip_dynamo():
    import subprocess
    import sys

    from hil.learner.gemm import for_compile, openblas_baddbmm

    assert for_compile(torch.baddbmm) is torch.baddbmm
    opaque = for_compile(openblas_baddbmm)
    assert opaque is for_compile(openblas_baddbmm) and opaque is not openblas_baddbmm
    assert opaque._torchdynamo_disable and opaque._torchdynamo_orig_callable is openblas_baddbmm
    g = torch.Generator().manual_seed(1)
    b, x, w = torch.zeros(2, 1, 3), torch.randn(2, 4, 5, generator=g), torch.randn(2, 5, 3, generator=g)
    compiled = torch.compile(lambda b, x, w: opaque(b, x, w).tanh().sum(), backend="eager", fullgraph=False)
    assert torch.allclose(compiled(b, x, w), torch.baddbmm(b, x, w).tanh().sum(), atol=1e-5)
    # an eager learner never imports torch._dynamo (the decorator at import used to: ~1.2 s a process)
    probe = "import sys, hil.learner.process; print('torch._dynamo' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "PYTHONSAFEPATH": "1"})
    assert out.stdout.strip() == "False", out.stdout + out.stderr


def test_auto_keeps_the_faster_products_and_both_timings(caplog):
    import time

    from hil.learner.gemm import choose_gemm, openblas_baddbmm

    def slow_openblas(fn):
        time.sleep(0.004 if fn is openblas_baddbmm else 0.0)

    def slow_torch(fn):
        time.sleep(0.004 if fn is torch.baddbmm else 0.0)

    with caplog.at_level("INFO", logger="hil.learner"):
        picked = choose_gemm("auto", slow_openblas, repeats=3)
    assert picked.name == "torch" and picked.timings_ms["openblas"] >= 4.0 > picked.timings_ms["torch"]
    assert choose_gemm("auto", slow_torch, repeats=3).name == "openblas"
    assert choose_gemm("openblas", slow_openblas).timings_ms == {}  # named: nothing timed
    assert "critic products on torch" in caplog.text


def test_an_unknown_gemm_is_refused_by_the_config():
    import pytest

    from hil.config import ConfigError

    with pytest.raises(ConfigError, match="learner.gemm must be auto, torch or openblas"):
        LearnerConfig(gemm="blis")


def test_inductor_writes_vector_kernels_when_run_from_the_repository_root():
    # The repository's top-level operator/ folder shadows the standard library's `operator` in
    # inductor's ISA probe child when the root is on sys.path or is the working folder: it then
    # wrote scalar kernels, 3x slower, and the compile probe dropped them as "slower".
    import platform
    import subprocess
    import sys
    from pathlib import Path

    import pytest

    from hil.learner.compiled import compiler_missing

    if platform.machine() not in ("x86_64", "AMD64") or compiler_missing():
        pytest.skip("the x86 vector ISA probe needs x86 and a C++ compiler")
    root = Path(__file__).resolve().parent.parent
    probe = ("import sys; sys.path.insert(0, {root!r}); sys.path.insert(0, '')\n"
             "from torch._inductor.cpu_vec_isa import pick_vec_isa\n"
             "{call}\n"
             "print(pick_vec_isa())")
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONSAFEPATH", "TORCH_CUSTOM_PYTHONPATH")}
    plain = subprocess.run([sys.executable, "-c", probe.format(root=str(root), call="")], cwd=root,
                           capture_output=True, text=True, timeout=300, env=env)
    ours = subprocess.run([sys.executable, "-c", probe.format(
        root=str(root), call="from hil.learner.compiled import vector_isa; vector_isa()")], cwd=root,
        capture_output=True, text=True, timeout=300, env=env)
    assert ours.returncode == 0, ours.stderr[-2000:]
    assert "INVALID" not in ours.stdout.strip().splitlines()[-1], ours.stdout
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    if " avx2" in flags:
        assert plain.stdout.strip().splitlines()[-1] == "INVALID_VEC_ISA"  # the trap is real, not assumed


def test_a_compiled_learner_takes_torchs_products_without_timing_openblas():
    # OpenBLAS's products are opaque to inductor: a block whose "auto" chose them (1 % faster
    # eager) measured its compiled losses slower than eager and ran eager.
    agent = RLPDAgent(6, 2, replace(LearnerConfig(), hidden=(16, 16), batch_size=32, gemm="auto", compile=True))
    assert agent.gemm.name == "torch" and agent.gemm.timings_ms == {}
    eager = RLPDAgent(6, 2, replace(LearnerConfig(), hidden=(16, 16), batch_size=32, gemm="auto", compile=False))
    assert set(eager.gemm.timings_ms) == {"torch", "openblas"}  # eager still times both


def test_the_lean_adam_step_leaves_every_weight_and_moment_as_the_optimizer_does_to_the_bit():
    """`LeanAdamStep` calls Adam's fused kernel on the optimizer's own state: the same bits as
    `Optimizer.step`, also after the state is saved and loaded again (new state tensors)."""
    import numpy as np

    cfg = replace(LearnerConfig(), hidden=(32, 32), batch_size=32, utd=2, compile=False, policy_ema=0.1)
    lean, plain = RLPDAgent(6, 2, cfg, seed=3), RLPDAgent(6, 2, cfg, seed=3)
    for step in (plain._actor_step, plain._critic_step, plain._alpha_step):
        step.applies = False  # Optimizer.step itself
    assert lean._critic_step.applies and lean._actor_step.applies and lean._alpha_step.applies

    def run(agent, first):
        for i in range(first, first + 3):
            torch.manual_seed(100 + i)
            agent.update(lambda: _batch(seed=i))

    for agent in (lean, plain):
        run(agent, 0)
        tensors, meta = agent.state_tensors()
        agent.load_state_tensors(tensors, meta)  # the optimizers' state tensors are new ones now
        run(agent, 3)
    a, b = lean.state_tensors()[0], plain.state_tensors()[0]
    assert sorted(a) == sorted(b) and any("exp_avg_sq" in k for k in a)
    assert all(np.array_equal(a[k], b[k]) for k in a), [k for k in a if not np.array_equal(a[k], b[k])]
    assert int(lean.critic_opt.state[lean.critic.weights[0]]["step"]) == 12  # 6 updates × UTD 2


def test_the_deterministic_action_in_numpy_equals_torch_and_follows_every_weight_change():
    """`PolicyNet.act` (deterministic) runs on a numpy snapshot: the same action as the torch
    module, and a new snapshot after an optimizer step, a load_state_dict or a replaced tensor."""
    from hil.policy import PolicyNet

    torch.manual_seed(0)
    net = PolicyNet(33, 4, (64, 64))
    rng = np.random.default_rng(0)
    net.set_normalization(rng.normal(size=33), rng.uniform(0.1, 2.0, size=33))
    with torch.no_grad():
        net.mean.weight.mul_(100.0)  # actions well away from zero
    obs = rng.normal(size=(32, 33)).astype(np.float32) * 3.0

    def torch_action(o):
        with torch.no_grad():
            return torch.tanh(net(torch.from_numpy(o)[None])[0])[0].numpy()

    for o in obs:
        got = net.act(o)
        assert got.dtype == np.float32 and got.shape == (4,)
        np.testing.assert_allclose(got, torch_action(o), atol=2e-6)
    before = net.act(obs[0])
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    loss = net(torch.from_numpy(obs))[0].sum()
    opt.zero_grad()
    loss.backward()
    opt.step()  # in place
    np.testing.assert_allclose(net.act(obs[0]), torch_action(obs[0]), atol=2e-6)
    assert np.abs(net.act(obs[0]) - before).max() > 1e-3
    other = PolicyNet(33, 4, (64, 64))
    net.load_state_dict(other.state_dict())
    np.testing.assert_allclose(net.act(obs[1]), torch_action(obs[1]), atol=2e-6)
    net.mean.bias = torch.nn.Parameter(torch.full((4,), 0.7))  # a replaced tensor
    np.testing.assert_allclose(net.act(obs[2]), torch_action(obs[2]), atol=2e-6)
    with pytest.raises(ValueError, match=r"observation of shape \(5,\), the policy reads \(33,\)"):
        net.act(np.zeros(5, np.float32))
