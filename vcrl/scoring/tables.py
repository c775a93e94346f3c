"""The PPO agents' learning curves and final table beside the random agent and the thesis, and the comparison of
regenerated agents with their baselines (thesis 5.3, Figure 5.3, Tables 5.1 and 5.2), as mean ± std over the
seeds (the hypernetwork's over its fits)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from vcrl.checkpoints import atomic_path, write_csv, write_json
from vcrl.envs.task import task_order
from vcrl.names import label_task, obs_order
from vcrl.run_dir import PPO_EVAL

THESIS_MEAN_DISTANCE_M = {
    ("reaching", "numeric"): 0.114,
    ("pushing", "numeric"): 0.219,
    ("reaching", "features"): 0.452,
    ("pushing", "features"): 0.246,
    ("reaching", "srl"): 0.429,
    ("pushing", "srl"): 0.194,
    ("reaching", "csrl"): 0.408,
    ("pushing", "csrl"): 0.203,
}  # thesis 5.1, the final mean distances of its agents


# --- continual RL: regenerated agents beside the baselines (thesis 5.3, Figure 5.3, Tables 5.1/5.2) ---
KINDS = ("baseline", "hypernetwork", "hypernetwork-noreg")  # noreg: fitted without the output regulariser


def aggregate(rows: list[dict], floors: dict, episodes: int, seed: int, sequence=()) -> dict:
    """The learning curves and the final snapshots' scores per task and observation type, the tasks in
    ``sequence``'s order (the run's ``--tasks``), then the registry's."""
    by_group_step = defaultdict(list)
    for row in rows:
        by_group_step[(row["task"], row["obs"], row["step"])].append(row)
    curves = defaultdict(list)
    for (task, obs, step), group in sorted(by_group_step.items()):
        d = np.array([r["mean_distance_m"] for r in group])
        curves[(task, obs)].append(
            {
                "step": step,
                "seeds": len(group),
                "mean_distance_m": float(d.mean()),
                "std_distance_m": float(d.std()),
                "success_rate": float(np.mean([r["success_rate"] for r in group])),
                "mean_return": float(np.mean([r["mean_return"] for r in group])),
            }
        )
    final = []
    order = sorted(curves, key=lambda k: (task_order(k[0], sequence), obs_order(k[1])))
    for task, obs in order:
        last_step = max(r["step"] for r in rows if r["task"] == task and r["obs"] == obs)
        last = [r for r in rows if r["task"] == task and r["obs"] == obs and r["step"] == last_step]
        d = np.array([r["mean_distance_m"] for r in last])
        final.append(
            {
                "task": task,
                "obs": obs,
                "seeds": len(last),
                "step": last_step,
                "mean_distance_m": float(d.mean()),
                "std_distance_m": float(d.std()),
                "success_rate": float(np.mean([r["success_rate"] for r in last])),
                "mean_return": float(np.mean([r["mean_return"] for r in last])),
                "random_mean_distance_m": floors[task]["mean_distance_m"],
                "thesis_mean_distance_m": THESIS_MEAN_DISTANCE_M.get((task, obs)),
            }
        )
    return {
        "episodes": episodes,
        "eval_seed": seed,
        "final": final,
        "random": floors,
        "curves": {f"{t}|{o}": curves[(t, o)] for t, o in order},
    }


def final_table(report: dict) -> str:
    """Markdown table of the final snapshots, beside the random floor and the thesis."""
    lines = [
        "| task | obs | seeds | steps | mean distance (m) | success | return | random agent (m) | thesis (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["final"]:
        thesis = f"{r['thesis_mean_distance_m']:.3f}" if r["thesis_mean_distance_m"] is not None else "–"
        lines.append(
            f"| {r['task']} | {r['obs']} | {r['seeds']} | {r['step']:,} | {r['mean_distance_m']:.3f} ± "
            f"{r['std_distance_m']:.3f} "
            f"| {r['success_rate']:.2f} | {r['mean_return']:.1f} | {r['random_mean_distance_m']:.3f} | {thesis} |"
        )
    return "\n".join(lines)


def write_outputs(out_dir: Path, rows: list[dict], report: dict) -> None:
    write_json(out_dir / PPO_EVAL, report | {"snapshots": rows})
    write_csv(out_dir / "ppo_eval.csv", rows)
    with atomic_path(out_dir / "table.md") as tmp:
        tmp.write_text(final_table(report) + "\n")
    from vcrl.plots import learning_curves

    learning_curves(report, out_dir / "learning_curves.png")


def agent_label(obs: str, kind: str) -> str:
    """How a group of agents is named in the tables: the observation type, plus the kind unless a baseline."""
    return obs if kind == "baseline" else f"{obs} {kind}"


def comparison(report: dict, regenerated: list[dict], sequence=()) -> dict:
    """Baselines, hypernetwork agents and the random agent side by side, and the ratio matrices.

    ``comparison``: per task, observation type and kind the mean and std distance over seeds (baselines:
    PPO seeds at their final snapshot; hypernetwork agents: hypernetwork seeds, listed in
    ``hyperfit_seeds``), with the number of seeds in ``seeds``. ``ratios``:
    per task, cell [row][col] = distance_col / distance_row (thesis Tables 5.1 and 5.2, so a
    better row agent gives more than 1). Tasks in ``sequence``'s order (the run's ``--tasks``), then the registry's.
    """
    groups = [
        {
            "task": r["task"],
            "obs": r["obs"],
            "kind": "baseline",
            "seeds": r["seeds"],
            "hyperfit_seeds": [],
            "mean_distance_m": r["mean_distance_m"],
            "std_distance_m": r["std_distance_m"],
            "success_rate": r["success_rate"],
        }
        for r in report["final"]
    ]
    by_group = defaultdict(list)
    for row in regenerated:
        by_group[(row["task"], row["obs"], row["kind"])].append(row)
    for label in {task for task, _, _ in by_group} - {g["task"] for g in groups}:  # a task met again: NAME@N
        groups += [g | {"task": label} for g in groups if g["task"] == label_task(label) and g["kind"] == "baseline"]
    for (task, obs, kind), rows in by_group.items():
        d = np.array([r["mean_distance_m"] for r in rows])
        groups.append(
            {
                "task": task,
                "obs": obs,
                "kind": kind,
                "seeds": len(rows),
                "hyperfit_seeds": sorted(r["hyperfit_seed"] for r in rows),
                "mean_distance_m": float(d.mean()),
                "std_distance_m": float(d.std()),
                "success_rate": float(np.mean([r["success_rate"] for r in rows])),
            }
        )
    groups.sort(key=lambda g: (task_order(g["task"], sequence), obs_order(g["obs"]), KINDS.index(g["kind"])))
    ratios = {}
    for task in dict.fromkeys(g["task"] for g in groups):
        mine = [g for g in groups if g["task"] == task]
        d = np.array([g["mean_distance_m"] for g in mine])
        ratios[task] = {
            "agents": [agent_label(g["obs"], g["kind"]) for g in mine],
            "seeds": [g["seeds"] for g in mine],
            "mean_distance_m": d.tolist(),
            "std_distance_m": [g["std_distance_m"] for g in mine],
            "matrix": (d[None, :] / d[:, None]).tolist(),
        }
    return {"hypernetwork": regenerated, "comparison": groups, "ratios": ratios}


def ratio_tables(report: dict) -> str:
    """Markdown ratio matrices per task, like thesis Tables 5.1 and 5.2."""
    lines = [
        "# Final performance ratios (like thesis Tables 5.1 and 5.2)",
        "",
        (
            "Cell (row, column) = mean distance of the column agent / mean distance of the row agent: above 100 % the "
            "row agent is better. Distances are mean ± std over seeds (baselines: PPO seeds at their final snapshot; "
            f"hypernetwork agents: hypernetwork seeds), {report['episodes']} episodes each."
        ),
    ]
    for task, table in report["ratios"].items():
        agents = table["agents"]
        lines += [
            "",
            f"## {task}",
            "",
            "| agent | seeds | mean distance (m) | " + " | ".join(agents) + " |",
            "|---|---|---|" + "---|" * len(agents),
        ]
        for i, agent in enumerate(agents):
            cells = " | ".join(f"{100 * v:.1f}%" for v in table["matrix"][i])
            lines.append(
                f"| {agent} | {table['seeds'][i]} | {table['mean_distance_m'][i]:.3f} ± "
                f"{table['std_distance_m'][i]:.3f} | {cells} |"
            )
    return "\n".join(lines)


def comparison_table(report: dict) -> str:
    """Markdown table of thesis Figure 5.3 in numbers: per task and observation type, each kind's mean ± std (seeds),
    the random agent."""
    groups = {(g["task"], g["obs"], g["kind"]): g for g in report["comparison"]}
    kinds = [k for k in KINDS if any(kind == k for _, _, kind in groups)]
    lines = [
        "# Baseline, hypernetwork and random agents (like thesis Figure 5.3)",
        "",
        (
            "Mean distance over the episode in metres (lower is better), mean ± std over seeds with their number in "
            "brackets: baselines over PPO seeds at their final snapshot, hypernetwork agents over hypernetwork seeds "
            "(each regenerates the same snapshot per task, the best over the whole training and every PPO seed); the "
            f"random agent is one run. {report['episodes']} episodes each."
        ),
        "",
        "| task | obs | " + " | ".join(COMPARISON_COLUMNS[k] for k in kinds) + " | random agent |",
        "|---|---|" + "---|" * (len(kinds) + 1),
    ]
    for task, obs in dict.fromkeys((t, o) for t, o, _ in groups):
        cells = [
            f"{g['mean_distance_m']:.3f} ± {g['std_distance_m']:.3f} ({g['seeds']})" if g else "–"
            for g in (groups.get((task, obs, k)) for k in kinds)
        ]
        floor = report["random"].get(label_task(task), {}).get("mean_distance_m")
        lines.append(f"| {task} | {obs} | " + " | ".join(cells) + f" | {'–' if floor is None else f'{floor:.3f}'} |")
    return "\n".join(lines)


def write_comparison(out_dir: Path, report: dict) -> None:
    if report["hypernetwork"]:
        write_csv(out_dir / "hyperfit_eval.csv", report["hypernetwork"])
    if report["comparison"]:
        write_csv(
            out_dir / "comparison.csv",
            [
                g
                | {
                    "hyperfit_seeds": " ".join(map(str, g["hyperfit_seeds"])),
                    "random_mean_distance_m": report["random"].get(label_task(g["task"]), {}).get("mean_distance_m"),
                }
                for g in report["comparison"]
            ],
        )
        with atomic_path(out_dir / "comparison.md") as tmp:
            tmp.write_text(comparison_table(report) + "\n")
    with atomic_path(out_dir / "ratios.md") as tmp:
        tmp.write_text(ratio_tables(report) + "\n")
    for task, table in report["ratios"].items():
        write_csv(
            out_dir / f"ratios_{task}.csv",
            [
                {
                    "agent": agent,
                    "seeds": table["seeds"][i],
                    "mean_distance_m": table["mean_distance_m"][i],
                    "std_distance_m": table["std_distance_m"][i],
                    **{
                        f"ratio_vs_{other.replace(' ', '_')}": table["matrix"][i][j]
                        for j, other in enumerate(table["agents"])
                    },
                }
                for i, agent in enumerate(table["agents"])
            ],
        )
    from vcrl.plots import comparison_bars

    comparison_bars(report, out_dir / "comparison.png")


COMPARISON_COLUMNS = {
    "baseline": "baseline (PPO per task)",
    "hypernetwork": "hypernetwork (continual)",
    "hypernetwork-noreg": "hypernetwork, no regulariser",
}
