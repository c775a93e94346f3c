"""``oracle``: the study's SRL oracle (thesis 4.2), a separate encoder per task, each frozen after its task: no
forgetting by construction, and no sharing between tasks."""

from __future__ import annotations

from vcrl.learners import Learner, register_learner


@register_learner
class Oracle(Learner):
    """An encoder of its own per position."""

    name = "oracle"
    summary = "a separate encoder per task, frozen after it"
    study = True

    def build(self, module, feature_dim: int, num_tasks: int, seed: int) -> None:
        from torch import nn

        from vcrl.models.srl import Encoder

        module.encoders = nn.ModuleList([Encoder(feature_dim) for _ in range(num_tasks)])

    def encoder_weights(self, module, k: int):
        return list(module.encoders[k].weights)

    def trained_encoder(self, module, k: int) -> list:
        return list(module.encoders[k].parameters())

    def start_task(self, module, k: int) -> None:
        for j, encoder in enumerate(module.encoders):
            encoder.requires_grad_(j == k)
