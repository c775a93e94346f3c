"""``ewc``: elastic weight consolidation (Kirkpatrick et al. 2017) with the Gaussian policy's Fisher, as Continual
World computes it (Wołczyk et al. 2021).

At each task's end (not the last) the actor's weights ``theta*`` are kept and each weight's importance grows by the
task's diagonal Fisher of the policy,
``F_i = E_s sum_a [(d mu_a / d theta_i)^2 + 2 (d sigma_a / d theta_i)^2] / sigma_a^2``, clipped below at 1e-5, over
``states`` states of one fresh episode of every instance under the task's final policy; every later step adds the
gradient of ``coef * sum_i w_i (theta_i - theta*_i)^2`` after PPO's gradient is clipped. With the
state-independent log-std ``l_a`` of this actor, ``d sigma_a / d l_a = sigma_a``: a log-std's Fisher is 2; a
per-position row's, ``l_{k,a}``, is 2 times the share of the states at position ``k``
(``d sigma_a / d l_{k,a} = onehot_k sigma_a``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from vcrl.methods import option, register_method
from vcrl.methods._actor import Quadratic, action_log_stds, action_means_module, actor_parameters

if TYPE_CHECKING:
    import torch
    from torch import nn

FISHER_FLOOR = 1e-5  # Continual World clips each weight's Fisher from below


@register_method
class EWC(Quadratic):
    """Each weight as important as the policy's Fisher on the earlier tasks' states says."""

    name = "ewc"
    summary = "a penalty weighted by the policy's Fisher"

    @dataclass(frozen=True)
    class Options:
        coef: float = option(
            1e4, "the penalty's coefficient.", "Continual World's EWC, Wołczyk et al. 2021, for SAC", minimum=0
        )
        states: int = option(
            2560,
            "states of each finished task the Fisher is averaged over.",
            "Continual World's 10 batches of 256",
            minimum=1,
            recorded_as="fisher_states",
        )

    def task_states(self, k: int) -> int:
        return self.options.states if k < self.num_tasks - 1 else 0

    def task_importance(self, k, observations):
        return gaussian_fisher(self.policy, observations)


def gaussian_fisher(policy: nn.Module, observations: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """The diagonal Fisher of the Gaussian policy over ``observations``, as one flat vector over
    ``actor_parameters``: the mean over states of ``sum_a (d mu_a / d theta)^2 / sigma_a^2``, 2 for each log-std,
    clipped below at ``FISHER_FLOOR`` (Continual World's EWC)."""
    import torch
    from torch.func import functional_call, jacrev, vmap

    from vcrl.models.regularisers import flat

    named = actor_parameters(policy)
    means = {f"policy.{n}": p.detach() for n, p in named if n != "log_std"}
    log_std = policy.log_std.detach()
    per_position = log_std.ndim == 2  # PositionStdActorCritic: a row per position, chosen by the one-hot
    module = action_means_module(policy)

    def mu(weights: dict, obs: torch.Tensor) -> torch.Tensor:
        return functional_call(module, weights, (obs[None],))[0]

    total = {n: torch.zeros_like(p) for n, p in means.items()}
    for batch in observations.split(chunk):
        jac = vmap(jacrev(mu), in_dims=(None, 0))(means, batch)  # name -> (B, 3, *shape)
        with torch.no_grad():  # (B, 3): each state's sigma_a^2
            sigma2 = torch.exp(2 * action_log_stds(policy, batch))
        for n, g in jac.items():
            total[n] += (g**2 / sigma2.reshape(sigma2.shape + (1,) * (g.ndim - 2))).sum(dim=(0, 1))
    per_name = {n: t / len(observations) for n, t in total.items()}
    if per_position:
        share = (observations[:, -len(log_std) :] ** 2).mean(0)  # E_s onehot_k(s)^2
        per_name["policy.log_std"] = 2.0 * share[:, None].expand_as(log_std).to(log_std.dtype)
    else:
        per_name["policy.log_std"] = torch.full_like(log_std, 2.0)
    return flat(per_name[f"policy.{n}"] for n, _ in named).clamp_min(FISHER_FLOOR)
