"""Zero-order baselines: random shooting, CEM (Sec. 5.2 of the paper) and TD-MPC-style MPPI."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from sb3_pomp.planning.base import (
    BasePlanner,
    PlanOutcome,
    gumbel_noise,
    rollout_cost,
    row_has_nonfinite,
    safe_objective,
    select_plan,
)
from sb3_pomp.planning.problem import PlanningProblem


def evaluate_candidates(problem: PlanningProblem, obs: Tensor, plans: Tensor) -> Tensor:
    """
    Objectives of ``K`` plans per observation, in one batch of ``B * K`` rows.

    :param problem: The planning problem.
    :param obs: ``[B, n]``.
    :param plans: ``[B, K, H, m]``.
    :return: ``[B, K]``.
    """
    batch, k = plans.shape[:2]
    flat = plans.reshape(batch * k, *plans.shape[2:])
    return problem.evaluate(obs.repeat_interleave(k, dim=0), flat).reshape(batch, k)


def standard_normal(shape: tuple[int, ...], generator: torch.Generator | None, like: Tensor) -> Tensor:
    """Standard-normal draws shared by every observation of a batch (common random numbers)."""
    return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)


class _SamplingPlanner(BasePlanner):
    """Shared helpers of the sampling planners (no gradients needed)."""

    needs_grad = False

    @staticmethod
    def _initial(obs: Tensor, problem: PlanningProblem, horizon: int) -> tuple[Tensor, Tensor]:
        trajectory = problem.proposal_plan(obs, horizon)
        return trajectory.stacked_actions(), trajectory.objective

    @staticmethod
    def _samples_for_budget(budget: int, horizon: int, n_iterations: int, extra: int = 0) -> int:
        """Samples per iteration that fit ``budget`` after the initial rollout and ``extra`` rollouts."""
        rollouts = budget // rollout_cost(horizon) - 1 - extra
        return max(rollouts // max(n_iterations, 1), 0)


class RandomShootingPlanner(_SamplingPlanner):
    """
    Random shooting: ``n_samples`` plans drawn uniformly from ``[-1, 1]^{H x m}``, scored by the objective;
    the best one wins (the proposal's plan is one more candidate).

    :param horizon: Plan length ``H``.
    :param n_samples: Number of random plans.
    :param budget: Model evaluations per observation; if given, ``n_samples`` is derived from it.
    :param never_worse: Keep the proposal's plan as a candidate.
    """

    def __init__(
        self, horizon: int = 4, n_samples: int = 256, budget: int | None = None, never_worse: bool = True
    ) -> None:
        super().__init__(horizon=horizon, budget=budget, never_worse=never_worse)
        if n_samples < 0:
            raise ValueError("n_samples must be >= 0")
        self.n_samples = int(n_samples) if budget is None else self._samples_for_budget(budget, horizon, 1)

    def cost(self, deterministic: bool = True) -> int:
        return rollout_cost(self.horizon) * (1 + self.n_samples)

    def _plan(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        initial_actions, initial_objective = self._initial(obs, problem, self.horizon)
        nonfinite = ~torch.isfinite(initial_objective)
        if self.n_samples == 0:
            return PlanOutcome(
                initial_actions, initial_objective, initial_objective, initial_actions, nonfinite, self.cost()
            )
        batch, m_dim = obs.shape[0], initial_actions.shape[-1]
        noise = torch.rand(
            (self.n_samples, self.horizon, m_dim), generator=generator, device=obs.device, dtype=obs.dtype
        )
        plans = (noise * 2 - 1).expand(batch, -1, -1, -1)
        objectives = evaluate_candidates(problem, obs, plans)
        nonfinite = nonfinite | row_has_nonfinite(objectives, batch)
        if self.never_worse:
            plans = torch.cat([initial_actions[:, None], plans], dim=1)
            objectives = torch.cat([initial_objective[:, None], objectives], dim=1)
        actions, objective, _ = select_plan(plans, objectives, True)
        return PlanOutcome(actions, objective, initial_objective, initial_actions, nonfinite, self.cost())


class _GaussianSearch(_SamplingPlanner):
    """
    Iterated Gaussian search over plans, the mean warm-started with the proposal's plan (CEM and MPPI).

    Each iteration draws ``n_samples`` plans ``clip(mean + std * eps, -1, 1)`` (the first one is the current
    mean itself), scores them, and refits ``mean`` and ``std`` on the ``n_elites`` best (subclasses define the
    refit). The best plan seen (the proposal's included, with ``never_worse``) is returned, or, for
    subclasses with ``stochastic_elite`` in stochastic calls, one final elite drawn by its weight.
    """

    #: Stochastic calls return a final elite drawn by weight instead of the best plan seen.
    stochastic_elite: bool = False

    def __init__(
        self,
        horizon: int,
        n_iterations: int,
        n_samples: int,
        n_elites: int,
        init_std: float,
        min_std: float,
        max_std: float,
        momentum: float,
        budget: int | None,
        never_worse: bool,
    ) -> None:
        super().__init__(horizon=horizon, budget=budget, never_worse=never_worse)
        if n_iterations < 0 or n_samples < 0 or n_elites < 1:
            raise ValueError("need n_iterations >= 0, n_samples >= 0 and n_elites >= 1")
        if not 0.0 <= momentum < 1.0:
            raise ValueError("momentum must lie in [0, 1)")
        self.n_iterations = int(n_iterations)
        self.n_elites = int(n_elites)
        self.init_std = float(init_std)
        self.min_std = float(min_std)
        self.max_std = float(max_std)
        self.momentum = float(momentum)
        self.n_samples = int(n_samples)

    def _extra_rollouts(self, deterministic: bool) -> int:
        """Rollouts spent once before the iterations (e.g. policy samples)."""
        return 0

    def cost(self, deterministic: bool = True) -> int:
        c = rollout_cost(self.horizon)
        if self.n_iterations == 0 or self.n_samples == 0:
            return c
        return c * (1 + self._extra_rollouts(deterministic) + self.n_iterations * self.n_samples)

    def _refit(self, elites: Tensor, elite_objectives: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(mean, std, weights)`` from elites ``[B, k, H, m]`` and their objectives ``[B, k]``."""
        raise NotImplementedError

    def _pool(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, initial: tuple[Tensor, Tensor]
    ) -> tuple[Tensor, Tensor]:
        """
        Plans that join every iteration's elite selection without being re-scored: the proposal's plan and,
        in subclasses, further policy rollouts.

        :return: ``([B, P, H, m], [B, P])``.
        """
        return initial[0][:, None], initial[1][:, None]

    def _plan(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        initial_actions, initial_objective = self._initial(obs, problem, self.horizon)
        nonfinite = ~torch.isfinite(initial_objective)
        batch, m_dim = obs.shape[0], initial_actions.shape[-1]
        best_actions = initial_actions
        best_objective = safe_objective(initial_objective)
        if not self.never_worse:
            best_objective = torch.full_like(best_objective, -math.inf)
        if self.n_iterations == 0 or self.n_samples == 0:
            return PlanOutcome(
                initial_actions, initial_objective, initial_objective, initial_actions, nonfinite, self.cost()
            )
        pool_actions, pool_objectives = self._pool(obs, problem, deterministic, (initial_actions, initial_objective))
        nonfinite = nonfinite | row_has_nonfinite(pool_objectives, batch)
        mean = initial_actions
        std = torch.full_like(mean, self.init_std)
        elites = elite_objectives = weights = None
        for _ in range(self.n_iterations):
            eps = standard_normal((self.n_samples, self.horizon, m_dim), generator, obs)
            eps[0] = 0.0  # the current mean is always one of the samples
            plans = (mean[:, None] + std[:, None] * eps).clamp(-1.0, 1.0)
            objectives = evaluate_candidates(problem, obs, plans)
            nonfinite = nonfinite | row_has_nonfinite(objectives, batch)
            plan, objective, _ = select_plan(plans, objectives, True)
            objective = safe_objective(objective)
            better = objective > best_objective
            best_objective = torch.where(better, objective, best_objective)
            best_actions = torch.where(better[:, None, None], plan, best_actions)
            all_plans = torch.cat([pool_actions, plans], dim=1)
            all_objectives = safe_objective(torch.cat([pool_objectives, objectives], dim=1))
            k = min(self.n_elites, all_plans.shape[1])
            elite_objectives, index = all_objectives.topk(k, dim=1)
            elites = all_plans.gather(1, index[:, :, None, None].expand(-1, -1, self.horizon, m_dim))
            new_mean, new_std, weights = self._refit(elites, elite_objectives)
            mean = self.momentum * mean + (1.0 - self.momentum) * new_mean
            std = new_std.clamp(self.min_std, self.max_std)
        actions, objective = best_actions, best_objective
        if self.stochastic_elite and not deterministic and elites is not None:
            assert elite_objectives is not None and weights is not None
            # As TD-MPC: one final elite, drawn with probability given by its weight (Gumbel-max).
            logits = weights.clamp_min(torch.finfo(weights.dtype).tiny).log()
            index = (logits + gumbel_noise(weights.shape[1], generator, weights)).argmax(dim=1)
            actions = elites.gather(1, index[:, None, None, None].expand(-1, 1, *elites.shape[2:])).squeeze(1)
            objective = elite_objectives.gather(1, index[:, None]).squeeze(1)
        return PlanOutcome(
            actions, objective, initial_objective, initial_actions, nonfinite, self.cost(deterministic),
            {"final_std": std.mean(dim=(1, 2))},
        )  # fmt: skip


class CEMPlanner(_GaussianSearch):
    """
    The cross-entropy method: a Gaussian over plans (diagonal, per step and dimension), mean warm-started with
    the proposal's plan; each iteration refits mean and std to the ``n_elites`` best samples (the proposal's
    plan is one more candidate in every elite selection). Returns the best plan seen; stochastic calls return
    the same (the sampling already randomises the result).

    :param horizon: Plan length ``H``.
    :param n_iterations: Refit iterations.
    :param n_samples: Samples per iteration.
    :param n_elites: Elites per refit.
    :param init_std: Initial standard deviation (action units).
    :param min_std: Lower bound of the std.
    :param max_std: Upper bound of the std.
    :param momentum: ``mean <- momentum * mean + (1 - momentum) * elite_mean``.
    :param budget: Model evaluations per observation; if given, ``n_samples`` is derived from it.
    :param never_worse: Keep the proposal's plan as a candidate.
    """

    def __init__(
        self,
        horizon: int = 4,
        n_iterations: int = 6,
        n_samples: int = 64,
        n_elites: int = 8,
        init_std: float = 0.5,
        min_std: float = 0.05,
        max_std: float = 2.0,
        momentum: float = 0.0,
        budget: int | None = None,
        never_worse: bool = True,
    ) -> None:
        super().__init__(
            horizon, n_iterations, n_samples, n_elites, init_std, min_std, max_std, momentum, budget, never_worse
        )
        if budget is not None:
            self.n_samples = self._samples_for_budget(budget, horizon, n_iterations)

    def _refit(self, elites: Tensor, elite_objectives: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        weights = torch.full_like(elite_objectives, 1.0 / elites.shape[1])
        return elites.mean(dim=1), elites.std(dim=1, unbiased=False), weights


class MPPIPlanner(_GaussianSearch):
    """
    MPPI in the style of TD-MPC: a Gaussian around a mean warm-started with the proposal's plan; the
    ``n_elites`` best samples are weighted by ``exp(temperature * (score - max_score))`` to refit mean and std
    (mean with momentum); a fraction of the candidates are policy rollouts (computed once, they join every
    elite selection). Deterministic calls return the best plan seen (never worse than the proposal's);
    stochastic calls draw one final elite with probability given by its weight, as TD-MPC does.

    Policy samples: in deterministic mode the proposal is taken as deterministic, so the only policy
    rollout is the proposal's plan; in stochastic mode ``round(policy_fraction * n_samples)`` further
    rollouts of the (stochastic) proposal are drawn.

    :param horizon: Plan length ``H``.
    :param n_iterations: Refit iterations.
    :param n_samples: Gaussian samples per iteration.
    :param n_elites: Elites per refit.
    :param temperature: Inverse temperature of the elite weights (TD-MPC: 0.5).
    :param init_std: Initial standard deviation (action units).
    :param min_std: Lower bound of the std.
    :param max_std: Upper bound of the std.
    :param momentum: ``mean <- momentum * mean + (1 - momentum) * weighted_mean`` (TD-MPC: 0.1).
    :param policy_fraction: Policy rollouts as a fraction of ``n_samples`` (TD-MPC: 24 / 512).
    :param budget: Model evaluations per observation; if given, ``n_samples`` is derived from it.
    :param never_worse: Keep the proposal's plan as a candidate.
    """

    def __init__(
        self,
        horizon: int = 4,
        n_iterations: int = 6,
        n_samples: int = 64,
        n_elites: int = 8,
        temperature: float = 0.5,
        init_std: float = 0.5,
        min_std: float = 0.05,
        max_std: float = 2.0,
        momentum: float = 0.1,
        policy_fraction: float = 0.05,
        budget: int | None = None,
        never_worse: bool = True,
    ) -> None:
        super().__init__(
            horizon, n_iterations, n_samples, n_elites, init_std, min_std, max_std, momentum, budget, never_worse
        )
        if temperature <= 0.0 or not 0.0 <= policy_fraction < 1.0:
            raise ValueError("need temperature > 0 and 0 <= policy_fraction < 1")
        self.temperature = float(temperature)
        self.policy_fraction = float(policy_fraction)
        if budget is not None:
            # Budgets are sized for the deterministic (evaluation) mode, which spends no extra policy rollouts.
            self.n_samples = self._samples_for_budget(budget, horizon, n_iterations)

    stochastic_elite = True

    def _extra_rollouts(self, deterministic: bool) -> int:
        return 0 if deterministic else round(self.policy_fraction * self.n_samples)

    def _pool(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, initial: tuple[Tensor, Tensor]
    ) -> tuple[Tensor, Tensor]:
        initial_actions, initial_objective = initial
        n_extra = self._extra_rollouts(deterministic)
        if n_extra == 0:
            return initial_actions[:, None], initial_objective[:, None]
        trajectory = problem.proposal_plan(obs.repeat_interleave(n_extra, dim=0), self.horizon)
        batch = obs.shape[0]
        extra_actions = trajectory.stacked_actions().reshape(batch, n_extra, self.horizon, -1)
        extra_objectives = trajectory.objective.reshape(batch, n_extra)
        return (
            torch.cat([initial_actions[:, None], extra_actions], dim=1),
            torch.cat([initial_objective[:, None], extra_objectives], dim=1),
        )

    def _refit(self, elites: Tensor, elite_objectives: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        finite = torch.isfinite(elite_objectives)
        top = elite_objectives[:, :1]
        logits = torch.where(finite, self.temperature * (elite_objectives - top), torch.full_like(top, -math.inf))
        weights = torch.softmax(logits, dim=1)
        w = weights[:, :, None, None]
        mean = (w * elites).sum(dim=1)
        std = (w * (elites - mean[:, None]).square()).sum(dim=1).sqrt()
        return mean, std, weights
