"""The run directory: where each artifact lives and how it is written (atomically).

Every file vcrl writes goes through ``atomic_path``: it is written under a temporary name
beside its destination and renamed into place only once complete, so an interrupted run
never leaves a half-written file under the real name.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

DEFAULT_RUNS_DIR = Path("runs")
# minutes of training between the checkpoints an interrupted SRL task resumes from (`vcrl encode
# --checkpoint-minutes`): CSRL's holds ~1.5 GB, and one every epoch took half of the demo's encode stage
# (31 s of 60 s of fitting, cProfile on 2 AMD EPYC cores, 2026-12)
CHECKPOINT_MINUTES = 5.0


def cache_root() -> Path:
    """Where vcrl keeps what it derives once per machine (the trimmed shaders, converted backbones):
    ``$XDG_CACHE_HOME/vcrl`` or ``~/.cache/vcrl``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "vcrl"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def clear_partials(directory: str | os.PathLike) -> list[Path]:
    """Remove the temporary files ``atomic_path`` left in ``directory`` for writers that are gone (a killed
    process never reaches its cleanup); a live process's file stays. Returns what was removed."""
    removed = []
    for tmp in Path(directory).glob(".*.partial-*"):
        pid = tmp.name.rpartition(".partial-")[2].split(".")[0]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
            removed.append(tmp)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def write_json(path: str | os.PathLike, data: dict | list) -> Path:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return Path(path)


def write_csv(path: str | os.PathLike, rows: list[dict]) -> Path:
    """Write ``rows`` (dicts with the keys of the first) as CSV with a header, atomically."""
    import csv

    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return Path(path)


def save_weights(trainer, path: str | os.PathLike) -> Path:
    """The trainer's module as a weights-only Lightning checkpoint at ``path``, atomically (no
    optimizer state: each task starts a fresh one). Under DDP every rank must call it (it is a
    collective); global rank 0 alone writes the file, so only it renames one into place."""
    if not trainer.is_global_zero:
        trainer.save_checkpoint(path, weights_only=True)  # takes part, writes nothing on this rank
        return Path(path)
    with atomic_path(path) as tmp:
        trainer.save_checkpoint(tmp, weights_only=True)
    return Path(path)


class RunError(ValueError):
    """A user error that vcrl names in one line: an option, a file, a run directory, manifest or snapshot
    that cannot be used as asked (the CLI prints it; any other exception is a bug and keeps its traceback)."""


# --- the run directory's layout: every name and path a stage reads or writes ----------------------------------
# RUN/
#   pipeline.json | sweep.json      what `vcrl run` / `vcrl sweep` ran: its numbers and every stage's or job's status
#   ppo/TASK-OBS-seedS/             one PPO agent: manifest.json, snapshots/step_*.zip
#   data/TASK/                      one task's SRL dataset (vcrl.dataset)
#   encode/MODE-seedS/task-K-TASK.ckpt   an SRL learner after the K-th task; encode/probe_errors.csv, forgetting.png
#   hyperfit/OBS[-noreg]-seedS/     one agent hypernetwork fit; agents/TASK/ its regenerated agents
#   eval/ppo/ppo_eval.json          every agent's scores (vcrl eval); eval/comparison.* and ratios_*.csv beside it
#   report.md, report.html, run.rrd the report and the Rerun recording
MANIFEST = "manifest.json"
SNAPSHOT_DIR = "snapshots"
PIPELINE_MANIFEST = "pipeline.json"
SWEEP_MANIFEST = "sweep.json"
STAGES = (
    "ppo-numeric",
    "record",
    "encode",
    "ppo-vision",
    "hyperfit",
    "eval",
    "rerun",
    "report",
)  # vcrl run's, in order
RECORDING = "run.rrd"
PPO_EVAL = "ppo_eval.json"
CL_METRICS = "cl_metrics.json"  # RUN/eval/: every continual-learning matrix and its metrics (vcrl.cl_metrics)
PROBE_ERRORS = "probe_errors.csv"
REPORT_MD, REPORT_HTML = "report.md", "report.html"


def data_dir(run: str | os.PathLike, task: str) -> Path:
    """One task's recorded SRL dataset: RUN/data/TASK."""
    return Path(run) / "data" / task


def encode_dir(run: str | os.PathLike) -> Path:
    """The SRL learners and their probe curves: RUN/encode."""
    return Path(run) / "encode"


def probe_errors_path(run: str | os.PathLike) -> Path:
    """Every probe evaluation of every SRL learner: RUN/encode/probe_errors.csv."""
    return encode_dir(run) / PROBE_ERRORS


def eval_dir(run: str | os.PathLike) -> Path:
    """The evaluation's comparison tables and figures: RUN/eval."""
    return Path(run) / "eval"


def ppo_eval_dir(run: str | os.PathLike) -> Path:
    """Every agent snapshot's scores, the learning curves and the final table: RUN/eval/ppo."""
    return eval_dir(run) / "ppo"


def ppo_eval_path(run: str | os.PathLike) -> Path:
    """The evaluation report that hyperfit, the recording and the report read: RUN/eval/ppo/ppo_eval.json."""
    return ppo_eval_dir(run) / PPO_EVAL


def package_versions() -> dict[str, str]:
    """Versions of the packages that decide a run's numbers, for manifests."""
    from importlib import metadata

    names = ["vcrl", "torch", "stable-baselines3", "sapien", "gymnasium", "lightning", "rerun-sdk", "numpy"]
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def read_manifest(directory: str | os.PathLike, name: str = MANIFEST) -> dict:
    """The manifest (``name``) of a stage or run directory; RunError if missing or unreadable."""
    path = Path(directory) / name
    if not path.is_file():
        raise RunError(f"{directory} is not a vcrl stage directory (no {name})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunError(
            f"{path} is corrupt ({err.msg} at line {err.lineno}); delete that directory or rerun with --force"
        ) from err


def read_manifest_if_any(directory: str | os.PathLike, name: str = MANIFEST) -> dict | None:
    """The manifest (``name``) of a directory, or None where there is none yet; RunError if unreadable."""
    return read_manifest(directory, name) if (Path(directory) / name).is_file() else None


def claim_directory(
    directory: str | os.PathLike, name: str, problem_of, made_by: str, elsewhere: str, force: bool
) -> dict | None:
    """The manifest ``name`` of ``directory`` where it may be continued; None for a new directory.

    ``problem_of(manifest)`` says why it may not (None where it may); a non-empty directory without
    that manifest was not made by the command ``made_by``. Either is refused unless ``force``, which
    deletes the directory (``elsewhere`` names what to use instead in the message)."""
    directory = Path(directory)
    manifest = read_manifest_if_any(directory, name)
    if manifest is not None:
        problem = problem_of(manifest)
        if problem is None:
            return manifest
        if not force:
            raise RunError(f"{directory} {problem}: use another {elsewhere}, or --force to delete it and start over")
    elif directory.is_dir() and any(directory.iterdir()):
        if not force:
            raise RunError(
                f"{directory} is not empty and was not made by `{made_by}`: use another {elsewhere}, "
                "or --force to delete it"
            )
    else:
        return None
    shutil.rmtree(directory)
    return None


def jsonable(value):
    """``value`` as it reads back from JSON (tuples become lists): for comparing with a stored manifest."""
    return json.loads(json.dumps(value))


def load_module(module_class, path: str | os.PathLike, kind: str, train_with: str, unreadable_hint: str = ""):
    """``module_class.load_from_checkpoint(path)`` on the CPU, in eval mode; a RunError naming the
    file if it is missing (``train_with`` says which command makes it) or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"{kind} checkpoint {path} does not exist: {train_with}")
    try:
        # weights only: a checkpoint that carries a pickled object is refused, never run
        module = module_class.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    except Exception as err:  # Lightning and torch raise many kinds for a foreign or truncated file
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise RunError(
            f"{path} is not a readable {kind} checkpoint ({type(err).__name__}: {first_line}){unreadable_hint}"
        ) from None
    return module.eval()


def agent_dir(run: str | os.PathLike, task: str, obs: str, seed: int) -> Path:
    """Where one PPO agent of a run lives: RUN/ppo/TASK-OBS-seedS."""
    return Path(run) / "ppo" / f"{task}-{obs}-seed{seed}"


def agent_dirs(run: str | os.PathLike) -> list[Path]:
    """Every PPO agent directory of a run (those with a manifest), sorted."""
    return sorted(p.parent for p in (Path(run) / "ppo").glob(f"*/{MANIFEST}"))


def hyperfit_dir(run: str | os.PathLike, obs: str, seed: int, regulariser: bool = True) -> Path:
    """Where one hypernetwork fit of a run lives: RUN/hyperfit/OBS-seedS (OBS-noreg-seedS without the regulariser)."""
    return Path(run) / "hyperfit" / f"{obs}-{'' if regulariser else 'noreg-'}seed{seed}"


def regenerated_agent_dirs(run: str | os.PathLike) -> list[Path]:
    """Every agent regenerated by a hypernetwork fit (RUN/hyperfit/*/agents/TASK with a manifest), sorted."""
    return sorted(p.parent for p in (Path(run) / "hyperfit").glob(f"*/agents/*/{MANIFEST}"))


def encoder_checkpoint_path(run: str | os.PathLike, mode: str, seed: int, k: int, task: str) -> Path:
    """The SRL learner ``mode``'s checkpoint after task ``k`` (``task``) of its sequence:
    RUN/encode/MODE-seedS/task-K-TASK.ckpt (its probe rows beside it, ``.probe.json``)."""
    return encode_dir(run) / f"{mode}-seed{seed}" / f"task-{k}-{task}.ckpt"


def encoder_checkpoints(run: str | os.PathLike, mode: str, seed: int) -> list[Path]:
    """Every finished per-task checkpoint of one SRL learner, in the order of its task sequence."""
    directory = encode_dir(run) / f"{mode}-seed{seed}"
    return sorted(directory.glob("task-*-*.ckpt"), key=lambda p: int(p.name.split("-")[1]))


def snapshot_path(directory: str | os.PathLike, step: int) -> Path:
    """The SB3 zip of the snapshot taken after ``step`` environment steps."""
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
