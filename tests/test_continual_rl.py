"""One PPO agent through a task sequence (``vcrl ppo --sequence``): the L2, EWC and cloning penalties and the
policy's Fisher against their formulas, PackNet's frozen outputs, the task input, resuming, the one-line errors, and the
continual-learning metrics ``vcrl eval`` computes from the scores of every snapshot on every position."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import vcrl
from vcrl.agents import _stub_vec_env, new_model
from vcrl.checkpoints import RunError
from vcrl.cl_metrics import sequence_metrics, sequence_table
from vcrl.continual_ppo import PhaseDecay, SequenceConfig, load_sequence_snapshot, split_instances, train_sequence
from vcrl.methods._actor import action_means, actor_parameters
from vcrl.methods.bc import Cloning, gaussian_kl
from vcrl.methods.ewc import EWC, gaussian_fisher
from vcrl.methods.l2 import L2
from vcrl.models.regularisers import flat
from vcrl.run_dir import snapshots

WIDTH = 34  # the numeric state and a two-position task input


def _policy(log_std: float = math.log(0.5)):
    torch.manual_seed(0)
    policy = new_model(_stub_vec_env(WIDTH), seed=0).policy
    with torch.no_grad():
        policy.log_std.fill_(log_std)
    return policy


def _offset(policy, name: str) -> int:
    """Where parameter ``name`` starts in the flat vector over ``actor_parameters``."""
    offset = 0
    for n, p in actor_parameters(policy):
        if n == name:
            return offset
        offset += p.numel()
    raise KeyError(name)


def test_the_actor_is_trunk_policy_head_action_layer_and_log_std_and_not_the_value_head():
    names = [n for n, _ in actor_parameters(_policy())]
    assert "log_std" in names and "action_net.weight" in names and "mlp_extractor.shared.0.weight" in names
    assert not any("value" in n for n in names)


def test_the_gaussian_policys_fisher_in_closed_form_for_the_action_layer_and_the_log_std():
    """mu = W h + b: d mu_a / d b_a = 1 and d mu_a / d W_ai = h_i, so F(b_a) = 1 / sigma_a^2 and F(W_ai) is the mean
    of h_i^2 / sigma_a^2 over the states; d sigma_a / d log_std_a = sigma_a, so F(log_std_a) = 2."""
    policy = _policy(math.log(0.5))  # sigma^2 = 0.25
    states = torch.rand(12, WIDTH) * 2 - 1
    fisher = gaussian_fisher(policy, states, chunk=5)
    with torch.no_grad():
        latent = policy.mlp_extractor.forward_actor(states)  # (12, 64): h
    bias, weight, log_std = (_offset(policy, n) for n in ("action_net.bias", "action_net.weight", "log_std"))
    torch.testing.assert_close(fisher[bias : bias + 3], torch.full((3,), 4.0))
    by_hand = (latent**2).mean(0) / 0.25  # the same for every action a
    torch.testing.assert_close(
        fisher[weight : weight + 3 * 64].view(3, 64), by_hand.expand(3, 64), rtol=1e-5, atol=1e-5
    )
    torch.testing.assert_close(fisher[log_std : log_std + 3], torch.full((3,), 2.0))
    assert fisher.min() >= 1e-5  # clipped from below, as Continual World does


def test_the_fisher_of_the_trunk_is_the_mean_over_states_of_the_squared_jacobian_over_sigma_squared():
    policy = _policy(math.log(0.8))
    states = torch.rand(4, WIDTH) * 2 - 1
    params = [p for _, p in actor_parameters(policy)]
    total = 0.0
    for state in states:
        mu = action_means(policy, state[None])[0]
        for a in range(3):
            grads = torch.autograd.grad(mu[a], params, allow_unused=True, retain_graph=True)
            total = total + flat(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)) ** 2 / 0.64
    expected = (total / len(states)).clamp_min(1e-5)
    start = _offset(policy, "log_std")
    expected[start : start + 3] = 2.0
    torch.testing.assert_close(gaussian_fisher(policy, states, chunk=3), expected, rtol=1e-4, atol=1e-7)


def _moved(policy, name: str, index: tuple, by: float) -> None:
    with torch.no_grad():
        dict(policy.named_parameters())[name][index] += by


def test_l2_pays_coef_times_tasks_so_far_times_the_squared_move_since_the_last_task_and_adds_its_gradient():
    policy = _policy()
    l2 = L2(4, L2.Options(coef=10.0))
    l2.attach(policy)
    l2.end_task(0, None)
    _moved(policy, "action_net.bias", (1,), 0.5)
    _moved(policy, "mlp_extractor.shared.0.weight", (3, 7), -0.2)
    assert l2.penalty().item() == pytest.approx(10.0 * (0.25 + 0.04), rel=1e-5)
    l2.end_task(1, None)  # anchored again, every weight's importance now 2
    _moved(policy, "action_net.bias", (1,), 0.5)
    assert l2.penalty().item() == pytest.approx(10.0 * 2 * 0.25, rel=1e-5)
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    l2.before_step()  # the gradient 2 coef w (theta - theta*) goes onto PPO's
    grads = dict(policy.named_parameters())
    assert grads["action_net.bias"].grad[1].item() == pytest.approx(2 * 10.0 * 2 * 0.5, rel=1e-5)
    assert grads["action_net.bias"].grad[0].item() == 0.0 and not grads["value_net.weight"].grad.any()


def test_ewc_pays_coef_times_the_summed_fishers_times_the_squared_move():
    policy = _policy(math.log(0.5))
    ewc = EWC(3, EWC.Options(coef=3.0))
    ewc.attach(policy)
    states = torch.rand(8, WIDTH) * 2 - 1
    ewc.end_task(0, states)
    _moved(policy, "action_net.bias", (2,), 0.1)  # F(b) = 1 / sigma^2 = 4
    _moved(policy, "log_std", (0,), -0.3)  # F(log_std) = 2
    assert ewc.penalty().item() == pytest.approx(3.0 * (4 * 0.01 + 2 * 0.09), rel=1e-4)


def _position_policy(rows=(math.log(0.5), math.log(2.0))):
    """A two-position sequence agent: its rows' standard deviations 0.5 and 2."""
    torch.manual_seed(0)
    return new_model(_stub_vec_env(WIDTH), seed=0, position_log_stds=list(rows)).policy


def _at(position: int, count: int) -> torch.Tensor:
    """``count`` random numeric states followed by the one-hot of ``position`` (of two)."""
    return torch.cat([torch.rand(count, WIDTH - 2) * 2 - 1, torch.eye(2)[position].expand(count, 2)], dim=1)


def test_a_sequence_agent_samples_each_state_with_its_positions_log_std_and_keeps_the_studys_weights():
    policy, plain = _position_policy(), _policy()
    assert policy.log_std.shape == (2, 3)
    for (name, p), (other, q) in zip(policy.named_parameters(), plain.named_parameters()):
        assert name == other  # the same parameters in the same order: the table takes the single log-std's place
        if name != "log_std":
            assert torch.equal(p, q), f"{name} differs from the study's network of the same seed"
    states = torch.cat([_at(0, 3), _at(1, 2)])
    with torch.no_grad():
        stds = policy.get_distribution(states).distribution.stddev
        torch.testing.assert_close(stds, torch.tensor([[0.5] * 3] * 3 + [[2.0] * 3] * 2))
        actions = torch.rand(5, 3) * 2 - 1
        _, log_prob, entropy = policy.evaluate_actions(states, actions)
        mean = action_means(policy, states)
        by_hand = (-((actions - mean) ** 2) / (2 * stds**2) - torch.log(stds) - 0.5 * math.log(2 * math.pi)).sum(1)
        torch.testing.assert_close(log_prob, by_hand)
        torch.testing.assert_close(entropy, (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(stds)).sum(1))


def test_the_fisher_of_a_per_position_log_std_is_twice_the_share_of_its_states_and_sigma_is_each_states():
    """8 states at position 0 (sigma 0.5) and 4 at position 1 (sigma 2): F(l_0a) = 2 * 8/12, F(l_1a) = 2 * 4/12,
    and the action layer's bias F(b_a) = mean over states of 1 / sigma_a(s)^2 = (8 * 4 + 4 * 0.25) / 12."""
    policy = _position_policy()
    fisher = gaussian_fisher(policy, torch.cat([_at(0, 8), _at(1, 4)]), chunk=5)
    bias, log_std = _offset(policy, "action_net.bias"), _offset(policy, "log_std")
    torch.testing.assert_close(fisher[bias : bias + 3], torch.full((3,), (8 * 4 + 4 * 0.25) / 12))
    torch.testing.assert_close(fisher[log_std : log_std + 6].view(2, 3), torch.tensor([[16 / 12] * 3, [8 / 12] * 3]))
    only_first = gaussian_fisher(policy, _at(0, 6))  # a task's own states: the other row has the floor
    torch.testing.assert_close(only_first[log_std + 3 : log_std + 6], torch.full((3,), 1e-5))


def test_l2_protects_an_earlier_tasks_log_std_row_and_leaves_the_next_tasks_free():
    policy = _position_policy()
    l2 = L2(2, L2.Options(coef=10.0))
    l2.attach(policy)
    l2.end_task(0, None)
    _moved(policy, "log_std", (1, 2), 0.5)  # the next task's row: no earlier task acts through it
    assert l2.penalty().item() == 0.0
    _moved(policy, "log_std", (0, 1), 0.5)
    assert l2.penalty().item() == pytest.approx(10.0 * 0.25, rel=1e-5)


def test_the_learning_rate_decays_over_each_phase_as_over_a_single_task():
    """SB3 passes progress_remaining = 1 - num_timesteps / learn_end; a phase from 1000 to 3000 learnt in two
    calls (to 2500, then to 3000) sees the fraction of the phase done, whichever call it is in."""
    first, second = PhaseDecay(1000, 3000, 2500, 1e-3, 5.0), PhaseDecay(1000, 3000, 3000, 1e-3, 5.0)
    assert first(1 - 1000 / 2500) == pytest.approx(1e-3)
    assert first(1 - 2000 / 2500) == pytest.approx(1e-3 * math.exp(-2.5))
    assert second(1 - 2500 / 3000) == pytest.approx(1e-3 * math.exp(-3.75))
    assert split_instances(10, 4) == [3, 3, 2, 2]


def test_the_kl_of_two_diagonal_gaussians_is_the_closed_form_summed_over_actions():
    # N(0, 1) to N(1, 2): log 2 + (1 + 1) / 8 - 1/2; N(0.5, 0.5) to itself: 0
    kl = gaussian_kl(
        torch.tensor([[0.0, 0.5]]),
        torch.log(torch.tensor([[1.0, 0.5]])),
        torch.tensor([[1.0, 0.5]]),
        torch.log(torch.tensor([[2.0, 0.5]])),
    )
    assert kl.item() == pytest.approx(math.log(2) + 0.25 - 0.5, rel=1e-6)


def test_cloning_pays_coef_times_the_kl_from_the_kept_policy_and_adds_its_gradient():
    policy = _position_policy()  # row 0: sigma 0.5; row 1: sigma 2
    bc = Cloning(2, Cloning.Options(coef=3.0), seed=0)
    bc.attach(policy)
    bc.end_task(0, _at(0, 16))
    assert bc.penalty().item() == pytest.approx(0.0, abs=1e-7)  # the kept policy is the current one
    _moved(policy, "action_net.bias", (1,), 0.5)  # every mean moves by 0.5: KL = 0.25 / (2 sigma^2) = 0.5
    assert bc.penalty().item() == pytest.approx(3.0 * 0.5, rel=1e-5)
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    bc.before_step()  # d/db coef (mu - mu_old)^2 / (2 sigma^2) = coef 0.5 / 0.25, whichever states are drawn
    grads = dict(policy.named_parameters())
    assert grads["action_net.bias"].grad[1].item() == pytest.approx(3.0 * 0.5 / 0.25, rel=1e-5)
    assert grads["action_net.bias"].grad[0].item() == pytest.approx(0.0, abs=1e-6)
    assert not grads["value_net.weight"].grad.any() and not grads["log_std"].grad[1].any()  # row 1: no kept state
    again = Cloning(2, Cloning.Options(coef=3.0), seed=5)
    again.attach(policy)
    again.load_state_dict(bc.state_dict())  # a resumed run draws the batches the uninterrupted one would
    assert torch.equal(again.generator.get_state(), bc.generator.get_state())
    assert again.penalty().item() == bc.penalty().item()


def test_cloning_keeps_an_earlier_tasks_actions_where_fine_tuning_moves_them(tmp_path):
    """Reaching, then pressing, 1,000 steps each: the actions on reaching's kept states move far less under a
    strong cloning term than under plain fine-tuning, and the kept states are reaching's, with its one-hot."""
    small = {"steps_per_task": 1000, "num_envs": 2, "snapshot_every": 500, "device": "cpu"}
    drift = {}
    for method in ("bc", "finetune"):
        config = SequenceConfig(
            ["reaching", "pressing"], method, options={"coef": 100.0} if method == "bc" else {}, **small
        )
        directory = train_sequence(tmp_path, config, progress=False)
        taken = dict(snapshots(directory))
        after_first, protection = load_sequence_snapshot(taken[1000], method, 2, config=config)
        if method == "bc":
            states = protection.kept["states"]
            assert len(states) == 500 and torch.equal(states[:, -2:], torch.tensor([1.0, 0.0]).expand(500, 2))
        final, _ = load_sequence_snapshot(taken[2000], method, 2, config=config)
        with torch.no_grad():
            before, after = action_means(after_first.policy, states), action_means(final.policy, states)
        drift[method] = (after - before).abs().mean().item()
    assert drift["bc"] < 0.5 * drift["finetune"], drift


@pytest.fixture(scope="module")
def packnet_run(tmp_path_factory):
    """PackNet over three positions of two tasks, 2,000 steps each on 2 instances: pruning after the first and
    the second, 500 retraining steps each; every position's log-std starts at -0.5 (not 0, which pruning
    would leave as it is)."""
    run = tmp_path_factory.mktemp("packnet")
    config = SequenceConfig(
        tasks=["reaching", "pressing", "reaching"],
        method="packnet",
        steps_per_task=2000,
        num_envs=2,
        snapshot_every=500,
        device="cpu",
        options={"retrain": 0.25},
        log_std_init=-0.5,
    )
    return run, config, train_sequence(run, config, progress=False)


def test_packnet_leaves_an_earlier_tasks_actions_bitwise_unchanged_and_gives_each_task_an_equal_share(packnet_run):
    _, config, directory = packnet_run
    taken = dict(snapshots(directory))
    assert sorted(taken) == list(range(0, 6001, 500))
    manifest = json.loads((directory / "manifest.json").read_text())
    assert [p.get("prune_at") for p in manifest["phases"]] == [1500, 3500, None]
    states = torch.rand(64, 32) * 2 - 1
    final, final_protection = load_sequence_snapshot(taken[6000], "packnet", 3)
    for k, end in ((0, 2000), (1, 4000)):
        observed = torch.cat([states, torch.eye(3)[k].expand(64, 3)], dim=1)
        model, protection = load_sequence_snapshot(taken[end], "packnet", 3)
        with torch.no_grad(), protection.view(k):
            then = action_means(model.policy, observed)
        with torch.no_grad(), final_protection.view(k):
            now = action_means(final.policy, observed)
        assert torch.equal(then, now), f"task {k}'s actions changed after it was frozen"
        with torch.no_grad():
            assert not torch.equal(action_means(final.policy, observed), now)  # the later tasks' weights do act
    rows = [load_sequence_snapshot(taken[end], "packnet", 3)[0].policy.log_std.detach() for end in (2000, 4000)]
    torch.testing.assert_close(final.policy.log_std[:2].detach(), torch.stack([rows[0][0], rows[1][1]]), rtol=0, atol=0)
    # a row is not pruned with the weights: a later position's waits for its task at its initial value
    assert torch.equal(rows[0][1:], torch.full((2, 3), -0.5)) and torch.equal(rows[1][2], torch.full((3,), -0.5))
    assert not torch.equal(rows[0][0], torch.full((3,), -0.5))  # the first position's row learnt in its task
    assert not torch.equal(final.policy.log_std[2], rows[1][2])  # the last position's row learnt in its own task
    assert manifest["position_log_stds"] == [-0.5, -0.5, -0.5]
    assert set(final_protection.owners) == {n for n, p in final.policy.named_parameters() if p.ndim == 2} - {
        "log_std",
        "mlp_extractor.value_net.0.weight",
        "mlp_extractor.value_net.2.weight",
        "value_net.weight",
    }
    owners = final_protection.owners["mlp_extractor.shared.2.weight"]  # 256 x 256
    shares = [int((owners == k).sum()) for k in range(3)]
    assert sum(shares) == 256 * 256 and max(shares) - min(shares) <= 2


def _interrupted_copy(directory, tmp_path, after: int):
    """A copy of a sequence agent's directory under ``tmp_path`` as a run killed after step ``after`` left it: the
    later snapshots gone, the manifest still running."""
    import shutil

    copy = tmp_path / "sequence" / directory.name
    shutil.copytree(directory, copy)
    for step, path in snapshots(copy):
        if step > after:
            for suffix in (".zip", ".pt", ".method.pt"):
                path.with_suffix(suffix).unlink()
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps(manifest | {"status": "running"}))
    return copy


def test_a_sequence_resumes_from_its_last_snapshot_and_keeps_its_pruning(packnet_run, tmp_path):
    _, config, directory = packnet_run
    # killed early in the second position, after the first's pruning and freezing
    copy = _interrupted_copy(directory, tmp_path, after=2500)
    for step in (2000, 2500):  # cut (a disk that filled up): the newest that reads is 1500, in the first position
        cut = dict(snapshots(copy))[step]
        cut.write_bytes(cut.read_bytes()[:100])
    train_sequence(tmp_path, config, resume=True, progress=False)
    taken = dict(snapshots(copy))
    assert sorted(taken) == list(range(0, 6001, 500))
    model, protection = load_sequence_snapshot(taken[6000], "packnet", 3)
    assert protection.pruned_tasks == 2 and protection.finished == 3
    first, first_protection = load_sequence_snapshot(taken[2000], "packnet", 3)
    assert (first_protection.task, first_protection.finished) == (0, 1)  # the first position retrained to its end
    observed = torch.cat([torch.rand(16, 32), torch.eye(3)[0].expand(16, 3)], dim=1)
    with torch.no_grad(), first_protection.view(0):
        then = action_means(first.policy, observed)
    with torch.no_grad(), protection.view(0):
        assert torch.equal(then, action_means(model.policy, observed))


def test_resuming_a_sequence_trained_with_one_log_std_for_all_positions_asks_for_force(packnet_run, tmp_path):
    from vcrl.agents import save_snapshot

    _, config, directory = packnet_run
    copy = _interrupted_copy(directory, tmp_path, after=1000)
    old = new_model(_stub_vec_env(35), seed=0)  # an earlier vcrl's agent: a log-std of 3 for every position
    old.num_timesteps = 1000
    save_snapshot(old, copy)
    with pytest.raises(RunError, match="one log-std for the whole sequence .*use --force"):
        train_sequence(tmp_path, config, resume=True, progress=False)
    assert [step for step, _ in snapshots(copy)] == [0, 500, 1000]


def test_resuming_a_packnet_sequence_whose_log_stds_were_pruned_as_weights_asks_for_force(packnet_run, tmp_path):
    from vcrl.continual_ppo import method_state_path

    _, config, directory = packnet_run
    copy = _interrupted_copy(directory, tmp_path, after=2000)
    newest = snapshots(copy)[-1][1]
    state = torch.load(method_state_path(newest), weights_only=True)  # as an earlier vcrl kept it
    torch.save(state | {"owner.log_std": torch.zeros(3, 3, dtype=torch.int16)}, method_state_path(newest))
    with pytest.raises(RunError, match="pruned the action log-stds as weights .*use --force"):
        train_sequence(tmp_path, config, resume=True, progress=False)
    assert [step for step, _ in snapshots(copy)] == list(range(0, 2001, 500))


def test_the_packnet_retraining_script_scores_a_pruned_snapshot_retrained_and_leaves_the_run_as_it_was(packnet_run):
    import importlib.util
    from pathlib import Path

    from click.testing import CliRunner

    path = Path(__file__).parents[1] / "scripts" / "packnet_retraining.py"
    spec = importlib.util.spec_from_file_location("packnet_retraining", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    run, config, directory = packnet_run
    files = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    args = ["--run", str(run), "--agent", directory.name, "--episodes", "1"]
    done = CliRunner().invoke(script.main, [*args, "--position", "1", "--schedule", "restart"])
    assert done.exit_code == 0, done.output
    out = json.loads(done.output.strip().splitlines()[-1])
    assert out["position"] == 1 and out["schedule"] == "restart" and out["retraining_steps"] == 500  # the agent's own
    assert set(out["as_pruned"]) == set(out["retrained"]) == {"success", "distance_m"}
    assert out["retrained"] != out["as_pruned"]  # the retraining moved the pressing weights
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == files
    refused = CliRunner().invoke(script.main, [*args, "--position", "2"])  # the last position is never pruned
    assert refused.exit_code == 1 and "is not a PackNet agent that prunes position 2" in refused.output
    missing = CliRunner().invoke(script.main, ["--run", str(run), "--agent", "packnet-numeric-seed9"])
    assert missing.exit_code == 1 and "is not a vcrl stage directory (no manifest.json)" in missing.output


def test_the_task_input_is_the_positions_one_hot_and_multitask_spreads_the_instances():
    from vcrl.envs.vec import TaskInputVecEnv, make_vec_env

    env = TaskInputVecEnv([(make_vec_env("reaching", 3, seed=0), 0), (make_vec_env("pressing", 2, seed=1), 2)], 3)
    obs = env.reset()
    assert obs.shape == (5, 35) and env.observation_space.shape == (35,)
    np.testing.assert_array_equal(obs[:, 32:], [[1, 0, 0]] * 3 + [[0, 0, 1]] * 2)
    for _ in range(250):
        obs, _, dones, infos = env.step(np.zeros((5, 3)))
    assert dones.all() and infos[4]["terminal_observation"][32:].tolist() == [0, 0, 1]
    env.close()


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"method": "pruning"}, "unknown --method 'pruning': choose one of finetune, l2, ewc, packnet, bc, multitask"),
        ({"tasks": ["reaching", "lifting"]}, "unknown task 'lifting' in --sequence"),
        ({"method": "multitask", "num_envs": 1}, "--num-envs must be at least 2"),
        ({"steps_per_task": 700}, "must be a positive multiple of one rollout"),
    ],
)
def test_bad_sequence_options_are_one_line(changes, message, tmp_path):
    config = SequenceConfig(tasks=["reaching", "pressing"], num_envs=2, steps_per_task=1000, snapshot_every=500)
    for key, value in changes.items():
        setattr(config, key, value)
    with pytest.raises(RunError, match=message.replace("(", r"\(").replace(")", r"\)")):
        train_sequence(tmp_path, config, progress=False)


def test_resuming_with_another_sequence_or_method_names_it_and_deletes_nothing(packnet_run):
    run, config, directory = packnet_run
    before = sorted(p.name for p in (directory / "snapshots").iterdir())
    other = SequenceConfig(**{**config.record(), "tasks": ["reaching", "pressing"]})
    with pytest.raises(RunError, match=r"was trained with tasks \['reaching', 'pressing', 'reaching'\]"):
        train_sequence(run, other, resume=True, progress=False)
    with pytest.raises(RunError, match="nothing to resume: .*l2-numeric-seed0 holds no sequence agent"):
        train_sequence(
            run, SequenceConfig(**{**config.record(), "method": "l2", "options": {}}), resume=True, progress=False
        )
    assert sorted(p.name for p in (directory / "snapshots").iterdir()) == before


def _result(success: float, distance: float = 0.5) -> dict:
    return {"success_rate": success, "mean_distance_m": distance, "mean_return": 0.0}


def test_the_sequence_matrix_and_continual_worlds_metrics_from_hand_made_scores():
    """Two positions of 100 steps, snapshots every 50: rows at steps 100 and 200; forgetting of task 0 is
    R[0,0] - R[1,0] = 0.8 - 0.3; each position's transfer compares the area under its curve on its own phase with
    the single-task agent's (0, 0.5, 1.0 at progress 0, 0.5, 1: area 0.5): position 0's (0, 0.5, 0.8) has 0.45,
    position 1's (0.2, 0.4, 0.9) 0.475."""
    success = {
        (0, 0): 0.0, (0, 1): 0.1, (50, 0): 0.5, (50, 1): 0.1, (100, 0): 0.8, (100, 1): 0.2,
        (150, 0): 0.5, (150, 1): 0.4, (200, 0): 0.3, (200, 1): 0.9,
    }  # fmt: skip
    agent = {
        "config": {"tasks": ["reaching", "pressing"], "method": "finetune", "obs": "numeric", "seed": 0,
                   "steps_per_task": 100},
        "labels": ["reaching", "pressing"],
        "phases": [{"positions": [0], "start": 0, "end": 100}, {"positions": [1], "start": 100, "end": 200}],
        "scores": {key: _result(value) for key, value in success.items()},
    }  # fmt: skip
    single = [
        {"task": task, "obs": "numeric", "seed": 0, "step": step, "success_rate": value, "mean_distance_m": 0.5}
        for task in ("reaching", "pressing")
        for step, value in ((0, 0.0), (50, 0.5), (100, 1.0))
    ]
    entry = sequence_metrics({"finetune-numeric-seed0": agent}, single)["success"]["finetune-numeric"]
    assert entry["matrix"] == [[0.8, 0.2], [0.3, 0.9]]
    assert entry["average_performance"] == pytest.approx(0.6)
    assert entry["forgetting"] == pytest.approx([0.5, 0.0])
    # (AUC - AUC_b) / (1 - AUC_b): (0.45 - 0.5) / 0.5 and (0.475 - 0.5) / 0.5
    assert entry["forward_transfer"] == pytest.approx([-0.1, -0.05])
    assert entry["forward_transfer_basis"] == "areas under the training curves"
    assert entry["through"][1][-1] == (1.0, 0.9, 0.0)
    table = sequence_table({"sequence": {"success": {"finetune-numeric": entry}}})
    assert "| one agent | finetune | numeric | 1 | 0.600 | 0.250 | -0.075 |" in table


@pytest.fixture(scope="module")
def ewc_scored_run(tmp_path_factory):
    """EWC through reaching -> pressing beside each task's single-task agent (the forward-transfer reference),
    scored by ``vcrl eval`` on 2 episodes."""
    from vcrl.ppo import PPOConfig, train_ppo
    from vcrl.scoring import EvalConfig, evaluate_run

    run = tmp_path_factory.mktemp("ewc-scored")
    small = {"num_envs": 2, "snapshot_every": 500, "device": "cpu"}
    for task in ("reaching", "pressing"):
        train_ppo(run, PPOConfig(task=task, steps=1000, **small), progress=False)
    train_sequence(run, SequenceConfig(["reaching", "pressing"], "ewc", steps_per_task=1000, **small), progress=False)
    evaluate_run(run, EvalConfig(episodes=2), progress=False, workers=2)
    return run


def test_the_scores_are_the_same_whichever_number_of_workers_took_them(ewc_scored_run, tmp_path):
    """Two scoring processes (the fixture) and one (here), on copies of the same agents: the same numbers."""
    import shutil

    from vcrl.scoring import EvalConfig, evaluate_run

    for part in ("ppo", "sequence"):
        shutil.copytree(ewc_scored_run / part, tmp_path / part)
    evaluate_run(tmp_path, EvalConfig(episodes=2), progress=False, workers=1)
    for name in ("ppo/ppo_eval.csv", "ppo/ppo_eval.json"):
        assert (tmp_path / "eval" / name).read_text() == (ewc_scored_run / "eval" / name).read_text(), name
    here, there = (json.loads((r / "eval" / "cl_scores.json").read_text()) for r in (tmp_path, ewc_scored_run))
    assert here.pop("provenance")["made"] and there.pop("provenance")  # when each was scored differs, nothing else
    assert here == there


def test_vcrl_eval_scores_a_sequence_agent_on_every_position_and_writes_its_matrix_table_and_curves(ewc_scored_run):
    tmp_path = ewc_scored_run
    metrics = json.loads((tmp_path / "eval" / "cl_metrics.json").read_text())
    entry = metrics["sequence"]["distance"]["ewc-numeric"]
    assert entry["tasks"] == ["reaching", "pressing"] and entry["seeds"] == 1
    assert np.shape(entry["matrix"]) == (2, 2) and len(entry["forward_transfer"]) == 2
    assert [len(curve) for curve in entry["through"]] == [5, 5]  # every snapshot on every position
    assert entry["forward_transfer_basis"] == "areas under the training curves"
    table = (tmp_path / "eval" / "cl_sequence.md").read_text()
    assert "| one agent | ewc | numeric | 1 |" in table
    for name in ("cl_sequence_curves.png", "cl_sequence_success.png", "cl_sequence_ewc-numeric_distance.csv"):
        assert (tmp_path / "eval" / name).stat().st_size > 0
    from tests.conftest import rerun_rows
    from vcrl.rerun_io import RerunSink
    from vcrl.run_recording import write_run_recording

    write_run_recording(tmp_path, RerunSink("save", str(tmp_path / "run.rrd")))
    rows = rerun_rows(tmp_path / "run.rrd")
    assert rows["/cl/sequence/ewc-numeric/success/1-pressing"] == 5 and rows["/cl/sequence/ewc-numeric/success/matrix"]


def _as_another_seed(scores: dict, distance_factor: float) -> dict:
    """A run's scores file as another seed's run would write it, every distance ``distance_factor`` times as long."""
    text = json.dumps(scores).replace("seed0", "seed1")
    out = json.loads(text)
    for entry in out["sequences"].values():
        entry["config"]["seed"] = 1
        for row in entry["scores"]:
            row["mean_distance_m"] *= distance_factor
    for row in out["single_rows"]:
        row["seed"], row["mean_distance_m"] = 1, row["mean_distance_m"] * distance_factor
    return out


def test_vcrl_combine_makes_one_table_over_the_seeds_of_runs_scored_apart(ewc_scored_run, tmp_path):
    """Two runs, the second one's distances all twice the first's: the combined matrix is 1.5 times the first's
    and the average performance over the seeds is the mean of the two seeds' averages."""
    from click.testing import CliRunner

    from vcrl.cli import main

    scores = json.loads((ewc_scored_run / "eval" / "cl_scores.json").read_text())
    other = tmp_path / "seed1.json"
    other.write_text(json.dumps(_as_another_seed(scores, 2.0)))
    out = tmp_path / "combined"
    result = CliRunner().invoke(main, ["combine", str(ewc_scored_run), str(other), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "| one agent | ewc | numeric | 2 |" in result.output
    alone = json.loads((ewc_scored_run / "eval" / "cl_metrics.json").read_text())["sequence"]["distance"]["ewc-numeric"]
    both = json.loads((out / "cl_metrics.json").read_text())["sequence"]["distance"]["ewc-numeric"]
    np.testing.assert_allclose(np.array(both["matrix"]), 1.5 * np.array(alone["matrix"]), rtol=1e-12)
    per_seed = both["over_seeds"]["per_seed"]
    assert per_seed["1"]["average_performance"] == pytest.approx(2 * per_seed["0"]["average_performance"])
    assert both["over_seeds"]["average_performance"]["mean"] == pytest.approx(1.5 * alone["average_performance"])
    assert (out / "cl_sequence_curves.png").stat().st_size > 0

    def refused(*sources) -> str:  # vcrl's own error (`vcrl` prints it as one line)
        result = CliRunner().invoke(main, ["combine", *map(str, sources), "--out", str(out)])
        assert isinstance(result.exception, RunError), result.output
        assert "\n" not in str(result.exception)
        return str(result.exception)

    same = refused(ewc_scored_run, ewc_scored_run / "eval" / "cl_scores.json")
    assert "both hold the sequence agent ewc-numeric-seed0: combine runs of different seeds" in same
    made = scores["provenance"]  # what made the scores: vcrl's version and commit, the agents' configurations
    assert made["vcrl_version"] == vcrl.__version__ and made["versions"]["torch"] and "commit" in made
    assert scores["sequences"]["ewc-numeric-seed0"]["config"]["method"] == "ewc"
    assert {c["task"] for c in scores["single_configs"].values()} == {"reaching", "pressing"}
    older = tmp_path / "older.json"
    older.write_text(json.dumps(_as_another_seed(scores, 2.0) | {"provenance": {"vcrl_version": "0.1.0"}}))
    mixed = refused(ewc_scored_run, older)
    assert f"different vcrl versions (cl_scores.json: {vcrl.__version__}, older.json: 0.1.0)" in mixed
    assert "pass --mixed-versions" in mixed
    result = CliRunner().invoke(
        main, ["combine", str(ewc_scored_run), str(older), "--out", str(out), "--mixed-versions"]
    )
    assert result.exit_code == 0, result.output
    other.write_text(json.dumps(json.loads(other.read_text()) | {"episodes": 1}))
    assert "different numbers of episodes ([1, 2])" in refused(ewc_scored_run, other)
    other.write_text("{not json")
    assert "is not a vcrl scores file" in refused(other)
    assert "does not exist: run `vcrl eval` on the run first" in refused(tmp_path)


@pytest.mark.slow  # 1-3 min: every step renders and runs the backbone
def test_an_agent_on_image_features_goes_through_a_sequence_and_is_scored_on_every_task(tmp_path):
    from vcrl.scoring import EvalConfig, evaluate_run

    config = SequenceConfig(
        ["reaching", "pressing"], "ewc", obs="features", steps_per_task=250, num_envs=1, snapshot_every=250
    )
    directory = train_sequence(tmp_path, config, progress=False)
    assert [step for step, _ in snapshots(directory)] == [0, 250, 500]
    evaluate_run(tmp_path, EvalConfig(episodes=1, vision_final_only=True), progress=False)
    entry = json.loads((tmp_path / "eval" / "cl_metrics.json").read_text())["sequence"]["distance"]["ewc-features"]
    assert np.isfinite(np.array(entry["matrix"], dtype=float)).all() and entry["obs"] == "features"


def test_a_run_with_only_a_sequence_agent_is_evaluated_without_single_task_agents(tmp_path):
    from click.testing import CliRunner

    from vcrl.cli import main

    config = SequenceConfig(["pressing"], "l2", steps_per_task=250, num_envs=1, snapshot_every=250, device="cpu")
    train_sequence(tmp_path, config, progress=False)
    result = CliRunner().invoke(main, ["eval", "--run", str(tmp_path), "--episodes", "1", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "| one agent | l2 | numeric | 1 |" in result.output and "ppo_eval.json" not in result.output
    assert not (tmp_path / "eval" / "ppo" / "ppo_eval.json").exists()  # only the cache of scores is there


def test_the_four_task_benchmarks_table_in_the_docs_is_what_vcrl_combine_makes_of_the_stored_scores(tmp_path):
    """docs/cl-benchmark.md shows the table `vcrl combine` printed from the scores kept beside it: no number in it
    is typed by hand, and a change to the metrics that would alter it shows here."""
    from vcrl.scoring import combine_runs

    root = Path(__file__).resolve().parents[1]
    scores = sorted((root / "docs" / "results" / "cl_rl_baselines").glob("*.json"))
    table = sequence_table(combine_runs(scores, tmp_path, mixed_versions=True))  # bc's files record their version
    assert len(table.splitlines()) == 2 + 11  # six one-agent methods, the hypernetwork and four students
    assert table in (root / "docs" / "cl-benchmark.md").read_text()


@pytest.mark.parametrize("coef", ["1", "10"])
def test_the_two_task_bc_rows_in_the_docs_are_what_vcrl_combine_makes_of_the_stored_scores(coef, tmp_path):
    """The bc rows under the reaching -> pressing table are `vcrl combine` of the stored run and the seed-0
    single-task agents; a coefficient other than the default is in the method's cell."""
    from vcrl.scoring import combine_runs

    root = Path(__file__).resolve().parents[1]
    stored = root / "docs" / "results" / "cl_rl_two_tasks_bc"
    table = sequence_table(combine_runs([stored / f"bc-coef{coef}.json", stored / "single-task-seed0.json"], tmp_path))
    (row,) = [line for line in table.splitlines() if line.startswith("| one agent | bc")]
    assert row.startswith("| one agent | bc |" if coef == "1" else f"| one agent | bc, coef {coef} |")
    assert row in (root / "docs" / "cl-benchmark.md").read_text()


def test_two_strengths_of_one_method_are_two_rows_of_one_combined_table(tmp_path):
    """The same method and seed at two coefficients (a coefficient search) are two agents, named by their options."""
    from vcrl.scoring import combine_runs

    stored = Path(__file__).resolve().parents[1] / "docs" / "results" / "cl_rl_two_tasks_bc"
    metrics = combine_runs([stored / "bc-coef1.json", stored / "bc-coef10.json"], tmp_path)
    assert sorted(metrics["sequence"]["success"]) == ["bc-coef10-numeric", "bc-numeric"]
    rows = [line for line in sequence_table(metrics).splitlines() if line.startswith("| one agent")]
    assert [row.split(" | ")[1] for row in rows] == ["bc", "bc, coef 10"]


def test_the_coefficient_search_table_in_the_docs_is_what_vcrl_combine_makes_of_the_stored_scores(tmp_path):
    """Every strength of L2, EWC and bc searched over reaching -> pressing, one row each, as the docs show it."""
    from vcrl.scoring import combine_runs

    results = Path(__file__).resolve().parents[1] / "docs" / "results"
    grid = sorted((results / "cl_rl_two_tasks_grid").glob("*.json"))
    bc = [
        results / "cl_rl_two_tasks_bc" / name for name in ("bc-coef1.json", "bc-coef10.json", "single-task-seed0.json")
    ]
    assert all(json.loads(p.read_text())["provenance"]["vcrl_version"] for p in grid)  # each records what made it
    with pytest.raises(RunError, match="different vcrl versions"):
        combine_runs(grid + bc, tmp_path)
    table = sequence_table(combine_runs(grid + bc, tmp_path, mixed_versions=True))
    assert len(table.splitlines()) == 2 + 12  # four strengths of each of the three methods
    assert table in (Path(__file__).resolve().parents[1] / "docs" / "cl-benchmark.md").read_text()
