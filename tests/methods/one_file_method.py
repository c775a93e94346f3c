"""A method that exists only in the test suite: memory aware synapses (MAS, Aljundi et al. 2018).

``tests/methods/test_method_registry.py`` copies this file, alone, into a copy of ``vcrl/methods/`` and drives the
command line with it: adding a continual-RL method is adding one file. Like L2 and EWC it is a quadratic penalty
towards the weights at the end of the last task; its importance is MAS's, the mean over states of the absolute
gradient of the squared norm of the policy's output (here the action means),
``Omega_i = mean_s |d ||mu(s)||^2 / d theta_i|``, which needs no reward and no labels.
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.methods import option, register_method
from vcrl.methods._actor import Quadratic, action_means_module, actor_parameters


@register_method
class MAS(Quadratic):
    """Each weight as important as the policy's output is sensitive to it on the earlier tasks' states."""

    name = "mas"
    summary = "a penalty weighted by the output's sensitivity"

    @dataclass(frozen=True)
    class Options:
        coef: float = option(1e4, "the penalty's coefficient.", "Continual World's MAS, Wołczyk et al. 2021", minimum=0)
        states: int = option(
            2560, "states of each finished task the importance is averaged over.", "as EWC's", minimum=1
        )

    def task_states(self, k: int) -> int:
        return self.options.states if k < self.num_tasks - 1 else 0

    def task_importance(self, k, observations):
        import torch
        from torch.func import functional_call, grad, vmap

        from vcrl.models.regularisers import flat

        named = actor_parameters(self.policy)
        module = action_means_module(self.policy)

        def squared_norm(weights: dict, obs: torch.Tensor) -> torch.Tensor:
            return (functional_call(module, weights, (obs[None],)) ** 2).sum()

        weights = {f"policy.{n}": p.detach() for n, p in named}
        per_state = vmap(grad(squared_norm), in_dims=(None, 0))(weights, observations)  # name -> (N, *shape)
        return flat(per_state[f"policy.{n}"].abs().mean(0) for n, _ in named)
