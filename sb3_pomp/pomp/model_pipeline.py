"""
POMP's model pipeline, MBPO's loop (Algorithm 2, lines 5-11): the refit schedule, the ensemble refit (and the
learned termination rule's), branched model rollouts from real states into the model buffer, and the critic
batches that mix real and model data.

:class:`ModelPipeline` owns the model buffer and the schedule's counters; the networks it fits are the
policy's. The algorithm (:class:`sb3_pomp.POMP`) says when, with the agent's step and settings passed in.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger

from sb3_pomp.buffers import ModelReplayBuffer, RealBufferView, TransitionBatch
from sb3_pomp.diagnose import episodes_from_buffer, open_loop_errors
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble
from sb3_pomp.learned_termination import TerminationFitInfo, TerminationTrainer
from sb3_pomp.model_settings import ModelSettings
from sb3_pomp.model_trainer import EnsembleTrainer
from sb3_pomp.normalization import Normalization, normalize_batch, normalize_obs
from sb3_pomp.rollout import rollout
from sb3_pomp.termination import TerminationFn

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import POMPPolicy

logger = logging.getLogger(__name__)

RolloutLength = int | tuple[int, int, int, int]


def rollout_length_at(schedule: RolloutLength, timestep: int) -> int:
    """
    MBPO-style linear rollout-length schedule.

    :param schedule: A constant length, or ``(start_timestep, end_timestep, min_length, max_length)``:
        ``min_length`` until ``start_timestep``, then linear up to ``max_length`` at ``end_timestep``.
    :param timestep: Current number of environment steps.
    :return: The rollout length (>= 1).
    """
    if isinstance(schedule, int):
        return schedule
    start, end, low, high = schedule
    frac = float(np.clip((timestep - start) / max(end - start, 1), 0.0, 1.0))
    return int(round(low + frac * (high - low)))


def validate_rollout_length(schedule: Any) -> RolloutLength:
    if isinstance(schedule, (int, np.integer)) and int(schedule) >= 1:
        return int(schedule)
    if isinstance(schedule, (list, tuple)) and len(schedule) == 4:
        start, end, low, high = (int(v) for v in schedule)
        if end >= start >= 0 and high >= low >= 1:
            return (start, end, low, high)
    raise ValueError(
        f"rollout_length must be an int >= 1 or (start_timestep, end_timestep, min_length, max_length) with "
        f"end >= start >= 0 and max >= min >= 1, got {schedule!r}."
    )


def model_buffer_capacity(
    rollout_batch_size: int, rollout_length: RolloutLength, retain: int, size: int | None = None
) -> int:
    """
    Capacity of the model buffer: ``retain`` refits' worth of rollouts at the schedule's longest length.

    :param rollout_batch_size: Rollouts started at each refit.
    :param rollout_length: The rollout-length schedule.
    :param retain: How many refits' worth of rollouts the buffer keeps.
    :param size: An explicit capacity (overrides the rest).
    """
    if size is not None:
        return int(size)
    max_len = rollout_length if isinstance(rollout_length, int) else rollout_length[3]
    return int(rollout_batch_size) * int(max_len) * int(retain)


@th.no_grad()
def branched_rollouts(
    starts: th.Tensor,
    length: int,
    policy: Callable[[th.Tensor], th.Tensor],
    dynamics: ProbabilisticEnsemble,
    termination_fn: TerminationFn | None,
    model_buffer: ModelReplayBuffer,
) -> tuple[int, int]:
    """
    Branched rollouts into the model buffer (Algorithm 2, line 10, MBPO's rule).

    Each start state is rolled ``length`` steps through a random elite per step (sampled from its Gaussian)
    with the policy's actions; a rollout stops at its first terminal transition, and transitions with a
    non-finite next state or reward are dropped (the rollout stops there too).

    :param starts: Raw start states ``[N, n]`` (real states).
    :param length: Steps per rollout.
    :param policy: Raw states ``[B, n]`` -> actions ``[B, m]`` (the stochastic policy; it normalises states
        itself under ``VecNormalize``).
    :param dynamics: The fitted ensemble (raw units).
    :param termination_fn: ``(obs, act, next_obs) -> bool`` or ``None``.
    :param model_buffer: Where the transitions go.
    :return: ``(transitions added, non-finite transitions dropped)``.
    """
    model = rollout(
        starts,
        length,
        lambda _h, x: policy(x),
        lambda x, a: dynamics.step_random_elite(x, a, sample=True),
        termination_fn,
        n_transitions=length,
        compact=True,
    )
    added, n_bad = 0, 0
    for h, valid in enumerate(model.valid):
        model_buffer.add(
            TransitionBatch(
                model.states[h][valid],
                model.actions[h][valid],
                model.rewards[h][valid],
                model.next_states[h][valid],
                model.dones[h][valid].float(),
            )
        )
        added += int(valid.sum())
        n_bad += int((~valid).sum())
    return added, n_bad


def critic_batches(
    real: RealBufferView,
    model_buffer: ModelReplayBuffer,
    batch_size: int,
    real_ratio: float,
    n_updates: int,
    normalization: Normalization | None = None,
) -> list[TransitionBatch]:
    """
    All critic batches of one ``train`` call at once (Algorithm 2, line 13): ``real_ratio`` real transitions,
    the rest model transitions (all real while the model buffer is empty).

    :param real: The real replay buffer.
    :param model_buffer: The model buffer.
    :param batch_size: Transitions per batch.
    :param real_ratio: Fraction of real transitions per batch.
    :param n_updates: Number of batches.
    :param normalization: ``VecNormalize`` statistics to normalise the batches with, as SB3's
        ``ReplayBuffer.sample(n, env)`` does (``None``: raw).
    :return: ``n_updates`` batches.
    """
    n_real = int(round(batch_size * real_ratio))
    if model_buffer.size() == 0:
        n_real = batch_size
    n_model = batch_size - n_real
    parts = []
    if n_real > 0:
        parts.append(real.sample(n_real * n_updates).split(n_updates))
    if n_model > 0:
        parts.append(model_buffer.sample(n_model * n_updates).split(n_updates))
    batches = parts[0] if len(parts) == 1 else [TransitionBatch.cat(r, m) for r, m in zip(*parts)]
    if normalization is not None:
        batches = [normalize_batch(normalization, b) for b in batches]
    return batches


@dataclass(frozen=True)
class RolloutSettings:
    """
    The model-data settings of one refit's rollouts and one ``train()`` call's critic batches.

    :param rollout_batch_size: Branched rollouts started at each refit.
    :param rollout_length: The rollout-length schedule (:func:`rollout_length_at`).
    :param batch_size: Critic batch size.
    :param real_ratio: Fraction of real transitions in a critic batch.
    """

    rollout_batch_size: int
    rollout_length: RolloutLength
    batch_size: int
    real_ratio: float


class ModelPipeline:
    """
    MBPO's model loop for a POMP agent: when to refit, the refit of the ensemble (and of a learned termination
    rule) on the real buffer with its logging, the branched rollouts into the model buffer and the critic
    batches. It owns the model buffer, the trainers (with their optimisers, saved by the agent as
    ``model_pipeline.trainer.optimizer`` and ``model_pipeline.termination_trainer.optimizer``) and the refit
    counters (saved through :meth:`state_dict`).

    :param policy: The agent's policy, whose ensemble (``policy.dynamics``) and learned termination rule
        (``policy.termination_model``, when there is one) the pipeline fits, and whose actor acts in the rollouts.
    :param model_buffer: The model buffer (``D_model``).
    :param model_settings: The model's settings (the trainer's rule).
    """

    def __init__(self, policy: POMPPolicy, model_buffer: ModelReplayBuffer, model_settings: ModelSettings) -> None:
        self.policy = policy
        self.model_buffer = model_buffer
        self.trainer: EnsembleTrainer = model_settings.trainer(policy.dynamics)
        termination = policy.termination_model
        self.termination_trainer = None if termination is None else TerminationTrainer(termination)
        #: Agent step of the last refit (``None`` before the first).
        self.last_fit_timestep: int | None = None
        #: Refits that improved the model, and refits that did not (the previous model was kept).
        self.n_fits = 0
        self.n_failed_fits = 0
        self.last_fit_info: EnsembleFitInfo | None = None
        self.last_termination_fit_info: TerminationFitInfo | None = None
        self._warned_few_terminations = False

    @property
    def dynamics(self) -> ProbabilisticEnsemble:
        return self.policy.dynamics

    def fit_due(self, timestep: int, model_train_freq: int) -> bool:
        """Whether the model is to be refit at agent step ``timestep``: never fitted, or ``model_train_freq`` steps
        or more since the last refit."""
        return (
            not self.dynamics.is_fitted
            or self.last_fit_timestep is None
            or timestep - self.last_fit_timestep >= int(model_train_freq)
        )

    def refit(
        self,
        real: RealBufferView,
        timestep: int,
        horizon: int,
        termination_fn: TerminationFn | None,
        sb3_logger: Logger,
    ) -> EnsembleFitInfo:
        """
        Refit the ensemble on the whole real buffer (Algorithm 2, lines 5-9), and the learned termination rule
        with it, and log what happened (a warning when the fit did not improve the model).

        :param real: The real buffer.
        :param timestep: The agent's step.
        :param horizon: The MAAC horizon (the held-out error is logged 1 and ``horizon`` steps ahead).
        :param termination_fn: The termination rule (for the held-out error).
        :param sb3_logger: Where to record ``model/`` values.
        """
        data = real.all()
        if self.dynamics.is_fitted:
            self._log_heldout_errors(real.buffer, timestep, horizon, termination_fn, sb3_logger)
        info = self.trainer.fit(data.observations, data.actions, data.rewards, data.next_observations)
        self.last_fit_timestep = timestep
        self.last_fit_info = info
        if info.improved:
            self.n_fits += 1
        else:
            self.n_failed_fits += 1
            message = (
                f"POMP: the dynamics model was not updated at step {timestep}: {info.message}; the previous model is "
                "kept and the fit is retried after model_train_freq steps. Likely causes: NaN/inf or unnormalised "
                "huge rewards/observations, or a broken env wrapper."
            )
            logger.warning(message)
            warnings.warn(message, RuntimeWarning, stacklevel=4)
            sb3_logger.record("reliability/n_failed_model_fits", self.n_failed_fits)
        if self.termination_trainer is not None:
            self.refit_termination(data, timestep, sb3_logger)
        sb3_logger.record("model/holdout_loss", info.holdout_loss)
        sb3_logger.record("model/holdout_mse", info.holdout_mse)
        sb3_logger.record("model/train_loss", info.train_loss)
        sb3_logger.record("model/epochs", info.epochs)
        sb3_logger.record("model/fit_seconds", info.seconds)
        sb3_logger.record("model/n_fits", self.n_fits)
        sb3_logger.record("model/elites", ",".join(str(e) for e in info.elites), exclude=("tensorboard",))
        return info

    def _log_heldout_errors(
        self,
        replay_buffer: ReplayBuffer,
        timestep: int,
        horizon: int,
        termination_fn: TerminationFn | None,
        sb3_logger: Logger,
    ) -> None:
        """The model about to be refit, on the real steps since its fit (which it never saw): its open-loop state
        error (std units) 1 and ``horizon`` steps ahead, under ``model/heldout_state_error_<k>``."""
        since = timestep - int(self.last_fit_timestep or 0)
        episodes = episodes_from_buffer(replay_buffer, last_transitions=max(1, min(since, replay_buffer.size())))
        episodes = [e for e in episodes if len(e.actions) and np.isfinite(e.observations).all()]
        if not episodes:
            return
        errors = open_loop_errors(self.dynamics, episodes, int(horizon), termination_fn)
        for k in sorted({1, int(horizon)}):
            if errors.n_starts[k - 1]:
                sb3_logger.record(f"model/heldout_state_error_{k}", float(errors.state[k - 1].mean()))
                sb3_logger.record(f"model/heldout_reward_error_{k}", float(errors.reward[k - 1]))

    def refit_termination(self, data: TransitionBatch, timestep: int, sb3_logger: Logger) -> TerminationFitInfo:
        """Refit the learned termination rule on the real transitions' true terminations (truncations excluded)
        and log what happened (a warning, once per agent, while too few terminations were seen)."""
        trainer = self.termination_trainer
        assert trainer is not None
        info = trainer.fit(data.next_observations, data.dones > 0.5)
        if not info.trained and info.n_terminations > 0:
            message = f"POMP: learned termination at step {timestep}: {info.message}."
            logger.warning(message)
            if not self._warned_few_terminations:  # once per agent; the log has every refit
                warnings.warn(message, RuntimeWarning, stacklevel=5)
                self._warned_few_terminations = True
        elif not info.trained and self.n_fits <= 1:
            logger.info("POMP: learned termination: no termination in the real buffer yet; it predicts none.")
        sb3_logger.record("model/termination_n_terminations", info.n_terminations)
        sb3_logger.record("model/termination_trained", int(info.trained))
        if info.trained:
            sb3_logger.record("model/termination_holdout_recall", info.holdout_recall)
            sb3_logger.record("model/termination_holdout_agreement", info.holdout_agreement)
            sb3_logger.record("model/termination_holdout_brier", info.holdout_brier)
        self.last_termination_fit_info = info
        return info

    @th.no_grad()
    def generate_rollouts(
        self,
        real: RealBufferView,
        settings: RolloutSettings,
        timestep: int,
        termination_fn: TerminationFn | None,
        normalization: Normalization | None,
        sb3_logger: Logger,
    ) -> int:
        """
        Branched rollouts from real states into the model buffer (Algorithm 2, line 10), as one new refit's
        block of it (the oldest block goes once the buffer's ``retain`` blocks are held, as in MBPO's model pool).

        ``rollout_batch_size`` real start states, each rolled for the scheduled length through a random elite
        (sampled from its Gaussian) with actions from the current stochastic policy. Rollouts that terminate
        stop there. Data generation, like SB3's ``collect_rollouts``: the policy runs in eval mode (batch norm
        uses its running statistics, dropout is off). The model buffer holds raw transitions.

        :return: The number of transitions added.
        """
        length = rollout_length_at(settings.rollout_length, timestep)
        starts = real.sample(int(settings.rollout_batch_size)).observations
        self.model_buffer.begin_refit()
        actor = self.policy.actor

        def policy(obs: th.Tensor) -> th.Tensor:
            return actor.action_log_prob(normalize_obs(normalization, obs))[0]

        with self.dynamics.frozen_elites(), self._eval_mode():
            added, n_bad = branched_rollouts(starts, length, policy, self.dynamics, termination_fn, self.model_buffer)
        if n_bad:
            logger.warning("POMP: %d model rollout transitions were non-finite and dropped.", n_bad)
        sb3_logger.record("model/rollout_length", length)
        sb3_logger.record("model/buffer_size", self.model_buffer.size())
        return added

    @contextlib.contextmanager
    def _eval_mode(self) -> Iterator[None]:
        """The policy in eval mode inside the block, its previous mode restored after."""
        previous = self.policy.training
        self.policy.set_training_mode(False)
        try:
            yield
        finally:
            self.policy.set_training_mode(previous)

    def critic_batches(
        self,
        real: RealBufferView,
        settings: RolloutSettings,
        n_updates: int,
        normalization: Normalization | None = None,
    ) -> list[TransitionBatch]:
        """All critic batches of one ``train`` call (:func:`critic_batches`)."""
        return critic_batches(
            real, self.model_buffer, settings.batch_size, settings.real_ratio, n_updates, normalization
        )

    def state_dict(self) -> dict[str, Any]:
        """The refit counters, saved with the agent (the model buffer is saved apart: ``save_model_buffer``)."""
        return {
            "last_fit_timestep": self.last_fit_timestep,
            "n_fits": self.n_fits,
            "n_failed_fits": self.n_failed_fits,
            "last_fit_info": self.last_fit_info,
            "last_termination_fit_info": self.last_termination_fit_info,
            "warned_few_terminations": self._warned_few_terminations,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.last_fit_timestep = state.get("last_fit_timestep")
        self.n_fits = int(state.get("n_fits", 0))
        self.n_failed_fits = int(state.get("n_failed_fits", 0))
        self.last_fit_info = state.get("last_fit_info")
        self.last_termination_fit_info = state.get("last_termination_fit_info")
        self._warned_few_terminations = bool(state.get("warned_few_terminations", False))
