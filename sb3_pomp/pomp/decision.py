"""POMP's decision rule: plan with the learned model, the critic and the policy at decision time (Sec. 4.2)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

import torch as th
from stable_baselines3.sac.policies import Actor

from sb3_pomp.planning import PlanningProblem, PlanResult, make_planner
from sb3_pomp.pomp.losses import min_q
from sb3_pomp.pomp.normalization import Normalization, normalize_obs, normalize_reward, unnormalize_obs
from sb3_pomp.pomp.policies import HALF_LOG_2PI, SQUASH_EPS

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import POMPPolicy
    from sb3_pomp.pomp.pomp import POMP

logger = logging.getLogger(__name__)


def squashed_gaussian_log_prob(actor: Actor, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    Log-density of the actor's tanh-squashed Gaussian at given actions in ``[-1, 1]`` (finite on the closed box).

    :param actor: SB3 SAC actor.
    :param obs: ``[B, n]``.
    :param actions: ``[B, m]`` in ``[-1, 1]``.
    :return: ``[B]``.
    """
    mean, log_std, _ = actor.get_action_dist_params(obs)
    a = actions.clamp(-1.0 + SQUASH_EPS, 1.0 - SQUASH_EPS)
    u = th.atanh(a)
    gauss = -0.5 * ((u - mean) * th.exp(-log_std)) ** 2 - log_std - HALF_LOG_2PI
    return (gauss - th.log(1.0 - a.pow(2) + SQUASH_EPS)).sum(dim=-1)


class PlannedDecision:
    """
    Decision-time planning for a POMP agent, plugged into :meth:`POMPPolicy._predict`.

    * Evaluation (``deterministic=True``): the initial plan is the policy's mean action sequence, the
      objective includes the conservative term ``conservative_coef * log pi(a_0 | x_0)``, and the best
      candidate is taken (argmax).
    * Training / data collection (``deterministic=False``): the initial plan is a policy sample, there is no
      conservative term, ``N_d`` is drawn uniformly from ``0 .. n_iterations`` at every call as in the
      authors' code (``train_iterations="uniform"``; an int fixes it), and the planner's stochastic selection
      is used (softmax over improvements for D3P).

    Both modes plan over the mean of the elites' predictions with the critic's min-Q as terminal value and,
    with ``entropy_bonus``, the ``-alpha log pi`` bonus of the authors' objective.

    :param algo: The POMP agent (gives gamma, the temperature, the termination function and the logger).
    :param planner: Planner name (see :data:`sb3_pomp.planning.PLANNERS`).
    :param conservative_coef: Weight of the conservative log-likelihood term at evaluation (0.1).
    :param train_iterations: ``"uniform"`` (draw N_d in ``0..n_iterations`` per step), an int, or ``None``
        (the planner's own ``n_iterations``) for data collection.
    :param entropy_bonus: Add ``-alpha log pi(a_h | x_h)`` to every step of the objective.
    :param planner_kwargs: Passed to the planner; ``horizon`` defaults to the agent's ``horizon``.
    """

    def __init__(
        self,
        algo: POMP,
        planner: str,
        conservative_coef: float = 0.1,
        train_iterations: str | int | None = "uniform",
        entropy_bonus: bool = True,
        **planner_kwargs: Any,
    ) -> None:
        if conservative_coef < 0:
            raise ValueError(f"conservative_coef must be >= 0, got {conservative_coef}.")
        if not (train_iterations is None or train_iterations == "uniform" or isinstance(train_iterations, int)):
            raise ValueError(f"train_iterations must be 'uniform', an int or None, got {train_iterations!r}.")
        self.algo = algo
        self.name = planner
        self.conservative_coef = float(conservative_coef)
        self.train_iterations = train_iterations
        self.entropy_bonus = entropy_bonus
        planner_kwargs.setdefault("horizon", int(algo.horizon))
        self.planner = make_planner(planner, **planner_kwargs)
        self.eval_iterations = getattr(self.planner, "n_iterations", None)
        self.n_fallback_total = 0

    def __repr__(self) -> str:
        return f"PlannedDecision({self.planner!r}, conservative_coef={self.conservative_coef})"

    def problem(
        self, policy: POMPPolicy, deterministic: bool, normalization: Normalization | None = None
    ) -> PlanningProblem:
        """
        The planning problem of the current model, critic and policy, over raw (unnormalised) states.

        :param policy: The agent's policy.
        :param deterministic: Evaluation (conservative term) or data-collection mode.
        :param normalization: ``VecNormalize`` statistics: the actor and the critic see normalised states and
            the objective sums normalised rewards, as in training (``None``: no normalisation).
        """
        actor, critic, dynamics = policy.actor, policy.critic, policy.dynamics

        def proposal(obs: th.Tensor) -> th.Tensor:
            return actor(normalize_obs(normalization, obs), deterministic=deterministic)

        def log_prob(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            return squashed_gaussian_log_prob(actor, normalize_obs(normalization, obs), actions)

        def terminal_value(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            return min_q(critic, normalize_obs(normalization, obs), actions)

        step = dynamics.step_elite_mean
        if normalization is not None and normalization.reward_std is not None:

            def step(obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
                next_obs, reward = dynamics.step_elite_mean(obs, actions)
                return next_obs, normalize_reward(normalization, reward)

        return PlanningProblem(
            dynamics=step,
            terminal_value=terminal_value,
            proposal=proposal,
            gamma=float(self.algo.gamma),
            termination=self.algo.termination_fn,
            log_prob=log_prob,
            conservative_coef=self.conservative_coef if deterministic else 0.0,
            entropy_coef=float(self.algo._ent_coef()) if self.entropy_bonus else 0.0,
        )

    def _iterations_for_call(self, deterministic: bool) -> int | None:
        if deterministic or self.eval_iterations is None or self.train_iterations is None:
            return self.eval_iterations
        if self.train_iterations == "uniform":
            return int(th.randint(0, int(self.eval_iterations) + 1, ()).item())
        return int(self.train_iterations)

    def plan(
        self, policy: POMPPolicy, obs: th.Tensor, deterministic: bool, normalization: Normalization | None = None
    ) -> PlanResult | None:
        """
        Run the planner (``None`` when this call draws zero iterations: the policy acts alone).

        :param policy: The agent's policy.
        :param obs: Raw (unnormalised) start states ``[B, n]``.
        :param deterministic: Evaluation or data-collection mode.
        :param normalization: ``VecNormalize`` statistics (see :meth:`problem`).
        """
        n_iterations = self._iterations_for_call(deterministic)
        if n_iterations == 0 and not deterministic:
            return None
        if n_iterations is not None:
            self.planner.n_iterations = n_iterations
        try:
            with policy.dynamics.frozen_elites():
                problem = self.problem(policy, deterministic, normalization)
                return self.planner.plan(obs, problem, deterministic=deterministic)
        finally:
            if self.eval_iterations is not None:
                self.planner.n_iterations = self.eval_iterations

    def act(self, policy: POMPPolicy, obs: th.Tensor, deterministic: bool) -> th.Tensor:
        """
        Planned first actions ``[B, m]`` in ``[-1, 1]``.

        :param policy: The agent's policy (in eval mode: ``predict`` sets it, as SB3 does).
        :param obs: Observations as the policy sees them (normalised under ``VecNormalize``).
        :param deterministic: Evaluation or data-collection mode.
        """
        source = policy.normalization_source
        normalization = source() if source is not None else None
        # The model and the termination function work in raw units: map the observations back (exact up to
        # rounding, except at VecNormalize's clip bounds).
        result = self.plan(policy, unnormalize_obs(normalization, obs), deterministic, normalization)
        if result is None:
            return policy.actor(obs, deterministic=deterministic)
        self._log(result)
        return result.first_action

    def _log(self, result: PlanResult) -> None:
        n_fallback = int(result.n_fallback)
        self.n_fallback_total += n_fallback
        if n_fallback:
            logger.warning(
                "POMP planner: %d observation(s) fell back to the policy action (non-finite model or critic output).",
                n_fallback,
            )
        sb3_logger = getattr(self.algo, "_logger", None)
        if sb3_logger is None:
            return
        sb3_logger.record_mean("planner/improvement", float(result.diagnostics["improvement"].mean()))
        sb3_logger.record_mean("planner/objective", float(result.objective.mean()))
        if "step_size" in result.diagnostics:
            sb3_logger.record_mean("planner/step_size", float(result.diagnostics["step_size"].float().mean()))
        sb3_logger.record("planner/n_fallback", self.n_fallback_total)
