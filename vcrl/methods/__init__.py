"""The continual-RL methods of ``vcrl ppo --sequence T1,T2,... --method NAME``: one file each, as a task is.

A method is what protects an earlier task while one PPO agent (the study's actor-critic, the task's position
given as a one-hot input: Continual World's setting, Wołczyk et al. 2021) learns the next. It is one module of
this package whose class derives from ``Method`` and is decorated with ``@register_method``, which checks it
when the class is defined. The class declares

- ``name`` (``--method NAME``) and ``summary`` (one line: what protects the earlier tasks);
- ``Options``, a frozen dataclass whose fields are made with ``option``: each its default, a line of help, the
  paper (or the reasoning) the default comes from and its bounds;
- the hooks the sequence trainer (``vcrl.continual_ppo``) calls: ``attach`` (the optimiser's step), ``before_step``
  (after PPO's gradient is clipped), ``start_task``, ``end_task`` (with ``task_states`` states of the task, if it
  asks for any), ``view`` (the weights a task is scored with), ``state_dict`` / ``load_state_dict`` (tensors only:
  what a snapshot keeps for resuming and scoring), and the class-level ``phases`` and ``check`` that plan a run.

The registry gives the rest: ``--method``'s choices and help, an option ``--NAME-OPTION`` of ``vcrl ppo`` for each
option (``click_options``), the ``options`` a manifest records and compares on resume, the sweep file's
``method_options``, the report's description of the methods and the tests that loop over every method. Every
module here is imported when the registry is first read; none imports torch before a hook runs, so that the
command line reads the options without it.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from vcrl.registry import NoOptions, Registry, option

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = ["Method", "NoOptions", "option", "register_method", "make_method", "method_class", "method_names"]


class Method:
    """No protection: the base of every method (``finetune`` is this and nothing more). Its state is tensors only."""

    name: ClassVar[str]
    summary: ClassVar[str]
    Options: ClassVar[type] = NoOptions

    def __init__(self, num_tasks: int, options: Any = None, seed: int = 0):
        """``options``: an instance of ``Options`` (its defaults where None); ``seed``: the agent's, for what a
        method draws at random (bc's batches of kept states)."""
        self.num_tasks = num_tasks
        self.options = self.Options() if options is None else options
        self.task = 0  # the task being learnt
        self.finished = 0  # tasks whose training is over and consolidated (``end_task``, ``end_retrain``)
        self._hooks: list = []

    # --- planning a run (class-level: before any model exists) ---------------------------------------------------
    @classmethod
    def phases(cls, config) -> list[dict]:
        """Each training phase of ``config`` (a ``vcrl.continual_ppo.SequenceConfig``): the positions it trains and
        its step range; by default every position in turn for its task's steps."""
        n = config.steps_per_task
        return [{"positions": [k], "start": k * n, "end": (k + 1) * n} for k in range(len(config.tasks))]

    @classmethod
    def check(cls, config) -> str | None:
        """Why this method cannot train ``config`` (a sentence naming the option to change), or None."""
        return None

    # --- the hooks the trainer calls ------------------------------------------------------------------------------
    def attach(self, policy: nn.Module) -> None:
        """Hook the policy's optimiser (again after a snapshot was loaded)."""
        for hook in self._hooks:
            hook.remove()
        self.policy = policy
        self._hooks = [policy.optimizer.register_step_pre_hook(lambda *_: self.before_step())]

    def before_step(self) -> None:
        """Called after PPO's gradient is clipped, before Adam steps: where a penalty adds its gradient."""

    def start_task(self, k: int) -> None:
        """Task ``k`` begins: a fresh optimiser state (Continual World's ``reset_optimizer_on_task_change``)."""
        self.task = k
        clear_optimizer_state(self.policy.optimizer)

    def task_states(self, k: int) -> int:
        """How many states of task ``k`` under the current policy ``end_task`` wants (0: none)."""
        return 0

    def end_task(self, k: int, observations: torch.Tensor | None) -> None:
        """Task ``k``'s training is over; ``observations``: ``task_states(k)`` states of it (or None)."""

    def pruned(self, k: int) -> bool:
        """Whether a phase's mid-point consolidation (PackNet's pruning) of task ``k`` is done."""
        return True

    def end_retrain(self, k: int) -> None:
        """Task ``k``'s training after its mid-point consolidation is over."""

    @contextlib.contextmanager
    def view(self, k: int):
        """The weights task ``k`` is scored with, inside the block."""
        yield

    def penalty(self) -> torch.Tensor:
        """The penalty the current weights pay (0 without one)."""
        import torch

        return torch.zeros(())

    def resume_problem(self) -> str | None:
        """Why a loaded state can be scored but not trained further (a state of an earlier vcrl), or None."""
        return None

    def state_dict(self) -> dict[str, torch.Tensor]:
        import torch

        return {"task": torch.tensor(self.task), "finished": torch.tensor(self.finished)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.task, self.finished = int(state["task"]), int(state["finished"])


def clear_optimizer_state(optimizer) -> None:
    """Forget Adam's moments and step counts (a fresh optimiser on the same parameters, hooks kept)."""
    optimizer.state.clear()


ORDER = ("finetune", "l2", "ewc", "packnet", "bc", "multitask")  # the tables' order: the field's, then its references
METHODS = Registry("method", "--method", __name__, Path(__file__).parent, Method, ORDER)

register_method = METHODS.register  # class decorator: add a method to the registry, checking what it declares
method_names = METHODS.names  # every registered method, in the tables' order (ORDER), then the others
method_order = METHODS.order_key
method_class = METHODS.get  # the registered method NAME; RunError naming the choices if there is none
default_options = METHODS.default_options
option_flag = METHODS.option_flag
click_options = METHODS.click_options
parse_options = METHODS.parse_options  # a method's options, its defaults under the given ones, each checked


def recorded_options(config: dict) -> dict:
    """The options a sequence agent's manifest ``config`` records for its method (``Registry.recorded_options``)."""
    return METHODS.recorded_options(config.get("method"), config)


def options_from_flags(method: str, values: dict) -> dict:
    """``--method``'s options from the generated flags' ``values``; RunError where another method's was given."""
    return METHODS.options_from_flags([method], values)[method]


def make_method(name: str, num_tasks: int, options: dict | None = None, seed: int = 0) -> Method:
    """A fresh ``name`` method over ``num_tasks`` tasks with ``options`` (its defaults where not given)."""
    cls = method_class(name)
    return cls(num_tasks, cls.Options(**parse_options(name, options or {})), seed)
