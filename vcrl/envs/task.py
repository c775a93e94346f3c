"""The task registry: a task is one file under ``vcrl/envs/`` whose class is decorated with ``@register_task``.

A task says which joints move, where its props spawn, what is rewarded and when it is solved;
``robot.IiwaWorld`` does the rest (scenes, drives, camera, the 32-entry state). Every module of
this package is imported when the registry is first read, so a new file is all a new task
needs: the CLI's ``--task`` choices, ``gym.make("vcrl/NAME-v0")``, the task sequences of
``vcrl encode`` / ``hyperfit`` / ``run`` and the tests parametrised over ``task_names()`` pick it up.
"""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path
from typing import Protocol

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.names import label_task

STUDY_TASKS = ("reaching", "pushing")  # the thesis's sequence, in its order: the default of every --tasks

_TASKS: dict[str, type] = {}
_loaded = False


class Task(Protocol):
    """What every task provides (``reaching.py`` and ``pushing.py`` are the examples)."""

    name: str  # lower-case identifier: --task NAME, gymnasium id vcrl/Name-v0
    initial_angles_deg: tuple[float, ...]  # the 7 joints' angles at every reset
    controlled_joints: tuple[int, int, int]  # the joints the 3-d action drives (velocity targets)
    has_object: bool  # a dynamic object fills the state's object entries; without one they stay zero
    penalises_floor_contact: bool  # the world reports robot-floor contact to ``reward`` (else all False)

    def build_props(self, sapien, scene) -> tuple:
        """(target, object or None): the task's actors in ``scene``; the camera must see the target."""

    def sample_spawn(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(n, 3) target positions and (n, 3) object positions (or None), relative to the base."""

    def distance(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N,) the task's distance in metres from ``IiwaWorld.read``'s raw state."""

    def reward(self, distance_m: np.ndarray, floor_contact: np.ndarray, raw=None) -> tuple[np.ndarray, np.ndarray]:
        """(reward, success), each (N,); ``raw`` (``IiwaWorld.read``'s state) for a task that shapes its reward."""

    def scripted_action(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        """(N, 3) actions of a hand-written controller that solves the task (no learning)."""


def register_task(cls: type) -> type:
    """Class decorator: add a task to the registry (and so to gymnasium, the CLI and the pipeline)."""
    missing = [name for name in Task.__annotations__ if not hasattr(cls, name)]
    missing += [
        name
        for name in ("build_props", "sample_spawn", "distance", "reward", "scripted_action")
        if not callable(getattr(cls, name, None))
    ]
    if missing:
        raise TypeError(f"task class {cls.__name__} lacks {', '.join(missing)} (see vcrl.envs.task.Task)")
    if len(cls.controlled_joints) != 3:
        raise TypeError(f"task {cls.name!r} must control 3 joints (the action is 3-d), not {cls.controlled_joints}")
    other = _TASKS.get(cls.name)
    if other is not None and other.__qualname__ != cls.__qualname__:
        raise TypeError(
            f"two tasks are named {cls.name!r}: {other.__module__}.{other.__qualname__} and "
            f"{cls.__module__}.{cls.__qualname__}"
        )
    _TASKS[cls.name] = cls
    return cls


def gym_id(name: str) -> str:
    """The gymnasium id of task ``name``: ``vcrl/Reaching-v0``, ``vcrl/BallRolling-v0`` for ``ball_rolling``."""
    return "vcrl/" + "".join(part.capitalize() for part in name.split("_")) + "-v0"


def _load() -> None:
    """Import every module of ``vcrl.envs``, so that every task file has registered its task."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module in pkgutil.iter_modules([str(Path(__file__).parent)]):  # this package's folder
        if not module.name.startswith("_"):
            importlib.import_module(f"{__package__}.{module.name}")


def task_names() -> list[str]:
    """Every registered task: the study's two in their order, then the others alphabetically."""
    _load()
    return [t for t in STUDY_TASKS if t in _TASKS] + sorted(t for t in _TASKS if t not in STUDY_TASKS)


def task_order(name: str) -> tuple:
    """Sort key that lists tasks as ``task_names`` does (unknown names last; a position's label, ``reaching@2``,
    after its task)."""
    names, task = task_names(), label_task(name)
    return (names.index(task) if task in names else len(names), task, name)


def check_tasks(tasks, option: str = "--tasks") -> list[str]:
    """``tasks`` as a list, or a RunError naming the first unknown one and the registered ones."""
    tasks = list(tasks)
    names = task_names()
    unknown = [t for t in tasks if t not in names]
    if unknown:
        raise RunError(f"unknown task {unknown[0]!r} in {option}: choose from {', '.join(names)}")
    if not tasks:
        raise RunError(f"{option} names no task: choose from {', '.join(names)}")
    return tasks


def make_task(name: str) -> Task:
    """The task object for ``name``."""
    check_tasks([name], "--task")
    return _TASKS[name]()
