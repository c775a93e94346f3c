"""One-line errors of the command line for what a user can hit (a full disk under h5py, a
pipeline.json without a version, any of vcrl's own errors, an unknown task in --tasks), and tracebacks
for bugs; every option of every command explained by its --help."""

import json
import os

import click
import h5py
import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.cli import _no_room
from vcrl.envs.robot import MissingAssetError
from vcrl.models.srl import NonFiniteLossError


def test_a_full_disk_under_h5py_is_one_line_naming_the_file_and_errno(tmp_path):
    target = tmp_path / "shard_00000.h5"
    target.symlink_to("/dev/full")
    with pytest.raises(OSError) as caught:
        with h5py.File(target, "w") as f:
            f.create_dataset("x", data=np.zeros(1_000_000))
    assert "\n" in str(caught.value)  # h5py's own message spans lines
    message = _no_room(caught.value)
    assert message == f"{os.strerror(28)} (errno 28): {target}"


def test_a_pipeline_json_without_a_version_says_what_is_missing(tmp_path):
    from vcrl.pipeline import run_pipeline

    (tmp_path / "pipeline.json").write_text(json.dumps({"stage": "pipeline", "scale": "smoke", "stages": {}}))
    with pytest.raises(RunError, match="pipeline.json without a vcrl version") as caught:
        run_pipeline(tmp_path, "smoke", device="cpu", progress=False, echo=lambda *_: None)
    assert "None" not in str(caught.value)


def test_ctrl_c_during_an_encode_epoch_exits_130_and_the_rerun_continues(encoded, tmp_path):
    """Lightning catches the KeyboardInterrupt and calls sys.exit(1); vcrl makes it the same Ctrl-C as elsewhere."""
    import shutil
    import signal
    import subprocess
    import sys
    import time

    from tests.conftest import start_as_in_a_terminal

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    args = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "encode",
        "--run",
        str(tmp_path),
        "--learner",
        "oracle",
        "--tasks",
        "reaching",
        "--epochs",
        "12",
        "--checkpoint-minutes",
        "0",
        "--quiet",
    ]
    proc = start_as_in_a_terminal(args)
    last = tmp_path / "encode" / "oracle-seed0" / "task-0-reaching.partial" / "last.ckpt"
    deadline = time.time() + 300
    while not last.exists() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    assert err.strip().splitlines() == [
        "interrupted: what was finished is kept; run the same command again to continue"
    ]
    assert last.exists() or last.parent.exists()  # the epoch checkpoint is kept
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "encode" / "oracle-seed0" / "task-0-reaching.ckpt").is_file()


@pytest.mark.parametrize(
    "raised, one_line",
    [
        (RunError("--episodes must be at least 1, got 0"), True),
        (MissingAssetError("/site-packages/pybullet_data/kuka_iiwa/model.urdf is missing: reinstall pybullet"), True),
        (NonFiniteLossError("reaching step 3 (epoch 0, batch 3): the SRL loss term 'reward' is nan"), True),
        (ValueError("math domain error"), False),
        (KeyError("obs"), False),
        (FileNotFoundError(2, "No such file or directory", "/tmp/vcrl-internal.json"), False),
        (FloatingPointError("overflow encountered in exp"), False),
    ],
    ids=lambda value: type(value).__name__ if isinstance(value, Exception) else str(value),
)
def test_vcrls_errors_are_one_line_and_a_bug_keeps_its_traceback(raised, one_line, monkeypatch, capsys):
    """A ValueError, KeyError, FileNotFoundError or FloatingPointError from inside numpy, torch, SB3 or vcrl is a
    bug: it must reach the user with its traceback. What vcrl raises for the user is a RunError: one line."""
    import sys

    import vcrl.rollout
    from vcrl import cli

    def failing(*args, **kwargs):
        raise raised

    monkeypatch.setattr(vcrl.rollout, "rollout", failing)
    monkeypatch.setattr(sys, "argv", ["vcrl", "rollout", "--task", "reaching", "--quiet"])
    if one_line:
        with pytest.raises(SystemExit) as exited:
            cli.run(hard_exit=False)
        assert exited.value.code == 2
        assert capsys.readouterr().err == f"error: {raised}\n"
    else:
        with pytest.raises(type(raised)) as caught:
            cli.run(hard_exit=False)
        assert caught.value is raised and capsys.readouterr().err == ""


def test_a_bug_in_a_stage_reaches_the_user_as_its_traceback(tmp_path):
    """The same as a user sees it: the vcrl entry point in its own process, a stage that hits a KeyError."""
    import subprocess
    import sys

    code = (
        "import vcrl.encode\n"
        "def train_encoders(*args, **kwargs):\n"
        "    return {}['oracle']\n"
        "vcrl.encode.train_encoders = train_encoders\n"
        "from vcrl.cli import run\n"
        "run()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, "encode", "--run", str(tmp_path), "--tasks", "reaching", "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 1, done.stderr[-2000:]
    assert "Traceback (most recent call last)" in done.stderr and "in train_encoders" in done.stderr
    assert done.stderr.rstrip().endswith("KeyError: 'oracle'") and "error: " not in done.stderr


@pytest.fixture
def encode_config(monkeypatch, tmp_path):
    """``vcrl encode`` with its stage replaced: the EncodeConfig the command built, once it has run."""
    import vcrl.encode

    built = []

    def train_encoders(run, config, **kwargs):
        built.append(config)
        return tmp_path

    monkeypatch.setattr(vcrl.encode, "train_encoders", train_encoders)
    return built


def _vcrl(monkeypatch, *args: str) -> None:
    import sys

    from vcrl import cli

    monkeypatch.setattr(sys, "argv", ["vcrl", *args])
    cli.run(hard_exit=False)


def test_tasks_reach_the_stage_as_a_list_of_names(encode_config, monkeypatch, tmp_path):
    with pytest.raises(SystemExit) as exited:
        _vcrl(monkeypatch, "encode", "--run", str(tmp_path), "--tasks", " pushing , reaching,pushing", "--quiet")
    assert exited.value.code == 0
    assert [config.tasks for config in encode_config] == [["pushing", "reaching", "pushing"]]


def test_the_default_tasks_are_the_study_sequence(encode_config, monkeypatch, tmp_path):
    with pytest.raises(SystemExit):
        _vcrl(monkeypatch, "encode", "--run", str(tmp_path), "--quiet")
    assert encode_config[0].tasks == ["reaching", "pushing"]


@pytest.mark.parametrize(
    "tasks, message",
    [
        ("reaching,lifting", "unknown task 'lifting' in --tasks: choose from reaching, pushing, "),
        (" , ", "--tasks names no task: choose from reaching, pushing, "),
    ],
)
def test_an_unknown_task_or_none_is_one_line_before_the_stage_starts(
    tasks, message, encode_config, monkeypatch, tmp_path, capsys
):
    with pytest.raises(SystemExit) as exited:
        _vcrl(monkeypatch, "encode", "--run", str(tmp_path), "--tasks", tasks)
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err.startswith(f"error: {message}") and err.count("\n") == 1
    assert encode_config == []


def test_every_option_of_every_command_is_explained_by_its_help():
    from click.testing import CliRunner

    from vcrl.cli import main

    for name, command in main.commands.items():
        result = CliRunner().invoke(main, [name, "--help"], terminal_width=200)
        assert result.exit_code == 0, (name, result.output)
        for param in command.params:
            if isinstance(param, click.Option):
                assert param.help, (name, param.name)
                assert param.opts[0] in result.output, (name, param.name)
    run_help = CliRunner().invoke(main, ["run", "--help"], terminal_width=200).output
    assert "--dry-run" in run_help and "writes nothing to the run directory" in run_help
