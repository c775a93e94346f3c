"""The whole study in one run directory: ``vcrl run`` calls ``run_pipeline``.

Stages, in order (each reads its inputs from the run directory and writes its outputs there):

1. ``ppo-numeric`` — numeric PPO agents per task and seed (they also record the datasets);
2. ``record``      — the SRL dataset of every task, sampled from the task's numeric agent;
3. ``encode``      — SRL oracle, forgetting model and CSRL hypernetwork over the task sequence;
4. ``ppo-vision``  — PPO agents on backbone features, SRL and CSRL latents;
5. ``hyperfit``    — per input type and hypernetwork seed, the hypernetwork that regenerates every task's agent;
6. ``eval``        — every agent and regenerated agent, the comparison tables and figures;
7. ``rerun``       — one Rerun recording of the run, with a blueprint;
8. ``report``      — report.md and report.html.

``RUN/pipeline.json`` records the scale, its numbers, the vcrl version and each finished stage
with its duration. A finished stage is skipped; an interrupted one continues from what its own
resume logic kept (snapshots, shards, per-task checkpoints, the evaluation cache). Every number
of a scale is in ``SCALES`` below and printed into the report.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from vcrl.checkpoints import (
    PIPELINE_MANIFEST,
    RECORDING,
    STAGES,
    RunError,
    claim_directory,
    jsonable,
    package_versions,
    read_manifest_if_any,
    write_json,
)
from vcrl.envs.task import STUDY_TASKS, check_tasks
from vcrl.names import unique_tasks
from vcrl.parallel import quiet_lightning
from vcrl.rerun_io import RerunSink


@dataclass(frozen=True)
class Scale:
    """Every number of one scale of the study (thesis values in the ``paper`` scale)."""

    name: str
    description: str
    tasks: tuple[str, ...] = STUDY_TASKS
    seeds: int = 5  # PPO seeds per task for numeric agents
    vision_seeds: int = 5  # PPO seeds per task for each image-based input
    numeric_steps: int = 1_000_000
    numeric_envs: int = 100
    numeric_snapshot_every: int = 100_000
    record_points: int = 250_000  # per task (train + validation)
    record_envs: int = 100
    encode_epochs: int = 50
    encode_seeds: int = 5
    probe_steps: int = 1  # ground-truth probe updates per SRL batch (EncodeConfig)
    vision_obs: tuple[str, ...] = ("features", "srl", "csrl")
    vision_steps: int = 1_000_000
    vision_envs: int = 100
    vision_snapshot_every: int = 100_000
    hyperfit_obs: tuple[str, ...] = ("numeric", "features", "srl", "csrl")
    hyperfit_epochs: int | None = None  # per task; None: the hyperfit stage's default
    hyperfit_seeds: int = 5  # hypernetwork seeds per input type (thesis Figure 5.3: "over 5 training seeds")
    eval_episodes: int = 100
    vision_eval_episodes: int = 100
    vision_eval_final_only: bool = False  # image-based agents: score only the final snapshot


SCALES = {
    "smoke": Scale(
        "smoke",
        "every stage on a few hundred points, in minutes on 2 cores: a check that the pipeline runs end to end; "
        "none of its numbers is a result (the demo scale shows the study's numeric and SRL effects, "
        "configs/cpu_vision.yaml its image-based agents)",
        seeds=1,
        vision_seeds=1,
        numeric_steps=1_000,
        numeric_envs=4,
        numeric_snapshot_every=1_000,
        record_points=1,
        record_envs=4,
        encode_epochs=1,
        encode_seeds=1,
        vision_obs=("csrl",),
        vision_steps=500,
        vision_envs=2,
        vision_snapshot_every=500,
        hyperfit_obs=("csrl",),
        hyperfit_epochs=2,
        hyperfit_seeds=1,
        eval_episodes=2,
        vision_eval_episodes=1,
    ),
    "demo": Scale(
        "demo",
        "the README's main job, under 20 minutes on 2 cores: it shows numeric PPO learning both tasks, SRL latents "
        "that read the arm's state, CSRL keeping reaching where the forgetting model loses it, and one hypernetwork "
        "regenerating the numeric agents; its image-based agents get one PPO update each, so their rows check "
        "that the image path runs and are not a result (the image-based agents' result: configs/cpu_vision.yaml, "
        "docs/cpu-vision.md)",
        # numeric PPO: 10 instances give 180 PPO updates in 450k steps (100 instances, 18), the two agents side by
        # side, one core each (measured on 2 AMD EPYC cores, 2026-12: 350k steps leave pushing at success 0.00,
        # 300k reaching at 0.74); hyperfit: 8 epochs fit the numeric agents within 5 % (4 epochs: +7-8 %); image
        # agents: one PPO update of 4 instances each, which shows the stage run but not agents better than random
        # (docs/demo.md: what that would cost); the dataset: one batch-episode of 16 instances (13 for training,
        # 3 for validation), where 8 (6 and 2) left the probes' errors to which two episodes were validation
        seeds=1,
        vision_seeds=1,
        numeric_steps=450_000,
        numeric_envs=10,
        numeric_snapshot_every=90_000,
        record_points=3_984,
        record_envs=16,
        encode_epochs=5,
        encode_seeds=1,
        probe_steps=30,
        vision_obs=("features", "srl", "csrl"),
        vision_steps=1_000,
        vision_envs=4,
        vision_snapshot_every=1_000,
        hyperfit_obs=("numeric",),
        hyperfit_epochs=8,
        hyperfit_seeds=1,
        eval_episodes=50,
        vision_eval_episodes=2,
        vision_eval_final_only=True,
    ),
    "paper": Scale(
        "paper",
        "the study's full setting (thesis chapter 4): 5 seeds, 1M steps per agent, 250k points per task, every "
        "result of thesis chapter 5 at its own scale; meant for a GPU machine",
    ),
}

# measured on 2 CPU cores, 2026-12 (benchmarks/, docs/speed.md): used only for the paper scale's cost estimate
NUMERIC_STEPS_PER_S_CPU = 3_100
IMAGE_FRAMES_PER_S_CPU = (
    130  # vision env at 100 instances: 128-148 steps/s (benchmarks/vision_env_throughput.py); record 110
)
IMAGE_FRAMES_PER_S_GPU = 1_500  # assumption for one modern GPU (rendering + fp16 backbone); not measured here
CSRL_STEP_S = {
    "cpu": 1.0,
    "gpu": 0.05,
}  # full-size CSRL step with look-ahead (benchmarks/srl_throughput.py: 0.97-1.03 s; GPU assumed)
HYPERFIT_STEP_S = {"cpu": 0.45, "gpu": 0.02}  # features-size agent hypernetwork step (README; GPU assumed)


def estimated_cost(scale: Scale, gpu: bool) -> dict[str, float]:
    """Rough hours per stage of ``scale`` (numeric PPO on the CPU either way)."""
    frames = IMAGE_FRAMES_PER_S_GPU if gpu else IMAGE_FRAMES_PER_S_CPU
    n_tasks = len(unique_tasks(scale.tasks))  # agents and datasets: one per task
    positions = len(scale.tasks)  # SRL and hypernetwork fits: one per position of the sequence
    numeric = n_tasks * scale.seeds * scale.numeric_steps / NUMERIC_STEPS_PER_S_CPU
    record = n_tasks * scale.record_points / frames
    vision = n_tasks * scale.vision_seeds * len(scale.vision_obs) * scale.vision_steps / frames
    snapshots = scale.vision_steps // scale.vision_snapshot_every + 1
    evaluation = (
        n_tasks * scale.vision_seeds * len(scale.vision_obs) * snapshots * scale.vision_eval_episodes * 250 / frames
    )
    kind = "gpu" if gpu else "cpu"
    train_points = scale.record_points * 0.8
    encode = positions * scale.encode_seeds * scale.encode_epochs * (train_points / 256) * CSRL_STEP_S[kind]
    hyperfit = (
        len(scale.hyperfit_obs)
        * scale.hyperfit_seeds
        * positions
        * (scale.hyperfit_epochs or 20)
        * 25
        * HYPERFIT_STEP_S[kind]
    )
    return {
        "ppo-numeric": numeric / 3600,
        "record": record / 3600,
        "encode": encode / 3600,
        "ppo-vision": vision / 3600,
        "hyperfit": hyperfit / 3600,
        "eval": evaluation / 3600,
    }


# --- the stages ---------------------------------------------------------------------------
# Each stage module derives its own config from a scale (``config_for_scale``): vcrl run's stages here and
# vcrl sweep's jobs (sweep._run_kind) both go through these functions, so the two cannot drift.
def train_agent(
    run: Path, scale: Scale, task: str, obs: str, seed: int, device: str, progress: bool, bar_position: int = 0
) -> dict:
    """One PPO agent of ``scale``, trained, resumed from its last snapshot, or skipped when finished.

    Returns what was done: ``{"resumed_from": steps or None, "skipped": bool}``.
    """
    from vcrl.checkpoints import agent_dir, snapshots
    from vcrl.ppo import config_for_scale, train_ppo

    config = config_for_scale(scale, task, obs, seed, device)
    directory = agent_dir(run, task, obs, seed)
    manifest = read_manifest_if_any(directory)
    if manifest is not None and manifest["status"] == "finished" and config.same_run_as(manifest["config"]):
        return {"resumed_from": None, "skipped": True}
    taken = snapshots(directory) if manifest is not None else []
    # killed between its manifest and its first snapshot: nothing to resume, start over
    force = manifest is not None and not taken
    train_ppo(run, config, resume=bool(taken), force=force, progress=progress, bar_position=bar_position)
    return {"resumed_from": taken[-1][0] if taken else None, "skipped": False}


def _ppo_agents(run: Path, scale: Scale, obs_list, device, progress, seeds: int) -> None:
    for obs in obs_list:
        for task in unique_tasks(scale.tasks):
            for seed in range(seeds):
                train_agent(run, scale, task, obs, seed, device, progress)


def _numeric_agents_side_by_side(run: Path, scale: Scale, device: str, progress: bool) -> None:
    """Numeric agents on the CPU step and update on one thread each: one spawned process per core trains
    them side by side (the same agents as one after another, in a fraction of the time); elsewhere, in turn."""
    import torch

    from vcrl.processes import side_by_side

    agents = [(task, seed) for task in unique_tasks(scale.tasks) for seed in range(scale.seeds)]
    cores = torch.get_num_threads()
    if device != "cpu" or cores < 2 or len(agents) < 2:
        return _ppo_agents(run, scale, ["numeric"], device, progress, scale.seeds)
    at_once = min(cores, len(agents))
    calls = [
        (run, scale, task, "numeric", seed, device, progress, i % at_once) for i, (task, seed) in enumerate(agents)
    ]
    side_by_side(train_agent, calls, at_once)


@dataclass(frozen=True)
class StageContext:
    """How ``vcrl run`` runs its stages: the torch device, progress bars (one per agent, dataset or
    evaluation), ``verbose`` (also Lightning's banners and the per-epoch bars of the SRL and hypernetwork
    fits), the run's Rerun sink and where stage summaries are printed."""

    device: str = "cpu"
    progress: bool = False
    verbose: bool = False
    rerun: RerunSink | None = None
    echo: Callable[[str], None] = print

    @property
    def fit_progress(self) -> bool:
        return self.progress and self.verbose


def stage_ppo_numeric(run: Path, scale: Scale, ctx: StageContext) -> None:
    _numeric_agents_side_by_side(run, scale, ctx.device, ctx.progress)


def record_task(run: Path, scale: Scale, task: str, device: str, progress: bool) -> None:
    """The SRL dataset of ``task``, sampled from its numeric agent of seed 0 (resumed if interrupted)."""
    from vcrl.checkpoints import agent_dir, data_dir, snapshots
    from vcrl.record import config_for_scale, record

    policy = snapshots(agent_dir(run, task, "numeric", 0))[-1][1]
    config = config_for_scale(scale, task, policy, device)
    manifest = read_manifest_if_any(data_dir(run, task))
    if manifest is not None and manifest["status"] == "finished":
        return
    record(run, config, resume=manifest is not None, progress=progress)


def stage_record(run: Path, scale: Scale, ctx: StageContext) -> None:
    for task in unique_tasks(scale.tasks):
        record_task(run, scale, task, ctx.device, ctx.progress)


def stage_encode(run: Path, scale: Scale, ctx: StageContext) -> None:
    from vcrl.encode import config_for_scale, train_encoders
    from vcrl.report import forgetting_summary

    train_encoders(run, config_for_scale(scale, ctx.device), progress=ctx.fit_progress)
    for row in forgetting_summary(run):
        ctx.echo(
            f"  {row['learner']}: {row['task']}'s probe error {row['after_own']:.3f} at the end of its phase, "
            f"{row['after_sequence']:.3f} after {row['last_task']}"
        )


def stage_ppo_vision(run: Path, scale: Scale, ctx: StageContext) -> None:
    _ppo_agents(run, scale, scale.vision_obs, ctx.device, ctx.progress, scale.vision_seeds)


def evaluate_scale(run: Path, scale: Scale, progress: bool) -> dict:
    """Score every agent and regenerated agent of ``run`` with ``scale``'s episode counts; returns the report."""
    from vcrl.evaluate import config_for_scale, evaluate_run

    return evaluate_run(run, config_for_scale(scale), progress=progress)


def fit_and_regenerate(run: Path, scale: Scale, obs: str, seed: int, device: str, progress: bool) -> Path:
    """The agent hypernetwork of ``obs`` and ``seed`` over ``scale``'s tasks (after an evaluation), and its
    regenerated agents (RUN/hyperfit/OBS-seedS/agents/TASK); returns the fit's directory."""
    from vcrl.hyperfit import config_for_scale, fit_hypernetwork, regenerate

    config = config_for_scale(scale, obs, seed, device)
    directory = fit_hypernetwork(run, config, progress=progress)  # continues a fit interrupted between tasks
    regenerate(run, obs, seed)
    return directory


def stage_hyperfit(run: Path, scale: Scale, ctx: StageContext) -> None:
    from vcrl.hyperfit import fit_summary

    evaluate_scale(run, scale, ctx.progress)  # hyperfit picks the best agent per task by its evaluation
    for obs in scale.hyperfit_obs:
        for seed in range(scale.hyperfit_seeds):  # the same target agents, another hypernetwork initialisation
            directory = fit_and_regenerate(run, scale, obs, seed, ctx.device, ctx.fit_progress)
            ctx.echo("\n".join(f"  {directory.name}: {line}" for line in fit_summary(directory).splitlines()))


def stage_eval(run: Path, scale: Scale, ctx: StageContext) -> None:
    from vcrl.evaluate import final_table

    ctx.echo(final_table(evaluate_scale(run, scale, ctx.progress)))


def stage_rerun(run: Path, scale: Scale, ctx: StageContext) -> None:
    from vcrl.run_recording import write_run_recording

    write_run_recording(run, ctx.rerun)


def stage_report(run: Path, scale: Scale, ctx: StageContext) -> None:
    from vcrl.report import build_report

    build_report(run)


STAGE_FUNCTIONS = {
    "ppo-numeric": stage_ppo_numeric,
    "record": stage_record,
    "encode": stage_encode,
    "ppo-vision": stage_ppo_vision,
    "hyperfit": stage_hyperfit,
    "eval": stage_eval,
    "rerun": stage_rerun,
    "report": stage_report,
}


def default_recording(run: Path) -> RerunSink:
    return RerunSink("save", str(Path(run) / RECORDING))


def run_pipeline(
    run: str | Path,
    scale_name: str,
    device: str = "auto",
    rerun: RerunSink | None = None,
    force: bool = False,
    progress: bool = True,
    echo=print,
    verbose: bool = False,
    tasks: list[str] | None = None,
) -> dict:
    """Run (or continue) every stage of ``scale_name`` in ``run``; returns the pipeline manifest. ``progress``:
    a bar per agent, dataset and evaluation; ``verbose``: also Lightning's banners and per-epoch bars;
    ``tasks``: another task sequence than the scale's (any registered tasks, in order)."""
    import vcrl
    from vcrl.encode import config_for_scale
    from vcrl.ppo import resolve_device

    if scale_name not in SCALES:
        raise RunError(f"unknown --scale {scale_name!r}: choose one of {', '.join(SCALES)}")
    scale = SCALES[scale_name]
    if tasks is not None:
        scale = replace(scale, tasks=tuple(check_tasks(tasks)))
    config_for_scale(scale).validate()  # a sequence no stage can learn is refused before anything trains
    run = Path(run)
    device = resolve_device(device)
    path = run / PIPELINE_MANIFEST
    manifest = claim_directory(
        run, PIPELINE_MANIFEST, lambda m: _mismatch(m, scale, vcrl.__version__), "vcrl run", "--run directory", force
    )
    if manifest is None:
        run.mkdir(parents=True, exist_ok=True)
        manifest = {
            "stage": "pipeline",
            "vcrl_version": vcrl.__version__,
            "scale": scale.name,
            "config": asdict(scale),
            "device": device,
            "versions": package_versions(),
            "stages": {},
        }
        write_json(path, manifest)
    if scale.name == "paper":
        cost = estimated_cost(scale, device == "cuda")
        echo(
            f"paper scale: estimated {sum(cost.values()):.1f} h on this machine ({device}); "
            + ", ".join(f"{k} {v:.1f} h" for k, v in cost.items())
        )
    if not verbose:
        quiet_lightning()
    ctx = StageContext(device, progress, verbose, rerun if rerun is not None else default_recording(run), echo)
    for name in STAGES:
        done = manifest["stages"].get(name, {})
        if done.get("status") == "finished":
            echo(f"[{name}] finished before ({done['seconds']:.0f} s): skipped")
            continue
        echo(f"[{name}] ...")
        started = time.perf_counter()
        previous = done.get("seconds", 0.0)
        manifest["stages"][name] = {"status": "running", "seconds": previous}
        write_json(path, manifest)
        try:
            STAGE_FUNCTIONS[name](run, scale, ctx)
        except BaseException as err:
            status = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
            manifest["stages"][name] = {"status": status, "seconds": previous + time.perf_counter() - started}
            write_json(path, manifest)
            raise
        manifest["stages"][name] = {"status": "finished", "seconds": previous + time.perf_counter() - started}
        write_json(path, manifest)
        echo(f"[{name}] done in {manifest['stages'][name]['seconds']:.0f} s")
    return manifest


def _mismatch(manifest: dict, scale: Scale, version: str) -> str | None:
    if "vcrl_version" not in manifest:
        return f"has a {PIPELINE_MANIFEST} without a vcrl version (hand-made or from an older layout)"
    if manifest.get("vcrl_version") != version:
        return f"was made by vcrl {manifest.get('vcrl_version')}, this is vcrl {version}"
    if manifest.get("scale") != scale.name:
        return f"holds a {manifest.get('scale')}-scale run, not {scale.name}"
    if manifest.get("config") != jsonable(asdict(scale)):
        return f"was run with other {scale.name}-scale numbers ({manifest.get('config')})"
    return None
