"""POMP's decision-time planning: the planner and the decision rule plugged into :meth:`POMPPolicy._predict`."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch as th
from stable_baselines3.common.logger import Logger

from sb3_pomp.decision_rule import AgentParts, DecisionRule
from sb3_pomp.normalization import Normalization, unnormalize_obs
from sb3_pomp.planning import BasePlanner, PlanningProblem, PlanResult
from sb3_pomp.pomp.losses import min_q

if TYPE_CHECKING:
    from sb3_pomp.pomp.policies import POMPPolicy

logger = logging.getLogger(__name__)


def policy_parts(policy: POMPPolicy) -> AgentParts:
    """The decision rule's view of a POMP policy: its actor as proposal and log-density, its critic's min-Q."""
    actor, critic = policy.actor, policy.critic
    return AgentParts(
        proposal=lambda obs, deterministic: actor(obs, deterministic=deterministic),
        value=lambda obs, actions: min_q(critic, obs, actions),
        log_prob=actor.log_prob,
    )


class PlannedDecision:
    """
    Decision-time planning for a POMP agent, plugged into :meth:`POMPPolicy._predict`.

    * Evaluation (``deterministic=True``): the initial plan is the policy's mean action sequence, the
      objective includes the conservative term, and the best candidate is taken (argmax).
    * Training / data collection (``deterministic=False``): the initial plan is a policy sample, there is no
      conservative term, the iteration count ``N_d`` follows the rule's ``train_iterations`` (drawn uniformly
      in ``0 .. n_iterations`` per call by default, as in the authors' code; a draw of 0 lets the policy act
      alone), and the planner's stochastic selection is used (softmax over improvements for D3P).

    :param planner: The planner (its ``horizon`` is the plan length).
    :param rule: The decision rule (:class:`sb3_pomp.decision_rule.DecisionRule`).
    :param sb3_logger: Returns the agent's SB3 logger, or ``None`` before ``learn`` set one up (planner
        statistics are then not recorded). Data-collection decisions are recorded under ``planner/``,
        evaluation decisions (e.g. those of an ``EvalCallback``) under ``planner_eval/``, so that the two
        modes' statistics never mix; ``planner/n_fallback`` counts the fallbacks of both.
    """

    def __init__(
        self,
        planner: BasePlanner,
        rule: DecisionRule,
        sb3_logger: Callable[[], Logger | None] = lambda: None,
    ) -> None:
        self.planner = planner
        self.rule = rule
        self.sb3_logger = sb3_logger
        self.n_fallback_total = 0
        if rule.settings.train_iterations is not None and not planner.has_iterations:
            logger.warning(
                "POMP planner: %s does not iterate, so train_iterations=%r has no effect (set train_iterations=None "
                "to silence this).",
                type(planner).__name__,
                rule.settings.train_iterations,
            )

    def __repr__(self) -> str:
        return f"PlannedDecision({self.planner!r}, {self.rule!r})"

    @property
    def eval_iterations(self) -> int | None:
        """The planner's own iteration count, used at evaluation (``None`` for planners that do not iterate)."""
        return getattr(self.planner, "n_iterations", None) if self.planner.has_iterations else None

    def iterations_for_call(self, deterministic: bool) -> int | None:
        """This call's iteration count (``None``: the planner's own)."""
        train_iterations = self.rule.settings.train_iterations
        if deterministic or train_iterations is None or not self.planner.has_iterations:
            return None
        if train_iterations == "uniform":
            return int(th.randint(0, int(self.eval_iterations) + 1, ()).item())  # type: ignore[arg-type]
        return int(train_iterations)

    def problem(
        self, policy: POMPPolicy, deterministic: bool, normalization: Normalization | None = None
    ) -> PlanningProblem:
        """The planning problem of the policy's current model, critic and actor (:meth:`DecisionRule.problem`)."""
        return self.rule.problem(policy_parts(policy), policy.dynamics, deterministic, normalization)

    def plan(
        self, policy: POMPPolicy, obs: th.Tensor, deterministic: bool, normalization: Normalization | None = None
    ) -> PlanResult | None:
        """
        Run the planner (``None`` when this call draws zero iterations: the policy acts alone).

        :param policy: The agent's policy.
        :param obs: Raw (unnormalised) start states ``[B, n]``.
        :param deterministic: Evaluation or data-collection mode.
        :param normalization: ``VecNormalize`` statistics (see :meth:`DecisionRule.problem`).
        """
        n_iterations = self.iterations_for_call(deterministic)
        effective = self.eval_iterations if n_iterations is None else n_iterations
        if effective == 0 and not deterministic:
            return None
        with policy.dynamics.frozen_elites():
            problem = self.problem(policy, deterministic, normalization)
            return self.planner.plan(obs, problem, deterministic=deterministic, n_iterations=n_iterations)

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
        self._log(result, deterministic)
        return result.first_action

    def _log(self, result: PlanResult, deterministic: bool) -> None:
        n_fallback = int(result.n_fallback)
        self.n_fallback_total += n_fallback
        if n_fallback:
            logger.warning(
                "POMP planner: %d observation(s) fell back to the policy action (non-finite model or critic output).",
                n_fallback,
            )
        sb3_logger = self.sb3_logger()
        if sb3_logger is None:
            return
        group = "planner_eval" if deterministic else "planner"
        sb3_logger.record_mean(f"{group}/improvement", float(result.diagnostics["improvement"].mean()))
        sb3_logger.record_mean(f"{group}/objective", float(result.objective.mean()))
        if "step_size" in result.diagnostics:
            sb3_logger.record_mean(f"{group}/step_size", float(result.diagnostics["step_size"].float().mean()))
        sb3_logger.record("planner/n_fallback", self.n_fallback_total)
