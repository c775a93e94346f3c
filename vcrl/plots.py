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
