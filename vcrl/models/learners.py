"""The SRL learners over a task sequence, as one Lightning module: the study's three (thesis 4.2) and the
continual-learning baselines the field compares with.

- ``oracle``: a separate encoder per task, frozen after its task;
- ``forgetting``: one encoder trained on every task in turn, unprotected;
- ``csrl``: a hypernetwork generates the encoder from the task's embedding, and the output
  regulariser with look-ahead protects the earlier tasks;
- ``ewc``, ``si``: one encoder, with online EWC's or synaptic intelligence's quadratic penalty towards the
  weights after each earlier task (``vcrl.models.regularisers``);
- ``replay``: one encoder; every batch of the current task comes with a batch of the earlier tasks' stored
  points (a coreset per task, ``vcrl.encode.TaskData.coreset``), each scored by its own task's SRL loss;
- ``multitask``: one encoder trained on every task so far at once, a full batch of each per step.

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

from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import move_data_to_device
from torch import nn
from torch.nn import functional as F

from vcrl.baselines import EWC_GAMMA, EWC_LAMBDA, SI_C, SI_DAMPING
from vcrl.checkpoints import RunError, load_module
from vcrl.models.hypernet import BETA, HyperNetwork, adam_candidate_step, output_regulariser, task_position
from vcrl.models.probe import Probe
from vcrl.models.regularisers import (
    diagonal_fisher,
    flat,
    online_fisher,
    quadratic_penalty,
    si_importance,
    si_path_step,
)
from vcrl.models.srl import (
    INVERSE_WEIGHT_DECAY,
    LOSS_VERSION,
    Encoder,
    InverseModel,
    NonFiniteLossError,
    RewardModel,
    srl_loss,
)
from vcrl.names import LEARNERS, sequence_labels

LEARNING_RATE = 3e-3
STEP_EPOCHS, STEP_GAMMA = 5, 0.25
GRADIENT_CLIP = 5.0
PROBE_LEARNING_RATE = 3e-3  # ours (the thesis does not say how its ground-truth models are trained); constant
PROBE_GRADIENT_CLIP = 1.0
ONE_ENCODER = ("forgetting", "ewc", "si", "replay", "multitask")  # one encoder over the whole sequence
PENALISED = ("ewc", "si")  # a quadratic penalty towards the weights after the earlier tasks
REHEARSING = ("replay", "multitask")  # earlier tasks' points in every batch: their inverse and reward models train


class SRLLearner(pl.LightningModule):
    """An SRL learner (one of ``vcrl.names.LEARNERS``: ``learner``, kept as ``name``) over ``tasks``;
    ``start_task(k)`` moves it to the k-th task, ``consolidate`` ends it (EWC's Fisher, SI's importance)."""

    def __init__(
        self,
        feature_dim: int,
        tasks: list[str],
        learner: str,
        lr: float = LEARNING_RATE,
        beta: float = BETA,
        seed: int = 0,
        backbone: dict | None = None,
        train_probes: bool = True,
        loss_version: int = LOSS_VERSION,
        probe_steps: int = 1,
        ewc_lambda: float = EWC_LAMBDA,
        ewc_gamma: float = EWC_GAMMA,
        si_c: float = SI_C,
        si_damping: float = SI_DAMPING,
    ):
        """``backbone``: the description (name, weights, ...) of the backbone whose features the
        datasets hold, so an environment can check it renders through the same one.
        ``train_probes`` False leaves the probes untrained (a check that they do not touch the encoder).
        ``loss_version``: what the learner computes (``srl.LOSS_VERSION``), kept in its checkpoints.
        ``probe_steps``: probe updates per training batch, on the batch's detached latents (a short
        run gives the probe too few steps to read what the latent holds; the encoder never sees them).
        ``ewc_lambda``, ``ewc_gamma``: online EWC's strength and decay; ``si_c``, ``si_damping``: SI's strength
        and its xi (``vcrl.models.regularisers``)."""
        super().__init__()
        if learner not in LEARNERS:
            raise RunError(f"unknown SRL learner {learner!r}: choose one of {', '.join(LEARNERS)}")
        self.save_hyperparameters()
        self.automatic_optimization = False
        self.tasks, self.name = list(tasks), learner
        self.labels = sequence_labels(self.tasks)  # a name per position (reaching@2 where a task comes back)
        n = len(self.tasks)
        self.shell = Encoder(feature_dim, own_weights=False)
        if learner == "oracle":
            self.encoders = nn.ModuleList([Encoder(feature_dim) for _ in range(n)])
        elif learner in ONE_ENCODER:
            self.encoder = Encoder(feature_dim)
        else:
            generator = torch.Generator().manual_seed(seed)
            self.hnet = HyperNetwork(self.shell.param_shapes, target_init=self.shell.initial_flat(generator))
            for _ in range(n):
                self.hnet.add_task(generator)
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
        if learner in PENALISED:  # the weights after the last task, and how much each matters to the earlier ones
            size = self.encoder.num_params
            self.register_buffer("anchor", torch.zeros(size))
            self.register_buffer("importance", torch.zeros(size))
            if learner == "si":  # the running task's path integral, and where its path started
                self.register_buffer("si_omega", torch.zeros(size))
                self.register_buffer("si_start", torch.zeros(size))
        self.current = 0
        self.targets: dict[int, torch.Tensor] = {}  # h*(e_t) for t < current (csrl)
        self._candidate: dict[str, torch.Tensor] = {}  # the look-ahead's candidate step, reused (not saved)

    # --- weights and encoding ----------------------------------------------------------
    def task_index(self, task: str | int) -> int:
        return task_position(self.tasks, task, "checkpoint")

    def encoder_weights(self, task: str | int) -> list[torch.Tensor]:
        """The encoder weights used for ``task`` (generated for csrl)."""
        k = self.task_index(task)
        if self.name == "oracle":
            return list(self.encoders[k].weights)
        if self.name in ONE_ENCODER:
            return list(self.encoder.weights)
        return self.hnet(k)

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
        """Move to task ``k``: freeze what belongs to earlier tasks, take h* for csrl."""
        self.current = k
        trained = self.trained_positions()
        for j in range(len(self.tasks)):
            train = j == k
            self.probes[j].requires_grad_(train)
            for module in (self.inverse[j], self.reward_models[j]):
                module.requires_grad_(j in trained)
            if self.name == "oracle":
                self.encoders[j].requires_grad_(train)
        if self.name == "si":
            self.si_start.copy_(flat(self.encoder.weights))
            self.si_omega.zero_()
        if self.name == "csrl":
            for j, embedding in enumerate(self.hnet.embeddings):
                embedding.requires_grad_(j == k)
            self.targets = self.hnet.frozen_targets(range(k))

    def trained_positions(self) -> list[int]:
        """The positions of the sequence whose SRL loss trains now: the current one, and for ``replay`` and
        ``multitask`` every earlier one too (their points come back in every batch)."""
        return list(range(self.current + 1)) if self.name in REHEARSING else [self.current]

    def consolidate(self, batches: list[dict] | None = None) -> None:
        """End the current task: EWC's Fisher of its SRL loss over ``batches`` (its training data) joins the
        running importance, SI's path integral becomes importance; both anchor at the weights now."""
        if self.name not in PENALISED:
            return
        params = list(self.encoder.weights)
        if self.name == "ewc":
            if not batches:
                raise ValueError("EWC's Fisher needs the task's training batches")
            moved = [move_data_to_device(batch, self.device) for batch in batches]
            losses = [lambda b=b: self.srl_task_loss(b, self.current)[0] for b in moved]
            fisher = diagonal_fisher(params, losses)
            self.importance.copy_(online_fisher(self.importance, fisher, self.hparams.ewc_gamma))
        else:
            theta = flat(params)
            update = si_importance(self.importance, self.si_omega, self.si_start, theta, self.hparams.si_damping)
            self.importance.copy_(update)
            self.si_omega.zero_()
        self.anchor.copy_(flat(params))

    def penalty_gradient(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(the EWC or SI penalty, its gradient in the encoder's flat weights)."""
        strength = self.hparams.ewc_lambda / 2 if self.name == "ewc" else self.hparams.si_c
        return quadratic_penalty(flat(self.encoder.weights), self.anchor, self.importance, strength)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["srl_current_task"] = self.current
        checkpoint["csrl_targets"] = {t: v.cpu() for t, v in self.targets.items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.current = checkpoint.get("srl_current_task", 0)
        self.targets = dict(checkpoint.get("csrl_targets", {}))

    # --- training ----------------------------------------------------------------------
    def configure_optimizers(self):
        k = self.current
        if self.name == "oracle":
            encoder_params = list(self.encoders[k].parameters())
        elif self.name in ONE_ENCODER:
            encoder_params = list(self.encoder.parameters())
        else:
            encoder_params = list(self.hnet.net.parameters()) + [self.hnet.embeddings[k]]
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
        ``position`` given): ``replay``'s ``(L_k + mean_j L_j) / 2``, the current batch and the stored ones
        weighing alike (experience replay's batch of two equal halves); ``multitask``'s ``mean_{j<=k} L_j``,
        every task so far weighing alike."""
        if not rehearsal:
            return loss
        earlier = torch.stack([self.srl_task_loss(b, int(b["position"]))[0] for b in rehearsal])
        terms["rehearsal"] = earlier.mean().detach()
        if self.name == "replay":
            return (loss + earlier.mean()) / 2
        return (loss + earlier.sum()) / (len(rehearsal) + 1)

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
        if self.name in REHEARSING:
            loss = self.rehearsed_loss(loss, batch.get("rehearsal") or [], terms)
        lookahead = self.name == "csrl" and bool(self.targets)
        probe_optimizer.zero_grad()
        # one backward pass (one DDP reduction); the probe reads detached latents, so its loss reaches
        # the probe's weights alone and the two gradients are disjoint
        self.manual_backward(loss + probe_loss if self.hparams.train_probes else loss, retain_graph=lookahead)
        if self.name == "si":  # where this step starts, and the task loss's gradient there
            start, srl_grad = flat(self.encoder.weights), flat(p.grad for p in self.encoder.weights)
        self.clip_gradients(optimizer, gradient_clip_val=GRADIENT_CLIP, gradient_clip_algorithm="norm")
        if self.name in PENALISED:  # like CSRL's regulariser: added to the clipped SRL gradient
            penalty, grad = self.penalty_gradient()
            for p, g in zip(self.encoder.weights, self.encoder.unflatten(grad)):
                p.grad.add_(g)
            terms["penalty"] = penalty.detach()
        if lookahead:
            theta = self.hnet.theta()
            # from the clipped gradient the step applies, into the same memory every step
            delta = adam_candidate_step(optimizer.optimizer, theta, into=self._candidate)
            regulariser = output_regulariser(self.hnet, self.targets, delta, self.hparams.beta)
            self.backward_averaged(regulariser, list(theta.values()))
            terms["regulariser"] = regulariser.detach()
        optimizer.step()
        if self.name == "si":
            self.si_omega.copy_(si_path_step(self.si_omega, srl_grad, flat(self.encoder.weights) - start))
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
        self.targets = {t: v.to(self.device) for t, v in self.targets.items()}  # h* follows the module to its device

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
