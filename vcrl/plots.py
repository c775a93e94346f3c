"""Pictures of a run: contact sheets of camera frames (and, later, learning curves)."""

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
    """Mean distance over training per input type, one panel per task (like thesis Figure 5.1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({key.split("|")[0] for key in report["curves"]}, key=lambda t: t != "reaching")
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for key, curve in sorted(report["curves"].items()):
            if not key.startswith(task + "|"):
                continue
            steps = np.array([p["step"] for p in curve])
            mean = np.array([p["mean_distance_m"] for p in curve])
            std = np.array([p["std_distance_m"] for p in curve])
            line = ax.plot(steps, mean, marker="o", ms=3, label=f"{key.split('|')[1]} ({curve[-1]['seeds']} seeds)")[0]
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
