"""The run directory: where each artifact lives and how it is written (atomically).

Every file vcrl writes goes through ``atomic_path``: it is written under a temporary name
beside its destination and renamed into place only once complete, so an interrupted run
never leaves a half-written file under the real name.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Iterator

DEFAULT_RUNS_DIR = Path("runs")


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


class RunError(ValueError):
    """A run directory, manifest or snapshot that cannot be used as asked (a user error)."""


MANIFEST = "manifest.json"
SNAPSHOT_DIR = "snapshots"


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


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of a stage directory; RunError if missing or unreadable."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise RunError(f"{directory} is not a vcrl stage directory (no {MANIFEST})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise RunError(f"{path} is corrupt ({err.msg} at line {err.lineno}); delete that directory or rerun with --force") from err


def agent_dir(run: str | os.PathLike, task: str, obs: str, seed: int) -> Path:
    """Where one PPO agent of a run lives: RUN/ppo/TASK-OBS-seedS."""
    return Path(run) / "ppo" / f"{task}-{obs}-seed{seed}"


def agent_dirs(run: str | os.PathLike) -> list[Path]:
    """Every PPO agent directory of a run (those with a manifest), sorted."""
    return sorted(p.parent for p in (Path(run) / "ppo").glob(f"*/{MANIFEST}"))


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
