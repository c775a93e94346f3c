"""What the methods share: the actor's parameters they protect, its Gaussian's means and log-stds, and the quadratic
penalty towards the weights at the end of the last task (L2's, EWC's; a new importance is a subclass).

Only the actor is protected, as Continual World protects it: the shared trunk, the policy head, the action layer
and the log-stds; the value head learns freely (it only serves training). A sequence agent has a log-std row per
position (``vcrl.models.policy.PositionStdActorCritic``): row ``k`` acts only on task ``k``'s states, so only task
``k`` makes it important. Torch is imported inside the functions, so that the registry loads without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vcrl.methods import Method

if TYPE_CHECKING:
    import torch
    from torch import nn


def actor_parameters(policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """The parameters the policy's actions depend on (trunk, policy head, action layer, log-std), in order."""
    return [
        (name, p)
        for name, p in policy.named_parameters()
        if name.startswith(("mlp_extractor.shared.", "mlp_extractor.policy_net.", "action_net.")) or name == "log_std"
    ]


def actor_weights(policy: nn.Module) -> list[nn.Parameter]:
    return [p for _, p in actor_parameters(policy)]


def action_means(policy: nn.Module, observations: torch.Tensor) -> torch.Tensor:
    """(N, 3) the deterministic actions' means of an SB3 ``ActorCriticPolicy`` (before clipping)."""
    features = policy.extract_features(observations, policy.pi_features_extractor)
    return policy.action_net(policy.mlp_extractor.forward_actor(features))


def action_log_stds(policy: nn.Module, observations: torch.Tensor) -> torch.Tensor:
    """(N, 3) each state's action log-stds: the row of its position for a ``PositionStdActorCritic``, else the one
    shared log-std."""
    log_std = policy.log_std
    return policy.position_log_std(observations) if log_std.ndim == 2 else log_std.expand(len(observations), -1)


def action_means_module(policy: nn.Module) -> nn.Module:
    """A module whose forward is ``policy``'s action means and whose parameters are ``policy.NAME``: what
    ``torch.func`` differentiates with respect to the actor's weights."""
    import torch

    module = torch.nn.Module()
    module.policy = policy
    module.forward = lambda observations: action_means(policy, observations)
    return module


def add_gradient(params: list, grads) -> None:
    """Add ``grads`` (one per parameter, None for none) to ``params``' gradients."""
    for p, g in zip(params, grads):
        if g is not None:
            p.grad = g.clone() if p.grad is None else p.grad + g


class Quadratic(Method):
    """``coef * sum_i w_i (theta_i - theta*_i)^2`` over the actor's weights, anchored at the end of the last task
    (Continual World's penalty, no 1/2): a subclass says what ``w`` a finished task adds (``task_importance``) and
    has an option ``coef``."""

    def __init__(self, num_tasks: int, options=None, seed: int = 0):
        super().__init__(num_tasks, options, seed)
        self.anchor: torch.Tensor | None = None
        self.importance: torch.Tensor | None = None

    def task_importance(self, k: int, observations: torch.Tensor | None) -> torch.Tensor:
        """(P,) the importance task ``k`` adds to each of the actor's weights (flat, ``actor_parameters``' order)."""
        raise NotImplementedError

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        from vcrl.models.regularisers import flat

        if k >= self.num_tasks - 1:
            return  # no task comes after the last one to protect it from
        fresh = self.task_importance(k, observations)
        self.importance = fresh if self.importance is None else self.importance + fresh
        self.anchor = flat(actor_weights(self.policy))

    def penalty(self) -> torch.Tensor:
        import torch

        from vcrl.models.regularisers import flat, quadratic_penalty

        if self.anchor is None:
            return torch.zeros(())
        return quadratic_penalty(flat(actor_weights(self.policy)), self.anchor, self.importance, self.options.coef)[0]

    def before_step(self) -> None:
        from vcrl.models.regularisers import flat, quadratic_penalty

        if self.anchor is None:
            return
        params = actor_weights(self.policy)
        _, grad = quadratic_penalty(flat(params), self.anchor, self.importance, self.options.coef)
        add_gradient(params, [g.view_as(p) for g, p in zip(grad.split([p.numel() for p in params]), params)])

    def state_dict(self) -> dict[str, torch.Tensor]:
        out = super().state_dict()
        if self.anchor is not None:
            out.update(anchor=self.anchor, importance=self.importance)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        super().load_state_dict(state)
        self.anchor, self.importance = state.get("anchor"), state.get("importance")
