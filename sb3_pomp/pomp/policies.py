"""Policies for POMP: SAC's actor and twin critic plus the learned dynamics ensemble and the planner seam."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_pomp.dynamics import EnsembleLinear, ProbabilisticEnsemble


class BatchedContinuousCritic(BaseModel):
    """
    Twin (or ``n_critics``) Q-networks evaluated as one batched MLP: each layer of all critics is a single
    ``baddbmm``. Same interface and initialisation as SB3's :class:`ContinuousCritic`, half the kernel
    launches, which matters because POMP evaluates the critic ~40 times per environment step.

    :param observation_space: Observation space.
    :param action_space: Action space.
    :param net_arch: Hidden layer sizes of each Q-network.
    :param features_extractor: Network to extract features.
    :param features_dim: Number of features.
    :param activation_fn: Activation function.
    :param normalize_images: Whether to normalise images (unused for flat observations).
    :param n_critics: Number of Q-networks.
    :param share_features_extractor: Whether the features extractor is shared with the actor.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        sizes = [features_dim + get_action_dim(action_space), *net_arch, 1]
        self.layers = nn.ModuleList(
            EnsembleLinear(n_critics, i, o, init="uniform") for i, o in zip(sizes[:-1], sizes[1:])
        )
        self.activation = activation_fn()

    def q_values(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """All Q-values, shape ``[n_critics, N]``."""
        with th.set_grad_enabled(th.is_grad_enabled() and not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        x = th.cat([features, actions], dim=1).unsqueeze(0).expand(self.n_critics, -1, -1)
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x).squeeze(-1)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(q.unsqueeze(-1) for q in self.q_values(obs, actions))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-value of the first network only, ``[N, 1]``."""
        with th.no_grad():
            return self.q_values(obs, actions)[0].unsqueeze(-1)


class POMPPolicy(SACPolicy):
    """
    Policy for POMP: a squashed-Gaussian actor, a batched twin Q critic with its target, and the probabilistic
    dynamics/reward ensemble, so that ``policy.pth`` (and ``.to(device)``) carries everything the planner
    needs: ensemble weights, input/target normalisers and the elite indices.

    Decisions go through :meth:`_predict`: when a planner is attached (see
    :meth:`sb3_pomp.POMP.set_planner`) and the dynamics model has been fitted, actions are planned with the
    model, the critic and the actor; otherwise the actor alone decides.

    :param observation_space: Observation space (1-D Box).
    :param action_space: Action space (Box).
    :param lr_schedule: Learning rate schedule for actor and critic.
    :param dynamics_kwargs: Keyword arguments of :class:`sb3_pomp.dynamics.ProbabilisticEnsemble`.
    :param kwargs: Everything :class:`stable_baselines3.sac.policies.SACPolicy` accepts.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        dynamics_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(
                f"POMP's MlpPolicy needs a flat 1-D Box observation space, got {observation_space}. "
                "Flatten Dict observations (gymnasium.wrappers.FlattenObservation) and use state, not image, inputs."
            )
        self.dynamics_kwargs = dict(dynamics_kwargs or {})
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.planner: Any | None = None

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        obs_dim = int(self.observation_space.shape[0])
        action_dim = int(self.action_space.shape[0])  # type: ignore[index]
        self.dynamics = ProbabilisticEnsemble(obs_dim, action_dim, **self.dynamics_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> BatchedContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return BatchedContinuousCritic(**critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["dynamics_kwargs"] = self.dynamics_kwargs
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.dynamics.train(mode)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if self.planner is not None and self.dynamics.is_fitted:
            assert isinstance(observation, th.Tensor)
            return self.planner.act(self, observation.float(), deterministic)
        return self.actor(observation, deterministic)


MlpPolicy = POMPPolicy
