"""`vcrl run --scale smoke` end to end: killed mid-stage, resumed, report, recording, bad input."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.artefacts import artefacts, differences, machine
from tests.conftest import rerun_rows, start_as_in_a_terminal
from vcrl.checkpoints import RunError
from vcrl.pipeline import run_pipeline
from vcrl.report import build_report
from vcrl.scales import SCALES
from vcrl.stages import stage_names

STAGES = stage_names()

VCRL = [sys.executable, "-m", "vcrl.cli"]


def _files(run):
    """Every artefact of a run, without logs whose names carry a time or a version number."""
    return sorted(str(p.relative_to(run)) for p in run.rglob("*") if p.is_file() and "logs" not in p.parts)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """A smoke run killed while its record stage runs, then started again to the end."""
    run = tmp_path_factory.mktemp("smoke") / "run"
    args = VCRL + ["run", "--scale", "smoke", "--run", str(run), "--quiet"]
    proc = start_as_in_a_terminal(args)
    marker = run / "data" / "reaching" / "manifest.json"
    deadline = time.time() + 600
    while not marker.is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    out, err = proc.communicate(timeout=120)
    interrupted = json.loads((run / "pipeline.json").read_text())
    done = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    return run, proc.returncode, err, interrupted, done.stdout


def test_ctrl_c_exits_cleanly_and_the_run_continues_where_it_stopped(smoke_run):
    run, code, err, interrupted, stdout = smoke_run
    assert code == 130 and "run the same command again to continue" in err
    assert interrupted["stages"]["ppo-numeric"]["status"] == "finished"
    assert interrupted["stages"]["record"]["status"] == "interrupted"
    assert "[ppo-numeric] finished before" in stdout  # not trained again
    manifest = json.loads((run / "pipeline.json").read_text())
    assert [manifest["stages"][s]["status"] for s in STAGES] == ["finished"] * len(STAGES)


def test_every_stage_left_its_artefacts(smoke_run):
    run = smoke_run[0]
    files = set(_files(run))
    for task in ("reaching", "pushing"):
        assert f"data/{task}/manifest.json" in files and f"data/{task}/shard_00000.h5" in files
        assert f"ppo/{task}-numeric-seed0/snapshots/step_000001000.zip" in files
        assert f"ppo/{task}-csrl-seed0/snapshots/step_000000500.zip" in files
        for learner in ("oracle", "forgetting", "csrl"):
            assert any(f.startswith(f"encode/{learner}-seed0/task-") and f.endswith(f"-{task}.ckpt") for f in files)
    for name in (
        "eval/ppo/ppo_eval.json",
        "eval/ppo/table.md",
        "eval/ppo/learning_curves.png",
        "encode/forgetting.png",
        "encode/probe_errors.csv",
        "report.md",
        "report.html",
        "run.rrd",
    ):
        assert name in files, name
    for task in ("reaching", "pushing"):
        assert any(f.startswith(f"hyperfit/csrl-seed0/agents/{task}/snapshots/") for f in files)
    assert "hyperfit/csrl-seed0/hypernet.ckpt" in files and "eval/ratios.md" in files


GOLDEN = Path(__file__).parent / "golden" / "smoke_artefacts.json"


def test_the_smoke_run_writes_the_files_and_numbers_it_wrote_before_the_restructuring(smoke_run):
    """A change to the code changes no artefact unless it means to. tests/golden/smoke_artefacts.json holds an
    uninterrupted smoke run (``python -m tests.artefacts RUN``), rewritten only by a change that means to change
    what a run writes (the commit says so); this run was interrupted and continued, which must not change a
    number either. Numbers are compared only on a machine like the one that wrote them (the bf16 backbone's
    kernels depend on the processor); file names everywhere."""
    golden = json.loads(GOLDEN.read_text())
    ours = artefacts(smoke_run[0])
    assert sorted(ours) == sorted(golden["artefacts"])
    if golden["machine"] != machine():
        pytest.skip(f"numbers were recorded on {golden['machine']}, this is {machine()}")
    # numbers: the stages before the camera features. An interrupted and continued recording gives features
    # ~1e-7 off the uninterrupted ones, which PPO on the SRL latents amplifies (two uninterrupted runs agree in
    # every number)
    upstream = [name for name in golden["artefacts"] if "-numeric-" in name or name.startswith("data/")]
    assert len(upstream) >= 4
    assert differences({n: golden["artefacts"][n] for n in upstream}, {n: ours[n] for n in upstream}) == []


def test_report_holds_every_table_and_plot_and_no_placeholder(smoke_run):
    run = smoke_run[0]
    report = (run / "report.md").read_text()
    for heading in (
        "PPO agents",
        "hypernetwork continual RL",
        "continual state representation learning",
        "Configuration",
        "Timings",
        "Rerun recording",
        "Package versions",
    ):
        assert heading in report, heading
    for image in ("eval/ppo/learning_curves.png", "encode/forgetting.png", "eval/comparison.png"):
        assert f"]({image})" in report, image
    for stage in STAGES[:-1]:
        assert f"| {stage} | finished |" in report
    assert f"| numeric_steps | {SCALES['smoke'].numeric_steps:,} |" in report
    assert "| reaching | csrl |" in report and "| pushing | numeric |" in report
    for placeholder in ("TODO", "nan", "None", "{", "placeholder"):
        assert placeholder not in report, placeholder
    page = (run / "report.html").read_text()
    assert page.count("data:image/png;base64,") == report.count("![") and "<table>" in page
    before = report
    (run / "report.md").unlink()
    build_report(run)  # `vcrl report` rebuilds it from the artefacts alone
    assert (run / "report.md").read_text() == before


def test_recording_holds_camera_latent_and_metric_entities(smoke_run):
    rows = rerun_rows(smoke_run[0] / "run.rrd")
    for task in ("reaching", "pushing"):
        assert rows[f"/episode/{task}/camera"] == 251 and rows[f"/episode/{task}/latent"] == 251
        assert rows[f"/episode/{task}/metrics/distance_m"] == 250
    assert any(p.startswith("/encode/csrl-seed0/probe_error/") for p in rows)
    assert any(p.startswith("/encode/forgetting-seed0/loss/") for p in rows)
    assert any(p.startswith("/ppo/") for p in rows) and any(p.startswith("/eval/") for p in rows)


def test_a_run_of_another_scale_or_version_is_refused(smoke_run, tmp_path):
    run = smoke_run[0]
    with pytest.raises(RunError, match="holds a smoke-scale run, not demo.*--force"):
        run_pipeline(run, "demo", progress=False, echo=lambda _: None)
    manifest = json.loads((run / "pipeline.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / "pipeline.json").write_text(json.dumps(manifest | {"vcrl_version": "0.0.1"}))
    with pytest.raises(RunError, match="was made by vcrl 0.0.1"):
        run_pipeline(other, "smoke", progress=False, echo=lambda _: None)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(RunError, match="not empty and was not made by `vcrl run`"):
        run_pipeline(tmp_path / "mine", "smoke", progress=False, echo=lambda _: None)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    proc = subprocess.run(
        VCRL + ["run", "--scale", "huge", "--run", str(tmp_path / "x")], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "'huge' is not one of" in proc.stderr


def test_a_full_disk_keeps_the_last_good_file_and_names_the_problem(smoke_run, monkeypatch, capsys):
    """A write that fails with ENOSPC (a temporary file on /dev/full) leaves the previous report in
    place, no partial file behind, and a one-line error."""
    import os

    from vcrl import cli

    run = smoke_run[0]
    before = (run / "report.md").read_text()
    partial = run / f".report.md.partial-{os.getpid()}.md"  # atomic_path's temporary name in this process
    partial.symlink_to("/dev/full")
    monkeypatch.setattr(sys, "argv", ["vcrl", "report", str(run)])
    with pytest.raises(SystemExit) as exit_:
        cli.run(hard_exit=False)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no room to write (No space left on device")
    assert "run the same command again" in err[0]
    assert (run / "report.md").read_text() == before and not partial.exists() and not partial.is_symlink()


@pytest.mark.parametrize(
    "name, command, remedy",
    [
        ("eval/ppo/cache.json", ["eval", "--run"], "delete it: the scores it held are computed again"),
        ("eval/cl_metrics.json", ["report"], "run `vcrl eval --run RUN` again"),
        (
            "data/reaching/manifest.json",
            ["features", "--task", "reaching", "--backbone", "densenet121", "--run"],
            "record it again with `vcrl record --task reaching --run RUN --force`",
        ),
    ],
)
def test_a_corrupt_file_of_a_run_is_named_in_one_line_with_what_to_do(
    smoke_run, monkeypatch, capsys, name, command, remedy
):
    """A file cut short (a copy that stopped, a disk's error) is named with what to do, and nothing is written."""
    from vcrl import cli

    run = smoke_run[0]
    path, report = run / name, (run / "report.md").read_text()
    kept = path.read_bytes()
    path.write_bytes(kept[: len(kept) // 2])
    try:
        monkeypatch.setattr(sys, "argv", ["vcrl", *command, str(run)])
        with pytest.raises(SystemExit) as exit_:
            cli.run(hard_exit=False)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1, err
        assert err[0].startswith(f"error: {path} is corrupt (") and remedy.replace("RUN", str(run)) in err[0]
        assert (run / "report.md").read_text() == report
    finally:
        path.write_bytes(kept)


@pytest.mark.parametrize("verbose", [False, True])
def test_lightning_banners_reach_the_terminal_only_when_asked(verbose):
    """`vcrl run` quiets Lightning's INFO lines (GPU/TPU banners, tips) unless --verbose, and hides the
    per-epoch bars of the inner fits with them; a fit's warnings still show."""
    code = (
        "import torch, lightning.pytorch as pl\n"
        "from vcrl.parallel import quiet_lightning\nfrom vcrl.stages import StageContext\n"
        f"verbose = {verbose}\n"
        "if not verbose: quiet_lightning()\n"
        "class M(pl.LightningModule):\n"
        "    def __init__(self): super().__init__(); self.w = torch.nn.Parameter(torch.zeros(1))\n"
        "    def training_step(self, batch, i): return (self.w - 1).pow(2).sum()\n"
        "    def configure_optimizers(self): return torch.optim.SGD(self.parameters(), 0.1)\n"
        "ctx = StageContext('cpu', progress=True, verbose=verbose)\n"
        "trainer = pl.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_model_summary=False,\n"
        "                     enable_progress_bar=ctx.fit_progress)\n"
        "trainer.fit(M(), train_dataloaders=[0, 1])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    printed = done.stdout + done.stderr
    assert ("GPU available" in printed) == verbose and ("Epoch 0" in printed) == verbose


def test_a_task_sequence_naming_an_unknown_task_or_none_is_a_one_line_error_before_anything_runs(tmp_path):
    run = tmp_path / "run"
    for tasks, message in (("reaching,lifting", "unknown task 'lifting' in --tasks"), (",", "--tasks names no task")):
        done = subprocess.run(
            VCRL + ["run", "--scale", "smoke", "--tasks", tasks, "--run", str(run)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode != 0 and message in done.stderr and done.stderr.strip().count("\n") == 0
        assert not run.exists()  # nothing was written


@pytest.mark.slow
def test_a_three_task_smoke_sequence_runs_every_stage_and_scores_three_by_three_matrices(tmp_path):
    """Record, encode, hyperfit and eval over a three-task sequence, reaching -> pushing -> pressing."""
    run = tmp_path / "run"
    tasks = ["reaching", "pushing", "pressing"]
    done = subprocess.run(
        VCRL + ["run", "--scale", "smoke", "--tasks", ",".join(tasks), "--run", str(run), "--quiet"],
        capture_output=True,
        text=True,
        timeout=3000,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    for k, task in enumerate(tasks):
        assert (run / "data" / task / "manifest.json").is_file()
        for learner in ("oracle", "forgetting", "csrl"):
            assert (run / "encode" / f"{learner}-seed0" / f"task-{k}-{task}.ckpt").is_file()
        assert (run / "hyperfit" / "csrl-seed0" / "after_task" / f"{k}.pt").is_file()
    metrics = json.loads((run / "eval" / "cl_metrics.json").read_text())
    for learner in ("oracle", "forgetting", "csrl"):
        entry = metrics["srl"][learner]
        assert entry["tasks"] == tasks and len(entry["matrix"]) == 3 and len(entry["forgetting"]) == 3
        assert all(entry["matrix"][k][i] is not None for k in range(3) for i in range(k + 1))
    distance = metrics["hypernetwork"]["distance"]["csrl"]
    assert distance["tasks"] == tasks and distance["matrix"][2][0] is not None
    report = (run / "report.md").read_text()
    assert "reaching → pushing → pressing" in report


@pytest.mark.slow
def test_ctrl_c_at_random_moments_always_stops_the_run_in_one_line_and_the_run_still_finishes(tmp_path):
    """Six Ctrl-Cs into one smoke run, each at a random moment of its first minute (whatever runs then: an import, a
    world being built, a PPO update, a shard being written): every one ends that attempt with the one-line message
    and exit status 130, and the run then finishes from what the attempts left."""
    import random

    run = tmp_path / "run"
    args = VCRL + ["run", "--scale", "smoke", "--run", str(run), "--quiet"]
    moments = random.Random(0).sample(range(0, 60_000, 250), 6)  # ms after the attempt writes its manifest
    manifest = run / "pipeline.json"
    for attempt, moment in enumerate(moments):
        before = manifest.stat().st_mtime_ns if manifest.is_file() else None
        proc = start_as_in_a_terminal(args)
        started = time.time()
        while proc.poll() is None and time.time() < started + 300:  # until the attempt has started a stage
            if manifest.is_file() and manifest.stat().st_mtime_ns != before:
                break
            time.sleep(0.05)
        time.sleep(moment / 1000)
        assert proc.poll() is None, f"attempt {attempt} ended before its Ctrl-C at {moment} ms: {proc.communicate()}"
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"attempt {attempt}: the Ctrl-C at {moment} ms was not acted on within 120 s")
        where = f"attempt {attempt}, Ctrl-C at {moment} ms: exit status {proc.returncode}, stderr {err[-2000:]!r}"
        assert proc.returncode == 130 and "run the same command again to continue" in err, where
        assert "Traceback" not in err and err.strip().count("\n") == 0, where
        json.loads(manifest.read_text())  # written whole, never half
    done = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    stages = json.loads(manifest.read_text())["stages"]
    assert [stages[s]["status"] for s in STAGES] == ["finished"] * len(STAGES)
