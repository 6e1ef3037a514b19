"""
One whole POMP update as one function of tensors, which ``compile_updates="update"`` compiles into one graph.

An update (Algorithm 2, lines 12-15) is: the critic loss, its gradient and the critic's Adam step; the MAAC
actor loss with the updated critic, its gradient with respect to the actor's parameters only, clipping and the
actor's Adam step; the temperature step when it is learned; and, on the ``target_update_interval`` schedule,
the Polyak update of the target critic and the copy of the critic's batch-norm statistics. :func:`pomp_update`
does all of it with ``torch.autograd.grad`` (which Dynamo traces into the graph with
``torch._dynamo.config.trace_autograd_ops``) and :func:`~sb3_pomp.pomp.adam.adam_step_` (Adam as foreach ops
on the optimisers' own state), in the order of POMP's eager loop, drawing the same random numbers in the same
order: compiled, it equals the eager update up to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch as th
from stable_baselines3.sac.policies import Actor

from sb3_pomp.buffers import TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization
from sb3_pomp.pomp.adam import AdamSettings, AdamTensors, adam_step_
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss
from sb3_pomp.pomp.temperature import temperature_gradient
from sb3_pomp.termination import TerminationFn

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import BatchedContinuousCritic


@th.no_grad()
def soft_update(target: list[th.Tensor], source: list[th.Tensor], tau: float) -> None:
    """Polyak update ``target <- (1 - tau) target + tau source`` of all tensors in one fused op (SB3's
    ``polyak_update`` runs two ops per tensor)."""
    th._foreach_lerp_(target, source, float(tau))


class UpdateLosses(NamedTuple):
    """What one update logs: the losses (detached), the temperature it used and its loss (``None`` if fixed)."""

    critic_loss: th.Tensor
    actor_loss: th.Tensor
    ent_coef: th.Tensor
    ent_coef_loss: th.Tensor | None


class UpdateNetworks(NamedTuple):
    """
    The modules an update runs and what the actor loss needs besides them.

    :param actor: The policy.
    :param critic: The critic.
    :param critic_target: The target critic.
    :param dynamics: The fitted ensemble (inside ``frozen_elites``).
    :param termination_fn: Termination function of the model rollouts (``None``: never terminates).
    :param normalization: ``VecNormalize`` statistics (``None``: none).
    """

    actor: Actor
    critic: BatchedContinuousCritic
    critic_target: BatchedContinuousCritic
    dynamics: ProbabilisticEnsemble
    termination_fn: TerminationFn | None
    normalization: Normalization | None


class UpdateTensors(NamedTuple):
    """
    The state an update changes in place, as tensors (gathered once per ``train()`` call).

    :param critic: The critic optimiser's tensors.
    :param actor: The actor optimiser's tensors.
    :param log_ent_coef: ``log alpha`` when the temperature is learned, else ``None``.
    :param temperature: The temperature optimiser's tensors (``None`` with a fixed temperature).
    :param ent_coef: The fixed temperature (``None`` when it is learned).
    :param target_params: The target critic's parameters.
    :param critic_params: The critic's parameters, in the same order (the Polyak update's sources).
    :param batch_norm_target: The target critic's batch-norm running statistics (empty for MLPs).
    :param batch_norm_stats: The critic's, in the same order.
    """

    critic: AdamTensors
    actor: AdamTensors
    log_ent_coef: th.Tensor | None
    temperature: AdamTensors | None
    ent_coef: th.Tensor | None
    target_params: list[th.Tensor]
    critic_params: list[th.Tensor]
    batch_norm_target: list[th.Tensor]
    batch_norm_stats: list[th.Tensor]


@dataclass(frozen=True)
class UpdateSettings:
    """
    The constants of an update (the compiled graph specialises on them).

    :param gamma: Discount factor.
    :param horizon: MAAC horizon H.
    :param tau: Polyak coefficient of the target critic.
    :param target_entropy: Target entropy of the learned temperature.
    :param actor_grad_clip_value: Clip actor gradients by value (``None``: no clipping).
    :param actor_max_grad_norm: Clip actor gradients by global norm (``None``: no clipping).
    :param critic_adam: The critic optimiser's hyperparameters.
    :param actor_adam: The actor optimiser's hyperparameters.
    :param temperature_adam: The temperature optimiser's (``None`` with a fixed temperature).
    """

    gamma: float
    horizon: int
    tau: float
    target_entropy: float
    actor_grad_clip_value: float | None
    actor_max_grad_norm: float | None
    critic_adam: AdamSettings
    actor_adam: AdamSettings
    temperature_adam: AdamSettings | None


def gradients(loss: th.Tensor, params: list[th.Tensor]) -> list[th.Tensor | None]:
    """The gradient of ``loss`` with respect to ``params`` only (``None`` for a parameter it does not use), as
    ``loss.backward(inputs=params)`` would accumulate into fresh ``.grad`` attributes."""
    return list(th.autograd.grad(loss, params, allow_unused=True))


@th.no_grad()
def clip_gradients_(grads: list[th.Tensor | None], clip_value: float | None, max_norm: float | None) -> None:
    """
    Clip gradients in place as ``torch.nn.utils.clip_grad_value_`` and then ``clip_grad_norm_`` (L2, over all of
    them) do on parameters.

    :param grads: The gradients (``None`` entries are skipped).
    :param clip_value: Clip every entry into ``[-clip_value, clip_value]`` (``None``: no clipping by value).
    :param max_norm: Scale down to this global L2 norm (``None``: no clipping by norm).
    """
    present = [grad for grad in grads if grad is not None]
    if not present:
        return
    if clip_value is not None:
        th._foreach_clamp_min_(present, -clip_value)
        th._foreach_clamp_max_(present, clip_value)
    if max_norm is not None:
        total_norm = th.linalg.vector_norm(th.stack(th._foreach_norm(present)))
        th._foreach_mul_(present, (max_norm / (total_norm + 1e-6)).clamp(max=1.0))


def pomp_update(
    critic_batch: TransitionBatch,
    actor_starts: th.Tensor,
    networks: UpdateNetworks,
    tensors: UpdateTensors,
    settings: UpdateSettings,
    update_target: bool,
) -> UpdateLosses:
    """
    One critic and one MAAC actor update, the temperature step and (when due) the target update, in place.

    :param critic_batch: The critic's minibatch of mixed real and model transitions.
    :param actor_starts: Real start states of the actor loss' model rollouts.
    :param networks: The modules.
    :param tensors: The parameters and optimiser states to update.
    :param settings: The constants.
    :param update_target: Polyak-average the target critic and copy the batch-norm statistics after this update.
    :return: The detached losses and the temperature used, for logging.
    """
    if tensors.log_ent_coef is not None:
        ent_coef = th.exp(tensors.log_ent_coef.detach())
    else:
        assert tensors.ent_coef is not None
        ent_coef = tensors.ent_coef
    critic_loss = sac_critic_loss(
        critic_batch, networks.actor, networks.critic, networks.critic_target, ent_coef, settings.gamma
    )
    adam_step_(tensors.critic, gradients(critic_loss, tensors.critic.params), settings.critic_adam)

    actor_loss, log_prob = maac_actor_loss(
        actor_starts,
        networks.actor,
        networks.critic,
        networks.dynamics,
        networks.termination_fn,
        settings.horizon,
        settings.gamma,
        ent_coef,
        normalization=networks.normalization,
    )
    actor_grads = gradients(actor_loss, tensors.actor.params)
    clip_gradients_(actor_grads, settings.actor_grad_clip_value, settings.actor_max_grad_norm)
    adam_step_(tensors.actor, actor_grads, settings.actor_adam)

    ent_coef_loss = None
    if tensors.log_ent_coef is not None and tensors.temperature is not None and settings.temperature_adam is not None:
        grad, ent_coef_loss = temperature_gradient(log_prob, tensors.log_ent_coef, settings.target_entropy)
        adam_step_(tensors.temperature, [grad], settings.temperature_adam)

    if update_target:
        soft_update(tensors.target_params, tensors.critic_params, settings.tau)
        if tensors.batch_norm_stats:
            soft_update(tensors.batch_norm_target, tensors.batch_norm_stats, 1.0)  # a copy, as SAC's
    return UpdateLosses(critic_loss.detach(), actor_loss.detach(), ent_coef, ent_coef_loss)
