"""The camera shader pack: SAPIEN's ``minimal`` pack, trimmed to what our frames use.

SAPIEN's ``minimal`` camera pack draws three targets in a geometry pass (lit colour,
positions with segmentation ids, depth) and then a full-screen composite pass that blends
the environment map in where nothing was drawn. Our camera sees nothing but the floor and
what stands on it (the floor fills every pixel), the scenes have no environment map (it is
black, so its image-based lighting adds exactly zero), and we read only the colour. The
``colour`` pack derived here keeps the geometry pass's lighting code as it is and drops the
rest: no position/segmentation target, no image-based-lighting lookups, no composite pass.

The frames are bit-identical to ``minimal``'s ``Color`` (``tests/envs/test_render.py``
compares both on every frame of both tasks) and cost ~35 % less CPU time under lavapipe
(``benchmarks/env_throughput.py`` image rows).

The pack is derived at run time from the installed SAPIEN's own shader files, so none of
their source is copied into vcrl, into ``$XDG_CACHE_HOME/vcrl`` (or ``~/.cache/vcrl``),
once per SAPIEN version, and written atomically. If SAPIEN's files do not look as expected
(another SAPIEN release), ``minimal`` is used as it is.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from pathlib import Path

from vcrl.checkpoints import cache_root

FALLBACK_PACK = "minimal"
REVISION = 1  # of the edits below: a new one gets its own cache directory

# the edits, as (what the original line or block starts with); each must be found once
_SEGMENTATION_OUTPUT = "outPositionSegmentation"
_IBL_START = "  vec3 wnormal ="
_IBL_END = "  color += sceneBuffer.ambientLight"


def _trimmed_fragment_shader(text: str) -> str | None:
    """minimal's gbuffer.frag with one colour output named Color; None if it is not as expected."""
    lines = text.splitlines(keepends=True)
    kept = [line for line in lines if _SEGMENTATION_OUTPUT not in line]
    if len(lines) - len(kept) != 2:  # its declaration and its one assignment
        return None
    out = "".join(kept)
    start, end = out.find(_IBL_START), out.find(_IBL_END)
    if start < 0 or end < start or out.count(_IBL_START) != 1:
        return None
    out = out[:start] + out[end:]
    if out.count("outColorRaw") != 2:  # declaration and assignment
        return None
    return out.replace("outColorRaw", "outColor")


def colour_pack(sapien) -> str:
    """The directory of the ``colour`` camera pack (built on first use), or ``"minimal"``."""
    source = Path(sapien.__file__).parent / "vulkan_shader"
    target = cache_root() / f"shaders-sapien-{sapien.__version__}-r{REVISION}"
    pack = target / "colour"
    if (pack / "gbuffer.frag").is_file():
        return str(pack)
    try:
        fragment = _trimmed_fragment_shader((source / FALLBACK_PACK / "gbuffer.frag").read_text())
    except OSError:
        fragment = None
    if fragment is None:
        warnings.warn(
            f"SAPIEN {sapien.__version__}'s minimal shader is not as vcrl expects; rendering with it untrimmed",
            stacklevel=2,
        )
        return FALLBACK_PACK
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".shaders-", dir=target.parent))
        shutil.copytree(source / "common", staging / "common")  # the included light and shadow code
        (staging / "colour").mkdir()
        for name in ("gbuffer.vert", "shadow.vert"):
            shutil.copy2(source / FALLBACK_PACK / name, staging / "colour" / name)
        (staging / "colour" / "gbuffer.frag").write_text(fragment)
        try:
            os.replace(staging, target)
        except OSError:  # another process finished first: use its copy
            shutil.rmtree(staging, ignore_errors=True)
    except OSError as err:
        warnings.warn(
            f"cannot write vcrl's camera shaders under {target.parent} ({err}); rendering with minimal", stacklevel=2
        )
        return FALLBACK_PACK
    return str(pack) if (pack / "gbuffer.frag").is_file() else FALLBACK_PACK
