"""The task registry: a task is one file under ``vcrl/envs/`` whose class is decorated with ``@register_task``.

A task says which joints move, where its props spawn, what is rewarded and when it is solved;
``robot.IiwaWorld`` does the rest (scenes, drives, camera, the 32-entry state). Every module of
this package is imported when the registry is first read, so a new file is all a new task
needs: the CLI's ``--task`` choices, ``gym.make("vcrl/NAME-v0")``, the task sequences of
``vcrl encode`` / ``hyperfit`` / ``run`` and the tests parametrised over ``task_names()`` pick it up.

A task file derives from no other task: what several tasks share is a plain function, the arm's
geometry and the props in ``robot.py`` (``arm_pose``, ``track``, ``build_box``, ...), and here the
spawn, reward term and scripted controller of the tasks that push a box along a ray from the base
(``radial_spawn``, ``push_start``, ``tool_to_push_start_m``, ``push_along_ray``).
"""

from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path
from typing import Protocol

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.robot import ARM_POSE_JOINTS, BOX_HALF_SIZE_M, arm_pose, track
from vcrl.names import label_task

STUDY_TASKS = ("reaching", "pushing")  # the thesis's sequence, in its order: the default of every --tasks

_TASKS: dict[str, type] = {}
_loaded = False


class Task(Protocol):
    """What every task provides (``reaching.py`` and ``pushing.py`` are the examples); a task class derives
    from no other task's."""

    name: str  # lower-case identifier: --task NAME, gymnasium id vcrl/Name-v0
    initial_angles_deg: tuple[float, ...]  # the 7 joints' angles at every reset
    controlled_joints: tuple[int, int, int]  # the joints the 3-d action drives (velocity targets)
    has_object: bool  # a dynamic object fills the state's object entries; without one they stay zero
    penalises_floor_contact: bool  # the world reports robot-floor contact to ``reward`` (else all False)
    # optional (None where a task file does not set it): the initial log standard deviation of a PPO agent's actions
    # on this task, as RL Baselines3 Zoo tunes it per environment; None: Stable-Baselines3's 0 (a standard deviation
    # of 1 in the [-1, 1] action range). ``vcrl ppo --log-std-init`` overrides it
    ppo_log_std_init: float | None
    # optional (1 where a task file does not set it): raised when a change to the task (its spawn, reward or success)
    # makes the agents and datasets made before stale; manifests record it where it is not 1, and a run made with
    # another version is refused (retrain with --force)
    version: int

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
    if not hasattr(cls, "ppo_log_std_init"):
        cls.ppo_log_std_init = None
    elif cls.ppo_log_std_init is not None and not isinstance(cls.ppo_log_std_init, (int, float)):
        raise TypeError(f"task class {cls.__name__}'s ppo_log_std_init must be a number or None")
    if not hasattr(cls, "version"):
        cls.version = 1
    elif isinstance(cls.version, bool) or not isinstance(cls.version, int) or cls.version < 1:
        raise TypeError(f"task class {cls.__name__}'s version must be a positive integer")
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


def task_order(name: str, sequence=()) -> tuple:
    """Sort key that lists the tasks of ``sequence`` (a run's ``--tasks``) in its order, then the others as
    ``task_names`` does (unknown names last; a position's label, ``reaching@2``, after its task)."""
    task = label_task(name)
    if task in sequence:
        return (0, list(sequence).index(task), task, name)
    names = task_names()
    return (1, names.index(task) if task in names else len(names), task, name)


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


def initial_log_std(name: str) -> float | None:
    """Task ``name``'s ``ppo_log_std_init`` (None also for an unknown task, which the caller reports)."""
    _load()
    task = _TASKS.get(name)
    return None if task is None or task.ppo_log_std_init is None else float(task.ppo_log_std_init)


def task_version(name: str) -> int:
    """Task ``name``'s ``version`` (1 also for an unknown task, which the caller reports)."""
    _load()
    task = _TASKS.get(name)
    return 1 if task is None else task.version


def stale_task(name: str, recorded: int | None) -> str | None:
    """Why something made with version ``recorded`` of task ``name`` (None: made before tasks had versions, 1) is
    stale now, or None where it is current."""
    now, then = task_version(name), 1 if recorded is None else recorded
    if then == now:
        return None
    return f"was made with version {then} of the {name} task, which is at version {now} now (its definition changed)"


def make_task(name: str) -> Task:
    """The task object for ``name``."""
    check_tasks([name], "--task")
    return _TASKS[name]()


# --- pushing a box along a ray from the base (pushing_out.py, pulling_in.py) --------------------
PUSH_TOOL_HEIGHT_M = 0.04  # the tool point while it pushes: low on the box's face
APPROACH_HEIGHT_M = 0.15  # ... and while it moves around the box
STANDOFF_M = BOX_HALF_SIZE_M + 0.07  # tool point to box centre, along the push, before it pushes


def radial_spawn(
    rng: np.random.Generator, n: int, box_radius_range_m, target_offset_m: float, azimuth_half_range_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) target and box positions (box centre height) on one ray from the base: the ray within
    ``azimuth_half_range_rad`` of +y (where the arm starts), the box at a radius drawn from
    ``box_radius_range_m``, the target ``target_offset_m`` farther out (negative: nearer the base)."""
    alpha = rng.uniform(-azimuth_half_range_rad, azimuth_half_range_rad, n)
    radius = rng.uniform(*box_radius_range_m, n)
    ray = np.stack([np.sin(alpha), np.cos(alpha), np.zeros(n)], axis=1)
    height = np.array([0.0, 0.0, BOX_HALF_SIZE_M])
    return (radius + target_offset_m)[:, None] * ray + height, radius[:, None] * ray + height


def push_start(raw: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 3) where the tool point starts a push: on the box's far side from the target, ``STANDOFF_M`` from
    its centre, at ``PUSH_TOOL_HEIGHT_M`` (from ``IiwaWorld.read``'s raw state)."""
    flat = np.array([1.0, 1.0, 0.0])
    push = (raw["target_pos"] - raw["object_pos"]) * flat
    push /= np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-6)
    return raw["object_pos"] * flat - STANDOFF_M * push + [0.0, 0.0, PUSH_TOOL_HEIGHT_M]


def tool_to_push_start_m(raw: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) the tool point's distance in metres to ``push_start``: the term a box task's reward subtracts
    (scaled and capped by the task) so that the tool comes round to the box before the box can move."""
    return np.linalg.norm(raw["tip_pos"] - push_start(raw), axis=1)


def box_to_target_m(raw: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) the box's distance in metres to its target: what a box task scores."""
    return np.sqrt(np.square(raw["object_pos"] - raw["target_pos"]).sum(axis=1))


def approach_shaped_box_reward(
    distance_m: np.ndarray, success_distance_m: float, raw: dict[str, np.ndarray] | None
) -> tuple[np.ndarray, np.ndarray]:
    """(reward, success), each (N,), of a box task whose tool starts away from the box: pushing's
    ``max(1 - 2 d, -1) + 1[d < success]`` less ``0.5 min(tool_to_push_start_m, 2)`` where ``raw`` is given, so that
    the tool comes round to where a push starts before the box can move."""
    success = distance_m < success_distance_m
    reward = np.maximum(1.0 - 2.0 * distance_m, -1.0) + success
    if raw is not None:
        reward = reward - 0.5 * np.minimum(tool_to_push_start_m(raw), 2.0)
    return reward, success


def push_along_ray(raw: dict[str, np.ndarray], gain_per_s: float = 3.0) -> np.ndarray:
    """(N, 3) actions for joints 0, 1, 3 that push the box along its ray from the base toward the target
    (out or in).

    The tool point goes to the box's far side from the target (the side it pushes from) at 15 cm,
    comes down to 4 cm, then moves along the ray until the box's centre is within 2 cm of the target,
    and holds still there; it lifts and comes round again whenever the box has slid off its line.
    """
    box, target, tip = raw["object_pos"], raw["target_pos"], raw["tip_pos"]
    flat = np.array([1.0, 1.0, 0.0])
    push = (target - box) * flat
    push /= np.maximum(np.linalg.norm(push, axis=1, keepdims=True), 1e-6)
    behind = box * flat - STANDOFF_M * push  # where the tool point starts its push from
    to_tool = (tip - box) * flat
    along = np.sum(to_tool * push, axis=1)  # < 0: on the pushing side of the box
    across = np.linalg.norm(to_tool - along[:, None] * push, axis=1)
    remaining = np.sum((target - box) * push, axis=1)
    low = tip[:, 2] < PUSH_TOOL_HEIGHT_M + 0.03
    in_place = (along < -BOX_HALF_SIZE_M) & (across < np.where(low, 0.05, 0.03))  # once down, some slack
    goal = behind + [0.0, 0.0, APPROACH_HEIGHT_M]
    goal = np.where((in_place & ~low)[:, None], behind + [0.0, 0.0, PUSH_TOOL_HEIGHT_M], goal)
    stroke = box * flat + (np.clip(remaining - 0.01, 0.0, 0.06) - STANDOFF_M + 0.02)[:, None] * push
    goal = np.where((in_place & low)[:, None], stroke + [0.0, 0.0, PUSH_TOOL_HEIGHT_M], goal)
    left = np.linalg.norm((target - box) * flat, axis=1)
    slow = np.where(left < 0.12, 0.5, 1.0)[:, None]  # the box slides on after a fast push
    actions = slow * track(raw, arm_pose(goal), ARM_POSE_JOINTS, gain_per_s)
    return np.where((left < 0.02)[:, None], 0.0, actions)  # there: hold still, or the next push overshoots
