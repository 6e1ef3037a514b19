"""The two POMP learning objectives: the SAC critic loss and the MAAC pathwise actor loss (paper Sec. 3)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.sac.policies import Actor

from sb3_pomp.buffers import TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization, normalize_obs, normalize_reward
from sb3_pomp.rollout import discounted_sum, rollout
from sb3_pomp.termination import TerminationFn

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import BatchedContinuousCritic


def min_q(critic: ContinuousCritic | BatchedContinuousCritic, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    Minimum over the critic's Q-networks, shape ``[N]``: POMP's batched critic in one call, any SB3
    ``ContinuousCritic`` (SAC, TD3, CrossQ: :class:`sb3_pomp.PlannedAgent`) through its ``forward``.
    """
    if hasattr(critic, "q_values"):
        return critic.q_values(obs, actions).min(dim=0).values
    return th.cat(critic(obs, actions), dim=1).min(dim=1).values


def sac_critic_loss(
    batch: TransitionBatch,
    actor: Actor,
    critic: BatchedContinuousCritic,
    critic_target: BatchedContinuousCritic,
    ent_coef: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """
    Soft Bellman residual ``J_Q`` (twin Q, target networks, entropy bonus), as in SAC.

    :param batch: Mixed real/model transitions (``dones`` are terminations, not truncations).
    :param actor: The policy, used for the next action.
    :param critic: The critic being trained.
    :param critic_target: Polyak-averaged target critic.
    :param ent_coef: Entropy temperature alpha (detached).
    :param gamma: Discount factor.
    :return: Scalar loss (sum over Q-networks of half the MSE).
    """
    with th.no_grad():
        next_actions, next_log_prob = actor.action_log_prob(batch.next_observations)
        next_q = min_q(critic_target, batch.next_observations, next_actions) - ent_coef * next_log_prob
        target = (batch.rewards + (1.0 - batch.dones) * gamma * next_q).unsqueeze(1)
    current = critic.q_values(batch.observations, batch.actions)  # [n_critics, N]
    return 0.5 * ((current - target.squeeze(1)) ** 2).mean(dim=1).sum()


def maac_actor_loss(
    obs: th.Tensor,
    actor: Actor,
    critic: BatchedContinuousCritic,
    dynamics: ProbabilisticEnsemble,
    termination_fn: TerminationFn | None,
    horizon: int,
    gamma: float,
    ent_coef: th.Tensor,
    sample_model: bool = True,
    normalization: Normalization | None = None,
) -> tuple[th.Tensor, th.Tensor]:
    """
    MAAC pathwise actor loss through the learned model (paper Sec. 3, ``J_pi``; authors' code).

    From real start states, roll ``horizon`` steps: at steps ``t < H-1`` the policy acts, a random elite per
    sample predicts (with reparameterised noise) the next state and reward, and the entropy-regularised
    reward is accumulated; at step ``H-1`` the critic's min-Q replaces the reward (so with H=4 the critic
    stands in for the 4th reward). A terminal transition stops accumulation for that sample.

    .. math::
        J = -\\mathbb{E}\\Big[\\sum_{t<H-1} \\gamma^t m_t (r_t - \\alpha \\log\\pi_t)
            + \\gamma^{H-1} m_{H-1} (\\min Q(s_{H-1}, a_{H-1}) - \\alpha \\log\\pi_{H-1})\\Big]

    Gradients flow through the model into the actions; callers restrict the backward pass to the actor's
    parameters, so the model and the critic receive no gradient from this loss.

    :param obs: Real start states ``[N, obs_dim]``.
    :param actor: The policy (reparameterised squashed Gaussian).
    :param critic: Critic whose min-Q is the terminal value.
    :param dynamics: Fitted ensemble.
    :param termination_fn: ``(obs, act, next_obs) -> bool[N]`` or ``None`` (never terminates).
    :param horizon: H >= 1 (H=1 is the SAC actor loss).
    :param gamma: Discount factor.
    :param ent_coef: Entropy temperature alpha (detached).
    :param sample_model: Sample the members' Gaussians (True in the authors' code) or use their means.
    :param normalization: ``VecNormalize`` statistics (``None``: none). The model and the termination function
        work on raw states; the actor and the critic see normalised ones and the return sums normalised rewards.
    :return: The scalar loss and the log-probability of the first action (for the temperature update).
    """

    def act(_h: int, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return actor.action_log_prob(normalize_obs(normalization, x))

    def model_step(x: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        next_x, reward = dynamics.step_random_elite(x, actions, sample=sample_model)
        return next_x, normalize_reward(normalization, reward)

    model = rollout(obs, horizon, act, model_step, termination_fn)
    terms = [reward - ent_coef * log_prob for reward, log_prob in zip(model.rewards, model.log_probs)]
    last_q = min_q(critic, normalize_obs(normalization, model.states[-1]), model.actions[-1])
    terms.append(last_q - ent_coef * model.log_probs[-1])
    return -discounted_sum(terms, model.alive, gamma).mean(), model.log_probs[0]
