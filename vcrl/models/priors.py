"""The five robotic priors (Jonschkowski & Brock 2015; thesis 2.2.3 and 4.2.3) and their pairs.

Each prior is a small vectorised function of latent states; thesis 4.2.3 (eq. 4.4) gives the
weights. A *transition* is ``s_prev -> s`` under one action, with ``ds = s - s_prev``:
``s_prev`` is the state at which the action was taken (Jonschkowski & Brock's ``s_t``),
``s`` the state it led to (``s_{t+1}``). Pairs ``(a, b)`` are index tensors into a batch of
transitions: the same action (proportionality, repeatability), the same action with
different rewards (causality), or random (variability). Repeatability and causality ask
how alike the two states were *when* the shared action was taken, so they compare
``s_prev``. Every norm carries an epsilon so gradients stay finite at zero.
"""

from __future__ import annotations

import numpy as np
import torch

EPS = 1e-6
PRIOR_WEIGHTS = {  # thesis 4.2.3, eq. 4.4
    "slowness": 0.05,
    "variability": 3.0,
    "proportionality": 0.05,
    "repeatability": 0.05,
    "causality": 4.0,
}


def _norm(x: torch.Tensor) -> torch.Tensor:
    """(..., d) -> (...): the Euclidean norm with an epsilon inside the root."""
    return torch.sqrt(torch.sum(x * x, dim=-1) + EPS)


def slowness(ds: torch.Tensor) -> torch.Tensor:
    """E ||ds||^2: states change slowly. ``ds``: (batch, d)."""
    return torch.mean(torch.sum(ds * ds, dim=-1))


def variability(s: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """E exp(-||s_a - s_b||) over random pairs: different moments get different states."""
    return torch.mean(torch.exp(-_norm(s[a] - s[b])))


def proportionality(ds: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """E (||ds_b|| - ||ds_a||)^2 over same-action pairs: the same action moves as far."""
    return torch.mean((_norm(ds[b]) - _norm(ds[a])) ** 2)


def repeatability(s: torch.Tensor, ds: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """E exp(-||s_a - s_b||^2) ||ds_a - ds_b||^2 over same-action pairs: similar states, same action, same change.

    ``s`` (batch, d): the states at which the actions were taken (``s_prev`` of ``priors_loss``)."""
    similarity = torch.exp(-torch.sum((s[a] - s[b]) ** 2, dim=-1))
    return torch.mean(similarity * torch.sum((ds[a] - ds[b]) ** 2, dim=-1))


def causality(s: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """E exp(-||s_a - s_b||^2) over same-action pairs with different rewards: they must differ in state.

    ``s`` (batch, d): the states at which the actions were taken (``s_prev`` of ``priors_loss``)."""
    return torch.mean(torch.exp(-torch.sum((s[a] - s[b]) ** 2, dim=-1)))


def priors_loss(
    s_prev: torch.Tensor,
    s: torch.Tensor,
    pairs: dict[str, tuple[torch.Tensor, torch.Tensor]],
    weights: dict[str, float] = PRIOR_WEIGHTS,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The weighted sum of the priors (thesis eq. 4.4) and each term under its own name.

    ``s_prev`` (batch, d): latent states at which each transition's action was taken; ``s``
    (batch, d): the states they led to. Variability compares ``s``; repeatability and causality
    compare ``s_prev`` (the states of the shared action); the changes are ``s - s_prev``.

    ``pairs`` holds index pairs ``"random"``, ``"same_action"`` and ``"same_action_other_reward"``;
    a prior whose pairs are empty contributes zero.
    """
    ds = s - s_prev
    terms = {"slowness": slowness(ds)}
    zero = s.new_zeros(())
    a, b = pairs["random"]
    terms["variability"] = variability(s, a, b) if len(a) else zero
    a, b = pairs["same_action"]
    terms["proportionality"] = proportionality(ds, a, b) if len(a) else zero
    terms["repeatability"] = repeatability(s_prev, ds, a, b) if len(a) else zero
    a, b = pairs["same_action_other_reward"]
    terms["causality"] = causality(s_prev, a, b) if len(a) else zero
    total = sum(weights[name] * value for name, value in terms.items())
    return total, terms


class PairSampler:
    """Same-action partners among transitions, within one batch-episode step, never across episodes.

    ``group`` labels each transition with the action that caused it (transitions with equal
    labels applied the same action: the recording copied it). Sampling is vectorised.
    """

    def __init__(self, group: np.ndarray, reward: np.ndarray, reward_tolerance: float = 1e-6):
        self.group = np.asarray(group)
        self.reward = np.asarray(reward)
        self.reward_tolerance = reward_tolerance

    def pairs(self, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Index pairs over the transitions this sampler was built on (see ``priors_loss``)."""
        n = len(self.group)
        order = np.argsort(self.group, kind="stable")
        sorted_group = self.group[order]
        starts = np.searchsorted(sorted_group, sorted_group, side="left")
        sizes = np.searchsorted(sorted_group, sorted_group, side="right") - starts
        has_partner = sizes > 1
        anchors_sorted = np.nonzero(has_partner)[0]
        # a random other member of the anchor's group: draw among size - 1 slots, skip itself
        offset = (rng.random(len(anchors_sorted)) * (sizes[anchors_sorted] - 1)).astype(np.int64)
        position_in_group = anchors_sorted - starts[anchors_sorted]
        offset = offset + (offset >= position_in_group)
        a = order[anchors_sorted]
        b = order[starts[anchors_sorted] + offset]
        other_reward = np.abs(self.reward[a] - self.reward[b]) > self.reward_tolerance
        random_a = rng.integers(0, n, n)
        random_b = rng.integers(0, n, n)
        return {
            "random": (random_a, random_b),
            "same_action": (a, b),
            "same_action_other_reward": (a[other_reward], b[other_reward]),
        }
