"""The study's actor-critic for Stable-Baselines3 PPO (thesis Table 4.5, Figure 4.6).

Shared 256 -> 256 tanh layers feed a policy head (64 -> 64 tanh -> 3 action means) and a
value head (64 -> 64 tanh -> 1); a state-independent log-std per action. The observation
width sets the first layer only: 115,719 parameters for the 32-entry numeric state,
369,671 for 1024-d DenseNet features, 140,295 for a 128-d SRL latent.
"""

from __future__ import annotations

import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

SHARED_LAYERS = (256, 256)  # thesis Table 4.5
HEAD_LAYERS = (64, 64)


def _tanh_mlp(in_dim: int, widths: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_dim, width), nn.Tanh()]
        in_dim = width
    return nn.Sequential(*layers)


class SharedTrunkExtractor(nn.Module):
    """SB3 ``mlp_extractor``: a shared tanh trunk, then separate policy and value tanh heads."""

    def __init__(self, feature_dim: int):
        super().__init__()
        self.shared = _tanh_mlp(feature_dim, SHARED_LAYERS)
        self.policy_net = _tanh_mlp(SHARED_LAYERS[-1], HEAD_LAYERS)
        self.value_net = _tanh_mlp(SHARED_LAYERS[-1], HEAD_LAYERS)
        self.latent_dim_pi = self.latent_dim_vf = HEAD_LAYERS[-1]

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(batch, feature_dim) -> policy latent (batch, 64), value latent (batch, 64)."""
        shared = self.shared(features)
        return self.policy_net(shared), self.value_net(shared)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy_net(self.shared(features))

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(self.shared(features))


class StudyActorCritic(ActorCriticPolicy):
    """``ActorCriticPolicy`` with the study's shared-trunk network; use as ``PPO(StudyActorCritic, env)``."""

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = SharedTrunkExtractor(self.features_dim)


def parameter_count(policy: nn.Module) -> int:
    """Trainable parameters of a policy (the study's counts include the 3 log-stds)."""
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)
