"""The trimmed camera shader pack draws SAPIEN's minimal frames bit for bit."""

import numpy as np
import pytest

import vcrl.envs.robot as robot
from vcrl.envs import shaders
from vcrl.envs.vec import IiwaBatch


@pytest.mark.parametrize("task", ["reaching", "pushing"])
def test_the_colour_pack_draws_exactly_the_minimal_frames(task, monkeypatch, rng):
    pack = shaders.colour_pack(robot.import_sapien())
    assert pack != shaders.FALLBACK_PACK, "the colour pack was not built: frames would come from minimal"
    trimmed = IiwaBatch(task, num_envs=3, obs_mode="image", seed=4)
    monkeypatch.setattr(robot, "colour_pack", lambda sapien: shaders.FALLBACK_PACK)
    reference = IiwaBatch(task, num_envs=3, obs_mode="image", seed=4)
    ours, _ = trimmed.reset()
    theirs, _ = reference.reset()
    np.testing.assert_array_equal(ours, theirs)
    for _ in range(40):  # the arm sweeps over the floor, the target (and box) stay in view
        actions = rng.uniform(-1, 1, (3, 3))
        ours, *_ = trimmed.step(actions)
        theirs, *_ = reference.step(actions)
        np.testing.assert_array_equal(ours, theirs)
    assert ours.std() > 5  # real pictures, not a blank frame equal on both sides
    trimmed.close()
    reference.close()


def test_an_unexpected_shader_source_falls_back_to_minimal():
    assert shaders._trimmed_fragment_shader("void main() { outColorRaw = vec4(1); }") is None
