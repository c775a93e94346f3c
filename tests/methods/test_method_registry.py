"""The continual-RL method registry: every method is one file under vcrl/methods/ that the command line, the sweep
file, the manifests, the sequence trainer, the scoring and the report pick up."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

import vcrl
from vcrl import methods
from vcrl.agents import _stub_vec_env, new_model
from vcrl.checkpoints import RunError
from vcrl.methods import Method, make_method, method_names, option, parse_options, recorded_options, register_method

HERE = Path(__file__).parent
WIDTH = 34  # the numeric state and a two-position task input


def test_the_methods_are_registered_in_the_tables_order_each_option_with_its_source_and_flag():
    assert method_names() == ["finetune", "l2", "ewc", "packnet", "bc", "multitask"]
    from vcrl.cli import main

    help_text = " ".join(CliRunner().invoke(main, ["ppo", "--help"]).output.split())
    for name in method_names():
        assert methods.method_class(name).summary in help_text
        for f in dataclasses.fields(methods.method_class(name).Options):
            assert f.metadata["source"]
            assert methods.option_flag(name, f) in help_text
    assert "--l2-coef" in help_text and "--packnet-retrain" in help_text and "--bc-batch" in help_text


def test_a_method_class_that_breaks_the_contract_is_refused_when_it_is_defined():
    with pytest.raises(TypeError, match="lacks a summary"):

        @register_method
        class NoSummary(Method):
            name = "no_summary"

    with pytest.raises(TypeError, match="must be made with vcrl.registry.option"):

        @register_method
        class Unsourced(Method):
            name = "unsourced"
            summary = "a coefficient from nowhere"

            @dataclasses.dataclass(frozen=True)
            class Options:
                coef: float = 1.0

    with pytest.raises(TypeError, match="its default must be at least 0"):

        @register_method
        class Negative(Method):
            name = "negative"
            summary = "a default out of its own bounds"

            @dataclasses.dataclass(frozen=True)
            class Options:
                coef: float = option(-1.0, "a coefficient.", "nowhere", minimum=0)

    with pytest.raises(TypeError, match="two methods are named 'l2'"):

        @register_method
        class Again(Method):
            name = "l2"
            summary = "a second l2"

    assert method_names() == ["finetune", "l2", "ewc", "packnet", "bc", "multitask"]  # none of them got in


def test_options_are_checked_and_one_of_another_method_is_refused_in_one_line():
    assert parse_options("ewc", {"coef": 5}) == {"coef": 5.0, "states": 2560}
    with pytest.raises(RunError, match=r"--method l2 has no option 'states' \(its options: coef\)"):
        parse_options("l2", {"states": 10})
    with pytest.raises(RunError, match="--method packnet's option retrain must be below 1, got 1.5"):
        parse_options("packnet", {"retrain": 1.5})
    with pytest.raises(RunError, match="--method bc's option batch must be a whole number, got 2.5"):
        parse_options("bc", {"batch": 2.5})
    from vcrl.cli import main

    wrong = subprocess.run(
        [
            sys.executable,
            "-m",
            "vcrl.cli",
            "ppo",
            "--sequence",
            "reaching,pressing",
            "--method",
            "ewc",
            "--l2-coef",
            "3",
        ],
        capture_output=True,
        text=True,
    )
    assert wrong.returncode == 2 and wrong.stderr.strip().splitlines() == [
        "error: --l2-coef is an option of --method l2, not of --method ewc"
    ]
    runner = CliRunner()
    single = runner.invoke(main, ["ppo", "--task", "reaching", "--bc-coef", "3"])
    assert single.exit_code == 2 and "--bc-coef is an option of a --method, for --sequence agents" in single.output


def test_a_manifest_written_before_methods_had_options_reads_its_flat_keys():
    """vcrl 0.2.0's manifests recorded each coefficient as a key of the config; an option added since (bc's
    batch) is at its default, which is what the method did before it had the option."""
    assert recorded_options({"method": "ewc", "ewc_coef": 5.0, "fisher_states": 100, "l2_coef": 1e5}) == {
        "coef": 5.0,
        "states": 100,
    }
    assert recorded_options({"method": "bc", "bc_coef": 10.0, "fisher_states": 2560}) == {
        "coef": 10.0,
        "states": 2560,
        "batch": 250,
    }
    assert recorded_options({"method": "packnet", "packnet_retrain_fraction": 0.2}) == {"retrain": 0.2}
    assert recorded_options({"method": "l2", "options": {"coef": 3.0}}) == {"coef": 3.0}


def _policy():
    torch.manual_seed(0)
    return new_model(_stub_vec_env(WIDTH), seed=0, position_log_stds=[0.0, -0.5]).policy


@pytest.mark.parametrize("name", method_names())
def test_every_methods_state_is_tensors_that_resume_it_and_its_view_leaves_the_weights_as_they_were(name):
    """Through a first task and into the second: the state a snapshot keeps, loaded into a fresh method of the same
    options, gives the same state, penalty and gradient; scoring any task's view leaves the weights as they were."""
    policy = _policy()
    method = make_method(name, 2, {}, seed=3)
    method.attach(policy)
    method.start_task(0)
    states = torch.cat([torch.rand(40, WIDTH - 2) * 2 - 1, torch.tensor([1.0, 0.0]).expand(40, 2)], dim=1)
    wanted = method.task_states(0)
    method.end_task(0, states[: min(wanted, 40)] if wanted else None)
    method.end_retrain(0)
    method.finished = 1
    method.start_task(1)
    with torch.no_grad():
        policy.action_net.bias.add_(0.3)  # the next task moved the actor
    state = method.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())

    again = make_method(name, 2, {}, seed=7)
    again.attach(policy)
    again.load_state_dict(state)
    assert again.state_dict().keys() == state.keys()
    for key, value in again.state_dict().items():
        assert torch.equal(value, state[key]), key
    assert again.penalty().item() == method.penalty().item()
    grads = []
    for m in (method, again):
        for p in policy.parameters():
            p.grad = torch.zeros_like(p)
        m.before_step()
        grads.append([p.grad.clone() for p in policy.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))

    before = [p.detach().clone() for p in policy.parameters()]
    for k in (0, 1):
        with method.view(k):
            pass
    assert all(torch.equal(a, p) for a, p in zip(before, policy.parameters()))


def test_the_numeric_stage_of_vcrl_run_trains_a_sequence_agent_per_method_the_scale_names(tmp_path):
    from vcrl.continual_ppo import sequence_status
    from vcrl.pipeline import scale_named
    from vcrl.ppo import NUMERIC_STAGE
    from vcrl.run_dir import RunDir
    from vcrl.stages import FINISHED, NEW, StageContext

    scale = scale_named("smoke", ["reaching", "pressing"], ["l2"])
    config = NUMERIC_STAGE.config(scale, "cpu")
    (sequence,) = config.sequences
    assert sequence.method == "l2" and sequence.tasks == ["reaching", "pressing"] and sequence.options == {"coef": 1e5}
    assert NUMERIC_STAGE.status(RunDir(tmp_path), config) == NEW
    NUMERIC_STAGE.run(RunDir(tmp_path), config, StageContext(device="cpu"))
    assert sequence_status(tmp_path, sequence) == FINISHED == NUMERIC_STAGE.status(RunDir(tmp_path), config)
    manifest = json.loads((tmp_path / "sequence" / "l2-numeric-seed0" / "manifest.json").read_text())
    assert manifest["config"]["options"] == {"coef": 1e5} and manifest["status"] == "finished"


def test_a_sweep_gives_a_method_its_options_and_refuses_one_it_does_not_have(tmp_path):
    from vcrl.continual_ppo import config_for_scale
    from vcrl.sweep import parse_sweep

    source = {"directory": str(tmp_path), "tasks": ["reaching", "pressing"], "methods": ["l2", "bc"]}
    sweep = parse_sweep({**source, "method_options": {"bc": {"coef": 10}}})
    assert config_for_scale(sweep.scale, "bc", 0).options == {"coef": 10.0, "states": 2560, "batch": 250}
    assert config_for_scale(sweep.scale, "l2", 0).options == {"coef": 1e5}
    with pytest.raises(RunError, match="sweep key 'method_options': l2 has no option 'retrain'"):
        parse_sweep({**source, "method_options": {"l2": {"retrain": 0.5}}})
    with pytest.raises(RunError, match="names 'ewc', which 'methods' does not list"):
        parse_sweep({**source, "method_options": {"ewc": {"coef": 1}}})


@pytest.fixture(scope="module")
def package_with_one_more_method(tmp_path_factory):
    """A copy of the vcrl package with tests/methods/one_file_method.py dropped into its methods/ folder, and nothing
    else."""
    root = tmp_path_factory.mktemp("method_plugin")
    shutil.copytree(Path(vcrl.__file__).parent, root / "vcrl", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(HERE / "one_file_method.py", root / "vcrl" / "methods" / "mas.py")
    return root, dict(os.environ, PYTHONPATH=str(root))


# One interpreter for the whole walk: MAS's importance against its formula, then the command line as a user types it
# (click's main without its exit): help, a two-task sequence agent with an option of the new method, its evaluation.
WALK = """
import json, sys
from pathlib import Path
import torch
import vcrl
from vcrl.agents import _stub_vec_env, new_model
from vcrl.cli import main
from vcrl.methods import make_method, method_names
from vcrl.methods._actor import action_means, actor_parameters

tmp = Path(sys.argv[1])
torch.manual_seed(0)
policy = new_model(_stub_vec_env(34), seed=0).policy
mas = make_method("mas", 2)
mas.attach(policy)
states = torch.rand(16, 34) * 2 - 1
importance = mas.task_importance(0, states)
offset = 0
for name, p in actor_parameters(policy):
    if name == "action_net.bias":
        break
    offset += p.numel()
with torch.no_grad():  # d ||mu||^2 / d b_a = 2 mu_a: Omega(b_a) = mean_s |2 mu_a(s)|
    by_hand = (2 * action_means(policy, states)).abs().mean(0)
print(json.dumps([vcrl.__file__, method_names(), (importance[offset : offset + 3] - by_hand).abs().max().item()]))
print("--- help", flush=True)
assert main(["ppo", "--help"], standalone_mode=False) == 0
print("--- end", flush=True)
run = tmp / "run"
main(["ppo", "--sequence", "reaching,pressing", "--method", "mas", "--mas-coef", "100", "--mas-states", "300",
      "--steps", "500", "--num-envs", "2", "--snapshot-every", "500", "--run", str(run), "--quiet"],
     standalone_mode=False)
main(["eval", "--run", str(run), "--episodes", "2", "--quiet"], standalone_mode=False)
"""


def test_a_new_method_file_is_all_the_command_line_the_trainer_and_the_scoring_need(
    package_with_one_more_method, tmp_path
):
    root, env = package_with_one_more_method
    done = subprocess.run(
        [sys.executable, "-c", WALK, str(tmp_path)], cwd=root, env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    probe, rest = done.stdout.split("--- help\n", 1)
    where, names, error = json.loads(probe.strip().splitlines()[-1])
    assert where.startswith(str(root)) and names[-1] == "mas" and error < 1e-5
    help_text = " ".join(rest.split("--- end\n", 1)[0].split())
    assert "mas (a penalty weighted by the output's sensitivity)" in help_text
    assert (
        "--mas-coef FLOAT RANGE --method mas: the penalty's coefficient. Default 10000 (Continual World's MAS"
        in help_text
    )

    agent = tmp_path / "run" / "sequence" / "mas-numeric-seed0"
    manifest = json.loads((agent / "manifest.json").read_text())
    assert manifest["status"] == "finished" and manifest["config"]["options"] == {"coef": 100.0, "states": 300}
    kept = torch.load(agent / "snapshots" / "step_000001000.method.pt", weights_only=True)
    assert kept["finished"].item() == 2 and kept["importance"].shape == kept["anchor"].shape
    table = (tmp_path / "run" / "eval" / "cl_sequence.md").read_text()
    assert "| one agent | mas, coef 100, states 300 | numeric | 1 |" in table  # its options beside the defaults


def test_a_sweep_gives_a_learner_its_options_and_the_encode_stage_trains_with_them(tmp_path):
    from vcrl.encode import config_for_scale
    from vcrl.sweep import parse_sweep

    source = {"directory": str(tmp_path), "tasks": ["reaching", "pressing"], "learners": ["oracle", "si", "replay"]}
    sweep = parse_sweep({**source, "learner_options": {"si": {"c": 0.1}}})
    config = config_for_scale(sweep.scale)
    assert config.options_of("si") == {"c": 0.1, "damping": 1e-3}
    assert config.options_of("replay") == {"points": sweep.scale.replay_points}
    with pytest.raises(RunError, match="sweep key 'learner_options': si has no option 'coef'"):
        parse_sweep({**source, "learner_options": {"si": {"coef": 0.5}}})
    with pytest.raises(RunError, match="names 'ewc', which 'learners' does not list"):
        parse_sweep({**source, "learner_options": {"ewc": {"lambda_": 1.0}}})
