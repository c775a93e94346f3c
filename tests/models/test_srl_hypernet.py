"""The encoder on weights it does not own, the hypernetwork's size, and the look-ahead regulariser."""

import copy

import torch

from vcrl.models.hypernet import HyperNetwork, adam_candidate_step, output_regulariser
from vcrl.models.srl import Encoder, InverseModel, RewardModel, srl_loss


def test_hypernetwork_output_size_is_the_encoders_parameter_count():
    for feature_dim, expected in ((1024, 296_064), (1280, 361_600)):
        encoder = Encoder(feature_dim)
        assert encoder.num_params == expected == sum(p.numel() for p in encoder.parameters())
        assert HyperNetwork(encoder.param_shapes).num_outputs == expected


def test_encoder_on_generated_weights_equals_one_with_those_weights_loaded():
    torch.manual_seed(0)
    shell = Encoder(16, own_weights=False)
    hnet = HyperNetwork(shell.param_shapes)
    task = hnet.add_task()
    generated = hnet(task)
    owner = Encoder(16)
    with torch.no_grad():
        for p, w in zip(owner.weights, generated):
            p.copy_(w)
    features, prev_action = torch.randn(5, 16), torch.rand(5, 3) * 2 - 1
    torch.testing.assert_close(shell(features, prev_action, weights=generated), owner(features, prev_action))
    assert shell(features, prev_action, weights=generated).shape == (5, 128)


def test_srl_loss_logs_every_term_and_flows_into_the_encoder():
    torch.manual_seed(0)
    encoder, inverse, reward = Encoder(8), InverseModel(), RewardModel()
    f_prev, f = torch.randn(6, 8), torch.randn(6, 8)
    a_prev_prev, a_prev = torch.zeros(6, 3), torch.rand(6, 3)
    pairs = {
        "random": (torch.arange(6), torch.arange(6).flip(0)),
        "same_action": (torch.tensor([0]), torch.tensor([1])),
        "same_action_other_reward": (torch.tensor([0]), torch.tensor([1])),
    }
    total, terms = srl_loss(
        encoder(f_prev, a_prev_prev), encoder(f, a_prev), a_prev, torch.rand(6), inverse, reward, pairs
    )
    assert {"prior/slowness", "prior/causality", "priors", "inverse", "reward", "total"} <= set(terms)
    total.backward()
    assert all(p.grad is not None and torch.any(p.grad != 0) for p in encoder.parameters())


def _fit(hnet, optimizer, task, target_fn, steps, targets=None, lookahead=True):
    """Regress the generated linear map of ``task`` onto ``target_fn``; optionally protect ``targets``."""
    x = torch.randn(64, 4)
    for _ in range(steps):
        optimizer.zero_grad()
        w, b = hnet(task)
        loss = torch.mean((x @ w.T + b - target_fn(x)) ** 2)
        if targets:
            loss.backward(retain_graph=True)
            delta = adam_candidate_step(optimizer, hnet.theta()) if lookahead else None
            output_regulariser(hnet, targets, delta, beta=1.0).backward()
        else:
            loss.backward()
        optimizer.step()
    return loss.item()


def test_output_regulariser_keeps_the_first_task_while_learning_the_second():
    drift = {}
    for protect in (False, True):
        torch.manual_seed(0)
        hnet = HyperNetwork([(2, 4), (2,)], hidden=(64, 64))
        first, second = hnet.add_task(), hnet.add_task()
        optimizer = torch.optim.Adam(hnet.parameters(), lr=3e-3)
        w1, w2 = torch.randn(2, 4), torch.randn(2, 4)
        assert _fit(hnet, optimizer, first, lambda x, w=w1: x @ w.T, 600) < 0.05
        before = hnet.frozen_targets([first])
        theta_before = torch.cat([p.detach().flatten().clone() for p in hnet.theta().values()])
        final = _fit(hnet, optimizer, second, lambda x, w=w2: x @ w.T, 600, targets=before if protect else None)
        assert final < 0.1  # the second task is learnt either way
        theta_after = torch.cat([p.detach().flatten() for p in hnet.theta().values()])
        assert torch.norm(theta_after - theta_before) > 0.05  # the hypernetwork's own weights moved, not just e_2
        drift[protect] = torch.norm(hnet.flat(first) - before[first]).item()
    ratio = drift[True] / drift[False]
    print(f"first-task drift with / without the regulariser: {drift[True]:.2e} / {drift[False]:.2e} = {ratio:.2e}")
    assert ratio < 0.2


def test_adam_candidate_step_is_the_step_adam_then_takes():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(3):  # give Adam some history
        optimizer.zero_grad()
        net(torch.randn(4, 3)).pow(2).sum().backward()
        optimizer.step()
    optimizer.zero_grad()
    net(torch.randn(4, 3)).pow(2).sum().backward()
    params = dict(net.named_parameters())
    delta = adam_candidate_step(optimizer, params)
    before = copy.deepcopy({k: v.detach().clone() for k, v in params.items()})
    optimizer.step()
    for name, p in params.items():
        torch.testing.assert_close(p.detach() - before[name], delta[name], rtol=1e-4, atol=1e-7)


def test_the_chunked_candidate_step_equals_whole_tensor_adam(monkeypatch):
    """The candidate step in cache-sized chunks (chunks of 7 entries here, ragged at the end) against
    Adam's update written out on whole tensors, after some history and at the first step."""
    from vcrl.models import hypernet

    monkeypatch.setattr(hypernet, "CANDIDATE_CHUNK", 7)
    torch.manual_seed(0)
    net = torch.nn.Linear(5, 4)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    for steps in range(3):
        optimizer.zero_grad()
        net(torch.randn(6, 5)).pow(2).sum().backward()
        params = dict(net.named_parameters())
        delta = adam_candidate_step(optimizer, params)
        for name, p in params.items():
            state = optimizer.state.get(p, {})
            m, v = state.get("exp_avg", torch.zeros_like(p)), state.get("exp_avg_sq", torch.zeros_like(p))
            t = steps + 1
            m1, v1 = 0.9 * m + 0.1 * p.grad, 0.999 * v + 0.001 * p.grad**2
            expected = -1e-2 * (m1 / (1 - 0.9**t)) / (torch.sqrt(v1 / (1 - 0.999**t)) + 1e-8)
            torch.testing.assert_close(delta[name], expected, rtol=1e-5, atol=1e-8)
        optimizer.step()


def test_shifted_output_equals_the_hypernetwork_on_shifted_weights():
    from torch.func import functional_call

    from vcrl.models.hypernet import _shifted_output

    torch.manual_seed(0)
    hnet = HyperNetwork([(3, 5), (3,)], hidden=(8, 8))
    task = hnet.add_task()
    delta = {name: 0.1 * torch.randn_like(p) for name, p in hnet.theta().items()}
    shifted = {name: p + delta[name] for name, p in hnet.theta().items()}
    expected = functional_call(hnet.net, shifted, (hnet.embeddings[task],))
    torch.testing.assert_close(_shifted_output(hnet, hnet.embeddings[task], delta), expected)


def test_the_look_ahead_regulariser_over_k_earlier_tasks_is_the_sum_of_its_terms():
    """The earlier tasks go through the hypernetwork in one batch; value and gradient stay
    beta / (T - 1) * sum_t ||h*(e_t) - h(e_t; Theta + dTheta)||^2, written out term by term here."""
    torch.manual_seed(0)
    hnet = HyperNetwork([(5, 7), (5,)], embedding_dim=4, hidden=(8, 8))
    for _ in range(5):
        hnet.add_task()
    targets = {t: torch.randn(hnet.num_outputs) for t in range(4)}  # four earlier tasks
    delta = {name: 0.01 * torch.randn_like(p) for name, p in hnet.theta().items()}
    batched = output_regulariser(hnet, targets, delta, beta=0.7)
    (grad_batched,) = torch.autograd.grad(batched, [hnet.net[-1].weight])
    by_hand = 0.0
    for t, target in targets.items():
        shifted = {name: p + delta[name] for name, p in hnet.theta().items()}
        by_hand = by_hand + torch.sum((hnet.flat(t, shifted) - target) ** 2)
    by_hand = 0.7 / 4 * by_hand
    (grad_by_hand,) = torch.autograd.grad(by_hand, [hnet.net[-1].weight])
    assert torch.allclose(batched, by_hand, rtol=1e-5) and torch.allclose(
        grad_batched, grad_by_hand, rtol=1e-4, atol=1e-7
    )


def test_the_candidate_step_into_kept_tensors_is_the_same_step_in_the_same_memory():
    torch.manual_seed(0)
    net = torch.nn.Linear(5, 4)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    params, kept, where = dict(net.named_parameters()), {}, None
    for _ in range(3):
        optimizer.zero_grad()
        net(torch.randn(6, 5)).pow(2).sum().backward()
        fresh = {k: v.clone() for k, v in adam_candidate_step(optimizer, params).items()}
        delta = adam_candidate_step(optimizer, params, into=kept)
        for name in params:
            torch.testing.assert_close(delta[name], fresh[name], rtol=0, atol=0)
        assert where is None or where == {k: v.data_ptr() for k, v in delta.items()}  # no new tensors
        where = {k: v.data_ptr() for k, v in delta.items()}
        optimizer.step()
    assert set(kept) == set(params)
