"""Pictures of a run: contact sheets of camera frames, learning curves, forgetting curves, the continual-RL
comparison."""

from __future__ import annotations

import os

import numpy as np
from PIL import Image, ImageDraw

from vcrl.checkpoints import atomic_path


def contact_sheet(rows: dict[str, list[tuple[str, np.ndarray]]], path: str | os.PathLike, label_px: int = 14) -> None:
    """Save a grid of uint8 frames as a PNG: one row per key, each frame captioned.

    ``rows`` maps a row title to ``[(caption, (H, W, 3) uint8 frame), ...]``.
    """
    height, width = next(iter(rows.values()))[0][1].shape[:2]
    columns = max(len(frames) for frames in rows.values())
    sheet = Image.new("RGB", (columns * width, len(rows) * (height + label_px)), "white")
    draw = ImageDraw.Draw(sheet)
    for r, (title, frames) in enumerate(rows.items()):
        top = r * (height + label_px)
        for c, (caption, frame) in enumerate(frames):
            sheet.paste(Image.fromarray(frame), (c * width, top + label_px))
            draw.text((c * width + 3, top + 1), f"{title} {caption}", fill="black")
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")


def learning_curves(report: dict, path: str | os.PathLike) -> None:
    """Mean distance over training per observation type, one panel per task (like thesis Figure 5.1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(key.split("|")[0] for key in report["curves"]))  # in the evaluation's order
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for key, curve in sorted(report["curves"].items()):
            if not key.startswith(task + "|"):
                continue
            steps = np.array([p["step"] for p in curve])
            mean = np.array([p["mean_distance_m"] for p in curve])
            std = np.array([p["std_distance_m"] for p in curve])
            label = f"{key.split('|')[1]} ({_seeds(curve[-1]['seeds'])})"
            line = ax.plot(steps, mean, marker="o", ms=3, label=label)[0]
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.axhline(report["random"][task]["mean_distance_m"], color="grey", ls="--", label="random agent")
        for row in report["final"]:
            if row["task"] == task and row["thesis_mean_distance_m"] is not None:
                ax.axhline(row["thesis_mean_distance_m"], color="black", ls=":", lw=1, label=f"thesis ({row['obs']})")
        ax.set(title=task, xlabel="environment steps", ylabel="mean distance over the episode (m)", ylim=(0, None))
        ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def forgetting_curves(
    rows: list[dict],
    tasks: list[str],
    path: str | os.PathLike,
    reference: dict[str, dict] | None = None,
    whole_state: bool = False,
) -> None:
    """Probe error on each task's validation data through the task sequence, per learner (like thesis Figure 5.2).

    One row of panels per evaluated task, one column per entry group of ``vcrl.state_layout.FIGURE_GROUPS``
    (positions in m, directions unitless, joint angles in rad, velocities in rad/s): the group's mean
    absolute error against training iterations over the whole sequence (``iteration``), a dotted line
    where the next task starts; one line per learner, the mean over seeds with a band of one std.
    ``reference``: per task, ``probe_errors.csv``-style columns of always predicting the mean state,
    drawn as a dashed line. ``whole_state``: one column only, the mean absolute error of the whole normalised
    state (``mean_abs_error``, what the continual-learning matrices score).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vcrl.learners import learner_order
    from vcrl.state_layout import FIGURE_GROUPS, group_column

    columns = (
        [("mean_abs_error", "", "the whole normalised state")]
        if whole_state
        else [(group_column(group), unit, title) for group, (_, unit, title) in FIGURE_GROUPS.items()]
    )
    width = 3.3 * len(columns) if not whole_state else 7.0
    fig, axes = plt.subplots(
        len(tasks), len(columns), figsize=(width, 2.9 * len(tasks)), squeeze=False, sharex=True
    )  # every row over the whole sequence
    learners = sorted({r["learner"] for r in rows}, key=learner_order)
    starts = sorted({int(r["iteration"]) - int(r["phase_step"]) for r in rows if r["training_task"] != tasks[0]})
    for i, eval_task in enumerate(tasks):
        for j, (column, unit, title) in enumerate(columns):
            ax = axes[i, j]
            for learner in learners:
                mine = [r for r in rows if r["learner"] == learner and r["eval_task"] == eval_task]
                if not mine:
                    continue
                seeds = sorted({r["seed"] for r in mine})
                curves = [sorted((r for r in mine if r["seed"] == s), key=lambda r: int(r["order"])) for s in seeds]
                length = min(len(c) for c in curves)  # a seed still training has fewer points
                x = np.array([float(r["iteration"]) for r in curves[0][:length]])
                errors = np.array([[float(r[column]) for r in c[:length]] for c in curves])
                mean = errors.mean(0)
                line = ax.plot(
                    x,
                    mean,
                    marker="o",
                    ms=2.5,
                    lw=1.2,
                    label=f"{learner} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})",
                )[0]
                if len(seeds) > 1:
                    std = errors.std(0)
                    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
            for start in starts:
                ax.axvline(start, color="grey", ls=":", lw=1)
            if reference and eval_task in reference and column in reference[eval_task]:
                ax.axhline(
                    reference[eval_task][column], color="black", ls="--", lw=1, label="predicting the mean state"
                )
            ax.set_ylim(bottom=0)
            ax.tick_params(labelsize=7)
            if i == 0:
                ax.set_title(title, fontsize=9)
            if i == len(tasks) - 1:
                ax.set_xlabel("training iterations (whole sequence)", fontsize=8)
            ax.set_ylabel(
                f"{eval_task}: abs. error ({unit or 'unitless'})" if j == 0 else f"abs. error ({unit or 'unitless'})",
                fontsize=8,
            )
    handles, labels = axes[0, 0].get_legend_handles_labels()
    ncol = min(4, len(labels)) if whole_state else len(labels)
    fig.legend(handles, labels, loc="lower center", ncol=ncol or 1, fontsize=8, frameon=False)
    fig.suptitle(
        "ground-truth probe error on each task's validation data (rows)"
        + ("\n" if whole_state else " ")
        + "through "
        + " → ".join(tasks)
        + "; dotted: the next task starts",
        fontsize=10 if not whole_state else 9,
    )
    legend_rows = -(-len(labels) // (ncol or 1))
    fig.tight_layout(rect=(0, 0.02 + 0.03 * legend_rows * (4 / max(len(tasks), 1)) ** 0.5, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def comparison_bars(report: dict, path: str | os.PathLike) -> list[dict]:
    """Baseline, hypernetwork and random agents per observation type, one panel per task (like thesis Figure 5.3).

    Bars are the mean distance over seeds, error bars one std (``report["comparison"]``: PPO seeds
    for the baselines, hypernetwork seeds for the regenerated agents); the legend gives the seed
    counts. Returns the bars drawn: ``{task, obs, kind, mean_distance_m, std_distance_m, seeds}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vcrl.names import label_task

    groups = report["comparison"]
    tasks = list(dict.fromkeys(g["task"] for g in groups))
    kinds = list(dict.fromkeys(g["kind"] for g in groups)) + ["random"]
    names = {
        "baseline": "baseline (PPO per task)",
        "hypernetwork": "hypernetwork (continual)",
        "hypernetwork-noreg": "hypernetwork, no regulariser",
        "random": "random agent",
    }
    colours = {
        "baseline": "tab:blue",
        "hypernetwork": "tab:orange",
        "hypernetwork-noreg": "tab:red",
        "random": "tab:grey",
    }
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(5.5 * max(1, len(tasks)), 4), squeeze=False)
    width = 0.8 / len(kinds)
    drawn = []
    for ax, task in zip(axes[0], tasks):
        observed = list(dict.fromkeys(g["obs"] for g in groups if g["task"] == task))
        floor = report["random"].get(label_task(task), {}).get("mean_distance_m")  # reaching@2: reaching's
        for i, kind in enumerate(kinds):
            x, mean, std = [], [], []
            for j, obs in enumerate(observed):
                found = [g for g in groups if g["task"] == task and g["obs"] == obs and g["kind"] == kind]
                if kind == "random":
                    found = [{"mean_distance_m": floor, "std_distance_m": 0.0, "seeds": 1}] if floor is not None else []
                if found:
                    x.append(j + (i - (len(kinds) - 1) / 2) * width)
                    mean.append(found[0]["mean_distance_m"])
                    std.append(found[0]["std_distance_m"])
                    drawn.append(
                        {
                            "task": task,
                            "obs": obs,
                            "kind": kind,
                            "mean_distance_m": mean[-1],
                            "std_distance_m": std[-1],
                            "seeds": found[0]["seeds"],
                        }
                    )
            ax.bar(
                x,
                mean,
                width,
                yerr=None if kind == "random" else std,
                capsize=3,
                color=colours.get(kind),
                label=names.get(kind, kind) + _seed_counts([g["seeds"] for g in groups if g["kind"] == kind]),
            )
        ax.set_xticks(range(len(observed)), observed)
        ax.set(title=task, xlabel="observation", ylabel="mean distance over the episode (m)", ylim=(0, None))
    handles, labels = axes[0, 0].get_legend_handles_labels()
    columns = min(len(kinds), 2 * len(axes[0]))  # the labels with their seed counts: two per 5.5-inch panel
    fig.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07 * -(-len(kinds) // columns), 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return drawn


def _seeds(count: int) -> str:
    """A legend's "1 seed", "3 seeds"."""
    return f"{count} seed{'' if count == 1 else 's'}"


def _seed_counts(counts: list[int]) -> str:
    """A legend's seed count: ", 5 seeds", ", 1–2 seeds", or nothing (the random agent)."""
    if not counts:
        return ""
    low, high = min(counts), max(counts)
    return f", {_seeds(low)}" if low == high else f", {low}–{high} seeds"


def cl_heatmaps(matrices: dict[str, dict], path: str | os.PathLike, title: str) -> None:
    """One heat map per learner of its K x K continual-learning matrix (rows: after training on the k-th
    task; columns: scored on the i-th), each cell written in; empty where a task was not learnt yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(matrices)
    size = max(len(m["tasks"]) for m in matrices.values())
    fig, axes = plt.subplots(
        1,
        len(names),
        figsize=(2.0 + (1.0 + 0.9 * size) * len(names), 1.6 + 0.9 * size),
        squeeze=False,
        layout="constrained",
    )
    values = np.concatenate([np.asarray(m["matrix"], dtype=float).ravel() for m in matrices.values()])
    finite = values[np.isfinite(values)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    for j, (ax, name) in enumerate(zip(axes[0], names)):
        entry = matrices[name]
        matrix = np.asarray(entry["matrix"], dtype=float)
        image = ax.imshow(np.ma.masked_invalid(matrix), cmap="viridis_r", vmin=vmin, vmax=vmax)
        for (k, i), value in np.ndenumerate(matrix):
            if np.isfinite(value):
                ax.text(
                    i,
                    k,
                    f"{value:.2g}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if value > (vmin + vmax) / 2 else "black",
                )
        labels = [f"{j}: {t}" for j, t in enumerate(entry["tasks"])]
        ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(labels)), labels if j == 0 else [], fontsize=8)
        ax.set_xlabel("scored on")
        if j == 0:
            ax.set_ylabel("after training on")
        ax.set_title(f"{name}: mean forgetting {entry['mean_forgetting']:+.3f}", fontsize=9)
    fig.colorbar(image, ax=axes[0].tolist(), shrink=0.8)
    # placed above the axes' titles by hand: constrained layout keeps the square heat maps centred in a taller
    # figure, so an automatically placed title ran into the middle map's
    fig.suptitle(title, fontsize=10, y=1.04)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


def sequence_curves(groups: dict[str, dict], path: str | os.PathLike) -> None:
    """Each position's success rate through the whole run of one agent per method (``vcrl ppo --sequence``), one
    panel per position, a line per method (mean over seeds, a band of one std), a dotted line where a position's
    training starts; multitask, trained on every position at once for as many steps, on the same axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = next(iter(groups.values()))["tasks"]
    k = len(labels)
    fig, axes = plt.subplots(1, k, figsize=(4.2 * k, 3.6), squeeze=False, sharey=True)
    for j, (ax, label) in enumerate(zip(axes[0], labels)):
        for name, entry in groups.items():
            if entry["tasks"] != labels or not entry["through"][j]:
                continue
            x, mean, std = (np.array(v) for v in zip(*entry["through"][j]))
            line = ax.plot(x, mean, lw=1.5, label=f"{name} ({_seeds(entry.get('seeds', 0))})")[0]
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.15)
        for boundary in range(1, k):
            ax.axvline(boundary / k, color="grey", ls=":", lw=1)
        ax.axvspan(j / k, (j + 1) / k, color="grey", alpha=0.08)
        ax.set(title=f"{j}: {label}", xlabel="fraction of the whole run", ylim=(-0.02, 1.02))
        if j == 0:
            ax.set_ylabel("success rate")
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle("each task's success through the sequence (shaded: while it is trained)", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
