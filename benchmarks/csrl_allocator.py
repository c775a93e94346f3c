"""How the CSRL step gets its memory: the full-size look-ahead step and a real ``vcrl encode`` under four
allocators, each measurement in a fresh process, alternating; prints medians, ratios, page faults, peak memory.

The four ways:
- default: glibc's allocator as it comes: every allocation above 32 MB mapped afresh, so each 372 MB
  gradient of the output layer pays a page fault per 4 kB page (93k) on first touch;
- kept: ``mallopt`` with no mmap per large allocation and no trimming, freed blocks reused
  (``vcrl.processes.freed_memory_kept``, what ``vcrl encode`` trains inside);
- huge pages: torch asks the kernel for 2 MB transparent huge pages on allocations of 2 MB and more
  (``THP_MEM_ALLOC_ENABLE=1``, read once at torch's start, where the kernel's THP mode is ``madvise``
  or ``always``): 512 times fewer faults, but the kernel still zeroes every fresh page;
- huge pages + kept: both.

Part ``step``: seconds per full-size CSRL step with the look-ahead regulariser (93 M-parameter hypernetwork,
batch 512, the second task). Part ``encode``: seconds of ``vcrl encode --learner csrl`` over reaching then
pushing at the demo scale's points and epochs (recorded once by ``vcrl record`` unless ``--run`` names a
run that has both datasets).

    .venv/bin/python benchmarks/csrl_allocator.py [--part step|encode|all] [--rounds 2] [--steps 3] [--run DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "csrl_allocator.json"
WAYS = {  # name: (THP_MEM_ALLOC_ENABLE, keep freed memory)
    "default": ("0", False),
    "kept": ("0", True),
    "huge pages": ("1", False),
    "huge pages + kept": ("1", True),
}


def child(way: str, steps: int) -> None:
    """One measurement in this (fresh) process: prints seconds per step and page faults per step as JSON."""
    from vcrl.processes import freed_memory_kept

    with freed_memory_kept() if WAYS[way][1] else contextlib.nullcontext(True) as applied:
        if not applied:
            raise SystemExit("this C library does not take mallopt: nothing to compare")
        step_in_this_process(steps)


def step_in_this_process(steps: int) -> None:
    import torch
    from srl_throughput import csrl_batch, csrl_on_last_task, csrl_step, time_it

    torch.manual_seed(0)
    learner, trainable, optimizer = csrl_on_last_task(1280, ["reaching", "pushing"])
    data = csrl_batch(1280)
    csrl_step(learner, optimizer, trainable, data)  # Adam's moments allocated; time_it warms up once more
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    seconds = time_it(lambda: csrl_step(learner, optimizer, trainable, data), steps)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / (steps + 1)
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(json.dumps({"s": seconds, "faults": faults, "rss_gb": rss_gb, "threads": torch.get_num_threads()}))


def encode_child(way: str, run: str) -> None:
    """``vcrl encode --learner csrl`` in this (fresh) process with ``way``'s allocator; prints seconds as JSON."""
    import vcrl.encode
    from vcrl.cli import main as cli
    from vcrl.processes import freed_memory_kept
    from vcrl.scales import SCALES

    vcrl.encode.freed_memory_kept = freed_memory_kept if WAYS[way][1] else lambda: contextlib.nullcontext(False)
    epochs = SCALES["demo"].encode_epochs
    args = ["encode", "--run", run, "--learner", "csrl", "--epochs", str(epochs), "--force", "--quiet"]
    started = time.perf_counter()
    cli.main(args, standalone_mode=False)
    seconds = time.perf_counter() - started
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"s": seconds, "faults": usage.ru_minflt, "rss_gb": usage.ru_maxrss / 1024**2}))


def in_child(flag: str, way: str, thp: str, *args: str) -> dict:
    script = Path(__file__).resolve()
    out = subprocess.run(
        [sys.executable, str(script), flag, way, *args],
        env=dict(os.environ, THP_MEM_ALLOC_ENABLE=thp),
        cwd=script.parent,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def record_demo_data(run: Path) -> None:
    from vcrl.cli import main as cli
    from vcrl.scales import SCALES

    scale = SCALES["demo"]
    for task in ("reaching", "pushing"):
        if not (run / "data" / task / "manifest.json").is_file():
            points, envs = str(scale.record_points), str(scale.record_envs)
            cli.main(
                ["record", "--task", task, "--run", str(run), "--points", points, "--num-envs", envs, "--quiet"],
                standalone_mode=False,
            )


def compare(flag: str, rounds: int, *args: str) -> dict:
    """Every way in a fresh process (``flag``: which measurement), ``rounds`` times alternating; prints and returns
    the medians beside glibc's default, the page faults and the peak memory per way."""
    runs: dict[str, list[dict]] = {way: [] for way in WAYS}
    for _ in range(rounds):
        for way, (thp, _) in WAYS.items():
            runs[way].append(in_child(flag, way, thp, *args))
    medians = {way: statistics.median(r["s"] for r in rs) for way, rs in runs.items()}
    peaks = {way: max(r["rss_gb"] for r in rs) for way, rs in runs.items()}
    for way, s in medians.items():
        faults = statistics.median(r["faults"] for r in runs[way])
        ratio = medians["default"] / s
        print(f"  {way:18s} {s:6.2f} s  ({ratio:.2f}x)  {faults:9.0f} faults, peak {peaks[way]:.2f} GB")
    return {
        "runs": runs,
        "median_s": medians,
        "speedup_over_default": {way: medians["default"] / s for way, s in medians.items()},
        "peak_rss_gb": peaks,
    }


def step_part(rounds: int, steps: int) -> dict:
    print(f"CSRL look-ahead step, median of {rounds} processes x {steps} steps (faults: a step's):")
    result = compare("--child", rounds, "--steps", str(steps))
    print(f"  peak memory {max(result['peak_rss_gb'].values()):.2f} GB; goal <= 1.0 s, < 4 GB")
    return result | {"threads": result["runs"]["default"][0]["threads"], "goal_s": 1.0}


def encode_part(rounds: int, run: Path) -> dict:
    record_demo_data(run)
    print(f"vcrl encode --learner csrl, demo scale, median of {rounds} (faults: the whole process's):")
    return compare("--encode-child", rounds, "--run", str(run))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=["step", "encode", "all"], default="all")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of the ways, each in a fresh process")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per measurement (after two warm-ups)")
    parser.add_argument("--run", type=Path, help="run with reaching and pushing recorded (default: record them)")
    parser.add_argument("--child", choices=list(WAYS), help=argparse.SUPPRESS)
    parser.add_argument("--encode-child", choices=list(WAYS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child, args.steps)
    if args.encode_child:
        return encode_child(args.encode_child, str(args.run))
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    result = {"kernel_thp_mode": thp.read_text().strip() if thp.exists() else "none"}
    print(f"kernel transparent huge pages: {result['kernel_thp_mode']}")
    if args.part in ("step", "all"):
        result["step"] = step_part(args.rounds, args.steps)
    if args.part in ("encode", "all"):
        with contextlib.ExitStack() as stack:
            run = args.run or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="vcrl-alloc-")))
            result["encode"] = encode_part(args.rounds, run)
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
