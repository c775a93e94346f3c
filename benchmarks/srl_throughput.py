"""SRL speed and memory: vectorised priors vs a per-sample loop, CSRL with vs without look-ahead, the baselines'
steps vs forgetting's.

In one run:
  1. training samples/s of the five priors (forward + backward) as vcrl computes them,
     vs a straightforward per-sample Python loop of the same maths (goal >= 20x);
  2. one CSRL training step at full size (1280-d EfficientNet features or --feature-dim,
     batch 256 anchors + partners) with the look-ahead regulariser vs a plain step
     (goal <= 2.5x), as vcrl takes it (fused Adam, the candidate step in one chunked sweep)
     and on the unfused baseline ("before" in the results: Adam's per-tensor loop, the candidate
     step in nine whole-tensor passes), side by side (goal: <= 1.0 s with the look-ahead on 2 cores);
  3. peak memory (max RSS) of the process after the CSRL steps (goal < 4 GB);
  4. the look-ahead step of the K-th task of a sequence, K = 2, 4, 8 (K - 1 earlier tasks under the
     regulariser), as vcrl takes it (every earlier task through the hypernetwork in one batch) and
     with the regulariser summed one earlier task at a time (the baseline), side by side (goal:
     K = 8 costs <= 1.5x K = 2);
  5. one training step of each baseline learner (ewc, si, replay, multitask) vs the forgetting learner's on the
     same batch, at the last position of a two-task sequence (the penalties and the rehearsal active), full
     size, each run through its own ``training_step`` under a minimal Lightning Trainer (goal: ewc and si
     <= 1.5x forgetting; replay and multitask process more points per step, so their ratio is reported beside
     their points), and replay's and multitask's step at the last position of a K-task sequence, K = 2, 4, 8,
     against K = 2.

    .venv/bin/python benchmarks/srl_throughput.py [--feature-dim 1280] [--steps 3] [--sequence-lengths 2,4,8]
        [--learner-steps 20] [--only-learners]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from vcrl.models.priors import PRIOR_WEIGHTS, priors_loss

RESULTS = Path(__file__).parent / "results" / "srl_throughput.json"


def processor() -> str:
    """The CPU's model name (the memory-bound CSRL step differs by 2-3x between the machines it ran on)."""
    with open("/proc/cpuinfo") as f:
        names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    return f"{names[0]} x {len(names)}" if names else "unknown"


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
    rep = sum(
        torch.exp(-torch.sum((s[i] - s[j]) ** 2)) * torch.sum((ds[i] - ds[j]) ** 2)
        for i, j in zip(a.tolist(), b.tolist())
    ) / len(a)
    a, b = pairs["same_action_other_reward"]
    caus = sum(torch.exp(-torch.sum((s[i] - s[j]) ** 2)) for i, j in zip(a.tolist(), b.tolist())) / len(a)
    terms = {
        "slowness": slowness,
        "variability": variability,
        "proportionality": prop,
        "repeatability": rep,
        "causality": caus,
    }
    return sum(PRIOR_WEIGHTS[k] * v for k, v in terms.items())


def whole_tensor_candidate_step(optimizer, params):
    """The candidate step in nine passes over each whole tensor (the baseline of vcrl's chunked sweep)."""
    group = next(g for g in optimizer.param_groups if any(p is q for p in params.values() for q in g["params"]))
    lr, (beta1, beta2), eps = group["lr"], group["betas"], group["eps"]
    delta = {}
    for name, p in params.items():
        state = optimizer.state.get(p, {})
        m = state.get("exp_avg", torch.zeros_like(p))
        v = state.get("exp_avg_sq", torch.zeros_like(p))
        step = float(state.get("step", 0)) + 1
        g = p.grad.detach()
        denom = v.mul(beta2).addcmul_(g, g, value=1 - beta2).sqrt_().div_(math.sqrt(1 - beta2**step)).add_(eps)
        delta[name] = m.mul(beta1).add_(g, alpha=1 - beta1).div_(denom).mul_(-lr / (1 - beta1**step))
    return delta


def per_task_regulariser(hnet, targets, delta, beta):
    """The output regulariser summed one earlier task at a time (the baseline of the batched one): the output
    layer and its candidate step are read once per earlier task."""
    from vcrl.models.hypernet import output_regulariser

    return sum(output_regulariser(hnet, {t: target}, delta, beta) for t, target in targets.items()) / len(targets)


def csrl_batch(feature_dim: int, batch: int = 512) -> dict:
    """A random SRL batch of ``batch`` points (half anchors, half their same-action partners) and its pairs."""
    half = torch.arange(batch // 2)
    return {
        "prev_features": torch.randn(batch, feature_dim),
        "features": torch.randn(batch, feature_dim),
        "prev_prev_action": torch.rand(batch, 3),
        "prev_action": torch.rand(batch, 3),
        "reward": torch.rand(batch),
        "state": torch.rand(batch, 32),
        "pairs": {
            "random": (torch.arange(batch), torch.randperm(batch)),
            "same_action": (half, half + batch // 2),
            "same_action_other_reward": (half[: batch // 4], half[: batch // 4] + batch // 2),
        },
    }


def csrl_on_last_task(feature_dim: int, tasks: list[str]):
    """(learner, trainable parameters, fused Adam) of a full-size CSRL learner on the last of ``tasks``, the
    earlier ones under the regulariser."""
    from vcrl.models.learners import SRLLearner

    learner = SRLLearner(feature_dim, tasks, "csrl")
    learner.start_task(len(tasks) - 1)
    trainable = [p for p in learner.parameters() if p.requires_grad]
    return learner, trainable, torch.optim.Adam(trainable, lr=3e-3, fused=True)


def csrl_step(learner, optimizer, trainable, data, lookahead=True, candidate=None, regulariser=None) -> None:
    """One CSRL training step: the task loss, with the look-ahead output regulariser (``candidate``: how the
    candidate step is computed, vcrl's by default; ``regulariser``: the batched one by default)."""
    from vcrl.models.hypernet import BETA, adam_candidate_step, output_regulariser

    optimizer.zero_grad()
    loss, probe, *_ = learner.task_loss(data)
    if lookahead:
        (loss + probe).backward(retain_graph=True)
        delta = (candidate or adam_candidate_step)(optimizer, learner.hnet.theta())
        (regulariser or output_regulariser)(learner.hnet, learner.targets, delta, BETA).backward()
    else:
        (loss + probe).backward()
    torch.nn.utils.clip_grad_norm_(trainable, 5.0)
    optimizer.step()


def sequence_steps(feature_dim: int, lengths: list[int], steps: int, data: dict) -> dict:
    """Seconds of one look-ahead step on the last task of sequences of each length, batched and per task."""
    from vcrl.models.hypernet import BETA, output_regulariser

    out = {}
    for k in lengths:
        learner, trainable, optimizer = csrl_on_last_task(feature_dim, ["reaching"] * k)

        def step(regulariser, learner=learner, optimizer=optimizer, trainable=trainable):
            csrl_step(learner, optimizer, trainable, data, regulariser=regulariser)

        with torch.no_grad():  # the two regularisers are the same number
            delta = {n: torch.randn_like(p) * 1e-3 for n, p in learner.hnet.theta().items()}
            batched = output_regulariser(learner.hnet, learner.targets, delta, BETA)
            np.testing.assert_allclose(
                batched.item(), per_task_regulariser(learner.hnet, learner.targets, delta, BETA).item(), rtol=1e-4
            )
        out[k] = {
            "earlier_tasks": len(learner.targets),
            "step_s": time_it(lambda: step(output_regulariser), steps),
            "per_task_step_s": time_it(lambda: step(per_task_regulariser), steps),
        }
    return out


BASELINES = ("ewc", "si", "replay", "multitask")
WARMUP_STEPS = 3  # untimed steps before the timed ones (Adam's first step creates its moments)


class _RepeatedBatch:
    """A re-iterable loader of ``count`` copies of one prepared batch (Lightning iterates it once per epoch)."""

    def __init__(self, batch: dict, count: int):
        self.batch, self.count = batch, count

    def __iter__(self):
        return (self.batch for _ in range(self.count))

    def __len__(self) -> int:
        return self.count


def with_rehearsal(name: str, tasks: list[str], data: dict) -> dict:
    """``data`` as a batch of the last position of ``tasks`` reaches ``name``'s ``training_step``: for replay and
    multitask with the earlier positions' batches under ``rehearsal`` (as many anchors of each as
    ``vcrl.encode.rehearsal_sizes`` gives, random points, every anchor with its partner), else as it is."""
    from vcrl.encode import rehearsal_sizes

    sizes = rehearsal_sizes(name, len(tasks) - 1)
    if not sizes:
        return data
    width = data["features"].shape[1]
    return dict(data, rehearsal=[dict(csrl_batch(width, 2 * n), position=j) for j, n in enumerate(sizes)])


def points(batch: dict) -> int:
    """The points a step on ``batch`` encodes: its own and its rehearsal batches'."""
    return len(batch["features"]) + sum(len(b["features"]) for b in batch.get("rehearsal", []))


def learner_on_last_task(name: str, feature_dim: int, tasks: list[str], fisher_batch: dict):
    """A ``name`` learner on the last of ``tasks``, every earlier position ended as ``vcrl encode`` ends it
    (``consolidate``: EWC's Fisher, here of ``fisher_batch``, SI's importance; both anchor at the weights), so
    the penalties are active. SI's importance is zero here (no steps were taken on the earlier position): the
    penalty and its gradient cost the same whatever its values."""
    from vcrl.models.learners import SRLLearner

    learner = SRLLearner(feature_dim, tasks, name)
    for k in range(len(tasks) - 1):
        learner.start_task(k)
        learner.consolidate([fisher_batch] if name == "ewc" else None)
    learner.start_task(len(tasks) - 1)
    return learner


def training_step_s(learner, batch: dict, steps: int) -> float:
    """Median seconds of the learner's ``training_step`` on ``batch``, ``steps`` of them after WARMUP_STEPS,
    under a minimal Lightning Trainer on the CPU (torch's default thread count), each step timed from the
    Trainer's ``on_train_batch_start`` to its ``on_train_batch_end``."""
    import lightning.pytorch as pl

    class StepTimer(pl.Callback):
        def __init__(self):
            self.seconds: list[float] = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            self.started = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            self.seconds.append(time.perf_counter() - self.started)

    timer = StepTimer()
    trainer = pl.Trainer(
        max_steps=WARMUP_STEPS + steps,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[timer],
    )
    trainer.fit(learner, train_dataloaders=_RepeatedBatch(batch, WARMUP_STEPS + steps))
    if len(timer.seconds) != WARMUP_STEPS + steps:
        raise RuntimeError(f"the Trainer took {len(timer.seconds)} steps, not {WARMUP_STEPS + steps}")
    return statistics.median(timer.seconds[WARMUP_STEPS:])


def baseline_steps(feature_dim: int, lengths: list[int], steps: int, data: dict) -> dict:
    """Part 5: each baseline learner's training step vs forgetting's on the same batch ``data`` at the last
    position of a two-task sequence, and replay's and multitask's at the last position of a K-task sequence for
    each K in ``lengths``.

    Every learner, forgetting's baseline included, is driven the same way in this one process: its own
    ``training_step`` under a minimal Lightning Trainer, as ``vcrl encode`` trains it (Lightning's manual
    optimisation, the gradient clip, the penalty's gradient, SI's path integral, the probe's step and the
    logging all included), rather than by hand as parts 2 and 4 take the CSRL step: a copy of the step's pieces
    would drift from ``training_step`` when it changes, and the baselines differ from forgetting only in
    those pieces."""
    import logging

    import lightning.pytorch  # noqa: F401  (imported first: its import sets its logger's level)

    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)  # the Trainer's start-up lines, per fit
    tasks = ["reaching", "pushing"]
    two_tasks = {}
    for name in ("forgetting",) + BASELINES:
        batch = with_rehearsal(name, tasks, data)
        two_tasks[name] = {
            "step_s": training_step_s(learner_on_last_task(name, feature_dim, tasks, data), batch, steps),
            "points_per_step": points(batch),
        }
    forgetting = two_tasks["forgetting"]
    for row in two_tasks.values():
        row["over_forgetting"] = row["step_s"] / forgetting["step_s"]
        row["over_forgetting_per_point"] = (
            row["over_forgetting"] * forgetting["points_per_step"] / row["points_per_step"]
        )
    growth = {}
    for name in ("replay", "multitask"):
        growth[name] = {}
        for k in lengths:
            tasks = ["reaching"] * k
            batch = with_rehearsal(name, tasks, data)
            growth[name][k] = {
                "step_s": training_step_s(learner_on_last_task(name, feature_dim, tasks, data), batch, steps),
                "points_per_step": points(batch),
            }
        for row in growth[name].values():
            row[f"over_K{lengths[0]}"] = row["step_s"] / growth[name][lengths[0]]["step_s"]
    return {
        "driven_by": "training_step under lightning.pytorch.Trainer (CPU), median of the timed steps",
        "timed_steps": steps,
        "warmup_steps": WARMUP_STEPS,
        "torch_threads": torch.get_num_threads(),
        "feature_dim": feature_dim,
        "processor": processor(),
        "two_tasks": two_tasks,
        "sequence_steps": growth,
        "goals": {"ewc_over_forgetting_max": 1.5, "si_over_forgetting_max": 1.5},
        "note": "replay and multitask process more points per step than forgetting (points_per_step)",
    }


def print_baseline_steps(result: dict, lengths: list[int]) -> None:
    """Part 5 as a table: seconds per step, the ratio to forgetting's (to K = lengths[0]'s) and the goal."""
    print(
        f"SRL training step at the last position of two tasks, {result['feature_dim']}-d, "
        f"{result['torch_threads']} threads, {result['processor']}, median of {result['timed_steps']}:"
    )
    goals = result["goals"]
    for name, row in result["two_tasks"].items():
        if name == "forgetting":
            beside = "the baseline"
        elif f"{name}_over_forgetting_max" in goals:
            beside = f"goal <= {goals[f'{name}_over_forgetting_max']}x (on the same batch)"
        else:
            beside = f"{row['over_forgetting_per_point']:.2f}x per point: more points per step"
        print(
            f"  {name:<11}{row['step_s']:9.4f} s/step {row['over_forgetting']:6.2f}x forgetting "
            f"{row['points_per_step']:6d} points  {beside}"
        )
    print(f"replay's and multitask's step at the last position of K tasks, vs K = {lengths[0]}:")
    for name, rows in result["sequence_steps"].items():
        for k, row in rows.items():
            print(
                f"  {name:<11}K = {k:<3}{row['step_s']:9.4f} s/step {row[f'over_K{lengths[0]}']:6.2f}x "
                f"{row['points_per_step']:6d} points"
            )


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
    parser.add_argument(
        "--sequence-lengths", default="2,4,8", help="task sequence lengths K of parts 4 and 5, comma-separated"
    )
    parser.add_argument("--learner-steps", type=int, default=20, help="timed training steps per learner of part 5")
    parser.add_argument(
        "--only-learners",
        action="store_true",
        help="run part 5 alone and replace its numbers in the results, keeping the other parts'",
    )
    args = parser.parse_args()
    lengths = [int(k) for k in args.sequence_lengths.split(",")]
    torch.manual_seed(0)
    batch = 512  # 256 anchors + 256 partners
    data = csrl_batch(args.feature_dim, batch)
    if args.only_learners:
        learners = baseline_steps(args.feature_dim, lengths, args.learner_steps, data)
        print(json.dumps(learners, indent=2))
        print_baseline_steps(learners, lengths)
        report = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
        RESULTS.parent.mkdir(exist_ok=True)
        RESULTS.write_text(json.dumps(report | {"baseline_learner_steps": learners}, indent=2) + "\n")
        return
    pairs = data["pairs"]
    s_prev = torch.randn(batch, 128, requires_grad=True)
    s = torch.randn(batch, 128, requires_grad=True)

    def vectorised():
        priors_loss(s_prev, s, pairs)[0].backward()

    def looped():
        loop_priors(s_prev, s, pairs).backward()

    vec_s, loop_s = time_it(vectorised, 20), time_it(looped, 2)
    np.testing.assert_allclose(priors_loss(s_prev, s, pairs)[0].item(), loop_priors(s_prev, s, pairs).item(), rtol=1e-4)

    learner, trainable, optimizer = csrl_on_last_task(args.feature_dim, ["reaching", "pushing"])
    optimizers = {"vcrl": optimizer}
    del optimizer  # optimizers holds the only reference: part 4 frees its moments
    from vcrl.models.hypernet import adam_candidate_step

    def step(lookahead: bool, kind: str = "vcrl"):
        candidate = adam_candidate_step if kind == "vcrl" else whole_tensor_candidate_step
        csrl_step(learner, optimizers[kind], trainable, data, lookahead, candidate)

    plain_s = time_it(lambda: step(False), args.steps)
    look_s = time_it(lambda: step(True), args.steps)
    peak_rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # before the baseline's own moments
    optimizers["before"] = torch.optim.Adam(trainable, lr=3e-3)
    del optimizers["vcrl"]
    before_plain_s = time_it(lambda: step(False, "before"), args.steps)
    before_look_s = time_it(lambda: step(True, "before"), args.steps)
    parameters = sum(p.numel() for p in learner.hnet.parameters())
    optimizers.clear()  # free the two-task learner's Adam moments before part 4 builds its own learners
    sequences = sequence_steps(args.feature_dim, lengths, args.steps, data)
    first, last = sequences[lengths[0]], sequences[lengths[-1]]
    learners = baseline_steps(args.feature_dim, lengths, args.learner_steps, data)
    report = {
        "priors_batch": batch,
        "vectorised_samples_per_s": batch / vec_s,
        "loop_samples_per_s": batch / loop_s,
        "priors_speedup": loop_s / vec_s,
        "csrl_hypernetwork_parameters": parameters,
        "csrl_step_s_plain": plain_s,
        "csrl_step_s_lookahead": look_s,
        "lookahead_over_plain": look_s / plain_s,
        "before_csrl_step_s_plain": before_plain_s,
        "before_csrl_step_s_lookahead": before_look_s,
        "lookahead_step_speedup_over_before": before_look_s / look_s,
        "peak_rss_gb": peak_rss_gb,
        "feature_dim": args.feature_dim,
        "processor": processor(),
        "sequence_lookahead_steps": sequences,
        f"K{lengths[-1]}_over_K{lengths[0]}": last["step_s"] / first["step_s"],
        f"per_task_K{lengths[-1]}_over_K{lengths[0]}": last["per_task_step_s"] / first["per_task_step_s"],
        f"K{lengths[-1]}_speedup_over_per_task": last["per_task_step_s"] / last["step_s"],
        "goals": {
            "priors_speedup_min": 20,
            "lookahead_over_plain_max": 2.5,
            "peak_rss_gb_max": 4,
            "csrl_step_s_lookahead_max": 1.0,
            "K8_over_K2_max": 1.5,
        },
        "baseline_learner_steps": learners,
    }
    print(json.dumps(report, indent=2))
    print_baseline_steps(learners, lengths)
    assert math.isfinite(report["lookahead_over_plain"])
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
