"""Which torch device a stage runs on: ``--device auto | cpu | cuda``, with one-line errors."""

from __future__ import annotations

from vcrl.checkpoints import RunError


def resolve_device(device: str) -> str:
    """``auto``: CUDA where torch sees a device, else the CPU; ``cuda`` where there is none: RunError."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    return device
