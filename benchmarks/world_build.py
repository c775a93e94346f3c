"""Seconds to build a numeric world, and to score one numeric snapshot (``vcrl eval``'s deterministic episodes, a
new world each), with the iiwa's URDF parsed once per world and a numeric world's links built without their visual
meshes (how vcrl builds them) against the URDF parsed and the visuals built for every instance (how it built them
before), side by side in one run.

Every measurement runs in a process of its own, the two ways alternating, ``--repeats`` times; the medians are
printed with their ratio. The agent is the study's actor-critic, untrained (its actions move the arm as a trained
one's do; the scores are not the point, and the two ways give bitwise the same ones).

    .venv/bin/python benchmarks/world_build.py            # 1, 16 and 100 instances; reaching and pushing, 100 episodes
    .venv/bin/python benchmarks/world_build.py --quick    # 1 and 100 instances; reaching, 20 episodes
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "world_build.json"

# The way before, rebuilt here: every instance parses the URDF and builds its links' visual meshes.
BEFORE = """
import vcrl.envs.robot as robot
import vcrl.envs.vec as vec

class PerInstanceParse(robot.IiwaWorld):
    def _robot_builder(self, scene):
        return None

    def _build_instance(self, sapien, scene, origin, builder):
        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        builder = loader.load_file_as_articulation_builder(str(robot.iiwa_urdf_path()))
        return super()._build_instance(sapien, scene, origin, builder)

vec.IiwaWorld = PerInstanceParse
"""

BUILD = """
import time
from vcrl.envs.vec import make_vec_env
make_vec_env("reaching", 1).close()  # warm-up: imports, the first scene
started = time.perf_counter()
env = make_vec_env({task!r}, {instances})
env.reset()
print(time.perf_counter() - started)
"""

SCORE = """
import time, torch
torch.set_num_threads(1)
from vcrl.agents import load_snapshot
from vcrl.scoring import evaluate_policy, snapshot_actor
model = load_snapshot({snapshot!r})
evaluate_policy({task!r}, "numeric", snapshot_actor(model), 2)  # warm-up: imports, the first scene
started = time.perf_counter()
result = evaluate_policy({task!r}, "numeric", snapshot_actor(model), {episodes})
print(repr(result.mean_distance_m), time.perf_counter() - started)
"""


def processor() -> str:
    with open("/proc/cpuinfo") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return f"{names[0]} x {len(names)}" if names else "unknown"


def _run(code: str, before: bool) -> list[str]:
    out = subprocess.run([sys.executable, "-c", (BEFORE if before else "") + code], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr.strip().splitlines()[-1])
    return out.stdout.strip().splitlines()[-1].split()


def _side_by_side(code: str, repeats: int) -> dict:
    seconds = {"before": [], "vcrl": []}
    outputs = {"before": set(), "vcrl": set()}
    for _ in range(repeats):
        for way in ("before", "vcrl"):
            *value, elapsed = _run(code, way == "before")
            seconds[way].append(float(elapsed))
            outputs[way].add(tuple(value))
    before, ours = statistics.median(seconds["before"]), statistics.median(seconds["vcrl"])
    entry = {"before_s": before, "vcrl_s": ours, "speedup": before / ours, "runs": seconds}
    if outputs["vcrl"] != {()}:
        entry["same_scores"] = outputs["before"] == outputs["vcrl"]
    return entry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    sizes, tasks, episodes = (
        ((1, 100), ("reaching",), 20) if args.quick else ((1, 16, 100), ("reaching", "pushing"), 100)
    )

    from vcrl.agents import new_model, save_snapshot
    from vcrl.envs.vec import make_vec_env

    env = make_vec_env("reaching", 1)
    snapshot = str(save_snapshot(new_model(env, seed=0), Path(tempfile.mkdtemp())))
    env.close()
    results = {"processor": processor(), "repeats": args.repeats, "episodes": episodes}
    for task in tasks:
        for instances in sizes:
            key = f"build {task} x{instances}"
            results[key] = _side_by_side(BUILD.format(task=task, instances=instances), args.repeats)
            print(
                f"{key}: {results[key]['before_s']:.3f} s -> {results[key]['vcrl_s']:.3f} s "
                f"({results[key]['speedup']:.2f}x)",
                flush=True,
            )
        key = f"score {task}, {episodes} episodes"
        results[key] = _side_by_side(SCORE.format(snapshot=snapshot, task=task, episodes=episodes), args.repeats)
        print(
            f"{key}: {results[key]['before_s']:.2f} s -> {results[key]['vcrl_s']:.2f} s "
            f"({results[key]['speedup']:.2f}x, same scores: {results[key]['same_scores']})",
            flush=True,
        )
    if not args.quick:
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
