"""What PackNet's retraining gives back: a sequence agent's snapshot taken right after a pruning, retrained.

PackNet (``vcrl ppo --sequence ... --method packnet``) prunes a task's weights at 90 % of its steps and retrains
the rest for the last 10 %. This loads the snapshot at the pruning, scores the task as pruned, retrains it for
``--steps`` and scores it again, with the learning rate either going on down the phase's decay (what vcrl does)
or starting the study's decay again over the retraining steps. Nothing in the run directory changes.

    .venv/bin/python scripts/packnet_retraining.py --run RUN --agent packnet-numeric-seed0 --schedule phase
    .venv/bin/python scripts/packnet_retraining.py --run RUN --agent packnet-numeric-seed0 --schedule restart \
        --steps 300000
"""

import json
import time
from pathlib import Path

import click


@click.command()
@click.option("--run", "run", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--agent", default="packnet-numeric-seed0", show_default=True, help="RUN/sequence/AGENT.")
@click.option(
    "--position",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="The pruned task's position in the sequence.",
)
@click.option(
    "--schedule",
    type=click.Choice(["phase", "restart"]),
    default="phase",
    show_default=True,
    help="phase: the learning rate goes on down the position's decay (vcrl's PackNet); restart: the study's decay "
    "begins again at its initial rate over the retraining steps.",
)
@click.option(
    "--steps",
    type=click.IntRange(min=1),
    default=None,
    help="Retraining steps (default: the agent's own, 10 % of a task).",
)
@click.option(
    "--episodes",
    type=click.IntRange(min=1),
    default=100,
    show_default=True,
    help="Evaluation episodes before and after.",
)
def main(run: Path, agent: str, position: int, schedule: str, steps: int | None, episodes: int) -> None:
    from vcrl.checkpoints import RunError

    try:
        retrain(run, agent, position, schedule, steps, episodes)
    except RunError as err:  # a missing or corrupt manifest or snapshot: one line
        raise click.ClickException(str(err)) from None


def retrain(run: Path, agent: str, position: int, schedule: str, steps: int | None, episodes: int) -> None:
    from stable_baselines3.common.utils import set_random_seed

    from vcrl.checkpoints import read_manifest
    from vcrl.continual_ppo import PhaseDecay, SequenceConfig, load_sequence_snapshot, sequence_env
    from vcrl.processes import torch_threads
    from vcrl.run_dir import snapshots
    from vcrl.scoring import EVAL_SEED, evaluate_sequence_model

    directory = run / "sequence" / agent
    cfg = read_manifest(directory)["config"]
    config = SequenceConfig(**cfg)
    phases = config.phases()
    phase = phases[position] if position < len(phases) else {}
    if config.method != "packnet" or "prune_at" not in phase:
        raise click.ClickException(f"{directory} is not a PackNet agent that prunes position {position}")
    at = dict(snapshots(directory)).get(phase["prune_at"])
    if at is None:
        raise click.ClickException(f"{directory} has no snapshot at its pruning ({phase['prune_at']} steps)")
    steps = steps or phase["end"] - phase["prune_at"]
    env = sequence_env(run, config, [position], "cpu")
    model, protection = load_sequence_snapshot(at, "packnet", len(config.tasks), env=env, config=config)
    if not protection.pruned(position):
        raise click.ClickException(f"{at} was taken before its pruning")

    def score():
        result = evaluate_sequence_model(run, cfg, model, protection, position, at, episodes, EVAL_SEED, {})
        return {"success": result.success_rate, "distance_m": round(result.mean_distance_m, 4)}

    pruned = score()
    start, end = model.num_timesteps, model.num_timesteps + steps
    decay = (start, end) if schedule == "restart" else (phase["start"], phase["end"])
    lr = config.hyperparameters["learning_rate"]
    model.lr_schedule = PhaseDecay(*decay, end, lr, config.hyperparameters["lr_decay_factor"])
    set_random_seed(config.seed)  # the same retraining on every run of this script
    began = time.time()
    with torch_threads(1):
        model.learn(steps, reset_num_timesteps=False)
    print(
        json.dumps(
            {
                "agent": agent,
                "position": position,
                "schedule": schedule,
                "retraining_steps": steps,
                "as_pruned": pruned,
                "retrained": score(),
                "seconds": round(time.time() - began),
            }
        )
    )
    env.close()


if __name__ == "__main__":
    main()
