"""``l2``: every weight of the actor held towards where the last task left it.

At each task's end (not the last) the actor's weights ``theta*`` are kept and each weight's importance ``w`` grows
by 1 for the task, if the task acts through it (every weight but the other positions' log-std rows); every later
step adds the gradient of ``coef * sum_i w_i (theta_i - theta*_i)^2`` after PPO's gradient is clipped (Continual
World's L2 regulariser, Wołczyk et al. 2021).
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.methods import option, register_method
from vcrl.methods._actor import Quadratic, actor_parameters


@register_method
class L2(Quadratic):
    """Every weight equally important: 1 per earlier task that acts through it."""

    name = "l2"
    summary = "a penalty towards the weights at each task's end"

    @dataclass(frozen=True)
    class Options:
        coef: float = option(
            1e5, "the penalty's coefficient.", "Continual World's L2, Wołczyk et al. 2021, for SAC", minimum=0
        )

    def task_importance(self, k, observations):
        import torch

        from vcrl.models.regularisers import flat

        ones = []
        for name, p in actor_parameters(self.policy):
            one = torch.ones_like(p.detach())
            if name == "log_std" and p.ndim == 2:  # a row per position: task k acts through row k only
                one[torch.arange(len(p)) != k] = 0.0
            ones.append(one)
        return flat(ones)
