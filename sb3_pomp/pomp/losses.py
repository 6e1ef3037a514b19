"""The two POMP learning objectives: the SAC critic loss and the MAAC pathwise actor loss (paper Sec. 3)."""

from __future__ import annotations

from collections.abc import Callable

import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.sac.policies import Actor

from sb3_pomp.buffers import TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.pomp.normalization import Normalization, normalize_obs, normalize_reward

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]


def min_q(critic: ContinuousCritic, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """Minimum over the critic's Q-networks, shape ``[N]``."""
    if hasattr(critic, "q_values"):
        return critic.q_values(obs, actions).min(dim=0).values
    return th.cat(critic(obs, actions), dim=1).min(dim=1).values


def sac_critic_loss(
    batch: TransitionBatch,
    actor: Actor,
    critic: ContinuousCritic,
    critic_target: ContinuousCritic,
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
    if hasattr(critic, "q_values"):
        current = critic.q_values(batch.observations, batch.actions)  # [n_critics, N]
        return 0.5 * ((current - target.squeeze(1)) ** 2).mean(dim=1).sum()
    return 0.5 * sum(((q - target) ** 2).mean() for q in critic(batch.observations, batch.actions))


def maac_actor_loss(
    obs: th.Tensor,
    actor: Actor,
    critic: ContinuousCritic,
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
    ret = th.zeros(obs.shape[0], device=obs.device)
    alive = th.ones(obs.shape[0], device=obs.device)
    discount = 1.0
    x = obs
    first_log_prob = None
    for t in range(horizon):
        policy_x = normalize_obs(normalization, x)
        actions, log_prob = actor.action_log_prob(policy_x)
        if first_log_prob is None:
            first_log_prob = log_prob
        if t < horizon - 1:
            next_x, reward = dynamics.step_random_elite(x, actions, sample=sample_model)
            reward = normalize_reward(normalization, reward)
            ret = ret + discount * alive * (reward - ent_coef * log_prob)
            if termination_fn is not None:
                alive = alive * (~termination_fn(x.detach(), actions.detach(), next_x.detach())).float()
            x = next_x
            discount *= gamma
        else:
            ret = ret + discount * alive * (min_q(critic, policy_x, actions) - ent_coef * log_prob)
    assert first_log_prob is not None
    return -ret.mean(), first_log_prob
