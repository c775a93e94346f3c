"""Seconds of ``vcrl eval`` on the same numeric snapshots three ways, side by side in one run: as vcrl scored them
before (every instance of a world parsing the iiwa's URDF and building its visual meshes, one snapshot after the
other), with the world built once per world but still one snapshot at a time (``--workers 1``), and as vcrl scores
them now (one worker process per core). Each way runs in a process of its own on a fresh copy of the same agents,
from an empty score cache; the scores must come out the same.

The agents are two short PPO runs (reaching and pushing, a snapshot every 500 steps): what is measured is scoring,
which costs the same for any weights.

    .venv/bin/python benchmarks/eval_run.py            # 12 snapshots, 100 episodes each
    .venv/bin/python benchmarks/eval_run.py --quick    # 6 snapshots, 20 episodes each
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from world_build import BEFORE, processor  # noqa: E402 - the per-instance build, rebuilt once for both benchmarks

RESULTS = Path(__file__).parent / "results" / "eval_run.json"

EVALUATE = """
import time
from vcrl.scoring import EvalConfig, evaluate_run
started = time.perf_counter()
evaluate_run({run!r}, EvalConfig(episodes={episodes}), progress=False, workers={workers!r})
print(time.perf_counter() - started)
"""


def _evaluate(agents: Path, episodes: int, workers: int | None, before: bool) -> tuple[float, str]:
    """(seconds, the ppo_eval.csv written) of one evaluation of a fresh copy of ``agents``."""
    run = Path(tempfile.mkdtemp())
    shutil.copytree(agents, run / "ppo")
    code = (BEFORE if before else "") + EVALUATE.format(run=str(run), episodes=episodes, workers=workers)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(out.stderr.strip().splitlines()[-1])
    return float(out.stdout.strip().splitlines()[-1]), (run / "eval" / "ppo" / "ppo_eval.csv").read_text()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    steps, episodes = (1000, 20) if args.quick else (2500, 100)

    from vcrl.parallel import cpu_cores
    from vcrl.ppo import PPOConfig, train_ppo

    source = Path(tempfile.mkdtemp())
    for task in ("reaching", "pushing"):
        config = PPOConfig(task=task, steps=steps, num_envs=2, snapshot_every=500, device="cpu")
        train_ppo(source, config, progress=False)
    snapshots = sum(1 for _ in source.glob("ppo/*/snapshots/*.zip"))
    ways = {"before": (1, True), "one process": (1, False), "vcrl": (None, False)}
    results = {"processor": processor(), "snapshots": snapshots, "episodes": episodes, "workers": cpu_cores()}
    tables = {}
    for name, (workers, before) in ways.items():
        results[f"{name}_s"], tables[name] = _evaluate(source / "ppo", episodes, workers, before)
        print(f"{name}: {results[f'{name}_s']:.1f} s", flush=True)
    results["same_scores"] = len(set(tables.values())) == 1
    results["speedup_vcrl_over_before"] = results["before_s"] / results["vcrl_s"]
    results["speedup_world_build"] = results["before_s"] / results["one process_s"]
    results["speedup_workers"] = results["one process_s"] / results["vcrl_s"]
    print(json.dumps(results, indent=2))
    if not args.quick:
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
