"""SRL speed and memory: vectorised priors vs a per-sample loop, CSRL with vs without look-ahead.

In one run:
  1. training samples/s of the five priors (forward + backward) as vcrl computes them,
     vs a straightforward per-sample Python loop of the same maths (goal >= 20x);
  2. one CSRL training step at full size (1280-d EfficientNet features or --feature-dim,
     batch 256 anchors + partners) with the look-ahead regulariser vs a plain step
     (goal <= 2.5x);
  3. peak memory (max RSS) of the process after the CSRL steps (goal < 4 GB).

    .venv/bin/python benchmarks/srl_throughput.py [--feature-dim 1280] [--steps 3]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time

import numpy as np
import torch

from vcrl.models.priors import PRIOR_WEIGHTS, priors_loss


def loop_priors(s_prev, s, pairs):
    """The same priors, one sample at a time (the habit this project does not keep)."""
    def norm(x):
        return torch.sqrt(torch.sum(x * x) + 1e-6)
    ds = s - s_prev
    slowness = sum(torch.sum(ds[i] ** 2) for i in range(len(ds))) / len(ds)
    a, b = pairs["random"]
    variability = sum(torch.exp(-norm(s[i] - s[j])) for i, j in zip(a.tolist(), b.tolist())) / len(a)
    a, b = pairs["same_action"]
    prop = sum((norm(ds[j]) - norm(ds[i])) ** 2 for i, j in zip(a.tolist(), b.tolist())) / len(a)
    rep = sum(torch.exp(-torch.sum((s[i] - s[j]) ** 2)) * torch.sum((ds[i] - ds[j]) ** 2) for i, j in zip(a.tolist(), b.tolist())) / len(a)
    a, b = pairs["same_action_other_reward"]
    caus = sum(torch.exp(-torch.sum((s[i] - s[j]) ** 2)) for i, j in zip(a.tolist(), b.tolist())) / len(a)
    terms = {"slowness": slowness, "variability": variability, "proportionality": prop, "repeatability": rep, "causality": caus}
    return sum(PRIOR_WEIGHTS[k] * v for k, v in terms.items())


def time_it(fn, repeats):
    fn()
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - started) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--feature-dim", type=int, default=1280)
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    torch.manual_seed(0)
    batch = 512  # 256 anchors + 256 partners
    idx = torch.arange(256)
    pairs = {"random": (torch.arange(batch), torch.randperm(batch)), "same_action": (idx, idx + 256),
             "same_action_other_reward": (idx[:128], idx[:128] + 256)}
    s_prev = torch.randn(batch, 128, requires_grad=True)
    s = torch.randn(batch, 128, requires_grad=True)

    def vectorised():
        priors_loss(s_prev, s, pairs)[0].backward()

    def looped():
        loop_priors(s_prev, s, pairs).backward()

    vec_s, loop_s = time_it(vectorised, 20), time_it(looped, 2)
    np.testing.assert_allclose(priors_loss(s_prev, s, pairs)[0].item(), loop_priors(s_prev, s, pairs).item(), rtol=1e-4)

    from vcrl.models.learners import SRLLearner

    learner = SRLLearner(args.feature_dim, ["reaching", "pushing"], "csrl")
    learner.start_task(1)  # the second task: the regulariser is active
    optimizer = torch.optim.Adam([p for p in learner.parameters() if p.requires_grad], lr=3e-3)
    data = {"prev_features": torch.randn(batch, args.feature_dim), "features": torch.randn(batch, args.feature_dim),
            "prev_prev_action": torch.rand(batch, 3), "prev_action": torch.rand(batch, 3), "reward": torch.rand(batch),
            "state": torch.rand(batch, 32), "pairs": pairs}
    from vcrl.models.hypernet import adam_candidate_step, output_regulariser

    def step(lookahead: bool):
        optimizer.zero_grad()
        loss, probe, _ = learner.task_loss(data)
        if lookahead:
            (loss + probe).backward(retain_graph=True)
            delta = adam_candidate_step(optimizer, learner.hnet.theta())
            output_regulariser(learner.hnet, learner.targets, delta).backward()
        else:
            (loss + probe).backward()
        optimizer.step()

    plain_s = time_it(lambda: step(False), args.steps)
    look_s = time_it(lambda: step(True), args.steps)
    report = {
        "priors_batch": batch,
        "vectorised_samples_per_s": batch / vec_s,
        "loop_samples_per_s": batch / loop_s,
        "priors_speedup": loop_s / vec_s,
        "csrl_hypernetwork_parameters": sum(p.numel() for p in learner.hnet.parameters()),
        "csrl_step_s_plain": plain_s,
        "csrl_step_s_lookahead": look_s,
        "lookahead_over_plain": look_s / plain_s,
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
        "feature_dim": args.feature_dim,
        "goals": {"priors_speedup_min": 20, "lookahead_over_plain_max": 2.5, "peak_rss_gb_max": 4},
    }
    print(json.dumps(report, indent=2))
    assert math.isfinite(report["lookahead_over_plain"])


if __name__ == "__main__":
    main()
