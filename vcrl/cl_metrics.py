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

from vcrl.checkpoints import RunError, provenance, read_json
from vcrl.run_dir import RunDir

SCORES_FILE = "cl_scores.json"  # RUN/eval/: the scores the continual-RL metrics come from (``portable_scores``)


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
        per_seed = {seed: _seed_entry(mine, seed, tasks, last_of_phase) for seed in seeds}
        for seed, entry in per_seed.items():
            entry["refit"] = _refit_errors(RunDir(run).refit_errors(learner, int(seed)), tasks)
        out[learner] = {
            "tasks": tasks,
            "seeds": len(seeds),
            "matrix": _mean_of_scored([entry["matrix"] for entry in per_seed.values()]),
            "curves": _phase_curves(mine, tasks),
            "per_seed": per_seed,
        }
    return out


def _refit_errors(path: Path, tasks: list[str]) -> np.ndarray | None:
    """(K,) the error of a probe refitted on the learner's final encoder for each position (``vcrl.encode``'s
    refit_errors.json), or None where the learner has none (trained by an earlier vcrl, or not finished)."""
    if not path.is_file():
        return None
    found = {
        r["eval_task"]: float(r["mean_abs_error"]) for r in read_json(path, "delete it: `vcrl encode` fits it again")
    }
    return np.array([found[t] for t in tasks]) if all(t in found for t in tasks) else None


def refit_metrics(matrix: np.ndarray, refit: np.ndarray) -> dict:
    """A refitted probe beside the frozen one (lower error is better): each task's error read from the final encoder
    by a probe fitted anew (``final``), its forgetting against the frozen probe's error at the end of the task's own
    training (``forgetting``: ``refit_j - M[j, j]``; positive: the information is lost, not only moved) and their
    means over the tasks (the last task's forgetting, 0 by construction for the frozen probe, left out)."""
    own = np.diag(matrix)
    forgetting = refit - own
    return {
        "final": [float(v) for v in refit],
        "average": float(refit.mean()),
        "forgetting": [float(v) for v in forgetting],
        "mean_forgetting": float(forgetting[:-1].mean()) if len(refit) > 1 else 0.0,
    }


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
    the metrics without forward transfer (see the module docstring) and, in ``over_seeds``, each fit's own metrics
    with their mean and standard deviation over the fits (``fits``' keys label them)."""
    groups: dict[str, list[tuple[str, dict]]] = {}
    for label, fit in fits.items():
        learner = fit.get("learner", "hypernetwork")
        name = (
            fit["obs"] + ("" if fit["regulariser"] else "-noreg")
            if learner == "hypernetwork"
            else f"{fit['obs']}-{learner}"
        )
        groups.setdefault(name, []).append((label, fit))
    out: dict[str, dict[str, dict]] = {"success": {}, "distance": {}}
    for name, members in groups.items():
        tasks = members[0][1]["tasks"]
        members = {label: m for label, m in members if m["tasks"] == tasks}
        for key, column, score in (("success", "success_rate", SUCCESS), ("distance", "mean_distance_m", DISTANCE)):
            own = {label: _fit_matrix(m, column, len(tasks)) for label, m in members.items()}
            matrix = _mean_of_scored(list(own.values()))
            reference = [
                float(np.mean([m["reference"][t][column] for m in members.values()])) for t in range(len(tasks))
            ]
            out[key][name] = (
                {
                    "tasks": tasks,
                    "learner": next(iter(members.values())).get("learner", "hypernetwork"),
                    "seeds": len(members),
                    "reference": reference,
                    "matrix": _listed(matrix),
                }
                | cl_metrics(matrix, score)
                | {
                    "over_seeds": _over_seeds(
                        {"per_seed": {label: {"matrix": m} for label, m in own.items()}}, None, None, score
                    )
                }
            )
    return out


def _fit_matrix(fit: dict, column: str, k: int) -> np.ndarray:
    """One fit's K x K matrix of ``column`` (NaN where it has no score)."""
    matrix = np.full((k, k), np.nan)
    for (after, task), row in fit["scores"].items():
        matrix[after, task] = row[column]
    return matrix


def _mean_of_scored(matrices: list[np.ndarray]) -> np.ndarray:
    """Each cell's mean over the matrices that scored it (NaN where none did)."""
    stack = np.stack(matrices)
    out = np.full(stack.shape[1:], np.nan)
    for k, t in zip(*np.nonzero(~np.isnan(stack).all(axis=0))):
        values = stack[:, k, t]
        out[k, t] = float(np.mean(values[~np.isnan(values)]))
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
        refits = {s: p["refit"] for s, p in entry["per_seed"].items() if p.get("refit") is not None}
        if refits and len(refits) == entry["seeds"]:  # every seed's final encoder read by a refitted probe
            out["srl"][learner]["refit"] = refit_metrics(entry["matrix"], np.mean(list(refits.values()), axis=0))
            per_seed = {s: refit_metrics(entry["per_seed"][s]["matrix"], r) for s, r in refits.items()}
            out["srl"][learner]["refit"]["over_seeds"] = {"seeds": list(per_seed)} | {
                name: {"mean": float(np.mean(v)), "std": float(np.std(v))}
                for name in ("average", "mean_forgetting")
                for v in [[m[name] for m in per_seed.values()]]
            }
    return out


SEED_METRICS = ("average_performance", "mean_forgetting", "mean_forward_transfer")


def _over_seeds(entry: dict, reference, reference_curves, score: Metric = PROBE_ERROR) -> dict:
    """Each seed's average performance, mean forgetting and mean forward transfer (against the reference, averaged
    over its seeds), with their mean and standard deviation over the seeds."""
    per_seed = {}
    for seed, part in entry["per_seed"].items():
        if np.isnan(np.diag(part["matrix"])).any() or np.isnan(part["matrix"][-1]).any():
            continue  # a seed whose run has not reached every phase's end
        curves = part["curves"] if reference_curves is not None and all(part["curves"]) else None
        metrics = cl_metrics(part["matrix"], score, reference, curves, reference_curves if curves else None)
        per_seed[seed] = {name: metrics.get(name) for name in SEED_METRICS}
    return _mean_and_std(per_seed)


def _mean_and_std(per_seed: dict[str, dict]) -> dict:
    out: dict = {"seeds": list(per_seed), "per_seed": per_seed}
    for name in SEED_METRICS:
        values = np.array([m.get(name) for m in per_seed.values() if m.get(name) is not None], dtype=float)
        values = values[np.isfinite(values)]
        out[name] = {"mean": float(values.mean()), "std": float(values.std())} if len(values) else None
    return out


# --- one agent through a sequence (vcrl ppo --sequence) ----------------------------------------------------------
SEQUENCE_SCORES = (("success", "success_rate", SUCCESS), ("distance", "mean_distance_m", DISTANCE))


def sequence_metrics(sequences: dict, single_rows: list[dict]) -> dict[str, dict[str, dict]]:
    """The agents trained through a sequence (``evaluate``'s scores of every snapshot on every position), per score
    (success, distance) and per method and observation type (``METHOD-OBS``), over their seeds:

    - ``matrix``: the K x K matrix at the end of each position's training, averaged over seeds (multitask: none;
      its ``final`` row is every position's score at its end);
    - Continual World's metrics from it; forward transfer from the areas under each position's training curve
      (its score on its own position at every snapshot of its phase) against the single-task agents of that task
      and observation type (``single_rows``: ``evaluate``'s rows of every snapshot), averaged over their seeds;
    - ``over_seeds``: each seed's average performance, forgetting and forward transfer, mean and std;
    - ``through``: per position, (fraction of the whole run, mean score over seeds) at every snapshot: each task's
      score through the whole sequence."""
    groups: dict[str, list[dict]] = {}
    for agent in sequences.values():
        cfg = agent["config"]
        groups.setdefault(f"{method_label(cfg)}-{cfg['obs']}", []).append(agent)
    out: dict[str, dict[str, dict]] = {"success": {}, "distance": {}}
    for name, members in groups.items():
        tasks = members[0]["config"]["tasks"]
        members = [m for m in members if m["config"]["tasks"] == tasks]
        for key, column, score in SEQUENCE_SCORES:
            out[key][name] = _sequence_entry(members, column, score, single_rows)
    return out


def _sequence_entry(members: list[dict], column: str, score: Metric, single_rows: list[dict]) -> dict:
    cfg = members[0]["config"]
    tasks, labels, k = cfg["tasks"], members[0]["labels"], len(cfg["tasks"])
    total = cfg["steps_per_task"] * k
    joint = k > 1 and len(members[0]["phases"]) == 1  # every position at once (multitask): only a final average
    entry: dict = {
        "tasks": labels,
        "method": cfg["method"],
        "options": changed_options(cfg),
        "obs": cfg["obs"],
        "score": score.name,
        "total_steps": total,
    }
    per_seed, finals, through = {}, [], {}
    for member in members:
        scores, seed = member["scores"], str(member["config"]["seed"])
        steps = sorted({step for step, _ in scores})
        for step in steps:
            for j in range(k):
                if (step, j) in scores:
                    through.setdefault(j, {}).setdefault(step, []).append(scores[(step, j)][column])
        if joint:
            if steps and steps[-1] == total:
                finals.append([scores[(total, j)][column] for j in range(k)])
                per_seed[seed] = {"average_performance": float(np.mean(finals[-1]))}
            continue
        matrix = np.full((k, k), np.nan)
        curves = []
        for i, phase in enumerate(member["phases"]):
            if (phase["end"], 0) in scores:
                matrix[i] = [scores[(phase["end"], j)][column] for j in range(k)]
            span = phase["end"] - phase["start"]
            curves.append(
                [
                    ((s - phase["start"]) / span, scores[(s, i)][column])
                    for s in steps
                    if phase["start"] <= s <= phase["end"]
                ]
            )
        per_seed[seed] = {"matrix": matrix, "curves": curves}
    entry["through"] = [
        [(step / total, float(np.mean(v)), float(np.std(v))) for step, v in sorted(through.get(j, {}).items())]
        for j in range(k)
    ]
    reference, reference_curves = _single_task_reference(tasks, cfg["obs"], column, single_rows)
    if joint:
        final = np.mean(finals, axis=0) if finals else None
        entry |= {
            "seeds": len(finals),
            "matrix": None,
            "final": None if final is None else [float(v) for v in final],
            "average_performance": None if final is None else float(final.mean()),
            "over_seeds": _mean_and_std(per_seed),
        }
        return entry
    complete = {s: p for s, p in per_seed.items() if not np.isnan(p["matrix"]).any()}
    entry["seeds"] = len(complete)
    if not complete:
        return entry | {"matrix": None}
    matrix = np.mean([p["matrix"] for p in complete.values()], axis=0)
    curves = [_mean_curve([p["curves"][i] for p in complete.values()]) for i in range(k)]
    have_reference = reference is not None and all(reference_curves)
    metrics = cl_metrics(
        matrix,
        score,
        reference if have_reference else None,
        curves if have_reference else None,
        reference_curves if have_reference else None,
    )
    entry |= {"matrix": _listed(matrix), "reference": None if reference is None else [float(v) for v in reference]}
    entry |= metrics
    entry["over_seeds"] = _over_seeds(
        {"per_seed": complete},
        reference if have_reference else None,
        reference_curves if have_reference else None,
        score,
    )
    return entry


def _mean_curve(curves: list[list[tuple[float, float]]]) -> list[tuple[float, float]]:
    """Curves at the same progress points, averaged (points not in every curve are dropped)."""
    common = set.intersection(*(set(x for x, _ in c) for c in curves)) if curves else set()
    return [(x, float(np.mean([dict(c)[x] for c in curves]))) for x in sorted(common)]


def _single_task_reference(tasks: list[str], obs: str, column: str, rows: list[dict]):
    """Per position, the single-task agents' final score and training curve (step / last step, score averaged over
    their seeds) for its task and observation type; (None, None) where a task has none."""
    finals, curves = [], []
    for task in tasks:
        mine = [r for r in rows if r["task"] == task and r["obs"] == obs]
        if not mine:
            return None, None
        by_step: dict[int, list[float]] = {}
        for r in mine:
            by_step.setdefault(int(r["step"]), []).append(float(r[column]))
        last = max(by_step) or 1
        curve = [(step / last, float(np.mean(v))) for step, v in sorted(by_step.items())]
        curves.append(curve)
        finals.append(curve[-1][1])
    return np.array(finals), curves


def changed_options(cfg: dict) -> dict:
    """The options a sequence agent's ``cfg`` (its manifest's config) gives its method beside the method's defaults
    (``vcrl.methods``; every recorded option where the method is not registered here)."""
    from vcrl.methods import default_options, recorded_options

    try:
        defaults = default_options(cfg["method"])
    except RunError:
        return dict(cfg.get("options") or {})
    given = recorded_options(cfg)
    return {k: v for k, v in given.items() if defaults.get(k) != v}


def method_label(cfg: dict) -> str:
    """A sequence agent's method as its rows and files name it: ``bc``, or with options other than the defaults
    ``bc-coef0.1`` (so that two strengths of one method are two rows)."""
    return cfg["method"] + "".join(f"-{k.rstrip('_')}{v:g}" for k, v in sorted(changed_options(cfg).items()))


def _method_cell(entry: dict) -> str:
    """``bc``, or ``bc, coef 0.1`` where the agents had other options than the method's defaults."""
    options = entry.get("options") or {}
    return entry["method"] + "".join(f", {k.rstrip('_')} {v:g}" for k, v in sorted(options.items()))


def _cell(value: dict | float | None, digits: int = 3) -> str:
    """A table cell: a number, a mean ± std over seeds, or a dash where there is none."""
    if isinstance(value, dict):
        return f"{_cell(value['mean'], digits)} ± {value['std']:.{digits}f}"
    if value is None or not np.isfinite(value):
        return "–"
    return f"{0.0 if round(value, digits) == 0 else value:.{digits}f}"  # no "-0.000"


def sequence_table(metrics: dict) -> str:
    """Markdown: every method's average performance, forgetting and forward transfer on success (mean ± std over
    seeds where there are several), one agent through the sequence (Continual World's setting) and, beside them,
    the study's agent hypernetworks (``metrics["hypernetwork"]``: no forward transfer, see the module docstring)."""
    lines = [
        "| setting | method | obs | seeds | success: average | forgetting | forward transfer "
        "| distance (m): average | forgetting | forward transfer |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cells(entry: dict) -> str:
        spread = entry.get("over_seeds") or {}
        several = entry.get("seeds", 0) > 1
        values = [spread.get(m) if several and spread.get(m) else entry.get(m) for m in SEED_METRICS]
        return " | ".join(_cell(v) for v in values)

    sequence = metrics.get("sequence", {})
    success, distance = sequence.get("success", {}), sequence.get("distance", {})
    for name in sorted(success, key=lambda n: _method_order(success[n])):
        entry = success[name]
        lines.append(
            f"| one agent | {_method_cell(entry)} | {entry['obs']} | {entry.get('seeds', 0)} | {cells(entry)} "
            f"| {cells(distance.get(name, {}))} |"
        )
    hyper = metrics.get("hypernetwork", {})
    from vcrl.names import HYPERFIT_LEARNERS

    def fit_order(name: str) -> tuple:
        learner = hyper["success"][name].get("learner", "hypernetwork")
        return (HYPERFIT_LEARNERS.index(learner) if learner in HYPERFIT_LEARNERS else 99, name.endswith("-noreg"), name)

    for name in sorted(hyper.get("success", {}), key=fit_order):
        entry = hyper["success"][name]
        learner = entry.get("learner", "hypernetwork")
        if learner == "hypernetwork":
            method = "hypernetwork, no regulariser" if name.endswith("-noreg") else "hypernetwork"
            setting = "one agent per task, regenerated"
        else:
            method, setting = learner, "one agent per task, distilled"
        obs = name.removesuffix("-noreg").removesuffix(f"-{learner}")
        lines.append(
            f"| {setting} | {method} | {obs} | {entry['seeds']} "
            f"| {cells(entry)} | {cells(hyper.get('distance', {}).get(name, {}))} |"
        )
    return "\n".join(lines)


def _method_order(entry: dict) -> tuple:
    """The registry's order of methods, then the observation, then (a coefficient search) the options' values."""
    from vcrl.methods import default_options, method_order

    try:
        options = default_options(entry["method"]) | (entry.get("options") or {})
    except RunError:  # a method of another vcrl's run
        options = entry.get("options") or {}
    return method_order(entry["method"]) + (entry["obs"], tuple(sorted(options.items())))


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


# --- the scores the metrics come from, as a file: several runs' combined into one table ---------------------------
SCORES_FORMAT = 1  # cl_scores.json's layout


def portable_scores(
    hypernetwork: dict,
    sequences: dict,
    single_rows: list[dict],
    episodes: int,
    seed: int,
    single_configs: dict | None = None,
) -> dict:
    """What the continual-RL metrics of a run are computed from (``vcrl eval``'s scores of its sequence agents, its
    single-task agents' snapshots and its hypernetwork fits and distilled students), as JSON: RUN/eval/cl_scores.json,
    with its provenance (vcrl's version and commit, the packages, when) and every agent's configuration (the
    sequence agents' in their entries, the single-task agents' in ``single_configs``). Runs made apart (one seed a
    machine) are combined from these files (``merged_scores``)."""
    return {
        "format": SCORES_FORMAT,
        "provenance": provenance(),
        "episodes": episodes,
        "eval_seed": seed,
        "single_configs": single_configs or {},
        "sequences": {
            name: {k: v for k, v in entry.items() if k != "scores"}
            | {"scores": [{"step": s, "position": p} | r for (s, p), r in sorted(entry["scores"].items())]}
            for name, entry in sequences.items()
        },
        "single_rows": single_rows,
        "hypernetwork": {
            name: {k: v for k, v in entry.items() if k not in ("scores", "reference")}
            | {
                "scores": [{"after": k, "task": t} | r for (k, t), r in sorted(entry["scores"].items())],
                "reference": [{"task": t} | r for t, r in sorted(entry.get("reference", {}).items())],
            }
            for name, entry in hypernetwork.items()
        },
    }


def _result(row: dict, *keys: str) -> dict:
    return {k: v for k, v in row.items() if k not in keys}


def read_scores(source: str | Path) -> dict:
    """A run's scores file (``source``: the file, or a run directory holding eval/cl_scores.json), in the form
    ``portable_scores`` was given it. RunError naming the problem for anything else."""
    import json

    path = Path(source)
    if path.is_dir():
        path = RunDir(path).eval / SCORES_FILE
    if not path.is_file():
        raise RunError(f"{path} does not exist: run `vcrl eval` on the run first (it writes eval/{SCORES_FILE})")
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or data.get("format") != SCORES_FORMAT:
            raise ValueError(f"not a scores file of format {SCORES_FORMAT}")
        sequences = {
            name: _result(e, "scores")
            | {"scores": {(r["step"], r["position"]): _result(r, "step", "position") for r in e["scores"]}}
            for name, e in data["sequences"].items()
        }
        hypernetwork = {
            name: _result(e, "scores", "reference")
            | {
                "scores": {(r["after"], r["task"]): _result(r, "after", "task") for r in e["scores"]},
                "reference": {r["task"]: _result(r, "task") for r in e["reference"]},
            }
            for name, e in data["hypernetwork"].items()
        }
        rows = list(data["single_rows"])
        episodes, seed = int(data["episodes"]), int(data["eval_seed"])
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise RunError(
            f"{path} is not a vcrl scores file ({type(err).__name__}: {err}); write it again with `vcrl eval`"
        ) from None
    return {
        "path": path,
        "episodes": episodes,
        "eval_seed": seed,
        "sequences": sequences,
        "hypernetwork": hypernetwork,
        "single_rows": rows,
        "provenance": data.get("provenance") if isinstance(data.get("provenance"), dict) else None,
    }


def made_by(part: dict) -> str:
    """The vcrl version a scores file records (``unrecorded`` for one written before files recorded it)."""
    return (part.get("provenance") or {}).get("vcrl_version") or "unrecorded"


def merged_scores(sources: list[str | Path], mixed_versions: bool = False) -> tuple[dict, dict, list[dict]]:
    """(hypernetwork, sequences, single_rows) of several runs' scores files, for one table over all their seeds.
    The runs must have been scored alike (the same episodes), made by one vcrl version (``mixed_versions``: or not)
    and must not hold the same agent twice (a seed run on two machines); each run's hypernetwork fits count as
    seeds of their own."""
    parts = [read_scores(s) for s in sources]
    if not parts:
        raise RunError("give at least one run (or scores file) to combine")
    episodes = {p["episodes"] for p in parts}
    if len(episodes) > 1:
        raise RunError(f"the runs were scored on different numbers of episodes ({sorted(episodes)}): score them alike")
    versions = {made_by(p) for p in parts}
    if len(versions) > 1 and not mixed_versions:
        named = ", ".join(f"{Path(p['path']).name}: {made_by(p)}" for p in parts)
        raise RunError(
            f"the runs were made by different vcrl versions ({named}): score them with one version, or pass "
            "--mixed-versions to combine them anyway"
        )
    hypernetwork, sequences, rows, owner = {}, {}, [], {}
    for index, part in enumerate(parts):
        for name, entry in part["sequences"].items():
            label = method_label(entry["config"])
            name = name if label == entry["config"]["method"] else name.replace(entry["config"]["method"], label, 1)
            if name in sequences:
                raise RunError(
                    f"{owner[name]} and {part['path']} both hold the sequence agent {name}: combine runs of "
                    "different seeds"
                )
            sequences[name], owner[name] = entry, part["path"]
        for row in part["single_rows"]:
            key = (row["agent"], row["step"])
            if key in owner:
                raise RunError(
                    f"{owner[key]} and {part['path']} both hold the agent {row['agent']}: combine runs of different "
                    "seeds"
                )
            owner[key] = part["path"]
            rows.append(row)
        for name, entry in part["hypernetwork"].items():
            hypernetwork[f"{index}:{name}"] = entry
    return hypernetwork, sequences, rows
