"""Train the study's PPO agents with Stable-Baselines3: ``vcrl ppo`` calls ``train_ppo``.

Hyperparameters are thesis Table 4.5. Every rollout is one whole 250-step episode of every
instance (n_steps = episode length), so snapshots and resumes fall on episode boundaries.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from vcrl.checkpoints import (
    MANIFEST,
    SNAPSHOT_DIR,
    RunError,
    agent_dir,
    atomic_path,
    clear_partials,
    package_versions,
    read_manifest,
    snapshot_path,
    snapshots,
    write_json,
)
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.task import check_tasks
from vcrl.envs.vec import ACTION_DIM, make_vec_env
from vcrl.names import INPUTS

# --- thesis Table 4.5 ------------------------------------------------------------------
LEARNING_RATE = 1e-3
LR_DECAY_FACTOR = 5.0  # exponential decay: lr = 1e-3 * exp(-5 * fraction of training done)
MAX_GRAD_NORM = 0.5
N_STEPS = EPISODE_STEPS  # one update per episode
BATCH_SIZE = 250
N_EPOCHS = 10
NUM_ENVS = 100
TOTAL_STEPS = 1_000_000
SNAPSHOT_EVERY = 100_000  # 11 snapshots with the initial one
STUDY_HYPERPARAMETERS = {
    "learning_rate": LEARNING_RATE,
    "lr_decay_factor": LR_DECAY_FACTOR,
    "max_grad_norm": MAX_GRAD_NORM,
    "n_steps": N_STEPS,
    "batch_size": BATCH_SIZE,
    "n_epochs": N_EPOCHS,
}


class ExponentialDecay:
    """SB3 learning-rate schedule ``lr0 * exp(-factor * (1 - progress_remaining))`` (picklable)."""

    def __init__(self, initial: float = LEARNING_RATE, factor: float = LR_DECAY_FACTOR):
        self.initial, self.factor = initial, factor

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * math.exp(-self.factor * (1.0 - progress_remaining))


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
    backbone: str | None = None  # image-based inputs: None = the encoder's backbone (or the default one)
    backbone_weights: str | None = None
    backbone_runtime: str = "auto"  # how frames are encoded (models/backbone.RUNTIMES); not part of what decides a run
    encoder_seed: int = 0  # srl / csrl: which `vcrl encode` seed's encoder the agent observes through
    env_workers: int = 0  # processes the instances are split over; 0: one per torch thread for image inputs on the CPU
    hyperparameters: dict = field(default_factory=lambda: dict(STUDY_HYPERPARAMETERS))

    @property
    def rollout_steps(self) -> int:
        return self.num_envs * self.hyperparameters["n_steps"]

    def validate(self) -> None:
        check_tasks([self.task], "--task")
        if self.obs not in INPUTS:
            raise RunError(f"--obs {self.obs!r} is not available yet: choose one of {', '.join(INPUTS)}")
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
        keys = ["task", "obs", "steps", "num_envs", "seed", "snapshot_every", "hyperparameters"]
        if self.obs != "numeric":
            keys += ["backbone", "backbone_weights", "encoder_seed"]
        return all(mine[key] == other.get(key) for key in keys)


def config_for_scale(scale, task: str, obs: str, seed: int, device: str = "cpu") -> PPOConfig:
    """The ``PPOConfig`` of a ``pipeline.Scale``'s agent for ``task``, ``obs`` and ``seed``."""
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
    )


# measured 2026-12 (features, steps/s of 1 vs 2 workers): on 2 AMD EPYC cores 2 instances 40.0 vs 34.9, 4: 41.4 vs
# 34.6, 8: 46.4 vs 36.7, 16: 46.1 vs 39.5, and 8 s vs 17-19 s to start; at 16 the 2 cores of the Intel Xeon
# development machine gave workers 1.11x (docs/speed.md), where the bf16 backbone is cheaper than rendering
SHARDED_FROM_INSTANCES = 16


def env_workers(config: PPOConfig, device: str) -> int:
    """How many processes step the agent's instances (``config.env_workers``, 0 = automatic).

    Automatic: image-based inputs on the CPU with at least ``SHARDED_FROM_INSTANCES`` instances get one
    single-threaded worker per torch thread, so that rendering in one overlaps the backbone in another;
    fewer instances, numeric inputs and GPUs, one.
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


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    return device


def new_model(env, seed: int | None = None, device: str = "cpu", hyperparameters: dict | None = None):
    """The study's PPO (thesis Table 4.5) on ``env``, built from ``hyperparameters`` (a
    ``PPOConfig.hyperparameters`` dict; default: the study's)."""
    from stable_baselines3 import PPO

    from vcrl.models.policy import StudyActorCritic

    h = STUDY_HYPERPARAMETERS if hyperparameters is None else hyperparameters
    return PPO(
        StudyActorCritic,
        env,
        learning_rate=ExponentialDecay(h["learning_rate"], h["lr_decay_factor"]),
        n_steps=h["n_steps"],
        batch_size=h["batch_size"],
        n_epochs=h["n_epochs"],
        max_grad_norm=h["max_grad_norm"],
        seed=seed,
        device=device,
        verbose=0,
    )


def read_snapshot(path: str | Path) -> tuple[dict, dict | None, dict]:
    """(policy state_dict, optimiser state or None, counters) of an SB3 snapshot zip, read as data.

    Nothing in the zip is unpickled: the tensors go through ``torch.load(weights_only=True)``
    (which refuses any other object), and of the ``data`` entry (JSON whose objects are
    cloudpickled) only the plain integers ``num_timesteps`` and ``_n_updates`` are read.
    RunError naming the file for anything that is not such a snapshot.
    """
    import io
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise RunError(f"snapshot {path} does not exist")

    def tensors(archive, name):
        return torch.load(io.BytesIO(archive.read(name)), map_location="cpu", weights_only=True)

    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if "policy.pth" not in names:
                raise RunError(
                    f"{path} is not a PPO snapshot: it has no policy.pth (it holds "
                    f"{', '.join(sorted(names)) or 'nothing'})"
                )
            policy = tensors(archive, "policy.pth")
            optimizer = tensors(archive, "policy.optimizer.pth") if "policy.optimizer.pth" in names else None
            data = json.loads(archive.read("data")) if "data" in names else {}
    except RunError:
        raise
    except Exception as err:  # a truncated zip, a pickled object where tensors belong, bad JSON
        message = str(err).splitlines()[0] if str(err) else ""
        raise RunError(
            f"{path} is not a readable PPO snapshot ({type(err).__name__}: {message}); delete it or rerun with --force"
        ) from None
    if not isinstance(policy, dict) or not all(isinstance(v, torch.Tensor) for v in policy.values()):
        raise RunError(f"{path} is not a readable PPO snapshot: its policy.pth is not a state_dict of tensors")
    counters = {
        k: data[k] for k in ("num_timesteps", "_n_updates") if isinstance(data, dict) and type(data.get(k)) is int
    }
    return policy, optimizer if isinstance(optimizer, dict) else None, counters


def load_snapshot(
    path: str | Path, env=None, device: str = "cpu", obs_dim: int | None = None, hyperparameters: dict | None = None
):
    """The study's PPO model with a snapshot's weights (and optimiser state and step count), read
    as data (``read_snapshot``): a crafted snapshot runs no code here.

    The architecture is vcrl's actor-critic, its input width taken from the weights: a snapshot of
    another architecture is refused in one line, as is one whose width is not ``obs_dim`` (or
    ``env``'s). ``env``: the environment to continue training on (None: evaluation only).
    ``stable_baselines3.PPO.load`` still reads vcrl's snapshots, for users who trust them.
    """
    policy_state, optimizer_state, counters = read_snapshot(path)
    first = policy_state.get("mlp_extractor.shared.0.weight")
    if first is None or first.ndim != 2:
        raise RunError(
            f"{path} is not a vcrl actor-critic snapshot (its policy weights have no "
            "mlp_extractor.shared.0.weight): train the agent with `vcrl ppo`"
        )
    width = int(first.shape[1])
    wanted = (
        obs_dim if obs_dim is not None else (int(np.prod(env.observation_space.shape)) if env is not None else None)
    )
    if wanted is not None and width != wanted:
        raise RunError(
            f"{path} holds an agent of {width}-entry observations, not {wanted}: it belongs to another "
            "task or input type"
        )
    model = new_model(env if env is not None else _stub_vec_env(width), device=device, hyperparameters=hyperparameters)
    try:
        model.policy.load_state_dict(policy_state)
        if optimizer_state is not None:
            model.policy.optimizer.load_state_dict(optimizer_state)
    except (RuntimeError, ValueError, KeyError) as err:
        raise RunError(
            f"{path} does not fit vcrl's actor-critic ({str(err).splitlines()[0]}); train the agent with `vcrl ppo`"
        ) from None
    model.num_timesteps = counters.get("num_timesteps", 0)
    model._n_updates = counters.get("_n_updates", 0)
    return model


def _stub_vec_env(obs_dim: int):
    """A vec env that only has spaces: what PPO needs to build a policy it will not train."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    class SpacesOnly(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            raise RuntimeError("a snapshot loaded without an environment steps none")

    return DummyVecEnv([SpacesOnly])


def save_snapshot(model, directory: Path) -> Path:
    """Save a plain ``state_dict`` (.pt) of the policy and the SB3 zip, each atomically. The zip is what
    marks a snapshot as taken (``snapshots`` lists zips), so it is written last: a process killed between
    the two leaves no snapshot at that step, not a zip without its weights."""
    path = snapshot_path(directory, model.num_timesteps)
    _save_policy_weights(model, path.with_suffix(".pt"))
    with atomic_path(path) as tmp:
        model.save(tmp)
    return path


def _save_policy_weights(model, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(model.policy.state_dict(), tmp)


def _callbacks(directory: Path, config: PPOConfig, progress: bool, bar_position: int = 0):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class SnapshotsAndProgress(BaseCallback):
        """Snapshots every ``snapshot_every`` steps, a progress bar, and the rollout's mean distance."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(
                total=config.steps,
                initial=self.model.num_timesteps,
                unit="step",
                desc=f"ppo {config.task}/{config.obs} seed {config.seed}",
                disable=not progress,
                mininterval=2.0,
                position=bar_position,
            )
            self.distances: list[float] = []

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            self.distances.append(float(np.mean([info["distance_m"] for info in self.locals["infos"]])))
            return True

        def _on_rollout_end(self) -> None:
            self.logger.record("rollout/mean_distance_m", float(np.mean(self.distances)))
            self.distances = []
            if self.model.num_timesteps % config.snapshot_every == 0:
                save_snapshot(self.model, directory)

        def _on_training_end(self) -> None:
            self.bar.close()

    return SnapshotsAndProgress()


def train_ppo(
    run: str | Path,
    config: PPOConfig,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    bar_position: int = 0,
) -> Path:
    """Train (or resume) one PPO agent in ``run``; returns its directory.

    An existing agent is never overwritten unless ``force``; ``resume`` continues from its
    last snapshot with the same configuration. ``bar_position``: the progress bar's line, for agents trained
    side by side.
    """
    from vcrl.processes import torch_threads

    config.validate()
    device = resolve_device(config.device)
    # measured: the small MLP updates as fast on one thread; the caller's thread count comes back afterwards
    threads = 1 if device == "cpu" and config.obs == "numeric" else torch.get_num_threads()
    with torch_threads(threads):
        return _train_ppo(run, config, device, resume, force, progress, bar_position)


def _train_ppo(
    run: str | Path, config: PPOConfig, device: str, resume: bool, force: bool, progress: bool, bar_position: int
) -> Path:
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecMonitor

    directory = agent_dir(run, config.task, config.obs, config.seed)
    existing = (directory / MANIFEST).exists()
    if existing and force:
        shutil.rmtree(directory)
        existing = False
    if existing and not resume:
        raise RunError(f"{directory} already holds an agent: pass --resume to continue it or --force to start over")
    if resume and not existing:
        raise RunError(f"nothing to resume: {directory} holds no agent (drop --resume to start one)")

    env = VecMonitor(training_env(run, config, device))  # before touching the directory: a missing encoder is an error
    try:
        if existing:
            manifest = read_manifest(directory)
            if not config.same_run_as(manifest["config"]):
                raise RunError(
                    f"{directory} was trained with another configuration ({manifest['config']}); use --force to "
                    "start over"
                )
            clear_partials(directory / SNAPSHOT_DIR)  # a killed run's half-written files
            taken = snapshots(directory)
            if not taken:
                raise RunError(f"{directory} has no snapshot to resume from; use --force to start over")
            model = _newest_readable(taken, env, device, config)
            weights = snapshot_path(directory, model.num_timesteps).with_suffix(".pt")
            if not weights.exists():  # a zip without its .pt (left by a writer that saved the zip first)
                _save_policy_weights(model, weights)
            env.venv.seed(config.seed + model.num_timesteps)  # fresh spawns, not a replay of the first episodes
        else:
            directory.mkdir(parents=True, exist_ok=True)
            model = new_model(env, seed=config.seed, device=device, hyperparameters=config.hyperparameters)
            manifest = {
                "stage": "ppo",
                "config": asdict(config),
                "versions": package_versions(),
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
            callback = _callbacks(directory, config, progress, bar_position)
            model.learn(remaining, callback=callback, reset_num_timesteps=False)
        if snapshots(directory)[-1][0] != model.num_timesteps:
            save_snapshot(model, directory)  # the final agent, where steps is not a multiple of snapshot_every
        manifest.update(
            status="finished",
            finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
            train_seconds=manifest.get("train_seconds", 0.0) + time.perf_counter() - started,
            num_timesteps=model.num_timesteps,
        )
        write_json(directory / MANIFEST, manifest)
    finally:
        env.close()  # a sharded environment's workers too
    return directory


def _newest_readable(taken: list[tuple[int, Path]], env, device: str, config: PPOConfig):
    """The model of the newest snapshot that reads; a cut one (a crash while it was written) is skipped
    with a line on stderr, and the next snapshot at its step replaces it."""
    import sys

    for _, path in reversed(taken):
        try:
            return load_snapshot(path, env=env, device=device, hyperparameters=config.hyperparameters)
        except RunError as err:
            print(f"skipped: {err} (resuming from the snapshot before it)", file=sys.stderr)
    raise RunError(f"no snapshot of {taken[-1][1].parent.parent} reads; use --force to start over")


def _has_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True
