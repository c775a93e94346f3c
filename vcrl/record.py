"""Record the SRL dataset of one task: ``vcrl record`` calls ``record``; ``vcrl features`` calls ``recompute_features``.

The study's protocol (thesis 4.2.2): a numeric PPO agent (or uniform random actions where
none exists) samples stochastic actions "only for a randomly selected half of the
simulations"; the other half gets "the same set of actions randomly assigned". Here:

- each batch-episode first splits its instances into a training and a validation group
  (``--val-fraction``; at least two instances in each), and the pairing happens inside each
  group, so a point's same-action partner is always on its side of the split;
- each group's acting half is drawn at random at the start of every batch-episode and samples
  its own actions throughout; the other half applies a fresh random permutation of those
  actions at every step, so each sampled action is applied by exactly two instances at
  different states (``same_action_sources``). Drawn per episode, not per step, so that the
  dataset holds whole episodes of the policy solving the task (the thesis's "meaningful
  states") beside episodes that follow other instances' actions (its "random states": the
  scheme "thoroughly explores the state space"). With an odd group size the instance left over
  applies the action of a random acting instance (that action then has two partners).

Each shard is one batch-episode, recorded from its own seed, so a resumed recording gives
exactly the points of an uninterrupted one.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from vcrl.checkpoints import (
    RunError,
    clear_partials,
    package_versions,
    read_json,
    read_manifest_if_any,
    source_commit,
    write_json,
)
from vcrl.dataset import (
    PAIRING,
    SCHEMA,
    SCHEMA_VERSION,
    Dataset,
    DatasetError,
    has_current_pairing,
    pairing_of,
    shard_path,
    write_features,
    write_shard,
)
from vcrl.envs.robot import EPISODE_STEPS, STATE_DIM
from vcrl.envs.task import check_tasks, stale_task, task_version
from vcrl.envs.vec import ACTION_DIM, IiwaBatch
from vcrl.names import unique_tasks
from vcrl.rerun_io import RerunSink, open_recording
from vcrl.run_dir import MANIFEST, RunDir
from vcrl.scales import IMAGE_FRAMES_PER_S_CPU, IMAGE_FRAMES_PER_S_GPU, Scale
from vcrl.stages import Estimate, StageContext, combined_status, part_status

VAL_FRACTION = 0.2  # thesis: ~200k training and ~50k validation points per task
POINTS = 250_000
NUM_ENVS = 100
KEEP_IMAGES_UP_TO_POINTS = 50_000  # images cost ~15 kB a frame compressed: kept by default below this
RERUN_EVERY_STEPS = 5
MIN_GROUP = 2  # instances a split needs: one samples an action, one applies it at another state


def acting_halves(groups: list[np.ndarray], rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per group (an array of instance indices), a random half that acts on its own samples and the others, which
    apply the acting half's actions: ``(acting, applying)``, drawn once per batch-episode."""
    halves = []
    for group in groups:
        order = rng.permutation(np.asarray(group))
        halves.append((order[: len(order) // 2], order[len(order) // 2 :]))
    return halves


def same_action_sources(halves: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator) -> np.ndarray:
    """(E,) the instance whose sampled action each instance applies at one step, for the ``acting_halves`` of E
    instances: an acting instance its own, the others a fresh random permutation of the acting half's actions;
    with an odd group size, the one left over a random acting instance's."""
    source = np.empty(sum(len(a) + len(b) for a, b in halves), np.int64)
    for acting, applying in halves:
        source[acting] = acting
        source[applying[: len(acting)]] = rng.permutation(acting)
        if len(applying) > len(acting):
            source[applying[-1]] = acting[rng.integers(0, len(acting))]
    return source


def validation_instances(num_envs: int, val_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(E,) bool: the instances of one batch-episode that belong to the validation split. ``val_fraction``
    of them, rounded, but at least two in each non-empty split so that every point has a partner."""
    count = int(round(val_fraction * num_envs))
    if val_fraction > 0:
        count = min(max(count, MIN_GROUP), num_envs - MIN_GROUP)
    validation = np.zeros(num_envs, bool)
    validation[rng.permutation(num_envs)[:count]] = True
    return validation


@dataclass
class RecordConfig:
    """Everything that decides a recording; stored in its manifest."""

    task: str
    policy: str = "random"  # "random" or the path of a numeric PPO snapshot
    points: int = POINTS
    num_envs: int = NUM_ENVS
    val_fraction: float = VAL_FRACTION
    seed: int = 0
    backbone: str = "efficientnet-lite0"
    backbone_weights: str | None = None
    untrained_backbone: bool = False
    backbone_runtime: str = "auto"  # models/backbone.RUNTIMES; the manifest's backbone entry says which ran
    keep_images: bool | None = None  # None: kept up to KEEP_IMAGES_UP_TO_POINTS
    device: str = "cpu"

    @property
    def points_per_shard(self) -> int:
        return self.num_envs * (EPISODE_STEPS - 1)

    @property
    def num_shards(self) -> int:
        return math.ceil(self.points / self.points_per_shard)

    def validate(self) -> None:
        check_tasks([self.task], "--task")
        if not 0.0 <= self.val_fraction < 1.0:
            raise RunError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        need = 2 * MIN_GROUP if self.val_fraction > 0 else MIN_GROUP
        if self.num_envs < need:
            raise RunError(
                f"--num-envs must be at least {need}, got {self.num_envs}: each split needs {MIN_GROUP} instances "
                "(one samples an action, one applies it at another state)"
                + ("; pass --val-fraction 0 to record training points only" if self.val_fraction > 0 else "")
            )
        if self.points < 1:
            raise RunError(f"--points must be positive, got {self.points}")
        if self.keep_images is None:
            self.keep_images = self.points <= KEEP_IMAGES_UP_TO_POINTS

    def same_recording_as(self, other: dict) -> bool:
        mine = asdict(self)
        return all(
            mine[k] == other.get(k)
            for k in ("task", "policy", "num_envs", "val_fraction", "seed", "backbone", "keep_images")
        )


def _policy(config: RecordConfig):
    """A function (numeric states (E, 32), generator) -> sampled actions (E, 3)."""
    if config.policy == "random":
        return lambda states, rng: rng.uniform(-1.0, 1.0, (len(states), ACTION_DIM))
    from vcrl.agents import load_snapshot

    model = load_snapshot(config.policy, device="cpu")
    if tuple(model.observation_space.shape) != (STATE_DIM,):
        raise RunError(
            f"{config.policy} is not a numeric agent (it observes {model.observation_space.shape}); "
            "record with a numeric PPO snapshot or --policy random"
        )
    agent_manifest = Path(config.policy).parent.parent / MANIFEST
    if agent_manifest.is_file():
        trained_on = read_json(agent_manifest, "record with another --policy")["config"]["task"]
        if trained_on != config.task:
            raise RunError(
                f"{config.policy} was trained on {trained_on}, not {config.task}: pick a {config.task} agent"
            )
    return lambda states, rng: model.predict(states, deterministic=False)[0]


def config_for_scale(scale: Scale, task: str, policy: str | Path, device: str = "cpu") -> RecordConfig:
    """The ``RecordConfig`` of a scale's dataset of ``task``, sampled from the snapshot ``policy``
    (``device`` already resolved to cpu or cuda)."""
    return RecordConfig(
        task=task, policy=str(policy), points=scale.record_points, num_envs=scale.record_envs, device=device
    )


def record(
    run: str | Path,
    config: RecordConfig,
    resume: bool | None = False,
    force: bool = False,
    rerun: RerunSink = RerunSink("none"),
    progress: bool = True,
) -> Path:
    """Record ``config.points`` points (rounded up to whole batch-episodes) into RUN/data/TASK.

    ``resume``: False records a new dataset (one that is there is refused unless ``force``, which records it
    anew); True continues one (more points may be asked for); None does whichever fits and leaves a finished
    dataset as it is: what ``vcrl run`` and sweeps do."""

    config.validate()
    run = RunDir(run)
    directory = run.data(config.task)
    manifest_path = directory / MANIFEST
    with run.hold(directory):
        manifest = None if force else _claim(run, directory, config, resume, force=False)
        if manifest is not None and manifest.get("status") == "finished" and resume is None:
            return directory
        act = _policy(config)
        backbone = recording_backbone(config)
        if force:  # only now: a policy or backbone that cannot be used deletes nothing
            manifest = _claim(run, directory, config, resume, force=True)
        if manifest is not None:
            clear_partials(directory)  # a killed recording's half-written shard
        else:
            directory.mkdir(parents=True, exist_ok=True)
            manifest = {
                "stage": "record",
                "task": config.task,
                **({"task_version": task_version(config.task)} if task_version(config.task) != 1 else {}),
                "config": asdict(config),
                "schema_version": SCHEMA_VERSION,
                "schema": SCHEMA,
                "pairing": PAIRING,
                "num_envs": config.num_envs,
                "frames_per_episode": EPISODE_STEPS + 1,
                "backbone": backbone.describe(),
                "feature_sets": {config.backbone: backbone.describe()},
                "versions": package_versions(),
                "source": source_commit(),
                "shards": [],
                "status": "recording",
            }
            write_json(manifest_path, manifest)
        return _record_shards(directory, manifest, config, act, backbone, rerun, progress)


def recording_backbone(config: RecordConfig):
    """The backbone that encodes the frames of ``config``'s dataset."""
    from vcrl.models.backbone import Backbone

    return Backbone(
        config.backbone,
        config.backbone_weights,
        config.device,
        allow_untrained=config.untrained_backbone,
        runtime=config.backbone_runtime,
    )


def _claim(run: RunDir, directory: Path, config: RecordConfig, resume: bool | None, force: bool) -> dict | None:
    def problem(manifest: dict) -> str | None:
        if not has_current_pairing(manifest):
            return f"was recorded with an older same-action pairing ({pairing_of(manifest)})"
        if manifest.get("task") != config.task:
            return f"holds a {manifest.get('task')} dataset, not {config.task}"
        stale = stale_task(config.task, manifest.get("task_version"))
        if stale:
            return stale
        if not config.same_recording_as(manifest.get("config", {})):
            return f"was recorded with another configuration ({manifest.get('config')})"
        return None

    return run.claim(
        directory, "dataset", problem, resume, force, made_by="vcrl record", redo="record it again with --force"
    )


def _record_shards(directory: Path, manifest: dict, config: RecordConfig, act, backbone, rerun, progress) -> Path:
    from tqdm import tqdm

    manifest_path = directory / MANIFEST
    manifest["config"]["points"] = config.points  # more points may be asked for on resume
    todo = [k for k in range(config.num_shards) if k not in manifest["shards"]]
    bar = tqdm(
        total=config.num_shards * config.points_per_shard,
        initial=(config.num_shards - len(todo)) * config.points_per_shard,
        unit="point",
        desc=f"record {config.task}",
        disable=not progress,
        mininterval=2.0,
    )
    started = time.perf_counter()
    with open_recording(rerun, "vcrl-record") as rec:
        for shard in todo:
            steps, images, features = _record_shard(config, shard, act, backbone, rec, bar)
            write_features(directory, shard, config.backbone, features)
            write_shard(directory, shard, steps, images if config.keep_images else None)
            manifest["shards"] = sorted(manifest["shards"] + [shard])
            manifest["record_seconds"] = manifest.get("record_seconds", 0.0) + (time.perf_counter() - started)
            started = time.perf_counter()
            write_json(manifest_path, manifest)  # the shard counts only once its files are in place
    bar.close()
    manifest["status"] = "finished"
    write_json(manifest_path, manifest)
    return directory


def _record_shard(config: RecordConfig, shard: int, act, backbone, rec, bar):
    """Run one batch-episode; returns (step arrays, uint8 images, features)."""
    e, t_max = config.num_envs, EPISODE_STEPS
    shard_seed = config.seed * 100_003 + shard
    rng = np.random.default_rng(shard_seed)
    torch.manual_seed(shard_seed)  # the PPO agent samples with torch's generator
    batch = IiwaBatch(config.task, e, "image", seed=shard_seed)
    frames, info = batch.reset()
    images = np.empty((e, t_max + 1) + frames.shape[1:], np.uint8) if config.keep_images else None
    features = np.empty((e, t_max + 1, backbone.feature_dim), np.float32)
    actions = np.empty((e, t_max, ACTION_DIM), np.float32)
    source = np.empty((e, t_max), np.int16)
    rewards = np.zeros((e, t_max + 1), np.float32)
    states = np.empty((e, t_max + 1, STATE_DIM), np.float32)
    distance = np.empty((e, t_max + 1), np.float32)

    pending: list[tuple[int, np.ndarray]] = []  # frames wait for a full backbone batch

    def encode_pending():
        if pending:
            features[:, [t for t, _ in pending]] = (
                backbone(np.concatenate([f for _, f in pending])).reshape(len(pending), e, -1).transpose(1, 0, 2)
            )
            pending.clear()

    def keep(t, frames, info):
        pending.append((t, frames))
        if len(pending) * e >= backbone.batch_size:
            encode_pending()
        if images is not None:
            images[:, t] = frames
        states[:, t], distance[:, t] = info["state"], info["distance_m"]

    validation = validation_instances(e, config.val_fraction, rng)
    halves = acting_halves([g for g in (np.flatnonzero(~validation), np.flatnonzero(validation)) if len(g)], rng)
    keep(0, frames, info)
    for t in range(t_max):
        sampled = np.asarray(act(info["state"], rng), dtype=np.float64)
        source[:, t] = same_action_sources(halves, rng)
        actions[:, t] = np.clip(sampled[source[:, t]], -1.0, 1.0)
        frames, reward, _, info = batch.step(actions[:, t])
        rewards[:, t + 1] = reward
        keep(t + 1, frames, info)
        if rec is not None and t % RERUN_EVERY_STEPS == 0:
            _log(rec, config.task, shard * t_max + t, frames[0], actions[0, t], reward[0])
        bar.update(e if t < t_max - 1 else 0)
    encode_pending()
    batch.close()
    steps = {
        "actions": actions,
        "action_source": source,
        "rewards": rewards,
        "states": states,
        "distance_m": distance,
        "validation": validation,
    }
    return steps, images, features


def _log(rec, task, step, frame, action, reward):
    import rerun as rr

    rec.set_time("step", sequence=step)
    rec.log(f"record/{task}/camera", rr.Image(frame))
    rec.log(f"record/{task}/action", rr.Scalars(np.asarray(action, dtype=np.float64)))
    rec.log(f"record/{task}/reward", rr.Scalars(float(reward)))


def recompute_features(
    run: str | Path,
    task: str,
    backbone_name: str,
    weights: str | None = None,
    untrained: bool = False,
    device: str = "cpu",
    progress: bool = True,
    runtime: str = "auto",
) -> Path:
    """Compute another backbone's features from a dataset's kept images, beside the feature sets it has."""
    import h5py
    from tqdm import tqdm

    from vcrl.dataset import _open, feature_path
    from vcrl.models.backbone import Backbone

    dataset = Dataset(run, task)
    if not dataset.manifest["config"].get("keep_images"):
        raise DatasetError(f"{dataset.directory} was recorded without images: record it again with --keep-images")
    backbone = Backbone(backbone_name, weights, device, allow_untrained=untrained, runtime=runtime)
    for shard in tqdm(dataset.shards, desc=f"features {backbone_name}", disable=not progress, unit="shard"):
        if feature_path(dataset.directory, shard, backbone_name).is_file():
            continue  # resumable: finished shards are kept
        with _open(shard_path(dataset.directory, shard)) as f:
            frames: h5py.Dataset = f["images"]
            features = np.stack([backbone(frames[env]) for env in range(frames.shape[0])])
        write_features(dataset.directory, shard, backbone_name, features)
    dataset.manifest["feature_sets"][backbone_name] = backbone.describe()
    write_json(dataset.directory / MANIFEST, dataset.manifest)
    return dataset.directory


# --- the stage -------------------------------------------------------------------------------------------------
POLICY_SEED = 0  # the numeric agent whose final snapshot samples a task's dataset


class RecordStage:
    """``record``: the SRL dataset of every task, sampled from the task's numeric agent of seed 0."""

    name = "record"

    def config(self, scale: Scale, device: str) -> tuple[RecordConfig, ...]:
        """One dataset per task; each config's policy is set when the stage runs (its agent's last snapshot)."""
        return tuple(config_for_scale(scale, task, "", device) for task in unique_tasks(scale.tasks))

    def status(self, run: RunDir, config: tuple[RecordConfig, ...]) -> str:
        return combined_status(part_status(read_manifest_if_any(run.data(c.task))) for c in config)

    def run(self, run: RunDir, config: tuple[RecordConfig, ...], ctx: StageContext) -> None:
        for recording in config:
            record_task(run, recording, ctx.progress)

    def estimate(self, config: tuple[RecordConfig, ...], scale: Scale, gpu: bool) -> Estimate:
        frames = IMAGE_FRAMES_PER_S_GPU if gpu else IMAGE_FRAMES_PER_S_CPU
        points = sum(c.num_shards * c.points_per_shard for c in config)
        return Estimate(points / frames, basis=f"{frames} frames/s rendered and encoded")


def record_task(run: RunDir, config: RecordConfig, progress: bool = False) -> Path:
    """The dataset of ``config.task``, sampled from the task's numeric agent of seed 0: recorded, continued, or
    left as it is when finished (how ``vcrl run`` and sweeps record)."""
    policy = run.final_snapshot(config.task, "numeric", POLICY_SEED)
    return record(run.path, replace(config, policy=str(policy)), resume=None, progress=progress)


STAGE = RecordStage()
