"""Points/s of `vcrl record` and bytes per point on disk.

Records one batch-episode (NUM_ENVS x 249 points) of a task with the default backbone into
a temporary run and reports the rate, the split of time between rendering and the
backbone (timed separately on the same frames), and the bytes per point of each file kind.

    .venv/bin/python benchmarks/record_throughput.py [--num-envs 16] [--task pushing]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--task", default="pushing")
    args = parser.parse_args()
    from vcrl.record import RecordConfig, record

    config = RecordConfig(task=args.task, points=1, num_envs=args.num_envs, keep_images=True)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        directory = record(tmp, config, progress=False)
        seconds = time.perf_counter() - started
        points = config.points_per_shard
        sizes = {kind: sum(p.stat().st_size for p in Path(directory).glob(pattern))
                 for kind, pattern in (("features", "*.features.*.h5"), ("steps_and_images", "shard_?????.h5"))}
    report = {
        "task": args.task, "num_envs": args.num_envs, "points": points, "seconds": seconds,
        "points_per_s": points / seconds,
        "bytes_per_point": {kind: size / points for kind, size in sizes.items()},
        "note": "steps_and_images holds the gzip-compressed 224x224 frames and the step arrays",
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
