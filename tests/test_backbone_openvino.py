"""The OpenVINO runtime of the frozen backbones: the same features as torch fp32 on real camera frames,
recorded in the manifest, and one-line errors that name the fallback flag."""

import sys

import numpy as np
import pytest
import torch

from vcrl.models.backbone import Backbone, BackboneError


@pytest.fixture(scope="module")
def camera_frames():
    """Frames of both tasks: spawns and a few random steps of 4 instances each."""
    from vcrl.envs import IiwaBatch

    frames = []
    rng = np.random.default_rng(0)
    for task in ("reaching", "pushing"):
        batch = IiwaBatch(task, 4, "image", seed=3)
        obs, _ = batch.reset()
        frames.append(obs)
        for _ in range(3):
            obs, *_ = batch.step(rng.uniform(-1, 1, (4, 3)))
        frames.append(obs)
        batch.close()
    return np.concatenate(frames)


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _pair(name: str, weights):
    """(reference torch fp32, the same weights under OpenVINO fp32 and bf16)."""
    reference = Backbone(name, weights, fast=False)
    ov32 = Backbone(name, weights, runtime="openvino", precision="fp32")
    ov16 = Backbone(name, weights, runtime="openvino", precision="bf16")
    return reference, ov32, ov16


def _densenet_weights(tmp_path_factory, frames) -> str:
    """DenseNet121's ImageNet file cannot be downloaded here: random weights (seeded, so the conversion
    is cached across runs) with batch-norm statistics of the camera frames, so activations keep a
    trained net's scale (benchmarks/encode_throughput.py does the same)."""
    from torchvision.models import densenet121

    from vcrl.models.backbone import preprocess

    torch.manual_seed(0)
    net = densenet121(weights=None)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.reset_running_stats()
            module.momentum = None
    net.train()
    with torch.no_grad():
        net(preprocess(torch.from_numpy(frames)))
    path = tmp_path_factory.mktemp("densenet") / "densenet121.pth"
    torch.save(net.state_dict(), path)
    return str(path)


@pytest.mark.parametrize(
    "name",
    ["efficientnet-lite0", pytest.param("densenet121", marks=pytest.mark.slow)],  # densenet: half a minute
)
def test_openvino_features_match_torch_fp32_on_camera_frames(name, camera_frames, tmp_path_factory):
    weights = _densenet_weights(tmp_path_factory, camera_frames) if name == "densenet121" else None
    reference, ov32, ov16 = _pair(name, weights)
    for net in (ov32, ov16):
        assert torch.equal(
            torch.cat([p.flatten() for p in net.net.parameters()]),
            torch.cat([p.flatten() for p in reference.net.parameters()]),
        )
    exact = reference(camera_frames)
    assert _relative_error(ov32(camera_frames), exact) < 0.01
    assert _relative_error(ov16(camera_frames), exact) < 0.05
    assert ov32.describe()["runtime"] == "openvino" and ov32.describe()["precision"] == "fp32"
    assert ov16.describe()["precision"] == "bf16"
    # frames of different scenes differ far more than the runtimes do
    per_frame = np.linalg.norm(ov16(camera_frames) - exact, axis=1).max()
    assert np.linalg.norm(exact[0] - exact[-1]) > 3 * per_frame


def test_auto_runs_openvino_on_the_cpu_and_torch_for_stand_ins():
    assert Backbone().describe()["runtime"] == "openvino"
    assert Backbone("densenet121", allow_untrained=True).describe()["runtime"] == "torch"
    assert Backbone(runtime="torch").describe()["runtime"] == "torch"


def test_a_missing_openvino_is_one_line_naming_the_fallback(monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import fails as if not installed
    with pytest.raises(BackboneError, match="openvino package is missing.*--backbone-runtime torch") as caught:
        Backbone(runtime="openvino")
    assert "\n" not in str(caught.value)
    assert Backbone(runtime="torch").describe()["runtime"] == "torch"  # the fallback works


def test_a_broken_openvino_is_one_line_naming_the_fallback(monkeypatch, tmp_path):
    import openvino

    def broken(*args, **kwargs):
        raise RuntimeError("Exception from src/core/convert.cpp:1:\nsomething deep\nmore lines")

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # nothing cached: it must convert
    monkeypatch.setattr(openvino, "convert_model", broken)
    with pytest.raises(
        BackboneError, match=r"OpenVINO could not run the efficientnet-lite0 backbone .*--backbone-runtime torch$"
    ) as caught:
        Backbone(runtime="openvino")
    assert "\n" not in str(caught.value)


def test_openvino_on_cuda_is_refused():
    with pytest.raises(BackboneError, match="runs on the CPU"):
        from vcrl.models.backbone import resolve_runtime

        resolve_runtime("openvino", torch.device("cuda"), True)


@pytest.mark.parametrize("runtime", ["openvino", "torch"])
def test_frames_streamed_a_batch_at_a_time_get_the_backbones_features(runtime):
    """The image step starts each batch's backbone pass while it draws the next (``Backbone.stream``): the
    observations are those of the backbone on all the frames at once, whatever the instance count."""
    from vcrl.envs import IiwaBatch
    from vcrl.observers import VisionObserver

    backbone = Backbone(runtime=runtime, batch_size=4)
    observer = VisionObserver("features", "reaching", backbone)
    rng = np.random.default_rng(1)
    for n in (1, 4, 11):  # less than a batch, one whole batch, two whole and a short last one
        batch = IiwaBatch("reaching", n, "features", seed=n, observer=observer)
        batch.reset()
        obs, *_ = batch.step(rng.uniform(-1, 1, (n, 3)))
        frames = batch.world.render_images()  # the same frames: nothing moved since
        batch.close()
        if runtime == "torch":
            np.testing.assert_array_equal(obs, backbone(frames))
        else:  # bitwise on the machines measured; one OpenVINO thread and two may round apart on another processor
            np.testing.assert_allclose(obs, backbone(frames), rtol=1e-5, atol=1e-5)
        assert obs.shape == (n, 1280) and np.abs(obs).sum(axis=1).min() > 0


def test_a_stream_refuses_frames_that_are_not_one_batch():
    stream = Backbone(runtime="torch", batch_size=4).stream(6)
    frames = np.zeros((5, 224, 224, 3), np.uint8)
    with pytest.raises(ValueError, match="not one whole batch of 4"):
        stream.add(frames)
    stream.add(frames[:4])
    with pytest.raises(ValueError, match="4 of 6 frames added"):
        stream.result()
    stream.add(frames[:2])
    assert stream.result().shape == (6, 1280)
