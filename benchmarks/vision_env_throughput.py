"""Steps/s of the image-based environments (features, csrl) vs a naive loop and vs the backbone alone.

For 1, 16 and 100 instances, in one run:
- ``vcrl``, 1 worker: ``make_vec_env(..., obs_mode, observer=...)``: all instances rendered,
  the batch through the backbone as shipped (OpenVINO on the CPU), then the CSRL encoder for ``csrl``;
- ``vcrl``, one worker per core: the same split over single-threaded processes
  (``envs/sharded.py``, what ``vcrl ppo`` uses on the CPU), so one renders while another
  runs its backbone;
- ``sequential``: vcrl in one process with its image step as it was before render and backbone
  overlapped: every frame drawn, then the backbone over all of them (vcrl draws a batch of 16 and
  starts its backbone pass asynchronously, on one OpenVINO thread, while it draws the next);
- ``before``: the same workers on the legacy image path (``legacy_image_path.py``): the torch
  backbone runtime (bf16 channels-last) and the renderer's float picture converted to 8 bits in
  numpy (``VCRL_PICTURE_FORMAT``, which the spawned workers inherit);
- ``naive``: the same instances stepped one at a time, each frame through an fp32 backbone
  (and the encoder, regenerated from the hypernetwork every step for ``csrl``), the way a
  per-environment gym wrapper would do it;
- ``backbone``: the shipped backbone alone on batches of the same size (the limit);
- ``env``: the image environment alone (physics and rendering, no backbone).

The CPU time (all threads of the process) per frame of ``backbone`` and ``env`` gives two
ceilings that no scheduling within one process can beat: a step needs at least their sum of
CPU time, so with every core busy all the time it reaches at most
``backbone / (backbone + env)`` of the backbone alone, and at most
``naive step time / ((backbone + env) / cores)`` times the naive loop. (Single-threaded
workers can pass them where one backbone thread per core costs less CPU per frame than two
threads sharing a batch.)

``of slower`` is the fraction of the slower of backbone alone and env alone (each of them
uses every core); ``all cores/s`` is the rate at which the CPU time of the two together keeps
every core busy, the physical limit of a machine that must do both.

The CSRL encoder is a freshly initialised full-size hypernetwork (speed does not depend on
its training). Goals (2 cores, the ``goals`` of the results): vcrl >= 8x naive, >= 80 % of the backbone
alone, >= 2x the legacy path, >= 90 % of the slower of backbone alone and env alone, >= 90 % of
``all cores/s``.

    .venv/bin/python benchmarks/vision_env_throughput.py [--quick]
"""

from __future__ import annotations

import argparse
import functools
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

INSTANCES = (1, 16, 100)
RESULTS = Path(__file__).parent / "results" / "vision_env_throughput.json"


def make_learner():
    from vcrl.models.backbone import DEFAULT_BACKBONE, FEATURE_DIMS
    from vcrl.models.learners import SRLLearner

    learner = SRLLearner(
        FEATURE_DIMS[DEFAULT_BACKBONE], ["reaching", "pushing"], "csrl", backbone={"name": DEFAULT_BACKBONE}
    )
    learner.current = 1
    return learner.eval()


def save_learner(learner, path: Path) -> Path:
    """The learner as the Lightning checkpoint `vcrl encode` would write (for the sharded workers)."""
    import lightning

    torch.save(
        {
            "state_dict": learner.state_dict(),
            "hyper_parameters": dict(learner.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        path,
    )
    return path


class Sequential:
    """An observer whose backbone starts only once every frame is drawn (the image step before render and backbone
    overlapped): ``observe`` as ``VisionObserver.__call__`` on ``world.render_images()``."""

    def __init__(self, observer):
        self.observer = observer

    def __getattr__(self, name):
        return getattr(self.observer, name)

    def observe(self, world, prev_action):
        return self.observer(world.render_images(), prev_action)


def vcrl_steps_per_s(
    obs: str,
    n: int,
    steps: int,
    learner,
    workers: int = 1,
    encoder: Path | None = None,
    before: bool = False,
    overlap: bool = True,
) -> float:
    from legacy_image_path import backbone_runtime, picture_format

    from vcrl.envs.sharded import ShardedVecEnv
    from vcrl.envs.vec import make_vec_env, observation_space
    from vcrl.models.backbone import Backbone
    from vcrl.observers import ObservationSource, VisionObserver, make_observer

    runtime = backbone_runtime(before)
    with picture_format(before):  # read when the worlds are built, here and in the spawned workers
        observer = VisionObserver(obs, "reaching", Backbone(runtime=runtime), learner if obs == "csrl" else None)
        if not overlap:
            observer = Sequential(observer)
        if workers == 1:
            env = make_vec_env("reaching", n, obs, seed=0, observer=observer)
        else:  # what `vcrl ppo` does on the CPU: one single-threaded worker per core
            source = ObservationSource(
                obs, "reaching", encoder=str(encoder) if obs == "csrl" else None, backbone_runtime=runtime
            )
            env = ShardedVecEnv(
                "reaching",
                n,
                obs,
                0,
                functools.partial(make_observer, source),
                observation_space(obs, observer),
                workers,
                max(1, torch.get_num_threads() // workers),
            )
    env.reset()
    rng = np.random.default_rng(0)
    env.step(rng.uniform(-1, 1, (n, 3)))  # first frame compiles shaders: not timed
    started = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (n, 3)))
    rate = n * steps / (time.perf_counter() - started)
    env.close()
    return rate


def naive_steps_per_s(obs: str, n: int, steps: int, learner) -> float:
    from vcrl.envs.vec import IiwaBatch
    from vcrl.models.backbone import Backbone

    backbone = Backbone(fast=False)
    envs = [IiwaBatch("reaching", 1, "image", seed=k) for k in range(n)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(0)

    def step_all():
        for env in envs:
            action = rng.uniform(-1, 1, (1, 3))
            frame, *_ = env.step(action)
            features = backbone(frame)
            if obs == "csrl":
                with torch.no_grad():
                    learner.encode(torch.from_numpy(features), torch.as_tensor(action, dtype=torch.float32), "reaching")

    step_all()
    started = time.perf_counter()
    for _ in range(steps):
        step_all()
    rate = n * steps / (time.perf_counter() - started)
    for env in envs:
        env.close()
    return rate


def _timed(run, frames: int) -> tuple[float, float]:
    """(frames/s of wall time, CPU seconds per frame over all threads) of ``run()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return frames / (time.perf_counter() - wall), (time.process_time() - cpu) / frames


def backbone_alone(n: int, steps: int) -> tuple[float, float]:
    from vcrl.models.backbone import Backbone

    backbone = Backbone()
    frames = np.random.default_rng(0).integers(0, 256, (n, 224, 224, 3), dtype=np.uint8)
    backbone(frames)
    return _timed(lambda: [backbone(frames) for _ in range(steps)], n * steps)


def env_alone(n: int, steps: int) -> tuple[float, float]:
    from vcrl.envs.vec import IiwaBatch

    env = IiwaBatch("reaching", n, "image", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    env.step(rng.uniform(-1, 1, (n, 3)))  # first frame compiles shaders: not timed
    result = _timed(lambda: [env.step(rng.uniform(-1, 1, (n, 3))) for _ in range(steps)], n * steps)
    env.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames per configuration")
    parser.add_argument("--instances", default=",".join(map(str, INSTANCES)), help="comma-separated instance counts")
    args = parser.parse_args()
    frames = 100 if args.quick else 300
    learner = make_learner()
    encoder = save_learner(learner, Path(tempfile.mkdtemp()) / "csrl.ckpt")
    workers = torch.get_num_threads()
    results = []
    for n in [int(x) for x in args.instances.split(",")]:
        steps = max(3, frames // n)
        limit, backbone_cpu = backbone_alone(n, steps)
        env_rate, env_cpu = env_alone(n, steps)
        cores = torch.get_num_threads()
        for obs in ("features", "csrl"):
            naive = naive_steps_per_s(obs, n, max(2, steps // 3), learner)
            best_step_s = (backbone_cpu + env_cpu) / cores  # every core busy, nothing else to do
            before = vcrl_steps_per_s(obs, n, steps, learner, min(n, workers), encoder, before=True)
            sequential = vcrl_steps_per_s(obs, n, steps, learner, 1, overlap=False)
            for shards in sorted({1, min(n, workers)}):
                ours = vcrl_steps_per_s(obs, n, steps, learner, shards, encoder)
                results.append(
                    {
                        "obs": obs,
                        "instances": n,
                        "workers": shards,
                        "vcrl_steps_per_s": ours,
                        "before_steps_per_s": before,
                        "sequential_steps_per_s": sequential,
                        "speedup_vs_sequential": ours / sequential,
                        "speedup_vs_before": ours / before,
                        "ceiling_slower_alone": min(limit, env_rate),
                        "fraction_of_slower_alone": ours / min(limit, env_rate),
                        "ceiling_all_cores_busy": 1.0 / best_step_s,
                        "fraction_of_all_cores_busy": ours * best_step_s,
                        "naive_steps_per_s": naive,
                        "backbone_images_per_s": limit,
                        "speedup_vs_naive": ours / naive,
                        "fraction_of_backbone": ours / limit,
                        "env_alone_steps_per_s": env_rate,
                        "backbone_cpu_ms_per_frame": 1e3 * backbone_cpu,
                        "env_cpu_ms_per_frame": 1e3 * env_cpu,
                        "ceiling_fraction_of_backbone": backbone_cpu / (backbone_cpu + env_cpu),
                        "ceiling_speedup_vs_naive": 1.0 / (naive * best_step_s),
                    }
                )
                print(json.dumps(results[-1]), flush=True)
    report = {
        "threads": torch.get_num_threads(),
        "results": results,
        "goals": {
            "speedup_vs_naive_min": 8.0,
            "fraction_of_backbone_min": 0.8,
            "speedup_vs_before_min": 2.0,
            "fraction_of_slower_alone_min": 0.9,
            "fraction_of_all_cores_busy_min": 0.9,
        },
    }
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"\n{'obs':9} {'instances':>9} {'workers':>7} {'vcrl/s':>8} {'seq/s':>7} {'x seq':>6} {'before/s':>8} "
        f"{'x before':>8} {'naive/s':>8} "
        f"{'x naive':>8} {'backbone/s':>10} {'env/s':>7} {'of slower':>9} {'all cores/s':>11} {'of it':>6}"
    )
    for r in results:
        print(
            f"{r['obs']:9} {r['instances']:9d} {r['workers']:7d} {r['vcrl_steps_per_s']:8.1f} "
            f"{r['sequential_steps_per_s']:7.1f} {r['speedup_vs_sequential']:6.2f} "
            f"{r['before_steps_per_s']:8.1f} "
            f"{r['speedup_vs_before']:8.2f} {r['naive_steps_per_s']:8.1f} {r['speedup_vs_naive']:8.2f} "
            f"{r['backbone_images_per_s']:10.1f} {r['env_alone_steps_per_s']:7.1f} "
            f"{r['fraction_of_slower_alone']:9.0%} "
            f"{r['ceiling_all_cores_busy']:11.1f} {r['fraction_of_all_cores_busy']:6.0%}"
        )


if __name__ == "__main__":
    main()
