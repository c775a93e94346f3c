"""Shared helpers: every test runs the real SAPIEN simulator (software Vulkan on the CPU)."""

from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest


def rerun_rows(path: str | Path) -> Counter:
    """Rows logged per entity path in a Rerun .rrd file, read back with Rerun's own reader."""
    from rerun.chunk import RrdReader

    rows = Counter()
    for chunk in RrdReader(str(path)).stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    return rows


def start_as_in_a_terminal(args: list[str]):
    """``args`` started with its output piped and Ctrl-C at the default, as in a terminal (a shell's background
    jobs, where the suite may run, inherit SIGINT ignored)."""
    import signal
    import subprocess

    return subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


TASKS = ["reaching", "pushing"]


@pytest.fixture(scope="session")
def encoded(tmp_path_factory):
    """A run with both tasks recorded (one batch-episode of 6 instances each: 4 for training, 2 for validation,
    so that an epoch is 3 batches) and all three SRL learners trained over reaching -> pushing for 3 epochs,
    streamed to RUN/encode.rrd. Shared by the encode and vision tests; tests must not change it (copy what they
    modify)."""
    from vcrl.encode import EncodeConfig, train_encoders
    from vcrl.record import RecordConfig, record
    from vcrl.rerun_io import RerunSink

    run = tmp_path_factory.mktemp("encoded-run")
    for task in TASKS:
        record(run, RecordConfig(task=task, points=1, num_envs=6, seed=1), progress=False)
    out = train_encoders(
        run,
        EncodeConfig(tasks=TASKS, seeds=1, epochs=3),
        progress=False,
        rerun=RerunSink("save", str(run / "encode.rrd")),
    )
    return run, out


class WideEnv(gym.Env):
    """A stand-in with 40-entry observations, only to build a snapshot of the wrong width."""

    observation_space = gym.spaces.Box(-1, 1, (40,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(40, np.float32), {}

    def step(self, action):
        return np.zeros(40, np.float32), 0.0, False, False, {}
