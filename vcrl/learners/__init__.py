"""The SRL learners of ``vcrl encode --learner NAME``: one file each, as a task and a continual-RL method are.

Every learner trains the same SRL encoder, inverse and reward models and probes with the same loss, batches,
epochs and step decay (``vcrl.models.learners.SRLLearner``, the one Lightning module); a learner says where the
encoder's weights come from and what protects the earlier tasks. It is one module of this package whose class
derives from ``Learner`` and is decorated with ``@register_learner``, which checks it when the class is defined.
The class declares its ``name``, a one-line ``summary``, whether it is one of the study's three (``study``),
its ``Options`` (a frozen dataclass of ``vcrl.registry.option`` fields, each default with its source) and the
hooks the module and ``vcrl.encode`` call:

- ``build`` (its encoder and state), ``encoder_weights`` and ``trained_encoder`` (the weights that encode a
  position, those its optimiser steps), ``start_task``;
- in a training step: ``before_clip`` (after the backward pass), ``after_clip`` (where a penalty or CSRL's
  look-ahead adds its gradient to the clipped SRL one), ``after_step``;
- rehearsal: ``rehearsal_sizes`` and ``rehearsal_data`` (earlier positions' points in every batch),
  ``rehearsed_loss``, ``stored_points``;
- ``consolidate`` at a task's end (with the task's training batches where ``wants_batches``);
- what the dry run and the stage's estimate say of it (``later_step``, ``timed_steps``, ``step_cost``).

The registry gives the rest: ``--learner``'s choices and words (study, baselines, all), an option
``--NAME-OPTION`` of ``vcrl encode`` per option, the options a checkpoint's hyperparameters and the manifest
record, and the tests that loop over every learner. No module here imports torch before a hook runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from vcrl.registry import NoOptions, Registry, option

if TYPE_CHECKING:
    import torch

__all__ = ["Learner", "NoOptions", "option", "register_learner", "learner_class", "learner_names"]


class Learner:
    """One encoder trained on every task in turn, nothing protecting the earlier ones: the forgetting model, and
    the base of every learner."""

    name: ClassVar[str]
    summary: ClassVar[str]
    Options: ClassVar[type] = NoOptions
    study: ClassVar[bool] = False  # one of the study's three (thesis 4.2); else a baseline the field compares with
    rehearses: ClassVar[bool] = False  # the earlier positions' points come back in every batch: their heads train
    wants_batches: ClassVar[bool] = False  # consolidate takes the finished task's training batches
    later_step: ClassVar[str] = ""  # what a later task's step adds (the dry run measures it apart); "": nothing
    timed_steps: ClassVar[int] = 10  # steps the dry run times per task, after one (tens of ms each)

    def __init__(self, options: Any = None):
        self.options = self.Options() if options is None else options

    # --- the encoder --------------------------------------------------------------------------------------------
    def build(self, module, feature_dim: int, num_tasks: int, seed: int) -> None:
        """Give ``module`` its encoder weights and any state (buffers) of its own."""
        from vcrl.models.srl import Encoder

        module.encoder = Encoder(feature_dim)

    def encoder_weights(self, module, k: int) -> list[torch.Tensor]:
        """The encoder weights position ``k`` is encoded with."""
        return list(module.encoder.weights)

    def trained_encoder(self, module, k: int) -> list:
        """The parameters the encoder's optimiser steps at position ``k``."""
        return list(module.encoder.parameters())

    def start_task(self, module, k: int) -> None:
        """Position ``k`` begins (after the module froze the other positions' heads and probes)."""

    # --- a training step ----------------------------------------------------------------------------------------
    def before_clip(self, module) -> Any:
        """After the backward pass, before the gradient is clipped; what it returns goes to ``after_step``."""
        return None

    def keeps_graph(self, module) -> bool:
        """Whether the backward pass keeps its graph for a second one in ``after_clip`` (CSRL's look-ahead)."""
        return False

    def after_clip(self, module, optimizer, terms: dict) -> None:
        """After the SRL gradient is clipped, before the optimiser steps: a penalty's gradient goes here (its value
        into ``terms``, logged under its name)."""

    def after_step(self, module, before: Any) -> None:
        """After the optimiser stepped."""

    # --- rehearsal ----------------------------------------------------------------------------------------------
    def rehearsal_sizes(self, k: int) -> list[int]:
        """Anchors per batch of each earlier position at position ``k`` (none: no rehearsal)."""
        return []

    def rehearsal_data(self, data, j: int, seed: int):
        """What of position ``j``'s ``vcrl.encode.TaskData`` comes back in later batches."""
        return data

    def rehearsed_loss(self, loss: torch.Tensor, earlier: torch.Tensor) -> torch.Tensor:
        """The loss of a batch from its own ``loss`` and the earlier positions' ``earlier`` (one loss each)."""
        return loss

    def stored_points(self, positions: list) -> int:
        """Training points kept after the sequence (``positions``: each position's ``TaskData``)."""
        return 0

    def data_warning(self, earlier: dict[str, int]) -> str | None:
        """A warning where an option does not fit the data (``earlier``: each earlier task's training points)."""
        return None

    # --- a task's end, costs ------------------------------------------------------------------------------------
    def consolidate(self, module, batches: list[dict] | None) -> None:
        """The current task's training is over (``batches``: its training batches, where ``wants_batches``)."""

    def step_cost(self, plain_s: float, csrl_s: float, num_tasks: int) -> float:
        """The stage estimate's seconds of one step, on average over ``num_tasks`` positions."""
        return plain_s

    def on_save_checkpoint(self, module, checkpoint: dict) -> None:
        """What a checkpoint keeps beside the module's tensors."""

    def on_load_checkpoint(self, module, checkpoint: dict) -> None:
        """Read back what ``on_save_checkpoint`` kept."""

    def to_device(self, module) -> None:
        """Move state that is not a buffer to the module's device (at the start of a fit)."""


STUDY = ("oracle", "forgetting", "csrl")  # the study's three (thesis 4.2), in its order
ORDER = STUDY + ("ewc", "si", "replay", "multitask")  # then the baselines the field compares with
LEARNERS = Registry("learner", "--learner", __name__, Path(__file__).parent, Learner, ORDER)

register_learner = LEARNERS.register  # class decorator: add a learner to the registry, checking what it declares
learner_names = LEARNERS.names  # every registered learner: the study's three, the baselines, then the others
learner_order = LEARNERS.order_key
learner_class = LEARNERS.get


def learner_groups() -> dict[str, list[str]]:
    """``--learner``'s words: ``study``, ``baselines`` (every other learner) and ``all``."""
    names = learner_names()
    study = [n for n in names if learner_class(n).study]
    return {"study": study, "baselines": [n for n in names if n not in study], "all": names}


def make_learner(name: str, options: dict | None = None) -> Learner:
    """Learner ``name`` with ``options`` (its defaults where not given)."""
    cls = learner_class(name)
    return cls(cls.Options(**LEARNERS.parse_options(name, options or {})))
