"""`vcrl ppo` and `vcrl eval`: the study's network, a tiny run end to end, resume, bad input."""

import csv
import json
import math
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from stable_baselines3 import PPO

from tests.conftest import WideEnv
from vcrl.agents import ExponentialDecay
from vcrl.checkpoints import RunError
from vcrl.cli import main
from vcrl.continual_ppo import SequenceConfig
from vcrl.models.policy import StudyActorCritic, parameter_count
from vcrl.ppo import PPOConfig, train_ppo
from vcrl.run_dir import RunDir, snapshots
from vcrl.scoring import EvalConfig, evaluate_run

TINY = dict(task="reaching", steps=2_000, num_envs=4, snapshot_every=1_000)  # 2 rollouts of 4 x 250


@pytest.mark.parametrize("width, expected", [(32, 115_719), (1024, 369_671), (128, 140_295)])
def test_actor_critic_has_the_study_parameter_count(width, expected):
    policy = StudyActorCritic(
        gym.spaces.Box(-1, 1, (width,), np.float32), gym.spaces.Box(-1, 1, (3,), np.float32), lambda _: 1e-3
    )
    assert parameter_count(policy) == expected
    latent_pi, latent_vf = policy.mlp_extractor(torch.zeros(5, width))
    assert latent_pi.shape == latent_vf.shape == (5, 64)


def test_learning_rate_decays_exponentially_with_factor_5():
    schedule = ExponentialDecay()
    assert schedule(1.0) == pytest.approx(1e-3)
    assert schedule(0.5) == pytest.approx(1e-3 * math.exp(-2.5))
    assert schedule(0.0) == pytest.approx(1e-3 * math.exp(-5))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    directory = train_ppo(run, PPOConfig(**TINY), progress=False)
    return run, directory


def test_tiny_run_writes_snapshots_manifest_and_logs(tiny_run):
    run, directory = tiny_run
    assert [step for step, _ in snapshots(directory)] == [0, 1_000, 2_000]
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["status"] == "finished" and manifest["num_timesteps"] == 2_000
    assert manifest["config"]["hyperparameters"]["batch_size"] == 250
    with open(directory / "logs" / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and "rollout/mean_distance_m" in rows[0]
    model = PPO.load(snapshots(directory)[-1][1], device="cpu")  # loadable by SB3 itself
    assert (model.n_steps, model.batch_size, model.n_epochs, model.max_grad_norm) == (250, 250, 10, 0.5)
    # the plain state_dict matches the policy of the zip: the hypernetwork's input later
    state = torch.load(snapshots(directory)[-1][1].with_suffix(".pt"))
    for name, tensor in model.policy.state_dict().items():
        torch.testing.assert_close(state[name], tensor)
    first = torch.load(snapshots(directory)[0][1].with_suffix(".pt"))
    assert not torch.equal(first["mlp_extractor.shared.0.weight"], state["mlp_extractor.shared.0.weight"])  # it trained


def test_eval_scores_every_snapshot_and_writes_its_files(tiny_run):
    run, directory = tiny_run
    report = evaluate_run(run, EvalConfig(episodes=4), progress=False)
    out = run / "eval" / "ppo"
    rows = list(csv.DictReader(open(out / "ppo_eval.csv")))
    assert [int(r["step"]) for r in rows] == [0, 1_000, 2_000]
    final = report["final"][0]
    assert final["task"] == "reaching" and final["step"] == 2_000 and 0 < final["mean_distance_m"] < 2
    assert 0.8 < report["random"]["reaching"]["mean_distance_m"] < 1.4  # uniform actions stay far
    assert json.loads((out / "ppo_eval.json").read_text())["final"] == report["final"]
    assert (out / "learning_curves.png").stat().st_size > 10_000
    assert "| reaching | numeric | 1 | 2,000 |" in (out / "table.md").read_text()
    again = evaluate_run(run, EvalConfig(episodes=4), progress=False)  # cached: same numbers
    assert again["final"] == report["final"]


def test_a_run_moved_or_copied_is_not_scored_again(tiny_run, tmp_path, monkeypatch):
    """Scores are cached by each snapshot's path inside the run and its content: a run copied with its files'
    times (``cp -a``) or without them (``cp -r``, ``scp``) takes its scores from the cache, and so does a cache an
    older vcrl keyed by absolute paths and files' times; a snapshot whose content changed is scored again."""
    import shutil

    import vcrl.scoring

    run, directory = tiny_run
    before = evaluate_run(run, EvalConfig(episodes=4), progress=False)
    moved, copied, older = tmp_path / "moved", tmp_path / "copied", tmp_path / "older"
    shutil.copytree(run, moved)  # copy2: the files' times come along
    shutil.copytree(run, copied, copy_function=shutil.copyfile)  # new times
    shutil.copytree(run, older)
    cache_path = older / "eval" / "ppo" / "cache.json"
    cache = json.loads(cache_path.read_text())
    assert any(key.startswith("ppo/") for key in cache) and not any(str(tmp_path) in key for key in cache)

    def as_older_vcrl(key):  # absolute path, size, time
        if key.startswith("random|"):
            return key
        path, size, _, *rest = key.split("|")
        return "|".join([f"{older.resolve()}/{path}", size, str((older / path).stat().st_mtime_ns), *rest])

    cache_path.write_text(json.dumps({as_older_vcrl(key): value for key, value in cache.items()}))

    def scored_again(*args, **kwargs):
        raise AssertionError("a snapshot was scored again")

    with monkeypatch.context() as patch:
        patch.setattr(vcrl.scoring, "evaluate_snapshot", scored_again)
        for copy in (moved, copied, older):
            assert evaluate_run(copy, EvalConfig(episodes=4), progress=False)["final"] == before["final"]
    changed = copied / directory.relative_to(run) / "snapshots" / snapshots(directory)[-1][1].name
    shutil.copyfile(snapshots(directory)[0][1], changed)  # the final snapshot now holds the first one's weights
    again = evaluate_run(copied, EvalConfig(episodes=4), progress=False)
    first = before["curves"]["reaching|numeric"][0]
    assert first["step"] == 0 and first["mean_distance_m"] != before["final"][0]["mean_distance_m"]
    assert again["final"][0]["mean_distance_m"] == first["mean_distance_m"]


def test_existing_agent_is_never_overwritten_without_force(tiny_run):
    run, directory = tiny_run
    before = {p: p.stat().st_mtime_ns for p in directory.rglob("*.zip")}
    with pytest.raises(RunError, match="already holds an agent: pass --resume .* or --force"):
        train_ppo(run, PPOConfig(**TINY), progress=False)
    with pytest.raises(RunError, match="another configuration"):
        train_ppo(run, PPOConfig(**(TINY | {"steps": 3_000})), resume=True, progress=False)
    assert {p: p.stat().st_mtime_ns for p in directory.rglob("*.zip")} == before


def test_killed_run_resumes_from_its_last_snapshot(tmp_path):
    args = [
        sys.executable,
        "-m",
        "vcrl.cli",
        "ppo",
        "--task",
        "pushing",
        "--steps",
        "4000",
        "--num-envs",
        "4",
        "--snapshot-every",
        "1000",
        "--run",
        str(tmp_path),
        "--quiet",
        "--device",
        "cpu",
    ]
    directory = RunDir(tmp_path).agent("pushing", "numeric", 0)
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    while not any(step == 1_000 for step, _ in snapshots(directory)) and time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    taken = [step for step, _ in snapshots(directory)]
    assert 1_000 in taken and 4_000 not in taken
    assert json.loads((directory / "manifest.json").read_text())["status"] == "running"
    # what a kill in the middle of a snapshot can leave: a temporary file of the dead writer, and (before the
    # weights were written first) a zip whose .pt never came
    dead = subprocess.Popen(["true"])
    dead.wait()
    newest = snapshots(directory)[-1][1]
    (newest.parent / f".step_000009000.pt.partial-{dead.pid}.pt").write_bytes(b"cut")
    newest.with_suffix(".pt").unlink()

    assert subprocess.run(args, capture_output=True, text=True).returncode == 2  # refuses to overwrite
    done = subprocess.run(args + ["--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert [step for step, _ in snapshots(directory)] == [0, 1_000, 2_000, 3_000, 4_000]
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["status"] == "finished" and manifest["num_timesteps"] == 4_000
    assert not list(directory.rglob(".*partial*"))
    assert all(path.with_suffix(".pt").is_file() for _, path in snapshots(directory))


def test_bad_ppo_options_give_one_line_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(
        main, ["ppo", "--task", "reaching", "--steps", "500", "--num-envs", "4", "--run", str(tmp_path)]
    )
    assert isinstance(
        result.exception, RunError
    ) and "smaller than one rollout (4 instances x 250 steps = 1000)" in str(result.exception)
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
            "1500",
            "--run",
            str(tmp_path),
        ],
    )
    assert "must be a positive multiple of one rollout (1000 steps)" in str(result.exception)
    result = runner.invoke(main, ["ppo", "--task", "stacking"])
    assert result.exit_code == 2 and "'stacking' is not one of" in result.output
    result = runner.invoke(main, ["ppo", "--task", "reaching", "--obs", "pixels"])
    assert result.exit_code == 2 and "Invalid value for '--obs': 'pixels'" in result.output
    result = runner.invoke(main, ["ppo", "--task", "reaching", "--resume", "--run", str(tmp_path)])
    assert "nothing to resume" in str(result.exception)


def test_eval_refuses_a_directory_that_is_not_a_run(tmp_path):
    with pytest.raises(RunError, match="holds no PPO agents"):
        evaluate_run(tmp_path, EvalConfig(episodes=2), progress=False)


def test_eval_refuses_a_task_or_input_the_run_does_not_have(tiny_run):
    run, _ = tiny_run
    with pytest.raises(RunError, match="has no agents with task pushing \\(it has reaching\\)"):
        evaluate_run(run, EvalConfig(episodes=2, tasks=["pushing"]), progress=False)
    with pytest.raises(RunError, match="has no agents with obs csrl \\(it has numeric\\)"):
        evaluate_run(run, EvalConfig(episodes=2, obs=["csrl"]), progress=False)


def test_the_evaluation_lists_a_runs_tasks_in_the_order_it_was_given(tmp_path):
    """A run of reaching -> pressing -> pushing_out -> pulling_in lists its tasks in that order in the PPO table, the
    learning curves and the comparison tables, not in the registry's (which puts pulling_in before pushing_out); a
    run made stage by stage, or whose run manifest cannot be read, in the registry's."""
    from vcrl.checkpoints import write_json
    from vcrl.run_dir import RunDir
    from vcrl.scoring.tables import aggregate, comparison

    sequence = ["reaching", "pressing", "pushing_out", "pulling_in"]
    run = RunDir(tmp_path)
    assert run.task_sequence() == []
    write_json(run.pipeline_manifest, {"config": {"tasks": sequence + ["reaching"]}})  # a task may come back
    assert run.task_sequence() == sequence
    rows = [
        {"task": task, "obs": "numeric", "seed": 0, "step": step, "mean_distance_m": 0.1}
        | {"success_rate": 1.0, "mean_return": 1.0}
        for task in sorted(sequence)
        for step in (0, 100)
    ]
    floors = {task: {"mean_distance_m": 1.0} for task in sequence}
    report = aggregate(rows, floors, 4, 0, run.task_sequence())
    assert [r["task"] for r in report["final"]] == sequence
    assert [key.split("|")[0] for key in report["curves"]] == sequence
    assert list(comparison(report, [], run.task_sequence())["ratios"]) == sequence
    registry = ["reaching", "pressing", "pulling_in", "pushing_out"]
    assert [r["task"] for r in aggregate(rows, floors, 4, 0)["final"]] == registry
    run.pipeline_manifest.write_text("{ not json")
    assert run.task_sequence() == []


def test_eval_names_a_corrupt_or_foreign_snapshot(tiny_run, tmp_path):
    import shutil

    run, directory = tiny_run
    copy = tmp_path / "run"
    shutil.copytree(run / "ppo", copy / "ppo")
    victim = snapshots(RunDir(copy).agent("reaching", "numeric", 0))[1][1]
    victim.write_bytes(victim.read_bytes()[:300])  # truncated
    with pytest.raises(RunError, match=f"{victim.name} is not a readable PPO snapshot"):
        evaluate_run(copy, EvalConfig(episodes=2), progress=False)

    foreign = snapshots(RunDir(copy).agent("reaching", "numeric", 0))[2][1]
    wide = PPO(StudyActorCritic, WideEnv(), n_steps=8, batch_size=8, device="cpu")
    wide.save(foreign)
    victim.unlink()
    with pytest.raises(RunError, match="expects observations of shape \\(40,\\).*belongs to another agent"):
        evaluate_run(copy, EvalConfig(episodes=2), progress=False)


@pytest.mark.slow
def test_numeric_reaching_agent_beats_the_random_agent_by_far(tmp_path):
    train_ppo(tmp_path, PPOConfig(task="reaching", steps=300_000, snapshot_every=100_000), progress=False)
    report = evaluate_run(tmp_path, EvalConfig(episodes=100), progress=False)
    final, floor = report["final"][0], report["random"]["reaching"]["mean_distance_m"]
    print(f"reaching after 300k steps: {final['mean_distance_m']:.3f} m vs random {floor:.3f} m")
    assert final["mean_distance_m"] < 0.5 * floor


def test_the_initial_log_std_is_the_tasks_own_unless_given_and_recorded_where_not_sb3s(tmp_path):
    import torch

    from vcrl.agents import load_snapshot

    config = PPOConfig(task="reaching", steps=250, num_envs=1, snapshot_every=250, device="cpu", log_std_init=-1.0)
    directory = train_ppo(tmp_path, config, progress=False)
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["config"]["log_std_init"] == -1.0
    first = load_snapshot(snapshots(directory)[0][1])
    assert torch.allclose(first.policy.log_std, torch.full((3,), -1.0))
    assert "log_std_init" not in PPOConfig(task="reaching").record()  # reaching has none of its own: SB3's 0
    box = train_ppo(tmp_path, PPOConfig(task="pushing_out", steps=250, num_envs=1, snapshot_every=250), progress=False)
    assert json.loads((box / "manifest.json").read_text())["config"]["log_std_init"] == -1.0  # the task's own
    assert torch.allclose(load_snapshot(snapshots(box)[0][1]).policy.log_std, torch.full((3,), -1.0))
    assert PPOConfig(task="pushing_out", log_std_init=0.0).record()["log_std_init"] == 0.0  # given: it wins
    # a sequence: a log-std per position, each its task's own (SB3's 0 where it has none), or every one given
    assert SequenceConfig(tasks=["pulling_in", "reaching", "pushing_out"]).position_log_stds == [-1.0, 0.0, -1.0]
    assert SequenceConfig(tasks=["reaching", "pulling_in"], log_std_init=-0.5).position_log_stds == [-0.5, -0.5]
    assert not PPOConfig(task="reaching").same_run_as(manifest["config"])
    from vcrl.ppo import agent_status
    from vcrl.stages import PARTIAL

    # the box tasks' definitions changed (Task.version 2): their manifests say which version they were made with,
    # the study's tasks' manifests stay as they were (version 1)
    box_manifest = json.loads((box / "manifest.json").read_text())
    assert box_manifest["config"]["task_version"] == 2 and "task_version" not in manifest["config"]
    stale = box_manifest | {"config": {k: v for k, v in box_manifest["config"].items() if k != "task_version"}}
    stale["status"] = "running"
    (box / "manifest.json").write_text(json.dumps(stale))  # an agent made before pushing out's version 2
    before = sorted(p.name for p in (box / "snapshots").iterdir())
    config = PPOConfig(task="pushing_out", steps=500, num_envs=1, snapshot_every=250)
    assert agent_status(tmp_path, config) == PARTIAL  # a sweep or vcrl run trains it again
    with pytest.raises(RunError, match="was made with version 1 of the pushing_out task, which is at version 2 now"):
        train_ppo(tmp_path, config, resume=True, progress=False)
    assert sorted(p.name for p in (box / "snapshots").iterdir()) == before
    sequence = SequenceConfig(tasks=["reaching", "pulling_in"])
    assert sequence.task_versions == [1, 2] and sequence.same_run_as(sequence.record()) is None
    older = {k: v for k, v in sequence.record().items() if k != "task_versions"}  # made before tasks had versions
    assert "was made with version 1 of the pulling_in task" in sequence.same_run_as(older)
