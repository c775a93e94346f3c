"""Opening someone else's run directory runs no code from it (issue: snapshots carrying pickled payloads).

Each crafted file carries a payload that, if unpickled, creates a marker file. The test first
shows the payload is live (Stable-Baselines3's own ``PPO.load`` runs it), then that every vcrl
command that opens such a file works on the weights alone or refuses in one line, and that
the marker never appears.
"""

import base64
import io
import json
import shutil
import zipfile
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from vcrl.agents import load_snapshot
from vcrl.checkpoints import RunError
from vcrl.cli import main
from vcrl.ppo import PPOConfig, train_ppo
from vcrl.run_dir import RunDir, snapshots


class Payload:
    """Unpickling this creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    directory = train_ppo(
        run, PPOConfig(task="reaching", steps=2_000, num_envs=4, snapshot_every=1_000), progress=False
    )
    return run, directory


def _rewrite(zip_path: Path, entry: str, content: bytes) -> None:
    with zipfile.ZipFile(zip_path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries[entry] = content
    with zipfile.ZipFile(zip_path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def _in_data(zip_path: Path, marker: Path) -> None:
    """The payload in the JSON ``data`` entry, where SB3 keeps cloudpickled objects."""
    with zipfile.ZipFile(zip_path) as archive:
        data = json.loads(archive.read("data"))
    data["learning_rate"] = {
        ":type:": "<class 'Payload'>",
        ":serialized:": base64.b64encode(cloudpickle.dumps(Payload(marker))).decode(),
    }
    _rewrite(zip_path, "data", json.dumps(data).encode())


def _in_tensors(zip_path: Path, entry: str, marker: Path) -> None:
    """The payload pickled inside a .pth entry (policy weights or optimiser state)."""
    with zipfile.ZipFile(zip_path) as archive:
        state = torch.load(io.BytesIO(archive.read(entry)), weights_only=True)
    state["extra"] = Payload(marker)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    _rewrite(zip_path, entry, buffer.getvalue())


def _copy_run(agent, tmp_path) -> tuple[Path, Path]:
    run, directory = agent
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    return copy, RunDir(copy).agent("reaching", "numeric", 0)


def test_the_payloads_are_live_under_sb3s_own_loader(agent, tmp_path):
    from stable_baselines3 import PPO

    _, directory = agent
    crafted = tmp_path / "crafted.zip"
    shutil.copy(snapshots(directory)[-1][1], crafted)
    marker = tmp_path / "ran"
    _in_data(crafted, marker)
    try:
        PPO.load(crafted)
    except Exception:
        pass  # the payload returns no schedule; it has run by then
    assert marker.exists()


def test_a_payload_in_data_never_runs_and_the_weights_still_load(agent, tmp_path):
    run, directory = _copy_run(agent, tmp_path)
    marker = tmp_path / "ran"
    for _, path in snapshots(directory):
        _in_data(path, marker)
    final = snapshots(directory)[-1][1]
    model = load_snapshot(final)
    original = torch.load(final.with_suffix(".pt"), weights_only=True)
    for name, value in model.policy.state_dict().items():
        assert torch.equal(value, original[name]), name
    assert model.num_timesteps == 2_000

    runner = CliRunner()
    result = runner.invoke(main, ["eval", "--run", str(run), "--episodes", "1", "--quiet"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        main,
        [
            "hyperfit",
            "--run",
            str(run),
            "--obs",
            "numeric",
            "--tasks",
            "reaching",
            "--epochs",
            "1",
            "--steps-per-epoch",
            "2",
            "--hidden",
            "8,8",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    final.unlink()  # as if killed before its last snapshot: --resume trains on from the crafted 1,000-step one
    final.with_suffix(".pt").unlink()
    result = runner.invoke(
        main,
        [
            "ppo",
            "--task",
            "reaching",
            "--steps",
            "2000",
            "--num-envs",
            "4",
            "--snapshot-every",
            "1000",
            "--run",
            str(run),
            "--resume",
            "--quiet",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code == 0, result.output
    assert load_snapshot(final).num_timesteps == 2_000
    result = runner.invoke(
        main,
        [
            "record",
            "--task",
            "reaching",
            "--run",
            str(run),
            "--policy",
            str(final),
            "--points",
            "10",
            "--num-envs",
            "2",
            "--val-fraction",
            "0",
            "--untrained-backbone",
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert not marker.exists()


@pytest.mark.parametrize("entry", ["policy.pth", "policy.optimizer.pth"])
def test_a_payload_in_the_weights_is_refused_in_one_line(agent, tmp_path, entry):
    run, directory = _copy_run(agent, tmp_path)
    marker = tmp_path / "ran"
    final = snapshots(directory)[-1][1]
    _in_tensors(final, entry, marker)
    with pytest.raises(RunError, match=f"{final.name} is not a readable PPO snapshot") as caught:
        load_snapshot(final)
    assert "\n" not in str(caught.value)
    result = CliRunner().invoke(
        main,
        [
            "record",
            "--task",
            "reaching",
            "--run",
            str(run),
            "--policy",
            str(final),
            "--points",
            "10",
            "--num-envs",
            "2",
            "--val-fraction",
            "0",
            "--untrained-backbone",
            "--quiet",
        ],
    )
    assert result.exit_code != 0 and "is not a readable PPO snapshot" in str(result.exception or result.output)
    assert not marker.exists()


def test_ppo_resume_skips_a_cut_newest_snapshot(agent, tmp_path, capfd):
    run, directory = _copy_run(agent, tmp_path)
    newest = snapshots(directory)[-1][1]
    newest.write_bytes(newest.read_bytes()[:400])  # the crash came while it was written
    train_ppo(
        run, PPOConfig(task="reaching", steps=2_000, num_envs=4, snapshot_every=1_000), resume=True, progress=False
    )
    assert f"skipped: {newest}" in capfd.readouterr().err
    assert [step for step, _ in snapshots(directory)] == [0, 1_000, 2_000]
    assert load_snapshot(newest).num_timesteps == 2_000  # rewritten by the resumed run


def test_a_snapshot_from_outside_vcrl_is_checked_by_its_width(tmp_path):
    from stable_baselines3 import PPO

    from tests.conftest import WideEnv

    foreign = tmp_path / "mlp.zip"
    PPO("MlpPolicy", WideEnv(), n_steps=8, batch_size=8).save(foreign)
    with pytest.raises(RunError, match="not a vcrl actor-critic snapshot"):
        load_snapshot(foreign)
    from vcrl.models.policy import StudyActorCritic

    wide = tmp_path / "wide.zip"
    PPO(StudyActorCritic, WideEnv(), n_steps=8, batch_size=8).save(wide)
    assert load_snapshot(wide).observation_space.shape == (40,)
    with pytest.raises(RunError, match="40-entry observations, not 32"):
        load_snapshot(wide, obs_dim=32)
    np.testing.assert_array_equal(load_snapshot(wide).action_space.high, np.ones(3))


def test_a_lightning_checkpoint_carrying_a_payload_is_refused_in_one_line(tmp_path):
    import lightning.pytorch as pl

    from vcrl.checkpoints import load_module
    from vcrl.models.learners import SRLLearner

    learner = SRLLearner(12, ["reaching"], "oracle")
    path = tmp_path / "task-0-reaching.ckpt"
    marker = tmp_path / "ran"
    torch.save(
        {
            "state_dict": learner.state_dict(),
            "pytorch-lightning_version": pl.__version__,
            "hyper_parameters": dict(learner.hparams) | {"backbone": Payload(marker)},
        },
        path,
    )
    with pytest.raises(RunError, match="is not a readable SRL checkpoint") as caught:
        load_module(SRLLearner, path, "SRL", "train it with `vcrl encode`")
    assert "\n" not in str(caught.value) and not marker.exists()
    torch.load(path, weights_only=False)  # the payload is live for a loader that unpickles
    assert marker.exists()
