"""Continual RL with a hypernetwork: ``vcrl hyperfit`` calls ``fit_hypernetwork`` and ``regenerate``.

After PPO, the best agent of each task for one observation type is the target: the snapshot with the
lowest mean distance among every evaluated snapshot of every seed in ``RUN/eval/ppo/ppo_eval.json``
(written by ``vcrl eval``), the agent that "performed best over the whole training and over all
[...] seeds" (thesis 5.3). One
hypernetwork (``AgentHyperNet``) learns the tasks in order, each from its own task embedding;
the output regulariser keeps the earlier tasks' generated weights where they were (thesis
4.3.3, eq. 4.13). It stores only its own weights and the embeddings:

    RUN/hyperfit/OBS-seedS/        (OBS-noreg-seedS: fitted without the regulariser)
        hypernet.ckpt              Lightning checkpoint, weights only, rewritten after each task
        manifest.json              config, target agent and snapshot per task, weight match, timings
        losses.csv                 every step's task loss, regulariser and learning rate
        after_task/K.pt            the weights it generates for tasks 0..K right after learning task K
                                   (tensors only, read weights-only): the rows of its continual-learning matrix
        agents/TASK/               after ``regenerate``: an agent-like directory per task
            manifest.json          the source agent's config, plus "regenerated"
            snapshots/step_N.zip   SB3-loadable, the generated weights in the source agent's model

An interrupted fit resumes at the task it stopped in (the checkpoint knows how many tasks are
done, and each task starts a fresh optimizer, so the result equals an uninterrupted fit).
"""

from __future__ import annotations

import csv
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import lightning.pytorch as pl
import torch

from vcrl.agents import Target, best_agents
from vcrl.checkpoints import (
    RunError,
    atomic_path,
    clear_partials,
    load_module,
    package_versions,
    read_manifest,
    read_manifest_if_any,
    save_weights,
    source_commit,
    write_csv,
    write_json,
)
from vcrl.envs.task import STUDY_TASKS, check_tasks
from vcrl.models.agent_hypernet import (
    EPOCHS,
    GRADIENT_CLIP,
    HUBER_DELTA,
    LEARNING_RATE,
    STEP_EPOCHS,
    STEP_GAMMA,
    STEPS_PER_EPOCH,
    AgentHyperNet,
    weight_match,
)
from vcrl.models.hypernet import EMBEDDING_DIM, HIDDEN
from vcrl.names import HYPERFIT_LEARNERS, label_task, sequence_labels
from vcrl.parallel import Devices, fit, is_rank_zero, resolve_devices, spawn
from vcrl.run_dir import (
    AFTER_TASK,
    HYPERNET_CHECKPOINT,
    LOSSES,
    MANIFEST,
    SNAPSHOT_DIR,
    RunDir,
)
from vcrl.scales import HYPERFIT_STEP_S, Scale
from vcrl.scoring import EvalConfig, evaluate_run
from vcrl.scoring import config_for_scale as eval_config_for_scale
from vcrl.stages import Estimate, StageContext, combined_status, part_status

TIMING_KEYS = ("started", "finished", "fit_seconds", "seconds_per_step")  # differ between identical fits


@dataclass
class HyperfitConfig:
    """Everything that decides a hypernetwork fit; stored in its manifest."""

    obs: str = "numeric"
    tasks: list[str] = field(default_factory=lambda: list(STUDY_TASKS))
    seed: int = 0
    regulariser: bool = True
    epochs: int = EPOCHS
    steps_per_epoch: int = STEPS_PER_EPOCH
    hidden: tuple[int, ...] = HIDDEN
    embedding_dim: int = EMBEDDING_DIM
    device: str = "cpu"
    learner: str = "hypernetwork"  # or a policy distilled from the agents (vcrl.distill, names.DISTILL_LEARNERS)
    teacher_instances: int = 100  # a distilled student: instances of the episode each agent shows it (vcrl.distill)

    def validate(self) -> None:
        check_tasks(self.tasks)  # a task may come back: each position gets its own embedding and agent
        if self.learner not in HYPERFIT_LEARNERS:
            raise RunError(f"unknown --learner {self.learner!r}: choose one of {', '.join(HYPERFIT_LEARNERS)}")
        if self.epochs < 1 or self.steps_per_epoch < 1:
            raise RunError(
                f"--epochs and --steps-per-epoch must be positive, got {self.epochs} and {self.steps_per_epoch}"
            )
        if not self.hidden or min(self.hidden) < 1 or self.embedding_dim < 1:
            raise RunError(f"--hidden must be positive widths like 256,256, got {','.join(map(str, self.hidden))}")

    def fingerprint(self) -> dict:
        """The fields that make two fits the same (the device does not)."""
        mine = asdict(self)
        mine.pop("device")
        if mine["learner"] == "hypernetwork":  # as fits were written before there were other learners
            mine.pop("learner")
            mine.pop("teacher_instances")
        mine["hidden"] = list(mine["hidden"])
        return mine

    def distill_config(self):
        """The ``vcrl.distill.DistillConfig`` of a distilled student with this fit's inputs, tasks and epochs."""
        from vcrl.distill import DistillConfig

        return DistillConfig(
            self.obs,
            list(self.tasks),
            self.seed,
            self.learner,
            self.epochs,
            self.steps_per_epoch,
            teacher_instances=self.teacher_instances,
        )


def config_for_scale(scale: Scale, obs: str, seed: int, device: str = "cpu") -> HyperfitConfig:
    """The ``HyperfitConfig`` of a scale's hypernetwork over ``obs`` agents, seed ``seed``."""
    config = HyperfitConfig(obs=obs, tasks=list(scale.tasks), seed=seed, device=device)
    return config if scale.hyperfit_epochs is None else replace(config, epochs=scale.hyperfit_epochs)


def agent_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """Every trainable tensor of a snapshot's actor-critic, by state_dict name (log_std included)."""
    from vcrl.agents import load_snapshot

    policy = load_snapshot(path, device="cpu").policy
    return {name: p.detach().clone() for name, p in policy.named_parameters() if p.requires_grad}


def _check_shapes(run: Path, targets: list[Target], weights: list[dict[str, torch.Tensor]], obs: str) -> None:
    first = [(name, tuple(t.shape)) for name, t in weights[0].items()]
    for target, w in zip(targets[1:], weights[1:]):
        mine = [(name, tuple(t.shape)) for name, t in w.items()]
        if mine != first:
            raise RunError(
                f"{run / target.snapshot} has observation width {_observation_width(w)}, but the {obs} agent of "
                f"{targets[0].task} has width {_observation_width(weights[0])}: all tasks' agents of one "
                "observation type must share shapes (retrain it with the same observations)"
            )


def _observation_width(weights: dict[str, torch.Tensor]) -> int:
    return int(weights["mlp_extractor.shared.0.weight"].shape[1]) if "mlp_extractor.shared.0.weight" in weights else -1


def fit_hypernetwork(
    run: str | Path,
    config: HyperfitConfig,
    force: bool = False,
    progress: bool = True,
    devices: int = 1,
    strategy: str = "auto",
    accelerator: str | None = None,
) -> Path:
    """Fit (or resume) the hypernetwork over ``config.tasks`` for the best ``config.obs`` agents;
    returns its directory. Another fit with another configuration is never overwritten unless ``force``.

    ``devices`` > 1 fits under DDP (``strategy`` ddp or ddp_spawn; ``accelerator`` cpu, gpu or auto,
    by default the kind of ``config.device``: vcrl.parallel). Every rank regresses the same agents'
    weights (each step's batch is the whole target), so every rank computes the same gradient and
    DDP only averages identical copies: the fit equals the single-device one up to round-off and is
    no faster. It is there so that a multi-device job runs this stage like the others. Global rank 0
    alone writes.
    """
    from vcrl.devices import resolve_device

    run = Path(run)
    config.validate()
    if accelerator is None:
        accelerator = "gpu" if resolve_device(config.device) == "cuda" else "cpu"
    where = resolve_devices(devices, strategy, accelerator)
    targets = best_agents(run, config.obs, config.tasks)
    run_dir = RunDir(run)
    directory = run_dir.hyperfit(config.obs, config.seed, config.regulariser, config.learner)
    distilled = config.learner != "hypernetwork"
    distill = config.distill_config() if distilled else None
    fingerprint = distill.fingerprint() if distilled else config.fingerprint()
    wanted = {"config": fingerprint, "targets": [asdict(t) for t in targets]}

    def problem(manifest: dict) -> str | None:
        if manifest.get("config") == wanted["config"] and manifest.get("targets") == wanted["targets"]:
            return None
        agents = [t["agent"] for t in manifest.get("targets", [])]
        return f"holds a fit with another configuration or other target agents ({manifest.get('config')}, {agents})"

    with run_dir.hold(directory):
        if is_rank_zero():  # here, before the other ranks start, so that every rank sees the fit anew
            manifest = run_dir.claim(directory, "hypernetwork fit", problem, None, force, made_by="vcrl hyperfit")
        else:
            manifest = read_manifest_if_any(directory)
        if manifest is not None and manifest.get("status") == "finished":
            return directory
        if distilled:
            from vcrl.distill import fit_distilled

            return fit_distilled(run, distill, targets, directory, progress)
        weights = [agent_weights(run / t.snapshot) for t in targets]
        _check_shapes(run, targets, weights, config.obs)
        args = (config, weights, wanted, directory, progress, where)
        if where.strategy == "ddp_spawn":
            spawn(where, _fit, *args)
            return directory
        return _fit(*args)


def _fit(
    config: HyperfitConfig,
    weights: list[dict[str, torch.Tensor]],
    wanted: dict,
    directory: Path,
    progress: bool,
    where: Devices,
) -> Path:
    """Fit every task of ``config`` not done yet, one after the other; global rank 0 alone writes."""
    module, rows, manifest = _start_or_resume(config, weights, wanted, directory)
    manifest["devices"] = where.count
    for k in range(module.tasks_done, len(config.tasks)):
        task_rows, seconds, trainer = _fit_task(module, k, weights[k], config, where, progress, directory)
        rows += task_rows
        _record_task(module, k, weights, config, manifest, rows, seconds, trainer, directory)
    manifest.update(status="finished")
    manifest["timings"]["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    _write(directory, manifest)
    return directory


def _start_or_resume(
    config: HyperfitConfig, weights: list[dict[str, torch.Tensor]], wanted: dict, directory: Path
) -> tuple[AgentHyperNet, list[dict], dict]:
    """(module, loss rows, manifest): a new fit's, or those of an interrupted one at the first task it had not
    finished (the rows and matches of later tasks dropped)."""
    ckpt = directory / HYPERNET_CHECKPOINT
    if ckpt.is_file():
        for folder in (directory, directory / AFTER_TASK):
            clear_partials(folder)  # a killed fit's half-written files
        module = load_hypernetwork(ckpt)
        rows = [r for r in _read_losses(directory / LOSSES) if r["task_index"] < module.tasks_done]
        manifest = read_manifest(directory)
        manifest["match"] = [m for m in manifest.get("match", []) if m["after_task_index"] < module.tasks_done]
        manifest["tasks_done"] = module.tasks_done
        return module, rows, manifest
    pl.seed_everything(config.seed, verbose=False)
    param_shapes = [(name, list(t.shape)) for name, t in weights[0].items()]
    module = AgentHyperNet(
        param_shapes,
        config.tasks,
        config.hidden,
        config.embedding_dim,
        regulariser=config.regulariser,
        seed=config.seed,
    )
    manifest = {
        "stage": "hyperfit",
        **wanted,
        "status": "running",
        "tasks_done": 0,
        "match": [],
        "hyperparameters": {
            "learning_rate": LEARNING_RATE,
            "step_decay_epochs": STEP_EPOCHS,
            "step_decay_gamma": STEP_GAMMA,
            "gradient_clip": GRADIENT_CLIP,
            "huber_delta": HUBER_DELTA,
            "optimizer": "Adam (fused)",
        },
        "num_parameters": sum(p.numel() for p in module.parameters()),
        "num_outputs": module.hnet.num_outputs,
        "versions": package_versions(),
        "source": source_commit(),
        "timings": {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "fit_seconds": {}},
    }
    if is_rank_zero():
        directory.mkdir(parents=True, exist_ok=True)
    _write(directory, manifest)
    return module, [], manifest


class LossRows(pl.Callback):
    """Keeps one row per step: the task, epoch, step, learning rate and every loss term
    ``AgentHyperNet.training_step`` returns (task loss, regulariser, their sum)."""

    def __init__(self):
        self.rows: list[dict] = []

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        # the step and learning rate this batch trains with (at its end the epoch's last batch has already
        # stepped the step-decay schedule, and global_step counts the step)
        self.step, self.lr = trainer.global_step, trainer.optimizers[0].param_groups[0]["lr"]

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.rows.append(
            {
                "task": sequence_labels(module.tasks)[module.current],
                "task_index": module.current,
                "epoch": trainer.current_epoch,
                "step": self.step,
                "lr": self.lr,
                **{name: float(outputs[name].detach()) for name in ("task_loss", "regulariser", "loss")},
            }
        )


def _fit_task(
    module: AgentHyperNet,
    k: int,
    target: dict[str, torch.Tensor],
    config: HyperfitConfig,
    where: Devices,
    progress: bool,
    directory: Path,
):
    """Fit task ``k`` toward its agent's weights ``target``; returns (its loss rows, seconds, the Trainer)."""
    module.start_task(k, target)
    losses = LossRows()
    trainer = pl.Trainer(
        max_epochs=config.epochs,
        **where.trainer_options(),
        gradient_clip_val=GRADIENT_CLIP,
        gradient_clip_algorithm="norm",
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=progress,
        default_root_dir=directory,
        callbacks=[losses],
    )
    started = time.perf_counter()
    fit(trainer, module, train_dataloaders=_Steps(config.steps_per_epoch))
    seconds = time.perf_counter() - started
    module.finish_task()
    module.cpu()
    return losses.rows, seconds, trainer


def _record_task(
    module: AgentHyperNet,
    k: int,
    weights: list[dict[str, torch.Tensor]],
    config: HyperfitConfig,
    manifest: dict,
    rows: list[dict],
    seconds: float,
    trainer,
    directory: Path,
) -> None:
    """After task ``k``: how well every task so far is regenerated, the losses, the checkpoint, the manifest."""
    labels = sequence_labels(config.tasks)
    task = labels[k]
    if trainer.is_global_zero:
        for t in range(k + 1):  # how well every task fitted so far is regenerated now
            manifest["match"].append(
                {
                    "after_task_index": k,
                    "after_task": task,
                    "task": labels[t],
                    **weight_match(module.generate(t), weights[t]),
                }
            )
        manifest["timings"]["fit_seconds"][task] = seconds
        manifest["timings"]["seconds_per_step"] = seconds / (config.epochs * config.steps_per_epoch)
    # losses and match rows go first: a resume keeps those of the tasks the checkpoint has done, drops the rest
    _write(directory, manifest, rows)
    if trainer.is_global_zero:  # what every task fitted so far is regenerated as now: a row of the CL matrix
        with torch.no_grad():
            generated = {"tasks": config.tasks[: k + 1], "weights": [module.generate(t) for t in range(k + 1)]}
        with atomic_path(directory / AFTER_TASK / f"{k}.pt") as tmp:
            torch.save(generated, tmp)
    save_weights(trainer, directory / HYPERNET_CHECKPOINT)  # every rank takes part; rank 0 writes
    manifest["tasks_done"] = k + 1
    _write(directory, manifest)
    # the module still references this Trainer: free Adam's moments (2x the hypernetwork, 760 MB at the
    # features size) before the next task allocates its own (measured at that size: peak 2.3 GB, 3.0 GB without)
    trainer.strategy.optimizers, trainer.strategy.lr_scheduler_configs = [], []


def _write(directory: Path, manifest: dict, rows: list[dict] | None = None) -> None:
    """The manifest (and the loss rows), on global rank 0 alone."""
    if not is_rank_zero():
        return
    if rows is not None:
        write_csv(directory / LOSSES, rows)
    write_json(directory / MANIFEST, manifest)


def fit_summary(directory: str | Path) -> str:
    """One line per task: how closely the finished fit regenerates its target agent."""
    manifest = read_manifest(directory)
    last = manifest["tasks_done"] - 1
    agents = {t["task"]: t["agent"] for t in manifest["targets"]}
    return "\n".join(
        f"{m['task']}: regenerates {agents[label_task(m['task'])]} within {m['relative_error']:.1e} relative error "
        f"(one weight at most {m['max_abs_error']:.1e} off, in {m['worst_tensor']})"
        for m in manifest["match"]
        if m["after_task_index"] == last
    )


class _Steps:
    """One epoch of ``n`` full-batch steps: the batch is unused, the target is the whole agent."""

    def __init__(self, n: int):
        self.n = n

    def __iter__(self):
        return iter(range(self.n))

    def __len__(self) -> int:
        return self.n


def _read_losses(path: Path) -> list[dict]:
    """The rows of losses.csv with their types (ints for counters, floats for the rest)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [
            {
                k: v if k == "task" else int(v) if k in ("task_index", "epoch", "step") else float(v)
                for k, v in row.items()
            }
            for row in csv.DictReader(f)
        ]


def load_hypernetwork(path: str | Path) -> AgentHyperNet:
    """A fitted hypernetwork from its checkpoint; RunError naming the file if it is not one."""
    return load_module(AgentHyperNet, path, "hypernetwork", "fit it with `vcrl hyperfit`", "; rerun with --force")


def regenerate(run: str | Path, obs: str, seed: int = 0, regulariser: bool = True) -> list[Path]:
    """Write an SB3-loadable agent per position of a finished fit's task sequence to RUN/hyperfit/FIT/agents/LABEL
    (the task's name, ``NAME@N`` where it comes back: ``sequence_labels``); returns them."""
    run = Path(run)
    directory = RunDir(run).hyperfit(obs, seed, regulariser)
    with RunDir(run).hold(directory):
        return _regenerate(run, directory, obs, seed, regulariser)


def _regenerate(run: Path, directory: Path, obs: str, seed: int, regulariser: bool) -> list[Path]:
    from vcrl.agents import load_snapshot, save_snapshot

    flag = "" if regulariser else " --no-regulariser"
    if not (directory / MANIFEST).is_file():
        raise RunError(
            f"{run} has no hypernetwork fit for --obs {obs} --seed {seed}{flag} ({directory} is missing): "
            f"fit one with `vcrl hyperfit --run {run} --obs {obs} --seed {seed}{flag}` first"
        )
    manifest = read_manifest(directory)
    if manifest.get("status") != "finished":
        raise RunError(
            f"{directory} is not finished ({manifest.get('tasks_done', 0)} of {len(manifest['targets'])} tasks): "
            f"rerun `vcrl hyperfit --run {run} --obs {obs} --seed {seed}{flag}` to resume it"
        )
    module = load_hypernetwork(directory / HYPERNET_CHECKPOINT)
    out = []
    labels = sequence_labels(target["task"] for target in manifest["targets"])
    for k, target in enumerate(manifest["targets"]):
        source = run / target["snapshot"]
        model = load_snapshot(source, device="cpu")
        original = {name: p.detach().clone() for name, p in model.policy.named_parameters() if p.requires_grad}
        generated = module.generate(k)
        state = model.policy.state_dict()
        state.update(generated)
        model.policy.load_state_dict(state)
        agent = RunDir(run).regenerated_agent(directory, labels[k])
        shutil.rmtree(agent / SNAPSHOT_DIR, ignore_errors=True)
        source_manifest = read_manifest(RunDir(run).agent(target["task"], obs, target["seed"]))
        write_json(
            agent / MANIFEST,
            {
                "stage": "hyperfit-agent",
                "config": source_manifest["config"],
                "regenerated": {
                    "fit": directory.name,
                    "obs": obs,
                    "hyperfit_seed": seed,
                    "regulariser": regulariser,
                    "task": target["task"],
                    "label": labels[k],
                    "task_index": k,
                    "source_agent": target["agent"],
                    "source_snapshot": target["snapshot"],
                    "step": target["step"],
                    "weight_match": weight_match(generated, original),
                },
                "versions": package_versions(),
                "source": source_commit(),
                "written": time.strftime("%Y-%m-%dT%H:%M:%S"),
            },
        )
        save_snapshot(model, agent)
        out.append(agent)
    return out


# --- the stage -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HyperfitStageConfig:
    """The evaluation that picks each task's best snapshot, and the fits: per observation type and hypernetwork seed."""

    eval: EvalConfig
    fits: tuple[HyperfitConfig, ...]


def fit_and_regenerate(run: str | Path, config: HyperfitConfig, progress: bool = False) -> Path:
    """The fit of ``config`` (continued where it was interrupted between tasks) and its regenerated agents
    (RUN/hyperfit/FIT/agents/TASK); returns the fit's directory. The run must be evaluated (``vcrl.scoring``)."""
    directory = fit_hypernetwork(run, config, progress=progress)
    if config.learner == "hypernetwork":  # a distilled student is one network for every task: nothing to regenerate
        regenerate(run, config.obs, config.seed, config.regulariser)
    return directory


class HyperfitStage:
    """``hyperfit``: every agent scored, then per observation type and hypernetwork seed the hypernetwork that
    regenerates every task's best agent, and its regenerated agents."""

    name = "hyperfit"

    def config(self, scale: Scale, device: str) -> HyperfitStageConfig:
        fits = tuple(
            config_for_scale(scale, obs, seed, device)
            for obs in scale.hyperfit_obs
            for seed in range(scale.hyperfit_seeds)  # the same target agents, another hypernetwork initialisation
        )
        return HyperfitStageConfig(eval_config_for_scale(scale), fits)

    def status(self, run: RunDir, config: HyperfitStageConfig) -> str:
        fits = (read_manifest_if_any(run.hyperfit(f.obs, f.seed, f.regulariser)) for f in config.fits)
        return combined_status(part_status(manifest) for manifest in fits)

    def run(self, run: RunDir, config: HyperfitStageConfig, ctx: StageContext) -> None:
        evaluate_run(run.path, config.eval, progress=ctx.progress)  # the best agent per task, by its evaluation
        for one in config.fits:
            directory = fit_and_regenerate(run.path, one, ctx.fit_progress)
            ctx.echo("\n".join(f"  {directory.name}: {line}" for line in fit_summary(directory).splitlines()))

    def estimate(self, config: HyperfitStageConfig, scale: Scale, gpu: bool) -> Estimate:
        step = HYPERFIT_STEP_S["gpu" if gpu else "cpu"]
        steps = sum(len(f.tasks) * f.epochs * f.steps_per_epoch for f in config.fits)
        return Estimate(steps * step, basis=f"{step} s a features-size step, before the evaluation")


STAGE = HyperfitStage()
