"""The SRL dataset on disk: episode shards in HDF5, features memory-mapped, a JSON manifest.

Layout under ``RUN/data/TASK/``::

    manifest.json                      config, seed, schema, versions, shards, feature sets
    shard_00000.h5                     one batch-episode: E instances x 251 frames
    shard_00000.features.NAME.h5       the backbone NAME's features of those frames

Why HDF5 (h5py): one file per shard is renamed into place only when complete (atomic
shards, resumable recording); images are stored chunked one frame per chunk with gzip, so
they compress ~20x and are still read by index; features (dense floats, which do not
compress) are stored contiguous and uncompressed, so readers memory-map them with numpy
and index them at memory speed without loading a task's ~1 GB.

A shard stores *steps*, not points: frames ``o_0..o_T``, actions ``a_0..a_{T-1}`` (``a_t``
is taken at ``o_t``), rewards and numeric states of every frame. A *point* (thesis Table
4.2) is ``(episode, t)`` for ``1 <= t <= T-1``: previous action ``a_{t-1}`` (which led to
``o_t``), previous features ``f_{t-1}``, action ``a_t``, features ``f_t``, reward ``r_t``
(of reaching ``o_t``), previous and current numeric state, the split flag. Points never
pair steps of different episodes, and no feature vector is stored twice.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError, atomic_path, read_json
from vcrl.run_dir import MANIFEST, RunDir

SCHEMA_VERSION = 1
SCHEMA = {  # per shard: name -> (shape with E = instances, T = 250 steps, dtype, meaning)
    "actions": ("(E, T, 3)", "float32", "a_t, the action taken at frame t"),
    "action_source": ("(E, T)", "int16", "instance whose sampled action was applied (itself if it acted)"),
    "rewards": ("(E, T+1)", "float32", "reward of arriving at frame t (0 at t = 0)"),
    "states": ("(E, T+1, 32)", "float32", "normalised numeric state at frame t (evaluation only)"),
    "distance_m": ("(E, T+1)", "float32", "task distance at frame t"),
    "validation": ("(E,)", "bool", "the whole episode belongs to the validation split"),
    "images": ("(E, T+1, 224, 224, 3)", "uint8", "camera frames (only with --keep-images)"),
    "features": ("(E, T+1, D)", "float32", "backbone features, in shard_*.features.NAME.h5"),
}


# How a recording assigns the applied actions (record.same_action_sources), kept in the manifest. Datasets of
# an older scheme are refused with what to do: "permutation" (the first half of the instances always acted
# and the split cut about a fifth of the training points off their partners) and none at all (copies drawn
# with replacement, about a third of the sampled actions without a partner).
PAIRING = {
    "scheme": "random-half-within-split",
    "acting_half": "drawn at random among each split's instances at the start of every batch-episode",
    "copies": "a fresh random permutation of the acting half's actions at every step",
    "split": "per instance; pairs form only inside the training or the validation instances",
    "odd_instance": "with an odd split size the instance left over applies a random acting instance's action",
}


def _scheme(manifest: dict) -> str | None:
    return manifest.get("pairing", {}).get("scheme")


def pairing_of(manifest: dict) -> str:
    """The pairing scheme a dataset manifest names, in words for an error message."""
    scheme = _scheme(manifest)
    return f"scheme {scheme!r}" if scheme else "copies drawn with replacement"


def has_current_pairing(manifest: dict) -> bool:
    """Whether a dataset manifest was recorded with today's same-action pairing (``PAIRING``)."""
    return _scheme(manifest) == PAIRING["scheme"]


class DatasetError(RunError):
    """A dataset that is missing, truncated or of another kind than asked."""


def shard_path(directory: Path, index: int) -> Path:
    return directory / f"shard_{index:05d}.h5"


def feature_path(directory: Path, index: int, backbone: str) -> Path:
    return directory / f"shard_{index:05d}.features.{backbone}.h5"


def write_shard(directory: Path, index: int, steps: dict[str, np.ndarray], images: np.ndarray | None) -> None:
    """Write one shard's step arrays (and images) atomically."""
    import h5py

    with atomic_path(shard_path(directory, index)) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            for name, array in steps.items():
                f.create_dataset(name, data=array)
            if images is not None:
                f.create_dataset(
                    "images", data=images, chunks=(1, 1) + images.shape[2:], compression="gzip", compression_opts=4
                )


def write_features(directory: Path, index: int, backbone: str, features: np.ndarray) -> None:
    """Write one shard's (E, T+1, D) features contiguous and uncompressed (memory-mappable)."""
    import h5py

    with atomic_path(feature_path(directory, index, backbone)) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["backbone"] = backbone
            f.create_dataset("features", data=features.astype(np.float32))


def _open(path: Path):
    import h5py

    if not path.is_file():
        raise DatasetError(f"{path} is missing: rerun `vcrl record` with --resume to record it")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(
            f"{path} is truncated or corrupt ({err}); delete it and rerun `vcrl record --resume`"
        ) from err


def _memmap(path: Path, name: str) -> np.ndarray:
    """A read-only numpy memmap of a contiguous, uncompressed HDF5 dataset."""
    with _open(path) as f:
        ds = f[name]
        offset = ds.id.get_offset()
        if offset is None or ds.chunks is not None:
            raise DatasetError(f"{path}:{name} is not stored contiguously; re-create it with `vcrl features`")
        shape, dtype = ds.shape, ds.dtype
    expected = offset + int(np.prod(shape)) * dtype.itemsize
    if os.path.getsize(path) < expected:
        raise DatasetError(
            f"{path} is truncated ({os.path.getsize(path)} of {expected} bytes); delete it and rerun `vcrl record "
            "--resume`"
        )
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)


@dataclass
class Points:
    """A batch of dataset points (thesis Table 4.2); every array has the batch first."""

    prev_prev_action: np.ndarray  # (B, 3) a_{t-2}, which led to o_{t-1} (zeros at t = 1)
    prev_action: np.ndarray  # (B, 3)
    prev_features: np.ndarray  # (B, D)
    action: np.ndarray  # (B, 3)
    features: np.ndarray  # (B, D)
    reward: np.ndarray  # (B,)
    prev_state: np.ndarray  # (B, 32)
    state: np.ndarray  # (B, 32)
    validation: np.ndarray  # (B,) bool
    episode: np.ndarray  # (B,) global episode index (shard * E + instance)
    step: np.ndarray  # (B,) t


class Dataset:
    """Read a recorded task: point indices over all shards, features memory-mapped.

    Point ``i`` is episode ``i // (T-1)``, step ``1 + i % (T-1)``, with T = 250.
    """

    def __init__(self, run: str | os.PathLike, task: str, backbone: str | None = None):
        self.directory = RunDir(run).data(task)
        path = self.directory / MANIFEST
        if not path.is_file():
            raise DatasetError(
                f"no dataset for {task} in {run} (no {path}): record one with `vcrl record --task {task} --run {run}`"
            )
        self.manifest = read_json(path, f"record it again with `vcrl record --task {task} --run {run} --force`")
        if self.manifest.get("task") != task:
            raise DatasetError(f"{path} holds a {self.manifest.get('task')} dataset, not {task}")
        from vcrl.envs.task import stale_task

        stale = stale_task(task, self.manifest.get("task_version"))
        if stale:
            raise DatasetError(f"{self.directory} {stale}: record it again with `vcrl record --task {task} --force`")
        self.task = task
        self.backbone = backbone or self.manifest["backbone"]["name"]
        if self.backbone not in self.manifest["feature_sets"]:
            raise DatasetError(
                f"{self.directory} has no {self.backbone} features (it has "
                f"{', '.join(self.manifest['feature_sets'])}); "
                f"compute them with `vcrl features --backbone {self.backbone}`"
            )
        self.shards = sorted(self.manifest["shards"])
        if not self.shards:
            raise DatasetError(f"{self.directory} holds no finished shard yet: run `vcrl record --resume`")
        self.num_envs = self.manifest["num_envs"]
        self.points_per_episode = self.manifest["frames_per_episode"] - 2  # t = 1 .. T-1
        self._features = [_memmap(feature_path(self.directory, s, self.backbone), "features") for s in self.shards]
        self._steps = []
        for s in self.shards:
            with _open(shard_path(self.directory, s)) as f:
                self._steps.append(
                    {
                        name: f[name][()]
                        for name in ("actions", "action_source", "rewards", "states", "distance_m", "validation")
                    }
                )

    def __len__(self) -> int:
        return len(self.shards) * self.num_envs * self.points_per_episode

    @property
    def feature_dim(self) -> int:
        return self._features[0].shape[-1]

    def _locate(self, indices: np.ndarray):
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= len(self)):
            raise IndexError(f"point index out of range [0, {len(self)})")
        episode = indices // self.points_per_episode
        step = 1 + indices % self.points_per_episode
        return episode // self.num_envs, episode % self.num_envs, step, episode

    def points(self, indices) -> Points:
        """The points at ``indices`` (any order), assembled from their episodes' steps."""
        shard, env, step, episode = self._locate(indices)
        n, dim = len(shard), self.feature_dim
        out = {
            k: np.empty(s, np.float32)
            for k, s in (
                ("prev_prev_action", (n, 3)),
                ("prev_action", (n, 3)),
                ("action", (n, 3)),
                ("prev_features", (n, dim)),
                ("features", (n, dim)),
                ("reward", n),
                ("prev_state", (n, 32)),
                ("state", (n, 32)),
            )
        }
        validation = np.empty(n, bool)
        for k in np.unique(shard):
            sel = np.nonzero(shard == k)[0]
            e, t, arrays, feats = env[sel], step[sel], self._steps[k], self._features[k]
            out["prev_prev_action"][sel] = np.where((t >= 2)[:, None], arrays["actions"][e, np.maximum(t - 2, 0)], 0.0)
            out["prev_action"][sel] = arrays["actions"][e, t - 1]
            out["action"][sel] = arrays["actions"][e, t]
            out["prev_features"][sel] = feats[e, t - 1]
            out["features"][sel] = feats[e, t]
            out["reward"][sel] = arrays["rewards"][e, t]
            out["prev_state"][sel] = arrays["states"][e, t - 1]
            out["state"][sel] = arrays["states"][e, t]
            validation[sel] = arrays["validation"][e]
        return Points(**out, validation=validation, episode=episode, step=step)

    def split_indices(self, validation: bool) -> np.ndarray:
        """All point indices of the training (False) or validation (True) split."""
        flags = np.concatenate([a["validation"] for a in self._steps])  # per episode
        episodes = np.nonzero(flags == validation)[0]
        return (episodes[:, None] * self.points_per_episode + np.arange(self.points_per_episode)).ravel()

    def transition_groups(self, indices) -> np.ndarray:
        """(B,) a label per point: equal labels <=> the same action a_{t-1} caused o_{t-1} -> o_t.

        The recording copied actions only between instances of one batch-episode at one
        step and one side of the split, so partners never come from another episode's step
        and never cross the split.
        """
        if not has_current_pairing(self.manifest):
            raise DatasetError(
                f"{self.directory} was recorded with an older same-action pairing ({pairing_of(self.manifest)}): "
                f"record it again with `vcrl record --task {self.task} --force`"
            )
        shard, env, step, _ = self._locate(indices)
        source = self.action_sources()[shard, env, step - 1].astype(np.int64)
        return (shard * self.manifest["frames_per_episode"] + step) * self.num_envs + source

    def action_sources(self) -> np.ndarray:
        """(shards, E, T) instance whose sampled action each instance applied."""
        return np.stack([a["action_source"] for a in self._steps])

    def images(self, shard: int, env: int, step: int) -> np.ndarray:
        """One kept camera frame (224, 224, 3) uint8."""
        with _open(shard_path(self.directory, self.shards[shard])) as f:
            if "images" not in f:
                raise DatasetError(f"{self.directory} was recorded without --keep-images")
            return f["images"][env, step]
