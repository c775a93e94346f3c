"""One PPO agent through a task sequence, Continual World's setting: ``vcrl ppo --sequence A,B,... --method M``.

The study's actor-critic and PPO (thesis Table 4.5) learn the positions of the sequence one after the other,
each for the steps a single task takes, its learning rate decaying over each position as over a single task's
run and Adam's state cleared at every change (Continual World's ``reset_optimizer_on_task_change``). The
position is the agent's input as a one-hot after the observation (Continual World's), and there is one output
head: the study's network has one, and with a head per task the fine-tuning baseline would already keep part of
each task apart, so that what a method adds would not show. ``multitask`` is the reference: one agent on every
position at once, the instances spread over them, for as many steps as the whole sequence. What protects an
earlier position is the method's, one file of ``vcrl.methods`` each with its options' defaults and their sources;
the trainer calls its hooks.

    RUN/sequence/METHOD-OBS-seedS/
        manifest.json            config (the sequence among it), the positions' step ranges, status
        snapshots/step_N.zip     SB3 snapshots (and .pt weights), every snapshot_every steps and at each
                                 position's end; step_N.method.pt: the method's state there (tensors only)
        logs/                    SB3's progress.csv

A run resumes from its newest snapshot: the method's state beside it says which positions were already
consolidated (EWC's Fisher, PackNet's pruning), so the result is that of an uninterrupted run up to PPO's
sampling.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from vcrl.agents import (
    NUM_ENVS,
    SNAPSHOT_EVERY,
    STUDY_HYPERPARAMETERS,
    TOTAL_STEPS,
    load_sequence_snapshot,
    method_state_path,
    new_model,
    newest_readable,
    position_config,
    record_finished,
    save_snapshot,
    train_unless_finished,
    trained_status,
)
from vcrl.checkpoints import RunError, atomic_path, clear_partials, package_versions, source_commit, write_json
from vcrl.devices import resolve_device
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.task import check_tasks, initial_log_std, stale_task, task_version
from vcrl.methods import make_method, method_class, parse_options, recorded_options
from vcrl.names import OBS_TYPES, sequence_labels
from vcrl.run_dir import MANIFEST, SNAPSHOT_DIR, RunDir, snapshot_path, snapshots


@dataclass
class SequenceConfig:
    """Everything that decides a sequence run; stored in its manifest."""

    tasks: list[str]
    method: str = "finetune"
    obs: str = "numeric"
    steps_per_task: int = TOTAL_STEPS
    num_envs: int = NUM_ENVS
    seed: int = 0
    snapshot_every: int = SNAPSHOT_EVERY
    device: str = "auto"
    options: dict = field(default_factory=dict)  # the method's options (``vcrl.methods``); its defaults where not given
    backbone: str | None = None
    backbone_weights: str | None = None
    backbone_runtime: str = "auto"
    encoder_seed: int = 0
    hyperparameters: dict = field(default_factory=lambda: dict(STUDY_HYPERPARAMETERS))
    log_std_init: float | None = None  # every position's initial action log-std; None: each position's task's own
    task_versions: list[int] | None = None  # each position's task definition (Task.version); None: the registered

    def __post_init__(self):
        if self.task_versions is None:
            self.task_versions = [task_version(task) for task in self.tasks]
        self.options = parse_options(self.method, self.options)

    @property
    def method_options(self):
        """The method's options as its ``Options`` dataclass."""
        return method_class(self.method).Options(**self.options)

    @property
    def position_log_stds(self) -> list[float]:
        """Each position's initial log-std (``vcrl.models.policy.PositionStdActorCritic``'s rows): ``log_std_init``
        where given, else the position's task's ``ppo_log_std_init`` (SB3's 0 where it has none)."""
        if self.log_std_init is not None:
            return [float(self.log_std_init)] * len(self.tasks)
        return [initial_log_std(task) or 0.0 for task in self.tasks]

    @property
    def labels(self) -> list[str]:
        return sequence_labels(self.tasks)

    @property
    def steps(self) -> int:
        """Steps in all: every position's (multitask: as many, over every position at once)."""
        return self.steps_per_task * len(self.tasks)

    @property
    def rollout_steps(self) -> int:
        return self.num_envs * self.hyperparameters["n_steps"]

    def phases(self) -> list[dict]:
        """Each training phase, as the method plans them: the position(s) it trains, its step range and where a
        consolidation falls inside it (``prune_at``: PackNet's pruning)."""
        return method_class(self.method).phases(self)

    def record(self) -> dict:
        return asdict(self)

    def validate(self) -> None:
        check_tasks(self.tasks, "--sequence")
        method = method_class(self.method)
        if self.obs not in OBS_TYPES:
            raise RunError(f"--obs {self.obs!r} is not available: choose one of {', '.join(OBS_TYPES)}")
        if self.steps_per_task < self.rollout_steps or self.steps_per_task % self.rollout_steps:
            raise RunError(
                f"--steps {self.steps_per_task} (per task) must be a positive multiple of one rollout "
                f"({self.num_envs} instances x {self.hyperparameters['n_steps']} steps = {self.rollout_steps})"
            )
        if self.snapshot_every < 1 or self.snapshot_every % self.rollout_steps:
            raise RunError(
                f"--snapshot-every {self.snapshot_every} must be a positive multiple of one rollout "
                f"({self.rollout_steps} steps)"
            )
        problem = method.check(self)
        if problem:
            raise RunError(problem)

    def same_run_as(self, other: dict) -> str | None:
        """Why a run made with ``other`` (a manifest's config) is not this one (None where it is)."""
        for key in ("tasks", "method", "obs", "steps_per_task", "num_envs", "seed", "snapshot_every"):
            if other.get(key) != getattr(self, key):
                return (
                    f"was trained with {key} {other.get(key)!r}, not {getattr(self, key)!r}: resume it with the same "
                    "options, or use --force to start over"
                )
        for task, recorded in zip(self.tasks, other.get("task_versions") or [1] * len(self.tasks)):
            stale = stale_task(task, recorded)
            if stale:
                return f"{stale}; use --force to train it again"
        recorded = recorded_options(other)
        if recorded != self.options:
            changed = next(k for k in self.options if recorded.get(k) != self.options[k])
            return (
                f"was trained with {self.method}'s {changed} {recorded.get(changed)!r}, not {self.options[changed]!r}: "
                "resume it with the same options, or use --force to start over"
            )
        keys = ["hyperparameters", "log_std_init"]
        if self.obs != "numeric":
            keys += ["backbone", "backbone_weights", "encoder_seed"]
        for key in keys:
            if other.get(key) != getattr(self, key):
                return f"was trained with another {key} ({other.get(key)!r}); use --force to start over"
        return None

    def position_config(self, k: int) -> dict:
        """A single-task agent's config for position ``k`` (``vcrl.agents.position_config``)."""
        return position_config(self.record(), k)


def config_for_scale(scale, method: str, seed: int, device: str = "cpu") -> SequenceConfig:
    """The ``SequenceConfig`` of a scale's numeric agent through its task sequence (a single task's numbers), with
    the options the scale gives the method (``Scale.sequence_options``)."""
    return SequenceConfig(
        tasks=list(scale.tasks),
        method=method,
        options=dict(scale.sequence_options.get(method, {})),
        steps_per_task=scale.numeric_steps,
        num_envs=scale.numeric_envs,
        seed=seed,
        snapshot_every=scale.numeric_snapshot_every,
        device=device,
        log_std_init=scale.ppo_log_std_init,
    )


def sequence_status(run: str | Path, config: SequenceConfig) -> str:
    """FINISHED, PARTIAL or NEW: what ``run`` holds of the sequence agent of ``config``."""
    directory = RunDir(run).sequence_agent(config.method, config.obs, config.seed)
    return trained_status(directory, lambda other: config.same_run_as(other) is None)


class PhaseDecay:
    """The study's learning rate ``lr0 * exp(-factor * f)``, ``f`` the fraction of the phase done, for one SB3
    ``learn`` call that ends at step ``learn_end`` (SB3 passes ``1 - num_timesteps / learn_end``)."""

    def __init__(self, start: int, end: int, learn_end: int, initial: float, factor: float):
        self.start, self.end, self.learn_end, self.initial, self.factor = start, end, learn_end, initial, factor

    def __call__(self, progress_remaining: float) -> float:
        done = (1.0 - progress_remaining) * self.learn_end
        return self.initial * math.exp(-self.factor * (done - self.start) / (self.end - self.start))


def split_instances(num_envs: int, parts: int) -> list[int]:
    """``num_envs`` instances over ``parts`` positions, as evenly as they go (the first ones get the rest)."""
    return [num_envs // parts + (i < num_envs % parts) for i in range(parts)]


def sequence_env(run: Path, config: SequenceConfig, positions: list[int], device: str):
    """The ``TaskInputVecEnv`` of ``positions`` (one, or every one for multitask), under SB3's ``VecMonitor``."""
    from stable_baselines3.common.vec_env import VecMonitor

    from vcrl.envs.vec import TaskInputVecEnv, make_vec_env
    from vcrl.observers import agent_source, make_observer

    parts = []
    for k, count in zip(positions, split_instances(config.num_envs, len(positions))):
        source = agent_source(run, config.position_config(k), device)
        observer = None if source is None else make_observer(source)
        env = make_vec_env(config.tasks[k], count, config.obs, seed=config.seed + 1009 * k, observer=observer)
        parts.append((env, k))
    return VecMonitor(TaskInputVecEnv(parts, len(config.tasks)))


def train_sequence(
    run: str | Path, config: SequenceConfig, resume: bool | None = False, force: bool = False, progress: bool = True
) -> Path:
    """Train (or resume) one agent through ``config.tasks`` with ``config.method``; returns its directory.
    ``resume`` and ``force`` as for ``vcrl.ppo.train_ppo``."""
    from vcrl.processes import torch_threads

    config.validate()
    device = resolve_device(config.device)
    threads = 1 if device == "cpu" and config.obs == "numeric" else torch.get_num_threads()
    run = RunDir(run)
    directory = run.sequence_agent(config.method, config.obs, config.seed)
    with torch_threads(threads), run.hold(directory):
        return _train(run, directory, config, device, resume, force, progress)


def train_sequence_agent(run: str | Path, config: SequenceConfig, progress: bool = False) -> dict:
    """The sequence agent of ``config``, trained, continued from its last snapshot, or left as it is when finished
    (how sweeps train them). Returns ``{"resumed_from": steps or None, "skipped": bool}``."""
    directory = RunDir(run).sequence_agent(config.method, config.obs, config.seed)
    return train_unless_finished(
        directory, sequence_status(run, config), lambda: train_sequence(run, config, resume=None, progress=progress)
    )


def _train(run: RunDir, directory: Path, config: SequenceConfig, device: str, resume, force, progress) -> Path:
    from stable_baselines3.common.logger import configure

    def problem(manifest: dict) -> str | None:
        return config.same_run_as(manifest.get("config", {}))

    manifest = run.claim(directory, "sequence agent", problem, resume, force, made_by="vcrl ppo --sequence")
    if manifest is not None and not snapshots(directory):
        if resume:
            raise RunError(f"{directory} has no snapshot to resume from; use --force to start over")
        run.clear(directory)
        manifest = None
    if manifest is not None and manifest.get("status") == "finished" and resume is None:
        return directory
    phases = config.phases()
    protection = make_method(config.method, len(config.tasks), config.options, config.seed)
    first = _phase_at(phases, 0 if manifest is None else snapshots(directory)[-1][0])
    env = sequence_env(run.path, config, phases[first]["positions"], device)
    try:
        if manifest is None:
            directory.mkdir(parents=True, exist_ok=True)
            model = new_model(
                env,
                seed=config.seed,
                device=device,
                hyperparameters=config.hyperparameters,
                position_log_stds=config.position_log_stds,
            )
            protection.attach(model.policy)
            manifest = {
                "stage": "ppo-sequence",
                "config": config.record(),
                "labels": config.labels,
                "position_log_stds": config.position_log_stds,
                "phases": phases,
                "versions": package_versions(),
                "source": source_commit(),
                "status": "running",
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
            write_json(directory / MANIFEST, manifest)
            _save(model, protection, directory)
        else:
            clear_partials(directory / SNAPSHOT_DIR)
            model, protection = _newest_readable(directory, env, device, config)
            if tuple(model.policy.log_std.shape) != (len(config.tasks), env.action_space.shape[0]):
                raise RunError(
                    f"{directory} was trained by an earlier vcrl with one log-std for the whole sequence (a log-std "
                    "per position now): use --force to train it again"
                )
            stale = protection.resume_problem()
            if stale:
                raise RunError(f"{directory} {stale}: use --force to train it again")
            if _phase_at(phases, model.num_timesteps) != first:  # the newest snapshot did not read: an earlier one
                first = _phase_at(phases, model.num_timesteps)
                env.close()
                env = sequence_env(run.path, config, phases[first]["positions"], device)
                model.set_env(env)
            env.venv.seed(config.seed + model.num_timesteps)
        model.set_logger(configure(str(directory / "logs"), ["csv"]))
        started = time.perf_counter()
        for index in range(first, len(phases)):
            if index != first:
                env.close()
                env = sequence_env(run.path, config, phases[index]["positions"], device)
                model.set_env(env)
            _train_phase(model, env, protection, config, phases[index], directory, progress)
        record_finished(directory, manifest, started, model.num_timesteps)
    finally:
        env.close()
    return directory


def _phase_at(phases: list[dict], step: int) -> int:
    """The phase a run at ``step`` is in (a phase's last step still belongs to it: its consolidation may be due)."""
    for index, phase in enumerate(phases):
        if step <= phase["end"]:
            return index
    return len(phases) - 1


def _train_phase(model, env, protection, config: SequenceConfig, phase: dict, directory: Path, progress) -> None:
    """Train one phase from wherever the model is in it, with its consolidations (each at most once)."""
    from vcrl.agents import snapshots_and_progress

    k = phase["positions"][0]
    sequential = len(phase["positions"]) == 1  # one position a phase: it starts and ends a task
    if sequential and protection.task < k:
        protection.start_task(k)
    labels = "+".join(config.labels[p] for p in phase["positions"])

    def learn_until(end: int) -> None:
        if model.num_timesteps >= end:
            return
        model.lr_schedule = PhaseDecay(
            phase["start"],
            phase["end"],
            end,
            config.hyperparameters["learning_rate"],
            config.hyperparameters["lr_decay_factor"],
        )
        callback = snapshots_and_progress(
            directory,
            config.steps,
            config.snapshot_every,
            f"{config.method} {labels} seed {config.seed}",
            progress,
            save=lambda m: _save(m, protection, directory),
        )
        model.learn(end - model.num_timesteps, callback=callback, reset_num_timesteps=False)

    prune_at = phase.get("prune_at")
    if prune_at is not None:
        learn_until(prune_at)
        if not protection.pruned(k):
            protection.end_task(k, None)
            _save(model, protection, directory)
    learn_until(phase["end"])
    if sequential and protection.finished <= k:
        if prune_at is None:
            wanted = protection.task_states(k)  # EWC's Fisher's states, the states bc keeps
            protection.end_task(k, _task_states(model, env, wanted, config.seed) if wanted else None)
        else:
            protection.end_retrain(k)
        protection.finished = k + 1
        _save(model, protection, directory)
    elif not sequential and snapshots(directory)[-1][0] != model.num_timesteps:
        _save(model, protection, directory)


def _task_states(model, env, count: int, seed: int) -> torch.Tensor:
    """``count`` observations of one fresh episode of every instance under the current policy (sampled actions, as
    in training), drawn uniformly with ``seed``: the states EWC's Fisher averages over."""
    observations = []
    obs = env.reset()
    for _ in range(EPISODE_STEPS):
        observations.append(obs)
        actions, _ = model.predict(obs, deterministic=False)
        obs, _, _, _ = env.step(actions)
    states = np.concatenate(observations)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(states), min(count, len(states)), replace=False)
    model._last_obs = None  # the next learn call starts fresh episodes
    return torch.as_tensor(states[np.sort(chosen)], dtype=torch.float32, device=model.device)


def _save(model, protection, directory: Path) -> Path:
    """The method's state, then the snapshot (whose zip marks it taken)."""
    path = snapshot_path(directory, model.num_timesteps)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(method_state_path(path)) as tmp:
        torch.save(protection.state_dict(), tmp)
    return save_snapshot(model, directory)


def _newest_readable(directory: Path, env, device: str, config: SequenceConfig):
    """(model, protection) of the newest snapshot that reads (``vcrl.agents.newest_readable``)."""
    return newest_readable(
        snapshots(directory),
        lambda path: load_sequence_snapshot(path, config.method, len(config.tasks), device, env, config),
    )
