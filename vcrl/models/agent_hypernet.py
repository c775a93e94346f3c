"""A hypernetwork that generates the PPO actor-critic of every task (thesis 4.3.3).

``AgentHyperNet`` wraps ``HyperNetwork``: a task embedding e_T (32-d, ~N(0, 1)) goes through
32 -> 256 -> 256 ReLU layers to every trainable tensor of the study's SB3 actor-critic
(``policy.state_dict()``, log_std included; the observation width sets only the first layer).
On task T it regresses the generated tensors onto the best agent's weights Theta_T (eq. 4.12)
and, with the regulariser, the outputs for every earlier task onto h*(e_t), its own outputs
frozen at the start of task T (eq. 4.13, no look-ahead):

    L = sum_l ||h(e_T)_l - Theta_T,l||_H + sum_{t<T} sum_l ||h(e_t)_l - h*(e_t)_l||_H

with ||x||_H = sum_i huber(x_i) (delta 1). Summed over entries, the per-layer sum is the Huber
norm of the whole flat vector, so it is computed in one call. Each step sees the whole target
(full-batch regression); an "epoch" is a fixed number of steps so the thesis's step decay
(every 5 epochs) has a meaning. The module stores only the hypernetwork's weights and the
embeddings: the agents' weights are a plain attribute during their task, never saved.
"""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from torch.nn import functional as F

from vcrl.models.hypernet import EMBEDDING_DIM, HIDDEN, HyperNetwork, task_position

# --- thesis Table 4.6 ------------------------------------------------------------------
LEARNING_RATE = 3e-3  # Adam, for the hypernetwork's weights and for the embeddings
STEP_EPOCHS, STEP_GAMMA = 5, 0.25  # step decay
GRADIENT_CLIP = 5.0
HUBER_DELTA = 1.0  # the thesis names the Huber loss without a delta: torch's default
# --- ours: measured in tests/test_hyperfit.py and docs/hyperfit.md (relative error ~1e-6 at the study's size) ---
EPOCHS = 20  # four learning-rate levels: 3e-3, 7.5e-4, 1.9e-4, 4.7e-5
STEPS_PER_EPOCH = 25
OUTPUT_SCALE = 0.01  # output layer starts near zero (HyperNetwork's target_init): see _initial_outputs


def huber_norm(generated: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """sum_i huber(generated_i - target_i) over every entry: (..., N), (..., N) -> ()."""
    return F.huber_loss(generated, target, reduction="sum", delta=HUBER_DELTA)


class AgentHyperNet(pl.LightningModule):
    """Generates the actor-critic ``state_dict`` of each task in ``tasks``; ``start_task`` moves it on."""

    def __init__(
        self,
        param_shapes: list[tuple[str, list[int]]],
        tasks: list[str],
        hidden: tuple[int, ...] = HIDDEN,
        embedding_dim: int = EMBEDDING_DIM,
        lr: float = LEARNING_RATE,
        regulariser: bool = True,
        seed: int = 0,
    ):
        """``param_shapes``: (name, shape) of every trainable tensor of the actor-critic, in state_dict order."""
        super().__init__()
        self.save_hyperparameters()
        self.param_names = [name for name, _ in param_shapes]
        self.tasks = list(tasks)
        shapes = [tuple(shape) for _, shape in param_shapes]
        generator = torch.Generator().manual_seed(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            # output bias at zero and small output weights: a default-initialised output layer sends
            # gradients of ~100k outputs into the 256-wide hidden layers and kills their ReLUs
            # (measured: stuck at 30 % relative error), a near-zero start converges to ~1e-7
            self.hnet = HyperNetwork(
                shapes,
                embedding_dim,
                tuple(hidden),
                target_init=torch.zeros(sum(torch.Size(s).numel() for s in shapes)),
                output_scale=OUTPUT_SCALE,
            )
        for _ in self.tasks:
            self.hnet.add_task(generator)
        self.current = 0
        self.tasks_done = 0
        self.target: torch.Tensor | None = None  # (N,) Theta of the current task: not a buffer, never saved
        self.frozen: torch.Tensor | None = None  # (current, N) h*(e_t) of the earlier tasks

    # --- generation --------------------------------------------------------------------
    def task_index(self, task: str | int) -> int:
        return task_position(self.tasks, task, "hypernetwork")

    @torch.no_grad()
    def generate(self, task: str | int) -> dict[str, torch.Tensor]:
        """The generated actor-critic tensors of ``task`` by state_dict name, detached on the CPU."""
        weights = self.hnet(self.task_index(task))
        return {name: w.detach().cpu().clone() for name, w in zip(self.param_names, weights)}

    def flatten(self, state: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) the entries of ``state`` in the hypernetwork's output order."""
        return torch.cat([state[name].detach().flatten().float() for name in self.param_names])

    # --- task sequence -----------------------------------------------------------------
    def start_task(self, k: int, target: dict[str, torch.Tensor]) -> None:
        """Move to task ``k`` with ``target`` (the agent's tensors by name); take h* of the earlier tasks."""
        self.current = k
        for j, embedding in enumerate(self.hnet.embeddings):
            embedding.requires_grad_(j == k)  # earlier embeddings stay as they were learnt
        self.target = self.flatten(target).to(self.device)
        earlier = list(range(k)) if self.hparams.regulariser else []
        with torch.no_grad():
            self.frozen = self.hnet.flat_tasks(earlier).clone() if earlier else None

    def finish_task(self) -> None:
        self.tasks_done = self.current + 1
        self.target = self.frozen = None

    def on_fit_start(self) -> None:
        self.target = self.target.to(self.device)
        self.frozen = None if self.frozen is None else self.frozen.to(self.device)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["hyperfit_tasks_done"] = self.tasks_done

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.tasks_done = checkpoint.get("hyperfit_tasks_done", 0)

    # --- training ----------------------------------------------------------------------
    def configure_optimizers(self):
        k = self.current
        optimizer = torch.optim.Adam(
            [{"params": list(self.hnet.net.parameters())}, {"params": [self.hnet.embeddings[k]]}],
            lr=self.hparams.lr,
            fused=True,
        )  # fused: ~6x faster on 30-95 M CPU parameters
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=STEP_EPOCHS, gamma=STEP_GAMMA)
        return [optimizer], [scheduler]

    def loss_terms(self) -> dict[str, torch.Tensor]:
        """Task loss (eq. 4.12), output regulariser toward h* (eq. 4.13) and their sum."""
        k = self.current
        earlier = 0 if self.frozen is None else len(self.frozen)
        outputs = self.hnet.flat_tasks(list(range(k - earlier, k + 1)))  # (earlier + 1, N)
        task = huber_norm(outputs[-1], self.target)
        regulariser = huber_norm(outputs[:-1], self.frozen) if earlier else outputs.new_zeros(())
        return {"task_loss": task, "regulariser": regulariser, "loss": task + regulariser}

    def training_step(self, batch, batch_idx: int) -> dict[str, torch.Tensor]:
        """The loss terms of one full-batch step (``loss`` is optimised; ``hyperfit.LossRows`` records them all)."""
        return self.loss_terms()


def weight_match(generated: dict[str, torch.Tensor], original: dict[str, torch.Tensor]) -> dict:
    """How closely ``generated`` tensors match ``original``: relative L2 error of all entries,
    the largest absolute error and the tensor it is in."""
    diff = {name: (generated[name].float() - original[name].float()).flatten() for name in original}
    flat_diff = torch.cat(list(diff.values()))
    flat_original = torch.cat([t.float().flatten() for t in original.values()])
    worst = max(diff, key=lambda name: float(diff[name].abs().max()))
    return {
        "relative_error": float(flat_diff.norm() / flat_original.norm()),
        "max_abs_error": float(flat_diff.abs().max()),
        "worst_tensor": worst,
    }
