"""The thesis's formulas on small hand-made cases: the SRL loss and its optimiser, the agent hypernetwork's
loss, the SRL batches and normalisation, and an evaluation's mean distance and success."""

import numpy as np
import pytest
import torch
from torch import nn

from vcrl.models.learners import SRLLearner
from vcrl.models.srl import InverseModel, RewardModel, srl_loss


def _constant(model: nn.Module, value) -> nn.Module:
    """``model`` with every weight zero and its output layer's bias ``value``: it predicts ``value`` everywhere."""
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.net[-1].bias.copy_(torch.as_tensor(value, dtype=torch.float32))
    return model


def test_the_srl_loss_is_priors_plus_10_l1_inverse_plus_5_l1_reward_on_fixed_heads():
    """Thesis eq. 4.5-4.7 with heads that predict a constant: the inverse and reward terms are plain mean
    absolute errors worked out by hand."""
    from vcrl.models.priors import priors_loss

    s_prev = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]).repeat(1, 64)  # (3, 128)
    s = s_prev + torch.tensor([[0.5, 0.0], [0.0, -0.5], [1.0, 1.0]]).repeat(1, 64)
    action = torch.tensor([[0.2, -0.4, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.5, 0.5]])
    reward = torch.tensor([0.25, -0.5, 1.0])
    pairs = {
        "random": (torch.tensor([0, 1, 2]), torch.tensor([1, 2, 0])),
        "same_action": (torch.tensor([0]), torch.tensor([2])),
        "same_action_other_reward": (torch.tensor([0]), torch.tensor([2])),
    }
    inverse = _constant(InverseModel(), [0.1, 0.1, 0.1])
    reward_model = _constant(RewardModel(), [0.5])
    total, terms = srl_loss(s_prev, s, action, reward, inverse, reward_model, pairs)
    inverse_l1 = (0.1 + 0.5 + 0.9 + 0.1 + 0.1 + 0.1 + 1.1 + 0.4 + 0.4) / 9
    reward_l1 = (0.25 + 1.0 + 0.5) / 3
    priors, _ = priors_loss(s_prev, s, pairs)
    assert terms["inverse"].item() == pytest.approx(inverse_l1)
    assert terms["reward"].item() == pytest.approx(reward_l1)
    assert terms["priors"].item() == pytest.approx(priors.item())
    assert total.item() == pytest.approx(priors.item() + 10 * inverse_l1 + 5 * reward_l1)


@pytest.mark.parametrize("name", ["oracle", "forgetting", "csrl"])
def test_the_srl_optimiser_decays_only_the_inverse_model_and_steps_down_by_a_quarter_every_5_epochs(name):
    """Thesis Table 4.3/4.4: Adam at 0.003, weight decay 0.08 on the inverse model only, step decay (5, 0.25);
    each task its own heads, a new optimiser and a restarted decay."""
    torch.manual_seed(0)
    learner = SRLLearner(12, ["reaching", "pushing"], name, seed=0)
    for task in (0, 1):
        learner.start_task(task)
        (optimizer, _), (scheduler,) = learner.configure_optimizers()
        decayed = {id(p) for g in optimizer.param_groups if g["weight_decay"] > 0 for p in g["params"]}
        assert decayed == {id(p) for p in learner.inverse[task].parameters()}
        assert {g["weight_decay"] for g in optimizer.param_groups} == {0.0, 0.08}
        trained = {id(p) for g in optimizer.param_groups for p in g["params"]}
        assert {id(p) for p in learner.reward_models[task].parameters()} <= trained
        other = 1 - task
        assert not {id(p) for p in learner.inverse[other].parameters()} & trained  # the other task's heads
        assert not {id(p) for p in learner.reward_models[other].parameters()} & trained
        rates = []
        for _ in range(11):
            rates.append(optimizer.param_groups[0]["lr"])
            optimizer.step()
            scheduler.step()  # once an epoch
        assert rates[0] == pytest.approx(3e-3)  # the decay starts again at every task
        assert rates[4] == pytest.approx(3e-3) and rates[5] == pytest.approx(3e-3 * 0.25)
        assert rates[10] == pytest.approx(3e-3 * 0.25**2)


def _constant_hypernet(regulariser: bool):
    from vcrl.models.agent_hypernet import AgentHyperNet

    module = AgentHyperNet([("w", [2]), ("b", [1])], ["reaching", "pushing"], hidden=(4,), regulariser=regulariser)
    with torch.no_grad():
        module.hnet.net[-1].weight.zero_()  # every embedding then generates the output layer's bias
    return module


def _set_output(module, values):
    with torch.no_grad():
        module.hnet.net[-1].bias.copy_(torch.tensor(values))


def test_the_agent_hypernetworks_loss_is_the_huber_norm_to_the_agent_plus_the_huber_norm_to_h_star():
    """Thesis eq. 4.12/4.13: sum over entries of huber(x) = x^2 / 2 for |x| <= 1, |x| - 1/2 beyond."""
    module = _constant_hypernet(regulariser=True)
    _set_output(module, [0.2, -3.0, 1.5])
    module.start_task(0, {"w": torch.zeros(2), "b": torch.zeros(1)})
    terms = module.loss_terms()
    assert terms["task_loss"].item() == pytest.approx(0.5 * 0.2**2 + (3.0 - 0.5) + (1.5 - 0.5))
    assert terms["regulariser"].item() == 0.0  # no earlier task
    module.finish_task()
    module.start_task(1, {"w": torch.tensor([1.0, -1.0]), "b": torch.tensor([1.5])})  # h* = [0.2, -3.0, 1.5]
    _set_output(module, [0.7, -1.0, 1.5])
    terms = module.loss_terms()
    task = 0.5 * 0.3**2 + 0.0 + 0.0
    regulariser = 0.5 * 0.5**2 + (2.0 - 0.5) + 0.0
    assert terms["task_loss"].item() == pytest.approx(task)
    assert terms["regulariser"].item() == pytest.approx(regulariser)
    assert terms["loss"].item() == pytest.approx(task + regulariser)

    plain = _constant_hypernet(regulariser=False)
    _set_output(plain, [0.2, -3.0, 1.5])
    plain.start_task(0, {"w": torch.zeros(2), "b": torch.zeros(1)})
    plain.finish_task()
    plain.start_task(1, {"w": torch.tensor([1.0, -1.0]), "b": torch.tensor([1.5])})
    _set_output(plain, [0.7, -1.0, 1.5])
    assert plain.loss_terms()["regulariser"].item() == 0.0
    assert plain.loss_terms()["task_loss"].item() == pytest.approx(task)


def test_srl_batches_pair_points_of_one_previous_action_and_causality_pairs_differ_in_reward(encoded):
    """Thesis 4.2.2-4.2.3 on a recorded dataset: a same-action pair shares a_{t-1} (the action that led to
    o_t) at two different states; a causality pair also differs in reward; the statistics are the training
    split's mean and range (mean normalisation)."""
    from vcrl.dataset import Dataset
    from vcrl.encode import TaskData

    run, _ = encoded
    data, dataset = TaskData.load(run, "reaching"), Dataset(run, "reaching")
    points = dataset.points(dataset.split_indices(False))
    for name, values in (("feature", points.features), ("action", points.prev_action)):
        np.testing.assert_allclose(data.stats[f"{name}_mean"], values.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(data.stats[f"{name}_scale"], values.max(0) - values.min(0), rtol=1e-5, atol=1e-6)
    assert data.stats["reward_mean"].item() == pytest.approx(points.reward.mean(), rel=1e-5)
    assert data.stats["reward_scale"].item() == pytest.approx(np.ptp(points.reward), rel=1e-5)
    rng = np.random.default_rng(0)
    pairs_seen = causality_seen = 0
    for batch in data.batches(rng, batch_size=64, count=5):
        a, b = batch["pairs"]["same_action"]
        assert len(a) > 0 and torch.all(a < 64) and torch.all(b >= 64)  # anchors first, then their partners
        torch.testing.assert_close(batch["prev_action"][a], batch["prev_action"][b], rtol=0, atol=0)
        assert torch.all((batch["features"][a] - batch["features"][b]).abs().amax(1) > 0)  # at another state
        ca, cb = batch["pairs"]["same_action_other_reward"]
        assert torch.all(batch["reward"][ca] != batch["reward"][cb])
        torch.testing.assert_close(batch["prev_action"][ca], batch["prev_action"][cb], rtol=0, atol=0)
        pairs_seen, causality_seen = pairs_seen + len(a), causality_seen + len(ca)
    assert causality_seen > 0 and pairs_seen == 5 * 64  # every training point has a partner


def test_an_evaluation_scores_the_mean_distance_over_every_step_and_success_at_the_last(monkeypatch):
    """Thesis 5.1's metric on episodes whose distances are known: with zero actions the arm holds still, so the
    mean distance over the 250 steps is the start's distance; with the scripted controller that reaches the target
    and then leaves it, the mean of the distances after each step, and success is judged at the last step only."""
    from vcrl.envs.robot import EPISODE_STEPS
    from vcrl.envs.vec import ACTION_DIM, IiwaBatch
    from vcrl.scoring import episodes as scoring  # where evaluate_policy builds its world
    from vcrl.scoring import evaluate_policy

    seed, n, leave_at = 7, 3, 200

    batch = IiwaBatch("reaching", n, "numeric", seed=seed)
    _, info = batch.reset()
    start = np.asarray(info["distance_m"], dtype=float)
    batch.close()
    score = evaluate_policy("reaching", "numeric", lambda obs: np.zeros((len(obs), ACTION_DIM)), n, seed)
    assert score.mean_distance_m == pytest.approx(start.mean(), abs=1e-4)
    assert score.success_rate == pytest.approx(np.mean(start < 0.1))

    def scripted(batch, step, leave):  # reach with the task's controller; from ``leave_at`` on, lift the shoulder
        if leave and step >= leave_at:
            return np.tile([0.0, -1.0, 0.0], (n, 1))
        return batch.task.scripted_action(batch.raw_state())

    class Watched(IiwaBatch):  # the evaluation's own world, so that its actor can ask it for the raw state
        latest = None

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            Watched.latest = self

    monkeypatch.setattr(scoring, "IiwaBatch", Watched)
    for leave in (False, True):
        batch = IiwaBatch("reaching", n, "numeric", seed=seed)
        batch.reset()
        distances, successes = [], []
        for t in range(EPISODE_STEPS):
            _, _, _, info = batch.step(scripted(batch, t, leave))
            distances.append(np.asarray(info["distance_m"], dtype=float))
            successes.append(np.asarray(info["success"], dtype=bool))
        batch.close()
        steps = iter(range(EPISODE_STEPS))

        def actor(obs, steps=steps, leave=leave):
            return scripted(Watched.latest, next(steps), leave)

        score = evaluate_policy("reaching", "numeric", actor, n, seed)
        assert score.mean_distance_m == pytest.approx(np.mean(distances), rel=1e-6)
        assert score.success_rate == pytest.approx(successes[-1].mean())
        if leave:  # within reach along the way, gone at the end: no success
            assert np.stack(successes).any(axis=0).all() and score.success_rate == 0.0
        else:
            assert score.success_rate > 0
