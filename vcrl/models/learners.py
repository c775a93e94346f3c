"""The SRL learners over a task sequence, as one Lightning module: the study's three (thesis 4.2) and the
continual-learning baselines the field compares with, each one file of ``vcrl.learners`` (the oracle, the
forgetting model, CSRL, online EWC, SI, replay and multitask training) whose hooks this module calls.

All share the maths (``srl_loss``), networks, batches, epochs and step decay, and differ only in where
the encoder's weights come from (``encoder_weights``) and what protects the earlier tasks. Each task gets
its own inverse and reward models (auxiliary, not needed after training) and its own ground-truth probe.
Training is manual optimisation for all learners (the look-ahead needs two backward passes before one step;
under DDP the second is averaged over the ranks by hand, ``backward_averaged``). Per task: Adam lr 0.003,
step decay (5 epochs, gamma 0.25), gradient clip 5 (thesis Tables 4.3, 4.4).

The probes are instruments, not part of the learner: they read detached latents and have
their own Adam (``PROBE_LEARNING_RATE``, no decay) and their own gradient clip, so they
never change the encoder's update (not through a shared clipping norm, not through the
SRL step decay). CSRL's look-ahead: the SRL gradient is clipped first, the candidate step
dTheta is Adam's step on that clipped gradient, and the regulariser's gradient is added to it
before the step, so the task part the optimiser applies is the gradient dTheta was taken from.
``save_hyperparameters`` makes a checkpoint reload with ``load_from_checkpoint`` alone.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import lightning.pytorch as pl
import torch
from torch import nn
from torch.nn import functional as F

from vcrl.checkpoints import RunError, load_module
from vcrl.learners import LEARNERS, make_learner
from vcrl.models.hypernet import task_position
from vcrl.models.probe import Probe
from vcrl.models.srl import (
    INVERSE_WEIGHT_DECAY,
    LOSS_VERSION,
    Encoder,
    InverseModel,
    NonFiniteLossError,
    RewardModel,
    srl_loss,
)
from vcrl.names import sequence_labels

LEARNING_RATE = 3e-3
STEP_EPOCHS, STEP_GAMMA = 5, 0.25
GRADIENT_CLIP = 5.0
PROBE_LEARNING_RATE = 3e-3  # ours (the thesis does not say how its ground-truth models are trained); constant
PROBE_GRADIENT_CLIP = 1.0


class SRLLearner(pl.LightningModule):
    """An SRL learner (``learner``, one of ``vcrl.learners``', kept as ``name``; its hooks are ``method``) over
    ``tasks``; ``start_task(k)`` moves it to the k-th task, ``consolidate`` ends it (EWC's Fisher, SI's
    importance)."""

    def __init__(
        self,
        feature_dim: int,
        tasks: list[str],
        learner: str,
        lr: float = LEARNING_RATE,
        seed: int = 0,
        backbone: dict | None = None,
        train_probes: bool = True,
        loss_version: int = LOSS_VERSION,
        probe_steps: int = 1,
        options: dict | None = None,
        **recorded,
    ):
        """``backbone``: the description (name, weights, ...) of the backbone whose features the
        datasets hold, so an environment can check it renders through the same one.
        ``train_probes`` False leaves the probes untrained (a check that they do not touch the encoder).
        ``loss_version``: what the learner computes (``srl.LOSS_VERSION``), kept in its checkpoints.
        ``probe_steps``: probe updates per training batch, on the batch's detached latents (a short
        run gives the probe too few steps to read what the latent holds; the encoder never sees them).
        ``options``: the learner's options (``vcrl.learners``; its defaults where not given); ``recorded``: a
        checkpoint's hyperparameters from before learners had ``options`` (``beta``, ``ewc_lambda``, ...), read
        as the options they were."""
        super().__init__()
        if options is None:
            options = LEARNERS.recorded_options(learner, recorded)
        self.method = make_learner(learner, options)
        self.save_hyperparameters(ignore=list(recorded))
        self.hparams["options"] = asdict(self.method.options)  # in full, as the checkpoint reloads them
        self.automatic_optimization = False
        self.tasks, self.name = list(tasks), learner
        self.labels = sequence_labels(self.tasks)  # a name per position (reaching@2 where a task comes back)
        n = len(self.tasks)
        self.shell = Encoder(feature_dim, own_weights=False)
        self.method.build(self, feature_dim, n, seed)
        self.inverse = nn.ModuleList([InverseModel() for _ in range(n)])
        self.reward_models = nn.ModuleList([RewardModel() for _ in range(n)])
        self.probes = nn.ModuleList([Probe() for _ in range(n)])
        # mean normalisation of features, actions and rewards, per task, from training data only
        for k in range(n):
            self.register_buffer(f"feature_mean_{k}", torch.zeros(feature_dim))
            self.register_buffer(f"feature_scale_{k}", torch.ones(feature_dim))
            self.register_buffer(f"action_mean_{k}", torch.zeros(3))
            self.register_buffer(f"action_scale_{k}", torch.ones(3))
            self.register_buffer(f"reward_mean_{k}", torch.zeros(()))
            self.register_buffer(f"reward_scale_{k}", torch.ones(()))
        self.current = 0

    # --- weights and encoding ----------------------------------------------------------
    def task_index(self, task: str | int) -> int:
        return task_position(self.tasks, task, "checkpoint")

    def encoder_weights(self, task: str | int) -> list[torch.Tensor]:
        """The encoder weights used for ``task`` (generated for csrl)."""
        return self.method.encoder_weights(self, self.task_index(task))

    def normalise(self, k: int, features: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = (features - getattr(self, f"feature_mean_{k}")) / getattr(self, f"feature_scale_{k}")
        return f, self.normalise_action(k, action)

    def normalise_action(self, k: int, action: torch.Tensor) -> torch.Tensor:
        return (action - getattr(self, f"action_mean_{k}")) / getattr(self, f"action_scale_{k}")

    def encode(
        self,
        features: torch.Tensor,
        prev_action: torch.Tensor,
        task: str | int,
        weights: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Latent states (batch, 128) of raw ``features`` (batch, D) and previous actions (batch, 3)."""
        k = self.task_index(task)
        if features.shape[-1] != self.hparams.feature_dim:
            raise RunError(
                f"features have width {features.shape[-1]}, but this SRL checkpoint was trained on "
                f"{self.hparams.feature_dim}-d features: use the backbone it was trained with"
            )
        f, a = self.normalise(k, features, prev_action)
        return self.shell(f, a, self.encoder_weights(k) if weights is None else weights)

    # --- task sequence -----------------------------------------------------------------
    def set_normalisation(self, k: int, stats: dict[str, torch.Tensor]) -> None:
        for name, value in stats.items():
            getattr(self, f"{name}_{k}").copy_(value)

    def start_task(self, k: int) -> None:
        """Move to task ``k``: freeze what belongs to earlier tasks (the learner's own start: CSRL's h*)."""
        self.current = k
        trained = self.trained_positions()
        for j in range(len(self.tasks)):
            self.probes[j].requires_grad_(j == k)
            for module in (self.inverse[j], self.reward_models[j]):
                module.requires_grad_(j in trained)
        self.method.start_task(self, k)

    def trained_positions(self) -> list[int]:
        """The positions of the sequence whose SRL loss trains now: the current one, and for a learner that
        rehearses (replay, multitask) every earlier one too (their points come back in every batch)."""
        return list(range(self.current + 1)) if self.method.rehearses else [self.current]

    def consolidate(self, batches: list[dict] | None = None) -> None:
        """End the current task (EWC's Fisher of its SRL loss over ``batches``, its training data; SI's path
        integral becomes importance)."""
        self.method.consolidate(self, batches)

    def penalty_gradient(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(the EWC or SI penalty, its gradient in the encoder's flat weights)."""
        return self.method.penalty_gradient(self)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["srl_current_task"] = self.current
        self.method.on_save_checkpoint(self, checkpoint)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.current = checkpoint.get("srl_current_task", 0)
        self.method.on_load_checkpoint(self, checkpoint)

    # --- training ----------------------------------------------------------------------
    def configure_optimizers(self):
        k = self.current
        encoder_params = self.method.trained_encoder(self, k)
        heads = self.trained_positions()
        groups = [
            {"params": encoder_params + [p for j in heads for p in self.reward_models[j].parameters()]},
            {
                "params": [p for j in heads for p in self.inverse[j].parameters()],
                "weight_decay": INVERSE_WEIGHT_DECAY,
            },
        ]
        optimizer = torch.optim.Adam(groups, lr=self.hparams.lr, fused=True)  # one pass over CSRL's ~93 M weights
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=STEP_EPOCHS, gamma=STEP_GAMMA)
        probe_optimizer = torch.optim.Adam(self.probes[k].parameters(), lr=PROBE_LEARNING_RATE)
        return [optimizer, probe_optimizer], [scheduler]

    def srl_task_loss(self, batch: dict[str, torch.Tensor], k: int, weights: list[torch.Tensor] | None = None):
        """(SRL loss, terms, latents) of one batch of position ``k``'s points, through its normalisation and
        its inverse and reward models."""
        # generated once for both encodings: CSRL's hypernetwork output layer (93 M entries) then takes one
        # gradient product in the backward pass, not two and their sum
        weights = self.encoder_weights(k) if weights is None else weights
        s_prev = self.encode(batch["prev_features"], batch["prev_prev_action"], k, weights)
        s = self.encode(batch["features"], batch["prev_action"], k, weights)
        action = self.normalise_action(k, batch["prev_action"])  # caused s_prev -> s
        reward = (batch["reward"] - getattr(self, f"reward_mean_{k}")) / getattr(self, f"reward_scale_{k}")
        loss, terms = srl_loss(s_prev, s, action, reward, self.inverse[k], self.reward_models[k], batch["pairs"])
        return loss, terms, s

    def rehearsed_loss(self, loss: torch.Tensor, rehearsal: list[dict], terms: dict) -> torch.Tensor:
        """The loss of a batch with earlier positions' points (``rehearsal``: one batch per position, its
        ``position`` given), as the learner weighs them (replay's two halves, multitask's every task alike)."""
        if not rehearsal:
            return loss
        earlier = torch.stack([self.srl_task_loss(b, int(b["position"]))[0] for b in rehearsal])
        terms["rehearsal"] = earlier.mean().detach()
        return self.method.rehearsed_loss(loss, earlier)

    def task_loss(self, batch: dict[str, torch.Tensor], weights: list[torch.Tensor] | None = None):
        """(SRL loss, probe loss, terms, detached latents) of one batch of the current task."""
        loss, terms, s = self.srl_task_loss(batch, self.current, weights)
        latent = s.detach()
        probe_loss = self.probe_loss(latent, batch["state"])
        terms["probe"] = probe_loss
        return loss, probe_loss, terms, latent

    def probe_loss(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The current task's probe's L1 error on detached ``latent``s against the normalised ``state``s."""
        return F.l1_loss(self.probes[self.current](latent), state)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        optimizer, probe_optimizer = self.optimizers()
        optimizer.zero_grad()
        try:
            loss, probe_loss, terms, latent = self.task_loss(batch)
        except NonFiniteLossError as err:  # name where it happened: the term alone does not find the batch
            raise NonFiniteLossError(
                f"{self.tasks[self.current]} step {self.global_step} (epoch {self.current_epoch}, "
                f"batch {batch_idx}): {err}"
            ) from None
        if self.method.rehearses:
            loss = self.rehearsed_loss(loss, batch.get("rehearsal") or [], terms)
        probe_optimizer.zero_grad()
        # one backward pass (one DDP reduction); the probe reads detached latents, so its loss reaches
        # the probe's weights alone and the two gradients are disjoint
        total = loss + probe_loss if self.hparams.train_probes else loss
        self.manual_backward(total, retain_graph=self.method.keeps_graph(self))
        before = self.method.before_clip(self)
        self.clip_gradients(optimizer, gradient_clip_val=GRADIENT_CLIP, gradient_clip_algorithm="norm")
        self.method.after_clip(self, optimizer, terms)  # a penalty's gradient, CSRL's look-ahead
        optimizer.step()
        self.method.after_step(self, before)
        if self.hparams.train_probes:
            probe_params = list(self.probes[self.current].parameters())
            for update in range(self.hparams.probe_steps):
                if update:  # more updates on the same latents (the first has its gradient from the pass above)
                    probe_optimizer.zero_grad()
                    self.backward_averaged(self.probe_loss(latent, batch["state"]), probe_params)
                self.clip_gradients(
                    probe_optimizer, gradient_clip_val=PROBE_GRADIENT_CLIP, gradient_clip_algorithm="norm"
                )
                # the plain torch optimiser: Lightning counts every step of a LightningOptimizer in global_step,
                # which is to count SRL steps alone (the probe errors' iteration axis, the resume offsets)
                probe_optimizer.optimizer.step()
        task = self.labels[self.current]
        self.log_dict({f"{task}/{name}": value.detach() for name, value in terms.items()}, on_step=True, on_epoch=False)

    def backward_averaged(self, loss: torch.Tensor, params: list[torch.Tensor]) -> None:
        """Add the gradient of ``loss`` to ``params``' gradients, averaged over the DDP ranks by hand.

        DDP averages one backward pass per step, the first; a second ``manual_backward`` would wait
        for gradients of every parameter it wraps, but the look-ahead's regulariser reaches only the
        hypernetwork's weights (DDP stops with "parameters that were not used"). Its gradient is the
        same on every rank in exact arithmetic (the same weights, the averaged first gradient, the
        same Adam moments); averaging it keeps the ranks' updates bitwise identical regardless of
        round-off. Without DDP ``reduce`` returns the gradient as it is (the same sum as
        ``manual_backward``)."""
        for p, grad in zip(params, torch.autograd.grad(loss, params)):
            grad = self.trainer.strategy.reduce(grad, reduce_op="mean")
            if p.grad is None:
                p.grad = grad
            else:
                p.grad.add_(grad)

    def on_fit_start(self) -> None:
        self.method.to_device(self)

    def on_train_epoch_end(self) -> None:
        self.lr_schedulers().step()


def checkpoint_header(path: Path) -> dict:
    """A Lightning checkpoint's hyperparameters and global step, its tensors memory-mapped, not read."""
    try:
        checkpoint = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
    except RuntimeError:  # torch's legacy (non-zip) format cannot be memory-mapped: read it whole
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    return {
        "hyper_parameters": dict(checkpoint.get("hyper_parameters") or {}),
        "global_step": int(checkpoint.get("global_step", 0)),
    }


def check_loss_version(path: str | Path) -> None:
    """RunError in one line if the SRL checkpoint at ``path`` was trained by other SRL maths than this
    vcrl's (``LOSS_VERSION``; a checkpoint without one is of version 1). A missing or unreadable file
    passes: ``load_module`` names it."""
    path = Path(path)
    if not path.is_file():
        return
    try:
        version = checkpoint_header(path)["hyper_parameters"].get("loss_version", 1)
    except Exception:  # not a checkpoint torch reads: load_module says so
        return
    if version != LOSS_VERSION:
        directory = path.parent if path.parent.suffix != ".partial" else path.parent.parent
        again = (
            f"vcrl encode --run {directory.parent.parent} --learner {directory.name.rsplit('-seed', 1)[0]} --force"
            if directory.parent.name == "encode" and "-seed" in directory.name
            else "vcrl encode ... --force"
        )
        raise RunError(
            f"{path} was trained with SRL loss version {version} (older priors and pairs), this vcrl computes "
            f"version {LOSS_VERSION}: train it again with `{again}`"
        )


def load_learner(path: str | Path) -> SRLLearner:
    """An SRL learner from its checkpoint; RunError naming the file if it is not one, or if it was
    trained with another SRL loss version than this vcrl's."""
    check_loss_version(path)
    return load_module(SRLLearner, path, "SRL", "train it with `vcrl encode`")
