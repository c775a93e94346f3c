"""Work in spawned child processes: one core each, side by side, never outliving the process that started them.

``vcrl sweep``'s local executor runs its jobs this way; ``vcrl run`` runs its numeric PPO agents side by side
with :func:`side_by_side` (each agent steps and updates on one thread, so two agents use two cores).
SAPIEN and torch do not survive a fork: children are spawned, so what they run must be picklable (a
module-level function and plain arguments).
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

from vcrl.checkpoints import RunError


def die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent dies, so no orphan writes on (PR_SET_PDEATHSIG)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


@contextmanager
def interrupts_held() -> Iterator[None]:
    """Ctrl-C held back until the block ends, then raised as the ``KeyboardInterrupt`` it is.

    A ``KeyboardInterrupt`` raised while a C extension initialises (``import sapien``, OpenVINO compiling
    a model, a Vulkan device starting) comes out as an ``ImportError`` or a ``RuntimeError``, or is lost
    inside it, so a run interrupted there would fail with a wrong message or go on. Only the main thread
    with Python's own handler is changed (a child that ignores SIGINT keeps ignoring it)."""
    import threading

    if threading.current_thread() is not threading.main_thread() or (
        signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    pressed = []
    signal.signal(signal.SIGINT, lambda *_: pressed.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if pressed:
        raise KeyboardInterrupt


def hold_interrupts_while_extensions_initialise() -> None:
    """From now on in this process, Ctrl-C pressed while a C extension module initialises is held until its
    import ends (:func:`interrupts_held`), then raised.

    An extension's initialisation may call back into Python and clear what goes wrong there: lxml's
    registers its classes with ``collections.abc``, so a ``KeyboardInterrupt`` raised at that moment is lost
    and the run goes on as if Ctrl-C had never been pressed (seen in ``vcrl run`` when Ctrl-C came while
    SAPIEN's URDF loader imported lxml, the first time a robot was built). Applies to every later import of
    an extension module; calling it again does nothing."""
    from importlib.machinery import ExtensionFileLoader

    if getattr(ExtensionFileLoader, "interrupts_held", False):
        return
    create, execute = ExtensionFileLoader.create_module, ExtensionFileLoader.exec_module

    def create_module(self, spec):
        with interrupts_held():
            return create(self, spec)

    def exec_module(self, module):
        with interrupts_held():
            execute(self, module)

    ExtensionFileLoader.create_module, ExtensionFileLoader.exec_module = create_module, exec_module
    ExtensionFileLoader.interrupts_held = True


# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
GLIBC_MMAP_MAX, GLIBC_TRIM_THRESHOLD = 65536, 128 * 1024  # glibc's defaults


def _mallopt(keep: bool) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mmap_max, trim = (0, 2**31 - 1) if keep else (GLIBC_MMAP_MAX, GLIBC_TRIM_THRESHOLD)
        applied = bool(libc.mallopt(M_MMAP_MAX, mmap_max)) and bool(libc.mallopt(M_TRIM_THRESHOLD, trim))
        if not keep:
            libc.malloc_trim(0)
        return applied
    except (OSError, AttributeError):  # not glibc
        return False


@contextmanager
def freed_memory_kept() -> Iterator[bool]:
    """Linux/glibc, inside the block: large allocations come from the heap and what is freed stays there for
    the next ones (yields whether that applied); after it, glibc's defaults again and the kept memory returned.

    By default glibc maps every allocation above 32 MB afresh and unmaps it when freed, so each new
    tensor of that size pays a page fault per page on first touch: the CSRL step's gradients of its 93 M-entry
    output layer (372 MB each, several a step) spent ~0.2 s each there on 2 AMD EPYC cores (docs/speed.md, 2026-12).
    Kept, freed pages are reused (the process's memory stays at its peak until the block ends). Only the
    main thread's allocations are served so (glibc's other arenas map large blocks whatever the setting).
    """
    applied = _mallopt(True)
    try:
        yield applied
    finally:
        if applied:
            _mallopt(False)


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` inside the block and given back after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _child(conn, threads: int, fn: Callable, args: tuple) -> None:
    die_with_parent()
    hold_interrupts_while_extensions_initialise()
    try:
        import torch

        torch.set_num_threads(threads)
        conn.send(("ok", fn(*args)))
    except BaseException as err:  # noqa: BLE001 - every failure goes back to the parent
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C and the parent's both reach us: once
        if isinstance(err, KeyboardInterrupt):
            conn.send(("interrupted",))
        elif isinstance(err, RunError):
            conn.send(("run-error", str(err)))
        else:
            conn.send(("error", f"{type(err).__name__}: {err}", traceback.format_exc()))
    finally:
        conn.close()


def collect(process, conn):
    """The message a finished child ``process`` sent through ``conn``, or None if it died before it could
    answer; the process is joined and the connection closed."""
    try:
        message = conn.recv() if conn.poll() else None
    except EOFError:  # died before it could answer
        message = None
    process.join()
    conn.close()
    return message


def side_by_side(fn: Callable, calls: Sequence[tuple], at_once: int, threads: int = 1) -> list:
    """``[fn(*args) for args in calls]``, with up to ``at_once`` calls running at a time, each in its own
    spawned process with ``threads`` torch threads; results in the order of ``calls``.

    The first failure stops the rest (each running child gets SIGINT, as Ctrl-C gives it, so it keeps what
    it finished) and is raised here: a ``RunError`` as itself, a bug as a ``RuntimeError`` carrying the
    child's traceback, an interrupted child as ``KeyboardInterrupt``. Ctrl-C here is passed on the same way.
    """
    import multiprocessing
    from multiprocessing.connection import wait

    ctx = multiprocessing.get_context("spawn")
    results: dict[int, object] = {}
    running: dict[int, tuple] = {}  # sentinel -> (index, process, connection)
    pending = list(enumerate(calls))
    try:
        while pending or running:
            while pending and len(running) < max(1, at_once):
                index, args = pending.pop(0)
                here, there = ctx.Pipe(duplex=False)
                process = ctx.Process(target=_child, args=(there, threads, fn, tuple(args)), daemon=False)
                process.start()
                there.close()
                running[process.sentinel] = (index, process, here)
            for sentinel in wait(list(running)):
                index, process, conn = running.pop(sentinel)
                message = collect(process, conn)
                if message is None:
                    raise RuntimeError(f"a child process died (exit code {process.exitcode}) running {fn.__name__}")
                if message[0] == "interrupted":
                    raise KeyboardInterrupt
                if message[0] == "run-error":
                    raise RunError(message[1])
                if message[0] == "error":
                    raise RuntimeError(f"{message[1]} in a child process:\n{message[2]}")
                results[index] = message[1]
    finally:
        _stop(running.values())
    return [results[i] for i in range(len(calls))]


def _stop(children, grace_s: float = 60.0) -> None:
    """Ctrl-C each child that still runs, give it ``grace_s`` to keep what it has, then terminate it."""
    children = list(children)
    for _, process, _ in children:
        if process.is_alive():
            os.kill(process.pid, signal.SIGINT)
    for _, process, conn in children:
        process.join(grace_s)
        if process.is_alive():
            process.terminate()
            process.join()
        conn.close()
