"""
POMP's model-data pipeline (Algorithm 2, lines 5-11): the rollout-length schedule, branched model rollouts from
real states into the model buffer, and the critic batches that mix real and model data.

The schedule of *when* the model is refitted and the buffer regenerated is the algorithm's
(:class:`sb3_pomp.POMP`); this module does the work, with its inputs passed explicitly.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_pomp.buffers import ModelReplayBuffer, RealBufferView, TransitionBatch
from sb3_pomp.diagnose import episodes_from_buffer, open_loop_errors
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble
from sb3_pomp.learned_termination import TerminationFitInfo
from sb3_pomp.normalization import Normalization, normalize_batch, normalize_obs
from sb3_pomp.rollout import rollout
from sb3_pomp.termination import TerminationFn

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


class ModelData(OffPolicyAlgorithm):
    """
    The model-data half of :class:`sb3_pomp.POMP` (a base class of it, never used alone): the real buffer's
    view, the ensemble refit with its logging, the branched rollouts and the critic batches, on top of the
    functions above. When they run is the algorithm's schedule (:meth:`sb3_pomp.POMP.train`).
    """

    def _real_view(self) -> RealBufferView:
        assert isinstance(self.replay_buffer, ReplayBuffer)
        return RealBufferView(self.replay_buffer, self.device, max_abs=self.max_abs_transition_value)

    def train_dynamics(self) -> EnsembleFitInfo:
        """Refit the ensemble on the whole real buffer (Algorithm 2, lines 5-9) and log what happened."""
        data = self._real_view().all()
        if self.dynamics.is_fitted:
            self._log_heldout_errors()
        trainer = self.policy.dynamics_trainer
        info = trainer.fit(data.observations, data.actions, data.rewards, data.next_observations)
        self._last_model_fit_timestep = self._agent_timesteps
        self._last_fit_info = info
        if info.improved:
            self._n_model_fits += 1
        else:
            self._n_failed_model_fits += 1
            message = (
                f"POMP: the dynamics model was not updated at step {self._agent_timesteps}: {info.message}; the "
                "previous model is kept and the fit is retried after model_train_freq steps. Likely causes: "
                "NaN/inf or unnormalised huge rewards/observations, or a broken env wrapper."
            )
            logger.warning(message)
            warnings.warn(message, RuntimeWarning, stacklevel=3)
            self.logger.record("reliability/n_failed_model_fits", self._n_failed_model_fits)
        if self.policy.termination_trainer is not None:
            self.train_termination(data)
        self.logger.record("model/holdout_loss", info.holdout_loss)
        self.logger.record("model/holdout_mse", info.holdout_mse)
        self.logger.record("model/train_loss", info.train_loss)
        self.logger.record("model/epochs", info.epochs)
        self.logger.record("model/fit_seconds", info.seconds)
        self.logger.record("model/n_fits", self._n_model_fits)
        self.logger.record("model/elites", ",".join(str(e) for e in info.elites), exclude=("tensorboard",))
        return info

    def _log_heldout_errors(self) -> None:
        """The model about to be refit, on the real steps since its fit (which it never saw): its open-loop state
        error (std units) 1 and ``horizon`` steps ahead, under ``model/heldout_state_error_<k>``."""
        assert isinstance(self.replay_buffer, ReplayBuffer)
        since = self._agent_timesteps - int(self._last_model_fit_timestep or 0)
        episodes = episodes_from_buffer(
            self.replay_buffer, last_transitions=max(1, min(since, self.replay_buffer.size()))
        )
        episodes = [e for e in episodes if len(e.actions) and np.isfinite(e.observations).all()]
        if not episodes:
            return
        errors = open_loop_errors(self.dynamics, episodes, int(self.horizon), self.termination_fn)
        for k in sorted({1, int(self.horizon)}):
            if errors.n_starts[k - 1]:
                self.logger.record(f"model/heldout_state_error_{k}", float(errors.state[k - 1].mean()))
                self.logger.record(f"model/heldout_reward_error_{k}", float(errors.reward[k - 1]))

    def train_termination(self, data: TransitionBatch) -> TerminationFitInfo:
        """Refit the learned termination rule on the real transitions' true terminations (truncations excluded),
        with the dynamics model, and log what happened (a warning while too few terminations were seen)."""
        trainer = self.policy.termination_trainer
        info = trainer.fit(data.next_observations, data.dones > 0.5)
        if not info.trained and info.n_terminations > 0:
            message = f"POMP: learned termination at step {self._agent_timesteps}: {info.message}."
            logger.warning(message)
            if not self.__dict__.get("_warned_few_terminations"):  # once per agent; the log has every refit
                warnings.warn(message, RuntimeWarning, stacklevel=3)
                self._warned_few_terminations = True
        elif not info.trained and self._n_model_fits <= 1:
            logger.info("POMP: learned termination: no termination in the real buffer yet; it predicts none.")
        self.logger.record("model/termination_n_terminations", info.n_terminations)
        self.logger.record("model/termination_trained", int(info.trained))
        if info.trained:
            self.logger.record("model/termination_holdout_recall", info.holdout_recall)
            self.logger.record("model/termination_holdout_agreement", info.holdout_agreement)
            self.logger.record("model/termination_holdout_brier", info.holdout_brier)
        self._last_termination_fit_info = info
        return info

    @th.no_grad()
    def generate_model_rollouts(self) -> int:
        """
        Branched rollouts from real states into the model buffer (Algorithm 2, line 10), as one new refit's
        block of it (the oldest block goes once ``model_buffer_retain`` are held, as in MBPO's model pool).

        ``rollout_batch_size`` real start states, each rolled for the scheduled length through a random elite
        (sampled from its Gaussian) with actions from the current stochastic policy. Rollouts that terminate
        stop there. Returns the number of transitions added.

        Data generation, like SB3's ``collect_rollouts``: the policy runs in eval mode (batch norm uses its
        running statistics, dropout is off). The model buffer holds raw transitions (see :meth:`_normalization`).
        """
        length = rollout_length_at(self.rollout_length, self._agent_timesteps)
        starts = self._real_view().sample(int(self.rollout_batch_size)).observations
        normalization = self._normalization()
        self.model_buffer.begin_refit()

        def policy(obs: th.Tensor) -> th.Tensor:
            return self.actor.action_log_prob(normalize_obs(normalization, obs))[0]

        with self.dynamics.frozen_elites(), self._eval_mode():
            added, n_bad = branched_rollouts(
                starts, length, policy, self.dynamics, self.termination_fn, self.model_buffer
            )
        if n_bad:
            logger.warning("POMP: %d model rollout transitions were non-finite and dropped.", n_bad)
        self.logger.record("model/rollout_length", length)
        self.logger.record("model/buffer_size", self.model_buffer.size())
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

    def _sample_critic_batches(
        self, n_updates: int, normalization: Normalization | None = None
    ) -> list[TransitionBatch]:
        """All critic batches of one ``train`` call (:func:`~sb3_pomp.pomp.model_data.critic_batches`)."""
        return critic_batches(
            self._real_view(), self.model_buffer, self.batch_size, self.real_ratio, n_updates, normalization
        )
