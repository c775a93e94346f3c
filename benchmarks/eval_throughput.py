"""Seconds to score one numeric PPO snapshot (``vcrl eval``'s 100 deterministic episodes), with torch's default
threads (how vcrl evaluated before) against one thread (how it evaluates numeric agents now), side by side in one
run on the same snapshot, episodes and seed.

Each setting runs in a process of its own, twice: alone on the machine, and beside a second process that keeps one
core busy (a PPO agent training, as in a sweep or ``vcrl run``, where evaluation shares the cores). The agent is the
study's actor-critic, untrained (its actions move the arm as a trained one's do; the scores are not the point).

    .venv/bin/python benchmarks/eval_throughput.py            # pushing and reaching, 100 episodes at 100 instances
    .venv/bin/python benchmarks/eval_throughput.py --quick    # reaching, 20 episodes
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "eval_throughput.json"


def processor() -> str:
    with open("/proc/cpuinfo") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return f"{names[0]} x {len(names)}" if names else "unknown"


def _busy(stop) -> None:
    """Keep one core busy until ``stop`` is set (another process's work, as a sweep's PPO agent)."""
    x = 0
    while not stop.is_set():
        for i in range(100_000):
            x += i * i


def _score(snapshot: str, task: str, episodes: int, threads: int | None) -> float:
    """Seconds for one evaluation of ``snapshot`` on ``task`` (``threads`` None: torch's default)."""
    code = f"""
import time, torch
from vcrl.agents import load_snapshot
from vcrl.scoring import evaluate_policy, snapshot_actor
if {threads!r} is not None:
    torch.set_num_threads({threads!r})
model = load_snapshot({snapshot!r})
evaluate_policy({task!r}, "numeric", snapshot_actor(model), 2)  # warm-up: imports, the first scene
started = time.perf_counter()
evaluate_policy({task!r}, "numeric", snapshot_actor(model), {episodes})
print(time.perf_counter() - started)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    tasks, episodes = (("reaching",), 20) if args.quick else (("reaching", "pushing"), 100)

    import torch

    from vcrl.agents import new_model, save_snapshot
    from vcrl.envs.vec import make_vec_env

    directory = Path(tempfile.mkdtemp())
    env = make_vec_env("reaching", 1)
    snapshot = str(save_snapshot(new_model(env, seed=0), directory))
    env.close()
    results = {"processor": processor(), "torch_threads_default": torch.get_num_threads(), "episodes": episodes}
    for task in tasks:
        for load in ("alone", "beside a busy core"):
            stop = mp.Event()
            busy = mp.Process(target=_busy, args=(stop,)) if load != "alone" else None
            if busy is not None:
                busy.start()
                time.sleep(0.5)
            try:
                before = _score(snapshot, task, episodes, None)
                after = _score(snapshot, task, episodes, 1)
            finally:
                if busy is not None:
                    stop.set()
                    busy.join()
            results[f"{task} {load}"] = {"default_threads_s": before, "one_thread_s": after, "speedup": before / after}
    print(json.dumps(results, indent=2))
    for key, value in results.items():
        if isinstance(value, dict):
            before, after = value["default_threads_s"], value["one_thread_s"]
            print(f"{key}: {before:.1f} s -> {after:.1f} s ({value['speedup']:.2f}x)")
    if not args.quick:
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
