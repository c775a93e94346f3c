"""Work side by side in spawned processes: results, errors, and `vcrl run`'s numeric agents trained that way."""

import os

import pytest
import torch

from vcrl.checkpoints import RunError, agent_dir, snapshots
from vcrl.processes import side_by_side, torch_threads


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
    from vcrl import pipeline

    scale = pipeline.SCALES["smoke"]
    before = torch.get_num_threads()
    pipeline.stage_ppo_numeric(tmp_path / "side", scale, pipeline.StageContext())
    assert torch.get_num_threads() == before
    pipeline._ppo_agents(tmp_path / "turn", scale, ["numeric"], "cpu", False, scale.seeds)
    assert torch.get_num_threads() == before
    for task in ("reaching", "pushing"):
        side, turn = (snapshots(agent_dir(tmp_path / d, task, "numeric", 0)) for d in ("side", "turn"))
        assert [s for s, _ in side] == [s for s, _ in turn] == [0, scale.numeric_steps]
        a, b = (torch.load(s[-1][1].with_suffix(".pt"), weights_only=True) for s in (side, turn))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), task
