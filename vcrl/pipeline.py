"""The whole study in one run directory: ``vcrl run`` calls ``run_pipeline``.

The stages are those of ``vcrl.stages.PIPELINE``, in order (each reads its inputs from the run directory and
writes its outputs there): ``ppo-numeric`` (numeric PPO agents per task and seed), ``record`` (the SRL dataset
of every task, sampled from its numeric agent), ``encode`` (SRL oracle, forgetting model and CSRL over the task
sequence), ``ppo-vision`` (PPO agents on backbone features, SRL and CSRL latents), ``hyperfit`` (per observation type
and hypernetwork seed, the hypernetwork that regenerates every task's agent), ``eval`` (every agent and
regenerated agent, the comparison tables and figures), ``rerun`` (one Rerun recording of the run) and
``report`` (report.md and report.html).

``RUN/pipeline.json`` records the scale, its numbers, the vcrl version and each finished stage with its
duration. A finished stage is skipped; an interrupted one continues from what it kept (snapshots, shards,
per-task checkpoints, the evaluation cache). Every number of a scale is in ``vcrl.scales.SCALES`` and printed
into the report.
"""

from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path

from vcrl.checkpoints import RunError, changed_numbers, jsonable, package_versions, write_json
from vcrl.envs.task import check_tasks
from vcrl.parallel import quiet_lightning
from vcrl.rerun_io import RerunSink
from vcrl.run_dir import PIPELINE_MANIFEST, RunDir
from vcrl.scales import SCALES, Scale
from vcrl.stages import StageContext, pipeline_stages


def scale_named(scale_name: str, tasks: list[str] | None = None, methods: list[str] | None = None) -> Scale:
    """The scale ``scale_name``, with another task sequence than its own where ``tasks`` names one, and one numeric
    agent through the sequence per seed with each of ``methods`` (``vcrl.methods``) where given."""
    from vcrl.methods import method_class

    if scale_name not in SCALES:
        raise RunError(f"unknown --scale {scale_name!r}: choose one of {', '.join(SCALES)}")
    scale = SCALES[scale_name]
    if tasks is not None:
        scale = replace(scale, tasks=tuple(check_tasks(tasks)))
    if methods:
        scale = replace(scale, sequence_methods=tuple(method_class(m).name for m in dict.fromkeys(methods)))
    return scale


def estimated_cost(scale: Scale, gpu: bool) -> dict[str, float]:
    """Rough hours per stage of ``scale`` from the stages' assumed rates (numeric PPO on the CPU either way)."""
    device = "cuda" if gpu else "cpu"
    return {
        stage.name: stage.estimate(stage.config(scale, device), scale, gpu).seconds / 3600
        for stage in pipeline_stages()
    }


def dry_run(
    scale_name: str,
    device: str = "auto",
    tasks: list[str] | None = None,
    echo=print,
    stages: list[str] | None = None,
    methods: list[str] | None = None,
) -> list:
    """``vcrl run --dry-run``: every stage of ``scale_name`` (or those named in ``stages``) at its real sizes for a
    few iterations, in a scratch directory deleted afterwards (``vcrl.dry_run``); echoes the measured, projected
    and estimated cost of each as a Markdown table and returns the rows (``vcrl.dry_run.StageCost``)."""
    from vcrl.devices import resolve_device
    from vcrl.dry_run import cost_table, measure_stages

    scale, device = scale_named(scale_name, tasks, methods), resolve_device(device)
    costs = measure_stages(scale, device, stages, echo)
    echo(cost_table(costs, scale, device))
    return costs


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
    methods: list[str] | None = None,
) -> dict:
    """Run (or continue) every stage of ``scale_name`` in ``run``; returns the pipeline manifest. ``progress``:
    a bar per agent, dataset and evaluation; ``verbose``: also Lightning's banners and per-epoch bars;
    ``tasks``: another task sequence than the scale's (any registered tasks, in order); ``methods``: continual-RL
    methods whose agents go through the sequence beside the study's (``vcrl ppo --sequence``)."""
    from vcrl.devices import resolve_device

    scale = scale_named(scale_name, tasks, methods)
    device = resolve_device(device)
    stages = pipeline_stages()
    configs = {stage.name: stage.config(scale, device) for stage in stages}
    configs["encode"].validate()  # a sequence no stage can learn is refused before anything trains
    run = RunDir(run)
    with run.hold(run.path):
        return _run_stages(run, scale, stages, configs, device, rerun, force, progress, echo, verbose)


def _run_stages(run: RunDir, scale: Scale, stages, configs, device, rerun, force, progress, echo, verbose) -> dict:
    import vcrl

    path = run.pipeline_manifest
    manifest = run.claim(
        run.path, "run", lambda m: _mismatch(m, scale, vcrl.__version__), None, force, PIPELINE_MANIFEST, "vcrl run"
    )
    if manifest is None:
        run.path.mkdir(parents=True, exist_ok=True)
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
    ctx = StageContext(device, progress, verbose, rerun, echo)
    for stage in stages:
        name = stage.name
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
            stage.run(run, configs[name], ctx)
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
    if changed_numbers(manifest.get("config") or {}, jsonable(asdict(scale))):
        return f"was run with other {scale.name}-scale numbers ({manifest.get('config')})"
    return None
