"""What a new image world costs before its first picture, with the shader keeper and without it, side by side.

SAPIEN compiles the camera's shaders when a render context first takes a picture (seconds on lavapipe) and frees
them with the context's last scene. vcrl keeps one scene of the process's first rendering world alive
(``vcrl.envs.robot._SHADER_KEEPER``), so every later world finds them compiled. The baseline empties the keeper
and collects the closed world before each new one, which is how every world started before it existed. Both
ways run in one process, alternating, after one warm-up world that both pay; each round is one evaluation as
``vcrl eval`` runs it (``evaluate_policy``: a new world, ``--episodes`` episodes of 250 steps, the world closed)
with zero actions on camera pictures.

    .venv/bin/python benchmarks/image_world_start.py [--rounds 3] [--episodes 1] [--instances 2]

Prints the seconds to a world's first picture and per evaluation, each way, and their ratio; writes them with the
processor to benchmarks/results/image_world_start.json.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results" / "image_world_start.json"


def first_picture_seconds(instances: int) -> float:
    from vcrl.envs.vec import IiwaBatch

    batch = IiwaBatch("reaching", instances, "image", seed=0)
    started = time.perf_counter()
    batch.reset()
    seconds = time.perf_counter() - started
    batch.close()
    return seconds


def main() -> None:
    from srl_throughput import processor

    from vcrl.envs import robot
    from vcrl.envs.vec import ACTION_DIM
    from vcrl.scoring import evaluate_policy

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=1, help="episodes per evaluation (one per instance)")
    parser.add_argument("--instances", type=int, default=2, help="instances of the first-picture measurement")
    args = parser.parse_args()

    def still(obs):
        return np.zeros((len(obs), ACTION_DIM))

    first_picture_seconds(args.instances)  # the process's first compile: paid by both ways
    times: dict[str, dict[str, list[float]]] = {
        way: {"first_picture": [], "evaluation": []} for way in ("kept", "baseline")
    }
    for _ in range(args.rounds):
        for way in ("baseline", "kept"):
            for name in ("first_picture", "evaluation"):
                if way == "baseline":
                    robot._SHADER_KEEPER.clear()
                    gc.collect()
                started = time.perf_counter()
                if name == "first_picture":
                    first_picture_seconds(args.instances)
                else:
                    evaluate_policy("reaching", "image", still, episodes=args.episodes, seed=0)
                times[way][name].append(time.perf_counter() - started)
                print(f"# {way:8s} {name:13s} {times[way][name][-1]:6.2f} s")
    medians = {way: {name: statistics.median(v) for name, v in parts.items()} for way, parts in times.items()}
    report = {
        "processor": processor(),
        "date": time.strftime("%Y-%m-%d"),
        "rounds": args.rounds,
        "episodes_per_evaluation": args.episodes,
        "instances": args.instances,
        "seconds": times,
        "median_seconds": medians,
        "baseline_over_kept": {
            name: medians["baseline"][name] / medians["kept"][name] for name in ("first_picture", "evaluation")
        },
    }
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report["median_seconds"] | {"baseline_over_kept": report["baseline_over_kept"]}, indent=2))


if __name__ == "__main__":
    main()
