"""The continual-learning metrics of a task sequence, as Continual World defines them (Wołczyk et al., 2021).

A sequence of K tasks (a task may appear twice: each position counts) gives a K x K matrix ``R``:
``R[k, i]`` is the score on the i-th task of the sequence after training ended on the k-th
(success rate or mean distance of an agent, probe error of an SRL learner). From it:

- average performance: the mean of the last row, ``mean_i R[K-1, i]``;
- forgetting of task i: its score at the end of its own training minus at the end of the sequence,
  ``R[i, i] - R[K-1, i]``, signed so that a positive value is a loss whatever the score's direction
  (for distances and errors, ``R[K-1, i] - R[i, i]``); the last task's is 0 by definition, and the
  mean is over all K tasks, as Continual World averages it;
- forward transfer of task i against a reference trained on that task alone (the oracle encoder,
  each task's own): Continual World's ``FT_i = (AUC_i - AUC_i^b) / (1 - AUC_i^b)``, where
  ``AUC_i`` is the area under the learner's training curve of task i during its own phase (the
  curve's mean: the trapezoid area over the evaluated part of the phase divided by its length)
  and ``AUC_i^b`` the reference's. For errors, whose best value is 0 and not 1, the same fraction
  of the reference's distance to the best score reads ``(AUC_i^b - AUC_i) / AUC_i^b``: positive
  when the earlier tasks let the learner reach lower errors sooner. Without curves the scores at
  the end of each phase stand in for the areas (``forward_transfer_basis`` says which was used).
  A reference already at the best score leaves it undefined (NaN).

The agent hypernetwork has no forward transfer here: its reference would be the very agent it
regresses onto, so the fraction would measure how faithfully it regenerates that agent, which
``vcrl eval``'s ratio tables already show.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.run_dir import RunDir


@dataclass(frozen=True)
class Metric:
    """How a score reads: ``higher_is_better`` and its ``best`` possible value."""

    name: str
    higher_is_better: bool
    best: float


SUCCESS = Metric("success rate", True, 1.0)
DISTANCE = Metric("mean distance (m)", False, 0.0)
PROBE_ERROR = Metric("probe error", False, 0.0)


def _area(curve) -> float:
    """The mean of a training curve given as (progress in [0, 1], score) points: the trapezoid area."""
    points = np.asarray(sorted(curve), dtype=float)
    if len(points) == 1:
        return float(points[0, 1])
    x, y = points[:, 0], points[:, 1]
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / (x[-1] - x[0]))


def cl_metrics(matrix, score: Metric, reference=None, curves=None, reference_curves=None) -> dict:
    """The metrics of one learner's K x K ``matrix`` (rows: after the k-th task; columns: the i-th task).

    ``reference``: (K,) the score of a learner trained on each task alone (forward transfer needs it);
    ``curves`` / ``reference_curves``: per task, the (progress, score) points of its own training phase
    and of the reference's, for Continual World's area-under-the-curve forward transfer.
    """
    r = np.asarray(matrix, dtype=float)
    if r.ndim != 2 or r.shape[0] != r.shape[1] or r.shape[0] < 1:
        raise RunError(f"a continual-learning matrix must be K x K, got shape {r.shape}")
    k = r.shape[0]
    sign = 1.0 if score.higher_is_better else -1.0
    forgetting = sign * (np.diag(r) - r[-1]) + 0.0  # + 0.0: no -0.0 for "nothing forgotten"
    out = {
        "score": score.name,
        "num_tasks": k,
        "average_performance": float(r[-1].mean()),
        "forgetting": [float(f) for f in forgetting],
        "mean_forgetting": float(forgetting.mean()),
    }
    if reference is not None:
        b = np.asarray(reference, dtype=float)
        if b.shape != (k,):
            raise RunError(f"the reference needs one score per task of the sequence ({k}), got shape {b.shape}")
        x, basis = np.diag(r).copy(), "scores at the end of each phase"
        if curves is not None and reference_curves is not None:
            if len(curves) != k or len(reference_curves) != k:
                raise RunError(f"forward transfer needs one training curve per task of the sequence ({k})")
            x = np.array([_area(c) for c in curves])
            b = np.array([_area(c) for c in reference_curves])
            basis = "areas under the training curves"
        with np.errstate(divide="ignore", invalid="ignore"):
            transfer = np.where(b == score.best, np.nan, (x - b) / (score.best - b)) + 0.0
        out["forward_transfer"] = [float(t) for t in transfer]
        out["mean_forward_transfer"] = float(np.nanmean(transfer)) if np.isfinite(transfer).any() else float("nan")
        out["forward_transfer_basis"] = basis
    return out


# --- the matrices of a run ---------------------------------------------------------------------------------------
PHASE = 10**9  # probe_errors.csv's ``order`` is phase * PHASE + step (vcrl.encode)


def srl_matrices(run) -> dict[str, dict]:
    """Per SRL learner of ``run`` (RUN/encode/probe_errors.csv): its task sequence, the K x K matrix of
    probe errors (mean absolute error of the normalised state, averaged over seeds) at the end of each phase
    on each task's validation data (NaN where a task was not learnt yet: the probes of later tasks are
    untrained), and per phase its training curve: (progress through the phase in (0, 1], error on the phase's
    own task averaged over seeds) at each probe evaluation of the phase."""
    import csv

    path = RunDir(run).probe_errors
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for learner in dict.fromkeys(r["learner"] for r in rows):
        mine = [r for r in rows if r["learner"] == learner]
        last_of_phase = {}  # (seed, phase) -> the order of its last evaluation
        for r in mine:
            key = (r["seed"], int(r["order"]) // PHASE)
            last_of_phase[key] = max(last_of_phase.get(key, -1), int(r["order"]))
        phases = sorted({phase for _, phase in last_of_phase})
        tasks = [next(r["training_task"] for r in mine if int(r["order"]) // PHASE == p) for p in phases]
        seeds = sorted({seed for seed, _ in last_of_phase}, key=int)
        at_phase_end: dict[tuple[int, str], list[float]] = {}  # (phase, scored task) -> one error per seed
        for r in mine:
            phase = int(r["order"]) // PHASE
            if int(r["order"]) == last_of_phase[(r["seed"], phase)]:
                at_phase_end.setdefault((phase, r["eval_task"]), []).append(float(r["mean_abs_error"]))
        matrix = np.full((len(tasks), len(tasks)), np.nan)
        for k in phases:
            for i, task in enumerate(tasks[: k + 1]):
                values = at_phase_end.get((k, task))
                if values:
                    matrix[k, i] = float(np.mean(values))
        out[learner] = {
            "tasks": tasks,
            "seeds": len(seeds),
            "matrix": matrix,
            "curves": _phase_curves(mine, tasks),
            "per_seed": {seed: _seed_entry(mine, seed, tasks, last_of_phase) for seed in seeds},
        }
    return out


def _seed_entry(rows: list[dict], seed: str, tasks: list[str], last_of_phase: dict) -> dict:
    """One seed's matrix (NaN where its run has no evaluation) and phase curves."""
    mine = [r for r in rows if r["seed"] == seed]
    matrix = np.full((len(tasks), len(tasks)), np.nan)
    for r in mine:
        phase = int(r["order"]) // PHASE
        if int(r["order"]) == last_of_phase[(seed, phase)] and r["eval_task"] in tasks[: phase + 1]:
            matrix[phase, tasks.index(r["eval_task"], 0, phase + 1)] = float(r["mean_abs_error"])
    return {"matrix": matrix, "curves": _phase_curves(mine, tasks)}


def _phase_curves(rows: list[dict], tasks: list[str]) -> list[list[tuple[float, float]]]:
    """Per phase k, the error on task k at each of the phase's probe evaluations, averaged over seeds, against
    the evaluation's step divided by the phase's last step."""
    curves = []
    for k, task in enumerate(tasks):
        by_step: dict[int, list[float]] = {}
        for r in rows:
            if int(r["order"]) // PHASE == k and r["eval_task"] == task:
                by_step.setdefault(int(r["order"]) % PHASE, []).append(float(r["mean_abs_error"]))
        last = max(by_step, default=0) or 1
        curves.append([(step / last, float(np.mean(v))) for step, v in sorted(by_step.items())])
    return curves


def hypernetwork_matrices(fits: dict) -> dict[str, dict[str, dict]]:
    """The agent hypernetworks' matrices from ``evaluate``'s scores of each fit's agents after each task:
    per score (success, distance) and per observation type (``-noreg``: fitted without the regulariser), the K x K
    matrix averaged over the hypernetwork seeds, the scores of the source agents it regenerates (``reference``),
    and the metrics without forward transfer (see the module docstring)."""
    groups: dict[str, list[dict]] = {}
    for fit in fits.values():
        groups.setdefault(fit["obs"] + ("" if fit["regulariser"] else "-noreg"), []).append(fit)
    out: dict[str, dict[str, dict]] = {"success": {}, "distance": {}}
    for name, members in groups.items():
        tasks = members[0]["tasks"]
        members = [m for m in members if m["tasks"] == tasks]
        for key, column, score in (("success", "success_rate", SUCCESS), ("distance", "mean_distance_m", DISTANCE)):
            matrix = np.full((len(tasks), len(tasks)), np.nan)
            for k, t in {kt for m in members for kt in m["scores"]}:
                values = [m["scores"][(k, t)][column] for m in members if (k, t) in m["scores"]]
                matrix[k, t] = float(np.mean(values))
            reference = [float(np.mean([m["reference"][t][column] for m in members])) for t in range(len(tasks))]
            out[key][name] = {
                "tasks": tasks,
                "seeds": len(members),
                "reference": reference,
                "matrix": _listed(matrix),
            } | cl_metrics(matrix, score)
    return out


def _listed(matrix: np.ndarray) -> list[list[float | None]]:
    return [[None if np.isnan(v) else float(v) for v in row] for row in matrix]


def run_cl_metrics(run, hypernetwork: dict | None = None) -> dict:
    """Every continual-learning matrix of ``run`` and its metrics: the SRL learners on probe error (the oracle,
    each task's encoder trained alone, as the forward-transfer reference) and, from ``hypernetwork`` (the scores
    ``evaluate`` took of each fit's agents after each task), the agent hypernetworks on success and distance.
    The SRL learners' forward transfer comes from the areas under their probe curves against the oracle's."""
    learners = srl_matrices(run)
    oracle = learners.get("oracle")
    out = {"srl": {}, "hypernetwork": hypernetwork_matrices(hypernetwork) if hypernetwork else {}}
    for learner, entry in learners.items():
        reference = reference_curves = curves = None
        if oracle is not None and oracle["tasks"] == entry["tasks"]:
            reference = np.diag(oracle["matrix"])
            if all(entry["curves"]) and all(oracle["curves"]):
                curves, reference_curves = entry["curves"], oracle["curves"]
        metrics = cl_metrics(entry["matrix"], PROBE_ERROR, reference, curves, reference_curves)
        out["srl"][learner] = {
            "tasks": entry["tasks"],
            "seeds": entry["seeds"],
            "matrix": _listed(entry["matrix"]),
        } | metrics
        out["srl"][learner]["over_seeds"] = _over_seeds(entry, reference, reference_curves)
    return out


SEED_METRICS = ("average_performance", "mean_forgetting", "mean_forward_transfer")


def _over_seeds(entry: dict, reference, reference_curves) -> dict:
    """Each seed's average performance, mean forgetting and mean forward transfer (against the oracle averaged
    over its seeds, the reference), with their mean and standard deviation over the seeds."""
    per_seed = {}
    for seed, part in entry["per_seed"].items():
        if np.isnan(np.diag(part["matrix"])).any() or np.isnan(part["matrix"][-1]).any():
            continue  # a seed whose run has not reached every phase's end
        curves = part["curves"] if reference_curves is not None and all(part["curves"]) else None
        metrics = cl_metrics(part["matrix"], PROBE_ERROR, reference, curves, reference_curves if curves else None)
        per_seed[seed] = {name: metrics.get(name) for name in SEED_METRICS}
    out: dict = {"seeds": list(per_seed), "per_seed": per_seed}
    for name in SEED_METRICS:
        values = np.array([m[name] for m in per_seed.values() if m[name] is not None], dtype=float)
        values = values[np.isfinite(values)]
        out[name] = {"mean": float(values.mean()), "std": float(values.std())} if len(values) else None
    return out


POSITION_COLUMNS = {"ee_pos_mean_m": "end effector", "target_pos_mean_m": "target", "object_pos_mean_m": "object"}


def forgetting_summary(run: Path) -> list[dict]:
    """Per learner: the first task's probe error at the end of its own phase and at the end of the sequence
    (``after_own``, ``after_sequence``: mean absolute error of the normalised state, averaged over seeds),
    and its position errors in metres then (``positions_own``, ``positions_after``: POSITION_COLUMNS)."""
    path = RunDir(run).probe_errors
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    tasks = list(dict.fromkeys(r["training_task"] for r in sorted(rows, key=lambda r: int(r["order"]))))
    first, last = tasks[0], tasks[-1]
    out = []
    for learner in dict.fromkeys(r["learner"] for r in rows):
        mine = [r for r in rows if r["learner"] == learner and r["eval_task"] == first]

        def final_error(phase, column="mean_abs_error", mine=mine):
            phase_rows = [r for r in mine if r["training_task"] == phase]
            if not phase_rows:
                return None
            top = max(int(r["order"]) for r in phase_rows)
            values = [
                float(r[column]) for r in phase_rows if int(r["order"]) == top and r.get(column) not in (None, "")
            ]
            return sum(values) / len(values) if values else None

        after_own, after_all = final_error(first), final_error(last)
        if after_own is not None and after_all is not None:
            out.append(
                {
                    "learner": learner,
                    "task": first,
                    "after_own": after_own,
                    "after_sequence": after_all,
                    "increase": after_all - after_own,
                    "last_task": last,
                    "positions_own": {c: final_error(first, c) for c in POSITION_COLUMNS},
                    "positions_after": {c: final_error(last, c) for c in POSITION_COLUMNS},
                }
            )
    return out
