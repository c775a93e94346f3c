"""One-line errors of the command line for what a user can hit (a full disk under h5py, a
pipeline.json without a version, any of vcrl's own errors), and tracebacks for bugs."""

import json
import os

import h5py
import numpy as np
import pytest

from vcrl.checkpoints import RunError
from vcrl.cli import _no_room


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

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    args = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "encode",
        "--run",
        str(tmp_path),
        "--mode",
        "oracle",
        "--tasks",
        "reaching",
        "--epochs",
        "12",
        "--checkpoint-minutes",
        "0",
        "--quiet",
    ]
    # a shell's background jobs inherit SIGINT ignored: give the command the default, as in a terminal
    proc = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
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
    [(RunError("--episodes must be at least 1, got 0"), True), (ValueError("math domain error"), False)],
)
def test_vcrls_errors_are_one_line_and_a_bug_keeps_its_traceback(raised, one_line, monkeypatch, capsys):
    """A ValueError from inside numpy, torch or SB3 is a bug: it must reach the user with its traceback."""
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
        with pytest.raises(ValueError, match="math domain error"):
            cli.run(hard_exit=False)
