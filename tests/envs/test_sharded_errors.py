"""A worker's own error reaches the parent as one line naming the worker; a bug in a worker keeps its traceback."""

import functools
import operator

import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.envs.sharded import ShardedVecEnv, WorkerError
from vcrl.envs.vec import observation_space


@pytest.fixture
def numeric_env():
    env = ShardedVecEnv("reaching", 4, "numeric", 0, None, observation_space("numeric"), workers=2)
    env.reset()
    yield env
    env.close()
    assert not any(p.is_alive() for p in env.processes)


def test_a_run_error_in_a_worker_is_one_line_naming_the_worker(numeric_env):
    actions = np.zeros((4, 3))
    actions[0, 1] = np.nan  # instance 0 is worker 0's
    with pytest.raises(RunError) as caught:
        numeric_env.step(actions)
    message = str(caught.value)
    assert message.startswith("environment worker 0 failed during step: actions contain NaN or infinity")
    assert "\n" not in message and "Traceback" not in message


def test_a_bug_in_a_worker_while_stepping_carries_the_workers_traceback(numeric_env):
    with pytest.raises(WorkerError) as caught:
        numeric_env.step(np.full((4, 3), "left"))  # no number: numpy's ValueError inside the worker
    assert not isinstance(caught.value, RunError)  # the CLI shows it as a bug, with its traceback
    message = str(caught.value)
    assert message.startswith("environment worker 0 failed during step: ValueError: could not convert string")
    assert "Traceback (most recent call last)" in message
    assert "vcrl/envs/vec.py" in message and "in _check_actions" in message  # where in the worker it happened


def test_a_bug_in_a_worker_while_starting_carries_the_workers_traceback():
    broken_factory = functools.partial(operator.getitem, {}, "encoder")  # the observer's factory: KeyError
    with pytest.raises(WorkerError) as caught:
        ShardedVecEnv("reaching", 2, "numeric", 0, broken_factory, observation_space("numeric"), workers=2)
    message = str(caught.value)
    assert message.startswith("environment worker 0 failed during start: KeyError: 'encoder'")
    assert "Traceback (most recent call last)" in message and "vcrl/envs/sharded.py" in message
    assert "in _worker" in message
