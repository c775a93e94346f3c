"""How vcrl writes and reads what it keeps: atomic writes, manifests, weights-only checkpoints, RunError.

The run directory's layout and the rule for claiming its parts are in ``vcrl.run_dir``.

Every file vcrl writes goes through ``atomic_path``: it is written under a temporary name
beside its destination and renamed into place only once complete, so an interrupted run
never leaves a half-written file under the real name.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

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


def source_commit() -> dict:
    """The git commit of the vcrl source that runs (``{"commit": SHA or None, "dirty": bool or None}``): None where
    vcrl is not run from a git checkout (an installed wheel, a copied tree)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", "vcrl"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": sha or None, "dirty": bool(changed)}


def provenance() -> dict:
    """What made a result: vcrl's version, the commit of its source (``source_commit``), the packages' versions
    and when."""
    import time

    import vcrl

    return (
        {"vcrl_version": vcrl.__version__}
        | source_commit()
        | {"versions": package_versions(), "made": time.strftime("%Y-%m-%dT%H:%M:%S")}
    )


def read_json(path: str | os.PathLike, remedy: str):
    """What the JSON file ``path`` holds; RunError naming the file and ``remedy`` (what to do) if it is not JSON
    (cut short by a copy, edited by hand, a disk's error: vcrl's own writes are atomic)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        where = f"{err.msg} at line {err.lineno}" if isinstance(err, json.JSONDecodeError) else "not text"
        raise RunError(f"{path} is corrupt ({where}); {remedy}") from err


def read_manifest(directory: str | os.PathLike, name: str = "manifest.json") -> dict:
    """The manifest (``name``) of a stage or run directory; RunError if missing or unreadable."""
    path = Path(directory) / name
    if not path.is_file():
        raise RunError(f"{directory} is not a vcrl stage directory (no {name})")
    return read_json(path, "delete that directory or rerun with --force")


def read_manifest_if_any(directory: str | os.PathLike, name: str = "manifest.json") -> dict | None:
    """The manifest (``name``) of a directory, or None where there is none yet; RunError if unreadable."""
    return read_manifest(directory, name) if (Path(directory) / name).is_file() else None


def jsonable(value):
    """``value`` as it reads back from JSON (tuples become lists): for comparing with a stored manifest."""
    return json.loads(json.dumps(value))


def changed_numbers(stored: dict, now: dict) -> list[str]:
    """The keys whose values differ between a stored config and ``now`` (both as JSON reads them). A key the stored
    one lacks counts as unchanged where its value now is empty (None, [], {}): a number added to vcrl since, at
    the default that keeps what it adds off."""
    return sorted(
        k
        for k in set(stored) | set(now)
        if stored.get(k) != now.get(k) and (k in stored or now.get(k) not in (None, [], {}))
    )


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
