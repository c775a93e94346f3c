"""``vcrl run --dry-run``: every stage of a scale at its real sizes for a few iterations, projected over the stage.

Each measured stage runs in a fresh spawned process (so that one stage's peak memory does not hide the next's
and this process stays light), in a scratch directory deleted afterwards: nothing is written to a run
directory. Its networks, instances, batch sizes and dataset shapes are those of the scale; what it would read
from earlier stages is made up at the same size (untrained agents and encoders, random SRL batches and agent
weights). Per stage it reports what one iteration is, the measured seconds per iteration, the iterations the
stage has at that scale, their product (the projected stage time), the peak resident memory of the stage's
process and of the workers it started, and beside them the stage's own ``estimate`` from the assumed rates of
``vcrl.scales``. An iteration's seconds include, spread over the iterations, the environments the stage builds
anew: per PPO agent (timed as the agent's process or workers build it, the renderer's first start included), per
batch-episode and per scored policy (timed on a second build in the process, as every one after the first is).
The times are wall-clock: on a machine shared with other work they come out high, the PPO updates the most.

What one iteration is, and what the projection leaves out:

- ``ppo-numeric`` / ``ppo-vision``: one PPO iteration of one agent: ``n_steps`` (250) steps of its instances with
  the policy acting, then one update (``model.train()``: 10 epochs over the rollout). Each observation type is
  measured on its task's first agent, built as ``vcrl ppo`` builds it (``training_env``: one process, or the
  instances split over workers, with its observer; the study's PPO from ``new_model``): numeric agents on one
  full rollout (on one thread, as they train), image-based ones on ``IMAGE_ROLLOUT_STEPS`` steps, their rollout
  repeated to fill the full-size buffer for the update (timed once: each real update starts on a fresh buffer
  too). srl and csrl agents observe through an untrained encoder of the real size (written into the scratch
  directory); an srl agent costs what a csrl one does (the same encoder shape, the same latent), so only csrl is
  measured where the scale has both. Iterations: the updates of every agent (``steps / (num_envs x n_steps)``,
  rounded up); numeric agents trained side by side (one process per core)
  count one iteration per round of agents. Left out: snapshots, logs, and the other task's physics (pushing
  has a box).
- ``record``: one control step of ``record_envs`` image instances, the numeric agent acting (untrained, of the
  real size) and every frame encoded by the backbone. Iterations: 250 per batch-episode (shard) of every task.
  Left out: writing the shards.
- ``encode``: one SRL training step (Lightning, as ``vcrl encode`` takes it) on a random batch of the real shape
  (256 anchors and 256 same-action partners of the default backbone's features), for each learner at its real
  size; csrl on its first task and, where the sequence has more, on its last one (with the look-ahead output
  regulariser over the earlier tasks). Iterations: learners x seeds x tasks x epochs x steps per epoch, the
  steps per epoch from the training points a dataset of the scale holds (its batch-episodes' training
  instances x 249 points, over 256). Left out: loading the datasets, the probe evaluations, checkpoints.
- ``hyperfit``: one full-batch step of the agent hypernetwork (Lightning, gradient clipping) for each width of
  agent the scale fits (numeric, features, latents), on its first task and, where the sequence has more, its
  last (the regulariser over the earlier tasks), regressing onto random weights of the real shapes.
  Iterations: fits x tasks x epochs x steps per epoch. Left out: the evaluation that picks the best agents
  (counted under ``eval``: ``hyperfit`` runs it first, ``eval`` then reads it from the cache) and regenerating
  the agents.
- ``eval``: one step of ``MAX_INSTANCES`` (or as many as the episodes) instances being scored, the agent acting
  deterministically; numeric and one image-based observation (csrl where the scale has it). Iterations: 250 steps per
  round of episodes for every policy scored: each snapshot, the random floors, and each hypernetwork fit's
  regenerated agents and after-task agents (its continual-learning matrix). Left out: the tables and figures.
- ``rerun`` and ``report``: not measured (their estimate only).

The measurement of a stage takes seconds to a minute or two on 2 CPU cores at the paper scale (all of them about
6 minutes, docs/speed.md); a stage whose process is killed (out of memory, most likely) ends the dry run with a
line naming it.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.robot import EPISODE_STEPS, STATE_DIM
from vcrl.learners import learner_class
from vcrl.names import ENCODER_OF, unique_tasks
from vcrl.run_dir import RunDir
from vcrl.scales import Scale
from vcrl.stages import Estimate, Measured, Stage, peak_bytes, pipeline_stages, timed, tree_peak_bytes

IMAGE_ROLLOUT_STEPS = 4  # image-based PPO steps timed (after as many to warm up): ~0.8 s each at 100 instances
RECORD_STEPS = 3  # control steps of the recording timed, after one to warm up
HYPERFIT_STEPS = 3  # hypernetwork steps timed per agent width and task, after one
EVAL_STEPS = {"numeric": 25, "image": 3}  # scored steps timed, after one
ANCHORS = 256  # an SRL batch's anchors (vcrl.models.srl.BATCH_SIZE, thesis Table 4.3); each with a same-action partner


@dataclass(frozen=True)
class StageCost:
    """One stage of a dry run: its measurement (None where it is not measured) and its assumed-rate estimate."""

    stage: str
    estimate: Estimate
    measured: Measured | None = None


def measure_stages(
    scale: Scale, device: str, stages: Iterable[str] | None = None, echo: Callable[[str], None] = print
) -> list[StageCost]:
    """Every stage of ``scale`` (or those named in ``stages``), in pipeline order, measured on ``device`` (cpu or
    cuda) each in its own spawned process, in a scratch directory deleted afterwards."""
    import torch

    from vcrl.processes import side_by_side

    every = pipeline_stages()
    names = [stage.name for stage in every]
    wanted = names if stages is None else list(stages)
    unknown = [name for name in wanted if name not in names]
    if unknown:
        raise RunError(f"unknown stage {', '.join(unknown)} for the dry run: choose among {', '.join(names)}")
    out = []
    with tempfile.TemporaryDirectory(prefix="vcrl-dry-run-") as scratch:
        for stage in every:
            if stage.name not in wanted:
                continue
            if stage.name not in MEASURES:
                out.append(StageCost(stage.name, _estimate(stage, scale, device)))
                echo(f"[{stage.name}] not measured")
                continue
            echo(f"[{stage.name}] measuring at the {scale.name} scale's sizes ...")
            call = (stage.name, scale, device, str(Path(scratch) / stage.name))
            try:
                (cost,) = side_by_side(_measure_stage, [call], 1, threads=torch.get_num_threads())
            except RuntimeError as err:
                if "child process died (exit code -" not in str(err):  # killed by a signal, not a bug
                    raise
                raise RunError(
                    f"the dry run of {stage.name} was killed ({err}): at the {scale.name} scale it may not fit in "
                    f"this machine's {_memory_bytes() / 1e9:.0f} GB of memory"
                ) from None
            out.append(cost)
            m = cost.measured
            echo(
                f"[{stage.name}] {m.seconds_per_iteration:.3g} s an iteration x {m.total_iterations:,} = "
                f"{_duration(m.projected_seconds)}, peak {_gigabytes(m.peak_bytes)}"
            )
    return out


def _estimate(stage: Stage, scale: Scale, device: str) -> Estimate:
    return stage.estimate(stage.config(scale, device), scale, device == "cuda")


def _measure_stage(name: str, scale: Scale, device: str, scratch: str) -> StageCost:
    """In a spawned process: the stage ``name`` of ``scale`` measured, with its estimate."""
    from vcrl.parallel import quiet_lightning

    quiet_lightning()
    stage = next(stage for stage in pipeline_stages() if stage.name == name)
    config = stage.config(scale, device)
    Path(scratch).mkdir(parents=True, exist_ok=True)
    measured = MEASURES[name](stage, config, scale, device, Path(scratch))
    return StageCost(name, stage.estimate(config, scale, device == "cuda"), measured)


# --- PPO ---------------------------------------------------------------------------------------------------------
def _measure_ppo(stage, config, scale: Scale, device: str, scratch: Path) -> Measured:
    import torch

    from vcrl.processes import torch_threads

    agents = list(config.agents)
    if not agents:
        return Measured(0.0, 0, 0, peak_bytes(), "no agents at this scale")
    at_once = config.at_once
    if at_once > 1:  # side by side, one process per core: the agents of a round cost what one does
        agents = agents[::at_once]
    charged = {agent.obs: _measured_obs(agent.obs, {a.obs for a in agents}) for agent in agents}
    run = RunDir(scratch / "run")
    costs, peaks = {}, []
    for obs in dict.fromkeys(charged.values()):
        agent = next(a for a in agents if a.obs == obs)
        if obs in ENCODER_OF:
            _write_untrained_encoder(run, ENCODER_OF[obs], agent.encoder_seed, scale.tasks)
        threads = 1 if device == "cpu" and obs == "numeric" else torch.get_num_threads()  # as train_ppo sets them
        with torch_threads(threads):
            costs[obs] = _ppo_iteration(run, agent, device, peaks)
    updates = {id(a): math.ceil(a.steps / a.rollout_steps) for a in agents}
    projected = sum(
        costs[charged[a.obs]]["build"] + updates[id(a)] * costs[charged[a.obs]]["iteration"] for a in agents
    )
    # the agents through the task sequence step and update as the numeric agents do: charged at their cost (a
    # method's own term in the update, a penalty's or cloning's gradient, is not measured)
    sequences = list(config.sequences)[:: max(1, at_once)]
    numeric = costs.get("numeric")
    if sequences and numeric is not None:
        extra = [math.ceil(s.steps / s.rollout_steps) for s in sequences]
        projected += sum(numeric["build"] + n * numeric["iteration"] for n in extra)
        updates |= {id(s): n for s, n in zip(sequences, extra)}
    iterations = sum(updates.values())
    first = agents[0]
    n_steps = first.hyperparameters["n_steps"]
    parts = {obs: f"{obs} " for obs in costs} if len(costs) > 1 else {obs: "" for obs in costs}
    steps = ", ".join(f"{parts[o]}{_short(c['step'])}" for o, c in costs.items())
    update = ", ".join(f"{parts[o]}{_short(c['update'])}" for o, c in costs.items())
    build = ", ".join(f"{parts[o]}{_short(c['build'])}" for o, c in costs.items())
    side = f"; {at_once} agents side by side, one core each" if at_once > 1 else ""
    if sequences and numeric is not None:
        count = len(config.sequences)
        side += f"; {count} agent{'s' * (count != 1)} through the task sequence charged as numeric ones"
    like = [f"{obs} as {measured}" for obs, measured in charged.items() if obs != measured]
    return Measured(
        projected / iterations,
        min(c["timed"] for c in costs.values()),
        iterations,
        max([peak_bytes(), *peaks]),
        f"one PPO iteration: {n_steps} steps of {first.num_envs} instances with the policy acting ({steps} each"
        + (f"; {', '.join(like)}" if like else "")
        + f"), one update on the {first.rollout_steps:,} steps ({update}){side}; each agent's environment built "
        f"once ({build})",
    )


def _measured_obs(obs: str, measured: set[str]) -> str:
    """The observation type whose measurement ``obs`` agents are charged: srl agents cost what csrl ones do."""
    return "csrl" if obs == "srl" and "csrl" in measured else obs


def _ppo_iteration(run: RunDir, agent, device: str, peaks: list[int]) -> dict[str, float]:
    """Seconds to build the agent's environment and model, of one environment step with the policy acting, of one
    update on a full-size rollout, and of one PPO iteration (``n_steps`` steps and the update)."""
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecMonitor

    from vcrl.agents import new_model
    from vcrl.ppo import training_env

    started = time.perf_counter()
    env = VecMonitor(training_env(run.path, agent, device))
    try:
        model = new_model(env, seed=agent.seed, device=device, hyperparameters=agent.hyperparameters)
        model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default would make a log folder
        _, callback = model._setup_learn(agent.steps)  # what learn() does first: the first observations
        build = time.perf_counter() - started
        n_steps = agent.hyperparameters["n_steps"]
        steps = n_steps if agent.obs == "numeric" else IMAGE_ROLLOUT_STEPS
        buffer = model.rollout_buffer
        step = timed(1, lambda: model.collect_rollouts(env, callback, buffer, steps)) / steps
        _repeat_rollout(buffer, steps)
        started = time.perf_counter()
        model.train()  # one update, not warmed up: every real one flattens its fresh rollout first too
        update = time.perf_counter() - started
        peaks.append(tree_peak_bytes())
    finally:
        env.close()
    return {"build": build, "step": step, "update": update, "iteration": n_steps * step + update, "timed": steps}


def _repeat_rollout(buffer, steps: int) -> None:
    """Fill an SB3 rollout buffer's rows after the first ``steps`` with those rows, repeated, and mark it full."""
    for name in (
        "observations",
        "actions",
        "rewards",
        "returns",
        "episode_starts",
        "values",
        "log_probs",
        "advantages",
    ):
        array = getattr(buffer, name)
        array[steps:] = np.resize(array[:steps], array[steps:].shape)
    buffer.pos, buffer.full = buffer.buffer_size, True


def _write_untrained_encoder(run: RunDir, learner: str, seed: int, tasks: tuple[str, ...]) -> None:
    """An untrained SRL learner ``learner`` of the real size, as the checkpoint after the last task of ``tasks``."""
    import lightning
    import torch

    from vcrl.models.backbone import DEFAULT_BACKBONE, FEATURE_DIMS
    from vcrl.models.learners import SRLLearner

    module = SRLLearner(
        FEATURE_DIMS[DEFAULT_BACKBONE], list(tasks), learner, seed=seed, backbone={"name": DEFAULT_BACKBONE}
    )
    last = len(tasks) - 1
    path = run.encoder_checkpoint(learner, seed, last, tasks[last])
    path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        "pytorch-lightning_version": lightning.__version__,
        "srl_current_task": last,  # every task learnt: any agent's task may observe through it
    }
    torch.save(checkpoint, path)


# --- record ------------------------------------------------------------------------------------------------------
def _measure_record(stage, config, scale: Scale, device: str, scratch: Path) -> Measured:
    from vcrl.envs.vec import IiwaBatch
    from vcrl.record import acting_halves, recording_backbone, same_action_sources, validation_instances

    first = config[0]
    backbone = recording_backbone(first)
    policy = _spaces_only_model(STATE_DIM)  # the numeric agent samples the actions (on the CPU, as record loads it)
    rng = np.random.default_rng(0)
    batch, (_, info), build = _second_build(lambda: IiwaBatch(first.task, first.num_envs, "image", seed=0), backbone)
    try:
        validation = validation_instances(first.num_envs, first.val_fraction, rng)
        groups = [g for g in (np.flatnonzero(~validation), np.flatnonzero(validation)) if len(g)]
        halves = acting_halves(groups, rng)
        latest = {"info": info}

        def step() -> None:
            sampled = np.asarray(policy.predict(latest["info"]["state"], deterministic=False)[0], np.float64)
            actions = np.clip(sampled[same_action_sources(halves, rng)], -1.0, 1.0)
            frames, _, _, latest["info"] = batch.step(actions)
            backbone(frames)

        seconds = timed(RECORD_STEPS, step)
        peak = tree_peak_bytes()
    finally:
        batch.close()
    shards = sum(c.num_shards for c in config)
    iterations = shards * EPISODE_STEPS
    projected = shards * (build + EPISODE_STEPS * seconds)
    return Measured(
        projected / iterations,
        RECORD_STEPS,
        iterations,
        max(peak, peak_bytes()),
        f"one control step of {first.num_envs} instances, the numeric agent acting and every frame encoded by "
        f"{backbone.name} ({backbone.runtime}, {backbone.precision}): {_short(seconds)}; each of the {shards} "
        f"batch-episodes' scenes built once ({_short(build)})",
    )


def _second_build(build: Callable, backbone=None):
    """(batch, its first (observations, info), seconds): ``build()`` once, reset and closed (the renderer's and the
    backbone's first start, paid once a process), then again, timed with its reset (and the first frames' features
    where ``backbone`` is given), as every later batch-episode or scored policy of a process builds its own."""
    warm = build()
    frames = warm.reset()[0]  # the first picture compiles the camera's shaders; the first features start the backbone
    if backbone is not None:
        backbone(frames)
    warm.close()
    started = time.perf_counter()
    batch = build()
    first = batch.reset()
    if backbone is not None:
        backbone(first[0])
    return batch, first, time.perf_counter() - started


# --- encode ------------------------------------------------------------------------------------------------------
def _training_points(record) -> int:
    """The training points of the dataset a ``RecordConfig`` records: its batch-episodes' training instances x 249."""
    from vcrl.record import validation_instances

    validation = validation_instances(record.num_envs, record.val_fraction, np.random.default_rng(0))
    return record.num_shards * int((~validation).sum()) * (EPISODE_STEPS - 1)


def _measure_encode(stage, config, scale: Scale, device: str, scratch: Path) -> Measured:
    from vcrl.models.backbone import FEATURE_DIMS
    from vcrl.models.learners import SRLLearner
    from vcrl.parallel import resolve_devices
    from vcrl.processes import freed_memory_kept
    from vcrl.record import STAGE as RECORD_STAGE

    recordings = {c.task: c for c in RECORD_STAGE.config(scale, device)}
    feature_dim = FEATURE_DIMS[next(iter(recordings.values())).backbone]
    where = resolve_devices(config.devices, config.strategy, config.accelerator)
    per_epoch = {
        task: -(-max(1, _training_points(recordings[task]) // ANCHORS) // where.count)
        for task in unique_tasks(config.tasks)
    }
    batch = _srl_batch(feature_dim, ANCHORS)
    last = len(config.tasks) - 1
    step_s: dict[tuple[str, bool], float] = {}  # (learner, a later task) -> seconds
    with freed_memory_kept():  # as vcrl encode trains: CSRL's large gradients reuse their pages
        for name in config.learners:
            learner = SRLLearner(
                feature_dim, list(config.tasks), name, backbone={"name": "dry-run"}, probe_steps=config.probe_steps
            )
            protected = bool(learner.method.later_step)  # a later task's step costs more
            for k in [0, last] if protected and last > 0 else [0]:
                learner.start_task(k)
                steps = learner.method.timed_steps
                rehearsal = _rehearsal(learner.method, k, feature_dim)
                some = dict(batch, rehearsal=rehearsal) if learner.method.rehearses else batch
                step_s[(name, k > 0)] = _lightning_steps(learner, [some] * (steps + 1), where, scratch)
            del learner
    projected = iterations = 0
    for name in config.learners:
        for k, task in enumerate(config.tasks):
            steps = len(config.seed_list) * config.epochs * per_epoch[task]
            iterations += steps
            projected += steps * step_s[(name, k > 0 and (name, True) in step_s)]
    each = ", ".join(
        f"{name} {_short(step_s[(name, False)])}"
        + (
            f" (first task), {_short(step_s[(name, True)])} (later tasks{learner_class(name).later_step})"
            if later
            else ""
        )
        for name, later in [(name, (name, True) in step_s) for name in config.learners]
    )
    return Measured(
        projected / iterations,
        min(learner_class(name).timed_steps for name in config.learners),
        iterations,
        peak_bytes(),
        f"one SRL step of {ANCHORS} anchors and {ANCHORS} same-action partners ({feature_dim}-d features): {each}; "
        f"{', '.join(f'{n:,}' for n in dict.fromkeys(per_epoch.values()))} steps an epoch",
    )


def _rehearsal(method, k: int, feature_dim: int) -> list[dict]:
    """The earlier positions' batches a step of learner ``method`` at position ``k`` carries (replay's, multitask's),
    as many anchors of each as ``vcrl encode`` gives (``Learner.rehearsal_sizes``)."""
    return [dict(_srl_batch(feature_dim, size), position=j) for j, size in enumerate(method.rehearsal_sizes(k))]


def _srl_batch(feature_dim: int, anchors: int) -> dict:
    """A random SRL batch of the real shape: ``anchors`` points, then as many same-action partners."""
    import torch

    generator = torch.Generator().manual_seed(0)
    n, half = 2 * anchors, torch.arange(anchors)
    quarter = half[: anchors // 4]
    return {
        "prev_features": torch.randn(n, feature_dim, generator=generator),
        "features": torch.randn(n, feature_dim, generator=generator),
        "prev_prev_action": torch.rand(n, 3, generator=generator) * 2 - 1,
        "prev_action": torch.rand(n, 3, generator=generator) * 2 - 1,
        "reward": torch.rand(n, generator=generator),
        "state": torch.rand(n, STATE_DIM, generator=generator) * 2 - 1,
        "pairs": {
            "random": (torch.arange(n), torch.randperm(n, generator=generator)),
            "same_action": (half, half + anchors),
            "same_action_other_reward": (quarter, quarter + anchors),
        },
    }


def _lightning_steps(module, batches: list, where, scratch: Path, **trainer_options) -> float:
    """Seconds per training step of ``module`` over ``batches`` (one epoch), after the first step; the
    optimizer's state freed afterwards."""
    import lightning.pytorch as pl
    import torch

    from vcrl.parallel import fit

    ends: list[float] = []

    class StepClock(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            if torch.cuda.is_available() and trainer.strategy.root_device.type == "cuda":
                torch.cuda.synchronize()
            ends.append(time.perf_counter())

    trainer = pl.Trainer(
        max_epochs=1,
        **where.trainer_options(),
        **trainer_options,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=scratch,
        callbacks=[StepClock()],
    )
    fit(trainer, module, train_dataloaders=_Epoch(batches))
    trainer.strategy.optimizers, trainer.strategy.lr_scheduler_configs = [], []  # Adam's moments go before the next
    return (ends[-1] - ends[0]) / (len(ends) - 1)


class _Epoch:
    """One epoch of ``batches`` as a loader (a list would be taken for several loaders)."""

    def __init__(self, batches: list):
        self.batches = batches

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


# --- hyperfit ----------------------------------------------------------------------------------------------------
def _measure_hyperfit(stage, config, scale: Scale, device: str, scratch: Path) -> Measured:
    import torch

    from vcrl.models.agent_hypernet import GRADIENT_CLIP, AgentHyperNet
    from vcrl.parallel import resolve_devices

    if not config.fits:
        return Measured(0.0, 0, 0, peak_bytes(), "no fits at this scale")
    where = resolve_devices(1, "auto", "gpu" if device == "cuda" else "cpu")
    width = {fit.obs: _observation_width(fit.obs) for fit in config.fits}
    step_s: dict[tuple[int, bool], float] = {}  # (observation width, a later task) -> seconds
    sizes = {}
    for fit in config.fits:
        if any(w == width[fit.obs] for w, _ in step_s):
            continue
        shapes = _policy_shapes(width[fit.obs])
        sizes[width[fit.obs]] = sum(math.prod(shape) for _, shape in shapes)
        module = AgentHyperNet(
            shapes, fit.tasks, fit.hidden, fit.embedding_dim, regulariser=fit.regulariser, seed=fit.seed
        )
        target = {name: torch.randn(shape) * 0.1 for name, shape in shapes}
        last = len(fit.tasks) - 1
        for k in [0, last] if last > 0 else [0]:
            module.start_task(k, target)
            steps = list(range(HYPERFIT_STEPS + 1))
            options = {"gradient_clip_val": GRADIENT_CLIP, "gradient_clip_algorithm": "norm"}
            step_s[(width[fit.obs], k > 0)] = _lightning_steps(module, steps, where, scratch, **options)
            module.finish_task()
        del module
    projected = iterations = 0
    for fit in config.fits:
        for k in range(len(fit.tasks)):
            steps = fit.epochs * fit.steps_per_epoch
            iterations += steps
            projected += steps * step_s[(width[fit.obs], k > 0 and fit.regulariser)]
    names = {w: "/".join(obs for obs in width if width[obs] == w) for w in sizes}
    each = ", ".join(
        f"{names[w]} ({sizes[w]:,} weights) {_short(step_s[(w, False)])}"
        + (
            f" (first task), {_short(step_s[(w, True)])} (later tasks, with the regulariser)"
            if (w, True) in step_s
            else ""
        )
        for w in sizes
    )
    return Measured(
        projected / iterations,
        HYPERFIT_STEPS,
        iterations,
        peak_bytes(),
        f"one full-batch step of the agent hypernetwork: {each}",
    )


def _observation_width(obs: str) -> int:
    """The width of an agent's observation ``obs`` (the default backbone's features, 128-d latents)."""
    from vcrl.models.backbone import DEFAULT_BACKBONE, FEATURE_DIMS
    from vcrl.models.srl import LATENT

    return STATE_DIM if obs == "numeric" else FEATURE_DIMS[DEFAULT_BACKBONE] if obs == "features" else LATENT


def _policy_shapes(width: int) -> list[tuple[str, list[int]]]:
    """(name, shape) of every trainable tensor of the study's actor-critic on ``width``-entry observations."""
    policy = _spaces_only_model(width).policy
    return [(name, list(p.shape)) for name, p in policy.named_parameters() if p.requires_grad]


def _spaces_only_model(width: int, device: str = "cpu"):
    """The study's PPO model (untrained) of ``width``-entry observations, on an environment that only has spaces."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    from vcrl.agents import new_model
    from vcrl.envs.vec import ACTION_SPACE

    class SpacesOnly(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (width,), np.float32)
        action_space = ACTION_SPACE

        def reset(self, *, seed=None, options=None):
            return np.zeros(width, np.float32), {}

    return new_model(DummyVecEnv([SpacesOnly]), device=device)


# --- eval --------------------------------------------------------------------------------------------------------
def _measure_eval(stage, config, scale: Scale, device: str, scratch: Path) -> Measured:
    from vcrl.hyperfit import STAGE as HYPERFIT_STAGE
    from vcrl.ppo import NUMERIC_STAGE, VISION_STAGE
    from vcrl.scoring import MAX_INSTANCES

    tasks = unique_tasks(scale.tasks)
    policies = {"numeric": len(tasks), "image": 0}  # the random floors: one per task
    policies["numeric"] += sum(_snapshot_count(a) for a in NUMERIC_STAGE.config(scale, device).agents)
    vision = VISION_STAGE.config(scale, device).agents
    policies["image"] += sum(1 if config.vision_final_only else _snapshot_count(a) for a in vision)
    for fit in HYPERFIT_STAGE.config(scale, device).fits:  # its regenerated agents and its after-task agents
        positions = len(fit.tasks)
        policies["numeric" if fit.obs == "numeric" else "image"] += positions + positions * (positions + 1) // 2
    episodes = {"numeric": config.episodes, "image": config.vision_episodes or config.episodes}
    image_obs = next((obs for obs in ("csrl", "srl", "features") if obs in scale.vision_obs), None)
    costs, peaks = {}, []
    for kind in ("numeric", "image") if image_obs and policies["image"] else ("numeric",):
        instances = min(episodes[kind], MAX_INSTANCES)
        costs[kind] = _scored_step(tasks[0], "numeric" if kind == "numeric" else image_obs, instances, scale, device)
        peaks.append(costs[kind]["peak"])
    projected = iterations = 0
    for kind, cost in costs.items():
        steps = math.ceil(episodes[kind] / min(episodes[kind], MAX_INSTANCES)) * EPISODE_STEPS
        iterations += policies[kind] * steps
        projected += policies[kind] * (cost["build"] + steps * cost["step"])
    label = {"numeric": "numeric", "image": f"image ({image_obs})"}
    return Measured(
        projected / iterations,
        min(EVAL_STEPS[kind] for kind in costs),
        iterations,
        max([peak_bytes(), *peaks]),
        "one step of the instances being scored, the agent acting deterministically: "
        + ", ".join(f"{label[k]} {_short(c['step'])} at {c['instances']}" for k, c in costs.items())
        + "; "
        + ", ".join(f"{policies[k]:,} {k} policies scored" for k in costs)
        + " (snapshots, random floors, regenerated and after-task agents), each on an environment built anew ("
        + ", ".join(f"{k} {_short(c['build'])}" for k, c in costs.items())
        + ")",
    )


def _snapshot_count(agent) -> int:
    """The snapshots a PPO agent of ``PPOConfig`` ``agent`` takes: the initial one, every ``snapshot_every`` steps
    and the final one."""
    final = math.ceil(agent.steps / agent.rollout_steps) * agent.rollout_steps
    return len({0, final, *range(agent.snapshot_every, final + 1, agent.snapshot_every)})


def _scored_step(task: str, obs: str, instances: int, scale: Scale, device: str) -> dict:
    """Seconds to build the scoring environment of ``instances`` instances of ``obs`` and of one of its steps with
    an untrained agent of the real size acting (as ``vcrl.scoring.evaluate_policy`` steps it); the peak memory."""
    from vcrl.envs.vec import IiwaBatch
    from vcrl.scoring import snapshot_actor

    observer = None if obs == "numeric" else _untrained_observer(obs, task, scale.tasks, device)
    model = _spaces_only_model(STATE_DIM if observer is None else observer.dim)
    act = snapshot_actor(model)
    batch, (observations, _), build = _second_build(lambda: IiwaBatch(task, instances, obs, 0, observer))
    try:
        latest = {"obs": observations}

        def step() -> None:
            latest["obs"] = batch.step(act(latest["obs"]))[0]

        seconds = timed(EVAL_STEPS["numeric" if obs == "numeric" else "image"], step)
        peak = tree_peak_bytes()
    finally:
        batch.close()
    return {"build": build, "step": seconds, "peak": peak, "instances": instances}


def _untrained_observer(obs: str, task: str, tasks: tuple[str, ...], device: str):
    """The observer of ``obs`` with the default backbone and, for srl and csrl, an untrained encoder of the
    real size that has learnt every task."""
    from vcrl.models.backbone import DEFAULT_BACKBONE, Backbone
    from vcrl.models.learners import SRLLearner
    from vcrl.observers import VisionObserver

    backbone = Backbone(DEFAULT_BACKBONE, device=device)
    learner = None
    if obs in ENCODER_OF:
        learner = SRLLearner(backbone.feature_dim, list(tasks), ENCODER_OF[obs], backbone={"name": DEFAULT_BACKBONE})
        learner.current = len(tasks) - 1
        learner.eval()
    return VisionObserver(obs, task, backbone, learner)


MEASURES = {
    "ppo-numeric": _measure_ppo,
    "ppo-vision": _measure_ppo,
    "record": _measure_record,
    "encode": _measure_encode,
    "hyperfit": _measure_hyperfit,
    "eval": _measure_eval,
}  # the stages a dry run measures; the others keep their estimate


# --- the table ---------------------------------------------------------------------------------------------------
COLUMNS = ("stage", "one iteration", "s / iteration", "iterations", "projected", "peak memory", "estimate")


def cost_table(costs: list[StageCost], scale: Scale, device: str) -> str:
    """The dry run as Markdown: the machine and date, then a row per stage and the total."""
    lines = [machine(device) + f"; the {scale.name} scale.", ""]
    lines += ["| " + " | ".join(COLUMNS) + " |", "|---|---|---:|---:|---:|---:|---|"]
    for cost in costs:
        estimate = f"{_duration(cost.estimate.seconds)} ({cost.estimate.basis})"
        m = cost.measured
        if m is None:
            lines.append(f"| {cost.stage} | not measured | | | | | {estimate} |")
            continue
        lines.append(
            f"| {cost.stage} | {m.iteration} | {m.seconds_per_iteration:.3g} | {m.total_iterations:,} | "
            f"{_duration(m.projected_seconds)} | {_gigabytes(m.peak_bytes)} | {estimate} |"
        )
    measured = [c.measured for c in costs if c.measured is not None]
    projected = sum(m.projected_seconds for m in measured)
    # unmeasured stages count with their estimate in the total
    projected += sum(c.estimate.seconds for c in costs if c.measured is None)
    largest = max((m.peak_bytes for m in measured), default=0)
    unmeasured = " (the stages not measured at their estimate)" if len(measured) < len(costs) else ""
    lines.append(
        f"| total | | | | {_duration(projected)}{unmeasured} | {_gigabytes(largest)} (the largest) | "
        f"{_duration(sum(c.estimate.seconds for c in costs))} |"
    )
    return "\n".join(lines)


def machine(device: str) -> str:
    """The date, processor, cores, memory and device the dry run measured on, in one line."""
    import platform

    import torch

    names = []
    if Path("/proc/cpuinfo").is_file():
        names = [
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ]
    processor = names[0] if names else platform.processor() or "unknown processor"
    from vcrl.parallel import cpu_cores

    cores = cpu_cores()
    gpu = f", GPU {torch.cuda.get_device_name()}" if device == "cuda" else ""
    return (
        f"Measured {time.strftime('%Y-%m-%d')} on {processor} ({cores} cores, {_memory_bytes() / 1e9:.0f} GB of "
        f"memory{gpu}), device {device}"
    )


def _memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _short(seconds: float) -> str:
    """A measured time in three digits: ms below a second."""
    return f"{seconds * 1e3:.3g} ms" if seconds < 1 else f"{seconds:.3g} s"


def _gigabytes(size: int) -> str:
    return f"{size / 1e9:.2f} GB"
