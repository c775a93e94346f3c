"""One SB3 ``VecEnv`` whose instances are split over worker processes that step side by side.

An image-based step renders the batch, then runs the backbone on it. In one process the
two run one after the other, and the renderer leaves cores idle. With the instances split
over two processes of one thread each, one process renders while the other runs its
backbone: on 2 cores the features environment gets close to the backbone alone
(``benchmarks/vision_env_throughput.py``, the 2-worker rows).

Each worker holds an ``IiwaVecEnv`` over its share of the instances, with its own renderer,
backbone and encoder (built in the worker by the picklable observer factory it is given), and one
torch and one lavapipe thread per core it is given. Shard ``k`` of a seed-``s`` environment
is seeded with ``SeedSequence([s, k])``, so a run is reproducible for a given number of
workers; its trajectories differ from a single-process environment's.

A worker's ``RunError`` stops the step as a one-line ``RunError`` naming the worker; any other exception in
a worker is a bug, raised here as a ``WorkerError`` carrying the worker's traceback; a worker that dies
stops the step with a one-line ``RunError`` naming it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Sequence

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.vec import BatchVecEnv


class WorkerError(RuntimeError):
    """A bug in an environment worker: the message holds the worker's exception and its traceback."""


def shard_sizes(num_envs: int, workers: int) -> list[int]:
    """Instances per worker: as even as possible, larger shards first."""
    base, extra = divmod(num_envs, workers)
    return [base + (k < extra) for k in range(workers)]


def shard_seed(seed: int | None, k: int) -> int | None:
    return None if seed is None else int(np.random.SeedSequence([seed, k]).generate_state(1)[0])


def _failure(err: BaseException) -> tuple:
    """What a worker sends back for ``err``: a RunError's line, or a bug's summary and formatted traceback."""
    if isinstance(err, KeyboardInterrupt):  # Ctrl-C reaches every process of the terminal: the parent has it too
        return ("interrupted", None)
    if isinstance(err, RunError):
        return ("run-error", str(err))
    return ("error", f"{type(err).__name__}: {err}", "".join(traceback.format_exception(err)))


def _worker(pipe, task: str, num_envs: int, obs_mode: str, seed: int | None, observer_factory, threads: int) -> None:
    os.environ["LP_NUM_THREADS"] = str(threads)  # before lavapipe starts: one rendering thread per core given
    try:
        import torch

        from vcrl.envs.vec import IiwaVecEnv

        torch.set_num_threads(threads)
        observer = None if observer_factory is None else observer_factory()
        env = IiwaVecEnv(task, num_envs, obs_mode, seed, observer)
        pipe.send(("ready", None))
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which raises it
        pipe.send(_failure(err))
        return
    while True:
        try:
            command, data = pipe.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if command == "step":
                env.step_async(data)
                pipe.send(("ok", env.step_wait()))
            elif command == "reset":
                pipe.send(("ok", env.reset()))
            elif command == "seed":
                pipe.send(("ok", env.seed(data)))
            elif command == "images":
                pipe.send(("ok", env.get_images()))
            elif command == "close":
                env.close()
                pipe.send(("ok", None))
                break
        except BaseException as err:  # noqa: BLE001 - reported to the parent, which raises it
            pipe.send(_failure(err))


class ShardedVecEnv(BatchVecEnv):
    """``num_envs`` instances of ``task`` over ``workers`` processes of ``threads`` threads each.

    ``observer_factory`` (picklable, called once in each worker; None for numeric and image
    observations) builds the observer that turns frames into image-based observations; their
    width comes from ``observation_space`` (validated by the caller in the parent process, so a
    bad encoder is an error before any worker starts).
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        obs_mode: str,
        seed: int | None,
        observer_factory,
        observation_space,
        workers: int,
        threads: int = 1,
    ):
        from vcrl.envs.vec import ACTION_SPACE

        if workers < 1 or workers > num_envs:
            raise RunError(f"{workers} environment workers for {num_envs} instances: use between 1 and {num_envs}")
        self.render_mode = None
        super().__init__(num_envs, observation_space, ACTION_SPACE)
        self.task_name, self.obs_mode = task, obs_mode
        self.sizes = shard_sizes(num_envs, workers)
        self.bounds = np.cumsum([0] + self.sizes)
        context = mp.get_context("spawn")  # SAPIEN and torch do not survive a fork
        self.pipes, self.processes = [], []
        for k, size in enumerate(self.sizes):
            parent, child = context.Pipe()
            process = context.Process(
                target=_worker,
                args=(child, task, size, obs_mode, shard_seed(seed, k), observer_factory, threads),
                daemon=True,
                name=f"vcrl-env-{k}",
            )
            process.start()
            child.close()
            self.pipes.append(parent)
            self.processes.append(process)
        self._closed = False
        try:
            self._gather("start")
        except BaseException:
            self.close()
            raise

    def _died(self, k: int, what: str) -> RunError:
        self.processes[k].join(timeout=5)
        return RunError(
            f"environment worker {k} died during {what} (exit code {self.processes[k].exitcode}); "
            "see its output above, or use --env-workers 1"
        )

    def _gather(self, what: str) -> list:
        """Every worker's answer to the command just sent: a RunError naming a worker whose own RunError
        stopped it or that died, a WorkerError with the traceback of a worker's bug."""
        results = []
        for k, pipe in enumerate(self.pipes):
            try:
                status, value, *worker_traceback = pipe.recv()
            except (EOFError, ConnectionResetError):
                raise self._died(k, what) from None
            if status == "interrupted":
                raise KeyboardInterrupt
            if status == "run-error":
                raise RunError(f"environment worker {k} failed during {what}: {value}")
            if status == "error":
                raise WorkerError(
                    f"environment worker {k} failed during {what}: {value}\n"
                    f"the worker's traceback:\n{worker_traceback[0]}"
                )
            results.append(value)
        return results

    def _send(self, k: int, command: str, data, what: str) -> None:
        try:
            self.pipes[k].send((command, data))
        except (BrokenPipeError, ConnectionResetError):
            raise self._died(k, what) from None

    def reset(self) -> np.ndarray:
        for k in range(len(self.pipes)):
            self._send(k, "reset", None, "reset")
        return np.concatenate(self._gather("reset"))

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        for k in range(len(self.pipes)):
            self._send(k, "step", actions[self.bounds[k] : self.bounds[k + 1]], "step")

    def step_wait(self):
        parts = self._gather("step")
        obs = np.concatenate([p[0] for p in parts])
        rewards = np.concatenate([p[1] for p in parts])
        dones = np.concatenate([p[2] for p in parts])
        infos = [info for p in parts for info in p[3]]
        return obs, rewards, dones, infos

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        for k in range(len(self.pipes)):
            self._send(k, "seed", shard_seed(seed, k), "seed")
        return [s for part in self._gather("seed") for s in part]

    def get_images(self) -> Sequence[np.ndarray]:
        for k in range(len(self.pipes)):
            self._send(k, "images", None, "render")
        return [image for part in self._gather("render") for image in part]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for pipe in self.pipes:
            try:
                pipe.send(("close", None))
                if pipe.poll(30):
                    pipe.recv()
            except (BrokenPipeError, EOFError, ConnectionResetError, OSError):
                pass
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
