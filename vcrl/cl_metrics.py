"""The continual-learning metrics of a task sequence, as Continual World defines them (Wołczyk et al., 2021).

A sequence of K tasks (a task may appear twice: each position counts) gives a K x K matrix ``R``:
``R[k, i]`` is the score on the i-th task of the sequence after training ended on the k-th
(success rate or mean distance of an agent, probe error of an SRL learner). From it:

- average performance: the mean of the last row, ``mean_i R[K-1, i]``;
- forgetting of task i: its score at the end of its own training minus at the end of the sequence,
  ``R[i, i] - R[K-1, i]``, signed so that a positive value is a loss whatever the score's direction
  (for distances and errors, ``R[K-1, i] - R[i, i]``); the last task's is 0 by definition, and the
  mean is over all K tasks, as Continual World averages it;
- forward transfer of task i against a reference trained on that task alone (the baseline agent,
  the oracle encoder): the fraction of the reference's distance to the best possible score that
  training after the earlier tasks removes, ``(x_i - b_i) / (best - b_i)``. Continual World takes
  ``x`` and ``b`` as the areas under the two training curves of success (best = 1); where a phase's
  curve is given (``curves``) so do we, and otherwise the scores at the end of the phase. For
  distances and errors best = 0, so the transfer is ``(b_i - x_i) / b_i``. A reference already at
  the best score leaves it undefined (NaN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vcrl.checkpoints import RunError


@dataclass(frozen=True)
class Score:
    """How a score reads: ``higher_is_better`` and its ``best`` possible value."""

    name: str
    higher_is_better: bool
    best: float


SUCCESS = Score("success rate", True, 1.0)
DISTANCE = Score("mean distance (m)", False, 0.0)
PROBE_ERROR = Score("probe error", False, 0.0)


def _area(curve) -> float:
    """The mean of a training curve given as (progress in [0, 1], score) points: the trapezoid area."""
    points = np.asarray(sorted(curve), dtype=float)
    if len(points) == 1:
        return float(points[0, 1])
    x, y = points[:, 0], points[:, 1]
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / (x[-1] - x[0]))


def cl_metrics(matrix, score: Score, reference=None, curves=None, reference_curves=None) -> dict:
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
        x = np.diag(r).copy()
        if curves is not None and reference_curves is not None:
            x = np.array([_area(c) for c in curves])
            b = np.array([_area(c) for c in reference_curves])
        with np.errstate(divide="ignore", invalid="ignore"):
            transfer = np.where(b == score.best, np.nan, (x - b) / (score.best - b)) + 0.0
        out["forward_transfer"] = [float(t) for t in transfer]
        out["mean_forward_transfer"] = float(np.nanmean(transfer)) if np.isfinite(transfer).any() else float("nan")
    return out


# --- the matrices of a run ---------------------------------------------------------------------------------------
PHASE = 10**9  # probe_errors.csv's ``order`` is phase * PHASE + step (vcrl.encode)


def srl_matrices(run) -> dict[str, dict]:
    """Per SRL learner of ``run`` (RUN/encode/probe_errors.csv): its task sequence and the K x K matrix of
    probe errors (mean absolute error of the normalised state, averaged over seeds) at the end of each phase
    on each task's validation data; NaN where a task was not learnt yet (the probes of later tasks are untrained)."""
    import csv

    from vcrl.checkpoints import probe_errors_path

    path = probe_errors_path(run)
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
        out[learner] = {"tasks": tasks, "seeds": len(seeds), "matrix": matrix}
    return out


def hypernetwork_matrices(fits: dict) -> dict[str, dict[str, dict]]:
    """The agent hypernetworks' matrices from ``evaluate``'s scores of each fit's agents after each task:
    per score (success, distance) and per input type (``-noreg``: fitted without the regulariser), the K x K
    matrix averaged over the hypernetwork seeds, the source agents' scores as the reference, and the metrics."""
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
            } | cl_metrics(matrix, score, reference)
    return out


def _listed(matrix: np.ndarray) -> list[list[float | None]]:
    return [[None if np.isnan(v) else float(v) for v in row] for row in matrix]


def run_cl_metrics(run, hypernetwork: dict | None = None) -> dict:
    """Every continual-learning matrix of ``run`` and its metrics: the SRL learners on probe error (the oracle,
    each task's encoder trained alone, as the forward-transfer reference) and, from ``hypernetwork`` (the scores
    ``evaluate`` took of each fit's agents after each task), the agent hypernetworks on success and distance."""
    learners = srl_matrices(run)
    oracle = learners.get("oracle")
    out = {"srl": {}, "hypernetwork": hypernetwork_matrices(hypernetwork) if hypernetwork else {}}
    for learner, entry in learners.items():
        reference = None
        if oracle is not None and oracle["tasks"] == entry["tasks"]:
            reference = np.diag(oracle["matrix"])
        metrics = cl_metrics(entry["matrix"], PROBE_ERROR, reference)
        out["srl"][learner] = {
            "tasks": entry["tasks"],
            "seeds": entry["seeds"],
            "matrix": _listed(entry["matrix"]),
        } | metrics
    return out
