"""Work side by side in spawned processes: results, errors, and `vcrl run`'s numeric agents trained that way."""

import os
import subprocess
import sys

import pytest
import torch

from vcrl.checkpoints import RunError
from vcrl.processes import side_by_side, torch_threads
from vcrl.run_dir import RunDir, snapshots


def threads_and_pid(value: int) -> tuple[int, int, int]:
    return value * value, torch.get_num_threads(), os.getpid()


def refuses(value: int) -> None:
    if value == 1:
        raise RunError(f"--value {value} is not allowed: pass 0")
    raise ValueError("math domain error")


def test_calls_run_in_their_own_processes_with_their_threads_and_come_back_in_order():
    results = side_by_side(threads_and_pid, [(3,), (4,), (5,)], at_once=2, threads=1)
    assert [r[0] for r in results] == [9, 16, 25]
    assert all(r[1] == 1 for r in results)
    assert os.getpid() not in {r[2] for r in results} and len({r[2] for r in results}) == 3


def test_a_childs_run_error_is_one_line_here_and_a_bug_keeps_its_traceback():
    with pytest.raises(RunError, match=r"^--value 1 is not allowed: pass 0$"):
        side_by_side(refuses, [(1,)], at_once=1)
    with pytest.raises(RuntimeError, match="ValueError: math domain error in a child process") as raised:
        side_by_side(refuses, [(2,)], at_once=1)
    assert "Traceback" in str(raised.value) and "refuses" in str(raised.value)


def test_torch_threads_are_given_back():
    before = torch.get_num_threads()
    with pytest.raises(KeyError), torch_threads(1):
        assert torch.get_num_threads() == 1
        raise KeyError("a failure inside the block")
    assert torch.get_num_threads() == before


@pytest.mark.skipif(torch.get_num_threads() < 2, reason="side by side needs two cores")
def test_numeric_agents_side_by_side_are_the_agents_trained_one_after_another(tmp_path):
    """`vcrl run` trains its numeric agents in one process per core: the same weights, and the caller's threads
    (which the later stages use) untouched; in turn, train_ppo gives them back too."""
    from dataclasses import replace

    from vcrl.ppo import NUMERIC_STAGE
    from vcrl.scales import SCALES
    from vcrl.stages import StageContext

    config = NUMERIC_STAGE.config(SCALES["smoke"], "cpu")
    assert config.side_by_side and len(config.agents) == 2
    before = torch.get_num_threads()
    NUMERIC_STAGE.run(RunDir(tmp_path / "side"), config, StageContext())
    assert torch.get_num_threads() == before
    NUMERIC_STAGE.run(RunDir(tmp_path / "turn"), replace(config, side_by_side=False), StageContext())
    assert torch.get_num_threads() == before
    for task in ("reaching", "pushing"):
        side, turn = (snapshots(RunDir(tmp_path / d).agent(task, "numeric", 0)) for d in ("side", "turn"))
        assert [s for s, _ in side] == [s for s, _ in turn] == [0, SCALES["smoke"].numeric_steps]
        a, b = (torch.load(s[-1][1].with_suffix(".pt"), weights_only=True) for s in (side, turn))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), task


# Page faults of the second of two 256 MB blocks malloc'd, written and freed, before, inside and after the block
FAULTS = """
import ctypes, resource
from vcrl.processes import freed_memory_kept
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
def second_faults(n=256 * 2**20):
    for _ in range(2):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        block = libc.malloc(n)
        libc.memset(block, 1, n)
        libc.free(block)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
counts = [second_faults()]
with freed_memory_kept() as applied:
    counts.append(second_faults())
counts.append(second_faults())
print(applied, *counts)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_kept_inside_the_block_and_returned_after_it():
    out = subprocess.run([sys.executable, "-c", FAULTS], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    applied, before, inside, after = out.stdout.split()
    pages = 256 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    assert applied == "True"
    assert int(before) >= pages and int(after) >= pages  # glibc's default: mapped afresh, every page faulted in
    assert int(inside) < pages // 100  # kept: the freed block's pages are reused


HELD_BLOCK = """
import os, signal, time
from vcrl.processes import interrupts_held
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, also where the suite runs under nohup
reached_the_end = False
try:
    with interrupts_held():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # a C extension's initialisation, which an interrupt here would break
        reached_the_end = True
except KeyboardInterrupt:
    print("interrupted after the block" if reached_the_end else "interrupted inside the block")
print("handler restored", signal.getsignal(signal.SIGINT) is signal.default_int_handler)
with interrupts_held():  # nothing pressed: nothing raised
    pass
signal.signal(signal.SIGINT, signal.SIG_IGN)
with interrupts_held():  # a process that ignores Ctrl-C keeps ignoring it
    os.kill(os.getpid(), signal.SIGINT)
print("still ignored", signal.getsignal(signal.SIGINT) is signal.SIG_IGN)
"""


def test_ctrl_c_inside_a_held_block_is_raised_when_it_ends_and_not_before():
    # in a process of its own: a signal sent to the test process would reach the threads of every library
    # the other tests started there
    done = subprocess.run([sys.executable, "-c", HELD_BLOCK], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["interrupted after the block", "handler restored True", "still ignored True"]


EXTENSION_IMPORT = """
import abc, os, signal, sys
from vcrl.processes import hold_interrupts_while_extensions_initialise
assert "lxml.etree" not in sys.modules
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal
hold_interrupts_while_extensions_initialise()
hold_interrupts_while_extensions_initialise()  # a second call changes nothing
register = abc.ABCMeta.register
def pressed_while_registering(cls, subclass):  # Ctrl-C while lxml's initialisation calls back into Python
    abc.ABCMeta.register = register
    os.kill(os.getpid(), signal.SIGINT)
    return register(cls, subclass)
abc.ABCMeta.register = pressed_while_registering
try:
    from lxml import etree
    print("went on", abc.ABCMeta.register is register)
except KeyboardInterrupt:
    print("interrupted")
"""


def test_ctrl_c_while_an_extension_initialises_is_raised_when_its_import_ends():
    # SAPIEN's URDF loader imports lxml the first time a robot is built; lxml's initialisation registers its
    # classes with collections.abc and drops the KeyboardInterrupt raised there (without the hold the import
    # goes on and this prints "went on True")
    done = subprocess.run([sys.executable, "-c", EXTENSION_IMPORT], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["interrupted"]
