"""What EWC and SI share: one encoder and a quadratic penalty ``strength * sum_i importance_i (theta_i -
anchor_i)^2`` towards the weights after the last task, its gradient added to the clipped SRL gradient (as CSRL's
regulariser is); ``vcrl.models.regularisers`` holds the maths. A subclass says what ``strength`` is and how a
finished task adds to ``importance``."""

from __future__ import annotations

from vcrl.learners import Learner


class Penalised(Learner):
    """One encoder, a quadratic penalty towards the weights after the earlier tasks."""

    later_step = ", with the penalty"

    def strength(self) -> float:
        raise NotImplementedError

    def build(self, module, feature_dim: int, num_tasks: int, seed: int) -> None:
        import torch

        super().build(module, feature_dim, num_tasks, seed)
        size = module.encoder.num_params  # the weights after the last task, and how much each matters to the earlier
        module.register_buffer("anchor", torch.zeros(size))
        module.register_buffer("importance", torch.zeros(size))

    def after_clip(self, module, optimizer, terms: dict) -> None:
        penalty, grad = self.penalty_gradient(module)
        for p, g in zip(module.encoder.weights, module.encoder.unflatten(grad)):
            p.grad.add_(g)
        terms["penalty"] = penalty.detach()

    def penalty_gradient(self, module):
        """(the penalty, its gradient in the encoder's flat weights)."""
        from vcrl.models.regularisers import flat, quadratic_penalty

        return quadratic_penalty(flat(module.encoder.weights), module.anchor, module.importance, self.strength())
