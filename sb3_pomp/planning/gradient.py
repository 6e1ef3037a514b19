"""The "SGD-like" baseline of the paper (Sec. 5.2): gradient ascent on all H actions at once."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from sb3_pomp.planning.base import BasePlanner, PlanOutcome, rollout_cost, row_has_nonfinite, safe_objective
from sb3_pomp.planning.problem import PlanningProblem, Trajectory

OPTIMIZERS = ("adam", "sgd")


class GradientPlanner(BasePlanner):
    """
    Gradient ascent on the whole plan: every iteration takes the gradient of the objective w.r.t. all ``H``
    actions (one backward pass through the rolled plan) and moves them all at once, then clips to ``[-1, 1]``.

    * ``optimizer="adam"``: Adam (per-element, batched; the first steps move each dimension by about ``lr``).
    * ``optimizer="sgd"``: ``a += lr * grad``, each dimension clipped to ``+-step_clip`` if given (the
      authors' SGD planner clips to 0.025; their copy's bug that moves every dimension by +0.025 is not
      reproduced).

    The initial plan is the proposal's. With ``never_worse`` the best iterate (the initial plan included) is
    returned, otherwise the last iterate.

    :param horizon: Plan length ``H``.
    :param n_iterations: Gradient steps.
    :param lr: Step size.
    :param optimizer: ``"adam"`` or ``"sgd"``.
    :param step_clip: Optional per-dimension clip of each step.
    :param betas: Adam's moment decay rates.
    :param eps: Adam's epsilon.
    :param budget: Model evaluations per observation; if given, ``n_iterations`` is derived from it
        (each iteration costs one backward and one forward pass).
    :param never_worse: Return the best iterate, the initial plan included.
    """

    needs_grad = True

    def __init__(
        self,
        horizon: int = 4,
        n_iterations: int = 10,
        lr: float = 0.05,
        optimizer: str = "adam",
        step_clip: float | None = None,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        budget: int | None = None,
        never_worse: bool = True,
    ) -> None:
        super().__init__(horizon=horizon, budget=budget, never_worse=never_worse)
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
        if n_iterations < 0 or lr <= 0.0:
            raise ValueError("need n_iterations >= 0 and lr > 0")
        self.lr = float(lr)
        self.optimizer = optimizer
        self.step_clip = step_clip
        self.betas = betas
        self.eps = float(eps)
        c = rollout_cost(horizon)
        self.n_iterations = int(n_iterations) if budget is None else max((budget // c - 1) // 2, 0)

    def cost(self, deterministic: bool = True) -> int:
        # Initial rollout, then per iteration one backward pass and one forward pass.
        return rollout_cost(self.horizon) * (1 + 2 * self.n_iterations)

    def _step(self, grad: Tensor, state: dict[str, Tensor], t: int) -> Tensor:
        """The ascent step for gradient ``grad`` at iteration ``t`` (1-based); updates ``state`` (Adam)."""
        if self.optimizer == "adam":
            b1, b2 = self.betas
            state["m"] = b1 * state["m"] + (1 - b1) * grad
            state["v"] = b2 * state["v"] + (1 - b2) * grad.square()
            m_hat = state["m"] / (1 - b1**t)
            v_hat = state["v"] / (1 - b2**t)
            step = self.lr * m_hat / (v_hat.sqrt() + self.eps)
        else:
            step = self.lr * grad
        if self.step_clip is not None:
            step = step.clamp(-self.step_clip, self.step_clip)
        return step

    def _plan(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        obs = obs.detach()
        trajectory = problem.proposal_plan(obs, self.horizon, graph="actions")
        initial_actions = trajectory.stacked_actions()
        initial_objective = trajectory.objective.detach()
        nonfinite = ~torch.isfinite(initial_objective)
        actions = initial_actions
        best_actions = initial_actions
        best_objective = safe_objective(initial_objective)
        if not self.never_worse:
            best_objective = torch.full_like(best_objective, -math.inf)
        last_objective = initial_objective
        state = {"m": torch.zeros_like(actions), "v": torch.zeros_like(actions)}
        for i in range(self.n_iterations):
            grad = self._gradient(trajectory)
            actions = (actions + self._step(grad, state, i + 1)).clamp(-1.0, 1.0)
            last = i == self.n_iterations - 1
            with self._maybe_no_grad(last):
                plan = actions
                trajectory = problem.rollout(
                    obs, self.horizon, lambda h, _x, p=plan: p[:, h], "auto" if last else "actions"
                )
            last_objective = trajectory.objective.detach()
            nonfinite = nonfinite | row_has_nonfinite(last_objective, obs.shape[0])
            safe = safe_objective(last_objective)
            better = safe > best_objective
            best_objective = torch.where(better, safe, best_objective)
            best_actions = torch.where(better[:, None, None], actions, best_actions)
        if not self.never_worse:
            best_actions, best_objective = actions, last_objective
        return PlanOutcome(best_actions, best_objective, initial_objective, initial_actions, nonfinite, self.cost())

    @staticmethod
    def _gradient(trajectory: Trajectory) -> Tensor:
        """``dJ / da_h`` for every step, ``[B, H, m]`` (one backward pass)."""
        grads = torch.autograd.grad(trajectory.objective.sum(), trajectory.actions, allow_unused=True)
        return torch.stack([torch.zeros_like(a) if g is None else g for g, a in zip(grads, trajectory.actions)], dim=1)
