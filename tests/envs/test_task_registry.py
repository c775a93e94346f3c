"""The task registry: every task is one file under vcrl/envs/ that the CLI, gymnasium and the stages pick up."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import vcrl
from vcrl.checkpoints import RunError
from vcrl.envs.task import STUDY_TASKS, check_tasks, gym_id, make_task, register_task, task_names

HERE = Path(__file__).parent


def test_the_study_tasks_are_registered_in_their_order_with_gymnasium_ids():
    assert task_names()[:2] == ["reaching", "pushing"] == list(STUDY_TASKS)
    for name in task_names():
        assert gym.spec(gym_id(name)).kwargs == {"task": name}
    assert gym_id("ball_rolling") == "vcrl/BallRolling-v0"
    assert make_task("reaching").penalises_floor_contact and not make_task("pushing").penalises_floor_contact


def test_the_cli_spells_the_study_sequence_as_the_registry_does():
    from vcrl.cli import STUDY_SEQUENCE

    assert STUDY_SEQUENCE == ",".join(STUDY_TASKS)


def test_unknown_tasks_are_one_line_errors_naming_the_registered_ones():
    with pytest.raises(RunError, match=r"unknown task 'lifting' in --tasks: choose from reaching, pushing"):
        check_tasks(["reaching", "lifting"])
    with pytest.raises(RunError, match="names no task"):
        check_tasks([])


def test_a_task_class_that_lacks_a_hook_or_reuses_a_name_is_refused():
    class NoReward:
        name, initial_angles_deg, controlled_joints = "broken", (0.0,) * 7, (0, 1, 3)
        has_object = penalises_floor_contact = False

        def build_props(self, sapien, scene): ...
        def sample_spawn(self, rng, n): ...
        def distance(self, raw): ...
        def scripted_action(self, raw): ...

    with pytest.raises(TypeError, match="lacks reward"):
        register_task(NoReward)

    class Impostor(type(make_task("reaching"))):
        pass

    with pytest.raises(TypeError, match="two tasks are named 'reaching'"):
        register_task(type("Reaching2", (Impostor,), {}))
    with pytest.raises(TypeError, match="ppo_log_std_init must be a number or None"):
        register_task(type("Noisy", (NoReward,), {"reward": lambda *a: None, "ppo_log_std_init": "-1"}))
    with pytest.raises(TypeError, match="version must be a positive integer"):
        register_task(type("Versioned", (NoReward,), {"reward": lambda *a: None, "version": 0}))
    assert "broken" not in task_names()


def test_a_tasks_initial_log_std_is_its_own_and_none_where_its_file_sets_none():
    from vcrl.envs.task import initial_log_std

    assert initial_log_std("pushing_out") == initial_log_std("pulling_in") == -1.0  # the box tasks along a ray
    assert initial_log_std("reaching") is None and initial_log_std("pushing") is None  # the study's: SB3's
    assert make_task("pressing").ppo_log_std_init is None  # a file without the attribute gets None


def test_a_task_changed_since_an_agent_was_made_is_named_stale_and_one_without_a_version_is_at_1():
    from vcrl.envs.task import stale_task, task_version

    assert task_version("reaching") == task_version("pressing") == 1  # files that set none
    assert task_version("pushing_out") == task_version("pulling_in") == 2  # the box moved, the success radius grew
    assert stale_task("reaching", None) is None and stale_task("pushing_out", 2) is None
    assert stale_task("pulling_in", None) == (
        "was made with version 1 of the pulling_in task, which is at version 2 now (its definition changed)"
    )


@pytest.fixture(scope="module")
def package_with_one_more_file(tmp_path_factory):
    """A copy of the vcrl package with tests/envs/one_file_task.py dropped into its envs/ folder, and nothing else."""
    root = tmp_path_factory.mktemp("plugin")
    shutil.copytree(Path(vcrl.__file__).parent, root / "vcrl", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(HERE / "one_file_task.py", root / "vcrl" / "envs" / "low_reaching.py")
    env = dict(os.environ, PYTHONPATH=str(root))
    return root, env


# One interpreter for the whole walk (a fresh one costs seconds of imports): gymnasium, then the command line as a
# user types it (click's main, without its exit), each stage reading what the one before wrote.
WALK = """
import json, sys
from pathlib import Path
import gymnasium as gym, vcrl, vcrl.envs
from vcrl.cli import main

tmp = Path(sys.argv[1])
env = gym.make("vcrl/LowReaching-v0")
obs, _ = env.reset(seed=1)
print(json.dumps([vcrl.__file__, obs.shape, float(env.unwrapped.batch.raw_state()["target_pos"][0, 2])]))
env.close()
print("--- help", flush=True)
assert main(["rollout", "--help"], standalone_mode=False) == 0
print("--- end", flush=True)
options = ["--num-envs", "4", "--rerun", "none", "--quiet"]
main(["rollout", "--task", "low_reaching", "--policy", "scripted", *options,
      "--contact-sheet", str(tmp / "sheet.png"), "--summary", str(tmp / "summary.json")], standalone_mode=False)
run = tmp / "run"
main(["ppo", "--task", "low_reaching", "--steps", "500", "--num-envs", "2", "--run", str(run), "--quiet"],
     standalone_mode=False)
snapshot = sorted((run / "ppo" / "low_reaching-numeric-seed0" / "snapshots").glob("*.zip"))[-1]
main(["record", "--task", "low_reaching", "--run", str(run), "--policy", str(snapshot), "--points", "10",
      "--num-envs", "2", "--val-fraction", "0", "--quiet"], standalone_mode=False)
"""


@pytest.mark.slow  # a minute: rollout, PPO and record of the new task in a fresh interpreter
def test_a_new_task_file_is_all_rollout_ppo_record_and_gymnasium_need(package_with_one_more_file, tmp_path):
    root, env = package_with_one_more_file
    done = subprocess.run(
        [sys.executable, "-c", WALK, str(tmp_path)], cwd=root, env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    probe, rest = done.stdout.split("--- help\n", 1)
    where, shape, height = json.loads(probe.strip().splitlines()[-1])
    assert where.startswith(str(root)) and shape == [32] and height == pytest.approx(0.3, abs=1e-5)

    help_text = rest.split("--- end\n", 1)[0].replace("\n", "").replace(" ", "")
    choices = re.search(r"--task\[([^\]]+)\]", help_text).group(1).split("|")
    assert choices[:2] == ["reaching", "pushing"] and "low_reaching" in choices and choices[-1] == "all"
    (rolled,) = json.loads((tmp_path / "summary.json").read_text())["rollouts"]
    assert rolled["task"] == "low_reaching" and rolled["success_rate"] >= 0.75  # reaching's controller solves it

    run = tmp_path / "run"
    agent = run / "ppo" / "low_reaching-numeric-seed0"
    assert json.loads((agent / "manifest.json").read_text())["config"]["task"] == "low_reaching"
    data = json.loads((run / "data" / "low_reaching" / "manifest.json").read_text())
    assert data["task"] == "low_reaching" and data["status"] == "finished"
    assert (run / "data" / "low_reaching" / "shard_00000.h5").is_file()
