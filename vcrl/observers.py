"""Image-based observations for PPO: backbone features and (C)SRL latents of the camera frames.

This module sits above the environments (``vcrl/envs``, simulation only) and the models: an
environment is handed an observer and calls it; it never builds one. Every step, ``IiwaBatch``
renders all instances and hands the frames, with each instance's previous action, to a
``VisionObserver``, which turns the whole batch into observations at once (thesis 5.1):

- ``features``: the frozen backbone's feature vector of the frame, (N, D);
- ``srl``: the latent (N, 128) of the SRL oracle's encoder for the task, on ``[f_t, a_{t-1}]``;
- ``csrl``: the latent (N, 128) of the CSRL hypernetwork's encoder, generated from the task's
  embedding.

The encoder comes from an ``vcrl encode`` checkpoint; the backbone must be the one whose
features it was trained on. ``a_{t-1}`` is zero on the first step of an episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vcrl.checkpoints import RunError
from vcrl.names import ENCODER_OF, IMAGE_OBS_TYPES
from vcrl.run_dir import RunDir


@dataclass
class ObservationSource:
    """Where an image-based observation comes from; stored in the agent's manifest.

    ``encoder``: the SRL checkpoint (for ``srl`` / ``csrl``); ``backbone``: None means the
    encoder's backbone, or the default backbone for ``features``.
    """

    obs: str
    task: str
    backbone: str | None = None
    backbone_weights: str | None = None
    encoder: str | None = None
    device: str = "cpu"
    backbone_runtime: str = "auto"  # models/backbone.RUNTIMES
    learner: str | None = None  # srl: the learner whose encoder it is (None: the oracle, ENCODER_OF)


class VisionObserver:
    """``observer(frames (N, H, W, 3) uint8, prev_action (N, 3)) -> (N, dim) float32``."""

    def __init__(self, obs: str, task: str, backbone, learner=None):
        self.obs, self.task, self.backbone, self.learner = obs, task, backbone, learner
        self.task_index = learner.task_index(task) if learner is not None else None
        self.dim = backbone.feature_dim if learner is None else learner.shell.param_shapes[-1][0]
        if learner is not None:
            with torch.no_grad():  # generated once: the task's encoder weights do not change while acting
                self.weights = [w.detach() for w in learner.encoder_weights(self.task_index)]

    def __call__(self, frames: np.ndarray, prev_action: np.ndarray) -> np.ndarray:
        return self._encode(self.backbone(frames), prev_action)

    def observe(self, world, prev_action: np.ndarray) -> np.ndarray:
        """``self(world.render_images(), prev_action)``, the backbone's pass over each batch of frames started as soon
        as they are drawn, while the next are drawn (``Backbone.stream``): the same numbers, in less time."""
        stream = self.backbone.stream(world.num_envs)
        world.render_images(stream.add, self.backbone.batch_size)
        return self._encode(stream.result(), prev_action)

    def _encode(self, features: np.ndarray, prev_action: np.ndarray) -> np.ndarray:
        if self.learner is None:
            return features
        with torch.no_grad():
            latent = self.learner.encode(
                torch.from_numpy(features),
                torch.as_tensor(prev_action, dtype=torch.float32),
                self.task_index,
                self.weights,
            )
        return latent.numpy()


def make_observer(source: ObservationSource) -> VisionObserver:
    """The observer of ``source``, with its backbone and encoder loaded; RunError on a mismatch.
    Module-level and called with a picklable ``source``: ``functools.partial(make_observer, source)`` is the
    factory a worker process of ``envs.sharded.ShardedVecEnv`` builds its own observer with."""
    from vcrl.models.backbone import DEFAULT_BACKBONE, Backbone

    if source.obs not in IMAGE_OBS_TYPES:
        raise RunError(f"{source.obs!r} is not an image-based observation: choose one of {', '.join(IMAGE_OBS_TYPES)}")
    learner = None
    backbone_name = source.backbone or DEFAULT_BACKBONE
    if source.obs in ENCODER_OF:
        from vcrl.models.learners import load_learner

        if source.encoder is None:
            raise RunError(f"--obs {source.obs} needs an SRL checkpoint: train one with `vcrl encode`")
        learner = load_learner(source.encoder)
        want = source.learner or ENCODER_OF[source.obs]
        if learner.name != want:
            raise RunError(
                f"{source.encoder} is a {learner.name} checkpoint, but --obs {source.obs} needs a {want} one"
            )
        if source.task not in learner.tasks:
            raise RunError(
                f"{source.encoder} was trained on {', '.join(learner.tasks)}, not {source.task}: "
                f"train an encoder over a sequence that includes {source.task}"
            )
        if learner.task_index(source.task) > learner.current:
            raise RunError(
                f"{source.encoder} has not learnt {source.task} yet (it stopped after "
                f"{learner.tasks[learner.current]}): finish it with `vcrl encode`"
            )
        trained_on = (learner.hparams.get("backbone") or {}).get("name")
        if source.backbone is None:
            backbone_name = trained_on or DEFAULT_BACKBONE
        elif trained_on is not None and trained_on != source.backbone:
            raise RunError(
                f"{source.encoder} was trained on {trained_on} features, but the environment uses "
                f"{source.backbone}: pass --backbone {trained_on} or train an encoder on {source.backbone} features"
            )
    backbone = Backbone(backbone_name, source.backbone_weights, source.device, runtime=source.backbone_runtime)
    if learner is not None and learner.hparams.feature_dim != backbone.feature_dim:
        raise RunError(
            f"{source.encoder} expects {learner.hparams.feature_dim}-d features, but {backbone_name} gives "
            f"{backbone.feature_dim}-d ones: use the backbone the encoder was trained with"
        )
    return VisionObserver(source.obs, source.task, backbone, learner)


def encoder_checkpoint(run: str | Path, obs: str, seed: int = 0, learner: str | None = None) -> Path:
    """The SRL checkpoint an ``srl`` / ``csrl`` agent observes through: the encoder learner's (``learner``, by
    default ``ENCODER_OF[obs]``) checkpoint after the last task of its sequence (it holds every task's encoder)."""
    learner = learner or ENCODER_OF[obs]
    done = RunDir(run).encoder_checkpoints(learner, seed)
    if not done:
        raise RunError(
            f"no {learner} encoder in {RunDir(run).encode}: train one with "
            f"`vcrl encode --run {run} --learner {learner}`" + (f" --seeds {seed + 1}" if seed else "")
        )
    return done[-1]


def agent_source(run: str | Path, config: dict, device: str = "cpu") -> ObservationSource | None:
    """The ``ObservationSource`` of an agent with manifest ``config`` (None for numeric)."""
    if config["obs"] == "numeric":
        return None
    learner = config.get("encoder_learner")
    seed = config.get("encoder_seed", 0)
    encoder = encoder_checkpoint(run, config["obs"], seed, learner) if config["obs"] in ENCODER_OF else None
    return ObservationSource(
        config["obs"],
        config["task"],
        config.get("backbone"),
        config.get("backbone_weights"),
        str(encoder) if encoder else None,
        device,
        config.get("backbone_runtime", "auto"),
        learner,
    )


def agent_observer(run: str | Path, config: dict, device: str = "cpu") -> VisionObserver | None:
    """The ``VisionObserver`` an agent with manifest ``config`` acts through (None for numeric)."""
    source = agent_source(run, config, device)
    return None if source is None else make_observer(source)
