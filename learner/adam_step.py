"""`torch.optim.Adam(fused=True)`'s update without the Python around it.

`Optimizer.step` spent ~280 µs a call on bookkeeping around a ~70 µs fused kernel (torch
profiler, AMD EPYC family 25 model 1, one thread), and the learner calls it six times per
update (four critic steps, the actor, the temperature): ~7 % of its time. `LeanAdamStep`
calls the same kernel (`torch._fused_adam_`) on the optimizer's own state tensors, so the
numbers are the same to the bit (tested) and `state_dict()` / `load_state_dict()` and the
checkpoints are unchanged. The optimizer's own `step` still runs where the lean path does not
apply: its first step (the state does not exist yet), after `load_state_dict` (new state
tensors), a parameter without a gradient, or options the kernel call here does not pass.
"""

from __future__ import annotations

import torch

__all__ = ["LeanAdamStep"]


class LeanAdamStep:
    """`step()` = `opt.step()` for a single-group fused Adam without amsgrad, maximize or
    weight decay; anything else goes to `opt.step()`."""

    def __init__(self, opt: torch.optim.Adam) -> None:
        self.opt = opt
        group = opt.param_groups[0]
        self.params: list[torch.Tensor] = list(group["params"])
        self.applies = (len(opt.param_groups) == 1 and bool(group.get("fused")) and not group["amsgrad"]
                        and not group["maximize"] and group["weight_decay"] == 0 and not group["differentiable"]
                        and not group["capturable"] and not group.get("decoupled_weight_decay", False))
        self._first_state: dict | None = None  # the first parameter's state dict the lists were taken from
        self._exp_avgs: list[torch.Tensor] = []
        self._exp_avg_sqs: list[torch.Tensor] = []
        self._steps: list[torch.Tensor] = []

    def _lists_current(self) -> bool:
        state = self.opt.state.get(self.params[0])
        if state is None or "exp_avg" not in state:
            return False
        if state is not self._first_state:  # a first step or a load_state_dict since: take them again
            states = [self.opt.state[p] for p in self.params]
            self._exp_avgs = [s["exp_avg"] for s in states]
            self._exp_avg_sqs = [s["exp_avg_sq"] for s in states]
            self._steps = [s["step"] for s in states]
            self._first_state = state
        return True

    def step(self) -> None:
        grads = [p.grad for p in self.params]
        if not self.applies or any(g is None for g in grads) or not self._lists_current():
            self.opt.step()
            return
        group = self.opt.param_groups[0]
        beta1, beta2 = group["betas"]
        with torch.no_grad():
            torch._foreach_add_(self._steps, 1)
            torch._fused_adam_(self.params, grads, self._exp_avgs, self._exp_avg_sqs, [], self._steps,
                               amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=0.0,
                               eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)
