"""The study's setting with the field's baselines beside the agent hypernetwork (``vcrl hyperfit --learner
distill...``): the step's loss for replay and joint training against its formula, where each task's batch comes
from, that a student learns its agents' actions, resume between tasks, and ``vcrl eval``'s matrices of it."""

import json

import numpy as np
import pytest
import torch

from vcrl.agents import load_student
from vcrl.checkpoints import RunError
from vcrl.distill import DistillConfig, _pool, _tasks_in_step, mse, step_loss, teacher_data
from vcrl.hyperfit import HyperfitConfig, fit_hypernetwork
from vcrl.ppo import PPOConfig, train_ppo
from vcrl.run_dir import AFTER_TASK
from vcrl.scoring import EvalConfig, evaluate_run

TASKS = ["reaching", "pressing"]


def test_replay_follows_half_the_current_loss_and_half_the_earlier_ones_mean_and_joint_the_mean_of_all():
    losses = [torch.tensor(1.0), torch.tensor(3.0), torch.tensor(8.0)]  # tasks 0, 1 and the current one, 2
    assert step_loss("distill-replay", losses).item() == pytest.approx((8.0 + (1.0 + 3.0) / 2) / 2)
    assert step_loss("distill-joint", losses).item() == pytest.approx(4.0)
    assert step_loss("distill", losses[-1:]).item() == step_loss("distill-ewc", losses[-1:]).item() == 8.0
    assert step_loss("distill-replay", losses[-1:]).item() == 8.0  # the first task has nothing to replay


def test_replay_draws_earlier_tasks_from_their_coresets_and_joint_from_all_their_states():
    coresets = [np.array([3, 5]), np.array([7])]
    replay, joint = (
        DistillConfig("numeric", TASKS, learner="distill-replay"),
        DistillConfig("numeric", TASKS, learner="distill-joint"),
    )
    assert _tasks_in_step(replay, 1) == _tasks_in_step(joint, 1) == [0, 1]
    assert _tasks_in_step(DistillConfig("numeric", TASKS), 1) == [1]
    assert _pool(replay, 0, 1, coresets).tolist() == [3, 5] and _pool(replay, 1, 1, coresets) is None
    assert _pool(joint, 0, 1, coresets) is None


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """Two tasks' numeric agents (one rollout of 4 instances each) and their evaluation."""
    from vcrl.agents import load_snapshot, save_snapshot
    from vcrl.run_dir import RunDir, snapshots

    run = tmp_path_factory.mktemp("distill")
    for task in TASKS:
        train_ppo(run, PPOConfig(task=task, steps=1000, num_envs=4, snapshot_every=1000, device="cpu"), progress=False)
        directory = RunDir(run).agent(task, "numeric", 0)
        for _, path in snapshots(directory):  # whichever the evaluation finds best is the student's teacher
            model = load_snapshot(path)
            with torch.no_grad():  # SB3 starts the action layer at gain 0.01: larger actions give the student a signal
                model.policy.action_net.weight.mul_(100.0)
            save_snapshot(model, directory)
    evaluate_run(run, EvalConfig(episodes=2), progress=False)
    return run


def test_a_distilled_student_learns_each_agents_actions_and_eval_scores_it_after_each_task(agents):
    config = HyperfitConfig(tasks=TASKS, learner="distill-joint", epochs=4, steps_per_epoch=25, teacher_instances=8)
    directory = fit_hypernetwork(agents, config, progress=False)
    assert directory.name == "numeric-distill-joint-seed0"
    manifest = json.loads((directory / "manifest.json").read_text())
    assert manifest["status"] == "finished" and [loss["task"] for loss in manifest["losses"]] == TASKS
    student, tasks = load_student(directory / AFTER_TASK / "1.pt")
    assert tasks == TASKS
    from vcrl.agents import best_agents
    from vcrl.distill import _agent_config

    for k, target in enumerate(best_agents(agents, "numeric", TASKS)):
        states, actions = teacher_data(agents, target, _agent_config(agents, target, "numeric"), k, 2, 8)
        with torch.no_grad():
            fitted = mse(student.policy, states, actions).item()
            spread = torch.mean((actions - actions.mean(0)) ** 2).item()  # the best constant action's error
        assert actions.abs().mean() > 0.05 and fitted < 0.1 * spread, (k, fitted, spread)
    evaluate_run(agents, EvalConfig(episodes=2), progress=False)
    metrics = json.loads((agents / "eval" / "cl_metrics.json").read_text())["hypernetwork"]
    entry = metrics["distance"]["numeric-distill-joint"]
    assert entry["learner"] == "distill-joint" and entry["tasks"] == TASKS
    assert entry["matrix"][0][1] is None and all(v is not None for v in entry["matrix"][1])
    table = (agents / "eval" / "cl_sequence.md").read_text()
    assert "| one agent per task, distilled | distill-joint | numeric | 1 |" in table


def test_an_interrupted_distillation_resumes_at_the_task_it_stopped_in(agents):
    config = HyperfitConfig(tasks=TASKS, learner="distill-ewc", epochs=1, steps_per_epoch=5, teacher_instances=4)
    directory = fit_hypernetwork(agents, config, progress=False)
    first = torch.load(directory / AFTER_TASK / "0.pt", weights_only=True)
    (directory / AFTER_TASK / "1.pt").unlink()
    manifest = json.loads((directory / "manifest.json").read_text())
    (directory / "manifest.json").write_text(json.dumps(manifest | {"status": "running", "tasks_done": 2}))
    fit_hypernetwork(agents, config, progress=False)
    again = json.loads((directory / "manifest.json").read_text())
    assert again["status"] == "finished" and again["tasks_done"] == 2 and len(again["losses"]) == 2
    assert torch.equal(torch.load(directory / AFTER_TASK / "0.pt", weights_only=True)["student"]["action_net.bias"],
                       first["student"]["action_net.bias"])  # fmt: skip
    assert int(torch.load(directory / AFTER_TASK / "1.pt", weights_only=True)["method"]["finished"]) == 2


def test_a_distilled_student_has_nothing_to_regenerate_and_an_unknown_learner_is_one_line(agents):
    from click.testing import CliRunner

    from vcrl.cli import main

    result = CliRunner().invoke(main, ["hyperfit", "--run", str(agents), "--learner", "distill", "--regenerate"])
    assert result.exit_code != 0 and "--regenerate and --no-regulariser are for the hypernetwork" in result.output
    with pytest.raises(RunError, match="unknown --learner 'distil'"):
        HyperfitConfig(learner="distil").validate()
