"""
``VecNormalize`` support: POMP's learned model lives in raw env units, the actor and critic in normalised ones.

SB3 stores the *original* observations and rewards in the replay buffer and normalises them with the
``VecNormalize`` statistics current at sampling time (``ReplayBuffer.sample(batch_size, env)``). POMP does the
same, everywhere the actor or the critic meets data:

* the dynamics ensemble is fitted on raw transitions (physics does not drift with the running statistics, and
  termination functions are written for raw observations); model rollouts and the model buffer stay raw;
* critic batches (real and model transitions alike) are normalised when sampled, as in SAC;
* the MAAC loss rolls raw states through the model and normalises each state before the actor or the critic
  sees it (and each model reward before it enters the return);
* the planner receives normalised observations from the env, maps them back to raw ones with the current
  statistics (:func:`unnormalize_obs`), plans in raw space and normalises for the actor and the critic.

Mapping a normalised observation back is exact up to float rounding, except where ``VecNormalize`` clipped it
(``|normalised| = clip_obs``, 10 standard deviations by default): there the raw value is only known to lie
beyond the bound, and the planner's start state (only that one) is the bound.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_pomp.buffers import TransitionBatch

logger = logging.getLogger(__name__)


class Normalization(NamedTuple):
    """
    The affine maps of one set of ``VecNormalize`` statistics, as tensors (a pytree, so compiled losses take it).

    :param obs_mean: Running mean of the observations, or ``None`` when observations are not normalised.
    :param obs_std: ``sqrt(var + epsilon)`` of the observations (``None`` with ``obs_mean``).
    :param obs_clip: ``clip_obs``.
    :param reward_std: ``sqrt(return var + epsilon)``, or ``None`` when rewards are not normalised.
    :param reward_clip: ``clip_reward``.
    """

    obs_mean: th.Tensor | None
    obs_std: th.Tensor | None
    obs_clip: float
    reward_std: th.Tensor | None
    reward_clip: float


@dataclass
class VecNormalizeStats:
    """
    A JSON-friendly copy of the ``VecNormalize`` statistics POMP needs, saved with the agent so that a model
    loaded without its env (``rl_zoo3.enjoy``, ``POMP.load(path)`` then ``predict``) still maps the
    normalised observations it is given back to raw ones. An attached ``VecNormalize`` env always wins.

    :param norm_obs: Whether observations are normalised.
    :param norm_reward: Whether rewards are normalised.
    :param obs_mean: ``obs_rms.mean``.
    :param obs_var: ``obs_rms.var``.
    :param ret_var: ``ret_rms.var`` (the discounted return's variance).
    :param epsilon: ``epsilon``.
    :param clip_obs: ``clip_obs``.
    :param clip_reward: ``clip_reward``.
    """

    norm_obs: bool
    norm_reward: bool
    obs_mean: list[float]
    obs_var: list[float]
    ret_var: float
    epsilon: float
    clip_obs: float
    clip_reward: float

    @classmethod
    def from_vec_normalize(cls, venv: VecNormalize) -> VecNormalizeStats:
        """The statistics of ``venv`` right now."""
        obs_rms = venv.obs_rms
        if isinstance(obs_rms, dict):
            raise ValueError("POMP: VecNormalize over Dict observations is not supported (POMP needs flat Box ones).")
        return cls(
            norm_obs=bool(venv.norm_obs),
            norm_reward=bool(venv.norm_reward),
            obs_mean=np.asarray(obs_rms.mean, dtype=np.float64).reshape(-1).tolist(),
            obs_var=np.asarray(obs_rms.var, dtype=np.float64).reshape(-1).tolist(),
            ret_var=float(np.asarray(venv.ret_rms.var).reshape(-1)[0]),
            epsilon=float(venv.epsilon),
            clip_obs=float(venv.clip_obs),
            clip_reward=float(venv.clip_reward),
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VecNormalizeStats:
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def normalization(self, device: th.device | str) -> Normalization | None:
        """The tensors of these statistics on ``device`` (``None`` when nothing is normalised)."""
        if not (self.norm_obs or self.norm_reward):
            return None
        obs_mean = obs_std = reward_std = None
        if self.norm_obs:
            obs_mean = th.tensor(self.obs_mean, dtype=th.float32, device=device)
            obs_std = th.tensor(np.sqrt(np.asarray(self.obs_var) + self.epsilon), dtype=th.float32, device=device)
        if self.norm_reward:
            reward_std = th.tensor(float(np.sqrt(self.ret_var + self.epsilon)), dtype=th.float32, device=device)
        return Normalization(obs_mean, obs_std, self.clip_obs, reward_std, self.clip_reward)


def normalize_obs(norm: Normalization | None, obs: th.Tensor) -> th.Tensor:
    """``VecNormalize.normalize_obs`` in torch (differentiable; ``obs`` itself when not normalised)."""
    if norm is None or norm.obs_mean is None or norm.obs_std is None:
        return obs
    return ((obs - norm.obs_mean) / norm.obs_std).clamp(-norm.obs_clip, norm.obs_clip)


def unnormalize_obs(norm: Normalization | None, obs: th.Tensor) -> th.Tensor:
    """``VecNormalize.unnormalize_obs`` in torch (exact except at the clip bounds, see the module docstring)."""
    if norm is None or norm.obs_mean is None or norm.obs_std is None:
        return obs
    return obs * norm.obs_std + norm.obs_mean


def normalize_reward(norm: Normalization | None, reward: th.Tensor) -> th.Tensor:
    """``VecNormalize.normalize_reward`` in torch (``reward`` itself when not normalised)."""
    if norm is None or norm.reward_std is None:
        return reward
    return (reward / norm.reward_std).clamp(-norm.reward_clip, norm.reward_clip)


def normalize_batch(norm: Normalization | None, batch: TransitionBatch) -> TransitionBatch:
    """A raw transition batch as the critic sees it (what ``ReplayBuffer.sample(n, env)`` returns in SB3)."""
    if norm is None:
        return batch
    return TransitionBatch(
        normalize_obs(norm, batch.observations),
        batch.actions,
        normalize_reward(norm, batch.rewards),
        normalize_obs(norm, batch.next_observations),
        batch.dones,
    )


def agent_normalization(
    venv: VecNormalize | None, env: VecEnv | None, saved: dict[str, Any] | None, device: th.device
) -> Normalization | None:
    """
    The ``VecNormalize`` statistics an agent uses now: its env's (current at the time of the call), else, for an
    agent loaded without an env, the copy saved with it (``None``: nothing is normalised).

    The dynamics model, the model buffer and the termination function work in raw units; the actor and the
    critic see normalised observations and rewards, as in SB3. Observations are normalised as the env
    normalises them now; rewards as during training (the critic's units), also when an evaluation env has
    ``norm_reward=False``.

    :param venv: The agent's ``VecNormalize`` wrapper (``None``: none).
    :param env: The agent's env (``None``: loaded without one).
    :param saved: The statistics saved with the agent (:meth:`VecNormalizeStats.to_dict`), or ``None``.
    :param device: Where the statistics' tensors go.
    """
    saved_stats = None if saved is None else VecNormalizeStats.from_dict(saved)
    if venv is not None:
        stats = VecNormalizeStats.from_vec_normalize(venv)
        if saved_stats is not None:
            stats.norm_reward = saved_stats.norm_reward
        return stats.normalization(device)
    if env is None and saved_stats is not None:
        return saved_stats.normalization(device)
    return None


def refreshed_stats(
    venv: VecNormalize | None, env: VecEnv | None, saved: dict[str, Any] | None, training: bool
) -> dict[str, Any] | None:
    """
    The statistics to save with an agent: its env's ``VecNormalize`` statistics now.

    :param venv: The agent's ``VecNormalize`` wrapper (``None``: none).
    :param env: The agent's env.
    :param saved: The statistics saved with the agent so far.
    :param training: Called by ``train()``: the env's ``norm_reward`` becomes the agent's reward units. Otherwise
        (``save``) the agent keeps the reward units it was trained in.
    :return: The new statistics (``None`` once the agent trains on without ``VecNormalize``).
    """
    if venv is None:
        return None if env is not None else saved
    stats = VecNormalizeStats.from_vec_normalize(venv)
    if not training and saved is not None:
        stats.norm_reward = bool(saved["norm_reward"])
    return stats.to_dict()


def check_vec_normalize(venv: VecNormalize | None, saved: dict[str, Any] | None, obs_shape: tuple[int, ...]) -> None:
    """
    Check that a ``VecNormalize`` env's statistics map an agent's observations (called by ``learn``); warn when an
    agent trained on normalised observations has no ``VecNormalize`` now.

    :raises ValueError: When the statistics do not match the observation shape.
    """
    if venv is None:
        if saved is not None and VecNormalizeStats.from_dict(saved).norm_obs:
            message = (
                "POMP: this agent was trained on VecNormalize(norm_obs=True) observations, but its env has no "
                "VecNormalize: wrap the env with VecNormalize.load('vecnormalize.pkl', env) to continue as before."
            )
            warnings.warn(message, stacklevel=4)
            logger.warning(message)
        return
    stats = VecNormalizeStats.from_vec_normalize(venv)
    if stats.norm_obs and (len(stats.obs_mean),) != tuple(obs_shape):  # type: ignore[arg-type]
        raise ValueError(
            f"POMP: the VecNormalize statistics have {len(stats.obs_mean)} observation entries, the agent's "
            f"observations {tuple(obs_shape)}: VecNormalize must be the last wrapper that changes observations "
            "(wrap e.g. VecFrameStack inside it), so that POMP can map them back to raw ones."
        )
