"""
Random linear-quadratic (LQ) planning problems with a known optimum, to test and compare planners.

Dynamics ``x' = A x + B a``, a concave quadratic reward ``r(x, a)`` and a concave quadratic terminal value
``V(x, a)``: the planning objective of :class:`~sb3_pomp.planning.PlanningProblem` is then a concave quadratic
in the stacked action vector, whose maximiser is found in closed form (one linear solve,
:meth:`LQProblem.optimum`). :func:`make_lq` scales a random problem so that its optimal plans lie inside the
action box ``[-1, 1]``, and gives it a linear proposal policy near the optimal first-step policy (plus noise).

:func:`gap_closed` scores a planner on such a problem: ``(J(plan) - J(proposal plan)) / (J* - J(proposal plan))``
per observation (1 = optimum, 0 = no better than the proposal, < 0 = worse).

.. code-block:: python

    from sb3_pomp.planning import D3PPlanner
    from sb3_pomp.planning.lq import gap_closed, make_lq

    lq = make_lq(seed=0)
    gaps, n_fallback = gap_closed(lq, D3PPlanner(horizon=lq.horizon))

``benchmarks/planner_lq.py`` measures every planner this way (``docs/planning.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from sb3_pomp.planning.base import BasePlanner
from sb3_pomp.planning.problem import PlanningProblem

__all__ = ["LQ_SETTINGS", "LQProblem", "PlanningCase", "gap_closed", "make_lq"]


@dataclass
class LQProblem:
    """
    A random LQ planning problem (float64) with its closed-form optimum.

    :param a_mat: ``A``, ``[n, n]``.
    :param b_mat: ``B``, ``[n, m]``.
    :param w_reward: Reward Hessian (negated) over ``z = [x, a]``, ``[n + m, n + m]``, positive definite.
    :param c_reward: Reward linear term, ``[n + m]``.
    :param w_value: Terminal value Hessian (negated), ``[n + m, n + m]``.
    :param c_value: Terminal value linear term, ``[n + m]``.
    :param policy_gain: Proposal ``a = clamp(policy_gain x + policy_bias)``, ``[m, n]``.
    :param policy_bias: ``[m]``.
    :param obs: Observations to plan from, ``[B, n]``.
    :param horizon: ``H``.
    :param gamma: Discount.
    """

    a_mat: Tensor
    b_mat: Tensor
    w_reward: Tensor
    c_reward: Tensor
    w_value: Tensor
    c_value: Tensor
    policy_gain: Tensor
    policy_bias: Tensor
    obs: Tensor
    horizon: int
    gamma: float

    @staticmethod
    def quadratic(z: Tensor, w: Tensor, c: Tensor) -> Tensor:
        """
        :param z: Points, ``[..., d]``.
        :param w: Hessian (negated), ``[d, d]``.
        :param c: Linear term, ``[d]``.
        :return: ``-1/2 z^T W z + c^T z`` per row, ``[...]``.
        """
        return -0.5 * ((z @ w) * z).sum(-1) + z @ c

    def dynamics(self, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """
        :param x: States, ``[B, n]``.
        :param a: Actions, ``[B, m]``.
        :return: ``(A x + B a, r(x, a))``.
        """
        z = torch.cat([x, a], dim=-1)
        return x @ self.a_mat.T + a @ self.b_mat.T, self.quadratic(z, self.w_reward, self.c_reward)

    def terminal_value(self, x: Tensor, a: Tensor) -> Tensor:
        """
        :param x: States, ``[B, n]``.
        :param a: Actions, ``[B, m]``.
        :return: The concave quadratic terminal value, ``[B]``.
        """
        return self.quadratic(torch.cat([x, a], dim=-1), self.w_value, self.c_value)

    def proposal(self, x: Tensor) -> Tensor:
        """
        :param x: States, ``[B, n]``.
        :return: The linear proposal policy's actions, clamped to ``[-1, 1]``, ``[B, m]``.
        """
        return (x @ self.policy_gain.T + self.policy_bias).clamp(-1.0, 1.0)

    def problem(self) -> PlanningProblem:
        """
        :return: The planning problem (dynamics, terminal value, proposal and discount of this LQ problem).
        """
        return PlanningProblem(self.dynamics, self.terminal_value, self.proposal, gamma=self.gamma)

    @property
    def n_actions(self) -> int:
        """``m``, the action size."""
        return self.b_mat.shape[1]

    def state_maps(self) -> tuple[list[Tensor], list[Tensor]]:
        """
        The affine maps ``z_h = S_h u + T_h x_0`` from the stacked actions ``u`` (``[H m]``) and the start state
        to ``z_h = [x_h, a_h]``.

        :return: The lists of ``S_h`` (``[n + m, H m]``) and ``T_h`` (``[n + m, n]``), ``h = 0 .. H - 1``.
        """
        n, m, horizon = self.a_mat.shape[0], self.n_actions, self.horizon
        dtype = self.a_mat.dtype
        s_x = torch.zeros(n, horizon * m, dtype=dtype)
        t_x = torch.eye(n, dtype=dtype)
        s_list, t_list = [], []
        for h in range(horizon):
            s_a = torch.zeros(m, horizon * m, dtype=dtype)
            s_a[:, h * m : (h + 1) * m] = torch.eye(m, dtype=dtype)
            s_list.append(torch.cat([s_x, s_a], dim=0))
            t_list.append(torch.cat([t_x, torch.zeros(m, n, dtype=dtype)], dim=0))
            s_x = self.a_mat @ s_x + self.b_mat @ s_a
            t_x = self.a_mat @ t_x
        return s_list, t_list

    def optimum(self) -> tuple[Tensor, Tensor]:
        """
        The unconstrained maximiser of the objective over the stacked actions, for every observation.

        ``J(u) = sum_h gamma^h (-1/2 z_h^T W_h z_h + c_h^T z_h)`` with ``z_h = S_h u + T_h x_0`` is
        ``-1/2 u^T M u + v^T u + const`` with ``M = sum_h gamma^h S_h^T W_h S_h`` and
        ``v = sum_h gamma^h S_h^T (c_h - W_h T_h x_0)``; the maximiser solves ``M u = v``.

        :return: ``(plans [B, H, m], objectives [B])``.
        """
        s_list, t_list = self.state_maps()
        hess = torch.zeros(s_list[0].shape[1], s_list[0].shape[1], dtype=self.a_mat.dtype)
        lin = torch.zeros(self.obs.shape[0], s_list[0].shape[1], dtype=self.a_mat.dtype)
        for h, (s_h, t_h) in enumerate(zip(s_list, t_list)):
            last = h == self.horizon - 1
            w_h, c_h = (self.w_value, self.c_value) if last else (self.w_reward, self.c_reward)
            disc = self.gamma**h
            hess = hess + disc * s_h.T @ w_h @ s_h
            lin = lin + disc * (c_h[None] - self.obs @ (w_h @ t_h).T) @ s_h
        u_star = torch.linalg.solve(hess, lin.T).T
        plans = u_star.reshape(-1, self.horizon, self.n_actions)
        return plans, self.problem().evaluate(self.obs, plans)

    def reference(self) -> Tensor:
        """
        :return: The optimal objective per observation, ``[B]``.
        """
        return self.optimum()[1]


def _random_psd(dim: int, scale: float, generator: torch.Generator) -> Tensor:
    """
    :param dim: Size of the matrix.
    :param scale: Overall scale.
    :param generator: Source of randomness.
    :return: A random positive definite ``[dim, dim]`` float64 matrix (eigenvalues at least ``0.2 * scale``).
    """
    root = torch.randn(dim, dim, generator=generator, dtype=torch.float64) / math.sqrt(dim)
    return scale * (root @ root.T + 0.2 * torch.eye(dim, dtype=torch.float64))


def make_lq(
    seed: int,
    n_obs: int = 4,
    n_states: int = 4,
    n_actions: int = 2,
    horizon: int = 4,
    gamma: float = 0.99,
    coupling: float = 0.5,
    action_gain: float = 1.0,
    proposal_noise: float = 0.1,
    optimum_scale: float = 0.6,
) -> LQProblem:
    """
    A random LQ problem whose optimal plans lie inside ``[-optimum_scale, optimum_scale]``.

    :param seed: Random seed.
    :param n_obs: Observations per problem.
    :param n_states: ``n``.
    :param n_actions: ``m``.
    :param horizon: ``H``.
    :param gamma: Discount.
    :param coupling: Scale of the random part of ``A`` (``A = 0.9 I + coupling * G / sqrt(n)``): how much a state
        change propagates and mixes.
    :param action_gain: Scale of ``B``: how much an action moves the state (bigger = more coupling between steps).
    :param proposal_noise: Scale of the perturbation of the proposal policy away from the optimal first-step
        linear policy (in action units per unit of state / per dimension).
    :param optimum_scale: The largest ``|u*|`` entry over the observations after rescaling.
    :return: The problem (float64).
    """
    gen = torch.Generator().manual_seed(seed)
    n, m = n_states, n_actions

    def randn(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64)

    a_mat = 0.9 * torch.eye(n, dtype=torch.float64) + coupling * randn(n, n) / math.sqrt(n)
    b_mat = action_gain * randn(n, m) / math.sqrt(m)
    w_reward = _random_psd(n + m, 1.0, gen)
    w_value = _random_psd(n + m, 3.0, gen)
    c_reward, c_value = randn(n + m), randn(n + m)
    obs = randn(n_obs, n)
    lq = LQProblem(
        a_mat, b_mat, w_reward, c_reward, w_value, c_value, torch.zeros(m, n), torch.zeros(m), obs, horizon, gamma
    )
    plans, _ = lq.optimum()
    # The optimum is linear in (c_reward, c_value, obs): scale them together to put it inside the box.
    scale = optimum_scale / plans.abs().max()
    lq.c_reward, lq.c_value, lq.obs = c_reward * scale, c_value * scale, obs * scale
    plans, _ = lq.optimum()
    # The optimal first action is affine in x_0: fit it exactly from n + 1 points, then perturb.
    probe = torch.cat([torch.zeros(1, n, dtype=torch.float64), torch.eye(n, dtype=torch.float64)], dim=0)
    probe_lq = LQProblem(
        a_mat, b_mat, w_reward, lq.c_reward, w_value, lq.c_value, lq.policy_gain, lq.policy_bias, probe, horizon, gamma
    )
    first = probe_lq.optimum()[0][:, 0]
    bias = first[0]
    gain = (first[1:] - bias).T
    obs_scale = lq.obs.abs().mean()
    lq.policy_gain = gain + proposal_noise * randn(m, n) / (obs_scale * math.sqrt(n))
    lq.policy_bias = bias + proposal_noise * randn(m)
    return lq


#: Named :func:`make_lq` keyword sets: ``"standard"`` (the defaults) and ``"coupled"`` (a random part of ``A``
#: and a ``B`` twice as large, so that actions interact more across steps).
LQ_SETTINGS: dict[str, dict[str, float]] = {
    "standard": {},
    "coupled": {"coupling": 1.0, "action_gain": 2.0},
}


class PlanningCase(Protocol):
    """What :func:`gap_closed` needs: a planning problem, observations and a reference objective per observation
    (the optimum of an :class:`LQProblem`, or the best known objective of a problem without a known optimum)."""

    obs: Tensor

    def problem(self) -> PlanningProblem: ...

    def reference(self) -> Tensor: ...


def gap_closed(case: PlanningCase, planner: BasePlanner, generator_seed: int = 0) -> tuple[Tensor, Tensor]:
    """
    Fraction of the gap between the proposal's plan and the reference objective that a planner closes, per
    observation: ``(J(plan) - J(proposal plan)) / (J_ref - J(proposal plan))``. The chosen plans are re-scored
    with :meth:`~sb3_pomp.planning.PlanningProblem.evaluate`, in deterministic mode.

    :param case: The problem with its optimal or reference objective (e.g. an :class:`LQProblem`).
    :param planner: The planner.
    :param generator_seed: Seed of the planner's generator.
    :return: ``(gap closed [B], result.n_fallback)``: 1 = the reference, 0 = no better than the proposal.
    """
    problem = case.problem()
    gen = torch.Generator().manual_seed(generator_seed)
    result = planner.plan(case.obs, problem, deterministic=True, generator=gen)
    with torch.no_grad():
        j_plan = problem.evaluate(case.obs, result.actions)
    j_init = result.initial_objective
    return (j_plan - j_init) / (case.reference() - j_init), result.n_fallback
