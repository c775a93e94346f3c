"""Train the SRL learners over the task sequence: ``vcrl encode`` calls ``train_encoders``.

For each learner (oracle, forgetting, csrl) and seed, the tasks are learnt in order from
their recorded datasets (RUN/data/TASK); after each task the learner is checkpointed
(``RUN/encode/LEARNER-seedS/task-K-TASK.ckpt``), and the ground-truth probes are scored on
every task's validation data at regular intervals through the whole sequence
(``probe_errors.csv``: absolute error per state entry in metres, radians and radians per
second, and per entry group; ``forgetting.png`` like thesis Figure 5.2). Later stages load an
encoder with ``load_encoder``, which refuses one trained by older SRL maths (``LOSS_VERSION``).
"""

from __future__ import annotations

import contextlib
import shutil
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from vcrl.checkpoints import (
    CHECKPOINT_MINUTES,
    RunError,
    package_versions,
    read_json,
    save_weights,
    source_commit,
    write_csv,
    write_json,
)
from vcrl.cl_metrics import forgetting_summary
from vcrl.dataset import Dataset, DatasetError
from vcrl.envs.task import STUDY_TASKS, check_tasks
from vcrl.learners import LEARNERS, STUDY, learner_class, learner_groups, learner_names, make_learner
from vcrl.learners.ewc import FISHER_BATCHES
from vcrl.models.learners import SRLLearner, check_loss_version, checkpoint_header, load_learner
from vcrl.models.priors import PairSampler
from vcrl.models.probe import per_entry_error
from vcrl.models.srl import BATCH_SIZE, LOSS_VERSION
from vcrl.names import label_task, sequence_labels, unique_tasks
from vcrl.parallel import (
    ACCELERATORS,
    STRATEGIES,
    Devices,
    fit,
    global_rank,
    is_rank_zero,
    quiet_lightning,
    resolve_devices,
    spawn,
)
from vcrl.processes import freed_memory_kept
from vcrl.rerun_io import RerunSink, open_recording
from vcrl.run_dir import MANIFEST, PROBE_ERRORS, RunDir
from vcrl.scales import CSRL_STEP_S, ENCODER_STEP_S, Scale
from vcrl.stages import FINISHED, NEW, PARTIAL, Estimate, StageContext
from vcrl.state_layout import ENTRY_NAMES, FIGURE_GROUPS, denormalise_state, group_column, group_errors

EPOCHS = 50
PROBE_EVALS_PER_TASK = 10
MAX_VAL_POINTS = 4096  # probe scoring uses at most this many validation points per task ...
VAL_SAMPLE_SEED = 0  # ... drawn with this seed over all of them: the same points for every learner and seed
FISHER_SEED = 7  # EWC's Fisher batches come from their own generator: the same on every DDP rank


@dataclass
class EncodeConfig:
    """Everything that decides ``vcrl encode``'s learners and where they train; stored in its manifest."""

    learners: list[str] = field(default_factory=lambda: list(STUDY))
    tasks: list[str] = field(default_factory=lambda: list(STUDY_TASKS))
    seeds: int | list[int] = 1  # a count (seeds 0 .. seeds-1) or the seeds themselves
    epochs: int = EPOCHS  # per task
    backbone: str | None = None  # the datasets' feature set; None: the one they were recorded with
    devices: int = 1  # > 1: each learner data-parallel under DDP (vcrl.parallel)
    strategy: str = "auto"  # auto, ddp or ddp_spawn
    accelerator: str = "cpu"  # cpu, gpu or auto
    probe_steps: int = 1  # probe updates per batch (SRLLearner); more where a short run leaves the probe unfit
    options: dict = field(default_factory=dict)  # {learner: {option: value}} beside its defaults (vcrl.learners)

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)

    def options_of(self, learner: str) -> dict:
        """Learner ``learner``'s options: its defaults with this config's over them."""
        return LEARNERS.parse_options(learner, self.options.get(learner, {}))

    def validate(self) -> None:
        """RunError, in one line naming the option, for a value no learner can be trained with."""
        words, names = ", ".join(learner_groups()), ", ".join(learner_names())
        for learner in self.learners:
            if learner not in learner_names():
                raise RunError(f"unknown --learner {learner!r}: choose from {names} (or {words})")
        if not self.learners:
            raise RunError(f"--learner must name at least one learner ({names}, or {words})")
        if len(set(self.learners)) != len(self.learners):
            raise RunError(f"--learner names a learner twice: {','.join(self.learners)}")
        if not isinstance(self.options, dict):
            raise RunError(f"a learner's options must map learners to their options, got {self.options!r}")
        for learner in self.options:
            learner_class(learner)  # an unknown one is named
            self.options_of(learner)
        check_tasks(self.tasks)  # a task may come back (its positions are told apart by sequence_labels)
        if isinstance(self.seeds, bool) or (isinstance(self.seeds, int) and self.seeds < 1):
            raise RunError(f"--seeds must be a positive number of seeds, got {self.seeds!r}")
        if not isinstance(self.seeds, int) and (
            not self.seeds
            or len(set(self.seeds)) != len(self.seeds)
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds)
        ):
            raise RunError(f"seeds must be distinct non-negative integers, got {self.seeds!r}")
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise RunError(f"--epochs must be a positive number of epochs per task, got {self.epochs!r}")
        if isinstance(self.probe_steps, bool) or not isinstance(self.probe_steps, int) or self.probe_steps < 1:
            raise RunError(
                f"--probe-steps must be a positive number of probe updates per batch, got {self.probe_steps!r}"
            )
        if isinstance(self.devices, bool) or not isinstance(self.devices, int) or self.devices < 1:
            raise RunError(f"--devices must be a positive number of devices, got {self.devices!r}")
        if self.strategy not in STRATEGIES:
            raise RunError(f"unknown --strategy {self.strategy!r}: choose one of {', '.join(STRATEGIES)}")
        if self.accelerator not in ACCELERATORS:
            raise RunError(f"unknown --accelerator {self.accelerator!r}: choose one of {', '.join(ACCELERATORS)}")


def validation_sample(indices: np.ndarray, size: int | None = None) -> np.ndarray:
    """At most ``size`` (default MAX_VAL_POINTS) of the validation point ``indices``, sorted: drawn
    uniformly with a fixed seed, so they spread over every validation shard and are the same for
    every learner and seed."""
    size = MAX_VAL_POINTS if size is None else size
    if len(indices) <= size:
        return np.asarray(indices)
    return np.sort(np.random.default_rng(VAL_SAMPLE_SEED).choice(indices, size, replace=False))


@dataclass
class TaskData:
    """One task's points in memory as tensors, its pair sampler and normalisation statistics."""

    train: dict[str, torch.Tensor]
    val: dict[str, torch.Tensor]  # the probes' validation sample (validation_sample), not every validation point
    sampler: PairSampler
    stats: dict[str, torch.Tensor]
    backbone: dict  # the dataset manifest's description of the feature set's backbone
    val_indices: np.ndarray  # the dataset's point indices of ``val``

    @classmethod
    def load(cls, run: str | Path, task: str, backbone: str | None = None) -> TaskData:
        data = Dataset(run, task, backbone)
        train_idx, val_idx = data.split_indices(False), data.split_indices(True)
        if len(val_idx) == 0:
            raise DatasetError(f"{data.directory} has no validation episodes: record it with --val-fraction > 0")
        val_idx = validation_sample(val_idx)
        train, val = _tensors(data, train_idx), _tensors(data, val_idx)
        sampler = PairSampler(data.transition_groups(train_idx), train["reward"].numpy())
        if len(sampler.pairs(np.random.default_rng(0))["same_action"][0]) == 0:
            raise DatasetError(
                f"{data.directory} has no same-action pairs in its training split: record it with "
                "`vcrl record` (half the instances copy the others' actions) and at least 2 instances"
            )
        f, a, r = train["features"], train["prev_action"], train["reward"]
        # mean normalisation: (x - mean) / (max - min), per entry
        stats = {
            "feature_mean": f.mean(0),
            "feature_scale": (f.max(0).values - f.min(0).values).clamp_min(1e-6),
            "action_mean": a.mean(0),
            "action_scale": (a.max(0).values - a.min(0).values).clamp_min(1e-6),
            "reward_mean": r.mean(),
            "reward_scale": (r.max() - r.min()).clamp_min(1e-6),
        }
        return cls(train, val, sampler, stats, data.manifest["feature_sets"][data.backbone], val_idx)

    @property
    def points(self) -> int:
        """The number of training points."""
        return len(self.train["reward"])

    def coreset(self, budget: int, rng: np.random.Generator) -> TaskData:
        """``budget`` of the training points, drawn uniformly a same-action group at a time, so that every stored
        point keeps the partners it was recorded with (a group that would overflow the budget is cut: its
        last points are left out); the task's normalisation, validation sample and backbone stay."""
        if budget > self.points:
            raise RunError(f"a coreset of {budget} points is more than the {self.points} training points")
        groups, first = np.unique(self.sampler.group, return_inverse=True)
        members = np.argsort(first, kind="stable")
        starts = np.searchsorted(first[members], np.arange(len(groups)))
        sizes = np.diff(np.append(starts, len(members)))
        order = rng.permutation(len(groups))
        upto = int(np.searchsorted(np.cumsum(sizes[order]), budget))  # the group that reaches the budget
        chosen = np.concatenate([members[starts[g] : starts[g] + sizes[g]] for g in order[: upto + 1]])[:budget]
        chosen = np.sort(chosen)
        train = {name: value[chosen] for name, value in self.train.items()}
        sampler = PairSampler(self.sampler.group[chosen], self.sampler.reward[chosen], self.sampler.reward_tolerance)
        return TaskData(train, self.val, sampler, self.stats, self.backbone, self.val_indices)

    def batches(self, rng: np.random.Generator, batch_size: int = BATCH_SIZE, count: int | None = None):
        """One epoch of batches (``count``, default one pass: points // batch_size): anchors, each
        with a same-action partner where it has one."""
        n = len(self.train["reward"])
        for _ in range(max(1, n // batch_size) if count is None else count):
            pairs = self.sampler.pairs(rng)
            anchors = rng.integers(0, n, batch_size)
            same_a, same_b = pairs["same_action"]
            partner_of = np.full(n, -1)
            partner_of[same_a] = same_b
            other = np.zeros(n, bool)
            other[pairs["same_action_other_reward"][0]] = True
            with_partner = anchors[partner_of[anchors] >= 0]
            idx = np.concatenate([anchors, partner_of[with_partner]])
            a = np.nonzero(partner_of[anchors] >= 0)[0]
            b = batch_size + np.arange(len(with_partner))
            keep = other[with_partner]
            batch = {k: v[idx] for k, v in self.train.items()}
            perm = rng.permutation(len(idx))
            batch["pairs"] = {
                "random": (torch.from_numpy(np.arange(len(idx))), torch.from_numpy(perm)),
                "same_action": (torch.from_numpy(a), torch.from_numpy(b)),
                "same_action_other_reward": (torch.from_numpy(a[keep]), torch.from_numpy(b[keep])),
            }
            yield batch


def _tensors(data: Dataset, indices: np.ndarray) -> dict[str, torch.Tensor]:
    p = data.points(indices)
    return {
        name: torch.from_numpy(np.ascontiguousarray(getattr(p, name)))
        for name in ("prev_features", "features", "prev_prev_action", "prev_action", "reward", "state")
    }


class _EpochLoader:
    """A re-iterable loader of one epoch of ``TaskData.batches`` (Lightning iterates it once per epoch).

    Not a DataLoader, so Lightning does not shard it: under DDP each of the ``world_size`` ranks
    draws its own batches from its own ``rng`` (``_batch_rng``), and its epoch is 1/world_size of
    one pass, rounded up (what a DistributedSampler would make of a DataLoader); every rank has the
    same number of steps, as DDP needs."""

    def __init__(
        self,
        data: TaskData,
        rng: np.random.Generator,
        world_size: int = 1,
        rehearsal: list[tuple[int, TaskData, int]] = (),
    ):
        """``rehearsal``: (position, its points, anchors per batch) of the earlier positions whose points come
        with every batch (replay's coresets, multitask's datasets), under the batch's ``rehearsal`` key."""
        self.data, self.rng, self.rehearsal = data, rng, list(rehearsal)
        self.length = -(-max(1, len(data.train["reward"]) // BATCH_SIZE) // world_size)

    def __iter__(self):
        batches = self.data.batches(self.rng, count=self.length)
        if not self.rehearsal:
            return batches
        earlier = [(j, d.batches(self.rng, size, count=self.length)) for j, d, size in self.rehearsal]
        return (dict(batch, rehearsal=[dict(next(it), position=j) for j, it in earlier]) for batch in batches)

    def __len__(self) -> int:
        return self.length


_clock = time.monotonic  # the spaced checkpoints' clock


def _spaced_checkpoint(dirpath: Path, every_s: float):
    """Lightning's last.ckpt in ``dirpath`` at the end of an epoch, once ``every_s`` seconds of training have passed
    since the start or the last one (0: every epoch), never at the last epoch (the task's weights are saved next).
    Rank 0's clock decides for every DDP rank (saving is a collective step)."""
    import lightning.pytorch as pl

    class SpacedCheckpoint(pl.callbacks.ModelCheckpoint):
        def on_train_start(self, trainer, pl_module) -> None:
            super().on_train_start(trainer, pl_module)
            self.since = _clock()

        def on_train_epoch_end(self, trainer, pl_module) -> None:
            if trainer.current_epoch + 1 >= trainer.max_epochs:
                return
            if trainer.strategy.broadcast(_clock() - self.since >= every_s, src=0):
                super().on_train_epoch_end(trainer, pl_module)
                self.since = _clock()

        def on_train_end(self, trainer, pl_module) -> None:
            pass  # Lightning would save last.ckpt here where none was: the task's own checkpoint follows

    return SpacedCheckpoint(dirpath=dirpath, save_last="link", save_top_k=1, every_n_epochs=1)


def rehearsal_sources(
    method, k: int, labels: list[str], datas: dict[str, TaskData], seed: int
) -> list[tuple[int, TaskData, int]]:
    """What comes back in every batch of position ``k`` for learner ``method`` (a ``vcrl.learners.Learner``): each
    earlier position's points it keeps (replay's coreset, drawn with the learner's seed and the position, so a
    resumed task draws the same; multitask's whole training data) and the anchors of it per batch (replay's
    BATCH_SIZE split evenly over them, multitask's a full batch of each); nothing for the other learners."""
    return [
        (j, method.rehearsal_data(datas[label_task(labels[j])], j, seed), size)
        for j, size in enumerate(method.rehearsal_sizes(k))
    ]


def fisher_batches(data: TaskData, seed: int, k: int, epoch_steps: int) -> list[dict]:
    """EWC's Fisher batches of position ``k``: FISHER_BATCHES (at most an epoch's) of its training data, from a
    generator of their own (the same on every DDP rank, and on a resumed run)."""
    rng = np.random.default_rng([seed, k, FISHER_SEED])
    return list(data.batches(rng, count=min(FISHER_BATCHES, epoch_steps)))


def _batch_rng(seed: int, devices: Devices) -> np.random.Generator:
    """The generator of a learner's batches: from its seed, and under DDP also from the global rank,
    so that the ranks draw different batches."""
    return np.random.default_rng([seed, global_rank()] if devices.distributed else seed)


def probe_errors(
    learner: SRLLearner, datas: dict[str, TaskData], upto: int
) -> dict[str, tuple[np.ndarray, torch.Tensor]]:
    """Per position of the sequence started so far, by its label (``sequence_labels``: a task met again is scored
    through that position's encoder and probe, on the task's validation sample): ((32,) per-entry probe error in
    the normalised state's units, the latents on the CPU)."""
    out = {}
    learner.eval()
    with torch.no_grad():
        for k, label in enumerate(learner.labels[: upto + 1]):
            val = {name: value.to(learner.device) for name, value in datas[label_task(label)].val.items()}
            latent = learner.encode(val["features"], val["prev_action"], k)
            out[label] = per_entry_error(learner.probes[k], latent, val["state"]).cpu().numpy(), latent.cpu()
    learner.train()
    return out


REFIT_SEED = 11  # the refitted probes' initial weights and batches come from a generator of their own


def refit_probe_errors(learner: SRLLearner, datas: dict[str, TaskData], epochs: int, probe_steps: int) -> list[dict]:
    """Per position of the sequence, by its label: the validation error of a probe fitted anew on the final encoder's
    latents of the position's training data, with the budget its own probe had (an update per training batch and
    probe step: ``points // BATCH_SIZE * epochs * probe_steps`` updates of as many points as a batch holds, anchors
    and partners), the same optimiser and clip. Beside the probe frozen after its task it tells a latent that lost
    the task's information from one that only moved (a frozen probe counts both as forgotten)."""
    from torch.nn import functional as F

    from vcrl.models.learners import PROBE_GRADIENT_CLIP, PROBE_LEARNING_RATE
    from vcrl.models.probe import Probe

    rows = []
    learner.eval()
    for k, label in enumerate(learner.labels):
        data = datas[label_task(label)]
        with torch.no_grad():
            train = {n: data.train[n].to(learner.device) for n in ("features", "prev_action", "state")}
            parts = zip(train["features"].split(4096), train["prev_action"].split(4096))
            latent = torch.cat([learner.encode(f, a, k) for f, a in parts])
            val = {n: v.to(learner.device) for n, v in data.val.items()}
            val_latent = learner.encode(val["features"], val["prev_action"], k)
        generator = torch.Generator().manual_seed(REFIT_SEED * 1000 + k)
        with torch.random.fork_rng():
            torch.manual_seed(REFIT_SEED * 1000 + k)
            probe = Probe().to(learner.device)
        optimizer = torch.optim.Adam(probe.parameters(), lr=PROBE_LEARNING_RATE)
        updates = max(1, data.points // BATCH_SIZE) * epochs * probe_steps
        for _ in range(updates):
            chosen = torch.randint(len(latent), (2 * BATCH_SIZE,), generator=generator).to(latent.device)
            optimizer.zero_grad()
            F.l1_loss(probe(latent[chosen]), train["state"][chosen]).backward()
            torch.nn.utils.clip_grad_norm_(probe.parameters(), PROBE_GRADIENT_CLIP)
            optimizer.step()
        error = per_entry_error(probe, val_latent, val["state"]).cpu().numpy()
        rows.append({"eval_task": label, "updates": updates} | error_columns(error))
    learner.train()
    return rows


def error_columns(normalised_error: np.ndarray) -> dict[str, float]:
    """A (32,) per-entry absolute error of the normalised state as the columns of probe_errors.csv:
    ``mean_abs_error`` (normalised, over all 32 entries), each group's mean in its physical unit
    (``ee_pos_mean_m``, ..., ``directions_mean``: vcrl.state_layout.group_errors) and every entry in its
    unit (``ee_pos_x_m``, ``joint_pos_0_rad``, ``joint_vel_0_rad_s``, ``ee_dir_x``, ...)."""
    physical = denormalise_state(normalised_error)
    return {
        "mean_abs_error": float(np.mean(normalised_error)),
        **group_errors(physical),
        **{name: float(e) for name, e in zip(ENTRY_NAMES, physical)},
    }


RERUN_LATENTS = 64  # latents of this many validation points go to Rerun at each probe evaluation


def _probe_callback(datas, rows, label, seed, every, rec=None, offset=0):
    import lightning.pytorch as pl

    class ProbeCurve(pl.Callback):
        """Scores the probes every ``every`` steps and at the end, once per step (the last step may be both),
        on global rank 0 alone: the ranks hold identical weights, so one row per evaluation. ``offset``:
        the steps of the sequence's earlier tasks, so that ``iteration`` counts from the sequence's start."""

        recorded_at = None

        def on_train_batch_end(self, trainer, learner, outputs, batch, batch_idx):
            if trainer.global_step % every == 0:
                self.record(trainer, learner)

        def on_train_end(self, trainer, learner):
            self.record(trainer, learner)

        def record(self, trainer, learner):
            if not trainer.is_global_zero or self.recorded_at == trainer.global_step:
                return
            self.recorded_at = trainer.global_step
            step = learner.current * 10**9 + trainer.global_step  # orders the rows across the task sequence
            device = trainer.strategy.root_device.type  # where it trains: cpu or cuda
            for task, (error, latent) in probe_errors(learner, datas, learner.current).items():
                columns = error_columns(error)
                rows.append(
                    {
                        "learner": label,
                        "seed": seed,
                        "training_task": learner.labels[learner.current],
                        "phase_step": trainer.global_step,
                        "iteration": offset + trainer.global_step,
                        "order": step,
                        "eval_task": task,
                        "device": device,
                        **columns,
                    }
                )
                if rec is not None:
                    self.log_rerun(learner, task, columns, latent, offset + trainer.global_step)

        def log_rerun(self, learner, task, columns, latent, iteration):
            import rerun as rr

            prefix = f"encode/{label}-seed{seed}"
            self.tick = getattr(self, "tick", -1) + 1
            rec.set_time("probe_eval", sequence=self.tick)
            rec.set_time("srl_iteration", sequence=iteration)
            rec.log(f"{prefix}/probe_error/{task}", rr.Scalars(columns["mean_abs_error"]))
            for group in FIGURE_GROUPS:  # physical units (vcrl.state_layout)
                rec.log(f"{prefix}/probe_group_error/{task}/{group}", rr.Scalars(columns[group_column(group)]))
            rec.log(
                f"{prefix}/latents/{task}", rr.Tensor(latent[:RERUN_LATENTS].numpy(), dim_names=["point", "latent"])
            )
            metrics = learner.trainer.callback_metrics if learner._trainer is not None else {}
            for name, value in metrics.items():
                rec.log(f"{prefix}/loss/{name}", rr.Scalars(float(value)))

    return ProbeCurve()


ACCELERATOR_OF_DEVICE = {"cpu": "cpu", "cuda": "gpu", "auto": "auto"}  # torch device -> Lightning accelerator


def config_for_scale(
    scale: Scale, device: str = "cpu", learners: list[str] | None = None, seeds: int | list[int] | None = None
) -> EncodeConfig:
    """The ``EncodeConfig`` of a scale's SRL learners (every learner and encoder seed unless ``learners``
    or ``seeds`` say otherwise), trained on ``device`` (cpu or cuda: one CPU process or one GPU)."""
    if device not in ACCELERATOR_OF_DEVICE:
        raise RunError(
            f"unknown device {device!r} for the SRL learners: choose one of {', '.join(ACCELERATOR_OF_DEVICE)}"
        )
    return EncodeConfig(
        learners=list(learners or scale.learners),
        tasks=list(scale.tasks),
        seeds=scale.encode_seeds if seeds is None else seeds,
        epochs=scale.encode_epochs,
        probe_steps=scale.probe_steps,
        options={"replay": {"points": scale.replay_points}} | dict(scale.learner_options),
        accelerator=ACCELERATOR_OF_DEVICE[device],
    )


def train_encoders(
    run: str | Path,
    config: EncodeConfig,
    progress: bool = True,
    force: bool = False,
    rerun: RerunSink = RerunSink("none"),
    summary: bool = True,
    checkpoint_s: float = 60 * CHECKPOINT_MINUTES,
) -> Path:
    """Train every learner of ``config.learners`` over ``config.tasks`` for its seeds; returns RUN/encode.

    An interrupted task resumes from its last checkpoint, taken at the end of an epoch once ``checkpoint_s``
    seconds of training have passed since the task's start or the one before (0: every epoch).

    Probe errors, latents and loss terms stream to ``rerun`` at every probe evaluation. With
    ``summary`` the probe curves of the trained learners (probe_errors.csv, forgetting.png) and
    the stage manifest are written; a sweep trains learners in parallel without it, then once
    with it over all of them (finished tasks are loaded, not trained again). A finished task's
    checkpoint of an older SRL loss version (``LOSS_VERSION``) is refused unless ``force``, which
    trains every task again.

    ``config.devices`` > 1 trains each learner data-parallel under DDP (``strategy`` ddp or
    ddp_spawn, on ``accelerator`` cpu, gpu or auto: vcrl.parallel). Each rank draws its own batches
    of BATCH_SIZE points, so one step averages the gradients of devices x BATCH_SIZE points and an
    epoch has devices times fewer steps (rounded up); epochs, learning rate and its step decay stay
    the thesis's. That is Lightning's convention (the batch size is per device) and the one that
    saves time: a CSRL step costs mostly the hypernetwork, whatever the batch, so only fewer steps
    are faster. A multi-device run is thus not the thesis's setting (batch 256), which
    ``devices=1`` keeps. The probes are scored and every file is written by global rank 0 alone.
    """
    config.validate()
    where = resolve_devices(config.devices, config.strategy, config.accelerator)
    run = RunDir(run)
    parts = [(learner, seed) for learner in config.learners for seed in config.seed_list]
    with contextlib.ExitStack() as held:
        for learner, seed in parts:
            held.enter_context(run.hold(run.learner(learner, seed)))
        if summary:
            held.enter_context(run.hold(run.encode))
        if is_rank_zero():  # here, before the other ranks start, so that every rank sees what is left
            for learner, seed in parts:
                _claim_learner(run, learner, seed, config.tasks, force)
        if not force:  # before any training: an old checkpoint found after an hour of training would waste it
            for learner, seed in parts:
                for k, task in enumerate(config.tasks):
                    path = run.encoder_checkpoint(learner, seed, k, task)
                    for found in (path, path.with_suffix(".partial") / "last.ckpt"):
                        check_loss_version(found)
        args = (run.path, config, progress, rerun, where, summary, checkpoint_s)
        if where.strategy == "ddp_spawn":
            spawn(where, _train_encoders, *args)
            return run.encode
        return _train_encoders(*args)


def _train_encoders(run, config: EncodeConfig, progress, rerun, where: Devices, summary, checkpoint_s) -> Path:
    # every rank: the CSRL step allocates 372 MB gradients every step; kept, they reuse their pages
    # (benchmarks/csrl_allocator.py); the memory goes back when encoding ends
    with (
        freed_memory_kept(),
        open_recording(rerun if is_rank_zero() else RerunSink("none"), "vcrl-encode") as rec,
    ):
        return _train_learners(run, config, progress, rec, where, summary, checkpoint_s)


def _train_learners(run, config: EncodeConfig, progress, rec, where: Devices, summary, checkpoint_s) -> Path:
    import lightning.pytorch as pl

    if not progress:
        quiet_lightning()

    tasks, epochs = list(config.tasks), config.epochs
    datas = {task: TaskData.load(run, task, config.backbone) for task in unique_tasks(tasks)}
    feature_dim = next(iter(datas.values())).train["features"].shape[1]
    backbones = {task: d.backbone["name"] for task, d in datas.items()}
    if len(set(backbones.values())) > 1:
        raise RunError(f"the datasets hold features of different backbones ({backbones}): pass --backbone to pick one")
    backbone_info = datas[tasks[0]].backbone
    earlier = {task: datas[task].points for task in unique_tasks(tasks[:-1])}
    for name in config.learners:  # an option that does not fit the data (replay's points of a small dataset)
        problem = make_learner(name, config.options_of(name)).data_warning(earlier)
        if problem:
            warnings.warn(problem, stacklevel=2)
    out = RunDir(run).encode
    rows: list[dict] = []
    started = time.perf_counter()
    for name in config.learners:
        for seed in config.seed_list:
            pl.seed_everything(seed, verbose=False)
            learner = SRLLearner(
                feature_dim,
                tasks,
                name,
                seed=seed,
                backbone=backbone_info,  # carries LOSS_VERSION
                probe_steps=config.probe_steps,
                options=config.options_of(name),
            )
            rng = _batch_rng(seed, where)
            offset = (
                0  # training steps of the tasks before this one: probe rows count iterations from the sequence's start
            )
            for k, task in enumerate(tasks):
                path = RunDir(run).encoder_checkpoint(name, seed, k, task)
                rows_path = path.with_suffix(".probe.json")
                partial = path.with_suffix(".partial")  # Lightning's last.ckpt while the task trains
                if path.is_file():
                    learner = load_learner(path)  # this task is done: not trained again
                    learner.start_task(k)
                    rows += _probe_rows(rows_path, path) if rows_path.is_file() else []
                    offset += checkpoint_header(path)["global_step"]
                    continue
                learner.set_normalisation(k, datas[task].stats)
                learner.start_task(k)
                phase_rows: list[dict] = []
                rehearsal = rehearsal_sources(learner.method, k, learner.labels, datas, seed)
                loader = _EpochLoader(datas[task], rng, where.count, rehearsal)
                steps_per_epoch = len(loader)
                every = max(1, steps_per_epoch * epochs // PROBE_EVALS_PER_TASK)
                last = partial / "last.ckpt"
                trainer = pl.Trainer(
                    max_epochs=epochs,
                    **where.trainer_options(),
                    log_every_n_steps=min(50, steps_per_epoch),
                    logger=pl.loggers.CSVLogger(out / f"{name}-seed{seed}", name="logs"),
                    enable_progress_bar=progress,
                    enable_model_summary=False,
                    callbacks=[
                        _probe_callback(datas, phase_rows, name, seed, every, rec, offset),
                        _spaced_checkpoint(partial, checkpoint_s),
                    ],
                )
                fit(
                    trainer,
                    learner,
                    train_dataloaders=loader,
                    ckpt_path=last if last.is_file() else None,
                    weights_only=True,
                )
                # the task's end: EWC's Fisher (of the task's batches), SI's importance, the anchor weights
                wanted = learner.method.wants_batches
                learner.consolidate(fisher_batches(datas[task], seed, k, steps_per_epoch) if wanted else None)
                save_weights(trainer, path)
                if trainer.is_global_zero:
                    write_json(rows_path, phase_rows)
                    shutil.rmtree(partial, ignore_errors=True)
                rows += phase_rows
                offset += trainer.global_step
            refit = RunDir(run).refit_errors(name, seed)
            if is_rank_zero() and not refit.is_file():  # the final encoder, read by probes fitted anew
                write_json(refit, refit_probe_errors(learner, datas, epochs, config.probe_steps))
    if not summary or not is_rank_zero():
        return out
    labels = sequence_labels(tasks)
    summarised = list(config.learners)
    for other in learner_names():  # learners trained here before, over the same sequence and seeds, stay in the summary
        found = [_finished_rows(RunDir(run), other, seed, tasks) for seed in config.seed_list]
        if other not in summarised and all(f is not None for f in found):
            summarised.append(other)
            rows += [row for f in found for row in f]
    reference = {label: error_columns(mean_state_error(datas[label_task(label)])) for label in labels}
    _write_probe_outputs(out, rows, labels, reference)
    final = {
        name: RunDir(run).encoder_checkpoint(name, config.seed_list[0], len(tasks) - 1, tasks[-1])
        for name in summarised
    }
    write_json(
        out / "manifest.json",
        {
            "stage": "encode",
            "config": asdict(replace(config, learners=summarised)),
            "kept": {
                name: kept(final[name], name, [datas[label_task(t)] for t in labels], config) for name in summarised
            },
            "accelerator": where.accelerator,
            "trained_on": sorted(
                {r["device"] for r in rows if "device" in r}
            ),  # torch device types that trained the learners
            "loss_version": LOSS_VERSION,
            "feature_dim": feature_dim,
            "backbone": backbone_info,
            "versions": package_versions(),
            "source": source_commit(),
            "devices": where.count,
            "batch_size": BATCH_SIZE * where.count,
            "probe_points": {t: len(d.val_indices) for t, d in datas.items()},
            "probe_reference": reference,
            "train_seconds": time.perf_counter() - started,
        },
    )
    return out


def _finished_rows(run: RunDir, learner: str, seed: int, tasks: list[str]) -> list[dict] | None:
    """The probe rows of a learner that finished every task of ``tasks`` with this vcrl's SRL maths; else None."""
    rows = []
    for k, task in enumerate(tasks):
        path = run.encoder_checkpoint(learner, seed, k, task)
        probe = path.with_suffix(".probe.json")
        if not (path.is_file() and probe.is_file()):
            return None
        try:
            version = checkpoint_header(path)["hyper_parameters"].get("loss_version", 1)
        except Exception as err:  # torch raises many kinds for a truncated or foreign file
            again = f"vcrl encode --run {run.path} --learner {learner} --tasks {','.join(tasks)}"
            raise RunError(
                f"{path} is not a readable SRL checkpoint ({type(err).__name__}): delete it and {probe.name}, then "
                f"train that task again with `{again}`"
            ) from None
        if version != LOSS_VERSION:
            return None
        rows += _probe_rows(probe, path)
    return rows


def _probe_rows(probe: Path, checkpoint: Path) -> list[dict]:
    """The probe errors kept beside a task's finished checkpoint."""
    remedy = f"delete it and {checkpoint.name} beside it, then run the same command to train that task again"
    return read_json(probe, remedy)


ENCODING_PREFIXES = ("encoders.", "encoder.", "hnet.")  # what encodes: the encoders or the hypernetwork
PROTECTION_KEYS = ("anchor", "importance")  # EWC's and SI's state kept between tasks


def kept(checkpoint: Path, learner: str, positions: list[TaskData], config: EncodeConfig) -> dict:
    """What a learner keeps after the sequence to go on learning: the weights that encode, what protects the
    earlier tasks (EWC's Fisher and anchor, SI's importance and anchor, CSRL's stored hypernetwork outputs)
    and the stored training points (replay's coresets, multitask's every point), with their bytes (float32
    weights; a point's bytes as the datasets hold it in memory). ``positions``: each position's data."""
    state = torch.load(checkpoint, map_location="cpu", mmap=True, weights_only=True)
    weights = sum(v.numel() for key, v in state["state_dict"].items() if key.startswith(ENCODING_PREFIXES))
    protection = sum(v.numel() for key, v in state["state_dict"].items() if key in PROTECTION_KEYS)
    protection += sum(v.numel() for v in (state.get("csrl_targets") or {}).values())
    stored = make_learner(learner, config.options_of(learner)).stored_points(positions)
    point_bytes = sum(v[0].numel() * v.element_size() for v in positions[0].train.values())
    return {
        "parameters": int(weights),
        "protection": int(protection),
        "stored_points": int(stored),
        "bytes": int(4 * (weights + protection) + stored * point_bytes),
    }


def _claim_learner(run: RunDir, learner: str, seed: int, tasks: list[str], force: bool) -> None:
    """A learner's checkpoints continue only over the same task sequence (``force``: the learner starts anew)."""

    def sequence(directory: Path) -> dict | None:
        found = {int(p.stem.split("-", 2)[1]): p.stem.split("-", 2)[2] for p in directory.glob("task-*-*.ckpt")}
        return {"tasks": [found[k] for k in sorted(found)], "positions": sorted(found)} if directory.is_dir() else None

    def problem(found: dict) -> str | None:
        if all(k < len(tasks) and tasks[k] == t for k, t in zip(found["positions"], found["tasks"])):
            return None
        return f"holds a learner of the task sequence {' -> '.join(found['tasks'])}, not {' -> '.join(tasks)}"

    redo = "pass the same --tasks, or --force to train it anew"
    run.claim(run.learner(learner, seed), "learner", problem, None, force, sequence, "vcrl encode", redo)


def load_encoder(path: str | Path):
    """``encode(features (B, D), prev_action (B, 3), task) -> (B, 128)`` numpy, from a checkpoint."""
    learner = load_learner(path)

    def encode(features, prev_action, task):
        with torch.no_grad():
            return learner.encode(
                torch.as_tensor(features, dtype=torch.float32), torch.as_tensor(prev_action, dtype=torch.float32), task
            ).numpy()

    encode.learner = learner
    return encode


def mean_state_error(data: TaskData) -> np.ndarray:
    """The probe's reference: (32,) per-entry absolute error, in the normalised state's units like
    ``probe_errors``, on the validation sample of always predicting the training mean state."""
    return (data.val["state"] - data.train["state"].mean(0)).abs().mean(0).numpy()


PROBE_KEYS = ("learner", "seed", "training_task", "phase_step", "iteration", "order", "eval_task", "device")


def _write_probe_outputs(out: Path, rows: list[dict], tasks: list[str], reference: dict[str, dict]) -> None:
    if not rows:
        return
    columns = list(PROBE_KEYS) + list(error_columns(np.zeros(len(ENTRY_NAMES))))  # rows read back from JSON come sorted
    write_csv(out / PROBE_ERRORS, [{c: row.get(c, "") for c in columns} for row in rows])
    from vcrl.plots import forgetting_curves

    forgetting_curves(rows, tasks, out / "forgetting.png", reference)


# --- the stage -------------------------------------------------------------------------------------------------
class EncodeStage:
    """``encode``: the SRL oracle, forgetting model and CSRL (or the learners a config names) over the task
    sequence, with their probe curves."""

    name = "encode"

    def config(self, scale: Scale, device: str) -> EncodeConfig:
        return config_for_scale(scale, device)

    def status(self, run: RunDir, config: EncodeConfig) -> str:
        done = [
            run.encoder_checkpoint(learner, seed, k, task).is_file()
            for learner in config.learners
            for seed in config.seed_list
            for k, task in enumerate(config.tasks)
        ]
        if all(done) and (run.encode / MANIFEST).is_file():
            return FINISHED
        return PARTIAL if any(done) else NEW

    def run(self, run: RunDir, config: EncodeConfig, ctx: StageContext) -> None:
        train_encoders(run.path, config, progress=ctx.fit_progress)
        for row in forgetting_summary(run.path):
            ctx.echo(
                f"  {row['learner']}: {row['task']}'s probe error {row['after_own']:.3f} at the end of its phase, "
                f"{row['after_sequence']:.3f} after {row['last_task']}"
            )

    def estimate(self, config: EncodeConfig, scale: Scale, gpu: bool) -> Estimate:
        """Every learner's every step (the scale's training points per task): CSRL's at its full-size step, the
        one-encoder learners' and the oracle's at a plain encoder step, replay's at two batches, multitask's at
        one batch per task so far."""
        where = "gpu" if gpu else "cpu"
        csrl, plain = CSRL_STEP_S[where], ENCODER_STEP_S[where]
        batches = scale.record_points * 0.8 / BATCH_SIZE  # training points: the validation split is a fifth
        k = len(config.tasks)
        # one step of each learner, on average over the positions
        step = sum(make_learner(name, config.options_of(name)).step_cost(plain, csrl, k) for name in config.learners)
        seconds = step * len(config.seed_list) * k * config.epochs * batches
        return Estimate(seconds, basis=f"{csrl} s a full-size CSRL step, {plain} s another learner's")


STAGE = EncodeStage()
