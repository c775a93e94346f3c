"""One Rerun recording of a whole run, rebuilt from the run directory's artefacts.

It opens on something useful (its blueprint): per task, the camera frames of one episode of
the run's image-based agent of seed 0 (csrl, else srl, else features: ``SHOWCASE_ORDER``) beside
the observation it acts on, the episode's distance and actions, and in tabs the probe errors and
loss terms of the SRL learners, PPO's reward and the evaluation's learning curves. Each family has
its own timeline: ``episode_step``, ``probe_eval`` and ``srl_iteration`` (the probe errors;
``srl_iteration`` counts training steps from the start of the task sequence), ``srl_step`` and
``env_step`` (pick one in the time panel).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from vcrl.checkpoints import read_json, read_manifest
from vcrl.envs.task import task_order
from vcrl.rerun_io import RerunSink, open_recording
from vcrl.run_dir import CL_METRICS, RunDir, snapshots
from vcrl.scales import Scale
from vcrl.stages import FINISHED, NEW, Estimate, StageContext
from vcrl.state_layout import FIGURE_GROUPS, group_column

SHOWCASE_ORDER = ("csrl", "srl", "features")  # the observation type whose episode is shown, first found


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _float(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if np.isfinite(out) else None


def showcase_agent(run: Path, task: str) -> Path | None:
    """The agent directory of the episode shown for ``task``: seed 0 of the first observation type found."""
    for obs in SHOWCASE_ORDER:
        directory = RunDir(run).agent(task, obs, 0)
        if (directory / "manifest.json").is_file() and snapshots(directory):
            return directory
    return None


def blueprint(tasks: list[str]):
    import rerun.blueprint as rrb

    cameras = [rrb.Spatial2DView(origin=f"episode/{t}/camera", name=f"{t}: camera") for t in tasks]
    latents = [rrb.BarChartView(origin=f"episode/{t}/latent", name=f"{t}: latent the agent sees") for t in tasks]
    curves = [rrb.TimeSeriesView(origin=f"episode/{t}/metrics", name=f"{t}: distance and action") for t in tasks]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Vertical(*cameras), rrb.Vertical(*latents), rrb.Vertical(*curves), column_shares=[1, 1, 1]
            ),
            rrb.Tabs(
                rrb.TimeSeriesView(
                    origin="encode", contents="$origin/*/probe_error/**", name="SRL probe errors (probe_eval)"
                ),
                rrb.TimeSeriesView(
                    origin="encode",
                    contents="$origin/*/probe_group_error/**",
                    name="SRL probe errors per entry group, m / rad / rad/s (srl_iteration)",
                ),
                rrb.TimeSeriesView(origin="encode", contents="$origin/*/loss/**", name="SRL loss terms (srl_step)"),
                rrb.TimeSeriesView(origin="ppo", name="PPO episode reward (env_step)"),
                rrb.TimeSeriesView(origin="eval", name="evaluation: mean distance (env_step)"),
                rrb.TimeSeriesView(origin="cl/srl", name="continual learning: probe error per task (after_task)"),
                rrb.TimeSeriesView(origin="cl/hyperfit", name="continual learning: regenerated agents (after_task)"),
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="episode_step"),
        collapse_panels=True,
    )


def write_run_recording(run: str | Path, sink: RerunSink) -> None:
    """Write ``run``'s recording to ``sink`` (by default RUN/run.rrd)."""
    run = Path(run)
    tasks = _tasks(run)
    with open_recording(sink, "vcrl") as rec:
        if rec is None:
            return
        rec.send_blueprint(blueprint(tasks))
        for task in tasks:
            _log_episode(rec, run, task)
        _log_encode(rec, run)
        _log_ppo(rec, run)
        _log_eval(rec, run)
        _log_cl_metrics(rec, run)


def _log_cl_metrics(rec, run: Path) -> None:
    """The continual-learning matrices (RUN/eval/cl_metrics.json): each matrix as a tensor, and per learner
    and task its score after each task of the sequence (timeline ``after_task``), i.e. the matrix's columns."""
    import rerun as rr

    path = RunDir(run).eval / CL_METRICS
    if not path.is_file():
        return
    metrics = read_json(path, f"run `vcrl eval --run {run}` again")
    for key, fits in (metrics.get("hypernetwork") or {}).items():
        for fit, entry in fits.items():
            for k, row in enumerate(entry["matrix"]):
                rec.set_time("after_task", sequence=k)
                for i, value in enumerate(row):
                    if value is not None:
                        rec.log(f"cl/hyperfit/{fit}/{key}/{i}-{entry['tasks'][i]}", rr.Scalars(value))
    for learner, entry in metrics.get("srl", {}).items():
        matrix = np.array([[np.nan if v is None else v for v in row] for row in entry["matrix"]], dtype=np.float32)
        rec.log(f"cl/srl/{learner}/matrix", rr.Tensor(matrix, dim_names=["after task", "scored on"]), static=True)
        for k, row in enumerate(entry["matrix"]):
            rec.set_time("after_task", sequence=k)
            for i, value in enumerate(row):
                if value is not None:
                    rec.log(f"cl/srl/{learner}/probe_error/{i}-{entry['tasks'][i]}", rr.Scalars(value))
    for key, groups in (metrics.get("sequence") or {}).items():  # one agent through the sequence, per method
        for name, entry in groups.items():
            if entry.get("matrix") is not None:
                matrix = np.array([[np.nan if v is None else v for v in row] for row in entry["matrix"]], np.float32)
                tensor = rr.Tensor(matrix, dim_names=["after task", "scored on"])
                rec.log(f"cl/sequence/{name}/{key}/matrix", tensor, static=True)
            for i, curve in enumerate(entry.get("through") or []):  # each task's score through the whole run
                for fraction, mean, _ in curve:
                    rec.set_time("sequence_env_step", sequence=round(fraction * entry["total_steps"]))
                    rec.log(f"cl/sequence/{name}/{key}/{i}-{entry['tasks'][i]}", rr.Scalars(mean))


def _tasks(run: Path) -> list[str]:
    tasks = []
    for directory in RunDir(run).agents():
        task = read_manifest(directory)["config"]["task"]
        if task not in tasks:
            tasks.append(task)
    sequence = RunDir(run).task_sequence()
    return sorted(tasks, key=lambda task: task_order(task, sequence))


class _KeepFrames:
    """An observer that remembers the frames it was given, so they can be logged."""

    def __init__(self, inner):
        self.inner, self.dim, self.frames = inner, inner.dim, None

    def observe(self, world, prev_action):
        """``VisionObserver.observe``, the frames drawn first and kept (one episode: no need to overlap)."""
        self.frames = world.render_images()
        return self.inner(self.frames, prev_action)


def _log_episode(rec, run: Path, task: str) -> None:
    import rerun as rr

    from vcrl.agents import load_snapshot
    from vcrl.envs.robot import EPISODE_STEPS
    from vcrl.envs.vec import IiwaBatch
    from vcrl.observers import agent_observer
    from vcrl.scoring import EVAL_SEED

    directory = showcase_agent(run, task)
    if directory is None:
        return
    config = read_manifest(directory)["config"]
    model = load_snapshot(snapshots(directory)[-1][1], device="cpu")
    observer = _KeepFrames(agent_observer(run, config))
    batch = IiwaBatch(task, 1, config["obs"], seed=EVAL_SEED, observer=observer)
    obs, _ = batch.reset()
    prefix = f"episode/{task}"
    rec.log(f"{prefix}/agent", rr.TextDocument(f"{config['obs']} agent {directory.name}, final snapshot"), static=True)
    for t in range(EPISODE_STEPS + 1):
        rec.set_time("episode_step", sequence=t)
        rec.log(f"{prefix}/camera", rr.Image(observer.frames[0]))
        rec.log(f"{prefix}/latent", rr.BarChart(np.asarray(obs[0], dtype=np.float64)))
        if t == EPISODE_STEPS:
            break
        action = model.predict(obs, deterministic=True)[0]
        obs, reward, _, info = batch.step(action)
        rec.log(f"{prefix}/metrics/distance_m", rr.Scalars(float(info["distance_m"][0])))
        rec.log(f"{prefix}/metrics/reward", rr.Scalars(float(reward[0])))
        rec.log(f"{prefix}/metrics/action", rr.Scalars(np.clip(action[0], -1, 1).astype(np.float64)))
    batch.close()


def _log_encode(rec, run: Path) -> None:
    import rerun as rr

    probe = RunDir(run).probe_errors
    if probe.is_file():
        rows = sorted(_rows(probe), key=lambda r: (r["learner"], r["seed"], int(r["order"])))
        ticks: dict[tuple, int] = {}
        for row in rows:
            key = (row["learner"], row["seed"])
            order_key = key + (row["order"],)
            if order_key not in ticks:
                ticks[order_key] = sum(1 for k in ticks if k[:2] == key)
            rec.set_time("probe_eval", sequence=ticks[order_key])
            prefix = f"encode/{row['learner']}-seed{row['seed']}"
            rec.log(f"{prefix}/probe_error/{row['eval_task']}", rr.Scalars(float(row["mean_abs_error"])))
            if row.get("iteration"):  # the errors in physical units (vcrl.state_layout), against iterations
                rec.set_time("srl_iteration", sequence=int(row["iteration"]))
                for group in FIGURE_GROUPS:
                    rec.log(
                        f"{prefix}/probe_group_error/{row['eval_task']}/{group}",
                        rr.Scalars(float(row[group_column(group)])),
                    )
    for metrics in sorted(RunDir(run).encode.glob("*-seed*/logs/version_*/metrics.csv")):
        learner = metrics.parents[2].name
        for row in _rows(metrics):
            step = _float(row.get("step"))
            if step is None:
                continue
            rec.set_time("srl_step", sequence=int(step))
            for name, value in row.items():
                number = _float(value)
                if name in ("step", "epoch") or number is None:
                    continue
                rec.log(f"encode/{learner}/loss/{name}", rr.Scalars(number))


def _log_ppo(rec, run: Path) -> None:
    import rerun as rr

    for directory in RunDir(run).agents():
        progress = directory / "logs" / "progress.csv"
        if not progress.is_file():
            continue
        for row in _rows(progress):
            steps, reward = _float(row.get("time/total_timesteps")), _float(row.get("rollout/ep_rew_mean"))
            if steps is None or reward is None:
                continue
            rec.set_time("env_step", sequence=int(steps))
            rec.log(f"ppo/{directory.name}/ep_rew_mean", rr.Scalars(reward))


def _log_eval(rec, run: Path) -> None:
    import rerun as rr

    path = RunDir(run).ppo_eval
    if not path.is_file():
        return
    for group, curve in read_json(path, f"run `vcrl eval --run {run}` again")["curves"].items():
        task, obs = group.split("|")
        for point in curve:
            rec.set_time("env_step", sequence=int(point["step"]))
            rec.log(f"eval/{task}/{obs}/mean_distance_m", rr.Scalars(point["mean_distance_m"]))


class RecordingStage:
    """``rerun``: the run's Rerun recording (RUN/run.rrd unless ``vcrl run --rerun`` says otherwise)."""

    name = "rerun"

    def config(self, scale: Scale, device: str) -> None:
        return None

    def status(self, run: RunDir, config: None) -> str:
        return FINISHED if run.recording.is_file() else NEW

    def run(self, run: RunDir, config: None, ctx: StageContext) -> None:
        sink = ctx.rerun if ctx.rerun is not None else RerunSink("save", str(run.recording))
        with run.hold(run.recording):
            write_run_recording(run.path, sink)

    def estimate(self, config: None, scale: Scale, gpu: bool) -> Estimate:
        return Estimate(15.0, basis="one rendered episode per task and the run's curves")


STAGE = RecordingStage()
