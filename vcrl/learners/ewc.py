"""``ewc``: online elastic weight consolidation (Kirkpatrick et al. 2017; the online form of Schwarz et al. 2018,
"Progress & Compress") over one encoder.

At each task's end the empirical diagonal Fisher of the task's SRL loss over ``FISHER_BATCHES`` of its training
batches joins the running importance, ``gamma * F_running + F_task``, and the anchor moves to the weights then;
every later step adds the gradient of ``lambda * sum_i F_i (theta_i - theta*_i)^2`` to the clipped SRL
gradient (Continual World's form, as the continual-RL EWC's; the Fisher's scale: ``vcrl.models.regularisers``).
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.learners import option, register_learner
from vcrl.learners._penalty import Penalised

FISHER_BATCHES = 64  # mini-batches of the task's training data the Fisher is averaged over (at most one epoch)


@register_learner
class EWC(Penalised):
    """Each encoder weight held as firmly as the earlier tasks' Fisher says."""

    name = "ewc"
    summary = "online EWC's penalty, the SRL loss's Fisher"
    wants_batches = True

    @dataclass(frozen=True)
    class Options:
        lambda_: float = option(
            1e4,
            "online EWC's strength.",
            "Continual World's EWC coefficient, Wołczyk et al. 2021; the papers search it per benchmark",
            minimum=0,
        )
        gamma: float = option(
            1.0,
            "online EWC's decay of the earlier tasks' Fisher.",
            "1 keeps every task's Fisher at full weight, Kirkpatrick et al.'s sum of one penalty per task",
            above=0,
            maximum=1,
        )

    def strength(self) -> float:
        return self.options.lambda_

    def consolidate(self, module, batches) -> None:
        from lightning.pytorch.utilities import move_data_to_device

        from vcrl.models.regularisers import diagonal_fisher, flat, online_fisher

        if not batches:
            raise ValueError("EWC's Fisher needs the task's training batches")
        params = list(module.encoder.weights)
        moved = [move_data_to_device(batch, module.device) for batch in batches]
        losses = [lambda b=b: module.srl_task_loss(b, module.current)[0] for b in moved]
        fisher = diagonal_fisher(params, losses)
        module.importance.copy_(online_fisher(module.importance, fisher, self.options.gamma))
        module.anchor.copy_(flat(params))
