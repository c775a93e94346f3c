"""What every score of one evaluation shares: the on-disk cache of scores, keyed by the scored file's content (a run
moved or copied is not scored again), the observers loaded once, and the worker processes that score numeric
snapshots side by side (the scores are the same whatever their number)."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from vcrl.checkpoints import write_json
from vcrl.scoring.episodes import evaluate_policy, evaluate_sequence_model, evaluate_snapshot, random_actor

if TYPE_CHECKING:
    from vcrl.scoring import EvalConfig

POOL_MIN_EPISODES = 300  # by default numeric scores go to worker processes from this many episodes in all


def digest(path: Path) -> str:
    """What identifies a scored file's content in the cache: 32 hex digits of its BLAKE2b hash."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, lambda: hashlib.blake2b(digest_size=16)).hexdigest()


def current_keys(cache: dict, run: Path) -> dict:
    """``cache`` with the keys of an older vcrl made current: begun inside the run (they began with its absolute
    path) and naming a file's content hash instead of its time (an entry whose file has changed since, by size or
    time, is dropped: no file can match it any more)."""
    prefix, current = f"{run.resolve().as_posix()}/", {}
    for key, value in cache.items():
        key = key.removeprefix(prefix)
        parts = key.split("|")
        if len(parts) > 2 and parts[1].isdigit() and parts[2].isdigit() and len(parts[2]) < 32:  # size and time
            path = run / parts[0]
            stat = path.stat() if path.is_file() else None
            if stat is None or (stat.st_size, stat.st_mtime_ns) != (int(parts[1]), int(parts[2])):
                continue
            key = "|".join([parts[0], parts[1], digest(path), *parts[3:]])
        current[key] = value
    return current


@dataclass
class Scorer:
    """What every score of one evaluation shares: its settings, the on-disk cache of scores (keyed by the scored
    file's path in the run, its size and content hash, the episode count and the seed: a run moved or copied,
    its files' times kept or not, is not scored again) and the loaded observers."""

    run: Path
    config: EvalConfig
    cache: dict
    cache_path: Path
    workers: int | None = 1  # processes scoring numeric snapshots side by side (``prefetch``; None: as it pays)
    observers: dict = field(default_factory=dict)  # a backbone and encoder per observation source, not per snapshot
    digests: dict = field(default_factory=dict)  # each file's content hash, by its path, size and time

    def episodes_for(self, cfg: dict) -> int:
        vision = self.config.vision_episodes
        return self.config.episodes if cfg["obs"] == "numeric" or vision is None else vision

    def key(self, path: Path, cfg: dict, *key_parts) -> str:
        n, stat, where, root = self.episodes_for(cfg), path.stat(), path.resolve(), self.run.resolve()
        seen = (where, stat.st_size, stat.st_mtime_ns)
        if seen not in self.digests:
            self.digests[seen] = digest(where)
        if where.is_relative_to(root):
            where = where.relative_to(root).as_posix()
        return "|".join(map(str, [where, stat.st_size, self.digests[seen], *key_parts, n, self.config.seed]))

    def cached(self, path: Path, cfg: dict, score, *key_parts) -> dict:
        """``score(episodes)`` of what ``path`` holds (``key_parts`` tell apart several scores of one file), from
        the cache when it was scored before with these settings."""
        key = self.key(path, cfg, *key_parts)
        if key not in self.cache:
            self.cache[key] = asdict(score(self.episodes_for(cfg)))
            write_json(self.cache_path, self.cache)  # an interrupted evaluation keeps what it scored
        return self.cache[key]

    def prefetch(
        self, jobs: list[tuple[dict, Path, list[int] | None]], desc: str, progress: bool, floors: list[str] = ()
    ) -> None:
        """Score into the cache, in ``workers`` processes side by side, what it lacks of ``jobs``: (an agent's
        config, its snapshot, None for a single-task agent or the positions of a sequence agent), and the random
        agent's floor on each task of ``floors``. Numeric agents only: their evaluation is PhysX's stepping, one
        core each, so two cores score two snapshots in the time of one. Each score is computed as in this process
        (a fresh world, one torch thread), so it is the same; what is left (image-based agents, fewer jobs than
        two) is scored where it is asked for."""
        todo = []
        for cfg, path, positions in jobs:
            if cfg["obs"] != "numeric":
                continue
            wanted = [None] if positions is None else positions
            keys = [self.key(path, cfg) if p is None else self.key(path, cfg, "position", p) for p in wanted]
            missing = [(k, p) for k, p in zip(keys, wanted) if k not in self.cache]
            if missing:
                todo.append(
                    (cfg, path, [k for k, _ in missing], None if positions is None else [p for _, p in missing])
                )
        for task in floors:
            key = floor_key(task, self.config.episodes, self.config.seed)
            if key not in self.cache:
                todo.append(({"task": task, "obs": "numeric"}, None, [key], None))
        workers = self.workers
        if workers is None:  # a pool pays where its start (~3 s) is small beside the scoring it shares
            enough = sum(len(keys) for _, _, keys, _ in todo) * self.config.episodes >= POOL_MIN_EPISODES
            from vcrl.parallel import cpu_cores

            workers = cpu_cores() if enough else 1
        if workers < 2 or len(todo) < 2:
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from tqdm import tqdm

        context = multiprocessing.get_context("spawn")  # SAPIEN and torch do not survive a fork
        pool = ProcessPoolExecutor(min(workers, len(todo)), mp_context=context, initializer=_worker_start)
        try:
            futures = {
                pool.submit(
                    _score_numeric,
                    str(self.run),
                    cfg,
                    path and str(path),
                    positions,
                    self.config.episodes,
                    self.config.seed,
                ): keys
                for cfg, path, keys, positions in todo
            }
            done = as_completed(futures)
            for future in tqdm(done, total=len(futures), desc=f"{desc} ({workers} workers)", disable=not progress):
                self.cache.update(zip(futures[future], future.result()))
                write_json(self.cache_path, self.cache)  # an interrupted evaluation keeps what it scored
        finally:  # on an error or Ctrl-C the workers finish the snapshot at hand and stop
            pool.shutdown(wait=True, cancel_futures=True)

    def snapshot(self, cfg: dict, path: Path) -> dict:
        """The score of one snapshot of an agent with manifest config ``cfg``."""
        return self.cached(
            path, cfg, lambda n: evaluate_snapshot(self.run, cfg, path, n, self.config.seed, self.observers)
        )


def _worker_start() -> None:
    """A scoring worker: one torch thread (as numeric agents are scored here); Ctrl-C is its parent's to handle."""
    import signal

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)


def floor_key(task: str, episodes: int, seed: int) -> str:
    return f"random|{task}|{episodes}|{seed}"


def floor(task: str, episodes: int, seed: int) -> dict:
    """The random agent's score on ``task``: the floor every agent of the task is set against."""
    return asdict(evaluate_policy(task, "numeric", random_actor(seed), episodes, seed))


def _score_numeric(
    run: str, cfg: dict, path: str | None, positions: list[int] | None, episodes: int, seed: int
) -> list:
    """A worker's scores of one numeric snapshot: the single-task agent's, or the sequence agent's on ``positions``
    (one load for all of them), each as a ``Result`` dict; without a snapshot, the random agent's on the task."""
    if path is None:
        return [floor(cfg["task"], episodes, seed)]
    if positions is None:
        return [asdict(evaluate_snapshot(run, cfg, path, episodes, seed))]
    from vcrl.agents import load_sequence_snapshot

    model, protection = load_sequence_snapshot(Path(path), cfg["method"], len(cfg["tasks"]))
    return [
        asdict(evaluate_sequence_model(run, cfg, model, protection, p, path, episodes, seed, {})) for p in positions
    ]
