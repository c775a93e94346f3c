"""`vcrl encode`: the three learners over reaching -> pushing, checkpoints, forgetting, bad input."""

import csv
import json

import numpy as np
import pytest
import torch

from tests.conftest import TASKS, rerun_rows
from vcrl.checkpoints import RunError
from vcrl.encode import EncodeConfig, TaskData, config_for_scale, load_encoder, train_encoders
from vcrl.models.learners import load_learner
from vcrl.models.srl import InverseModel, RewardModel, srl_loss
from vcrl.run_dir import RunDir


def test_every_learner_leaves_a_checkpoint_per_task_and_probe_curves(encoded):
    run, out = encoded
    for learner in ("oracle", "forgetting", "csrl"):
        for k, task in enumerate(TASKS):
            assert RunDir(run).encoder_checkpoint(learner, 0, k, task).is_file()
    lines = (out / "probe_errors.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert {"learner", "eval_task", "iteration", "ee_pos_x_m", "object_dir_z", "mean_abs_error"} <= set(header)
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    # reaching's probe is scored through the pushing phase too: that is the forgetting curve
    assert any(r["training_task"] == "pushing" and r["eval_task"] == "reaching" for r in rows)
    assert (out / "forgetting.png").stat().st_size > 10_000
    # the states are normalised to [-1, 1]: a probe that reads the latent errs well below 1 (fed raw latents
    # it stayed at 2-13), and it learns through its task; the manifest keeps the mean-state error for scale
    reference = json.loads((out / "manifest.json").read_text())["probe_reference"]
    assert set(reference) == set(TASKS) and all(0 < e["mean_abs_error"] < 0.5 for e in reference.values())
    assert max(float(r["mean_abs_error"]) for r in rows) < 0.5
    for learner in ("oracle", "forgetting", "csrl"):
        for task in TASKS:
            own = sorted(
                (r for r in rows if r["learner"] == learner and r["training_task"] == task == r["eval_task"]),
                key=lambda r: int(r["order"]),
            )
            assert float(own[-1]["mean_abs_error"]) < float(own[0]["mean_abs_error"]), (learner, task)


def test_probe_errors_latents_and_losses_stream_to_rerun(encoded):
    run, _ = encoded
    rows = rerun_rows(run / "encode.rrd")
    for learner in ("oracle", "forgetting", "csrl"):
        assert (
            rows[f"/encode/{learner}-seed0/probe_error/reaching"]
            > rows[f"/encode/{learner}-seed0/probe_error/pushing"]
            > 0
        )
        assert rows[f"/encode/{learner}-seed0/latents/reaching"] > 0
    assert any("/loss/pushing/inverse" in path for path in rows)


def test_checkpoint_reloads_alone_and_gives_identical_latents(encoded):
    run, _ = encoded
    data = TaskData.load(run, "reaching")
    for learner in ("oracle", "csrl"):
        path = RunDir(run).encoder_checkpoint(learner, 0, 1, "pushing")
        encode = load_encoder(path)
        again = load_learner(path)
        features, prev_action = data.val["features"][:50], data.val["prev_action"][:50]
        latent = encode(features.numpy(), prev_action.numpy(), "reaching")
        assert latent.shape == (50, 128)
        with torch.no_grad():
            np.testing.assert_array_equal(latent, again.encode(features, prev_action, "reaching").numpy())


def test_csrl_keeps_its_reaching_encoder_while_the_forgetting_model_drifts(encoded):
    run, _ = encoded
    data = TaskData.load(run, "reaching")
    features, prev_action = data.val["features"], data.val["prev_action"]
    drift = {}
    for learner in ("forgetting", "csrl"):
        before, after = (
            load_learner(RunDir(run).encoder_checkpoint(learner, 0, 0, "reaching")),
            load_learner(RunDir(run).encoder_checkpoint(learner, 0, 1, "pushing")),
        )
        with torch.no_grad():
            w0 = torch.cat([w.flatten() for w in before.encoder_weights("reaching")])
            w1 = torch.cat([w.flatten() for w in after.encoder_weights("reaching")])
            z0, z1 = before.encode(features, prev_action, "reaching"), after.encode(features, prev_action, "reaching")
        drift[learner] = ((w1 - w0).norm() / w0.norm()).item(), ((z1 - z0).norm() / z0.norm()).item()
    weight_ratio = drift["csrl"][0] / drift["forgetting"][0]
    latent_ratio = drift["csrl"][1] / drift["forgetting"][1]
    print(
        f"reaching encoder drift after pushing, csrl / forgetting: weights {weight_ratio:.4f}, latents "
        f"{latent_ratio:.4f}"
    )
    assert weight_ratio < 0.3 and latent_ratio < 0.3  # well below 1: at least 3x closer


def test_finished_tasks_are_not_trained_again(encoded):
    run, _ = encoded
    path = RunDir(run).encoder_checkpoint("csrl", 0, 1, "pushing")
    stamp = path.stat().st_mtime_ns
    # summary=False: the shared run's probe_errors.csv and manifest stay those of all three learners
    train_encoders(run, EncodeConfig(learners=["csrl"], tasks=TASKS, seeds=1, epochs=3), progress=False, summary=False)
    assert path.stat().st_mtime_ns == stamp


def test_a_task_after_one_finished_before_trains_in_training_mode(encoded, tmp_path):
    """A run stopped between two tasks goes on from the first task's checkpoint, loaded for evaluation: the next
    task must train it in training mode (Lightning no longer switches it, and says so in a warning)."""
    import shutil
    import warnings

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    shutil.copytree(run / "encode", tmp_path / "encode")
    second = RunDir(tmp_path).encoder_checkpoint("forgetting", 0, 1, "pushing")
    second.unlink()
    second.with_suffix(".probe.json").unlink(missing_ok=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        config = EncodeConfig(learners=["forgetting"], tasks=TASKS, seeds=1, epochs=3)
        train_encoders(tmp_path, config, progress=False, summary=False)
    assert second.is_file()
    assert not [str(w.message) for w in caught if "eval mode" in str(w.message)]


@pytest.mark.slow  # ~100 s: CSRL killed and continued; the fast suite's Ctrl-C test (test_cli_errors) resumes encode
def test_interrupted_task_resumes_from_its_last_epoch(encoded, tmp_path):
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
        "--learner",
        "csrl",
        "--epochs",
        "4",
        "--checkpoint-minutes",
        "0",
        "--quiet",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last = RunDir(tmp_path).encoder_checkpoint("csrl", 0, 0, "reaching").with_suffix(".partial") / "last.ckpt"
    deadline = time.time() + 300
    while not last.is_file() and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    epoch_at_kill = torch.load(last, weights_only=False)["epoch"]
    assert not RunDir(tmp_path).encoder_checkpoint("csrl", 0, 0, "reaching").exists()
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    final = torch.load(RunDir(tmp_path).encoder_checkpoint("csrl", 0, 1, "pushing"), weights_only=False)
    first = torch.load(RunDir(tmp_path).encoder_checkpoint("csrl", 0, 0, "reaching"), weights_only=False)
    assert epoch_at_kill < 4 and first["epoch"] == 4 and final["epoch"] == 4  # the reaching phase went on, not over
    assert not last.parent.exists()  # the partial checkpoint is cleaned up once the task is done
    rows = json.loads(
        RunDir(tmp_path).encoder_checkpoint("csrl", 0, 1, "pushing").with_suffix(".probe.json").read_text()
    )
    assert rows and all(r["training_task"] == "pushing" for r in rows)


def test_bad_encode_input_is_named(encoded):
    run, _ = encoded
    encode = load_encoder(RunDir(run).encoder_checkpoint("oracle", 0, 0, "reaching"))
    with pytest.raises(ValueError, match="trained on 1280-d features"):
        encode(np.zeros((2, 1024), np.float32), np.zeros((2, 3), np.float32), "reaching")
    with pytest.raises(ValueError, match="knows the tasks \\['reaching', 'pushing'\\], not 'stacking'"):
        encode(np.zeros((2, 1280), np.float32), np.zeros((2, 3), np.float32), "stacking")
    with pytest.raises(RunError, match="unknown --learner 'lwf': choose from oracle, forgetting, csrl, ewc, si, "):
        train_encoders(run, EncodeConfig(learners=["lwf"], tasks=TASKS))
    with pytest.raises(RunError, match="no dataset for pushing"):
        train_encoders(run / "elsewhere", EncodeConfig(learners=["oracle"], tasks=["pushing"]))
    with pytest.raises(
        RunError, match="holds a learner of the task sequence reaching -> pushing, not pushing -> reaching"
    ):
        train_encoders(run, EncodeConfig(learners=["csrl"], tasks=["pushing", "reaching"], epochs=1), progress=False)


def test_nan_in_a_batch_stops_with_the_term_that_produced_it():
    s = torch.zeros(4, 128)
    pairs = {k: (torch.tensor([0]), torch.tensor([1])) for k in ("random", "same_action", "same_action_other_reward")}
    reward = torch.tensor([0.0, float("nan"), 0.0, 0.0])
    with pytest.raises(FloatingPointError, match="'reward' is nan"):
        srl_loss(s, s + 1, torch.zeros(4, 3), reward, InverseModel(), RewardModel(), pairs)


def test_nan_in_a_recorded_reward_stops_training_naming_the_step_and_term(encoded, tmp_path):
    import shutil
    import subprocess
    import sys

    import h5py

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    with h5py.File(tmp_path / "data" / "reaching" / "shard_00000.h5", "r+") as f:
        rewards = f["rewards"][...]
        rewards[np.flatnonzero(~f["validation"][...])[0], 7] = np.nan  # in the training split
        f["rewards"][...] = rewards
    with pytest.raises(
        FloatingPointError, match=r"reaching step 0 \(epoch 0, batch 0\): the SRL loss term '\w+' is nan"
    ):
        train_encoders(tmp_path, EncodeConfig(learners=["oracle"], tasks=["reaching"], epochs=1), progress=False)
    done = subprocess.run(
        [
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
            "1",
            "--quiet",
        ],
        check=False,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and done.stderr.strip().count("\n") == 0, done.stderr[-2000:]
    assert "reaching step 0" in done.stderr and "is nan" in done.stderr
    assert not RunDir(tmp_path).encoder_checkpoint("oracle", 0, 0, "reaching").exists()


def test_a_dataset_without_same_action_pairs_is_refused_with_how_to_record_one(encoded, tmp_path):
    import shutil

    import h5py

    from vcrl.dataset import DatasetError

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    with h5py.File(
        tmp_path / "data" / "reaching" / "shard_00000.h5", "r+"
    ) as f:  # as if no instance had copied another
        source = f["action_source"][...]
        source[...] = np.arange(source.shape[0])[:, None]
        f["action_source"][...] = source
    with pytest.raises(
        DatasetError, match="has no same-action pairs in its training split: record it with `vcrl record`"
    ):
        train_encoders(tmp_path, EncodeConfig(learners=["csrl"], tasks=["reaching"], epochs=1), progress=False)
    assert not (tmp_path / "encode").exists()


def test_the_accelerator_asked_for_is_the_one_recorded_with_the_loss_version(encoded):
    from vcrl.models.srl import LOSS_VERSION

    run, out = encoded
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["accelerator"] == manifest["accelerator"] == "cpu"  # the fixture's EncodeConfig()
    assert manifest["trained_on"] == ["cpu"] and manifest["loss_version"] == LOSS_VERSION
    assert manifest["config"]["learners"] == ["oracle", "forgetting", "csrl"] and manifest["config"]["epochs"] == 3
    with open(out / "probe_errors.csv", newline="") as f:
        assert {r["device"] for r in csv.DictReader(f)} == {"cpu"}  # the torch device each phase trained on
    checkpoint = torch.load(
        RunDir(run).encoder_checkpoint("oracle", 0, 1, "pushing"), map_location="cpu", mmap=True, weights_only=True
    )
    assert checkpoint["hyper_parameters"]["loss_version"] == LOSS_VERSION


def test_run_and_sweep_train_the_srl_learners_on_the_device_of_the_run(tmp_path, monkeypatch):
    import vcrl.encode
    from vcrl import sweep
    from vcrl.encode import STAGE
    from vcrl.run_dir import RunDir
    from vcrl.scales import SCALES
    from vcrl.stages import StageContext

    assert config_for_scale(SCALES["demo"], "cuda").accelerator == "gpu"
    assert config_for_scale(SCALES["demo"], "cpu").accelerator == "cpu"
    demo = config_for_scale(SCALES["demo"], "cuda")
    assert (demo.epochs, demo.seeds, demo.tasks) == (5, 1, ["reaching", "pushing"])
    with pytest.raises(RunError, match="unknown device 'tpu'"):
        config_for_scale(SCALES["demo"], "tpu")
    asked = []
    monkeypatch.setattr(vcrl.encode, "train_encoders", lambda run, config, **kw: asked.append((config, kw)))
    STAGE.run(RunDir(tmp_path), STAGE.config(SCALES["smoke"], "cuda"), StageContext("cuda"))  # `vcrl run --device cuda`
    job = sweep.Job("encode-csrl-seed0", "encode", {"learner": "csrl", "seed": 0}, (), 2.0, 1.0)
    sweep._run_kind(tmp_path, SCALES["smoke"], ["oracle", "csrl"], job, "cuda")  # a job given a GPU
    summary = sweep.Job("encode-summary", "encode", {"learner": "all"}, (), 2.0, 0.0)
    sweep._run_kind(tmp_path, SCALES["smoke"], ["oracle", "csrl"], summary, "cpu")
    (run_config, _), (job_config, job_kw), (summary_config, summary_kw) = asked
    assert run_config.accelerator == job_config.accelerator == "gpu" and summary_config.accelerator == "cpu"
    assert (job_config.learners, job_config.seeds, job_kw["summary"]) == (["csrl"], [0], False)
    assert (summary_config.learners, summary_config.seeds, summary_kw["summary"]) == (["oracle", "csrl"], 1, True)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"learners": []}, "--learner must name at least one learner"),
        ({"tasks": []}, "--tasks names no task"),
        ({"seeds": 0}, "--seeds must be a positive number of seeds, got 0"),
        ({"seeds": [1, 1]}, "seeds must be distinct non-negative integers"),
        ({"epochs": 0}, "--epochs must be a positive number of epochs per task, got 0"),
        ({"devices": 0}, "--devices must be a positive number of devices, got 0"),
        ({"strategy": "ring"}, "unknown --strategy 'ring': choose one of auto, ddp, ddp_spawn"),
        ({"accelerator": "tpu"}, "unknown --accelerator 'tpu': choose one of auto, cpu, gpu"),
        ({"learners": ["ewc", "ewc"]}, "--learner names a learner twice: ewc,ewc"),
        ({"options": {"ewc": {"lambda_": -1.0}}}, "--learner ewc's option lambda must be at least 0, got -1.0"),
        ({"options": {"ewc": {"gamma": 0.0}}}, "--learner ewc's option gamma must be above 0, got 0.0"),
        ({"options": {"si": {"c": -0.5}}}, "--learner si's option c must be at least 0"),
        ({"options": {"si": {"damping": 0}}}, "--learner si's option damping must be above 0, got 0"),
        ({"options": {"replay": {"points": 0}}}, "--learner replay's option points must be at least 1, got 0"),
        ({"options": {"replay": {"coef": 1}}}, "--learner replay has no option 'coef' \\(its options: points\\)"),
        ({"options": {"lifting": {}}}, "unknown --learner 'lifting'"),
    ],
)
def test_bad_encode_config_values_are_one_line_errors(tmp_path, change, message):
    with pytest.raises(RunError, match=message) as err:
        train_encoders(tmp_path, EncodeConfig(**change))
    assert "\n" not in str(err.value) and not (tmp_path / "encode").exists()


def test_encode_help_explains_every_option():
    from click.testing import CliRunner

    from vcrl.cli import encode

    result = CliRunner().invoke(encode, ["--help"], terminal_width=200)
    assert result.exit_code == 0
    for param in encode.params:
        assert param.help, param.name
        assert param.opts[0] in result.output


def test_a_checkpoint_of_an_older_loss_version_is_refused_until_force(encoded, tmp_path):
    import shutil

    from vcrl.models.srl import LOSS_VERSION

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    old = RunDir(tmp_path).encoder_checkpoint("oracle", 0, 0, "reaching")
    old.parent.mkdir(parents=True)
    checkpoint = torch.load(
        RunDir(run).encoder_checkpoint("oracle", 0, 0, "reaching"), map_location="cpu", weights_only=True
    )
    del checkpoint["hyper_parameters"]["loss_version"]  # as vcrl wrote it before the loss version
    torch.save(checkpoint, old)
    expected = (
        f"{old} was trained with SRL loss version 1 (older priors and pairs), this vcrl computes version "
        f"{LOSS_VERSION}: train it again with `vcrl encode --run {tmp_path} --learner oracle --force`"
    )
    with pytest.raises(RunError) as err:
        load_learner(old)
    assert str(err.value) == expected
    config = EncodeConfig(learners=["oracle"], tasks=["reaching"], epochs=1)
    with pytest.raises(RunError) as err:
        train_encoders(tmp_path, config, progress=False)
    assert str(err.value) == expected and old.is_file()  # nothing deleted without force
    train_encoders(tmp_path, config, progress=False, force=True)
    retrained = torch.load(old, map_location="cpu", mmap=True, weights_only=True)
    assert retrained["hyper_parameters"]["loss_version"] == LOSS_VERSION and load_learner(old).tasks == ["reaching"]


@pytest.mark.slow
def test_a_task_that_comes_back_gets_its_own_position_probe_and_matrix_column(encoded, tmp_path):
    """Reaching -> pushing -> reaching (as Continual World's CW20 repeats its tasks). The second reaching is a
    position of its own (label reaching@2): its own checkpoint, encoder and probe, scored on reaching's validation
    data, and a column of the continual-learning matrix; the first reaching's oracle encoder stays as its phase
    left it."""
    import shutil

    from vcrl.cl_metrics import run_cl_metrics

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    tasks = ["reaching", "pushing", "reaching"]
    out = train_encoders(tmp_path, EncodeConfig(learners=["oracle", "csrl"], tasks=tasks, epochs=1), progress=False)
    for learner in ("oracle", "csrl"):
        for k, task in enumerate(tasks):
            assert RunDir(tmp_path).encoder_checkpoint(learner, 0, k, task).is_file()
    with open(out / "probe_errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = [r for r in rows if r["learner"] == "oracle" and r["training_task"] == "reaching@2"]
    assert {r["eval_task"] for r in last} == {"reaching", "pushing", "reaching@2"}
    assert set(json.loads((out / "manifest.json").read_text())["probe_reference"]) == {
        "reaching",
        "pushing",
        "reaching@2",
    }

    first = load_learner(RunDir(tmp_path).encoder_checkpoint("oracle", 0, 0, "reaching"))
    final = load_learner(RunDir(tmp_path).encoder_checkpoint("oracle", 0, 2, "reaching"))
    for kept, now in zip(first.encoder_weights(0), final.encoder_weights(0)):
        torch.testing.assert_close(kept, now, rtol=0, atol=0)  # the oracle froze position 0 after its phase
    assert any(not torch.equal(a, b) for a, b in zip(final.encoder_weights(0), final.encoder_weights(2)))
    csrl = load_learner(RunDir(tmp_path).encoder_checkpoint("csrl", 0, 2, "reaching"))
    assert any(not torch.equal(a, b) for a, b in zip(csrl.encoder_weights(0), csrl.encoder_weights(2)))

    metrics = run_cl_metrics(tmp_path)["srl"]
    for learner in ("oracle", "csrl"):
        entry = metrics[learner]
        assert entry["tasks"] == ["reaching", "pushing", "reaching@2"]
        assert all(entry["matrix"][k][i] is not None for k in range(3) for i in range(k + 1))
        assert len(entry["forgetting"]) == 3


def test_a_task_checkpoints_at_an_epochs_end_once_its_minutes_have_passed(encoded, tmp_path, monkeypatch):
    """Every epoch but the last with 0 s (the task's own checkpoint follows it); with a spacing, the first epoch end
    after it, counted from the last (here a fake clock that advances 10 s a reading, one reading an epoch end and
    one after a save); none within a task shorter than it."""
    import shutil

    import lightning.pytorch as pl

    from vcrl import encode as encode_module

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    saved = []
    monkeypatch.setattr(encode_module, "_clock", lambda: float(next(clock)))
    original = pl.callbacks.ModelCheckpoint._save_checkpoint

    def counting(self, trainer, filepath):
        saved.append(trainer.current_epoch)
        return original(self, trainer, filepath)

    monkeypatch.setattr(pl.callbacks.ModelCheckpoint, "_save_checkpoint", counting)
    config = EncodeConfig(learners=["oracle"], tasks=["reaching"], epochs=6)
    for spacing, expected in ((0, [0, 1, 2, 3, 4]), (15, [1, 3]), (1e6, [])):
        saved.clear()
        clock = iter(range(0, 10_000, 10))
        train_encoders(tmp_path, config, progress=False, force=True, summary=False, checkpoint_s=spacing)
        assert saved == expected, spacing


def test_the_baselines_train_beside_the_study_learners_and_nothing_finished_is_trained_again(encoded, tmp_path):
    """ewc, si, replay and multitask added to a run whose encode stage holds the study's three: each leaves a
    checkpoint per task and probe curves, the summary holds all seven, the three are not trained again, and
    the manifest says what each keeps."""
    import shutil

    run, _ = encoded
    shutil.copytree(run / "data", tmp_path / "data")
    shutil.copytree(run / "encode", tmp_path / "encode")
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "encode").glob("*-seed0/task-*.ckpt")}
    baselines = ["ewc", "si", "replay", "multitask"]
    capped = tmp_path / "capped"  # more replay points than a dataset holds: all of it, with a warning
    shutil.copytree(run / "data", capped / "data")
    small = EncodeConfig(learners=["replay"], tasks=TASKS, epochs=1, options={"replay": {"points": 100_000}})
    with pytest.warns(
        UserWarning, match=r"replay keeps 100000 points .* than reaching's \d+ training points: it keeps all"
    ):
        out = train_encoders(capped, small, progress=False)
    every = sum(TaskData.load(capped, task).points for task in TASKS)  # each kept whole
    assert json.loads((out / "manifest.json").read_text())["kept"]["replay"]["stored_points"] == every
    out = train_encoders(
        tmp_path,
        EncodeConfig(learners=baselines, tasks=TASKS, epochs=3, options={"replay": {"points": 300}}),
        progress=False,
    )
    assert {p: p.stat().st_mtime_ns for p in before} == before  # the study's learners: loaded, not trained
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["learners"] == baselines + ["oracle", "forgetting", "csrl"]
    rows = list(csv.DictReader((out / "probe_errors.csv").open()))
    assert {r["learner"] for r in rows} == set(manifest["config"]["learners"])
    kept = manifest["kept"]
    encoder = kept["forgetting"]["parameters"]
    assert kept["oracle"]["parameters"] == 2 * encoder and kept["csrl"]["protection"] == encoder  # h*(reaching)
    assert kept["ewc"]["protection"] == kept["si"]["protection"] == 2 * encoder  # importance and anchor
    assert kept["replay"]["stored_points"] == 2 * 300 and kept["multitask"]["stored_points"] == sum(
        TaskData.load(tmp_path, t).points for t in TASKS
    )
    for name in baselines:
        first = load_learner(RunDir(tmp_path).encoder_checkpoint(name, 0, 0, "reaching"))
        last = load_learner(RunDir(tmp_path).encoder_checkpoint(name, 0, 1, "pushing"))
        assert first.hparams.learner == name
        if name in ("ewc", "si"):  # anchored at the weights after each task, importance of the first kept
            torch.testing.assert_close(first.anchor, torch.cat([w.detach().flatten() for w in first.encoder.weights]))
            assert (first.importance >= 0).all() if name == "ewc" else first.importance.abs().sum() > 0
            assert (last.importance - first.importance).abs().sum() > 0
        own = [r for r in rows if r["learner"] == name and r["training_task"] == "pushing" == r["eval_task"]]
        assert float(own[-1]["mean_abs_error"]) < float(own[0]["mean_abs_error"]), name


def test_a_damaged_checkpoint_or_probe_file_of_an_earlier_learner_is_named_in_one_line(encoded, tmp_path):
    """A summary reads the learners trained before; one whose checkpoint or probe errors were cut short (a copy
    that stopped) is named with what to do, and nothing of the run is rewritten."""
    import shutil

    run, _ = encoded
    for part in ("data", "encode"):
        shutil.copytree(run / part, tmp_path / part)
    learner = tmp_path / "encode" / "oracle-seed0"
    manifest = (tmp_path / "encode" / "manifest.json").read_text()
    config = EncodeConfig(learners=["forgetting"], tasks=TASKS, seeds=1, epochs=3)
    for name, problem in (("task-1-pushing.probe.json", "is corrupt"), ("task-1-pushing.ckpt", "is not a readable")):
        path = learner / name
        kept = path.read_bytes()
        path.write_bytes(kept[: len(kept) // 2])
        with pytest.raises(RunError, match=f"{path} {problem}.*delete it") as caught:
            train_encoders(tmp_path, config, progress=False)
        assert "\n" not in str(caught.value)
        assert (tmp_path / "encode" / "manifest.json").read_text() == manifest
        path.write_bytes(kept)
