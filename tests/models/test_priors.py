"""Each robotic prior on a tiny hand-computed example: its value and the sign of its gradient."""

import math

import numpy as np
import torch

from vcrl.models.priors import (
    EPS,
    PRIOR_WEIGHTS,
    PairSampler,
    causality,
    priors_loss,
    proportionality,
    repeatability,
    slowness,
    variability,
)

A, B = torch.tensor([0]), torch.tensor([1])


def test_slowness_value_and_gradient_shrinks_changes():
    ds = torch.tensor([[1.0, 2.0], [0.0, 0.0]], requires_grad=True)
    value = slowness(ds)
    assert value.item() == 2.5  # (1 + 4 + 0) / 2
    value.backward()
    assert torch.all(ds.grad[0] > 0)  # descending the gradient shrinks the change


def test_variability_pushes_states_apart():
    s = torch.tensor([[0.0, 0.0], [3.0, 4.0]], requires_grad=True)
    value = variability(s, A, B)
    assert math.isclose(value.item(), math.exp(-5.0), rel_tol=1e-5)
    value.backward()
    # descending moves s_0 away from s_1: the gradient points toward s_1
    assert torch.dot(s.grad[0], s[1] - s[0]).item() > 0


def test_proportionality_compares_the_size_of_same_action_changes():
    ds = torch.tensor([[1.0, 0.0], [0.0, 2.0]], requires_grad=True)
    value = proportionality(ds, A, B)
    assert math.isclose(value.item(), 1.0, rel_tol=1e-5)  # (2 - 1)^2
    value.backward()
    assert ds.grad[1, 1] > 0 and ds.grad[0, 0] < 0  # shrink the larger change, grow the smaller


def test_repeatability_weights_change_differences_by_state_similarity():
    s = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    ds = torch.tensor([[1.0, 0.0], [0.0, 0.0]], requires_grad=True)
    value = repeatability(s, ds, A, B)
    assert math.isclose(value.item(), math.exp(-1.0) * 1.0, rel_tol=1e-5)
    value.backward()
    assert ds.grad[0, 0] > 0  # pulls ds_0 toward ds_1


def test_causality_separates_same_action_states_with_different_rewards():
    s = torch.tensor([[0.0, 0.0], [1.0, 1.0]], requires_grad=True)
    value = causality(s, A, B)
    assert math.isclose(value.item(), math.exp(-2.0), rel_tol=1e-5)
    value.backward()
    assert torch.dot(s.grad[0], s[1] - s[0]).item() > 0


def test_gradients_stay_finite_at_zero_changes_and_equal_states():
    s = torch.zeros(2, 4, requires_grad=True)
    ds = torch.zeros(2, 4, requires_grad=True)
    (variability(s, A, B) + proportionality(ds, A, B)).backward()
    assert torch.all(torch.isfinite(s.grad)) and torch.all(torch.isfinite(ds.grad))


def test_weighted_total_and_named_terms():
    s_prev, s = torch.zeros(2, 3), torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    pairs = {"random": (A, B), "same_action": (A, B), "same_action_other_reward": (A, B)}
    total, terms = priors_loss(s_prev, s, pairs)
    assert set(terms) == set(PRIOR_WEIGHTS)
    expected = sum(PRIOR_WEIGHTS[k] * terms[k] for k in terms)
    assert torch.isclose(total, expected)


def test_pair_sampler_finds_same_action_partners_and_never_pairs_a_point_with_itself():
    group = np.array([0, 0, 1, 2, 2, 2, 3])  # 3 and 1 have no partner
    reward = np.array([0.0, 0.0, 1.0, 0.0, 0.5, 0.5, 2.0])
    sampler = PairSampler(group, reward)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(50):
        pairs = sampler.pairs(rng)
        a, b = pairs["same_action"]
        assert np.all(group[a] == group[b]) and np.all(a != b)
        assert set(a) == {0, 1, 3, 4, 5}  # every point with a partner gets one
        ca, cb = pairs["same_action_other_reward"]
        assert np.all(reward[ca] != reward[cb]) and np.all(group[ca] == group[cb])
        seen |= set(zip(a.tolist(), b.tolist()))
    assert {(3, 4), (3, 5), (4, 3), (4, 5), (5, 3), (5, 4)} <= seen  # all partners get drawn


def test_priors_loss_compares_the_states_at_which_the_shared_action_was_taken():
    """Every prior of ``priors_loss`` against its formula (Jonschkowski & Brock 2015,
    thesis 4.2.3) on three hand-made transitions.

    The states before (s_prev, where the shared action was taken) and after (s) differ, so a prior
    that compared the wrong states would give another number: repeatability's and causality's
    similarity weights use s_prev, variability uses s.
    """
    s_prev = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    s = torch.tensor([[0.5, 0.0], [1.0, 1.0], [3.0, 2.0]])
    ds = s - s_prev  # [[0.5, 0], [0, 1], [3, 0]]
    pairs = {
        "random": (torch.tensor([0, 1]), torch.tensor([2, 0])),
        "same_action": (torch.tensor([0, 1]), torch.tensor([1, 2])),
        "same_action_other_reward": (torch.tensor([1]), torch.tensor([2])),
    }
    total, terms = priors_loss(s_prev, s, pairs)
    sq = lambda x: float(torch.sum(torch.as_tensor(x) ** 2))  # noqa: E731
    expected = {
        "slowness": (0.25 + 1.0 + 9.0) / 3,
        # exp(-||s_a - s_b||) of the states reached: pairs (0, 2) and (1, 0)
        "variability": (math.exp(-math.sqrt(sq(s[0] - s[2]) + EPS)) + math.exp(-math.sqrt(sq(s[1] - s[0]) + EPS))) / 2,
        "proportionality": (
            (math.sqrt(1.0 + EPS) - math.sqrt(0.25 + EPS)) ** 2 + (math.sqrt(9.0 + EPS) - math.sqrt(1.0 + EPS)) ** 2
        )
        / 2,
        # similarity of the states where the action was taken:
        # ||s_prev_0 - s_prev_1||^2 = 1, ||s_prev_1 - s_prev_2||^2 = 5
        "repeatability": (math.exp(-1.0) * sq(ds[0] - ds[1]) + math.exp(-5.0) * sq(ds[1] - ds[2])) / 2,
        "causality": math.exp(-5.0),
    }
    for name, value in expected.items():
        assert math.isclose(terms[name].item(), value, rel_tol=1e-5), name
    assert math.isclose(total.item(), sum(PRIOR_WEIGHTS[k] * v for k, v in expected.items()), rel_tol=1e-5)
