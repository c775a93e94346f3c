"""Seconds per full-size CSRL step with the look-ahead regulariser (93 M-parameter hypernetwork, batch 512,
the second task) with glibc's default allocator and with ``vcrl.processes.keep_freed_memory`` (what
``vcrl encode`` sets), alternating in one process; prints the medians and their ratio.

By default glibc maps each allocation above 32 MB afresh, so every 372 MB gradient of the output layer
pays a page fault per 4 kB page on first touch; kept, freed pages are reused.

    .venv/bin/python benchmarks/csrl_allocator.py [--rounds 3] [--steps 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
from pathlib import Path

import torch
from srl_throughput import csrl_batch, csrl_step, time_it

from vcrl.models.learners import SRLLearner
from vcrl.processes import keep_freed_memory

RESULTS = Path(__file__).parent / "results" / "csrl_allocator.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two allocators")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per measurement (after one warm-up)")
    args = parser.parse_args()
    torch.manual_seed(0)
    learner = SRLLearner(1280, ["reaching", "pushing"], "csrl")
    learner.start_task(1)  # the second task: the regulariser is active
    trainable = [p for p in learner.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=3e-3, fused=True)
    data = csrl_batch(1280)

    def seconds_per_step() -> float:
        return time_it(lambda: csrl_step(learner, optimizer, trainable, data), args.steps)

    times: dict[str, list[float]] = {"default": [], "kept": []}
    for _ in range(args.rounds):
        keep_freed_memory(False)
        times["default"].append(seconds_per_step())
        if not keep_freed_memory(True):
            raise SystemExit("this C library does not take mallopt: nothing to compare")
        times["kept"].append(seconds_per_step())
    medians = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "threads": torch.get_num_threads(),
        "seconds_per_step": times,
        "median_s": medians,
        "speedup": medians["default"] / medians["kept"],
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
        "goal_s": 1.0,
    }
    print(f"CSRL look-ahead step, {torch.get_num_threads()} threads, median of {args.rounds} x {args.steps} steps:")
    print(f"  glibc's default allocator: {medians['default']:.2f} s  {times['default']}")
    print(f"  freed memory kept (vcrl encode): {medians['kept']:.2f} s  {times['kept']}")
    print(f"  speed-up {result['speedup']:.2f}x; peak memory {result['peak_rss_gb']:.2f} GB; goal <= 1.0 s")
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
