"""The legacy image path, the baseline of the record and image-environment benchmarks.

On the legacy path the backbone runs on the torch runtime (bf16 channels-last, ``--backbone-runtime
torch``) and the renderer reads back a float picture that numpy converts to 8 bits; vcrl's default
path runs the backbone through OpenVINO on the CPU and reads back 8-bit pictures. ``backbone_runtime(before)``
and ``picture_format(before)`` give a benchmark either path (``before`` True: the legacy one); the picture
format is restored however the block ends.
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
