"""Images/s of vcrl's backbone path vs a naive fp32 torchvision-style loop, with the feature error.

In one run, for each backbone, on real camera frames of both tasks (batch 64 at 224^2):
  - shipped: vcrl.models.backbone.Backbone as the commands run it (OpenVINO on the CPU, bf16
    where the processor has it);
  - torch:   the torch runtime (``--backbone-runtime torch``: channels-last, bf16 autocast), the
    reference path (and what CUDA uses);
  - naive:   torchvision's transforms per image, then the fp32 network on the NCHW batch.
The relative error is ||f - f_naive|| / ||f_naive|| over the batch.

    .venv/bin/python benchmarks/encode_throughput.py [--batch 64] [--repeats 2]

Goal (2 cores): >= 4x for DenseNet121 at <= 1 % relative error. Without an
ImageNet file for DenseNet121 (--densenet-weights FILE) the benchmark uses random weights
whose batch-norm statistics are re-estimated on the camera frames: speed does not depend
on the weights' values, and calibrated statistics keep the activations at the scale of a
trained net (raw random statistics let them grow through 121 layers, and then bf16's error
says nothing about the real backbone).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from torchvision.transforms import v2


def camera_frames(n: int) -> np.ndarray:
    from vcrl.envs import IiwaBatch

    frames = []
    for task in ("reaching", "pushing"):
        batch = IiwaBatch(task, n // 2, "image", seed=0)
        batch.reset()
        rng = np.random.default_rng(0)
        for _ in range(20):  # move the arms so frames differ
            images, *_ = batch.step(rng.uniform(-1, 1, (n // 2, 3)))
        frames.append(images)
    return np.concatenate(frames)


def naive_features(net, frames: np.ndarray) -> np.ndarray:
    transform = v2.Compose(
        [
            v2.ToImage(),
            v2.ToDtype(torch.float32, scale=True),
            v2.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]),
        ]
    )
    with torch.no_grad():
        x = torch.stack([transform(frame) for frame in frames])
        return net(x).numpy()


def calibrated_random_densenet(frames: np.ndarray, path: str) -> str:
    """Save a random DenseNet121 whose batch-norm statistics are those of ``frames``."""
    from torchvision.models import densenet121

    from vcrl.models.backbone import preprocess

    net = densenet121(weights=None)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None  # cumulative average over the calibration batches
    net.train()
    with torch.no_grad():
        for chunk in np.array_split(frames, 4):
            net(preprocess(torch.from_numpy(chunk)))
    torch.save(net.state_dict(), path)
    return path


def measure(fn, repeats: int) -> float:
    fn()  # warm-up (oneDNN picks its kernels on the first call)
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - started)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--densenet-weights", default=None)
    args = parser.parse_args()
    import tempfile

    from vcrl.models.backbone import Backbone

    frames = camera_frames(args.batch)
    report = {"batch": args.batch, "threads": torch.get_num_threads(), "backbones": {}}
    tmp = tempfile.TemporaryDirectory()
    densenet_weights = args.densenet_weights or calibrated_random_densenet(frames, f"{tmp.name}/densenet121.pth")
    for name in ("efficientnet-lite0", "densenet121"):
        kwargs = {"weights": densenet_weights} if name == "densenet121" else {}
        shipped = Backbone(name, **kwargs)
        torch_path = Backbone(name, runtime="torch", **kwargs)
        naive = Backbone(name, fast=False, **kwargs).net  # same weights, plain fp32 NCHW
        fast_s = measure(lambda shipped=shipped: shipped(frames), args.repeats)
        torch_s = measure(lambda torch_path=torch_path: torch_path(frames), args.repeats)
        naive_s = measure(lambda naive=naive: naive_features(naive, frames), args.repeats)
        f_fast, f_torch, f_naive = shipped(frames), torch_path(frames), naive_features(naive, frames)
        report["backbones"][name] = {
            "shipped_images_per_s": len(frames) / fast_s,
            "torch_runtime_images_per_s": len(frames) / torch_s,
            "naive_fp32_images_per_s": len(frames) / naive_s,
            "speedup": naive_s / fast_s,
            "speedup_over_torch_runtime": torch_s / fast_s,
            "relative_feature_error": float(np.linalg.norm(f_fast - f_naive) / np.linalg.norm(f_naive)),
            "torch_runtime_relative_feature_error": float(np.linalg.norm(f_torch - f_naive) / np.linalg.norm(f_naive)),
            "runtime": shipped.runtime,
            "precision": shipped.precision,
            "weights": "ImageNet"
            if name == "efficientnet-lite0" or args.densenet_weights
            else "random, BN calibrated on the frames",
        }
    report["goals"] = {"densenet121_speedup_min": 4.0, "densenet121_relative_error_max": 0.01}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
