"""``si``: synaptic intelligence (Zenke et al. 2017, "Continual learning through synaptic intelligence") over one
encoder.

During a task each weight's path integral ``omega -= g * dtheta`` sums the SRL loss's gradient at each step's start
times the step; at the task's end the importance grows by ``omega / ((theta_end - theta_start)^2 + xi)``, clamped
at 0 as the authors' code clamps it, and the anchor moves to the weights then; every later step adds the gradient
of ``c * sum_i importance_i (theta_i - theta*_i)^2`` to the clipped SRL gradient (``vcrl.models.regularisers``).
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.learners import option, register_learner
from vcrl.learners._penalty import Penalised


@register_learner
class SI(Penalised):
    """Each encoder weight held as firmly as its share of the earlier tasks' loss decrease says."""

    name = "si"
    summary = "synaptic intelligence's penalty, each weight's path integral"

    @dataclass(frozen=True)
    class Options:
        c: float = option(
            1.0,
            "SI's strength.",
            "Zenke et al.'s value on split MNIST, whose per-task heads are like the per-task inverse and reward models",
            minimum=0,
        )
        damping: float = option(
            1e-3, "SI's xi, the damping of a weight that hardly moved.", "Zenke et al. 2017", above=0
        )

    def strength(self) -> float:
        return self.options.c

    def build(self, module, feature_dim: int, num_tasks: int, seed: int) -> None:
        import torch

        super().build(module, feature_dim, num_tasks, seed)
        module.register_buffer("si_omega", torch.zeros(module.encoder.num_params))  # the running task's path integral
        module.register_buffer("si_start", torch.zeros(module.encoder.num_params))  # and where its path started

    def start_task(self, module, k: int) -> None:
        from vcrl.models.regularisers import flat

        module.si_start.copy_(flat(module.encoder.weights))
        module.si_omega.zero_()

    def before_clip(self, module):
        """Where this step starts, and the task loss's gradient there."""
        from vcrl.models.regularisers import flat

        return flat(module.encoder.weights), flat(p.grad for p in module.encoder.weights)

    def after_step(self, module, before) -> None:
        from vcrl.models.regularisers import flat, si_path_step

        start, srl_grad = before
        module.si_omega.copy_(si_path_step(module.si_omega, srl_grad, flat(module.encoder.weights) - start))

    def consolidate(self, module, batches) -> None:
        from vcrl.models.regularisers import flat, si_importance

        theta = flat(module.encoder.weights)
        update = si_importance(module.importance, module.si_omega, module.si_start, theta, self.options.damping)
        module.importance.copy_(update)
        module.si_omega.zero_()
        module.anchor.copy_(theta)
