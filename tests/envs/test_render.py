"""The trimmed camera shader pack, read back as 8-bit colour, draws SAPIEN's minimal frames.

The pack alone is bit for bit; the renderer's own float -> 8-bit rounding differs from ours on
about 1 subpixel in 20 million (at an exact half level), by one level."""

import numpy as np
import pytest

import vcrl.envs.robot as robot
from vcrl.envs import shaders
from vcrl.envs.task import task_names
from vcrl.envs.vec import IiwaBatch


@pytest.mark.parametrize("task", task_names())
def test_the_colour_pack_in_8_bits_draws_the_minimal_frames(task, monkeypatch, rng):
    pack = shaders.colour_pack(robot.import_sapien())
    assert pack != shaders.FALLBACK_PACK, "the colour pack was not built: frames would come from minimal"
    trimmed = IiwaBatch(task, num_envs=3, obs_mode="image", seed=4)
    # the reference: SAPIEN's own pack, its float picture rounded by us
    monkeypatch.setattr(robot, "colour_pack", lambda sapien: shaders.FALLBACK_PACK)
    monkeypatch.setattr(robot, "PICTURE_FORMAT", robot.FLOAT_PICTURE_FORMAT)
    reference = IiwaBatch(task, num_envs=3, obs_mode="image", seed=4)
    ours, _ = trimmed.reset()
    theirs, _ = reference.reset()
    differ = total = 0
    assert trimmed.world.instances[0].camera.get_picture("Color").dtype == np.uint8
    assert reference.world.instances[0].camera.get_picture("Color").dtype == np.float32
    np.testing.assert_array_equal(ours, theirs)
    for _ in range(40):  # the arm sweeps over the floor, the target (and box) stay in view
        actions = rng.uniform(-1, 1, (3, 3))
        ours, *_ = trimmed.step(actions)
        theirs, *_ = reference.step(actions)
        assert np.abs(ours.astype(int) - theirs).max() <= 1
        differ, total = differ + int((ours != theirs).sum()), total + ours.size
    assert differ <= total * 1e-6
    assert ours.std() > 5  # real pictures, not a blank frame equal on both sides
    trimmed.close()
    reference.close()


def test_an_unexpected_shader_source_falls_back_to_minimal():
    assert shaders._trimmed_fragment_shader("void main() { outColorRaw = vec4(1); }") is None
