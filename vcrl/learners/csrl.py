"""``csrl``: the study's continual SRL (thesis 4.2.3): a hypernetwork generates the encoder's weights from the
task's embedding, and the output regulariser with look-ahead (thesis eq. 4.13) holds what it generates for every
earlier task.

At each task's start the hypernetwork's outputs for the earlier tasks are stored as targets ``h*``; each step the
SRL gradient is clipped first, the candidate step ``dTheta`` is Adam's step on that clipped gradient, and the
regulariser ``beta * mean_t ||h(e_t; Theta + dTheta) - h*_t||^2``'s gradient is added to it before the step, so the
task part the optimiser applies is the gradient ``dTheta`` was taken from (``vcrl.models.hypernet``).
"""

from __future__ import annotations

from dataclasses import dataclass

from vcrl.learners import Learner, option, register_learner

BETA = 1.0  # thesis 4.2.6: beta_output of eq. 4.10


@register_learner
class CSRL(Learner):
    """An encoder generated per task by one hypernetwork, its earlier outputs held by the regulariser."""

    name = "csrl"
    summary = "a hypernetwork generates each task's encoder; the output regulariser with look-ahead holds the others"
    study = True
    later_step = ", with the look-ahead"
    timed_steps = 3  # about a second each on 2 cores

    @dataclass(frozen=True)
    class Options:
        beta: float = option(
            BETA, "the output regulariser's strength.", "thesis 4.2.6, eq. 4.10", minimum=0, recorded_as="beta"
        )

    def build(self, module, feature_dim: int, num_tasks: int, seed: int) -> None:
        import torch

        from vcrl.models.hypernet import HyperNetwork

        generator = torch.Generator().manual_seed(seed)
        module.hnet = HyperNetwork(module.shell.param_shapes, target_init=module.shell.initial_flat(generator))
        for _ in range(num_tasks):
            module.hnet.add_task(generator)
        module.targets = {}  # h*(e_t) for t < current
        module._candidate = {}  # the look-ahead's candidate step, reused (not saved)

    def encoder_weights(self, module, k: int):
        return module.hnet(k)

    def trained_encoder(self, module, k: int) -> list:
        return list(module.hnet.net.parameters()) + [module.hnet.embeddings[k]]

    def start_task(self, module, k: int) -> None:
        for j, embedding in enumerate(module.hnet.embeddings):
            embedding.requires_grad_(j == k)
        module.targets = module.hnet.frozen_targets(range(k))

    def keeps_graph(self, module) -> bool:
        return bool(module.targets)

    def after_clip(self, module, optimizer, terms: dict) -> None:
        from vcrl.models.hypernet import adam_candidate_step, output_regulariser

        if not module.targets:
            return
        theta = module.hnet.theta()
        # from the clipped gradient the step applies, into the same memory every step
        delta = adam_candidate_step(optimizer.optimizer, theta, into=module._candidate)
        regulariser = output_regulariser(module.hnet, module.targets, delta, self.options.beta)
        module.backward_averaged(regulariser, list(theta.values()))
        terms["regulariser"] = regulariser.detach()

    def step_cost(self, plain_s: float, csrl_s: float, num_tasks: int) -> float:
        return csrl_s

    def on_save_checkpoint(self, module, checkpoint: dict) -> None:
        checkpoint["csrl_targets"] = {t: v.cpu() for t, v in module.targets.items()}

    def on_load_checkpoint(self, module, checkpoint: dict) -> None:
        module.targets = dict(checkpoint.get("csrl_targets", {}))

    def to_device(self, module) -> None:
        module.targets = {t: v.to(module.device) for t, v in module.targets.items()}  # h* follows the module
