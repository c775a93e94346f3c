"""State representation learning: the encoder, the inverse and reward models, the total loss.

The encoder (thesis 4.2.1) maps ``[f_t, a_{t-1}]`` (feature dim + 3) -> 256 -> 128 with
Leaky ReLU 0.01 on the hidden layer. It owns no weights unless asked to: ``forward`` takes
them as an argument, so the same code serves the oracle and forgetting models (which own
theirs) and the CSRL hypernetwork (which generates them) — the hypnettorch pattern.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from vcrl.checkpoints import RunError
from vcrl.models.priors import priors_loss

ACTION_DIM = 3
HIDDEN = 256  # thesis 4.2.1
LATENT = 128
LEAKY_SLOPE = 0.01  # thesis Table 4.3
LOSS_WEIGHTS = {"priors": 1.0, "inverse": 10.0, "reward": 5.0}  # thesis eq. 4.7
INVERSE_WEIGHT_DECAY = 0.08  # thesis Table 4.3, inverse model only
BATCH_SIZE = 256  # thesis Table 4.3: anchors per SRL batch, each with a same-action partner
# Bumped whenever what a learner computes changes (priors, pairs, probe training), so that an encoder
# trained by older maths is refused rather than silently mixed with new results. 1: until 2026-12;
# 2: repeatability and causality compare the states at which the shared action was taken, probes
# have their own optimiser, the look-ahead step uses the clipped gradient.
LOSS_VERSION = 2


class NonFiniteLossError(RunError, FloatingPointError):
    """A loss term went NaN or infinite (the message names the term, and the learner adds the step); a
    FloatingPointError too, for library callers that catch that."""


class Encoder(nn.Module):
    """``[features, previous action]`` (batch, feature_dim + 3) -> latent (batch, 128)."""

    def __init__(self, feature_dim: int, own_weights: bool = True):
        super().__init__()
        self.feature_dim = feature_dim
        self.param_shapes = [(HIDDEN, feature_dim + ACTION_DIM), (HIDDEN,), (LATENT, HIDDEN), (LATENT,)]
        self.weights = None
        if own_weights:
            self.weights = nn.ParameterList([nn.Parameter(torch.empty(shape)) for shape in self.param_shapes])
            self.reset_parameters()

    @property
    def num_params(self) -> int:
        return sum(math.prod(shape) for shape in self.param_shapes)

    def reset_parameters(self) -> None:
        """PyTorch's default ``nn.Linear`` initialisation."""
        for weight, bias in zip(self.weights[::2], self.weights[1::2]):
            nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
            bound = 1 / math.sqrt(weight.shape[1])
            nn.init.uniform_(bias, -bound, bound)

    def forward(
        self, features: torch.Tensor, prev_action: torch.Tensor, weights: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """Latent states (batch, 128); ``weights`` in the order of ``param_shapes`` (default: its own)."""
        w1, b1, w2, b2 = self.weights if weights is None else weights
        if features.shape[-1] != self.feature_dim:
            raise RunError(f"features have width {features.shape[-1]}, but this encoder expects {self.feature_dim}")
        hidden = F.leaky_relu(F.linear(torch.cat([features, prev_action], dim=-1), w1, b1), LEAKY_SLOPE)
        return F.linear(hidden, w2, b2)

    def initial_flat(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """(num_params,) a freshly initialised set of this encoder's weights, flattened."""
        if generator is not None:
            with torch.random.fork_rng():
                torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
                return Encoder(self.feature_dim).flat_weights()
        return Encoder(self.feature_dim).flat_weights()

    def flat_weights(self) -> torch.Tensor:
        return torch.cat([w.detach().flatten() for w in self.weights])

    def unflatten(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Split a (num_params,) vector into tensors of ``param_shapes``."""
        out, start = [], 0
        for shape in self.param_shapes:
            size = math.prod(shape)
            out.append(flat[start : start + size].view(shape))
            start += size
        return out


def _mlp(widths: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.LeakyReLU(LEAKY_SLOPE))
    return nn.Sequential(*layers)


class InverseModel(nn.Module):
    """``(s_prev, s)`` (batch, 2 x 128) -> the action that caused the transition (batch, 3)."""

    def __init__(self):
        super().__init__()
        self.net = _mlp([2 * LATENT, 128, 128, ACTION_DIM])

    def forward(self, s_prev: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s_prev, s], dim=-1))


class RewardModel(nn.Module):
    """``s`` (batch, 128) -> the reward of that state (batch,)."""

    def __init__(self):
        super().__init__()
        self.net = _mlp([LATENT, 256, 256, 256, 1])

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s).squeeze(-1)


def srl_loss(
    s_prev: torch.Tensor,
    s: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    inverse: InverseModel,
    reward_model: RewardModel,
    pairs: dict,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Thesis eq. 4.7: ``1 priors + 10 inverse + 5 reward``; returns (total, every term by name).

    ``action`` (batch, 3) caused ``s_prev -> s``; ``reward`` (batch,) is the reward of ``s``.
    """
    priors, terms = priors_loss(s_prev, s, pairs)
    terms = {f"prior/{name}": value for name, value in terms.items()}
    terms["priors"] = priors
    terms["inverse"] = F.l1_loss(inverse(s_prev, s), action)
    terms["reward"] = F.l1_loss(reward_model(s), reward)
    total = sum(LOSS_WEIGHTS[name] * terms[name] for name in LOSS_WEIGHTS)
    for name, value in terms.items():
        if not torch.isfinite(value):
            raise NonFiniteLossError(
                f"the SRL loss term {name!r} is {value.item()}: check the batch for NaN features or rewards"
            )
    terms["total"] = total
    return total, terms
