"""Points/s of `vcrl record` beside the legacy image path, and bytes per point on disk.

Records one batch-episode (NUM_ENVS x 249 points) of a task with the default backbone into a
temporary run, twice in one process: as shipped (OpenVINO backbone on the CPU, 8-bit camera
pictures) and on the legacy image path of ``legacy_image_path.py`` (the torch backbone runtime,
bf16 channels-last, and the renderer's float picture converted to 8 bits in numpy; "before" in the
results). Prints both rates, their ratio and the bytes per
point of each file kind.

    .venv/bin/python benchmarks/record_throughput.py [--num-envs 16] [--task pushing]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "record_throughput.json"


def timed_record(task: str, num_envs: int, before: bool) -> dict:
    from legacy_image_path import backbone_runtime, picture_format

    from vcrl.record import RecordConfig, record

    config = RecordConfig(
        task=task, points=1, num_envs=num_envs, keep_images=True, backbone_runtime=backbone_runtime(before)
    )
    with picture_format(before), tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        directory = record(tmp, config, progress=False)
        seconds = time.perf_counter() - started
        sizes = {
            kind: sum(p.stat().st_size for p in Path(directory).glob(pattern))
            for kind, pattern in (("features", "*.features.*.h5"), ("steps_and_images", "shard_?????.h5"))
        }
    points = config.points_per_shard
    return {
        "points": points,
        "seconds": seconds,
        "points_per_s": points / seconds,
        "bytes_per_point": {kind: size / points for kind, size in sizes.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--task", default="pushing")
    args = parser.parse_args()
    before = timed_record(args.task, args.num_envs, before=True)
    shipped = timed_record(args.task, args.num_envs, before=False)
    report = {
        "task": args.task,
        "num_envs": args.num_envs,
        "shipped": shipped,
        "before": before,
        "speedup": shipped["points_per_s"] / before["points_per_s"],
        "goal_speedup_min": 2.0,
        "note": "steps_and_images holds the gzip-compressed 224x224 frames and the step arrays",
    }
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    print(
        f"\nvcrl record, {args.task}, {args.num_envs} instances: {shipped['points_per_s']:.1f} points/s "
        f"vs {before['points_per_s']:.1f} before ({report['speedup']:.2f}x)"
    )


if __name__ == "__main__":
    main()
