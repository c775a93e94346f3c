"""The study's PPO agent on disk: its hyperparameters (thesis Table 4.5), building one, its snapshots and
generated weights read as data and written atomically, and the best snapshot of each task by its evaluation.

Every stage that trains, scores, records with or regenerates an agent goes through here; nothing in a
snapshot is unpickled (``read_snapshot``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vcrl.checkpoints import RunError, atomic_path, read_manifest
from vcrl.envs.robot import EPISODE_STEPS
from vcrl.envs.vec import ACTION_DIM
from vcrl.names import obs_label
from vcrl.run_dir import AFTER_TASK, RunDir, snapshot_path, snapshots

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


def new_model(
    env,
    seed: int | None = None,
    device: str = "cpu",
    hyperparameters: dict | None = None,
    log_std_init: float | None = None,
    position_log_stds: list[float] | None = None,
):
    """The study's PPO (thesis Table 4.5) on ``env``, built from ``hyperparameters`` (a
    ``PPOConfig.hyperparameters`` dict; default: the study's). ``log_std_init``: the actions' initial log standard
    deviation (the thesis leaves it open; None: SB3's 0, a standard deviation of 1 in the [-1, 1] action range).
    ``position_log_stds``: a sequence agent's, one per position (``vcrl.models.policy.PositionStdActorCritic``)."""
    from stable_baselines3 import PPO

    from vcrl.models.policy import PositionStdActorCritic, StudyActorCritic

    h = STUDY_HYPERPARAMETERS if hyperparameters is None else hyperparameters
    kwargs = {} if log_std_init is None else {"log_std_init": float(log_std_init)}
    if position_log_stds is not None:
        kwargs["position_log_stds"] = [float(v) for v in position_log_stds]
    return PPO(
        StudyActorCritic if position_log_stds is None else PositionStdActorCritic,
        env,
        learning_rate=ExponentialDecay(h["learning_rate"], h["lr_decay_factor"]),
        n_steps=h["n_steps"],
        batch_size=h["batch_size"],
        n_epochs=h["n_epochs"],
        max_grad_norm=h["max_grad_norm"],
        seed=seed,
        device=device,
        verbose=0,
        policy_kwargs=kwargs or None,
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

    The architecture is vcrl's actor-critic, its input width taken from the weights (and a sequence agent's
    log-std per position from its ``(positions, actions)`` table): a snapshot of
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
            "task or observation type"
        )
    log_std = policy_state.get("log_std")
    rows = [0.0] * int(log_std.shape[0]) if isinstance(log_std, torch.Tensor) and log_std.ndim == 2 else None
    model = new_model(
        env if env is not None else _stub_vec_env(width),
        device=device,
        hyperparameters=hyperparameters,
        position_log_stds=rows,
    )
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
    save_policy_weights(model, path.with_suffix(".pt"))
    with atomic_path(path) as tmp:
        model.save(tmp)
    return path


def save_policy_weights(model, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(model.policy.state_dict(), tmp)


def after_task_weights(directory: str | Path) -> list[tuple[int, list[str], list[dict[str, torch.Tensor]]]]:
    """(k, tasks 0..k, the weights generated for each right after task k) of a fit, by k; read weights-only."""
    out = []
    for path in sorted((Path(directory) / AFTER_TASK).glob("*.pt"), key=lambda p: int(p.stem)):
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # a truncated or foreign file: name it
            raise RunError(f"{path} is not readable ({type(err).__name__}): fit again with --force") from None
        out.append((int(path.stem), list(data["tasks"]), list(data["weights"])))
    return out


def trained_status(directory: Path, same_run: Callable[[dict], bool]) -> str:
    """FINISHED, PARTIAL (snapshots to continue from) or NEW: what ``directory`` holds of an agent whose manifest
    config ``same_run`` accepts (an agent of another configuration is PARTIAL: its training would replace it)."""
    from vcrl.checkpoints import read_manifest_if_any
    from vcrl.stages import FINISHED, NEW, PARTIAL

    manifest = read_manifest_if_any(directory)
    if manifest is None or not snapshots(directory):
        return NEW
    same = same_run(manifest.get("config", {}))
    return FINISHED if same and manifest.get("status") == "finished" else PARTIAL


def train_unless_finished(directory: Path, status: str, train: Callable[[], object]) -> dict:
    """``train()`` unless ``status`` (``trained_status``) says the agent in ``directory`` is finished: how ``vcrl run``
    and sweeps train agents. Returns ``{"resumed_from": steps or None, "skipped": bool}``."""
    from vcrl.stages import FINISHED, PARTIAL

    if status == FINISHED:
        return {"resumed_from": None, "skipped": True}
    taken = snapshots(directory)
    train()
    return {"resumed_from": taken[-1][0] if status == PARTIAL else None, "skipped": False}


def newest_readable(taken: list[tuple[int, Path]], load: Callable[[Path], object]):
    """``load`` of the newest snapshot of ``taken`` that reads; a cut one (a crash while it was written) is skipped
    with a line on stderr, and the next snapshot at its step replaces it."""
    import sys

    for _, path in reversed(taken):
        try:
            return load(path)
        except RunError as err:
            print(f"skipped: {err} (resuming from the snapshot before it)", file=sys.stderr)
    raise RunError(f"no snapshot of {taken[-1][1].parent.parent} reads; use --force to start over")


def record_finished(directory: Path, manifest: dict, started: float, num_timesteps: int) -> None:
    """Mark a trained agent's manifest finished, with its training seconds (summed over resumes since ``started``,
    a ``time.perf_counter`` reading) and its steps."""
    import time

    from vcrl.checkpoints import write_json
    from vcrl.run_dir import MANIFEST

    manifest.update(
        status="finished",
        finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
        train_seconds=manifest.get("train_seconds", 0.0) + time.perf_counter() - started,
        num_timesteps=num_timesteps,
    )
    write_json(directory / MANIFEST, manifest)


def snapshots_and_progress(
    directory: Path, total: int, snapshot_every: int, desc: str, progress: bool, bar_position: int = 0, save=None
):
    """The SB3 callback of every PPO training: a snapshot every ``snapshot_every`` steps (``save(model)``, by default
    ``save_snapshot`` into ``directory``), a progress bar to ``total`` steps labelled ``desc``, and each rollout's
    mean distance in the logger."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    save = save or (lambda model: save_snapshot(model, directory))

    class SnapshotsAndProgress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(
                total=total,
                initial=self.model.num_timesteps,
                unit="step",
                desc=desc,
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
            if self.model.num_timesteps % snapshot_every == 0:
                save(self.model)

        def _on_training_end(self) -> None:
            self.bar.close()

    return SnapshotsAndProgress()


# --- the best agent of each task, by its evaluation (what the study's continual RL learns from) ------------------
@dataclass
class Target:
    """The agent whose weights the hypernetwork learns for one task."""

    task: str
    agent: str
    seed: int
    step: int
    snapshot: str  # relative to the run directory
    mean_distance_m: float


def _label(config: dict) -> str:
    """An agent manifest's observation as its rows name it (``srl-ewc`` for an srl agent on ewc's latents)."""
    return obs_label(config["obs"], config.get("encoder_learner"))


def best_agents(run: str | Path, obs: str, tasks: list[str]) -> list[Target]:
    """Per task, the snapshot of an agent observing ``obs`` that scored the lowest mean distance among every scored
    snapshot of every seed (thesis 5.3: best "over the whole training and over all five seeds"); ties go to the
    lower seed, then the earlier step. Every agent's last snapshot must be scored (an evaluation that finished)."""
    run = Path(run)
    configs = {d: read_manifest(d)["config"] for d in RunDir(run).agents()}
    for task in tasks:
        if not any(c["task"] == task and _label(c) == obs for c in configs.values()):
            have = sorted({f"{c['task']}/{c['obs']}" for c in configs.values()}) or ["none"]
            raise RunError(
                f"{run} has no PPO agent for task {task} with --obs {obs} (it has {', '.join(have)}): "
                f"train one with `vcrl ppo --task {task} --obs {obs} --run {run}`"
            )
    eval_path = RunDir(run).ppo_eval
    if not eval_path.is_file():
        raise RunError(f"{run} has no evaluation ({eval_path} is missing): run `vcrl eval --run {run}` first")
    try:
        rows = json.loads(eval_path.read_text())["snapshots"]
    except (json.JSONDecodeError, KeyError) as err:
        raise RunError(f"{eval_path} is not a vcrl evaluation ({err}): run `vcrl eval --run {run}` again") from err
    targets = []
    for task in tasks:
        candidates = []
        for directory, config in configs.items():
            if config["task"] != task or _label(config) != obs:
                continue
            scored = [r for r in rows if r["agent"] == directory.name]
            taken = snapshots(directory)
            if not scored or not taken or max(r["step"] for r in scored) != taken[-1][0]:
                raise RunError(
                    f"{eval_path} has no score for the last snapshot of {directory.name}: "
                    f"run `vcrl eval --run {run}` first"
                )
            candidates += scored
        best = min(candidates, key=lambda r: (r["mean_distance_m"], r["seed"], r["step"]))
        path = snapshot_path(RunDir(run).agent(task, obs, best["seed"]), best["step"])
        targets.append(
            Target(task, best["agent"], best["seed"], best["step"], str(path.relative_to(run)), best["mean_distance_m"])
        )
    return targets


# --- agents through a task sequence (vcrl.continual_ppo) and students distilled from agents (vcrl.distill) -------
METHOD_STATE = ".method.pt"  # beside step_N.zip: step_N.method.pt


def method_state_path(snapshot: Path) -> Path:
    return snapshot.with_suffix(METHOD_STATE)


def position_config(sequence: dict, k: int) -> dict:
    """A single-task agent's config (``vcrl.ppo.PPOConfig``'s fields that say what it observes) for position ``k``
    of a sequence agent whose manifest's config is ``sequence``: what its environment and observer are built
    from, and what scoring reads."""
    return {
        "task": sequence["tasks"][k],
        "obs": sequence["obs"],
        "seed": sequence["seed"],
        "backbone": sequence.get("backbone"),
        "backbone_weights": sequence.get("backbone_weights"),
        "backbone_runtime": sequence.get("backbone_runtime", "auto"),
        "encoder_seed": sequence.get("encoder_seed", 0),
        "encoder_learner": None,
    }


def load_method_state(snapshot: Path) -> dict[str, torch.Tensor]:
    """A snapshot's method state, read weights-only; RunError naming it when missing or unreadable."""
    path = method_state_path(snapshot)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise RunError(f"{path} is missing: the snapshot {snapshot.name} cannot be resumed or scored") from None
    except Exception as err:
        raise RunError(f"{path} is not readable ({type(err).__name__}); delete the snapshot beside it") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise RunError(f"{path} is not a method state (a dict of tensors)")
    return state


def load_sequence_snapshot(snapshot: Path, method: str, num_tasks: int, device: str = "cpu", env=None, config=None):
    """(model, method) of one snapshot of a sequence agent (``vcrl.continual_ppo``): its weights and its method's
    state (``config``: the ``SequenceConfig`` it trains on with; its method's defaults for scoring)."""
    from vcrl.methods import make_method

    hyper = None if config is None else config.hyperparameters
    model = load_snapshot(snapshot, env=env, device=device, hyperparameters=hyper)
    seed = 0 if config is None else config.seed
    protection = make_method(method, num_tasks, None if config is None else config.options, seed)
    protection.attach(model.policy)
    try:
        protection.load_state_dict(load_method_state(snapshot))
    except (KeyError, RuntimeError) as err:
        raise RunError(f"{method_state_path(snapshot)} is not a {method} state ({err})") from None
    return model, protection


def load_student(path: Path):
    """(the student's model, its position count) from an ``after_task/K.pt`` of a distillation fit, weights-only."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        state = saved["student"]
        width = int(state["mlp_extractor.shared.0.weight"].shape[1])
    except Exception as err:
        raise RunError(f"{path} is not a distilled student ({type(err).__name__}): fit again with --force") from None
    model = new_model(_stub_vec_env(width), device="cpu")
    model.policy.load_state_dict(state)
    return model, saved["tasks"]
