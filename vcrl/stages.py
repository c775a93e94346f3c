"""One protocol for vcrl's stages, and the one list of them.

A stage is a module of its own (``vcrl/ppo.py``, ``record.py``, ...) that exports one object following
``Stage``: its name, its typed config derived from a scale, its status in a run directory, ``run`` and
``estimate`` (time and peak memory from assumed rates).
``vcrl run`` runs the stages of ``PIPELINE`` in order, ``vcrl sweep`` runs their parts as jobs, and
``vcrl run --dry-run`` measures each at its real sizes (``vcrl.dry_run``). No stage imports another:
they meet in the run directory (``vcrl.run_dir``) and share the parts below them (agents on disk,
scoring, devices, observers, models, environments).

Adding a stage means writing its module and adding one line to ``PIPELINE``.
"""

from __future__ import annotations

import importlib
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from vcrl.rerun_io import RerunSink
from vcrl.run_dir import RunDir
from vcrl.scales import Scale

# vcrl run's stages, in order: MODULE:OBJECT, imported when first needed (so that `vcrl --help` imports none)
PIPELINE = (
    "vcrl.ppo:NUMERIC_STAGE",
    "vcrl.record:STAGE",
    "vcrl.encode:STAGE",
    "vcrl.ppo:VISION_STAGE",
    "vcrl.hyperfit:STAGE",
    "vcrl.evaluate:STAGE",
    "vcrl.run_recording:STAGE",
    "vcrl.report:STAGE",
)
FINISHED, PARTIAL, NEW = "finished", "partial", "new"  # a stage's status in a run directory


@dataclass(frozen=True)
class StageContext:
    """How a stage runs: the torch device, progress bars (one per agent, dataset or evaluation), ``verbose``
    (also Lightning's banners and the per-epoch bars of the SRL and hypernetwork fits), the run's Rerun sink
    and where stage summaries are printed."""

    device: str = "cpu"
    progress: bool = False
    verbose: bool = False
    rerun: RerunSink | None = None
    echo: Callable[[str], None] = print

    @property
    def fit_progress(self) -> bool:
        return self.progress and self.verbose


@dataclass(frozen=True)
class Estimate:
    """What a stage will cost: seconds and peak memory (bytes; None where it is not estimated), and what the
    figure rests on."""

    seconds: float
    peak_bytes: int | None = None
    basis: str = ""


@dataclass(frozen=True)
class Measured:
    """A dry run of a stage: seconds per iteration over ``iterations`` measured ones, the iterations the stage
    has in all, the process's peak memory (bytes) and what one iteration is."""

    seconds_per_iteration: float
    iterations: int
    total_iterations: int
    peak_bytes: int
    iteration: str

    @property
    def projected_seconds(self) -> float:
        return self.seconds_per_iteration * self.total_iterations


class Stage(Protocol):
    """One stage of the study over a run directory."""

    name: str  # as `vcrl run` prints it and pipeline.json records it

    def config(self, scale: Scale, device: str) -> Any:
        """The stage's typed config at ``scale`` on ``device`` (cpu or cuda)."""

    def status(self, run: RunDir, config: Any) -> str:
        """FINISHED, PARTIAL or NEW: what ``run`` holds of this stage's outputs for ``config``."""

    def run(self, run: RunDir, config: Any, ctx: StageContext) -> None:
        """Run the stage (continuing what an interrupted run kept), writing into ``run``."""

    def estimate(self, config: Any, scale: Scale, gpu: bool) -> Estimate:
        """The stage's cost from assumed rates (no work done)."""


def part_status(manifest: dict | None) -> str:
    """The status of one part of a stage from its manifest (None: not begun)."""
    if manifest is None:
        return NEW
    return FINISHED if manifest.get("status") == "finished" else PARTIAL


def combined_status(statuses) -> str:
    """A stage's status from its parts': FINISHED where every part is, NEW where none has begun, else PARTIAL."""
    found = set(statuses)
    return FINISHED if found <= {FINISHED} else NEW if found == {NEW} else PARTIAL


def resolve(entry: str) -> Stage:
    module, _, name = entry.partition(":")
    return getattr(importlib.import_module(module), name)


def pipeline_stages() -> list[Stage]:
    """Every stage of ``vcrl run``, in order."""
    return [resolve(entry) for entry in PIPELINE]


def stage_names() -> list[str]:
    return [stage.name for stage in pipeline_stages()]


def timed(iterations: int, step: Callable[[], None]) -> float:
    """Seconds per call of ``step`` over ``iterations`` calls, after one call that warms it up."""
    step()
    started = time.perf_counter()
    for _ in range(iterations):
        step()
    return (time.perf_counter() - started) / iterations


def peak_bytes() -> int:
    """This process's peak resident memory so far (with its finished children's)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) * 1024  # Linux reports KiB


def tree_peak_bytes() -> int:
    """This process's peak resident memory plus that of each of its live descendants (an environment's
    workers), summed: what the process tree has needed at most, read while the descendants still run. Linux
    (their VmHWM in /proc); elsewhere this process's alone."""
    import os
    from pathlib import Path

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])  # the name in parentheses may hold spaces
        except (OSError, IndexError, ValueError):
            continue  # ended meanwhile
        children.setdefault(parent, []).append(int(stat.parent.name))
    total, todo = own, list(children.get(os.getpid(), []))
    while todo:
        pid = todo.pop()
        todo += children.get(pid, [])
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            continue
        total += next((int(line.split()[1]) * 1024 for line in status.splitlines() if line.startswith("VmHWM:")), 0)
    return total
