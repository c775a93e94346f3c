"""Train the study's PPO agents with Stable-Baselines3: ``vcrl ppo`` calls ``train_ppo``.

Hyperparameters are thesis Table 4.5. Every rollout is one whole 250-step episode of every
instance (n_steps = episode length), so snapshots and resumes fall on episode boundaries.
"""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from vcrl.agents import (
    NUM_ENVS,
    SNAPSHOT_EVERY,
    STUDY_HYPERPARAMETERS,
    TOTAL_STEPS,
    load_snapshot,
    new_model,
    newest_readable,
    record_finished,
    save_policy_weights,
    save_snapshot,
    snapshots_and_progress,
    train_unless_finished,
    trained_status,
)
from vcrl.checkpoints import RunError, clear_partials, package_versions, source_commit, write_json
from vcrl.devices import resolve_device
from vcrl.envs.task import check_tasks, initial_log_std, stale_task, task_version
from vcrl.envs.vec import make_vec_env
from vcrl.learners import learner_names
from vcrl.names import ENCODER_OF, OBS_TYPES, obs_label, unique_tasks
from vcrl.run_dir import MANIFEST, SNAPSHOT_DIR, RunDir, snapshot_path, snapshots
from vcrl.scales import IMAGE_FRAMES_PER_S_CPU, IMAGE_FRAMES_PER_S_GPU, NUMERIC_STEPS_PER_S_CPU, Scale
from vcrl.stages import Estimate, StageContext, combined_status


@dataclass
class PPOConfig:
    """Everything that decides a PPO run; stored in its manifest."""

    task: str
    obs: str = "numeric"
    steps: int = TOTAL_STEPS
    num_envs: int = NUM_ENVS
    seed: int = 0
    snapshot_every: int = SNAPSHOT_EVERY
    device: str = "auto"
    backbone: str | None = None  # image-based observations: None = the encoder's backbone (or the default one)
    backbone_weights: str | None = None
    backbone_runtime: str = "auto"  # how frames are encoded (models/backbone.RUNTIMES); not part of what decides a run
    encoder_seed: int = 0  # srl / csrl: which `vcrl encode` seed's encoder the agent observes through
    encoder_learner: str | None = None  # srl: the SRL learner whose latents it observes (None: the oracle's)
    env_workers: int = 0  # processes the instances are split over; 0: one per torch thread for image obs on the CPU
    hyperparameters: dict = field(default_factory=lambda: dict(STUDY_HYPERPARAMETERS))
    log_std_init: float | None = None  # the actions' initial log-std; None: the task's (Task.ppo_log_std_init)
    task_version: int | None = None  # the task's definition (Task.version); None: the registered task's

    def __post_init__(self):
        if self.log_std_init is None:  # the task's own, and where it has none SB3's 0 (vcrl.agents.new_model)
            self.log_std_init = initial_log_std(self.task)
        if self.task_version is None:
            self.task_version = task_version(self.task)

    def record(self) -> dict:
        """The config as the agent's manifest keeps it (``encoder_learner`` and ``log_std_init`` only where set,
        ``task_version`` where it is not 1)."""
        out = asdict(self)
        for key in ("encoder_learner", "log_std_init"):
            if out[key] is None:
                del out[key]
        if out["task_version"] == 1:
            del out["task_version"]
        return out

    @property
    def label(self) -> str:
        """The agent's observation as its directory and rows name it (``vcrl.names.obs_label``)."""
        return obs_label(self.obs, self.encoder_learner)

    @property
    def rollout_steps(self) -> int:
        return self.num_envs * self.hyperparameters["n_steps"]

    def validate(self) -> None:
        check_tasks([self.task], "--task")
        if self.obs not in OBS_TYPES:
            raise RunError(f"--obs {self.obs!r} is not available yet: choose one of {', '.join(OBS_TYPES)}")
        if self.encoder_learner is not None:
            if self.encoder_learner not in learner_names():
                raise RunError(
                    f"unknown --encoder-learner {self.encoder_learner!r}: choose one of {', '.join(learner_names())}"
                )
            if self.obs != "srl" and self.encoder_learner != ENCODER_OF.get(self.obs):
                raise RunError(
                    f"--encoder-learner {self.encoder_learner} is for --obs srl (the latents of a learner of your "
                    f"choice); --obs {self.obs} observes "
                    + (f"through {ENCODER_OF[self.obs]}'s encoder" if self.obs in ENCODER_OF else "no SRL encoder")
                )
        if self.num_envs < 1:
            raise RunError(f"--num-envs must be positive, got {self.num_envs}")
        if self.steps < self.rollout_steps:
            raise RunError(
                f"--steps {self.steps} is smaller than one rollout ({self.num_envs} instances x "
                f"{self.hyperparameters['n_steps']} steps "
                f"= {self.rollout_steps}); ask for at least that many"
            )
        if self.snapshot_every < 1 or self.snapshot_every % self.rollout_steps:
            raise RunError(
                f"--snapshot-every {self.snapshot_every} must be a positive multiple of one rollout "
                f"({self.rollout_steps} steps)"
            )

    def same_run_as(self, other: dict) -> bool:
        mine = asdict(self)
        keys = ["task", "obs", "steps", "num_envs", "seed", "snapshot_every", "hyperparameters", "log_std_init"]
        if self.obs != "numeric":
            keys += ["backbone", "backbone_weights", "encoder_seed", "encoder_learner"]
        return all(mine[key] == other.get(key) for key in keys) and other.get("task_version", 1) == self.task_version


def config_for_scale(scale: Scale, task: str, obs: str, seed: int, device: str = "cpu") -> PPOConfig:
    """The ``PPOConfig`` of a scale's agent for ``task``, ``obs`` and ``seed``."""
    vision = obs != "numeric"
    return PPOConfig(
        task=task,
        obs=obs,
        steps=scale.vision_steps if vision else scale.numeric_steps,
        num_envs=scale.vision_envs if vision else scale.numeric_envs,
        seed=seed,
        snapshot_every=scale.vision_snapshot_every if vision else scale.numeric_snapshot_every,
        device=device,
        encoder_seed=seed % scale.encode_seeds,
        log_std_init=scale.ppo_log_std_init,
    )


# measured 2026-12 (features, steps/s of 1 vs 2 workers): on 2 AMD EPYC cores 2 instances 40.0 vs 34.9, 4: 41.4 vs
# 34.6, 8: 46.4 vs 36.7, 16: 46.1 vs 39.5, and 8 s vs 17-19 s to start; at 16 the 2 cores of the Intel Xeon
# development machine gave workers 1.11x (docs/speed.md), where the bf16 backbone is cheaper than rendering
SHARDED_FROM_INSTANCES = 16


def env_workers(config: PPOConfig, device: str) -> int:
    """How many processes step the agent's instances (``config.env_workers``, 0 = automatic).

    Automatic: image-based observations on the CPU with at least ``SHARDED_FROM_INSTANCES`` instances get one
    single-threaded worker per torch thread, so that rendering in one overlaps the backbone in another;
    fewer instances, numeric observations and GPUs, one.
    """
    if config.env_workers > 0:
        return min(config.env_workers, config.num_envs)
    if config.obs == "numeric" or device != "cpu" or config.num_envs < SHARDED_FROM_INSTANCES:
        return 1
    return max(1, min(config.num_envs, torch.get_num_threads()))


def training_env(run: str | Path, config: PPOConfig, device: str):
    """The agent's SB3 environment: one process, or its instances split over workers."""
    from vcrl.envs.sharded import ShardedVecEnv
    from vcrl.envs.vec import observation_space
    from vcrl.observers import agent_source, make_observer

    source = agent_source(run, asdict(config), device)
    observer = None if source is None else make_observer(source)  # a bad encoder fails here, in the parent
    workers = env_workers(config, device)
    if workers == 1:
        return make_vec_env(config.task, config.num_envs, config.obs, seed=config.seed, observer=observer)
    space = observation_space(config.obs, observer)
    del observer  # each worker builds its own
    threads = max(1, torch.get_num_threads() // workers)
    factory = None if source is None else functools.partial(make_observer, source)
    return ShardedVecEnv(config.task, config.num_envs, config.obs, config.seed, factory, space, workers, threads)


def train_ppo(
    run: str | Path,
    config: PPOConfig,
    resume: bool | None = False,
    force: bool = False,
    progress: bool = True,
    bar_position: int = 0,
) -> Path:
    """Train (or resume) one PPO agent in ``run``; returns its directory.

    ``resume``: False starts a new agent (one that is there is refused unless ``force``, which starts it
    over); True continues one from its last snapshot with the same configuration; None does whichever fits
    (a finished agent is left as it is): what ``vcrl run`` and sweeps do. ``bar_position``: the progress
    bar's line, for agents trained side by side.
    """
    from vcrl.processes import torch_threads

    config.validate()
    device = resolve_device(config.device)
    # measured: the small MLP updates as fast on one thread; the caller's thread count comes back afterwards
    threads = 1 if device == "cpu" and config.obs == "numeric" else torch.get_num_threads()
    run = RunDir(run)
    directory = run.agent(config.task, config.label, config.seed)
    with torch_threads(threads), run.hold(directory):
        return _train_ppo(run, directory, config, device, resume, force, progress, bar_position)


def _other_run(config: PPOConfig):
    def problem(manifest: dict) -> str | None:
        other = manifest.get("config", {})
        stale = stale_task(config.task, other.get("task_version"))
        if stale:
            return stale
        same = config.same_run_as(other)
        return None if same else f"was trained with another configuration ({other})"

    return problem


def _train_ppo(
    run: RunDir,
    directory: Path,
    config: PPOConfig,
    device: str,
    resume: bool | None,
    force: bool,
    progress: bool,
    bar_position: int,
) -> Path:
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecMonitor

    def claim(force: bool) -> dict | None:
        manifest = run.claim(directory, "agent", _other_run(config), resume, force, made_by="vcrl ppo")
        if manifest is not None and not snapshots(directory):  # killed before its first snapshot
            if resume:
                raise RunError(f"{directory} has no snapshot to resume from; use --force to start over")
            run.clear(directory)
            return None
        return manifest

    manifest = None if force else claim(force=False)  # with --force, nothing is deleted before the env builds
    if manifest is not None and manifest.get("status") == "finished" and resume is None:
        return directory
    env = VecMonitor(training_env(run.path, config, device))  # a missing encoder is an error before anything goes
    try:
        if force:
            manifest = claim(force=True)
        if manifest is not None:
            clear_partials(directory / SNAPSHOT_DIR)  # a killed run's half-written files
            model = newest_readable(
                snapshots(directory),
                lambda path: load_snapshot(path, env=env, device=device, hyperparameters=config.hyperparameters),
            )
            weights = snapshot_path(directory, model.num_timesteps).with_suffix(".pt")
            if not weights.exists():  # a zip without its .pt (left by a writer that saved the zip first)
                save_policy_weights(model, weights)
            env.venv.seed(config.seed + model.num_timesteps)  # fresh spawns, not a replay of the first episodes
        else:
            directory.mkdir(parents=True, exist_ok=True)
            model = new_model(
                env,
                seed=config.seed,
                device=device,
                hyperparameters=config.hyperparameters,
                log_std_init=config.log_std_init,
            )
            manifest = {
                "stage": "ppo",
                "config": config.record(),
                "versions": package_versions(),
                "source": source_commit(),
                "status": "running",
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
            write_json(directory / MANIFEST, manifest)
            save_snapshot(model, directory)  # the initial, untrained agent
        formats = ["csv"] + (["tensorboard"] if _has_tensorboard() else [])
        model.set_logger(configure(str(directory / "logs"), formats))
        remaining = config.steps - model.num_timesteps
        started = time.perf_counter()
        if remaining > 0:
            callback = snapshots_and_progress(
                directory,
                config.steps,
                config.snapshot_every,
                f"ppo {config.task}/{config.obs} seed {config.seed}",
                progress,
                bar_position,
            )
            model.learn(remaining, callback=callback, reset_num_timesteps=False)
        if snapshots(directory)[-1][0] != model.num_timesteps:
            save_snapshot(model, directory)  # the final agent, where steps is not a multiple of snapshot_every
        record_finished(directory, manifest, started, model.num_timesteps)
    finally:
        env.close()  # a sharded environment's workers too
    return directory


def agent_status(run: str | Path, config: PPOConfig) -> str:
    """FINISHED, PARTIAL (snapshots to continue from) or NEW: what ``run`` holds of the agent of ``config``."""
    return trained_status(RunDir(run).agent(config.task, config.label, config.seed), config.same_run_as)


def train_agent(run: str | Path, config: PPOConfig, progress: bool = False, bar_position: int = 0) -> dict:
    """The agent of ``config``, trained, continued from its last snapshot, or left as it is when finished
    (how ``vcrl run`` and sweeps train agents). Returns ``{"resumed_from": steps or None, "skipped": bool}``."""
    directory = RunDir(run).agent(config.task, config.label, config.seed)
    return train_unless_finished(
        directory,
        agent_status(run, config),
        lambda: train_ppo(run, config, resume=None, progress=progress, bar_position=bar_position),
    )


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


# --- the stages: numeric agents, then image-based ones ---------------------------------------------------------
@dataclass(frozen=True)
class PPOStageConfig:
    """The PPO agents of one stage; ``side_by_side``: numeric agents on the CPU, one spawned process per core.
    ``sequences``: the numeric stage's agents through the whole task sequence, one per method the scale names
    (``Scale.sequence_methods``) and seed (``vcrl.continual_ppo.SequenceConfig``), after the single-task ones."""

    agents: tuple[PPOConfig, ...]
    side_by_side: bool = False
    sequences: tuple = ()

    @property
    def at_once(self) -> int:
        """How many agents train at a time: one per torch thread side by side, else one."""
        count = len(self.agents) + len(self.sequences)
        return max(1, min(torch.get_num_threads(), count)) if self.side_by_side else 1


def _train_part(run: Path, config, progress: bool, bar_position: int) -> dict:
    """One agent of a PPO stage: a single-task agent (``PPOConfig``) or one through the task sequence."""
    if isinstance(config, PPOConfig):
        return train_agent(run, config, progress, bar_position)
    from vcrl.continual_ppo import train_sequence_agent

    return train_sequence_agent(run, config, progress)


class PPOStage:
    """``ppo-numeric`` (numeric agents per task and seed) or ``ppo-vision`` (agents per image-based observation, task
    and seed)."""

    def __init__(self, name: str, vision: bool):
        self.name, self.vision = name, vision

    def config(self, scale: Scale, device: str) -> PPOStageConfig:
        observed = scale.vision_obs if self.vision else ("numeric",)
        seeds = scale.vision_seeds if self.vision else scale.seeds
        agents = tuple(
            config_for_scale(scale, task, obs, seed, device)
            for obs in observed
            for task in unique_tasks(scale.tasks)
            for seed in range(seeds)
        )
        sequences = ()
        if not self.vision:
            from vcrl.continual_ppo import config_for_scale as sequence_config

            sequences = tuple(
                sequence_config(scale, method, seed, device)
                for method in scale.sequence_methods
                for seed in range(scale.seeds)
            )
        return PPOStageConfig(agents, side_by_side=not self.vision and device == "cpu", sequences=sequences)

    def status(self, run: RunDir, config: PPOStageConfig) -> str:
        from vcrl.continual_ppo import sequence_status

        statuses = [agent_status(run.path, agent) for agent in config.agents]
        return combined_status(statuses + [sequence_status(run.path, s) for s in config.sequences])

    def run(self, run: RunDir, config: PPOStageConfig, ctx: StageContext) -> None:
        from vcrl.processes import side_by_side

        parts = config.agents + config.sequences
        at_once = config.at_once
        if at_once < 2:
            for part in parts:
                _train_part(run.path, part, ctx.progress, 0)
            return
        # numeric agents step and update on one thread each: one process per core trains them side by side (the
        # same agents as one after another, in a fraction of the time)
        calls = [(run.path, part, ctx.progress, i % at_once) for i, part in enumerate(parts)]
        side_by_side(_train_part, calls, at_once)

    def estimate(self, config: PPOStageConfig, scale: Scale, gpu: bool) -> Estimate:
        steps = sum(agent.steps for agent in config.agents + config.sequences)
        if not self.vision:
            return Estimate(
                steps / NUMERIC_STEPS_PER_S_CPU / config.at_once, basis=f"{NUMERIC_STEPS_PER_S_CPU} steps/s a core"
            )
        frames = IMAGE_FRAMES_PER_S_GPU if gpu else IMAGE_FRAMES_PER_S_CPU
        return Estimate(steps / frames, basis=f"{frames} image steps/s")


NUMERIC_STAGE = PPOStage("ppo-numeric", vision=False)
VISION_STAGE = PPOStage("ppo-vision", vision=True)
