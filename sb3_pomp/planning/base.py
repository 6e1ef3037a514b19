"""The contract every planner follows: budget, bounds, never-worse selection, non-finite fallback."""

from __future__ import annotations

import contextlib
import copy
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import torch
from torch import Tensor

from sb3_pomp.planning.problem import PlanningProblem, PlanResult


def rollout_cost(horizon: int) -> int:
    """
    Model evaluations charged for rolling one plan from one observation.

    One model evaluation is one call of ``dynamics`` on one ``(obs, action)`` row; a plan of length ``H``
    needs ``H - 1`` of them (the last step is scored by the critic). A backward pass through a rolled plan
    is charged the same ``H - 1`` again (one per dynamics row it goes back through). Critic, proposal and
    log-prob calls are not charged, except that a horizon-1 plan, which never calls the dynamics, is
    charged one evaluation (its critic call) so that budgets stay meaningful.

    :param horizon: The plan length ``H``.
    :return: ``max(H - 1, 1)``.
    """
    return max(horizon - 1, 1)


def safe_objective(objective: Tensor) -> Tensor:
    """The objective with non-finite entries replaced by ``-inf`` (so that they never get selected)."""
    return torch.where(torch.isfinite(objective), objective, torch.full_like(objective, -math.inf))


def gumbel_noise(n: int, generator: torch.Generator | None, like: Tensor) -> Tensor:
    """
    ``n`` standard Gumbel draws, shared by every row of a batch.

    Sharing the draws across the batch (common random numbers) keeps a batched call identical to
    per-observation calls with the same generator state, while each row still gets an exact sample.

    :param n: Number of draws.
    :param generator: Source of randomness (``None``: torch's global RNG).
    :param like: A tensor giving the device and dtype.
    :return: Shape ``[n]``.
    """
    u = torch.rand(n, generator=generator, device=like.device, dtype=like.dtype)
    tiny = torch.finfo(like.dtype).tiny
    return -torch.log(-torch.log(u.clamp(tiny, 1.0 - 1e-7)))


def select_plan(
    candidates: Tensor,
    objectives: Tensor,
    deterministic: bool,
    scores: Tensor | None = None,
    temperature: float = 1.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """
    Pick one plan per observation among candidates.

    Deterministic: the candidate with the highest finite objective. Stochastic: a draw from
    ``softmax(scores / temperature)`` over the candidates (Gumbel-max), with non-finite candidates excluded.

    :param candidates: Plans, shape ``[B, K, H, m]``.
    :param objectives: Their objectives, shape ``[B, K]``.
    :param deterministic: Argmax if True, a softmax draw otherwise.
    :param scores: The logits of the stochastic draw (default: ``objectives``), shape ``[B, K]``.
    :param temperature: Softmax temperature (> 0).
    :param generator: Source of randomness for the stochastic draw.
    :return: ``(plans [B, H, m], objectives [B], indices [B])``.
    """
    safe = safe_objective(objectives)
    if deterministic:
        index = safe.argmax(dim=1)
    else:
        logits = safe if scores is None else torch.where(torch.isfinite(safe), scores, safe)
        logits = logits / temperature + gumbel_noise(objectives.shape[1], generator, objectives)
        index = logits.argmax(dim=1)
    plan = candidates.gather(1, index[:, None, None, None].expand(-1, 1, *candidates.shape[2:])).squeeze(1)
    objective = objectives.gather(1, index[:, None]).squeeze(1)
    return plan, objective, index


def row_has_nonfinite(values: Tensor, batch: int) -> Tensor:
    """``[B]`` bool: whether any of the ``values`` of an observation is non-finite (rows laid out b-major)."""
    return (~torch.isfinite(values)).reshape(batch, -1).any(dim=1)


@dataclass
class PlanOutcome:
    """
    What a planner's inner loop hands to :meth:`BasePlanner.plan` before the common post-processing.

    :param actions: The selected plans, ``[B, H, m]``.
    :param objective: Their objectives, ``[B]``.
    :param initial_objective: The initial plan's objective, ``[B]``.
    :param fallback_actions: Plans to use for observations that fall back (the proposal's plan), ``[B, H, m]``.
    :param nonfinite: ``[B]`` bool, True where any model/critic output met while planning was non-finite.
    :param model_evals: Model evaluations spent per observation (see :func:`rollout_cost`).
    :param diagnostics: Planner-specific tensors.
    """

    actions: Tensor
    objective: Tensor
    initial_objective: Tensor
    fallback_actions: Tensor
    nonfinite: Tensor
    model_evals: int
    diagnostics: dict[str, Tensor] = field(default_factory=dict)


class BasePlanner(ABC):
    """
    Base class of the planners: the common contract.

    * Every returned action lies in ``[-1, 1]``.
    * ``budget`` (if given) is the number of model evaluations per observation the planner may spend,
      the proposal's initial rollout included (see :func:`rollout_cost`); each planner derives its iteration
      or sample counts from it, and reports what it spent in ``diagnostics["model_evals"]``.
    * Never worse: with ``never_worse=True`` (default) the initial plan is always one of the candidates, so a
      deterministic call returns a plan whose objective is at least the initial plan's.
    * Non-finite fallback: an observation for which any dynamics, reward, critic or proposal output met while
      planning is non-finite gets the proposal's plan (non-finite entries replaced by zeros, so the first
      action is the proposal's first action, or zeros if that is itself non-finite); ``n_fallback`` counts them.
    * Random draws use ``generator`` (or torch's global RNG if ``None``) and are shared by all observations
      of a batch (common random numbers), so a batched call equals per-observation calls.
    * No host synchronisation and no Python loop over observations or samples.

    :param horizon: Plan length ``H`` (>= 1).
    :param budget: Model evaluations per observation (overrides the planner's iteration/sample counts).
    :param never_worse: Keep the initial plan as a candidate.
    """

    #: Whether the planner needs autograd (it then runs under ``torch.enable_grad()``).
    needs_grad: bool = False

    def __init__(self, horizon: int = 4, budget: int | None = None, never_worse: bool = True) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if budget is not None and budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        self.horizon = int(horizon)
        self.budget = budget
        self.never_worse = never_worse

    @abstractmethod
    def cost(self, deterministic: bool = True) -> int:
        """Model evaluations per observation that one call of :meth:`plan` spends."""

    @abstractmethod
    def _plan(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        """The planner's own search; returns the selected plans before the common post-processing."""

    def plan(
        self,
        obs: Tensor,
        problem: PlanningProblem,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
        n_iterations: int | None = None,
    ) -> PlanResult:
        """
        Plan from a batch of observations.

        :param obs: Observations ``x_0``, shape ``[B, n]``.
        :param problem: The planning problem (model, critic, proposal, objective).
        :param deterministic: Evaluation mode (argmax selection) if True, training mode otherwise.
        :param generator: Source of randomness (on ``obs.device``); ``None`` uses torch's global RNG.
        :param n_iterations: This call's iteration count instead of the planner's own ``n_iterations``
            (the planner is not changed); only for planners that iterate (``has_iterations``).
        :return: The plans and diagnostics, all detached.
        """
        if n_iterations is not None:
            return self._with_iterations(n_iterations).plan(obs, problem, deterministic, generator)
        if obs.dim() != 2:
            raise ValueError(f"obs must have shape [B, n], got {tuple(obs.shape)}")
        grad_mode = torch.enable_grad() if self.needs_grad else torch.no_grad()
        with grad_mode:
            outcome = self._plan(obs, problem, deterministic, generator)
        return self._finalize(outcome)

    @property
    def has_iterations(self) -> bool:
        """Whether the planner iterates (has an ``n_iterations`` that :meth:`plan` can override per call)."""
        return hasattr(self, "n_iterations")

    def _with_iterations(self, n_iterations: int) -> BasePlanner:
        """A shallow copy that runs ``n_iterations`` iterations (the planner itself is left as it is)."""
        if not self.has_iterations:
            raise ValueError(
                f"{type(self).__name__} does not iterate, so a per-call n_iterations={n_iterations} has no meaning; "
                "pass n_iterations=None (for POMP's planner: train_iterations=None)."
            )
        if int(n_iterations) < 0:
            raise ValueError(f"n_iterations must be >= 0, got {n_iterations}")
        planner = copy.copy(self)
        planner.n_iterations = int(n_iterations)  # type: ignore[attr-defined]
        return planner

    @staticmethod
    def _finalize(outcome: PlanOutcome) -> PlanResult:
        """Apply the non-finite fallback and the bounds, and package the result."""
        bad = outcome.nonfinite | ~torch.isfinite(outcome.objective) | ~torch.isfinite(outcome.initial_objective)
        fallback = torch.nan_to_num(outcome.fallback_actions.detach(), nan=0.0, posinf=0.0, neginf=0.0)
        actions = torch.where(bad[:, None, None], fallback, outcome.actions.detach())
        actions = torch.nan_to_num(actions, nan=0.0, posinf=0.0, neginf=0.0).clamp(-1.0, 1.0)
        initial = outcome.initial_objective.detach()
        objective = torch.where(bad, initial, outcome.objective.detach())
        improvement = torch.where(bad, torch.zeros_like(objective), objective - initial)
        diagnostics = {
            "improvement": improvement,
            "fallback": bad,
            "model_evals": torch.tensor(outcome.model_evals),  # a CPU scalar: no device transfer
        }
        diagnostics.update({k: v.detach() for k, v in outcome.diagnostics.items()})
        return PlanResult(
            actions=actions,
            objective=objective,
            initial_objective=initial,
            n_fallback=bad.sum(),
            diagnostics=diagnostics,
        )

    @staticmethod
    def _maybe_no_grad(condition: bool) -> contextlib.AbstractContextManager:
        """``torch.no_grad()`` if ``condition`` else a no-op context."""
        return torch.no_grad() if condition else contextlib.nullcontext()

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({params})"
