"""The ``vcrl`` command line: each command parses options, calls one library function, prints a summary."""

from __future__ import annotations

import errno
import os
import sys
from collections.abc import Callable
from pathlib import Path

import click

from vcrl import learners, methods
from vcrl.checkpoints import CHECKPOINT_MINUTES, write_json
from vcrl.names import HYPERFIT_LEARNERS, OBS_TYPES
from vcrl.rerun_io import SINK_HELP, parse_sink
from vcrl.run_dir import DEFAULT_RUNS_DIR, RECORDING, REPORT_HTML, REPORT_MD, RunDir

STUDY_SEQUENCE = (
    "reaching,pushing"  # vcrl.envs.task.STUDY_TASKS, spelt out so that `vcrl --help` does not import the envs
)
DEVICES = ("auto", "cpu", "cuda")
# models/backbone.FEATURE_DIMS's names and RUNTIMES, spelt out so that `vcrl --help` does not import torch
BACKBONES = ("efficientnet-lite0", "densenet121")
BACKBONE_RUNTIMES = ("auto", "torch", "openvino")


class TaskChoice(click.Choice):
    """The registered tasks (``vcrl.envs.task``), read when an option is parsed or its help shown."""

    def __init__(self, *extra: str):
        self.extra, self.case_sensitive = extra, True

    @property
    def choices(self) -> tuple[str, ...]:
        from vcrl.envs.task import task_names

        return tuple(task_names()) + self.extra


class TaskSequence(click.ParamType):
    """A comma-separated sequence of registered tasks, e.g. ``reaching,pushing,reaching``, as a list of names.

    An unknown name or an empty sequence is the registry's one-line error naming the registered tasks
    (``vcrl.envs.task.check_tasks``, imported here so that `vcrl --help` does not import the envs).
    """

    name = "tasks"

    def convert(self, value, param, ctx) -> list[str]:
        from vcrl.envs.task import check_tasks

        names = value if isinstance(value, (list, tuple)) else [t.strip() for t in value.split(",") if t.strip()]
        return check_tasks(names, param.opts[0] if param is not None else "--tasks")


class _RerunSinkType(click.ParamType):
    name = "SINK"

    def convert(self, value, param, ctx):
        try:
            return parse_sink(value)
        except ValueError as err:
            self.fail(str(err), param, ctx)


# --- options shared by several commands, each defined once; the help that differs in meaning is the caller's ---
Decorator = Callable[[Callable], Callable]


def run_option(help: str, default: Path = DEFAULT_RUNS_DIR / "main") -> Decorator:
    return click.option(
        "--run",
        "run_dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=default,
        show_default=True,
        help=help,
    )


def task_option(help: str, required: bool = True) -> Decorator:
    return click.option("--task", type=TaskChoice(), required=required, help=help)


def tasks_option(help: str, default: str | None = STUDY_SEQUENCE) -> Decorator:
    return click.option(
        "--tasks", type=TaskSequence(), metavar="T1,T2,...", default=default, show_default=True, help=help
    )


def parse_learners(text: str) -> list[str]:
    """``--learner``'s names, comma-separated, a group word (study, baselines, all) standing for its learners."""
    names: list[str] = []
    for word in (w.strip() for w in text.split(",") if w.strip()):
        names += list(learners.learner_groups().get(word, (word,)))
    return list(dict.fromkeys(names))  # EncodeConfig.validate names an unknown one


def obs_option(help: str) -> Decorator:
    return click.option("--obs", type=click.Choice(OBS_TYPES), default="numeric", show_default=True, help=help)


def seed_option(help: str, default: int | None = 0) -> Decorator:
    return click.option("--seed", type=int, default=default, show_default=True, help=help)


def device_option(help: str, default: str = "auto", choices: tuple[str, ...] = DEVICES) -> Decorator:
    return click.option("--device", type=click.Choice(choices), default=default, show_default=True, help=help)


backbone_device_option = device_option("Device of the backbone.", default="cpu", choices=("cpu", "cuda"))


def num_envs_option(help: str, default: int, at_least: int = 1) -> Decorator:
    return click.option("--num-envs", type=click.IntRange(min=at_least), default=default, show_default=True, help=help)


def episodes_option(help: str, default: int) -> Decorator:
    return click.option("--episodes", type=click.IntRange(min=1), default=default, show_default=True, help=help)


def epochs_option(help: str, default: int) -> Decorator:
    return click.option("--epochs", type=click.IntRange(min=1), default=default, show_default=True, help=help)


def rerun_option(what: str, default: str | None = "none") -> Decorator:
    """``--rerun SINK``: ``what`` is streamed there."""
    return click.option(
        "--rerun",
        "rerun_sink",
        type=_RerunSinkType(),
        default=default,
        show_default=True,
        help=f"{what}: {SINK_HELP}.",
    )


def with_options(options: list[Decorator]) -> Decorator:
    """Apply ``options`` (click.option decorators), the first listed first in ``--help``."""

    def decorate(f):
        for option in reversed(options):
            f = option(f)
        return f

    return decorate


def resume_option(help: str) -> Decorator:
    return click.option("--resume", is_flag=True, help=help)


def force_option(help: str) -> Decorator:
    return click.option("--force", is_flag=True, help=help)


def quiet_option(help: str = "No progress bar.") -> Decorator:
    return click.option("--quiet", is_flag=True, help=help)


def backbone_option(help: str, default: str | None = None, required: bool = False) -> Decorator:
    return click.option(
        "--backbone",
        type=click.Choice(BACKBONES),
        default=default,
        required=required,
        show_default=default is not None,
        help=help,
    )


def backbone_weights_option(help: str = "Local weights file for the backbone.") -> Decorator:
    return click.option("--backbone-weights", type=click.Path(dir_okay=False), default=None, help=help)


untrained_backbone_option = click.option(
    "--untrained-backbone", is_flag=True, help="Allow a backbone without ImageNet weights (flagged in the manifest)."
)
backbone_runtime_option = click.option(
    "--backbone-runtime",
    type=click.Choice(BACKBONE_RUNTIMES),
    default="auto",
    show_default=True,
    help="How the backbone runs: openvino (its CPU runtime, bf16 where the processor has it; what auto picks on the "
    "CPU), or torch (the reference; what auto picks on CUDA and for an untrained backbone).",
)


# hyperfit and encode: several devices (vcrl.parallel)
def devices_option(help: str) -> Decorator:
    return click.option("--devices", type=click.IntRange(min=1), default=1, show_default=True, help=help)


strategy_option = click.option(
    "--strategy",
    type=click.Choice(["auto", "ddp", "ddp_spawn"]),
    default="auto",
    show_default=True,
    help="With --devices N > 1: ddp (auto) starts the other processes by running this command again; "
    "ddp_spawn starts them from this one.",
)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="vcrl")
def main() -> None:
    """vcrl: vision-based continual RL on a simulated KUKA LBR iiwa (SAPIEN 3)."""


@main.command()
@click.option(
    "--task",
    type=TaskChoice("all"),
    default="all",
    show_default=True,
    help="Task to roll out; 'all' runs every registered task.",
)
@click.option(
    "--policy",
    type=click.Choice(["random", "scripted"]),
    default="random",
    show_default=True,
    help="random: uniform actions (the study's floor); scripted: the task's hand-written controller.",
)
@episodes_option(
    "Episodes per task (250 steps of 20 ms each), each run by all --num-envs instances: "
    "episodes x num-envs in all, every frame rendered and, unless --rerun none, recorded.",
    default=1,
)
@num_envs_option("Instances simulated side by side, each running every episode.", default=1)
@seed_option("Seed for spawns and random actions.")
@rerun_option(
    "Where to stream camera frames, states, actions and rewards", default=f"save:{DEFAULT_RUNS_DIR}/rollout/rollout.rrd"
)
@click.option(
    "--contact-sheet",
    type=click.Path(dir_okay=False, path_type=Path),
    default=DEFAULT_RUNS_DIR / "rollout" / "contact_sheet.png",
    show_default=True,
    help="PNG grid of camera frames of the first episode (every 0.5 s).",
)
@click.option(
    "--summary",
    type=click.Path(dir_okay=False, path_type=Path),
    default=DEFAULT_RUNS_DIR / "rollout" / "summary.json",
    show_default=True,
    help="JSON file with the per-task results.",
)
@quiet_option("No progress bars.")
def rollout(task, policy, episodes, num_envs, seed, rerun_sink, contact_sheet, summary, quiet) -> None:
    """Roll a policy out on a task and stream it to Rerun, so you can look at the task."""
    from vcrl.envs.task import task_names
    from vcrl.rollout import rollout as run_rollout
    from vcrl.rollout import summaries_json, summary_table

    tasks = task_names() if task == "all" else [task]
    summaries = run_rollout(tasks, policy, episodes, num_envs, seed, rerun_sink, contact_sheet, progress=not quiet)
    write_json(summary, summaries_json(summaries))
    click.echo(summary_table(summaries))
    if rerun_sink.kind == "save":
        click.echo(f"Rerun recording: {rerun_sink.target}  (open it with: rerun {rerun_sink.target})")
    click.echo(f"contact sheet:   {contact_sheet}")
    click.echo(f"summary:         {summary}")


@main.command()
@task_option("Task to learn (or --sequence).", required=False)
@click.option(
    "--sequence",
    type=TaskSequence(),
    metavar="T1,T2,...",
    default=None,
    help="Train one agent through these tasks in turn (Continual World's setting), the task's position given as a "
    "one-hot input; --steps per task. The agent goes to RUN/sequence/METHOD-OBS-seedS.",
)
@click.option(
    "--method",
    type=click.Choice(methods.method_names()),
    default="finetune",
    show_default=True,
    help="--sequence: what protects the earlier tasks (one file each in vcrl/methods/): "
    + ", ".join(f"{name} ({methods.method_class(name).summary})" for name in methods.method_names())
    + ". Its options are the --METHOD-... options below.",
)
@obs_option(
    "What the agent observes: the 32-entry numeric state, backbone features of the camera frame, or the latent of "
    "the SRL oracle (srl) or CSRL hypernetwork (csrl) encoder from RUN/encode."
)
@click.option(
    "--steps",
    type=click.IntRange(min=1),
    default=1_000_000,
    show_default=True,
    help="Environment steps in all, or per task of a --sequence (the study: 1,000,000).",
)
@num_envs_option("Instances simulated in lockstep (the study: 100).", default=100)
@seed_option("Seed of the network, PPO and the spawns.")
@run_option("Run directory; the agent goes to RUN/ppo/TASK-OBS-seedS.")
@click.option(
    "--snapshot-every",
    type=click.IntRange(min=1),
    default=100_000,
    show_default=True,
    help="Steps between snapshots (a multiple of num-envs x 250); the initial agent is snapshot too.",
)
@device_option("Torch device for the networks.")
@backbone_option(
    "Image-based observations: the frozen backbone (default: the one the encoder was trained on; efficientnet-lite0 "
    "for features)."
)
@backbone_weights_option("Image-based observations: a local weights file for the backbone.")
@backbone_runtime_option
@click.option(
    "--encoder-seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="srl / csrl: the seed of the `vcrl encode` learner to observe through.",
)
@click.option(
    "--encoder-learner",
    type=click.Choice(learners.learner_names()),
    default=None,
    help="srl: the SRL learner whose latents the agent observes (default: the oracle, as the thesis; e.g. ewc "
    "for the EWC baseline's encoder). The agent is then RUN/ppo/TASK-srl-LEARNER-seedS.",
)
@click.option(
    "--env-workers",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Processes the instances are split over, each rendering and encoding its share while the others do theirs; "
    "0: one single-threaded worker per torch thread for image-based observations of at least 16 instances on the CPU, "
    "else 1.",
)
@click.option(
    "--log-std-init",
    type=float,
    default=None,
    help="The initial log standard deviation of the policy's actions (the thesis leaves it open). Default: the "
    "task's own (pushing_out and pulling_in: -1, a standard deviation of 0.37), else SB3's 0 (a "
    "standard deviation of 1 in the [-1, 1] action range); --sequence: each position's task's own, a log-std per "
    "position (given: every position's). Recorded in the manifest unless it is SB3's default.",
)
@with_options(methods.click_options())
@resume_option("Continue an interrupted agent from its last snapshot.")
@force_option("Delete an existing agent of the same task, obs and seed and start over.")
@quiet_option()
def ppo(
    task,
    sequence,
    method,
    obs,
    steps,
    num_envs,
    seed,
    run_dir,
    snapshot_every,
    device,
    backbone,
    backbone_weights,
    backbone_runtime,
    encoder_seed,
    encoder_learner,
    env_workers,
    log_std_init,
    resume,
    force,
    quiet,
    **method_flags,
) -> None:
    """Train a PPO agent with the study's network and hyperparameters (thesis Table 4.5), on one task or through
    a task sequence."""
    from vcrl.ppo import PPOConfig, train_ppo

    if (task is None) == (sequence is None):
        raise click.UsageError("give either --task (one agent per task) or --sequence (one agent through tasks)")
    if sequence is not None:
        from vcrl.continual_ppo import SequenceConfig, train_sequence

        if encoder_learner is not None or env_workers > 1:
            raise click.UsageError("--encoder-learner and --env-workers are for --task agents, not --sequence")
        config = SequenceConfig(
            tasks=sequence,
            method=method,
            obs=obs,
            steps_per_task=steps,
            num_envs=num_envs,
            seed=seed,
            snapshot_every=snapshot_every,
            device=device,
            options=methods.options_from_flags(method, method_flags),
            backbone=backbone,
            backbone_weights=backbone_weights,
            backbone_runtime=backbone_runtime,
            encoder_seed=encoder_seed,
            log_std_init=log_std_init,
        )
        directory = train_sequence(run_dir, config, resume=resume, force=force, progress=not quiet)
        click.echo(f"sequence agent: {directory}  (snapshots in {directory / 'snapshots'})")
        return

    given = [flag for flag, value in method_flags.items() if value is not None]
    if given:
        raise click.UsageError(f"--{given[0].replace('_', '-')} is an option of a --method, for --sequence agents")
    config = PPOConfig(
        task=task,
        obs=obs,
        steps=steps,
        num_envs=num_envs,
        seed=seed,
        snapshot_every=snapshot_every,
        device=device,
        backbone=backbone,
        backbone_weights=backbone_weights,
        backbone_runtime=backbone_runtime,
        encoder_seed=encoder_seed,
        encoder_learner=encoder_learner,
        env_workers=env_workers,
        log_std_init=log_std_init,
    )
    directory = train_ppo(run_dir, config, resume=resume, force=force, progress=not quiet)
    click.echo(f"agent: {directory}  (snapshots in {directory / 'snapshots'}, logs in {directory / 'logs'})")


@main.command("eval")
@run_option("Run directory whose PPO agents (RUN/ppo/*) are evaluated.")
@episodes_option("Evaluation episodes per snapshot (the study: 100).", default=100)
@seed_option("Evaluation seed (default: the fixed vcrl evaluation seed, never a training seed).", default=None)
@click.option(
    "--task", "tasks", multiple=True, type=TaskChoice(), help="Only agents of this task (repeatable; default: all)."
)
@click.option("--obs", "obs", multiple=True, help="Only agents that observe this (repeatable; default: all).")
@click.option(
    "--vision-episodes",
    type=click.IntRange(min=1),
    default=None,
    help="Episodes per snapshot of image-based agents (default: --episodes); each of their steps renders and runs "
    "the backbone.",
)
@click.option("--vision-final-only", is_flag=True, help="Score only the final snapshot of image-based agents.")
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Processes that score numeric snapshots side by side, one core each (their evaluation is the physics "
    "engine's stepping). Default: one per core this process may use, once there are 300 episodes to score (a pool "
    "takes seconds to start). The scores are the same for any number.",
)
@quiet_option()
def evaluate(run_dir, episodes, seed, tasks, obs, vision_episodes, vision_final_only, workers, quiet) -> None:
    """Score every snapshot of every agent: mean distance, success, return; random agent as the floor."""
    from vcrl.scoring import EVAL_SEED, EvalConfig, evaluate_run, final_table

    config = EvalConfig(
        episodes=episodes,
        seed=EVAL_SEED if seed is None else seed,
        tasks=list(tasks),
        obs=list(obs),
        vision_episodes=vision_episodes,
        vision_final_only=vision_final_only,
    )
    report = evaluate_run(run_dir, config, progress=not quiet, workers=workers)
    run = RunDir(run_dir)
    if report["final"]:
        click.echo(final_table(report))
        click.echo(f"written: {run.ppo_eval_dir}/ppo_eval.json, ppo_eval.csv, table.md, learning_curves.png")
        click.echo(
            f"         {run.eval}/comparison.png, comparison.md, comparison.csv, ratios.md, ratios_TASK.csv "
            "(baselines beside hypernetwork agents, mean ± std over seeds)"
        )
    table = run.eval / "cl_sequence.md"
    if table.is_file():  # the continual-RL methods, both settings
        click.echo(table.read_text().rstrip())
        click.echo(f"written: {table}, cl_sequence_*.csv, cl_sequence_curves.png, cl_metrics.json in {run.eval}")


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Directory the combined table, matrices and figures are written to (created where missing).",
)
@click.option(
    "--mixed-versions",
    is_flag=True,
    help="Combine runs that different vcrl versions made (each scores file records its version); refused without.",
)
def combine(sources, out_dir, mixed_versions) -> None:
    """Combine the continual-RL scores of several runs into one table, e.g. seeds trained on different machines.

    SOURCES: run directories that `vcrl eval` scored (their eval/cl_scores.json) or such files themselves. The
    runs must be scored on the same number of episodes and hold different agents (another seed each); every
    method's metrics are then mean ± std over all their seeds. Writes cl_sequence.md, cl_metrics.json, the
    matrices (cl_sequence_*.csv, cl_hyperfit_*.csv, heat maps) and cl_sequence_curves.png to --out.
    """
    from vcrl.scoring import combine_runs

    combine_runs(list(sources), out_dir, mixed_versions)
    table = out_dir / "cl_sequence.md"
    if table.is_file():
        click.echo(table.read_text().rstrip())
    click.echo(f"written: {out_dir}/cl_metrics.json, cl_sequence.md, cl_sequence_*.csv, cl_sequence_curves.png")


def _widths(ctx, param, value: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers like 256,256, got {value!r}") from None
    if not widths or min(widths) < 1:
        raise click.BadParameter(f"expected positive widths like 256,256, got {value!r}")
    return widths


@main.command()
@run_option(
    "Run directory with PPO agents and their evaluation (RUN/eval/ppo); the fit goes to RUN/hyperfit/OBS-seedS."
)
@obs_option("Input type whose agents are fitted; the best agent per task is the target.")
@tasks_option(
    "Task sequence, comma-separated, fitted in this order; a task may come back (reaching,pushing,reaching: "
    "each position gets its own embedding and agent, reaching@2)."
)
@seed_option("Seed of the hypernetwork's initialisation and task embeddings (the study: 5 seeds).")
@click.option(
    "--learner",
    type=click.Choice(HYPERFIT_LEARNERS),
    default="hypernetwork",
    show_default=True,
    help="hypernetwork (the study's); or one policy network distilled from the agents task after task, with the "
    "task as a one-hot input: plainly (distill), with EWC, with replay of earlier tasks' states and actions, or on "
    "every task so far at once (distill-joint, the reference). Same inputs and epochs; goes to "
    "RUN/hyperfit/OBS-LEARNER-seedS.",
)
@click.option(
    "--no-regulariser",
    is_flag=True,
    help="Fit each task without protecting the earlier ones (the drift comparison); goes to "
    "RUN/hyperfit/OBS-noreg-seedS.",
)
@epochs_option("Epochs per task; the learning rate drops x0.25 every 5 epochs (thesis Table 4.6).", default=20)
@click.option(
    "--steps-per-epoch",
    type=click.IntRange(min=1),
    default=25,
    show_default=True,
    help="Full-batch steps per epoch (each step regresses the whole agent).",
)
@click.option(
    "--hidden",
    default="256,256",
    show_default=True,
    callback=_widths,
    help="Hidden widths of the hypernetwork (the study: 256,256).",
)
@device_option("Torch device of the hypernetwork.", default="cpu")
@devices_option(
    "Fit on this many devices of --device's kind (DDP: every one regresses the same agents, so this adds no "
    "data, only averages identical gradients)."
)
@strategy_option
@click.option(
    "--regenerate",
    is_flag=True,
    help="Instead of fitting: write an SB3 agent per task generated by the finished fit to "
    "RUN/hyperfit/OBS-seedS/agents/TASK (scored by `vcrl eval`).",
)
@force_option("Delete an existing fit of the same obs and seed (with its regenerated agents) and fit anew.")
@quiet_option("No progress bars.")
def hyperfit(
    run_dir,
    obs,
    tasks,
    seed,
    learner,
    no_regulariser,
    epochs,
    steps_per_epoch,
    hidden,
    device,
    devices,
    strategy,
    regenerate,
    force,
    quiet,
) -> None:
    """Fit a hypernetwork to the best PPO agent of every task (continual RL, thesis 4.3.3), or regenerate its agents."""

    from vcrl.hyperfit import HyperfitConfig, fit_hypernetwork, fit_summary
    from vcrl.hyperfit import regenerate as run_regenerate
    from vcrl.parallel import is_rank_zero

    if learner != "hypernetwork" and (regenerate or no_regulariser):
        raise click.UsageError(
            f"--regenerate and --no-regulariser are for the hypernetwork: --learner {learner} is one network for every "
            "task, which `vcrl eval` scores as it is"
        )
    if regenerate:
        agents = run_regenerate(run_dir, obs, seed, regulariser=not no_regulariser)
        for agent in agents:
            click.echo(f"regenerated: {agent}")
        click.echo(f"score them with `vcrl eval --run {run_dir}` (comparison.png, ratios.md in {run_dir / 'eval'})")
        return
    if quiet:
        from vcrl.parallel import quiet_lightning

        quiet_lightning()
    config = HyperfitConfig(
        obs=obs,
        tasks=tasks,
        seed=seed,
        regulariser=not no_regulariser,
        epochs=epochs,
        steps_per_epoch=steps_per_epoch,
        hidden=hidden,
        device=device,
        learner=learner,
    )
    directory = fit_hypernetwork(run_dir, config, force=force, progress=not quiet, devices=devices, strategy=strategy)
    if not is_rank_zero():  # under ddp every rank runs this command
        return
    if learner != "hypernetwork":
        click.echo(f"{learner}: {directory} (score it with `vcrl eval --run {run_dir}`)")
        return
    click.echo(fit_summary(directory))
    click.echo(
        f"hypernetwork: {directory}  (hypernet.ckpt, manifest.json, losses.csv); next: "
        f"`vcrl hyperfit --run {run_dir} --obs {obs} --seed {seed}{' --no-regulariser' if no_regulariser else ''} "
        "--regenerate`"
    )


@main.command()
@task_option("Task to record.")
@run_option("Run directory; the dataset goes to RUN/data/TASK.")
@click.option(
    "--policy",
    default="random",
    show_default=True,
    help="'random' (uniform actions) or the path of a numeric PPO snapshot (.zip) of this task, which samples its "
    "actions.",
)
@click.option(
    "--points",
    type=click.IntRange(min=1),
    default=250_000,
    show_default=True,
    help="Points to record, rounded up to whole batch-episodes of num-envs x 249 points (the study: ~250,000).",
)
@num_envs_option(
    "Instances in lockstep, split into training and validation ones; in each, a random half acts on its own "
    "samples for the episode and the others apply a permutation of those actions at every step (at least 4; 2 with "
    "--val-fraction 0).",
    default=100,
    at_least=2,
)
@click.option(
    "--val-fraction",
    type=float,
    default=0.2,
    show_default=True,
    help="Fraction of each batch-episode's instances (episodes) in the validation split, at least 2 of them.",
)
@seed_option("Seed of spawns, action sampling and the split.")
@backbone_option("Frozen ImageNet backbone for the features.", default="efficientnet-lite0")
@backbone_weights_option("Local weights file for the backbone (e.g. torchvision's densenet121-a639ec97.pth).")
@untrained_backbone_option
@backbone_runtime_option
@click.option(
    "--keep-images/--no-keep-images", default=None, help="Keep the uint8 frames (default: only up to 50,000 points)."
)
@backbone_device_option
@rerun_option("Stream a subsample of frames, actions and rewards")
@resume_option("Continue an interrupted recording.")
@force_option("Delete an existing dataset of this task and record anew.")
@quiet_option()
def record(
    task,
    run_dir,
    policy,
    points,
    num_envs,
    val_fraction,
    seed,
    backbone,
    backbone_weights,
    untrained_backbone,
    backbone_runtime,
    keep_images,
    device,
    rerun_sink,
    resume,
    force,
    quiet,
) -> None:
    """Record the SRL dataset of a task: actions, features, rewards, numeric states (thesis 4.2)."""
    from vcrl.record import RecordConfig
    from vcrl.record import record as run_record

    config = RecordConfig(
        task=task,
        policy=policy,
        points=points,
        num_envs=num_envs,
        val_fraction=val_fraction,
        seed=seed,
        backbone=backbone,
        backbone_weights=backbone_weights,
        untrained_backbone=untrained_backbone,
        backbone_runtime=backbone_runtime,
        keep_images=keep_images,
        device=device,
    )
    directory = run_record(run_dir, config, resume=resume, force=force, rerun=rerun_sink, progress=not quiet)
    click.echo(
        f"dataset: {directory}  ({config.num_shards} shards, {config.num_shards * config.points_per_shard:,} points)"
    )


@main.command()
@task_option("Task whose dataset gets new features.")
@run_option("Run directory holding RUN/data/TASK.")
@backbone_option("Backbone of the new feature set.", required=True)
@backbone_weights_option()
@untrained_backbone_option
@backbone_runtime_option
@backbone_device_option
@quiet_option()
def features(task, run_dir, backbone, backbone_weights, untrained_backbone, backbone_runtime, device, quiet) -> None:
    """Recompute features from a dataset's kept images, into a new feature set beside the existing ones."""
    from vcrl.record import recompute_features

    directory = recompute_features(
        run_dir,
        task,
        backbone,
        backbone_weights,
        untrained_backbone,
        device,
        progress=not quiet,
        runtime=backbone_runtime,
    )
    click.echo(f"features {backbone}: {directory}")


@main.command()
@run_option("Run directory with the recorded datasets (RUN/data/TASK); results go to RUN/encode.")
@click.option(
    "--learner",
    "--mode",
    "learner",
    default="study",
    show_default=True,
    help="Which SRL learners to train, comma-separated (one file each in vcrl/learners/): "
    + ", ".join(f"{name} ({learners.learner_class(name).summary})" for name in learners.learner_names())
    + "; or study (the thesis's three), baselines (the others: docs/cl-benchmark.md) or all. A learner's options are "
    "the --LEARNER-... options below. Learners trained before over the same tasks and seeds stay in the summary "
    "(--mode: the option's older name).",
)
@tasks_option(
    "Task sequence, comma-separated, learnt in this order; a task may come back (its second position is "
    "reaching@2, with its own encoder, probe and matrix column)."
)
@click.option(
    "--seeds", type=click.IntRange(min=1), default=1, show_default=True, help="Seeds per learner (the study: 5)."
)
@epochs_option("Epochs per task (the study: 50).", default=50)
@click.option(
    "--probe-steps",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Updates of the ground-truth probe per training batch, on the batch's detached latents: more for short "
    "runs, whose few batches leave the probe unfit (the encoders train the same either way).",
)
@click.option(
    "--backbone",
    default=None,
    help="Feature set of the datasets to train on (default: the one they were recorded with).",
)
@with_options(learners.LEARNERS.click_options())
@click.option(
    "--checkpoint-minutes",
    type=click.FloatRange(min=0),
    default=CHECKPOINT_MINUTES,
    show_default=True,
    help="Minutes of training between the checkpoints an interrupted task resumes from, taken at an epoch's end "
    "(0: every epoch). CSRL's holds ~1.5 GB: at the demo scale, one every epoch took half of encode's time.",
)
@force_option(
    "Train again even where a task's checkpoint exists (needed where one was trained with an older SRL loss version)."
)
@rerun_option("Stream probe errors, latents and loss terms")
@devices_option(
    "Train each learner data-parallel on this many devices (DDP; each draws its own batches of 256, so the "
    "effective batch is N x 256)."
)
@strategy_option
@click.option(
    "--accelerator",
    type=click.Choice(["auto", "cpu", "gpu"]),
    default="cpu",
    show_default=True,
    help="Device kind: cpu (N processes with --devices N), gpu (N GPUs), auto (GPUs where there are any).",
)
@quiet_option("No progress bars.")
def encode(
    run_dir,
    learner,
    tasks,
    seeds,
    epochs,
    probe_steps,
    backbone,
    checkpoint_minutes,
    force,
    rerun_sink,
    devices,
    strategy,
    accelerator,
    quiet,
    **learner_flags,
) -> None:
    """Train SRL learners over the task sequence: the study's oracle, forgetting model and hypernetwork CSRL
    (thesis 4.2), and the continual-learning baselines EWC, SI, replay and multitask."""
    from vcrl.encode import EncodeConfig, train_encoders
    from vcrl.parallel import is_rank_zero

    chosen = parse_learners(learner)
    known = [name for name in chosen if name in learners.learner_names()]  # an unknown one: validate names it
    config = EncodeConfig(
        learners=chosen,
        options=learners.LEARNERS.options_from_flags(known, learner_flags),
        tasks=tasks,
        seeds=seeds,
        epochs=epochs,
        backbone=backbone,
        devices=devices,
        strategy=strategy,
        accelerator=accelerator,
        probe_steps=probe_steps,
    )
    out = train_encoders(
        run_dir, config, progress=not quiet, force=force, rerun=rerun_sink, checkpoint_s=60 * checkpoint_minutes
    )
    if is_rank_zero():  # under ddp every rank runs this command
        click.echo(f"encoders: {out}  (checkpoints per learner and task, probe_errors.csv, forgetting.png)")


@main.command("run")
@click.option(
    "--scale",
    type=click.Choice(["smoke", "demo", "paper"]),
    default="demo",
    show_default=True,
    help="smoke: every stage in minutes (a check); demo: the README's main job, under 20 min on 2 cores; paper: the "
    "study's full setting, for a GPU (its cost is printed first).",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Run every stage of the scale at its real sizes (datasets, networks, instances, batch sizes) for a few "
    "iterations and print the measured time per iteration, the projected stage time and the peak memory beside the "
    "scale's estimate; writes nothing to the run directory.",
)
@run_option("Run directory for every stage's outputs, the report and the recording.", default=DEFAULT_RUNS_DIR / "demo")
@rerun_option("Where the run's recording goes (default: save:RUN/run.rrd)", default=None)
@device_option("Torch device for the networks and the backbone.")
@force_option("Delete a run directory made with another scale, other numbers or another vcrl version, and start over.")
@quiet_option("No progress bars: only each stage's start, end and summary.")
@click.option(
    "--verbose", is_flag=True, help="Also Lightning's banners and the per-epoch bars of the SRL and hypernetwork fits."
)
@tasks_option(
    "Task sequence, comma-separated: any registered tasks, in order, a task possibly more than once (default: "
    "the scale's, the study's reaching,pushing).",
    default=None,
)
@click.option(
    "--method",
    "methods",
    multiple=True,
    type=click.Choice(methods.method_names()),
    help="Also train one numeric PPO agent through the task sequence per seed with this continual-RL method, at its "
    "default options (repeatable; as `vcrl ppo --sequence --method`), scored beside the study's agents.",
)
def run_command(scale, dry_run, run_dir, rerun_sink, device, force, quiet, verbose, tasks, methods) -> None:
    """Run the whole study: ppo-numeric -> record -> encode -> ppo-vision -> hyperfit -> eval -> rerun -> report.

    Finished stages are skipped, so an interrupted run continues where it stopped.
    """
    if dry_run:
        from vcrl.pipeline import dry_run as run_dry

        run_dry(scale, device=device, tasks=tasks, methods=list(methods), echo=click.echo)
        return
    from vcrl.pipeline import run_pipeline

    run_pipeline(
        run_dir,
        scale,
        device,
        rerun_sink,
        force=force,
        progress=not quiet,
        echo=click.echo,
        verbose=verbose,
        tasks=tasks,
        methods=list(methods),
    )
    click.echo(f"report:    {run_dir / REPORT_MD}  and  {run_dir / REPORT_HTML}")
    if (run_dir / RECORDING).is_file():
        click.echo(f"recording: {run_dir / RECORDING}  (open it with: rerun {run_dir / RECORDING})")


@main.command()
@click.option(
    "--config",
    "config_path",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The sweep file (YAML): directory, scale, overrides, tasks, obs, seeds, learners, encode_seeds, "
    "hyperfit, resources, retries, recording; see docs/sweep.md.",
)
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    default="local",
    show_default=True,
    help="local: each job in its own process on this machine; ray: each job a Ray task with its CPU/GPU resources.",
)
@click.option(
    "--address",
    default=None,
    help="Ray cluster to submit to (HOST:PORT, ray://HOST:PORT or auto); default: start a Ray instance on this "
    "machine.",
)
@click.option(
    "--cpus",
    type=click.IntRange(min=1),
    default=None,
    help="Cores the jobs may use at once on this machine (local executor, or the Ray instance it starts; default: "
    "all).",
)
@click.option(
    "--dir",
    "directory",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Directory of the sweep's results (default: the file's `directory`).",
)
@device_option("auto: CUDA for jobs given gpus in the file's resources, the CPU for the others.")
@force_option("Delete a directory swept with other numbers or another vcrl version, and start over.")
def sweep(config_path, executor, address, cpus, directory, device, force) -> None:
    """Run a grid of stage jobs (tasks x obs x seeds x learners), locally or on Ray.

    Jobs wait for what they need (an srl agent for its encoder, hyperfit for an evaluation of
    every agent); a failed or killed job is retried from its last checkpoint, and a finished one
    is never run again, so running the same command after an interruption continues the sweep.
    `vcrl eval --run DIR` and `vcrl report DIR` read its directory as a whole.
    """
    from vcrl.sweep import load_sweep, run_sweep

    spec = load_sweep(config_path, directory)
    run_sweep(spec, executor, address, cpus, device, force=force, echo=click.echo)
    click.echo(f"report: {spec.directory / REPORT_MD}  and  {spec.directory / REPORT_HTML}")


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
def report(run_dir) -> None:
    """Rebuild RUN_DIR/report.md and report.html from what the stages wrote."""
    from vcrl.report import build_report

    md_path, html_path = build_report(run_dir)
    click.echo(f"report: {md_path}  and  {html_path}")


def run(hard_exit: bool = True) -> None:
    """Entry point that turns known user errors and Ctrl-C into one-line messages.

    After an error, SAPIEN scenes may still be referenced by the traceback, and SAPIEN's
    renderer can crash in its destructors at interpreter shutdown (seen after Ctrl-C and a
    missing Vulkan driver). Every write is atomic and its ``finally`` blocks have run by
    then, so ``hard_exit`` leaves with ``os._exit`` instead; tests that call this in-process
    pass False.
    """
    from vcrl.checkpoints import RunError
    from vcrl.envs.robot import VulkanUnavailableError
    from vcrl.processes import hold_interrupts_while_extensions_initialise

    def leave(code: int, message: str) -> None:
        click.echo(message, err=True)
        sys.stdout.flush()
        sys.stderr.flush()
        if hard_exit:
            os._exit(code)
        sys.exit(code)

    hold_interrupts_while_extensions_initialise()  # Ctrl-C inside an extension's initialisation could be lost
    try:
        code = main(standalone_mode=False)  # click's own mode would turn Ctrl-C into "Aborted!" and exit 1
        sys.exit(code if isinstance(code, int) else 0)
    except click.ClickException as err:  # usage errors: click's message and exit code
        err.show()
        sys.exit(err.exit_code)
    except (VulkanUnavailableError, RunError) as err:
        # vcrl's own errors (RunError: DatasetError, BackboneError, a missing encoder or dataset, a non-finite
        # loss naming its step, every check of an option or file); any other exception is a bug and keeps its
        # traceback
        leave(2, f"error: {err}")
    except (KeyboardInterrupt, click.exceptions.Abort):
        leave(130, "interrupted: what was finished is kept; run the same command again to continue")
    except OSError as err:
        if err.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise
        leave(
            2,
            f"error: no room to write ({_no_room(err)}); nothing half-written counts "
            "as finished: free some space and run the same command again (with --resume where the stage has it)",
        )


def _no_room(err: OSError) -> str:
    """'No space left on device (errno 28): FILE' in one line, also for h5py, whose message spans
    lines of 'name = value' fields."""
    import re

    filename = err.filename
    if filename is None:  # h5py: "... filename = '/path/x.h5', file descriptor = 3, errno = 28, ..."
        found = re.search(r"filename = '([^']*)'", str(err))
        filename = found.group(1) if found else None
    return f"{os.strerror(err.errno)} (errno {err.errno}): {filename or 'a file'}"


if __name__ == "__main__":
    run()
