"""The image path as it ran before issue 14, for the benchmarks that measure it beside today's.

Before issue 14 the backbones ran on torch (bf16 channels-last) and the renderer read back a float
picture that numpy converted to 8 bits. ``backbone_runtime(before)`` and ``picture_format(before)``
give a benchmark either path; the picture format is restored however the block ends.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator


def backbone_runtime(before: bool) -> str:
    """The ``--backbone-runtime`` of either path."""
    return "torch" if before else "auto"


@contextlib.contextmanager
def picture_format(before: bool) -> Iterator[None]:
    """Inside the block, new worlds read back the picture of either path: ``vcrl.envs.robot.PICTURE_FORMAT``
    here and, through ``VCRL_PICTURE_FORMAT``, in worker processes spawned inside the block."""
    from vcrl.envs import robot

    shipped = robot.PICTURE_FORMAT
    if before:
        robot.PICTURE_FORMAT = os.environ["VCRL_PICTURE_FORMAT"] = robot.FLOAT_PICTURE_FORMAT
    try:
        yield
    finally:
        robot.PICTURE_FORMAT = shipped
        os.environ.pop("VCRL_PICTURE_FORMAT", None)
