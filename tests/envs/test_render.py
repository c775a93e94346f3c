"""The trimmed camera shader pack, read back as 8-bit colour, draws SAPIEN's minimal frames.

The pack alone is bit for bit; the renderer's own float -> 8-bit rounding differs from ours on
about 1 subpixel in 20 million (at an exact half level), by one level."""

import numpy as np
import pytest

import vcrl.envs.robot as robot
from vcrl.envs import shaders
from vcrl.envs.robot import SQUARE_HALF_SIZE_M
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


ARM_HALF_WIDTH_M = 0.05  # the iiwa's links, seen from above
UNDER_ARM_M = ARM_HALF_WIDTH_M + SQUARE_HALF_SIZE_M  # a target nearer the arm's line than this can be hidden by it


@pytest.mark.parametrize("task", task_names())
def test_the_top_down_camera_sees_each_tasks_target_and_object(task):
    """What a task asks for is in the picture: moving its props out of sight changes the frame where they stood."""
    batch = IiwaBatch(task, num_envs=2, obs_mode="image", seed=3)
    frames, _ = batch.reset()
    raw = batch.raw_state()
    away = np.array([0.0, 0.0, -50.0])
    has_object = batch.task.has_object
    batch.world.reset(raw["target_pos"] + away, raw["object_pos"] + away if has_object else None)
    without = batch.world.render_images()
    batch.world.reset(raw["target_pos"] + away, raw["object_pos"] if has_object else None)
    only_object = batch.world.render_images()
    changed = (np.abs(frames.astype(int) - without.astype(int)).max(axis=3) > 20).sum(axis=(1, 2))
    object_alone = (np.abs(only_object.astype(int) - without.astype(int)).max(axis=3) > 20).sum(axis=(1, 2))
    print(f"{task}: {changed} pixels show the props, {object_alone} the object alone")
    assert np.all(changed >= 20)  # a 10 cm disk at 3 m below the camera spans ~40 pixels of 224 x 224
    if has_object:
        assert np.all(object_alone >= 20)
        # the target shows beside the object wherever the arm does not lie over it: the top-down camera cannot see
        # under the arm, which at the start runs from the base to the tool (pulling in's target lies on that line,
        # between the base and the box, in spawns near the arm's azimuth)
        tool, target = raw["tip_pos"][:, :2], raw["target_pos"][:, :2]
        along = np.clip(np.sum(target * tool, axis=1) / np.maximum(np.sum(tool * tool, axis=1), 1e-9), 0.0, 1.0)
        under_arm = np.linalg.norm(target - along[:, None] * tool, axis=1) < UNDER_ARM_M
        target_shows = changed - object_alone >= 10
        assert np.all(target_shows | under_arm), f"{changed - object_alone} pixels show the target"
    batch.close()
