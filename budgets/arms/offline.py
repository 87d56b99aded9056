"""Offline refinement: IQL and CQL on fixed data (an arm's sources), no new interaction.

The losses are TorchRL's (`IQLLoss`, `CQLLoss`, `SoftUpdate`), maintained beside torch 2.13
and gymnasium 1.4 (d3rlpy pins gymnasium 1.0, so it cannot share the environment). The
actor is hil's own `PolicyNet` behind TorchRL's tanh-normal head, so the result is an
ordinary hil policy file the actors and the support audit read like any checkpoint.

Data: (N, D) observations in the learner's space, (N, A) actions in [-1, 1], rewards
(N,), terminal flags (N,); see `hil.budgets.arms.sources.load_sources`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from hil.policy import PolicyNet

__all__ = ["OfflineResult", "train_offline"]


class _LocScale(nn.Module):
    """PolicyNet → (loc, scale) for TorchRL's TanhNormal: the same tanh-Gaussian as the actor's."""

    def __init__(self, net: PolicyNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(obs)
        return mu, log_std.exp()


class _Critic(nn.Module):
    """Q(s, a) or V(s) on normalized observations: (B, D) [, (B, A)] → (B, 1)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        layers, last = [], in_dim
        for h in hidden:
            layers += [nn.Linear(last, h), nn.ReLU()]
            last = h
        self.mlp = nn.Sequential(*layers, nn.Linear(last, 1))
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, obs: torch.Tensor, *action: torch.Tensor) -> torch.Tensor:
        x = ((obs - self.mean) / self.std).clamp(-10.0, 10.0)
        return self.mlp(torch.cat([x, *action], -1))


@dataclass(frozen=True)
class OfflineResult:
    method: str
    net: PolicyNet
    steps: int
    transitions: int
    final_losses: dict
    wall_s: float
    # The critic's loss (Q, plus V for IQL or the conservative penalty for CQL), mean per twentieth of the steps: the curve the
    # competence check reads to see that the step budget sufficed.
    loss_curve: tuple[float, ...] = ()


def _modules(obs_dim: int, act_dim: int, hidden: tuple[int, ...], mean: np.ndarray, std: np.ndarray):
    from torchrl.data import Bounded
    from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

    net = PolicyNet(obs_dim, act_dim, hidden)
    net.set_normalization(mean, std)
    m, s = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32)
    actor = ProbabilisticActor(TensorDictModule(_LocScale(net), in_keys=["observation"], out_keys=["loc", "scale"]),
                               in_keys=["loc", "scale"], distribution_class=TanhNormal,
                               distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=False,
                               spec=Bounded(-1.0, 1.0, (act_dim,)))
    q = ValueOperator(_Critic(obs_dim + act_dim, hidden, m, s), in_keys=["observation", "action"])
    v = ValueOperator(_Critic(obs_dim, hidden, m, s), in_keys=["observation"])
    return net, actor, q, v


def _loss(method: str, actor, q, v, gamma: float, act_dim: int):
    from torchrl.data import Bounded
    from torchrl.objectives import CQLLoss, IQLLoss

    if method == "iql":
        loss = IQLLoss(actor, q, v, num_qvalue_nets=2, loss_function="l2", temperature=3.0, expectile=0.7)
    elif method == "cql":
        # num_random 4 (TorchRL's default 10): the CQL penalty's sampled actions are most of its cost on CPU.
        loss = CQLLoss(actor, q, loss_function="l2", action_spec=Bounded(-1.0, 1.0, (act_dim,)), min_q_weight=5.0,
                       num_random=4, temperature=1.0, with_lagrange=False)
    else:
        raise ValueError(f"unknown offline method {method!r} (iql, cql)")
    loss.make_value_estimator(gamma=gamma)
    return loss


def train_offline(method: str, data: dict[str, np.ndarray], steps: int, batch_size: int = 256,
                  hidden: tuple[int, ...] = (128, 128), gamma: float = 0.99, lr: float = 3e-4, seed: int = 0,
                  progress=None, train_rows: np.ndarray | None = None) -> OfflineResult:
    """`steps` gradient steps of IQL or CQL on fixed arrays (only `train_rows` of them when given,
    so that a matched BC can share the split); raises ValueError on a dataset smaller than a batch."""
    from torchrl.objectives import SoftUpdate

    if train_rows is not None:
        data = {k: v[train_rows] for k, v in data.items()}
    obs, act = data["obs"].astype(np.float32), np.clip(data["action"], -0.999, 0.999).astype(np.float32)
    n = len(obs)
    if n < batch_size:
        raise ValueError(f"offline dataset of {n} transitions is smaller than one batch of {batch_size}")
    if not all(np.isfinite(data[k]).all() for k in ("obs", "action", "reward", "next_obs")):
        raise ValueError("offline dataset holds NaN/inf values")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net, actor, q, v = _modules(obs.shape[1], act.shape[1], tuple(hidden), obs.mean(0), obs.std(0) + 1e-3)
    loss = _loss(method, actor, q, v, gamma, act.shape[1])
    target = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    done = torch.as_tensor(data["terminated"], dtype=torch.bool).unsqueeze(-1)
    table = TensorDict({"observation": torch.from_numpy(obs), "action": torch.from_numpy(act),
                        "next": {"observation": torch.from_numpy(data["next_obs"].astype(np.float32)),
                                 "reward": torch.as_tensor(data["reward"], dtype=torch.float32).unsqueeze(-1),
                                 "done": done, "terminated": done}}, batch_size=[n])
    t0 = time.perf_counter()
    last: dict = {}
    window, curve, critic = max(1, steps // 20), [], []
    for step in range(steps):
        batch = table[torch.from_numpy(rng.integers(0, n, batch_size))]
        out = loss(batch)
        # CQL's "loss_actor_bc" is TorchRL's optional BC warm-up term: the standard CQL leaves it out.
        total = sum(val for key, val in out.items() if key.startswith("loss_") and key != "loss_actor_bc")
        if not torch.isfinite(total):
            raise ValueError(f"{method} diverged at step {step} (loss {float(total)})")
        opt.zero_grad()
        total.backward()
        opt.step()
        target.step()
        critic.append(sum(float(val.detach()) for key, val in out.items() if key in ("loss_qvalue", "loss_value", "loss_cql")))
        if len(critic) == window:
            curve.append(float(np.mean(critic)))
            critic = []
        if progress and (step + 1) % max(1, steps // 10) == 0:
            last = {k: float(val.detach()) for k, val in out.items() if k.startswith("loss_")}
            progress(step + 1, steps, last)
    net.eval()
    return OfflineResult(method, net, steps, n, last, time.perf_counter() - t0, tuple(curve))
