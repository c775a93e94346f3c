"""``bc``: behaviour cloning of the earlier tasks' policies (the cloning term of CLEAR, Rolnick et al. 2019, and of
ClonEx, Wołczyk et al. 2022).

At each task's end (not the last) ``states`` states of it (those EWC's Fisher would average over) are kept with the
policy's Gaussian at each, ``N(mu_old(s), sigma_old(s))``; every later step adds, after PPO's gradient is clipped,
the gradient of ``coef * mean_s sum_a [log(sigma_a / sigma_old_a) + (sigma_old_a^2 + (mu_old_a - mu_a)^2) /
(2 sigma_a^2) - 1/2]``, the KL from the kept policy to the current one, over ``batch`` kept states drawn with the
agent's seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from vcrl.methods import Method, option, register_method
from vcrl.methods._actor import action_log_stds, action_means, actor_weights, add_gradient

if TYPE_CHECKING:
    import torch


@register_method
class Cloning(Method):
    """Behaviour cloning of the earlier tasks' policies on states kept from them."""

    name = "bc"
    summary = "clone the earlier tasks' policies on states kept from them"

    @dataclass(frozen=True)
    class Options:
        coef: float = option(
            1.0,
            "the cloning term's coefficient.",
            "the initial KL weight of PPO's adaptive-KL variant, Schulman et al. 2017: the loss's own scale",
            minimum=0,
        )
        states: int = option(
            2560,
            "states kept of each finished task.",
            "EWC's Fisher states: Continual World's 10 batches of 256",
            minimum=1,
            recorded_as="fisher_states",
        )
        batch: int = option(
            250, "kept states the term is averaged over at each step.", "PPO's minibatch, thesis Table 4.5", minimum=1
        )

    def __init__(self, num_tasks: int, options=None, seed: int = 0):
        import torch

        super().__init__(num_tasks, options, seed)
        self.kept: dict[str, torch.Tensor] = {}  # states, means, log_stds: every earlier task's, one after another
        self.generator = torch.Generator().manual_seed(seed)

    def task_states(self, k: int) -> int:
        return self.options.states if k < self.num_tasks - 1 else 0

    def end_task(self, k: int, observations) -> None:
        import torch

        if k >= self.num_tasks - 1:
            return  # no task comes after the last one to protect it from
        with torch.no_grad():
            fresh = {
                "states": observations,
                "means": action_means(self.policy, observations),
                "log_stds": action_log_stds(self.policy, observations),
            }
        self.kept = {n: torch.cat([self.kept[n], t]) if self.kept else t for n, t in fresh.items()}

    def penalty(self, chosen: torch.Tensor | None = None) -> torch.Tensor:
        """``coef`` times the mean KL from the kept policies to the current one over the kept states (``chosen``:
        their indices; all of them by default)."""
        import torch

        if not self.kept:
            return torch.zeros(())
        states, means, log_stds = (t if chosen is None else t[chosen] for t in self.kept.values())
        now = gaussian_kl(means, log_stds, action_means(self.policy, states), action_log_stds(self.policy, states))
        return self.options.coef * now.mean()

    def before_step(self) -> None:
        import torch

        if not self.kept:
            return
        count = len(self.kept["states"])
        chosen = torch.randint(count, (min(self.options.batch, count),), generator=self.generator)
        params = actor_weights(self.policy)
        with torch.enable_grad():
            grads = torch.autograd.grad(self.penalty(chosen.to(self.kept["states"].device)), params, allow_unused=True)
        add_gradient(params, grads)

    def state_dict(self):
        return (
            super().state_dict()
            | {f"kept.{n}": t for n, t in self.kept.items()}
            | {"generator": self.generator.get_state()}
        )

    def load_state_dict(self, state) -> None:
        super().load_state_dict(state)
        self.kept = {n[len("kept.") :]: t for n, t in state.items() if n.startswith("kept.")}
        self.generator.set_state(state["generator"])


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q):
    """(N,) ``KL(N(mean_p, exp(log_std_p)) || N(mean_q, exp(log_std_q)))`` of diagonal Gaussians, summed over the
    last dimension."""
    import torch

    var_p, var_q = torch.exp(2 * log_std_p), torch.exp(2 * log_std_q)
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5).sum(-1)
