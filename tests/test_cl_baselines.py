"""The SRL baselines' mechanisms against their formulas on small hand-made cases: online EWC's Fisher and
penalty, synaptic intelligence's path integral and importance on a quadratic whose path is known, replay's
coresets and batch mixture, and how replay and multitask weigh the tasks' losses."""

import numpy as np
import pytest
import torch

from tests.conftest import TASKS
from vcrl.encode import BATCH_SIZE, TaskData, _EpochLoader, rehearsal_sources
from vcrl.learners import make_learner
from vcrl.models.learners import SRLLearner
from vcrl.models.regularisers import (
    diagonal_fisher,
    flat,
    online_fisher,
    quadratic_penalty,
    si_importance,
    si_path_step,
)


def test_the_fisher_is_the_mean_squared_gradient_and_online_ewc_adds_it_to_the_decayed_one():
    """A linear model w . x with a squared error per mini-batch: each batch's gradient is (w . x - y) x."""
    w = torch.tensor([0.5, -1.0], requires_grad=True)
    batches = [(torch.tensor([1.0, 2.0]), 0.0), (torch.tensor([-1.0, 0.5]), 1.0), (torch.tensor([3.0, 0.0]), 2.0)]
    losses = [lambda x=x, y=y: 0.5 * (w @ x - y) ** 2 for x, y in batches]
    by_hand = np.mean([((0.5 * x[0] - x[1] - y) * x).numpy() ** 2 for x, y in batches], axis=0)
    fisher = diagonal_fisher([w], losses)
    # residuals -1.5, -2, -0.5: (-1.5 * [1, 2])^2 = [2.25, 9]; (-2 * [-1, .5])^2 = [4, 1]; (-.5 * [3, 0])^2 = [2.25, 0]
    np.testing.assert_allclose(by_hand, [(2.25 + 4 + 2.25) / 3, (9 + 1) / 3], rtol=1e-6)
    np.testing.assert_allclose(fisher.numpy(), by_hand, rtol=1e-6)
    np.testing.assert_allclose(online_fisher(torch.tensor([1.0, 4.0]), fisher, 0.5).numpy(), [0.5, 2.0] + by_hand)


def test_the_ewc_penalty_is_lambda_times_the_fisher_weighted_squared_distance_to_the_anchor():
    learner = SRLLearner(5, TASKS, "ewc", options={"lambda_": 4.0})
    size = learner.encoder.num_params
    theta = flat(learner.encoder.weights)
    anchor = theta.clone()
    anchor[:3] -= torch.tensor([1.0, -2.0, 0.5])  # three weights moved since the last task
    fisher = torch.zeros(size)
    fisher[:4] = torch.tensor([2.0, 0.25, 0.0, 9.0])  # the fourth matters but did not move
    learner.anchor.copy_(anchor)
    learner.importance.copy_(fisher)
    penalty, grad = learner.penalty_gradient()
    # lambda * (2 * 1^2 + 0.25 * 2^2 + 0 * 0.5^2 + 9 * 0^2) = 4 * 3: Continual World's form, no 1/2
    assert penalty.item() == pytest.approx(12.0, rel=1e-5)
    expected = torch.zeros(size)
    expected[:3] = 2 * 4.0 * torch.tensor([2.0 * 1.0, 0.25 * -2.0, 0.0])  # 2 lambda F (theta - theta*)
    torch.testing.assert_close(grad, expected, rtol=1e-5, atol=1e-6)
    value, gradient = quadratic_penalty(torch.tensor([1.0, 2.0]), torch.zeros(2), torch.tensor([3.0, 0.5]), 0.5)
    assert value.item() == pytest.approx(0.5 * (3 * 1 + 0.5 * 4)) and gradient.tolist() == [3.0, 1.0]


def test_si_importance_on_a_quadratic_is_the_path_integral_of_gradient_descent_over_the_squared_move():
    """L = 1/2 (a1 t1^2 + a2 t2^2) by gradient descent with step eta: t(n) = (1 - eta a)^n t(0), each step
    lowers the loss by -g . dt = eta a^2 t(n)^2 per weight, so omega = eta a^2 t0^2 sum_n (1 - eta a)^(2n)."""
    a, eta, t0, steps, xi = torch.tensor([1.0, 4.0]), 0.1, torch.tensor([2.0, -1.0]), 30, 1e-3
    theta, omega = t0.clone(), torch.zeros(2)
    for _ in range(steps):
        grad = a * theta
        step = -eta * grad
        omega = si_path_step(omega, grad, step)
        theta = theta + step
    r = (1 - eta * a) ** 2
    by_hand = eta * a**2 * t0**2 * (1 - r**steps) / (1 - r)
    torch.testing.assert_close(omega, by_hand, rtol=1e-5, atol=0)
    end = t0 * (1 - eta * a) ** steps
    importance = si_importance(torch.tensor([0.5, 0.0]), omega, t0, theta, xi)
    torch.testing.assert_close(
        importance, torch.tensor([0.5, 0.0]) + by_hand / ((end - t0) ** 2 + xi), rtol=1e-5, atol=0
    )
    # a weight whose path went up the loss (omega < 0) beyond what it had: clamped at 0, as Zenke et al.'s code does
    uphill = si_importance(torch.tensor([0.5, 0.5]), torch.tensor([-2.0, -0.1]), torch.zeros(2), torch.ones(2), 0.0)
    torch.testing.assert_close(uphill, torch.tensor([0.0, 0.4]))


def test_replay_and_multitask_weigh_the_earlier_tasks_as_their_formulas_say(monkeypatch):
    losses = {0: torch.tensor(1.0), 1: torch.tensor(3.0), 2: torch.tensor(8.0)}
    for name, expected in (("replay", (8.0 + (1.0 + 3.0) / 2) / 2), ("multitask", (8.0 + 1.0 + 3.0) / 3)):
        learner = SRLLearner(5, ["reaching", "pushing", "reaching"], name)
        monkeypatch.setattr(learner, "srl_task_loss", lambda batch, k, weights=None: (losses[k], {}, None))
        terms = {}
        total = learner.rehearsed_loss(losses[2], [{"position": 0}, {"position": 1}], terms)
        assert total.item() == pytest.approx(expected) and terms["rehearsal"].item() == pytest.approx(2.0)


def test_a_coreset_keeps_same_action_partners_together_and_replay_batches_mix_every_earlier_task(encoded):
    run, _ = encoded
    datas = {task: TaskData.load(run, task) for task in TASKS}
    data = datas["reaching"]
    core = data.coreset(300, np.random.default_rng(0))
    assert core.points == 300 and core.stats is data.stats
    # every stored group is whole but the last one drawn, which may be cut
    full = {g: n for g, n in zip(*np.unique(data.sampler.group, return_counts=True))}
    kept = dict(zip(*np.unique(core.sampler.group, return_counts=True)))
    cut = [g for g, n in kept.items() if n != full[g]]
    assert len(cut) <= 1 and sum(n >= 2 for n in kept.values()) > 10
    assert np.array_equal(core.coreset(300, np.random.default_rng(5)).train["reward"], core.train["reward"])
    with pytest.raises(Exception, match="more than the"):
        data.coreset(data.points + 1, np.random.default_rng(0))
    # replay at the third position: a batch of BATCH_SIZE anchors split over the two earlier positions
    labels = ["reaching", "pushing", "reaching@2"]
    replay = make_learner("replay", {"points": 300})
    sources = rehearsal_sources(replay, 2, labels, datas, seed=0)
    assert [(j, size) for j, _, size in sources] == [(0, BATCH_SIZE // 2), (1, BATCH_SIZE // 2)]
    assert all(d.points == 300 for _, d, _ in sources)
    batch = next(iter(_EpochLoader(datas["reaching"], np.random.default_rng(0), 1, sources)))
    assert [b["position"] for b in batch["rehearsal"]] == [0, 1]
    for (_, _, size), replayed in zip(sources, batch["rehearsal"]):
        a, b = replayed["pairs"]["same_action"]
        assert len(replayed["reward"]) == size + len(a) and len(a) > 0
        # a partner is a stored point of the same action: the same previous action and features' source
        torch.testing.assert_close(replayed["prev_action"][a], replayed["prev_action"][b])
    multitask = rehearsal_sources(make_learner("multitask"), 2, labels, datas, seed=0)
    assert [(j, d.points, size) for j, d, size in multitask] == [
        (0, datas["reaching"].points, BATCH_SIZE),
        (1, datas["pushing"].points, BATCH_SIZE),
    ]
    assert (
        rehearsal_sources(make_learner("ewc"), 2, labels, datas, seed=0)
        == []
        == rehearsal_sources(replay, 0, labels, datas, 0)
    )


def test_a_refitted_probe_tells_a_task_forgotten_from_one_whose_latent_only_moved(encoded):
    """The forgetting model after reaching, its latent units then permuted (every bit of information kept, moved to
    other units): the probe frozen after reaching reads the moved latent far worse, a probe refitted with the same
    budget reads it as well as before; and the metrics of a refitted probe on a hand-made case."""
    from vcrl.encode import error_columns, probe_errors, refit_probe_errors
    from vcrl.models.learners import load_learner

    run, _ = encoded
    learner = load_learner(run / "encode" / "forgetting-seed0" / "task-0-reaching.ckpt")
    datas = {task: TaskData.load(run, task) for task in TASKS}
    learner.labels, learner.tasks = learner.labels[:1], learner.tasks[:1]  # the sequence so far: reaching
    frozen_before = error_columns(probe_errors(learner, datas, 0)["reaching"][0])["mean_abs_error"]
    (refit_before,) = refit_probe_errors(learner, datas, epochs=3, probe_steps=1)
    permutation = torch.randperm(128, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        weight, bias = learner.encoder.weights[-2], learner.encoder.weights[-1]  # the 256 -> 128 layer
        weight.copy_(weight[permutation]), bias.copy_(bias[permutation])
    frozen_after = error_columns(probe_errors(learner, datas, 0)["reaching"][0])["mean_abs_error"]
    (refit_after,) = refit_probe_errors(learner, datas, epochs=3, probe_steps=1)
    assert refit_after["updates"] == max(1, datas["reaching"].points // BATCH_SIZE) * 3
    # measured: frozen 0.124 -> 0.190, refitted 0.119 -> 0.111
    assert frozen_after > 1.3 * frozen_before, (frozen_before, frozen_after)
    assert refit_after["mean_abs_error"] < 0.7 * frozen_after
    assert refit_after["mean_abs_error"] == pytest.approx(refit_before["mean_abs_error"], rel=0.15)

    from vcrl.cl_metrics import refit_metrics

    matrix = np.array([[0.1, np.nan, np.nan], [0.3, 0.2, np.nan], [0.4, 0.5, 0.25]])
    metrics = refit_metrics(matrix, np.array([0.15, 0.2, 0.3]))
    assert metrics["forgetting"] == pytest.approx([0.05, 0.0, 0.05])
    assert metrics["mean_forgetting"] == pytest.approx(0.025) and metrics["average"] == pytest.approx(0.65 / 3)
