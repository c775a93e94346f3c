"""`vcrl record` and the dataset: schema, same-action partners, episode alignment, split, resume, bad input."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from tests.conftest import rerun_rows
from vcrl.checkpoints import RunError
from vcrl.cli import main
from vcrl.dataset import Dataset, DatasetError, feature_path, shard_path
from vcrl.envs.robot import EPISODE_STEPS, STATE_LAYOUT
from vcrl.record import (
    PAIRING,
    RERUN_EVERY_STEPS,
    RecordConfig,
    acting_halves,
    record,
    same_action_sources,
    validation_instances,
)
from vcrl.rerun_io import RerunSink

E = 4  # instances: two for training and two for validation, in each one acts and one copies
SMALL = dict(task="reaching", points=2 * E * (EPISODE_STEPS - 1), num_envs=E, seed=5, keep_images=True)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    record(run, RecordConfig(**SMALL), rerun=RerunSink("save", str(run / "record.rrd")), progress=False)
    return run, Dataset(run, "reaching")


def test_schema_shapes_and_manifest(recorded):
    run, data = recorded
    assert len(data) == 2 * E * 249 and data.feature_dim == 1280
    points = data.points(np.arange(len(data)))
    assert points.features.shape == points.prev_features.shape == (len(data), 1280)
    assert points.action.shape == points.prev_action.shape == (len(data), 3)
    assert points.state.shape == points.prev_state.shape == (len(data), 32) and points.reward.shape == (len(data),)
    assert np.all(np.abs(points.action) <= 1) and np.all(np.isfinite(points.features))
    manifest = json.loads((data.directory / "manifest.json").read_text())
    assert manifest["status"] == "finished" and manifest["shards"] == [0, 1]
    assert manifest["backbone"]["name"] == "efficientnet-lite0" and manifest["backbone"]["pretrained"]
    assert {"torch", "sapien"} <= set(manifest["versions"]) and "features" in manifest["schema"]
    assert manifest["pairing"] == PAIRING


def test_recording_streams_frames_actions_and_rewards_to_rerun(recorded):
    run, _ = recorded
    rows = rerun_rows(run / "record.rrd")
    for name in ("camera", "action", "reward"):
        assert rows[f"/record/reaching/{name}"] == 2 * EPISODE_STEPS // RERUN_EVERY_STEPS


def test_every_point_has_a_same_action_partner_on_its_own_side_of_the_split(recorded):
    """Thesis 4.2.2: a partner that shares the action at another state "always exists"."""
    _, data = recorded
    sources = data.action_sources()  # (shards, E, T)
    points = data.points(np.arange(len(data)))
    flags = points.validation.reshape(2, E, 249)[:, :, 0]  # per shard and instance
    actions, states = points.action.reshape(2, E, 249, 3), points.state.reshape(2, E, 249, 32)
    for shard in range(2):
        for t in range(EPISODE_STEPS):
            src = sources[shard, :, t]
            assert np.all(flags[shard, src] == flags[shard])  # the action comes from the same side of the split
            acting = np.flatnonzero(src == np.arange(E))
            assert len(acting) == E // 2  # E = 4: one acts and one copies on each side
            np.testing.assert_array_equal(np.sort(src[src != np.arange(E)]), acting)  # each copied exactly once
        for env in range(E):
            partner = sources[shard, env, 1:250]
            np.testing.assert_array_equal(actions[shard, env], actions[shard, partner, np.arange(249)])
            copied = partner != env
            if copied.any():  # ... at another state: the copying instance has its own spawn
                gap = states[shard, env][copied] - states[shard, partner[copied], np.arange(249)[copied]]
                assert np.abs(gap).max(axis=1).min() > 0
    acted = sources == np.arange(E)[None, :, None]
    assert np.all(acted.all(axis=2) | (~acted).all(axis=2))  # an instance acts for a whole episode or never
    for validation in (False, True):  # within each split every transition's label is shared by another point
        _, counts = np.unique(data.transition_groups(data.split_indices(validation)), return_counts=True)
        assert counts.min() >= 2


def test_a_random_half_of_each_group_acts_and_the_rest_apply_a_permutation_of_their_actions():
    """Thesis 4.2.2: actions for "a randomly selected half of the simulations"; the other half gets "the same set
    of actions randomly assigned". The half is drawn once a batch-episode, the assignment at every step."""
    rng = np.random.default_rng(0)
    for sizes in ((2,), (8,), (100,), (80, 20), (5, 2), (7,)):
        bounds = np.cumsum((0,) + sizes)
        groups = [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        episodes = [acting_halves(groups, rng) for _ in range(200)]
        for group, parts in zip(groups, zip(*episodes)):
            acting_sets = [frozenset(acting) for acting, _ in parts]
            for acting, applying in parts:
                assert len(acting) == len(group) // 2 and sorted([*acting, *applying]) == list(group)
            seen = set().union(*acting_sets)
            assert seen == set(group) and set(group) - frozenset.intersection(*acting_sets)  # a random half
        halves = episodes[0]
        draws = np.stack([same_action_sources(halves, rng) for _ in range(300)])  # the steps of one episode
        for acting, applying in halves:
            group = np.sort(np.concatenate([acting, applying]))
            np.testing.assert_array_equal(draws[:, acting], np.broadcast_to(acting, (300, len(acting))))
            copies = draws[:, applying]
            assert np.isin(copies, acting).all()  # never from another group or from an applying instance
            if len(group) % 2 == 0:  # each acting action applied once more
                np.testing.assert_array_equal(np.sort(copies, axis=1), np.broadcast_to(np.sort(acting), copies.shape))
            else:  # the one left over applies a random acting instance's action: one action has three users
                assert all(len(set(row[: len(acting)])) == len(acting) for row in copies)
            if len(acting) > 1:
                assert len({tuple(row) for row in copies}) > 1  # assigned anew at every step


def test_the_validation_split_takes_its_fraction_of_instances_and_never_fewer_than_two():
    rng = np.random.default_rng(0)
    for num_envs, fraction, expected in ((100, 0.2, 20), (8, 0.2, 2), (4, 0.2, 2), (10, 0.0, 0), (10, 0.9, 8)):
        assert validation_instances(num_envs, fraction, rng).sum() == expected
    picked = np.stack([validation_instances(8, 0.2, rng) for _ in range(100)])
    assert picked.any(axis=0).all()  # drawn at random per batch-episode


def test_too_few_instances_for_two_splits_are_refused_with_what_to_pass():
    with pytest.raises(RunError, match="--num-envs must be at least 4.*--val-fraction 0"):
        RecordConfig(task="reaching", num_envs=3).validate()
    with pytest.raises(RunError, match="--num-envs must be at least 2"):
        RecordConfig(task="reaching", num_envs=1, val_fraction=0.0).validate()
    RecordConfig(task="reaching", num_envs=2, val_fraction=0.0).validate()


def test_a_dataset_of_an_older_pairing_is_refused_with_what_to_do(recorded, tmp_path):
    import shutil

    run, _ = recorded
    shutil.copytree(run / "data", tmp_path / "data")
    path = tmp_path / "data" / "reaching" / "manifest.json"
    manifest = json.loads(path.read_text())
    for pairing, named in ((None, "copies drawn with replacement"), ({"scheme": "permutation"}, "'permutation'")):
        if pairing is None:
            del manifest["pairing"]
        else:
            manifest["pairing"] = pairing
        path.write_text(json.dumps(manifest))
        with pytest.raises(
            DatasetError, match=rf"older same-action pairing.*{named}.*vcrl record --task reaching --force"
        ):
            Dataset(tmp_path, "reaching").transition_groups(np.arange(10))
        with pytest.raises(RunError, match="older same-action pairing.*record it again with --force"):
            record(tmp_path, RecordConfig(**SMALL), resume=True, progress=False)
        assert path.is_file() and json.loads(path.read_text())["shards"] == [0, 1]  # nothing deleted


def test_a_dataset_of_another_version_of_its_task_is_refused_for_training_and_resuming(recorded, tmp_path):
    import shutil

    run, _ = recorded
    shutil.copytree(run / "data", tmp_path / "data")
    path = tmp_path / "data" / "reaching" / "manifest.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"task_version": 3}))  # reaching is at version 1
    stale = "was made with version 3 of the reaching task, which is at version 1 now"
    with pytest.raises(DatasetError, match=rf"{stale} .*vcrl record --task reaching --force"):
        Dataset(tmp_path, "reaching")
    with pytest.raises(RunError, match=rf"{stale}.*record it again with --force"):
        record(tmp_path, RecordConfig(**SMALL), resume=True, progress=False)
    assert json.loads(path.read_text())["shards"] == [0, 1]  # nothing deleted


def test_previous_fields_line_up_within_each_episode(recorded):
    _, data = recorded
    idx = np.arange(len(data))
    points = data.points(idx)
    later = points.step >= 2
    earlier = data.points(idx[later] - 1)
    np.testing.assert_array_equal(points.prev_state[later], earlier.state)
    np.testing.assert_array_equal(points.prev_features[later], earlier.features)
    np.testing.assert_array_equal(points.prev_action[later], earlier.action)
    assert np.all(earlier.episode == points.episode[later])
    # the first point of every episode looks back at that episode's own start, never the last episode's end
    first = points.step == 1
    joints = points.prev_state[first][:, STATE_LAYOUT["joint_pos"]]
    np.testing.assert_allclose(joints[:, 4], 0.5, atol=1e-3)  # joint 4 at 90 deg of its +-180 deg range
    np.testing.assert_allclose(joints[:, [0, 1, 2, 3, 5, 6]], 0.0, atol=1e-3)


def test_split_fraction_is_by_episode(recorded):
    _, data = recorded
    val, train = data.split_indices(True), data.split_indices(False)
    assert len(val) + len(train) == len(data) and not set(val) & set(train)
    assert len(val) == len(data) // 2  # 4 instances: 0.2 of them rounds to 1, raised to the 2 a split needs
    assert np.all(data.points(val).validation) and not np.any(data.points(train).validation)


def test_kept_images_give_back_the_recorded_features(recorded):
    from vcrl.models.backbone import Backbone

    _, data = recorded
    frame = data.images(1, 2, 100)
    point = data.points([1 * E * 249 + 2 * 249 + 99])  # shard 1, env 2, t = 100
    np.testing.assert_allclose(Backbone()(frame[None])[0], point.features[0], rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # ~60 s: a recording killed and resumed; the smoke run's Ctrl-C test resumes record too
def test_interrupted_recording_resumes_to_the_same_points(recorded, tmp_path):
    _, reference = recorded
    args = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "record",
        "--task",
        "reaching",
        "--run",
        str(tmp_path),
        "--points",
        str(SMALL["points"]),
        "--num-envs",
        str(E),
        "--seed",
        "5",
        "--keep-images",
        "--quiet",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    directory = tmp_path / "data" / "reaching"
    deadline = time.time() + 300
    while not shard_path(directory, 0).exists() and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)
    time.sleep(1.0)  # into the second shard
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not shard_path(directory, 1).exists()
    assert json.loads((directory / "manifest.json").read_text())["status"] == "recording"
    refused = subprocess.run(args, capture_output=True, text=True)
    assert refused.returncode == 2 and "pass --resume" in refused.stderr
    done = subprocess.run(args + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    resumed = Dataset(tmp_path, "reaching")
    a, b = reference.points(np.arange(len(reference))), resumed.points(np.arange(len(resumed)))
    for name in ("action", "prev_action", "features", "reward", "state", "validation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not list(directory.glob(".*partial*"))


def test_truncated_shard_is_named_in_the_error(recorded, tmp_path):
    import shutil

    run, _ = recorded
    shutil.copytree(run / "data", tmp_path / "data")
    victim = feature_path(tmp_path / "data" / "reaching", 1, "efficientnet-lite0")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    with pytest.raises(DatasetError, match=f"{victim.name} is truncated"):
        Dataset(tmp_path, "reaching")


def test_bad_record_input_gives_one_line_errors(recorded, tmp_path):
    run, _ = recorded
    runner = CliRunner()

    def fails(args, message):
        result = runner.invoke(main, ["record", "--quiet"] + args)
        error = result.exception if isinstance(result.exception, (RunError, ValueError)) else None
        text = str(error) if error else result.output
        assert message in text, text

    fails(
        ["--task", "pushing", "--run", str(tmp_path), "--policy", str(tmp_path / "nope.zip")], "nope.zip does not exist"
    )
    fails(["--task", "stacking"], "'stacking' is not one of")
    fails(["--task", "pushing", "--backbone", "resnet9000"], "'resnet9000' is not one of")
    fails(
        ["--task", "pushing", "--run", str(tmp_path), "--backbone-weights", str(tmp_path / "w.pth")], "does not exist"
    )
    fails(["--task", "reaching", "--run", str(run), "--num-envs", str(E)], "already holds a dataset: pass --resume")
    (tmp_path / "data" / "pushing").mkdir(parents=True)
    manifest = json.loads((run / "data" / "reaching" / "manifest.json").read_text())
    (tmp_path / "data" / "pushing" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="holds a reaching dataset, not pushing"):
        Dataset(tmp_path, "pushing")


def test_policy_for_another_task_or_width_is_refused(tmp_path):
    from vcrl.ppo import PPOConfig, train_ppo

    agent = train_ppo(
        tmp_path, PPOConfig(task="pushing", steps=1_000, num_envs=4, snapshot_every=1_000), progress=False
    )
    snapshot = agent / "snapshots" / "step_000000000.zip"
    with pytest.raises(RunError, match="was trained on pushing, not reaching"):
        record(tmp_path, RecordConfig(task="reaching", policy=str(snapshot), points=10, num_envs=4), progress=False)


@pytest.mark.slow  # ~66 s: a second backbone (densenet121) over a whole dataset
def test_features_recomputes_another_backbone_beside_the_old_one(recorded, tmp_path):
    import shutil

    from vcrl.models.backbone import Backbone

    run, original = recorded
    shutil.copytree(run / "data", tmp_path / "data")
    torch.manual_seed(0)  # the untrained backbone's random weights: the same again below
    result = CliRunner().invoke(
        main,
        [
            "features",
            "--task",
            "reaching",
            "--run",
            str(tmp_path),
            "--backbone",
            "densenet121",
            "--untrained-backbone",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    old, new = Dataset(tmp_path, "reaching"), Dataset(tmp_path, "reaching", backbone="densenet121")
    assert old.feature_dim == 1280 and new.feature_dim == 1024
    manifest = json.loads((tmp_path / "data" / "reaching" / "manifest.json").read_text())
    assert manifest["feature_sets"]["densenet121"]["pretrained"] is False  # flagged, never silent
    np.testing.assert_array_equal(old.points([5]).features, original.points([5]).features)  # the old set is untouched
    torch.manual_seed(0)
    expected = Backbone("densenet121", allow_untrained=True)(new.images(0, 1, 7)[None])
    point = new.points([1 * 249 + 6])  # shard 0, env 1, t = 7: the features of that kept frame
    np.testing.assert_allclose(point.features, expected, rtol=0.05, atol=0.05 * np.abs(expected).max())
    with pytest.raises(DatasetError, match="has no resnet features"):
        Dataset(tmp_path, "reaching", backbone="resnet")
