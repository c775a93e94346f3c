"""The run directory: every path of its layout, the one rule for starting, continuing or replacing a part
of it, and the one-writer hold on each part.

A run directory is the one contract between vcrl's stages. Every stage reads its inputs and writes its
outputs through a ``RunDir``; nothing else builds a path inside a run. Its layout::

    RUN/
      pipeline.json | sweep.json      what `vcrl run` / `vcrl sweep` ran: its numbers and every stage's or job's status
      ppo/TASK-OBS-seedS/             one PPO agent: manifest.json, snapshots/step_*.zip (and .pt), logs/
      sequence/METHOD-OBS-seedS/      one PPO agent through a task sequence (vcrl ppo --sequence): the same, and
                                      beside each snapshot its method's state (step_*.method.pt)
      data/TASK/                      one task's SRL dataset (vcrl.dataset)
      encode/LEARNER-seedS/task-K-TASK.ckpt   an SRL learner after the K-th task (its probe rows beside it);
                                      encode/manifest.json, probe_errors.csv, forgetting.png
      hyperfit/OBS[-noreg]-seedS/     one agent hypernetwork fit: hypernet.ckpt, after_task/K.pt, losses.csv;
                                      agents/TASK/ its regenerated agents
      eval/ppo/ppo_eval.json          every agent's scores (vcrl eval); eval/comparison.* and ratios_*.csv beside it
      sweep/jobs/, sweep/logs/        a sweep's job markers and logs
      report.md, report.html, run.rrd the report and the Rerun recording

**Claiming a part** (``claim``): a part is a directory with a manifest that one command makes. The same
rule decides, for every stage, whether that command may start it, continue it or must replace it, with
one-line errors that say what to pass instead.

**One writer** (``hold``): a part is written by one vcrl process at a time. Whoever claims a part holds
it (a lock file beside it, ``.NAME.lock``, that names the process; deleted when it lets go) until its work
ends; a second command that would write the same part, with or without ``--force``, from another terminal
or a sweep, is refused in one line naming the process that holds it. The hold is an advisory ``flock``:
the kernel lets it go when its process ends, so a part left by a killed process is taken over without a
word.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from vcrl.checkpoints import RunError, read_manifest_if_any

DEFAULT_RUNS_DIR = Path("runs")
MANIFEST = "manifest.json"
SNAPSHOT_DIR = "snapshots"
PIPELINE_MANIFEST = "pipeline.json"
SWEEP_MANIFEST = "sweep.json"
RECORDING = "run.rrd"
PPO_EVAL = "ppo_eval.json"
CL_METRICS = "cl_metrics.json"  # RUN/eval/: every continual-learning matrix and its metrics (vcrl.cl_metrics)
PROBE_ERRORS = "probe_errors.csv"
REPORT_MD, REPORT_HTML = "report.md", "report.html"
HYPERNET_CHECKPOINT = "hypernet.ckpt"
AFTER_TASK = "after_task"  # RUN/hyperfit/FIT/after_task/K.pt: the weights it generated right after task K
LOSSES = "losses.csv"


class RunDir:
    """One run directory: every path of its layout, and claiming and holding its parts."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def __fspath__(self) -> str:
        return str(self.path)

    # --- the run as a whole ----------------------------------------------------------------------
    @property
    def pipeline_manifest(self) -> Path:
        return self.path / PIPELINE_MANIFEST

    @property
    def sweep_manifest(self) -> Path:
        return self.path / SWEEP_MANIFEST

    def task_sequence(self) -> list[str]:
        """The tasks ``vcrl run`` or ``vcrl sweep`` was given, in the order given ([] for a run made stage by stage):
        the order its evaluation, report and recording list them in."""
        for name in (PIPELINE_MANIFEST, SWEEP_MANIFEST):
            try:
                manifest = read_manifest_if_any(self.path, name)
            except RunError:  # only an order: the command that reads the manifest for its numbers says it is corrupt
                return []
            if manifest is not None:
                return list(dict.fromkeys(manifest.get("config", {}).get("tasks") or []))
        return []

    @property
    def recording(self) -> Path:
        return self.path / RECORDING

    @property
    def report_md(self) -> Path:
        return self.path / REPORT_MD

    @property
    def report_html(self) -> Path:
        return self.path / REPORT_HTML

    @property
    def sweep_jobs(self) -> Path:
        """A sweep's job markers: RUN/sweep/jobs/JOB.json."""
        return self.path / "sweep" / "jobs"

    @property
    def sweep_logs(self) -> Path:
        """A sweep's job logs: RUN/sweep/logs/JOB.log."""
        return self.path / "sweep" / "logs"

    # --- PPO agents ------------------------------------------------------------------------------
    def agent(self, task: str, obs: str, seed: int) -> Path:
        """One PPO agent: RUN/ppo/TASK-OBS-seedS."""
        return self.path / "ppo" / f"{task}-{obs}-seed{seed}"

    def agents(self) -> list[Path]:
        """Every PPO agent directory (those with a manifest), sorted."""
        return sorted(p.parent for p in (self.path / "ppo").glob(f"*/{MANIFEST}"))

    def sequence_agent(self, method: str, obs: str, seed: int) -> Path:
        """One agent trained through a task sequence by a continual-learning method: RUN/sequence/METHOD-OBS-seedS."""
        return self.path / "sequence" / f"{method}-{obs}-seed{seed}"

    def sequence_agents(self) -> list[Path]:
        """Every sequence agent directory (those with a manifest), sorted."""
        return sorted(p.parent for p in (self.path / "sequence").glob(f"*/{MANIFEST}"))

    def final_snapshot(self, task: str, obs: str, seed: int) -> Path:
        """The last snapshot of one agent; RunError naming the agent when it has none."""
        taken = snapshots(self.agent(task, obs, seed))
        if not taken:
            raise RunError(
                f"{self.agent(task, obs, seed)} has no snapshot: train it with "
                f"`vcrl ppo --task {task} --obs {obs} --seed {seed} --run {self.path}`"
            )
        return taken[-1][1]

    # --- SRL datasets and learners ---------------------------------------------------------------
    def data(self, task: str) -> Path:
        """One task's recorded SRL dataset: RUN/data/TASK."""
        return self.path / "data" / task

    @property
    def encode(self) -> Path:
        """The SRL learners and their probe curves: RUN/encode."""
        return self.path / "encode"

    @property
    def probe_errors(self) -> Path:
        """Every probe evaluation of every SRL learner: RUN/encode/probe_errors.csv."""
        return self.encode / PROBE_ERRORS

    def learner(self, learner: str, seed: int) -> Path:
        """One SRL learner's per-task checkpoints: RUN/encode/LEARNER-seedS."""
        return self.encode / f"{learner}-seed{seed}"

    def refit_errors(self, learner: str, seed: int) -> Path:
        """The learner's final encoder read by probes fitted anew, one per position:
        RUN/encode/LEARNER-seedS/refit_errors.json."""
        return self.learner(learner, seed) / "refit_errors.json"

    def encoder_checkpoint(self, learner: str, seed: int, k: int, task: str) -> Path:
        """The SRL learner ``learner``'s checkpoint after task ``k`` (``task``) of its sequence:
        RUN/encode/LEARNER-seedS/task-K-TASK.ckpt (its probe rows beside it, ``.probe.json``)."""
        return self.learner(learner, seed) / f"task-{k}-{task}.ckpt"

    def encoder_checkpoints(self, learner: str, seed: int) -> list[Path]:
        """Every finished per-task checkpoint of one SRL learner, in the order of its task sequence."""
        found = self.learner(learner, seed).glob("task-*-*.ckpt")
        return sorted(found, key=lambda p: int(p.name.split("-")[1]))

    # --- agent hypernetworks ---------------------------------------------------------------------
    def hyperfit(self, obs: str, seed: int, regulariser: bool = True, learner: str = "hypernetwork") -> Path:
        """One hypernetwork fit: RUN/hyperfit/OBS-seedS (OBS-noreg-seedS without the regulariser); a distilled
        student (vcrl.distill): RUN/hyperfit/OBS-LEARNER-seedS."""
        if learner != "hypernetwork":
            return self.path / "hyperfit" / f"{obs}-{learner}-seed{seed}"
        return self.path / "hyperfit" / f"{obs}-{'' if regulariser else 'noreg-'}seed{seed}"

    def hyperfits(self) -> list[Path]:
        """Every hypernetwork fit (those with a manifest), sorted."""
        return sorted(p.parent for p in (self.path / "hyperfit").glob(f"*/{MANIFEST}"))

    def regenerated_agent(self, fit: Path, label: str) -> Path:
        """One agent a fit regenerated, for the task at one position (its label): RUN/hyperfit/FIT/agents/LABEL."""
        return Path(fit) / "agents" / label

    def regenerated_agents(self) -> list[Path]:
        """Every agent regenerated by a hypernetwork fit (RUN/hyperfit/*/agents/TASK with a manifest), sorted."""
        return sorted(p.parent for p in (self.path / "hyperfit").glob(f"*/agents/*/{MANIFEST}"))

    # --- the evaluation --------------------------------------------------------------------------
    @property
    def eval(self) -> Path:
        """The evaluation's comparison tables and figures: RUN/eval."""
        return self.path / "eval"

    @property
    def ppo_eval_dir(self) -> Path:
        """Every agent snapshot's scores, the learning curves and the final table: RUN/eval/ppo."""
        return self.eval / "ppo"

    @property
    def ppo_eval(self) -> Path:
        """The evaluation that hyperfit, the recording and the report read: RUN/eval/ppo/ppo_eval.json."""
        return self.ppo_eval_dir / PPO_EVAL

    @property
    def cl_metrics(self) -> Path:
        """Every continual-learning matrix of the run and its metrics: RUN/eval/cl_metrics.json."""
        return self.eval / CL_METRICS

    # --- claiming and holding parts --------------------------------------------------------------
    def claim(
        self,
        part: Path,
        holds: str,
        problem_of: Callable[[dict], str | None] = lambda manifest: None,
        resume: bool | None = None,
        force: bool = False,
        manifest: str | Callable[[Path], dict | None] = MANIFEST,
        made_by: str = "vcrl",
        redo: str = "--force to delete it and start over",
    ) -> dict | None:
        """The manifest of ``part`` where the caller continues it; None where it starts anew (``part`` is then
        missing or emptied). The caller must hold ``part`` (``hold``).

        ``resume``: True, continue the part (nothing there is refused); False, start it (one that is there is
        refused); None, either: continue one that is there, start one that is not. ``problem_of(manifest)``
        says why a part that is there may not be continued (None where it may). ``force`` deletes a part that
        is there, of any kind, and starts anew. ``holds`` names what a part holds ("agent", "dataset", ...),
        ``made_by`` the command that makes it and ``redo`` how to replace one, for the errors; ``manifest``: the
        manifest's name, or a function of ``part`` that reads what stands for one (a part without a manifest
        file)."""
        found = manifest(part) if callable(manifest) else read_manifest_if_any(part, manifest)
        if found is None and _has_files(part):
            if not force:
                raise RunError(
                    f"{part} is not empty and was not made by `{made_by}`: use another directory, or --force to "
                    "delete it"
                )
        elif found is None:
            if resume:
                raise RunError(f"nothing to resume: {part} holds no {holds} (drop --resume to start one)")
            return None
        elif not force:
            if resume is False:
                raise RunError(
                    f"{part} already holds {_a(holds)}: pass --resume to continue it or --force to start over"
                )
            problem = problem_of(found)
            if problem is None:
                return found
            raise RunError(f"{part} {problem}: use another directory, or {redo}")
        self.clear(part)
        return None

    def clear(self, part: Path) -> None:
        """Delete ``part`` (a directory or a file), unless another process holds a part inside it."""
        part = Path(part)
        if part.is_dir():
            for lock in part.rglob(".*.lock"):
                holder = _held_by_other(lock)
                if holder is not None:
                    raise RunError(f"{lock.parent / lock.name[1:-5]} is being written by {holder}: {_WAIT}")
            shutil.rmtree(part)
        elif part.exists():
            part.unlink()

    @contextlib.contextmanager
    def hold(self, part: Path) -> Iterator[None]:
        """Hold ``part`` for this process while the block runs; RunError naming the process that holds it
        where another one does. A hold a process already has is taken again without waiting; under DDP only
        global rank 0 holds (the other ranks are the same command)."""
        from vcrl.parallel import is_rank_zero

        if not is_rank_zero():
            yield
            return
        lock = _lock_path(Path(part))
        made = _missing_ancestors(lock.parent)
        lock.parent.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(lock)
        if key in _HELD:
            _HELD[key][1] += 1
            try:
                yield
            finally:
                _HELD[key][1] -= 1
            return
        fd = _acquire(lock, part)
        _HELD[key] = [fd, 1]
        try:
            yield
        finally:
            del _HELD[key]
            with contextlib.suppress(FileNotFoundError):
                os.unlink(lock)  # while still held: a waiter that opened it sees it gone and opens the next one
            os.close(fd)
            for directory in made:  # the folders made only for the lock, where nothing else came
                with contextlib.suppress(OSError):
                    directory.rmdir()


def _acquire(lock: Path, part: Path) -> int:
    """A descriptor of ``lock`` holding its flock; RunError naming the holder where another process has it."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe(os.pread(fd, 4096, 0))
            os.close(fd)
            raise RunError(f"{part} is being written by {holder}: {_WAIT}") from None
        try:
            current = os.stat(lock).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:  # not a file its last holder deleted as it let go
            os.ftruncate(fd, 0)
            os.pwrite(fd, _me().encode(), 0)
            return fd
        os.close(fd)


def _missing_ancestors(directory: Path) -> list[Path]:
    """``directory`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    while not directory.exists() and directory != directory.parent:
        missing.append(directory)
        directory = directory.parent
    return missing


_WAIT = "wait for it to end, or stop it and run this again"
_HELD: dict[str, list] = {}  # lock file -> [its descriptor, how many holds of this process are on it]


def _a(noun: str) -> str:
    return f"{'an' if noun[:1] in 'aeiou' else 'a'} {noun}"


def _has_files(directory: Path) -> bool:
    """Whether ``directory`` holds anything but the locks of its own parts."""
    return directory.is_dir() and any(not p.name.endswith(".lock") for p in directory.iterdir())


def _lock_path(part: Path) -> Path:
    """The lock file of ``part``: beside it, so that deleting the part (--force) keeps its lock."""
    return part.parent / f".{part.name}.lock"


def _me() -> str:
    command = " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv)) or "python"
    return f"process {os.getpid()} on {socket.gethostname()} (`{command}`, since {time.strftime('%Y-%m-%d %H:%M:%S')})"


def _describe(text: bytes) -> str:
    return text.decode(errors="replace").strip() or "another process"


def _held_by_other(lock: Path) -> str | None:
    """Who holds ``lock`` where another process does; None where it is free or this process holds it."""
    if os.path.realpath(lock) in _HELD:
        return None
    try:
        fd = os.open(lock, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _describe(os.pread(fd, 4096, 0))
    finally:
        os.close(fd)
    return None


def snapshot_path(directory: str | os.PathLike, step: int) -> Path:
    """The SB3 zip of an agent's snapshot taken after ``step`` environment steps."""
    return Path(directory) / SNAPSHOT_DIR / f"step_{step:09d}.zip"


def snapshots(directory: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, SB3 zip path) of every snapshot of an agent, by step."""
    found = []
    for path in (Path(directory) / SNAPSHOT_DIR).glob("step_*.zip"):
        try:
            found.append((int(path.stem.split("_")[1]), path))
        except (IndexError, ValueError):
            continue
    return sorted(found)
