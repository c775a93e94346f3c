"""Several devices for one stage: ``--devices N --strategy ddp|ddp_spawn`` of ``vcrl encode`` and ``vcrl hyperfit``.

Training runs under Lightning's DDP strategy: one process ("rank") per device, each with a whole
copy of the module; every backward pass that Lightning runs averages the gradients over the
ranks (all-reduce) before the optimizer steps, so every rank applies the same update and the
copies stay identical. What vcrl adds to Lightning:

- every rank runs the whole stage function, not only ``Trainer.fit``: each builds the same module
  and the same Trainers in the same order from the same files, and only global rank 0 writes
  (``is_rank_zero``). What a stage deletes before training (``--force``) is deleted before the
  other ranks start, so that every rank decides from the same files what to resume or skip;
- ``ddp`` is Lightning's subprocess launcher: at the first ``Trainer.fit`` it starts the other
  ranks by running the same command line again. Right for ``vcrl encode ...``; from Python (pytest,
  a notebook, a worker process) it would run the wrong program, so use ``ddp_spawn`` there;
- ``ddp_spawn`` starts the ranks here with torch.multiprocessing (spawn), each running the stage
  under ``ddp``. It is not Lightning's own ddp_spawn, which runs only ``fit`` in its workers and
  loses what callbacks and the module gathered there (probe rows, loss rows, Rerun streams);
- ``resolve_devices`` turns devices that are not there into one-line errors.

On the CPU the ranks talk through gloo (how the tests check DDP, on one machine); on GPUs through NCCL.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from vcrl.checkpoints import RunError

STRATEGIES = ("auto", "ddp", "ddp_spawn")
ACCELERATORS = ("auto", "cpu", "gpu")


@dataclass(frozen=True)
class Devices:
    """Where a stage trains: ``count`` processes of ``accelerator``, started as ``strategy`` says."""

    count: int
    strategy: str  # "auto" (one process, no DDP), "ddp" or "ddp_spawn"
    accelerator: str  # "cpu" or "gpu"

    @property
    def distributed(self) -> bool:
        return self.strategy != "auto"

    def trainer_options(self) -> dict:
        """``pl.Trainer`` keyword arguments. Inside ranks started by ``spawn`` Lightning's ddp finds
        them already running (LOCAL_RANK is set) and starts nothing."""
        return {
            "accelerator": self.accelerator,
            "devices": self.count,
            "strategy": "ddp" if self.distributed else "auto",
        }


def quiet_lightning() -> None:
    """Lightning's INFO lines (the GPU/TPU banners, its tips) stay out of the terminal, and its own deprecation
    warning about torch's pytree; other warnings still show. The one place vcrl quiets Lightning (``vcrl run``
    unless --verbose, ``vcrl encode`` and ``vcrl hyperfit`` with --quiet)."""
    import logging
    import warnings

    import lightning.pytorch  # noqa: F401 - first: importing it sets its logger to INFO

    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")  # Lightning's, not ours


def cpu_cores() -> int:
    """The cores this process may use (its affinity where the system reports one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def resolve_devices(devices: int = 1, strategy: str = "auto", accelerator: str = "cpu") -> Devices:
    """The ``Devices`` of ``--devices/--strategy/--accelerator``; RunError for devices that are not here.

    ``accelerator`` auto: a GPU where torch sees one, else the CPU; ``strategy`` auto: no DDP on one
    device, ``ddp`` on several."""
    import torch

    if strategy not in STRATEGIES:
        raise RunError(f"unknown --strategy {strategy!r}: choose one of {', '.join(STRATEGIES)}")
    if accelerator not in ACCELERATORS:
        raise RunError(f"unknown --accelerator {accelerator!r}: choose one of {', '.join(ACCELERATORS)}")
    if isinstance(devices, bool) or not isinstance(devices, int) or devices < 1:
        raise RunError(f"--devices must be a positive number of devices, got {devices!r}")
    if accelerator == "auto":
        accelerator = "gpu" if torch.cuda.is_available() else "cpu"
    if accelerator == "gpu":
        gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if gpus == 0:
            raise RunError(
                "--accelerator gpu needs a CUDA GPU, and torch sees none here: use --accelerator cpu "
                "(--devices N then runs N processes on the CPU)"
            )
        if devices > gpus:
            raise RunError(
                f"--devices {devices} asks for more GPUs than the {gpus} torch sees here: use --devices {gpus} or fewer"
            )
    elif devices > cpu_cores():
        raise RunError(
            f"--devices {devices} asks for more CPU processes than the {cpu_cores()} cores here: "
            f"use --devices {cpu_cores()} or fewer, or --accelerator gpu on a machine with GPUs"
        )
    if strategy == "auto":
        strategy = "ddp" if devices > 1 else "auto"
    return Devices(devices, strategy, accelerator)


def global_rank() -> int:
    """This process's global rank in a DDP stage, 0 without DDP. Known before the first Trainer:
    Lightning reads it from the environment the launchers set (LOCAL_RANK, RANK, ...)."""
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    return rank_zero_only.rank


def is_rank_zero() -> bool:
    """Whether this process writes the stage's files (global rank 0, or no DDP)."""
    return global_rank() == 0


def spawn(devices: Devices, function: Callable, *args) -> None:
    """Run ``function(*args)`` in ``devices.count`` new processes, one per rank, with the environment
    Lightning's ddp reads; returns once all have finished. A user error in a rank (a RunError)
    comes back as RunError, after the other ranks are stopped."""
    import torch.multiprocessing as mp
    from lightning.fabric.plugins.environments.lightning import find_free_network_port

    env = {
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(find_free_network_port()),
        "NODE_RANK": "0",
        "WORLD_SIZE": str(devices.count),
    }
    errors = mp.get_context("spawn").SimpleQueue()
    try:
        mp.start_processes(_rank_main, args=(env, errors, function, args), nprocs=devices.count, start_method="spawn")
    except mp.ProcessException:
        if not errors.empty():
            raise RunError(errors.get()) from None
        raise


def _rank_main(local_rank: int, env: dict, errors, function: Callable, args: tuple) -> None:
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    os.environ.update(env, LOCAL_RANK=str(local_rank))
    rank_zero_only.rank = local_rank  # set on import from the environment, but lightning may be imported already
    try:
        function(*args)
    except RunError as err:  # user errors, as vcrl.cli sees them (any other keeps its traceback in the rank)
        errors.put(str(err))
        raise


def fit(trainer, module, **kwargs) -> None:
    """``trainer.fit(module, **kwargs)`` in training mode, where Ctrl-C stays a KeyboardInterrupt.

    A module reloaded to go on training (a resumed encode or hypernetwork fit) comes from its checkpoint in eval
    mode, which Lightning keeps (with a warning) rather than switching; it is put in training mode first.
    Lightning catches the KeyboardInterrupt itself, tears down, ignores SIGINT from then on and
    calls ``sys.exit(1)``, so a stage that Lightning trains would end with exit code 1 and no
    message, unlike every other stage. This turns that exit back into the interrupt (the CLI
    then says what was kept and exits 130) and restores Python's SIGINT handler."""
    import signal

    module.train()
    try:
        trainer.fit(module, **kwargs)
    except SystemExit:
        if not trainer.interrupted:
            raise
        signal.signal(signal.SIGINT, signal.default_int_handler)
        raise KeyboardInterrupt from None
