"""Frozen image backbones: preprocessing as torchvision's reference, shapes, weights handling."""

import numpy as np
import pytest
import torch
from torchvision.models import densenet121
from torchvision.transforms import v2

from vcrl.models.backbone import Backbone, BackboneError, preprocess


def _frames(n=4, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 224, 224, 3), dtype=np.uint8)


def test_preprocessing_matches_torchvisions_reference_transform():
    frames = _frames()
    reference = v2.Compose(
        [
            v2.ToImage(),
            v2.ToDtype(torch.float32, scale=True),
            v2.Normalize(mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225]),
        ]
    )
    expected = torch.stack([reference(frame) for frame in frames])
    torch.testing.assert_close(preprocess(torch.from_numpy(frames)), expected, rtol=1e-5, atol=1e-5)


def test_efficientnet_lite0_ships_pretrained_and_gives_1280_features():
    backbone = Backbone("efficientnet-lite0")
    assert backbone.pretrained and backbone.describe()["feature_dim"] == 1280
    frames = _frames(3)
    fast, exact = backbone(frames), Backbone("efficientnet-lite0", fast=False)(frames)
    assert fast.shape == (3, 1280) and fast.dtype == np.float32
    assert np.linalg.norm(fast - exact) / np.linalg.norm(exact) < 0.05  # bf16 autocast stays close
    # on camera frames, a reaching scene and a pushing scene differ far more than bf16 rounding
    from vcrl.envs import IiwaBatch

    scenes = np.concatenate([IiwaBatch(task, 1, "image", seed=0).reset()[0] for task in ("reaching", "pushing")])
    fast, exact = backbone(scenes), Backbone("efficientnet-lite0", fast=False)(scenes)
    rounding = np.linalg.norm(fast - exact, axis=1).max()
    assert np.linalg.norm(exact[0] - exact[1]) > 3 * rounding


def test_densenet_needs_weights_or_an_explicit_untrained_flag(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-hub"))  # no cached download
    with pytest.raises(BackboneError, match="pass --backbone-weights FILE"):
        Backbone("densenet121")
    untrained = Backbone("densenet121", allow_untrained=True)
    assert not untrained.pretrained and untrained.describe()["weights"] == "untrained"

    weights = tmp_path / "densenet121.pth"
    torch.save(densenet121(weights=None).state_dict(), weights)
    loaded = Backbone("densenet121", weights=weights, fast=False)
    assert loaded.pretrained and loaded(_frames(2)).shape == (2, 1024)


def test_bad_backbone_input_is_refused(tmp_path):
    with pytest.raises(BackboneError, match="unknown backbone 'resnet9000'"):
        Backbone("resnet9000")
    with pytest.raises(BackboneError, match="does not exist"):
        Backbone("densenet121", weights=tmp_path / "missing.pth")
    wrong = tmp_path / "wrong.pth"
    torch.save({"fc.weight": torch.zeros(2, 2)}, wrong)
    with pytest.raises(BackboneError, match="does not hold weights of this backbone"):
        Backbone("densenet121", weights=wrong)
    with pytest.raises(ValueError, match="uint8 images"):
        Backbone("efficientnet-lite0")(np.zeros((2, 224, 224, 3), np.float32))
