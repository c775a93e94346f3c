"""Image-based observations: backbone features and (C)SRL latents inside the batched environment."""

import subprocess
import sys

import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.encode import load_encoder
from vcrl.envs.vec import IiwaBatch, make_vec_env
from vcrl.models.backbone import Backbone
from vcrl.observers import ObservationSource, encoder_checkpoint, make_observer
from vcrl.ppo import PPOConfig, train_ppo
from vcrl.run_dir import RunDir, snapshots
from vcrl.scoring import evaluate_snapshot

VCRL = [sys.executable, "-m", "vcrl.cli"]


@pytest.fixture
def encoded_run(encoded):
    return encoded[0]


@pytest.mark.parametrize("obs", ["srl", "csrl"])
def test_latent_observation_is_the_encoder_checkpoint_run_by_hand(encoded_run, obs):
    path = encoder_checkpoint(encoded_run, obs)
    observer = make_observer(ObservationSource(obs, "pushing", encoder=str(path)))
    batch = IiwaBatch("pushing", 3, obs, seed=5, observer=observer)
    first, _ = batch.reset()
    actions = np.array([[0.5, -0.2, 1.0], [-1.0, 0.3, 0.0], [0.1, 0.1, -0.7]])
    obs_after, _, _, _ = batch.step(actions)
    frames = batch.world.render_images()  # the same frames the observer saw: nothing moved since
    batch.close()
    features = Backbone(observer.backbone.name)(frames)
    by_hand = load_encoder(path)(features, actions, "pushing")
    assert obs_after.shape == (3, 128) and obs_after.dtype == np.float32
    np.testing.assert_allclose(obs_after, by_hand, rtol=1e-5, atol=1e-5)
    assert not np.allclose(first, obs_after)  # the previous action is part of the input, and the arm moved


def test_features_observation_is_the_backbone_output(encoded_run):
    observer = make_observer(ObservationSource("features", "reaching"))
    env = make_vec_env("reaching", 2, "features", seed=1, observer=observer)
    obs = env.reset()
    assert env.observation_space.shape == (1280,) and obs.shape == (2, 1280)
    np.testing.assert_allclose(obs, Backbone()(np.stack(env.get_images())), rtol=1e-5, atol=1e-5)
    env.close()


def test_csrl_and_srl_latents_differ_per_task(encoded_run):
    """csrl generates a task's encoder from its embedding; srl uses the task's own oracle encoder."""
    for obs in ("srl", "csrl"):
        reaching = make_observer(ObservationSource(obs, "reaching", encoder=str(encoder_checkpoint(encoded_run, obs))))
        pushing = make_observer(ObservationSource(obs, "pushing", encoder=str(encoder_checkpoint(encoded_run, obs))))
        assert not all(np.allclose(a.numpy(), b.numpy()) for a, b in zip(reaching.weights, pushing.weights))


@pytest.mark.slow  # the smoke pipeline trains and scores image agents in the default run too
def test_image_agents_train_and_evaluate(encoded_run):
    config = PPOConfig(task="reaching", obs="srl", steps=500, num_envs=2, seed=0, snapshot_every=500)
    directory = train_ppo(encoded_run, config, progress=False)
    assert [s for s, _ in snapshots(directory)] == [0, 500]
    from stable_baselines3 import PPO

    model = PPO.load(snapshots(directory)[-1][1])
    assert model.observation_space.shape == (128,)
    score = evaluate_snapshot(encoded_run, config.__dict__, snapshots(directory)[-1][1], episodes=2)
    assert 0.0 < score.mean_distance_m < 2.0


def test_bad_image_inputs_get_one_line_errors(encoded_run, tmp_path):
    srl = str(encoder_checkpoint(encoded_run, "srl"))
    with pytest.raises(RunError, match="trained on efficientnet-lite0 features.*--backbone efficientnet-lite0"):
        make_observer(ObservationSource("srl", "reaching", backbone="densenet121", encoder=srl))
    with pytest.raises(RunError, match="is a oracle checkpoint, but --obs csrl needs a csrl one"):
        make_observer(ObservationSource("csrl", "reaching", encoder=srl))
    with pytest.raises(RunError, match="no csrl encoder in"):
        encoder_checkpoint(tmp_path, "csrl")
    # a numeric snapshot scored as a features agent: another observation width
    numeric = train_ppo(tmp_path, PPOConfig(task="reaching", steps=250, num_envs=1, snapshot_every=250), progress=False)
    with pytest.raises(RunError, match=r"expects observations of shape \(32,\).*\(1280,\).*another agent"):
        evaluate_snapshot(tmp_path, {"task": "reaching", "obs": "features"}, snapshots(numeric)[-1][1], episodes=1)
    # from the command line: an srl agent in a run without encoders
    proc = subprocess.run(
        VCRL
        + [
            "ppo",
            "--task",
            "reaching",
            "--obs",
            "srl",
            "--run",
            str(tmp_path),
            "--steps",
            "250",
            "--num-envs",
            "1",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error: no oracle encoder in")
    assert not RunDir(tmp_path).agent("reaching", "srl", 0).exists()  # nothing half-made is left behind


def test_an_srl_agent_observes_the_latents_of_the_learner_it_names(encoded, tmp_path):
    """`vcrl ppo --obs srl --encoder-learner ewc`: the agent reads the EWC baseline's encoder (its own directory,
    manifest and rows), the oracle's srl agent keeps its name, and a learner the run lacks is one line."""
    import json
    import shutil

    from vcrl.encode import EncodeConfig, train_encoders
    from vcrl.scoring import EvalConfig, evaluate_run

    run = tmp_path / "run"
    shutil.copytree(encoded[0] / "data", run / "data")
    with pytest.raises(RunError, match="no ewc encoder in .*--learner ewc"):
        encoder_checkpoint(run, "srl", learner="ewc")
    train_encoders(run, EncodeConfig(learners=["ewc"], tasks=["reaching", "pushing"], epochs=1), progress=False)
    config = PPOConfig(task="pushing", obs="srl", steps=250, num_envs=1, snapshot_every=250, encoder_learner="ewc")
    directory = train_ppo(run, config, progress=False)
    assert directory == RunDir(run).agent("pushing", "srl-ewc", 0)
    assert json.loads((directory / "manifest.json").read_text())["config"]["encoder_learner"] == "ewc"
    source = ObservationSource("srl", "pushing", encoder=str(encoder_checkpoint(run, "srl", 0, "ewc")), learner="ewc")
    assert make_observer(source).learner.name == "ewc"
    with pytest.raises(RunError, match="is a ewc checkpoint, but --obs srl needs a oracle one"):
        make_observer(ObservationSource("srl", "pushing", encoder=source.encoder))
    oracle = PPOConfig(task="pushing", obs="srl")
    assert oracle.label == "srl" and "encoder_learner" not in oracle.record()  # as the thesis's srl agents were
    report = evaluate_run(run, EvalConfig(episodes=1, vision_final_only=True), progress=False)
    assert [(r["task"], r["obs"]) for r in report["final"]] == [("pushing", "srl-ewc")]
    with pytest.raises(RunError, match="--encoder-learner ewc is for --obs srl.*--obs csrl observes through csrl"):
        PPOConfig(task="pushing", obs="csrl", encoder_learner="ewc").validate()
    with pytest.raises(RunError, match="unknown --encoder-learner 'lwf'"):
        PPOConfig(task="pushing", obs="srl", encoder_learner="lwf").validate()
