"""Policies for POMP: SAC's actor and twin critic plus the learned dynamics ensemble and the planner seam."""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import is_vectorized_observation, obs_as_tensor
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor, SACPolicy
from torch import nn

from sb3_pomp.dynamics import EnsembleLayerNorm, EnsembleLinear, ProbabilisticEnsemble
from sb3_pomp.learned_termination import LearnedTermination
from sb3_pomp.model_settings import ModelSettings
from sb3_pomp.normalization import Normalization, normalize_obs

logger = logging.getLogger(__name__)

#: ``log(2 pi) / 2``, the Gaussian log-density's constant per dimension.
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
#: SB3's epsilon in the tanh correction ``log(1 - a^2 + eps)`` of the squashed Gaussian.
SQUASH_EPS = 1e-6

#: What ``predict`` may do with observation rows that hold NaN/inf (see :attr:`POMPPolicy.nonfinite_obs`).
NONFINITE_OBS_MODES = ("fallback", "raise")


@contextmanager
def no_distribution_validation() -> Iterator[None]:
    """
    Switch off torch's argument validation of distributions (process-wide, restored on exit).

    SB3's actor builds a ``torch.distributions.Normal`` from its mean; with validation on (torch's default)
    a NaN mean, e.g. from an observation so large that the activations overflow, raises a ``ValueError``
    deep inside torch instead of producing a NaN that the callers' guards can replace (``predict``) or undo
    (the policy updates). Validation is a debugging aid only: switching it off changes no result.
    """
    distribution = th.distributions.Distribution
    previous = distribution._validate_args
    distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        distribution.set_default_validate_args(previous)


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
    :param layer_norm: Layer normalisation after each hidden layer, before its activation (as RLPD's and DroQ's
        critics): it bounds how far the Q-values extrapolate off the data. ``False`` (default): SB3's critic.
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
        layer_norm: bool = False,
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
        # Only with layer_norm=True: without it the state dict is the one SB3's critic layout maps to.
        self.norms = nn.ModuleList(EnsembleLayerNorm(n_critics, o) for o in net_arch) if layer_norm else None
        self.activation = activation_fn()

    def _features(self, obs: th.Tensor) -> th.Tensor:
        """
        Features of ``obs``. As in SB3, a features extractor shared with the actor gets no gradient from the
        critic; unlike SB3's critic, the gradient with respect to ``obs`` itself still flows when ``obs``
        requires it: the MAAC loss and the planner differentiate the value of model-predicted states.
        """
        if not self.share_features_extractor:
            return self.extract_features(obs, self.features_extractor)
        if not (th.is_grad_enabled() and obs.requires_grad):
            with th.no_grad():
                return self.extract_features(obs, self.features_extractor)
        extractor = self.features_extractor
        detached = {name: param.detach() for name, param in extractor.named_parameters()}
        preprocessed = preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)
        return th.func.functional_call(extractor, detached, (preprocessed,))

    def q_values(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """All Q-values, shape ``[n_critics, N]``."""
        features = self._features(obs)
        x = th.cat([features, actions], dim=1).unsqueeze(0).expand(self.n_critics, -1, -1)
        for i, layer in enumerate(self.layers[:-1]):
            x = layer(x)
            x = self.activation(x if self.norms is None else self.norms[i](x))
        return self.layers[-1](x).squeeze(-1)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(q.unsqueeze(-1) for q in self.q_values(obs, actions))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        Q-value of the first network only, ``[N, 1]`` (SB3's ``ContinuousCritic.q1_forward``, e.g. for a TD3-style
        actor loss): the gradient reaches the actions and the first network's weights, as in SB3.
        """
        return self.q_values(obs, actions)[0].unsqueeze(-1)


def squashed_gaussian_log_prob(actor: Actor, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    Log-density of an SB3 SAC actor's tanh-squashed Gaussian at given actions in ``[-1, 1]`` (finite on the
    closed box): the conservative term and the entropy bonus of the planning objective (paper Sec. 4.2).

    :param actor: SB3 SAC actor (:class:`SquashedGaussianActor` or SB3's own).
    :param obs: ``[B, n]``, as the actor sees them.
    :param actions: ``[B, m]`` in ``[-1, 1]``.
    :return: ``[B]``.
    """
    mean, log_std, _ = actor.get_action_dist_params(obs)
    a = actions.clamp(-1.0 + SQUASH_EPS, 1.0 - SQUASH_EPS)
    u = th.atanh(a)
    gauss = -0.5 * ((u - mean) * th.exp(-log_std)) ** 2 - log_std - HALF_LOG_2PI
    return (gauss - th.log(1.0 - a.pow(2) + SQUASH_EPS)).sum(dim=-1)


class SquashedGaussianActor(Actor):
    """
    SB3's SAC :class:`~stable_baselines3.sac.policies.Actor` (same networks, parameters and state dict) with
    a leaner :meth:`action_log_prob`, the call POMP makes ~40 times per environment step.

    SB3 builds a ``torch.distributions.Normal`` per call and recovers the noise from the sample; here the
    reparameterised sample and its log-density are written out directly (about half the tensor ops, forward
    and backward). The math is SB3's, including its ``1e-6`` in the tanh correction:

    ::

        u = mu + sigma * eps,   a = tanh(u),
        log pi(a) = sum_i [ -eps_i^2 / 2 - log sigma_i - log(2 pi) / 2 - log(1 - a_i^2 + 1e-6) ]

    ``-(u - mu)^2 / (2 sigma^2)`` equals ``-epsilon^2 / 2`` and has zero total derivative in both cases, so the
    gradients are SB3's as well. gSDE (``use_sde=True``) goes through SB3's implementation unchanged.
    """

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        if self.use_sde:
            return super().action_log_prob(obs)
        latent = self.latent_pi(self.extract_features(obs, self.features_extractor))
        mean = self.mu(latent)
        log_std = th.clamp(self.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)
        noise = th.randn_like(mean)
        actions = th.tanh(th.addcmul(mean, noise, log_std.exp()))
        log_prob = -(0.5 * noise.square() + log_std + th.log(1.0 - actions.square() + SQUASH_EPS)).sum(dim=1)
        return actions, log_prob - HALF_LOG_2PI * mean.shape[1]

    def log_prob(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The log-density at given actions in ``[-1, 1]``, ``[B]`` (:func:`squashed_gaussian_log_prob`)."""
        return squashed_gaussian_log_prob(self, obs, actions)


def _no_logger() -> Logger | None:
    return None


class POMPPolicy(SACPolicy):
    """
    Policy for POMP: a squashed-Gaussian actor, a batched twin Q critic with its target, the probabilistic
    dynamics/reward ensemble and, where the termination rule is learned, its classifier, so that ``policy.pth``
    (and ``.to(device)``) carries everything the planner needs: ensemble weights, input/target normalisers and
    the elite indices. It holds networks, as SB3's policies do; their trainers are the model pipeline's
    (:class:`sb3_pomp.pomp.model_pipeline.ModelPipeline`).

    Decisions go through :meth:`_predict`: when a planner is attached (see
    :meth:`sb3_pomp.POMP.set_planner`) and the dynamics model has been fitted, actions are planned with the
    model, the critic and the actor; otherwise the actor alone decides.

    Bad input to :meth:`predict` (see ``docs/reliability.md``): a wrong shape raises SB3's ``ValueError``, a
    non-numeric dtype (or a dict) raises a ``ValueError``. Observation rows holding NaN/inf are handled by
    :attr:`nonfinite_obs`: ``"fallback"`` (default) replaces their non-finite entries by the model's mean
    observation (0 before the first model fit) and lets the actor alone decide for those rows (the planner
    still decides for the others); ``"raise"`` raises a ``ValueError``. Either way the event is counted
    (:attr:`n_nonfinite_obs`) and warned about. Whatever happens inside, returned actions are finite (a
    non-finite action, e.g. from NaN weights, is replaced by the middle of the action box, counted in
    :attr:`n_nonfinite_actions` and warned about) and clipped to the action bounds.

    :param observation_space: Observation space (1-D Box).
    :param action_space: Action space (Box).
    :param lr_schedule: Learning rate schedule for actor and critic.
    :param model_settings: The learned model's settings (:class:`~sb3_pomp.model_settings.ModelSettings`; the
        policy uses its architecture). ``None``: the defaults.
    :param termination_kwargs: Keyword arguments of a :class:`sb3_pomp.learned_termination.LearnedTermination`
        (``policy.termination_model``) when the termination rule is learned; ``None``: no termination model (a
        written rule is used).
    :param critic_layer_norm: Layer normalisation in the critic's hidden layers (:class:`BatchedContinuousCritic`'s
        ``layer_norm``; the target critic alike). ``False`` (default): SB3's critic.
    :param kwargs: Everything :class:`stable_baselines3.sac.policies.SACPolicy` accepts.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        model_settings: ModelSettings | None = None,
        termination_kwargs: dict[str, Any] | None = None,
        critic_layer_norm: bool = False,
        **kwargs: Any,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(
                f"POMP's MlpPolicy needs a flat 1-D Box observation space, got {observation_space}. "
                "Flatten Dict observations (gymnasium.wrappers.FlattenObservation) and use state, not image, inputs."
            )
        self.model_settings = model_settings if model_settings is not None else ModelSettings()
        self.termination_kwargs = None if termination_kwargs is None else dict(termination_kwargs)
        self.critic_layer_norm = bool(critic_layer_norm)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        self.planner: Any | None = None
        #: ``"fallback"`` or ``"raise"``: what :meth:`predict` does with NaN/inf observation rows.
        self.nonfinite_obs = "fallback"
        #: Observation rows with NaN/inf seen by :meth:`predict` (sanitised or refused).
        self.n_nonfinite_obs = 0
        #: Non-finite actions replaced by the middle of the action box in :meth:`predict`.
        self.n_nonfinite_actions = 0
        self._fallback_rows: th.Tensor | None = None
        #: Returns the ``VecNormalize`` statistics in use (set by POMP; ``None``: observations are raw).
        self.normalization_source: Callable[[], Normalization | None] | None = None
        #: Returns the agent's SB3 logger, ``None`` before ``learn`` set one up (set by POMP).
        self.sb3_logger: Callable[[], Logger | None] = _no_logger

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        obs_dim = int(self.observation_space.shape[0])
        action_dim = int(self.action_space.shape[0])  # type: ignore[index]
        self.dynamics: ProbabilisticEnsemble = self.model_settings.ensemble(obs_dim, action_dim).to(self.device)
        self.termination_model: LearnedTermination | None = None
        if self.termination_kwargs is not None:
            self.termination_model = LearnedTermination(obs_dim, action_dim, **self.termination_kwargs).to(self.device)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> SquashedGaussianActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return SquashedGaussianActor(**actor_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> BatchedContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return BatchedContinuousCritic(**critic_kwargs, layer_norm=self.critic_layer_norm).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["model_settings"] = self.model_settings
        data["termination_kwargs"] = self.termination_kwargs
        data["critic_layer_norm"] = self.critic_layer_norm
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.dynamics.train(mode)
        if self.termination_model is not None:
            self.termination_model.train(mode)

    def _warn(self, message: str, detail: str, stacklevel: int) -> None:
        logger.warning("%s %s", message, detail)
        # Constant text, so that Python's default filter shows it once per call site, not at every step.
        warnings.warn(message, RuntimeWarning, stacklevel=stacklevel + 1)

    def obs_to_tensor(self, observation: Any) -> tuple[PyTorchObs, bool]:
        """
        Validate and convert observations; rows holding NaN/inf are sanitised (and marked for the actor
        fallback of :meth:`_predict`) or refused, depending on :attr:`nonfinite_obs`.

        :param observation: One observation ``[n]`` or a batch ``[B, n]``.
        :return: The ``[B, n]`` tensor and whether the input was a batch.
        :raises ValueError: For dict observations, non-numeric dtypes and wrong shapes (SB3's message), and
            for NaN/inf rows when ``nonfinite_obs == "raise"``.
        """
        if isinstance(observation, dict):
            raise ValueError(f"POMP takes flat Box observations of shape {self.observation_space.shape}, got a dict.")
        obs = np.asarray(observation)
        if obs.dtype.kind not in "biuf":
            raise ValueError(
                f"POMP: observations must be an array of real numbers, got dtype {obs.dtype} "
                f"(shape {obs.shape}; expected {self.observation_space.shape} or (n_env, "
                f"{', '.join(map(str, self.observation_space.shape))}))."
            )
        vectorized = is_vectorized_observation(obs, self.observation_space)  # SB3's ValueError for bad shapes
        rows = obs.reshape(-1, *self.observation_space.shape)
        if obs.dtype.kind == "f":
            bad = ~np.isfinite(rows).all(axis=1)
            if bad.any():
                n_bad = int(bad.sum())
                self.n_nonfinite_obs += n_bad
                where = f"{n_bad} of {rows.shape[0]} row(s), indices {np.flatnonzero(bad)[:10].tolist()}"
                if self.nonfinite_obs == "raise":
                    raise ValueError(
                        f"POMP.predict: observation(s) with NaN/inf values ({where}). Set nonfinite_obs='fallback' "
                        "(POMP(..., nonfinite_obs='fallback')) to act with the policy on a sanitised observation."
                    )
                self._warn(
                    "POMP.predict: NaN/inf in observations; those rows act with the policy on a sanitised "
                    "observation (non-finite entries set to the model's mean observation).",
                    f"({where}; {self.n_nonfinite_obs} in total)",
                    stacklevel=5,  # obs_to_tensor < BasePolicy.predict < POMPPolicy.predict < POMP.predict < caller
                )
                rows = self._sanitise(rows)
                self._fallback_rows = th.as_tensor(bad, device=self.device)
        return obs_as_tensor(rows, self.device), vectorized

    def _sanitise(self, rows: np.ndarray) -> np.ndarray:
        """Replace the non-finite entries of ``rows`` by the model's mean observation (0 before any fit)."""
        n = rows.shape[1]
        fill = np.zeros(n, dtype=rows.dtype)
        if self.dynamics.is_fitted:
            # The model works in raw units; observations given to predict are normalised under VecNormalize.
            norm = self.normalization_source() if self.normalization_source is not None else None
            mean = normalize_obs(norm, self.dynamics.input_mean[:n].detach())
            fill = mean.cpu().numpy().astype(rows.dtype)
        clean = rows.copy()
        finite = np.isfinite(clean)
        clean[~finite] = np.broadcast_to(fill, clean.shape)[~finite]
        return clean

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        fallback_rows, self._fallback_rows = self._fallback_rows, None
        with no_distribution_validation():
            return self._decide(observation, deterministic, fallback_rows)

    def _decide(self, observation: PyTorchObs, deterministic: bool, fallback_rows: th.Tensor | None) -> th.Tensor:
        if self.planner is not None and self.dynamics.is_fitted:
            assert isinstance(observation, th.Tensor)
            obs = observation.float()
            actions = self.planner.act(self, obs, deterministic)
            if fallback_rows is not None and fallback_rows.shape[0] == obs.shape[0]:
                # Rows that held NaN/inf: the model is not trusted there, the policy decides.
                actions = th.where(fallback_rows[:, None], self.actor(obs, deterministic), actions)
            return actions
        return self.actor(observation, deterministic)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict`` plus the input checks of :meth:`obs_to_tensor` and a last guard on the output:
        non-finite actions are replaced by the middle of the action box and all actions are clipped to the
        bounds. New counts of either are recorded under ``reliability/`` in :attr:`sb3_logger`'s logger.
        """
        self._fallback_rows = None
        before = (self.n_nonfinite_obs, self.n_nonfinite_actions)
        try:
            actions, state = super().predict(observation, state, episode_start, deterministic)
            return self._finite_actions(actions), state
        finally:
            self._fallback_rows = None
            counts, sb3_logger = (self.n_nonfinite_obs, self.n_nonfinite_actions), self.sb3_logger()
            if counts != before and sb3_logger is not None:
                sb3_logger.record("reliability/n_nonfinite_obs", counts[0])
                sb3_logger.record("reliability/n_nonfinite_actions", counts[1])

    def _finite_actions(self, actions: np.ndarray) -> np.ndarray:
        """Non-finite actions replaced by the middle of the action box (counted, warned), all clipped to the box."""
        assert isinstance(self.action_space, spaces.Box)
        low, high = self.action_space.low, self.action_space.high
        bad = ~np.isfinite(actions)
        if bad.any():
            middle = np.where(np.isfinite(low) & np.isfinite(high), (low / 2 + high / 2), 0.0).astype(actions.dtype)
            actions = np.where(bad, np.broadcast_to(middle, actions.shape), actions)
            n_bad = int(bad.reshape(-1, *self.action_space.shape).any(axis=1).sum())
            self.n_nonfinite_actions += n_bad
            self._warn(
                "POMP.predict: the policy produced non-finite actions (NaN/inf weights or activations); they were "
                "replaced by the middle of the action box.",
                f"({n_bad} action(s); {self.n_nonfinite_actions} in total)",
                stacklevel=4,  # _finite_actions < POMPPolicy.predict < POMP.predict < caller
            )
        return np.clip(actions, low, high).astype(actions.dtype, copy=False)


MlpPolicy = POMPPolicy
