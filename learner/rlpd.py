"""RLPD: SAC with a LayerNorm critic ensemble, random-subset target minimum, high UTD.

Shapes: B = batch, D = obs size, A = action size, E = ensemble size.
One `update` call = `utd` critic updates (each on a fresh batch) then one actor and
temperature update, as in RLPD. Target entropy −|A|/2.

With `policy_ema` > 0 the agent also keeps an exponential moving average of the actor's
weights (rate `policy_ema` per actor update) and that average is the published policy:
SAC's actor wanders between updates (success of single checkpoints rose and fell by
0.1–0.2 between neighbouring milestones), the average moves smoothly.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from hil.camera_heads import CameraHeads, CameraLayout
from hil.config import LearnerConfig
from hil.learner.adam_step import LeanAdamStep
from hil.learner.compiled import CompiledLoss
from hil.learner.gemm import BACKENDS, GemmChoice, choose_gemm, for_compile, limit_openblas_threads
from hil.policy import PolicyNet

__all__ = ["EnsembleCritic", "RLPDAgent", "Batch"]

Batch = dict[str, torch.Tensor]  # obs (B,D), action (B,A), reward (B,), next_obs (B,D), terminated (B,),
#                                 and optionally discount (B,): γ^k for a k-step return (else γ)


class EnsembleCritic(nn.Module):
    """E independent Q(s, a) MLPs evaluated as one batched matmul chain: → (E, B)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], ensemble: int, layer_norm: bool,
                 camera_layout: CameraLayout | None = None) -> None:
        super().__init__()
        # each member's own learned head per camera (hil.camera_heads) before its MLP
        self.camera_heads = CameraHeads(camera_layout, ensemble) if camera_layout is not None else None
        sizes = [(obs_dim if camera_layout is None else camera_layout.out_dim) + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.ln_scale = nn.ParameterList()
        self.ln_shift = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = torch.empty(ensemble, fan_in, fan_out)
            for e in range(ensemble):
                nn.init.kaiming_uniform_(w[e].T, a=5 ** 0.5)  # nn.Linear's default init, per member
            bound = 1 / fan_in ** 0.5
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.empty(ensemble, 1, fan_out).uniform_(-bound, bound)))
            if i < len(hidden):
                self.ln_scale.append(nn.Parameter(torch.ones(ensemble, 1, fan_out)))
                self.ln_shift.append(nn.Parameter(torch.zeros(ensemble, 1, fan_out)))
        self.layer_norm = layer_norm
        self.ensemble = ensemble
        self.baddbmm = torch.baddbmm  # or hil.learner.gemm's OpenBLAS products (learner.gemm)

    def forward(self, obs_n: torch.Tensor, action: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """Q of every member (E, B), or of `members` only (M,) → (M, B): the target's random
        subset needs no more."""
        pick = (lambda p: p) if members is None else (lambda p: p[members])  # noqa: E731
        n = self.ensemble if members is None else members.shape[0]
        if self.camera_heads is None:
            x = torch.cat([obs_n, action], -1).unsqueeze(0).expand(n, -1, -1)
        else:
            obs_h = self.camera_heads(obs_n.unsqueeze(0).expand(n, -1, -1), members)
            x = torch.cat([obs_h, action.unsqueeze(0).expand(n, -1, -1)], -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = self.baddbmm(pick(b), x, pick(w))
            if i < last:
                if self.layer_norm:  # per-member affine in one op (E, 1, H): fewer passes over (E, B, H)
                    x = torch.addcmul(pick(self.ln_shift[i]), nn.functional.layer_norm(x, x.shape[-1:]),
                                      pick(self.ln_scale[i]))
                x = torch.relu(x)
        return x.squeeze(-1)


class RLPDAgent:
    def __init__(self, obs_dim: int, act_dim: int, cfg: LearnerConfig, seed: int = 0,
                 camera_layout: CameraLayout | None = None) -> None:
        """`camera_layout`: image observations, each camera's features through a learned head
        in the actor and in every critic member (hil.camera_heads)."""
        torch.manual_seed(seed)
        self.cfg = cfg
        self.obs_dim = obs_dim
        self.actor = PolicyNet(obs_dim, act_dim, cfg.hidden, cfg.init_log_std, camera_layout)
        self.critic = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.ensemble, cfg.layer_norm, camera_layout)
        self.target = EnsembleCritic(obs_dim, act_dim, cfg.hidden, cfg.ensemble, cfg.layer_norm, camera_layout)
        self.target.load_state_dict(self.critic.state_dict())
        self.policy_ema = copy.deepcopy(self.actor) if cfg.policy_ema > 0 else None
        self.log_alpha = nn.Parameter(torch.tensor(float(np.log(cfg.init_temperature))))
        # The fused kernel: one pass per parameter instead of a dozen small ops (torch's CPU default
        # is the per-op loop).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, fused=True)
        # The same kernel on the same state, without Optimizer.step's Python (~7 % of an update)
        self._actor_step, self._critic_step, self._alpha_step = (
            LeanAdamStep(self.actor_opt), LeanAdamStep(self.critic_opt), LeanAdamStep(self.alpha_opt))
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.target.parameters())
        self.act_dim = act_dim
        params = lambda: [*self.actor.parameters(), *self.critic.parameters(), self.log_alpha]  # noqa: E731
        self._loss_params = params
        self.gemm = self._choose_gemm()
        variant = f"gemm={self.gemm.name}"
        self.critic_loss = CompiledLoss(self._critic_loss, "critic", cfg.compile, params, cfg.compile_min_speedup, variant)
        self.actor_loss = CompiledLoss(self._actor_loss, "actor", cfg.compile, params, cfg.compile_min_speedup, variant)
        self.target_entropy = -act_dim / 2.0
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.critic_updates = 0

    def _choose_gemm(self) -> GemmChoice:
        """learner.gemm, with "auto" timed on one critic forward-and-backward at the block's sizes
        (inputs from a generator of its own: the agent's random streams are untouched). With
        `compile`, "auto" is torch's: inductor fuses around aten's batched matmul, but OpenBLAS's
        products are opaque calls it cannot trace (a block that took them, 1 % faster eager,
        measured its compiled losses 0.88x eager and ran eager at 120 updates/s instead of 160)."""
        if self.cfg.compile and self.cfg.gemm == "auto":
            self.critic.baddbmm = self.target.baddbmm = BACKENDS["torch"]
            return GemmChoice("torch", "auto", {})
        if self.cfg.gemm != "torch":
            limit_openblas_threads(torch.get_num_threads())
        inputs = self._stand_in_critic_inputs(torch.Generator().manual_seed(12345))

        def forward_backward(fn) -> None:
            self.critic.baddbmm = self.target.baddbmm = fn
            self._critic_loss(*inputs).backward()
            for p in self._critic_params:
                p.grad = None

        choice = choose_gemm(self.cfg.gemm, forward_backward)
        chosen = BACKENDS[choice.name]
        self.critic.baddbmm = self.target.baddbmm = for_compile(chosen) if self.cfg.compile else chosen
        return choice

    def _stand_in_critic_inputs(self, g: torch.Generator) -> tuple[torch.Tensor | None, ...]:
        """The critic loss's inputs at the batch's shapes and dtypes (`critic_inputs`), drawn
        from `g`: the agent's own random streams are untouched."""
        n, d = self.cfg.batch_size, self.obs_dim
        return (torch.randn(n, d, generator=g), torch.rand(n, self.act_dim, generator=g) * 2 - 1,
                torch.randn(n, generator=g), torch.randn(n, d, generator=g), torch.full((n,), self.cfg.gamma),
                None if self.cfg.subset >= self.cfg.ensemble else torch.arange(self.cfg.subset),
                torch.randn(n, self.act_dim, generator=g))

    @property
    def compiles(self) -> bool:
        """Whether a loss still owes its first compiled call (compilation, probe, timing)."""
        return any(loss.active and not loss.probed for loss in (self.critic_loss, self.actor_loss))

    def warm_up(self) -> None:
        """Compile, probe and time both losses now, on stand-in inputs of the batch's shapes, so
        that the first update does not wait for it (the learner runs this while the actors start:
        20-45 s on a 2-core host). No weight, optimizer state, gradient or random stream changes."""
        if not self.compiles:
            return
        g = torch.Generator().manual_seed(54321)
        critic_in = self._stand_in_critic_inputs(g)
        self.critic_loss(*critic_in)
        self._with_critic_frozen(lambda: self.actor_loss(critic_in[0], torch.randn(critic_in[0].shape[0], self.act_dim,
                                                                                  generator=g)))
        for p in self._loss_params():
            p.grad = None

    def _with_critic_frozen(self, fn: Callable[[], Any]) -> Any:
        """fn() with the critic's weights out of autograd: the actor's loss needs dQ/da only."""
        for p in self._critic_params:
            p.requires_grad_(False)
        try:
            return fn()
        finally:
            for p in self._critic_params:
                p.requires_grad_(True)

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.actor.set_normalization(mean, std)
        if self.policy_ema is not None:
            self.policy_ema.set_normalization(mean, std)

    @property
    def published_policy(self) -> PolicyNet:
        """What actors run and checkpoints hold: the averaged actor when `policy_ema` > 0."""
        return self.policy_ema if self.policy_ema is not None else self.actor

    def _q(self, net: EnsembleCritic, obs: torch.Tensor, action: torch.Tensor,
           members: torch.Tensor | None = None) -> torch.Tensor:
        return net(self.actor.normalize(obs), action, members)

    # The two losses are pure functions of tensors (noise and the target subset drawn outside),
    # so that torch.compile can take them whole and eager and compiled agree on a fixed batch.
    def _critic_loss(self, obs, action, reward, next_obs, bootstrap, subset, noise) -> torch.Tensor:
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(next_obs, noise)
            q_min = self._q(self.target, next_obs, next_a, subset).min(0).values  # (B,)
            y = reward + bootstrap * (q_min - self.log_alpha.exp() * next_logp)
        q = self._q(self.critic, obs, action)  # (E, B)
        return ((q - y.unsqueeze(0)) ** 2).mean()

    def _actor_loss(self, obs, noise) -> tuple[torch.Tensor, torch.Tensor]:
        a, logp = self.actor.sample(obs, noise)
        q = self._q(self.critic, obs, a).mean(0)
        return (self.log_alpha.exp().detach() * logp - q).mean(), logp

    def critic_inputs(self, b: Batch) -> tuple[torch.Tensor | None, ...]:
        """The critic loss's inputs for batch b: the batch, the bootstrap weight γ^k·(1 − done)
        (B,), the target subset (subset,) or None for all members, and the next action's noise
        (B, A)."""
        discount = b.get("discount")
        discount = torch.full_like(b["reward"], self.cfg.gamma) if discount is None else discount
        subset = torch.randperm(self.cfg.ensemble, generator=self.generator)[: self.cfg.subset]
        if self.cfg.subset >= self.cfg.ensemble:
            subset = None  # every member: the same minimum, without copying their weights
        noise = torch.randn(b["next_obs"].shape[0], self.act_dim)
        return b["obs"], b["action"], b["reward"], b["next_obs"], discount * (1.0 - b["terminated"]), subset, noise

    def critic_step(self, b: Batch) -> torch.Tensor:
        """One critic update on batch b; returns its loss (a 0-d tensor: read once per update)."""
        loss = self.critic_loss(*self.critic_inputs(b))
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._critic_step.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.cfg.tau)
        self.critic_updates += 1
        return loss.detach()

    def actor_step(self, b: Batch) -> dict[str, float]:
        alpha = self.log_alpha.exp().item()  # the temperature the loss below uses
        actor_loss, logp = self._with_critic_frozen(
            lambda: self.actor_loss(b["obs"], torch.randn(b["obs"].shape[0], self.act_dim)))
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self._actor_step.step()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self._alpha_step.step()
        if self.policy_ema is not None:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.policy_ema.parameters()), list(self.actor.parameters()),
                                     self.cfg.policy_ema)
        loss, mean_logp = actor_loss.item(), logp.mean().item()
        # Q(s, π(s)), the ensemble's mean on the batch: the loss is mean(α·log π − Q)
        return {"actor_loss": loss, "alpha": self.log_alpha.exp().item(), "entropy": -mean_logp,
                "q_policy": alpha * mean_logp - loss}

    def update(self, sample: Callable[[], Batch]) -> dict[str, float]:
        """`utd` critic updates, then one actor/temperature update; each on a fresh batch.

        The actor waits until the critic has had `actor_warmup_updates` updates."""
        losses = [self.critic_step(sample()) for _ in range(self.cfg.utd)]
        out = self.actor_step(sample()) if self.critic_updates >= self.cfg.actor_warmup_updates else {}
        out["critic_loss"] = float(torch.stack(losses).mean())
        return out

    # -- persistence: every tensor to safetensors, every scalar to JSON -------------------------
    def _modules(self) -> list[tuple[str, nn.Module]]:
        mods: list[tuple[str, nn.Module]] = [("actor", self.actor), ("critic", self.critic), ("target", self.target)]
        return mods + ([("policy_ema", self.policy_ema)] if self.policy_ema is not None else [])

    def state_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        tensors: dict[str, np.ndarray] = {}
        meta: dict[str, Any] = {"critic_updates": self.critic_updates, "generator": self.generator.get_state().tolist()}
        for name, mod in self._modules():
            for k, v in mod.state_dict().items():
                tensors[f"{name}.{k}"] = v.detach().cpu().numpy().copy()
        tensors["log_alpha"] = self.log_alpha.detach().numpy().reshape(1).copy()
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt), ("alpha_opt", self.alpha_opt)):
            sd = opt.state_dict()
            meta[name] = json.dumps(sd["param_groups"])
            for idx, st in sd["state"].items():
                for k, v in st.items():
                    tensors[f"{name}.{idx}.{k}"] = v.detach().cpu().numpy().reshape(-1).copy() if k == "step" \
                        else v.detach().cpu().numpy().copy()
        return tensors, meta

    def load_state_tensors(self, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        for name, mod in self._modules():
            prefix = f"{name}."
            if name == "policy_ema" and not any(k.startswith(prefix) for k in tensors):
                mod.load_state_dict(self.actor.state_dict())  # a state saved before the average was on
                continue
            mod.load_state_dict({k[len(prefix):]: torch.from_numpy(v.copy()) for k, v in tensors.items()
                                 if k.startswith(prefix)}, strict=True)
        with torch.no_grad():
            self.log_alpha.copy_(torch.from_numpy(tensors["log_alpha"].copy())[0])
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt), ("alpha_opt", self.alpha_opt)):
            state: dict[int, dict[str, torch.Tensor]] = {}
            prefix = f"{name}."
            for k, v in tensors.items():
                if k.startswith(prefix) and k.count(".") == 2:
                    _, idx, key = k.split(".")
                    t = torch.from_numpy(v.copy())
                    state.setdefault(int(idx), {})[key] = t.reshape(()) if key == "step" else t
            opt.load_state_dict({"state": state, "param_groups": json.loads(meta[name])})
        self.critic_updates = int(meta["critic_updates"])
        self.generator.set_state(torch.tensor(meta["generator"], dtype=torch.uint8))
