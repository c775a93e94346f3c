"""Several devices (vcrl.parallel): `vcrl encode` under DDP on 2 CPU processes (gloo) keeps the ranks'
weights identical while they learn from different batches, and only rank 0 writes; ddp_spawn runs
from Python; devices that are not here are named in one line. (hyperfit: tests/test_hyperfit.py.)

The ddp runs go through tests/ddp_cli.py, the CLI plus an observer that lets every rank write a
digest of its weights: Lightning's ddp starts the second rank by running the command line again,
so it cannot run inside pytest.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.conftest import TASKS, rerun_rows
from vcrl.encode import EncodeConfig, TaskData, _batch_rng, _EpochLoader, load_encoder, train_encoders
from vcrl.models.learners import SRLLearner
from vcrl.parallel import Devices, resolve_devices
from vcrl.rerun_io import RerunSink
from vcrl.run_dir import RunDir

REPO = Path(__file__).resolve().parents[1]
DUMPS = "rank-dumps"


def _ddp_encode(run: Path, *options: str) -> list[str]:
    return [
        sys.executable,
        str(REPO / "tests" / "ddp_cli.py"),
        "encode",
        "--run",
        str(run),
        "--learner",
        "csrl",
        "--devices",
        "2",
        "--strategy",
        "ddp",
        "--accelerator",
        "cpu",
        "--quiet",
        *options,
    ]


def _env(run: Path) -> dict:
    return dict(
        os.environ,
        VCRL_RANK_DUMPS=str(run / DUMPS),
        PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
    )


def _probe_rows(run: Path, learner: str) -> list[dict]:
    rows = RunDir(run)
    return [
        row
        for k, task in enumerate(TASKS)
        for row in json.loads(rows.encoder_checkpoint(learner, 0, k, task).with_suffix(".probe.json").read_text())
    ]


def _ranks(run: Path, k: int, task: str) -> list[dict]:
    return [json.loads((run / DUMPS / f"csrl-seed0-task-{k}-{task}.rank{r}.json").read_text()) for r in (0, 1)]


def test_each_rank_draws_its_own_share_of_the_batches(encoded, monkeypatch):
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    run, _ = encoded
    data = TaskData.load(run, "reaching")
    steps = max(1, len(data.train["reward"]) // 256)
    one = _EpochLoader(data, _batch_rng(0, Devices(1, "auto", "cpu")))
    assert len(one) == steps and len(list(one)) == steps
    first = {}
    for rank in (0, 1):
        monkeypatch.setattr(rank_zero_only, "rank", rank)
        loader = _EpochLoader(data, _batch_rng(0, Devices(2, "ddp", "cpu")), world_size=2)
        batches = list(loader)
        assert len(loader) == len(batches) == -(-steps // 2)  # half an epoch each, rounded up
        first[rank] = batches[0]["features"]
    assert not torch.equal(first[0], first[1])


@pytest.mark.slow  # ~55 s: two ranks under the subprocess launcher; the fast suite keeps the ddp_spawn test below
def test_encode_under_ddp_keeps_the_ranks_identical_and_writes_once(encoded, tmp_path):
    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    started = time.perf_counter()
    done = subprocess.run(
        _ddp_encode(tmp_path, "--epochs", "1"), check=False, capture_output=True, text=True, env=_env(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    print(f"csrl, 2 tasks x 1 epoch on 2 CPU processes: {time.perf_counter() - started:.0f} s")
    assert done.stdout.count("encoders:") == 1  # rank 0 reports, rank 1 only trains
    for k, task in enumerate(TASKS):
        rank0, rank1 = _ranks(tmp_path, k, task)
        assert rank0["world_size"] == rank1["world_size"] == 2
        assert rank0["digest"] == rank1["digest"]  # every weight and buffer bitwise equal after each task
        assert (
            rank0["metrics"][f"{task}/total"] != rank1["metrics"][f"{task}/total"]
        )  # ... learnt from different batches
    assert rank0["metrics"]["pushing/regulariser"] > 0  # the look-ahead regulariser took part

    out = tmp_path / "encode"
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*") if "logs" not in p.parts)
    per_task = [f"csrl-seed0/task-{k}-{task}.{ext}" for k, task in enumerate(TASKS) for ext in ("ckpt", "probe.json")]
    assert written == [
        "csrl-seed0",
        *per_task,
        "forgetting.png",
        "manifest.json",
        "probe_errors.csv",
    ]  # no temporary or partial files
    rows = _probe_rows(tmp_path, "csrl")
    evaluations = [(r["order"], r["eval_task"]) for r in rows]
    assert rows and len(evaluations) == len(set(evaluations))  # one row per probe evaluation, not one per rank
    assert len((out / "probe_errors.csv").read_text().splitlines()) == len(rows) + 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["devices"] == 2 and manifest["batch_size"] == 512

    trained = load_encoder(RunDir(tmp_path).encoder_checkpoint("csrl", 0, 1, "pushing")).learner
    untrained = SRLLearner(trained.hparams.feature_dim, TASKS, "csrl", seed=0)  # where seed 0 starts
    for task in TASKS:
        with torch.no_grad():
            w1, w0 = (torch.cat([w.flatten() for w in m.encoder_weights(task)]) for m in (trained, untrained))
        assert (w1 - w0).norm() / w0.norm() > 1e-3, task


def test_encode_under_ddp_spawn_runs_from_python_and_streams_once(encoded, tmp_path):
    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    config = EncodeConfig(
        learners=["forgetting"], tasks=TASKS, epochs=2, devices=2, strategy="ddp_spawn", accelerator="cpu"
    )
    out = train_encoders(tmp_path, config, progress=False, rerun=RerunSink("save", str(tmp_path / "encode.rrd")))
    assert json.loads((out / "manifest.json").read_text())["devices"] == 2
    assert not list(out.rglob("*.partial*"))
    rows = _probe_rows(tmp_path, "forgetting")
    streamed = rerun_rows(tmp_path / "encode.rrd")
    for task in TASKS:  # rank 0 alone streams: one Rerun row per probe row
        assert streamed[f"/encode/forgetting-seed0/probe_error/{task}"] == sum(r["eval_task"] == task for r in rows) > 0


@pytest.mark.slow
def test_an_interrupted_ddp_task_resumes_from_its_last_epoch(encoded, tmp_path):
    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    last = RunDir(tmp_path).encoder_checkpoint("csrl", 0, 0, "reaching").with_suffix(".partial") / "last.ckpt"
    # its own process group: the rank Lightning starts joins it, so one signal stops both
    proc = subprocess.Popen(
        _ddp_encode(tmp_path, "--epochs", "4"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=_env(tmp_path),
        start_new_session=True,
    )
    deadline = time.time() + 600
    while not last.is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    epoch_at_kill = torch.load(last, weights_only=False)["epoch"]
    done = subprocess.run(
        _ddp_encode(tmp_path, "--epochs", "4"), check=False, capture_output=True, text=True, env=_env(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    first = torch.load(RunDir(tmp_path).encoder_checkpoint("csrl", 0, 0, "reaching"), weights_only=False)
    assert epoch_at_kill < 4 and first["epoch"] == 4 and not last.parent.exists()
    for k, task in enumerate(TASKS):
        rank0, rank1 = _ranks(tmp_path, k, task)
        assert rank0["digest"] == rank1["digest"]


def test_devices_that_are_not_here_are_named_in_one_line(tmp_path, monkeypatch, capsys):
    from vcrl import cli

    cores = len(os.sched_getaffinity(0))
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if gpus == 0:
        gpu_case = (
            ["encode", "--devices", "2", "--accelerator", "gpu"],
            "--accelerator gpu needs a CUDA GPU, and torch sees none here",
        )
    else:
        gpu_case = (
            ["encode", "--devices", str(gpus + 1), "--accelerator", "gpu"],
            f"--devices {gpus + 1} asks for more GPUs than the {gpus}",
        )
    too_many = (
        f"--devices {cores + 1} asks for more CPU processes than the {cores} cores here: use --devices {cores} or fewer"
    )
    cases = [
        (["encode", "--devices", str(cores + 1)], too_many),
        gpu_case,
        (["hyperfit", "--devices", str(cores + 1)], too_many),
    ]
    for args, message in cases:
        monkeypatch.setattr(sys, "argv", ["vcrl", *args, "--run", str(tmp_path)])
        with pytest.raises(SystemExit) as exit_:
            cli.run(hard_exit=False)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not any(tmp_path.iterdir())
    assert resolve_devices(1) == Devices(1, "auto", "cpu") and resolve_devices(2).strategy == "ddp"
