"""The continual-learning outputs of a run's evaluation (``vcrl.cl_metrics``: the matrices, their metrics, the
continual-RL table, the heat maps and curves), and ``vcrl combine``: the same of several runs scored apart."""

from __future__ import annotations

from pathlib import Path

from vcrl.checkpoints import RunError, atomic_path, read_manifest_if_any, write_csv, write_json
from vcrl.run_dir import CL_METRICS, RunDir


def write_cl_metrics(
    run: Path, hypernetwork: dict | None = None, sequences: dict | None = None, single_rows: list[dict] | None = None
) -> dict:
    """The continual-learning matrices of ``run`` and their metrics (``vcrl.cl_metrics``): RUN/eval/cl_metrics.json,
    a CSV and a heat map per kind of learner (cl_srl_LEARNER.csv, cl_srl.png, and every task's probe error through
    the sequence, one line per learner, cl_srl_curves.png; for the agent hypernetworks' ``hypernetwork`` matrices
    cl_hyperfit_INPUT[-noreg]_SCORE.csv and cl_hyperfit_SCORE.png; for the agents trained through a sequence,
    ``sequences``, cl_sequence_METHOD-OBS_SCORE.csv, cl_sequence_SCORE.png, cl_sequence_curves.png and the table
    cl_sequence.md, their forward transfer against the single-task agents' ``single_rows``); returns them ({}
    without any)."""
    from vcrl.cl_metrics import run_cl_metrics, sequence_metrics

    metrics = run_cl_metrics(run, hypernetwork or {})
    metrics["sequence"] = sequence_metrics(sequences or {}, single_rows or [])
    return _write_cl_outputs(RunDir(run).eval, metrics, run)


def combine_runs(sources: list[str | Path], out: str | Path, mixed_versions: bool = False) -> dict:
    """The continual-RL table, matrices and figures of several runs together (``sources``: run directories or their
    eval/cl_scores.json, e.g. one seed a machine), written to ``out`` as ``vcrl eval`` writes them to RUN/eval;
    returns the metrics. RunError where the runs cannot be combined (``mixed_versions``: runs of different vcrl
    versions may be) or hold no continual-RL scores."""
    from vcrl.cl_metrics import hypernetwork_matrices, merged_scores, sequence_metrics

    hypernetwork, sequences, rows = merged_scores(sources, mixed_versions)
    metrics = {
        "srl": {},
        "hypernetwork": hypernetwork_matrices(hypernetwork) if hypernetwork else {},
        "sequence": sequence_metrics(sequences, rows),
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = _write_cl_outputs(out, metrics)
    if not written:
        raise RunError("the runs hold no continual-RL scores (no sequence agents, hypernetwork fits or students)")
    return written


def _write_cl_outputs(out: Path, metrics: dict, run: Path | None = None) -> dict:
    """Write ``metrics`` (cl_metrics.json, the matrices' CSVs and heat maps, the table and the curves) into ``out``;
    the SRL learners' probe curves come from ``run``'s probe errors. Returns ``metrics`` ({} when they are empty)."""
    from vcrl.plots import cl_heatmaps

    if not metrics["srl"] and not any(metrics["hypernetwork"].values()) and not any(metrics["sequence"].values()):
        return {}
    write_json(out / CL_METRICS, metrics)
    _write_sequence_outputs(out, metrics)
    for learner, entry in metrics["srl"].items():
        _write_matrix(out / f"cl_srl_{learner}.csv", entry)
    if metrics["srl"]:
        cl_heatmaps(
            metrics["srl"], out / "cl_srl.png", "SRL probe error (normalised state) after each task, on each task"
        )
        _sequence_curves(run, out / "cl_srl_curves.png")
    for score, fits in metrics["hypernetwork"].items():
        if not fits:
            continue
        for fit, entry in fits.items():
            _write_matrix(out / f"cl_hyperfit_{fit}_{score}.csv", entry)
        name = next(iter(fits.values()))["score"]
        cl_heatmaps(fits, out / f"cl_hyperfit_{score}.png", f"regenerated agents' {name} after each task, on each task")
    return metrics


def _write_sequence_outputs(out: Path, metrics: dict) -> None:
    """The sequence agents' matrices (CSV, heat maps), the table of every continual-RL method (beside the agent
    hypernetworks) and every task's score through the sequence."""
    from vcrl.cl_metrics import sequence_table
    from vcrl.plots import cl_heatmaps, sequence_curves

    sequence = metrics["sequence"]
    for score, groups in sequence.items():
        matrices = {name: entry for name, entry in groups.items() if entry.get("matrix") is not None}
        for name, entry in matrices.items():
            _write_matrix(out / f"cl_sequence_{name}_{score}.csv", entry)
        if matrices:
            what = next(iter(matrices.values()))["score"]
            cl_heatmaps(matrices, out / f"cl_sequence_{score}.png", f"one agent through the sequence: {what}")
    distilled = any(
        e.get("learner", "hypernetwork") != "hypernetwork" for e in metrics["hypernetwork"].get("success", {}).values()
    )
    if sequence.get("success") or distilled:  # the field's baselines in either setting, beside the hypernetwork
        with atomic_path(out / "cl_sequence.md") as tmp:
            tmp.write_text(sequence_table(metrics) + "\n")
    if sequence.get("success"):
        sequence_curves(sequence["success"], out / "cl_sequence_curves.png")


def _sequence_curves(run: Path, path: Path) -> None:
    """Every task's probe error (the whole normalised state) through the whole sequence, one line per learner."""
    import csv

    from vcrl.plots import forgetting_curves

    with open(RunDir(run).probe_errors, newline="") as f:
        rows = list(csv.DictReader(f))
    labels = list(dict.fromkeys(r["training_task"] for r in sorted(rows, key=lambda r: int(r["order"]))))
    reference = (read_manifest_if_any(RunDir(run).encode) or {}).get("probe_reference")
    forgetting_curves(rows, labels, path, reference, whole_state=True)


def _write_matrix(path: Path, entry: dict) -> None:
    tasks = entry["tasks"]
    rows = [
        {"after_task": f"{k}: {tasks[k]}"} | {f"{i}: {t}": v for i, (t, v) in enumerate(zip(tasks, row))}
        for k, row in enumerate(entry["matrix"])
    ]
    write_csv(path, rows)
