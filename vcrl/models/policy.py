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


class PositionStdActorCritic(StudyActorCritic):
    """The study's actor-critic for one agent through a task sequence: a log-std row per position, chosen by the
    position's one-hot at the end of the observation (``vcrl.envs.vec.TaskInputVecEnv``).

    Tasks differ in the exploration they need (``Task.ppo_log_std_init``): a single log-std shared by the sequence
    would learn each task with the noise the previous one left. ``log_std`` is a ``(positions, actions)`` table,
    row ``k`` starting at ``position_log_stds[k]``; a state of position ``k`` is sampled with row ``k``
    (``onehot @ log_std``), so a position's row moves only with its own states. The network and its initial weights
    are the study's (the table is built without drawing a random number).

    SB3 builds the action distribution from the policy latent alone, so ``forward``, ``evaluate_actions`` and
    ``get_distribution`` (every path to it: training, rollouts, ``predict``) keep the observation's one-hot for
    ``_get_action_dist_from_latent``.
    """

    def __init__(self, *args, position_log_stds: list[float], **kwargs):
        self.position_log_stds = [float(v) for v in position_log_stds]
        super().__init__(*args, **kwargs)

    @property
    def positions(self) -> int:
        return len(self.position_log_stds)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        rows = torch.tensor(self.position_log_stds, dtype=torch.float32)[:, None]
        self.log_std = nn.Parameter(rows.repeat(1, self.action_space.shape[0]))  # keeps its place among the parameters
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def position_log_std(self, obs: torch.Tensor) -> torch.Tensor:
        """(N, actions): each state's log-std, the row of its position."""
        return obs[:, -self.positions :].to(self.log_std.dtype) @ self.log_std

    def _keep_positions(self, obs) -> None:
        self._onehot_obs = torch.as_tensor(obs).reshape(len(obs), -1)

    def forward(self, obs, deterministic: bool = False):
        self._keep_positions(obs)
        return super().forward(obs, deterministic)

    def evaluate_actions(self, obs, actions):
        self._keep_positions(obs)
        return super().evaluate_actions(obs, actions)

    def get_distribution(self, obs):
        self._keep_positions(obs)
        return super().get_distribution(obs)

    def _get_action_dist_from_latent(self, latent_pi: torch.Tensor):
        obs = self._onehot_obs
        if len(obs) != len(latent_pi):
            raise RuntimeError("the per-position log-std needs the observations of the latent it is given")
        return self.action_dist.proba_distribution(self.action_net(latent_pi), self.position_log_std(obs))
