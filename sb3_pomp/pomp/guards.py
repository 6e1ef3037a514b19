"""
The guards of a POMP agent against faults (docs/reliability.md): an interrupted ``learn``, invalid transitions
from the env, non-finite updates, and non-finite observations or actions at ``predict``.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_pomp.pomp.safety import TensorSnapshot, transition_faults

SelfGuarded = TypeVar("SelfGuarded", bound="POMPGuards")
logger = logging.getLogger(__name__)


class POMPGuards(OffPolicyAlgorithm):
    """
    The guards half of :class:`sb3_pomp.POMP` (a base class of it, never used alone).

    * ``learn`` interrupted at any point (Ctrl-C, an error) leaves a usable agent; the next ``learn`` resets
      the env so that no stored transition joins two unrelated states.
    * Transitions with NaN/inf (or values beyond ``max_abs_transition_value``) are stored, counted, warned
      about, and kept out of training (:class:`sb3_pomp.buffers.RealBufferView`).
    * A ``train()`` call whose updates produce non-finite values is undone.
    * ``predict`` logs the policy's counts of non-finite observations and actions.
    """

    def _policy_tensors(self) -> tuple[list[th.Tensor], list[th.optim.Optimizer]]:
        """
        What one train() call changes besides the model: actor/critic/target weights and buffers (batch-norm
        statistics), temperature, optimisers.
        """
        networks = (self.actor, self.critic, self.critic_target)
        tensors = [p for net in networks for p in net.parameters()] + [b for net in networks for b in net.buffers()]
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.critic.optimizer]
        if self.log_ent_coef is not None and self.ent_coef_optimizer is not None:
            tensors.append(self.log_ent_coef)
            optimizers.append(self.ent_coef_optimizer)
        return tensors, optimizers

    def _undo_train_call(
        self, snapshot: TensorSnapshot, critic_losses: list[th.Tensor], actor_losses: list[th.Tensor]
    ) -> None:
        """
        Undo every update of a ``train()`` call that produced non-finite values (weights, target, temperature and
        optimiser states restored from ``snapshot``), count it and warn.

        :param snapshot: The state before the call's updates.
        :param critic_losses: The call's critic losses.
        :param actor_losses: The call's actor losses.
        """
        snapshot.restore()
        self._n_skipped_train_calls += 1
        critic_loss, actor_loss = th.stack(critic_losses).mean().item(), th.stack(actor_losses).mean().item()
        message = (
            "POMP: non-finite values (NaN/inf) in the critic/actor updates: the updates of this train() call "
            "were undone. Likely causes: unnormalised or huge rewards, a termination function that misses "
            "terminal states (the critic then bootstraps through them and explodes), a dynamics model that "
            "blows up under the actor's actions, or a too large learning rate."
        )
        logger.warning(
            "%s (step %d, %d updates, mean critic loss %.3g, actor loss %.3g, %d skipped calls so far)",
            message,
            self._agent_timesteps,
            len(critic_losses),
            critic_loss,
            actor_loss,
            self._n_skipped_train_calls,
        )
        # Constant text: Python's default filter shows it once, the logger has every occurrence.
        warnings.warn(message, RuntimeWarning, stacklevel=4)
        self.logger.record("reliability/n_skipped_train_calls", self._n_skipped_train_calls)

    def learn(
        self: SelfGuarded,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "POMP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfGuarded:
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        except BaseException as error:
            # A Ctrl-C (or an error) can land between env.step() and storing that step's transition, leaving
            # the env one step ahead of `_last_obs`. Resetting the env at the next learn() avoids storing a
            # transition that joins two unrelated states. The rest stays usable: an interrupted model fit
            # restores the previous model, policy updates already applied are kept.
            self._last_obs = None  # type: ignore[assignment]
            logger.warning(
                "POMP.learn stopped at step %d by %s; the agent is usable and can be saved, the next learn() "
                "resets the env.",
                self.num_timesteps,
                type(error).__name__,
            )
            raise

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        self._check_transition(buffer_action, new_obs, reward, dones, infos)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _check_transition(
        self,
        action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Count and warn about real transitions holding NaN/inf or huge values (kept out of training batches)."""
        limit = self.max_abs_transition_value
        valid, which = transition_faults(self._last_obs, action, reward, new_obs, dones, infos, limit)
        if valid.all():
            return
        n_bad = int((~valid).sum())
        self._n_invalid_transitions += n_bad
        bound = "NaN/inf" if limit is None else f"NaN/inf or |value| > {limit:g}"
        message = (
            f"POMP: the env returned {bound} in a transition's {which}: such transitions are stored but kept out "
            "of model fits, model rollouts and critic/actor batches. Likely causes: a broken env or wrapper, "
            "simulator instability, or unnormalised huge rewards/observations (raise max_abs_transition_value "
            "if such values are legitimate)."
        )
        logger.warning(
            "%s (step %d, env index %s, %d such transitions so far)",
            message,
            self.num_timesteps,
            np.flatnonzero(~valid).tolist(),
            self._n_invalid_transitions,
        )
        warnings.warn(message, RuntimeWarning, stacklevel=2)
        if getattr(self, "_logger", None) is not None:
            self.logger.record("reliability/n_invalid_transitions", self._n_invalid_transitions)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, with the input and output checks of :meth:`POMPPolicy.predict` (logged here)."""
        before = (self.policy.n_nonfinite_obs, self.policy.n_nonfinite_actions)
        try:
            return self.policy.predict(observation, state, episode_start, deterministic)
        finally:
            after = (self.policy.n_nonfinite_obs, self.policy.n_nonfinite_actions)
            if after != before and getattr(self, "_logger", None) is not None:
                self.logger.record("reliability/n_nonfinite_obs", after[0])
                self.logger.record("reliability/n_nonfinite_actions", after[1])
