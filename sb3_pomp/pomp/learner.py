"""
POMP's learner: the critic, the MAAC actor, the temperature and the target critic (Algorithm 2, lines 12-15).

:class:`Learner` runs one ``train()`` call's updates with :func:`~sb3_pomp.pomp.update.pomp_update`, eagerly
(the loss functions possibly compiled) or compiled into one graph per update, and undoes the call when it
produced non-finite values. It owns the temperature and the compiled functions; the networks are the
policy's.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_parameters_by_name
from stable_baselines3.sac.policies import Actor

from sb3_pomp.buffers import TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization
from sb3_pomp.pomp.compilation import CompiledUpdate, compile_scope, update_losses
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss
from sb3_pomp.pomp.safety import TensorSnapshot, all_finite
from sb3_pomp.pomp.temperature import Temperature
from sb3_pomp.pomp.update import (
    Objectives,
    OptimizerStepper,
    TensorAdamStepper,
    UpdateLosses,
    UpdateNetworks,
    UpdateSettings,
    UpdateState,
    pomp_update,
)
from sb3_pomp.termination import TerminationFn

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import BatchedContinuousCritic

logger = logging.getLogger(__name__)

#: ``(step, critic batch, actor start states) -> logged values``: one update of a ``train()`` call.
UpdateFn = Callable[[int, TransitionBatch, th.Tensor], UpdateLosses]

_UNDO_MESSAGE = (
    "POMP: non-finite values (NaN/inf) in the critic/actor updates: the updates of this train() call were undone. "
    "Likely causes: unnormalised or huge rewards, a termination function that misses terminal states (the critic "
    "then bootstraps through them and explodes), a dynamics model that blows up under the actor's actions, or a "
    "too large learning rate."
)


class TrainCallLosses(NamedTuple):
    """The means over one ``train()`` call's updates, for logging (``ent_coef_loss``: ``None`` when alpha is fixed)."""

    n_updates: int
    critic_loss: float
    actor_loss: float
    ent_coef: float
    ent_coef_loss: float | None


class Learner:
    """
    The critic, actor, temperature and target updates of a POMP agent.

    :param actor: The policy's actor.
    :param critic: The policy's critic.
    :param critic_target: The policy's target critic.
    :param temperature: The entropy temperature.
    :param compile_updates: ``False`` (eager), ``True``/``"losses"`` (compiled loss functions) or ``"update"``
        (each whole update one compiled graph; refuses optimisers other than one-group Adam/AdamW here).
    :raises ValueError: For an optimiser the compiled whole update cannot step.
    """

    def __init__(
        self,
        actor: Actor,
        critic: BatchedContinuousCritic,
        critic_target: BatchedContinuousCritic,
        temperature: Temperature,
        compile_updates: bool | str,
    ) -> None:
        self.actor, self.critic, self.critic_target = actor, critic, critic_target
        self.temperature = temperature
        scope = compile_scope(compile_updates)
        self.objectives = Objectives(*update_losses(sac_critic_loss, maac_actor_loss, scope == "losses"))
        self.compiled_update = CompiledUpdate(pomp_update) if scope == "update" else None
        # Batch-norm running statistics, copied to the target at every target update as in SAC (empty for MLPs).
        self.batch_norm_stats = get_parameters_by_name(critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(critic_target, ["running_"])
        #: ``train()`` calls undone because they produced non-finite values.
        self.n_skipped_calls = 0
        if self.compiled_update is not None:
            self.update_state()  # refuses optimisers the compiled update cannot step, before any training

    def optimizers(self) -> list[th.optim.Optimizer]:
        """The actor's, the critic's and (when alpha is learned) the temperature's optimiser."""
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.critic.optimizer]
        if self.temperature.optimizer is not None:
            optimizers.append(self.temperature.optimizer)
        return optimizers

    def tensors(self) -> list[th.Tensor]:
        """What a ``train()`` call changes besides the optimisers: actor, critic and target weights and buffers
        (batch-norm statistics), and ``log alpha``."""
        networks = (self.actor, self.critic, self.critic_target)
        tensors = [p for net in networks for p in net.parameters()] + [b for net in networks for b in net.buffers()]
        if self.temperature.log_ent_coef is not None:
            tensors.append(self.temperature.log_ent_coef)
        return tensors

    def update_state(self, eager: bool = False) -> UpdateState:
        """What the updates change and their optimiser steps: the optimisers' own ``step()`` in eager mode, Adam on
        the optimisers' state tensors in the compiled whole update (created where missing; ``eager``: the eager
        steps in any case)."""
        compiled = self.compiled_update is not None and not eager

        def stepper(optimizer: th.optim.Optimizer, name: str) -> OptimizerStepper | TensorAdamStepper:
            return TensorAdamStepper(optimizer, name) if compiled else OptimizerStepper(optimizer)

        temperature = self.temperature
        return UpdateState(
            critic_step=stepper(self.critic.optimizer, "critic"),
            actor_step=stepper(self.actor.optimizer, "actor"),
            log_ent_coef=temperature.log_ent_coef,
            temperature_step=None if temperature.optimizer is None else stepper(temperature.optimizer, "temperature"),
            ent_coef=temperature.fixed,
            target_params=list(self.critic_target.parameters()),
            critic_params=list(self.critic.parameters()),
            batch_norm_target=self.batch_norm_stats_target,
            batch_norm_stats=self.batch_norm_stats,
        )

    def update_function(
        self,
        dynamics: ProbabilisticEnsemble,
        termination_fn: TerminationFn | None,
        normalization: Normalization | None,
        settings: UpdateSettings,
        target_update_interval: int,
        eager: bool = False,
    ) -> UpdateFn:
        """
        One update of a ``train()`` call, eager or compiled: ``update(step, critic_batch, actor_starts)``.

        :param dynamics: The fitted ensemble.
        :param termination_fn: The termination rule of the model rollouts.
        :param normalization: ``VecNormalize`` statistics (``None``: none).
        :param settings: The update's constants.
        :param target_update_interval: The target critic is updated after updates ``0, k, 2k, ...`` of the call.
        :param eager: Run :func:`~sb3_pomp.pomp.update.pomp_update` eagerly even when the whole update is compiled
            (the loss functions stay as configured), e.g. to compare the two.
        """
        networks = UpdateNetworks(self.actor, self.critic, self.critic_target, dynamics, termination_fn, normalization)
        state, objectives, interval = self.update_state(eager), self.objectives, int(target_update_interval)
        run: Callable[..., UpdateLosses] = pomp_update if eager else (self.compiled_update or pomp_update)

        def update(step: int, batch: TransitionBatch, starts: th.Tensor) -> UpdateLosses:
            return run(batch, starts, networks, state, settings, step % interval == 0, objectives)

        return update

    def train_call(
        self,
        critic_batches: list[TransitionBatch],
        actor_starts: tuple[th.Tensor, ...],
        update: UpdateFn,
        timestep: int,
    ) -> TrainCallLosses | None:
        """
        The updates of one ``train()`` call, guarded against numerical faults with one check for the call (one
        host synchronisation, which the loss logging needs anyway): if a loss, a weight or an optimiser moment
        came out NaN/inf, every update of the call is undone (weights, target, temperature and optimiser states
        restored), counted in :attr:`n_skipped_calls` and warned about.

        :param critic_batches: One critic batch per update.
        :param actor_starts: One batch of actor start states per update.
        :param update: The update (:meth:`update_function`).
        :param timestep: The agent's step, for the warning.
        :return: The call's mean losses, ``None`` when it was undone.
        """
        snapshot = TensorSnapshot(self.tensors(), self.optimizers())
        results = [
            update(step, batch, starts) for step, (batch, starts) in enumerate(zip(critic_batches, actor_starts))
        ]
        critic_losses = [result.critic_loss for result in results]
        actor_losses = [result.actor_loss for result in results]
        ent_coef_losses = [result.ent_coef_loss for result in results if result.ent_coef_loss is not None]
        if not all_finite([*critic_losses, *actor_losses, *ent_coef_losses, *snapshot.current_tensors()]):
            snapshot.restore()
            self._warn_undone(timestep, critic_losses, actor_losses)
            return None
        return TrainCallLosses(
            n_updates=len(results),
            critic_loss=th.stack(critic_losses).mean().item(),
            actor_loss=th.stack(actor_losses).mean().item(),
            ent_coef=th.stack([result.ent_coef for result in results]).mean().item(),
            ent_coef_loss=th.stack(ent_coef_losses).mean().item() if ent_coef_losses else None,
        )

    def _warn_undone(self, timestep: int, critic_losses: list[th.Tensor], actor_losses: list[th.Tensor]) -> None:
        self.n_skipped_calls += 1
        critic_loss, actor_loss = th.stack(critic_losses).mean().item(), th.stack(actor_losses).mean().item()
        logger.warning(
            "%s (step %d, %d updates, mean critic loss %.3g, actor loss %.3g, %d skipped calls so far)",
            _UNDO_MESSAGE,
            timestep,
            len(critic_losses),
            critic_loss,
            actor_loss,
            self.n_skipped_calls,
        )
        # Constant text: Python's default filter shows it once, the logger has every occurrence.
        warnings.warn(_UNDO_MESSAGE, RuntimeWarning, stacklevel=4)

    def state_dict(self) -> dict[str, Any]:
        """The learner's counters saved with the agent (its tensors are saved by SB3, under SAC's names)."""
        return {"n_skipped_calls": self.n_skipped_calls}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.n_skipped_calls = int(state.get("n_skipped_calls", 0))


def record_train_call(
    sb3_logger: Logger,
    losses: TrainCallLosses | None,
    n_updates: int,
    n_skipped_calls: int,
) -> int:
    """
    Record one ``train()`` call under SAC's names (``train/...``), or the skipped calls' count when it was undone.

    :param sb3_logger: The SB3 logger.
    :param losses: The call's losses (``None``: undone, non-finite).
    :param n_updates: The agent's update count before the call.
    :param n_skipped_calls: The learner's count of undone calls.
    :return: The update count after the call.
    """
    if losses is None:
        sb3_logger.record("reliability/n_skipped_train_calls", n_skipped_calls)
        return n_updates
    n_updates += losses.n_updates
    sb3_logger.record("train/n_updates", n_updates, exclude="tensorboard")
    sb3_logger.record("train/ent_coef", losses.ent_coef)
    sb3_logger.record("train/actor_loss", losses.actor_loss)
    sb3_logger.record("train/critic_loss", losses.critic_loss)
    if losses.ent_coef_loss is not None:
        sb3_logger.record("train/ent_coef_loss", losses.ent_coef_loss)
    return n_updates
