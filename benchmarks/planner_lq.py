"""
Planner quality on random linear-quadratic (LQ) problems with known optima.

Dynamics ``x' = A x + B a``, a concave quadratic reward and a concave quadratic terminal value: the planning
objective is a concave quadratic in the stacked action vector, whose maximiser is found in closed form (one
linear solve) and scaled to lie inside ``[-1, 1]``. The proposal is a linear policy near the optimal first-step
policy (plus noise). A third setting uses a random tanh-MLP model, with the best of long gradient-ascent runs
as the reference instead of a known optimum. For each planner the "gap closed" is
``(J(plan) - J(proposal plan)) / (J* - J(proposal plan))`` (1 = optimum, 0 = no better than the proposal,
< 0 = worse). Medians over random problems and observations.

Run ``python benchmarks/planner_lq.py`` (about 2.5 minutes on one core); it writes
``benchmarks/results/planner_lq.csv`` and ``.png`` and prints a table.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from sb3_pomp.planning import (
    D3P_PAPER_SETTINGS,
    CEMPlanner,
    D3PPlanner,
    GradientPlanner,
    MPPIPlanner,
    PlanningProblem,
    RandomShootingPlanner,
)
from sb3_pomp.planning.base import BasePlanner

RESULTS = Path(__file__).resolve().parent / "results"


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
        """``-1/2 z^T W z + c^T z`` per row."""
        return -0.5 * ((z @ w) * z).sum(-1) + z @ c

    def dynamics(self, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """``(A x + B a, r(x, a))``."""
        z = torch.cat([x, a], dim=-1)
        return x @ self.a_mat.T + a @ self.b_mat.T, self.quadratic(z, self.w_reward, self.c_reward)

    def terminal_value(self, x: Tensor, a: Tensor) -> Tensor:
        """The concave quadratic terminal value."""
        return self.quadratic(torch.cat([x, a], dim=-1), self.w_value, self.c_value)

    def proposal(self, x: Tensor) -> Tensor:
        """The linear proposal policy."""
        return (x @ self.policy_gain.T + self.policy_bias).clamp(-1.0, 1.0)

    def problem(self) -> PlanningProblem:
        """The planning problem."""
        return PlanningProblem(self.dynamics, self.terminal_value, self.proposal, gamma=self.gamma)

    @property
    def n_actions(self) -> int:
        return self.b_mat.shape[1]

    def state_maps(self) -> tuple[list[Tensor], list[Tensor]]:
        """``z_h = S_h u + T_h x_0`` for the stacked actions ``u`` (``[H m]``): the lists of ``S_h``, ``T_h``."""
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
        """The optimal objective per observation."""
        return self.optimum()[1]


def _random_psd(dim: int, scale: float, generator: torch.Generator) -> Tensor:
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


@dataclass
class NonlinearCase:
    """
    A nonlinear problem: a random tanh-MLP model (residual dynamics), reward ``-||x' - target||^2 - 0.1 ||a||^2``,
    terminal value ``-3 ||x - target||^2``. Its optimum is unknown; the reference is the best of long gradient
    ascent runs (1500 Adam steps at three learning rates) from the proposal's plan, so gaps can exceed 1.
    """

    planning_problem: PlanningProblem
    obs: Tensor
    j_ref: Tensor
    horizon: int = 4

    def problem(self) -> PlanningProblem:
        return self.planning_problem

    def reference(self) -> Tensor:
        return self.j_ref


def make_nonlinear(seed: int, n_obs: int = 8, n_states: int = 6, n_actions: int = 3, horizon: int = 4) -> NonlinearCase:
    """A random nonlinear case with its long-gradient-ascent reference objective (float64)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(n_states + n_actions, 32), torch.nn.Tanh(), torch.nn.Linear(32, n_states)
    ).double()
    policy = torch.nn.Linear(n_states, n_actions).double()
    with torch.no_grad():
        policy.weight.mul_(0.3)
        policy.bias.mul_(0.3)
    target = 0.5 * torch.randn(n_states, generator=gen, dtype=torch.float64)

    def dynamics(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        next_x = x + 0.5 * net(torch.cat([x, a], dim=-1))
        return next_x, -(next_x - target).square().sum(-1) - 0.1 * a.square().sum(-1)

    def terminal_value(x: Tensor, a: Tensor) -> Tensor:
        return -3.0 * (x - target).square().sum(-1)

    def proposal(x: Tensor) -> Tensor:
        return torch.tanh(policy(x))

    problem = PlanningProblem(dynamics, terminal_value, proposal, gamma=0.99)
    obs = 0.5 * torch.randn(n_obs, n_states, generator=gen, dtype=torch.float64)
    j_ref = torch.stack(
        [
            GradientPlanner(horizon=horizon, n_iterations=1500, lr=lr).plan(obs, problem).objective
            for lr in (0.01, 0.03, 0.1)
        ]
    ).amax(dim=0)
    return NonlinearCase(problem, obs, j_ref, horizon)


def gap_closed(case: LQProblem | NonlinearCase, planner: BasePlanner, generator_seed: int = 0) -> tuple[Tensor, Tensor]:
    """
    ``(gap closed [B], result.n_fallback)`` of one planner on one problem (plans re-scored with ``evaluate``).

    :param case: The problem (with its optimal or reference objective).
    :param planner: The planner.
    :param generator_seed: Seed of the planner's generator.
    :return: The gap closed per observation and the fallback count.
    """
    problem = case.problem()
    gen = torch.Generator().manual_seed(generator_seed)
    result = planner.plan(case.obs, problem, deterministic=True, generator=gen)
    with torch.no_grad():
        j_plan = problem.evaluate(case.obs, result.actions)
    j_init = result.initial_objective
    return (j_plan - j_init) / (case.reference() - j_init), result.n_fallback


D3P_VARIANTS: dict[str, dict] = {
    "d3p backprop no-fb (paper settings)": {"value_gradient": "backprop", "feedback": False},
    "d3p backprop fb": {"value_gradient": "backprop", "feedback": True},
    "d3p paper fb": {"value_gradient": "paper", "feedback": True},
    "d3p paper no-fb": {"value_gradient": "paper", "feedback": False},
    "d3p paper fb no-never-worse": {"value_gradient": "paper", "feedback": True, "never_worse": False},
    "d3p backprop no-fb S=8": {"n_step_sizes": 8},
    "d3p backprop no-fb line S=8": {"n_step_sizes": 8, "search": "line"},
    "d3p backprop no-fb clip=0.1": {"step_clip": 0.1},
}
#: Baselines get the budget of D3P at the paper's settings and the same iteration count (equal model evaluations).
BASELINES: dict[str, type[BasePlanner]] = {
    "gradient (adam)": GradientPlanner,
    "cem": CEMPlanner,
    "mppi": MPPIPlanner,
    "random_shooting": RandomShootingPlanner,
}


def run(n_problems: int, iterations: list[int], settings: dict[str, dict]) -> list[dict]:
    """Median gap closed for every setting x planner x iteration count."""
    rows = []
    for setting, lq_kwargs in settings.items():
        if setting == "nonlinear":
            problems: list = [make_nonlinear(seed) for seed in range(max(n_problems // 2, 1))]
        else:
            problems = [make_lq(seed, **lq_kwargs) for seed in range(n_problems)]
        horizon = problems[0].horizon
        for n_iter in iterations:
            # The study is at the paper's D3P settings (64 step sizes, 0.025 clip), N_d = n_iter.
            paper = {**D3P_PAPER_SETTINGS, "n_iterations": n_iter}
            reference = D3PPlanner(horizon=horizon, **paper)
            budget = reference.cost()
            planners: dict[str, BasePlanner] = {
                name: D3PPlanner(horizon=horizon, **{**paper, **kw}) for name, kw in D3P_VARIANTS.items()
            }
            # sb3_pomp's default scheme: 4 step sizes, the paper's trust region spread over N_d (the default is N_d=3).
            planners["d3p S=4 clip=0.25/N"] = D3PPlanner(
                horizon=horizon, n_iterations=n_iter, step_clip=0.25 / max(n_iter, 1)
            )
            for name, cls in BASELINES.items():
                planners[name] = cls(horizon=horizon, budget=budget)
            # Equal iterations instead of equal budget: far fewer model evaluations.
            planners["gradient (adam) same N"] = GradientPlanner(horizon=horizon, n_iterations=n_iter)
            for name, planner in planners.items():
                start = time.perf_counter()
                gaps = torch.cat([gap_closed(lq, planner, seed)[0] for seed, lq in enumerate(problems)])
                rows.append(
                    {
                        "setting": setting,
                        "planner": name,
                        "n_iterations": n_iter,
                        "budget": planner.cost(),
                        "median_gap_closed": float(gaps.median()),
                        "q10_gap_closed": float(gaps.quantile(0.1)),
                        "frac_worse_than_proposal": float((gaps < -1e-9).double().mean()),
                        "seconds": time.perf_counter() - start,
                    }
                )
    return rows


def write_outputs(rows: list[dict], iterations: list[int]) -> None:
    """CSV, PNG and a printed table."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    with open(RESULTS / "planner_lq.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    settings = list(dict.fromkeys(r["setting"] for r in rows))
    names = list(dict.fromkeys(r["planner"] for r in rows))
    header = f"{'setting':10s} {'planner':32s} " + " ".join(f"N={n:<5d}" for n in iterations)
    print(header)
    for setting in settings:
        for name in names:
            cells = [r for r in rows if r["setting"] == setting and r["planner"] == name]
            print(f"{setting:10s} {name:32s} " + " ".join(f"{r['median_gap_closed']:7.3f}" for r in cells))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(settings), figsize=(6 * len(settings), 5.5), squeeze=False)
    colors = plt.get_cmap("tab20").colors
    for ax, setting in zip(axes[0], settings):
        for k, name in enumerate(names):
            cells = [r for r in rows if r["setting"] == setting and r["planner"] == name]
            style = "-" if name.startswith("d3p") else "--"
            ax.plot(
                iterations,
                [r["median_gap_closed"] for r in cells],
                style,
                marker="o",
                ms=3,
                color=colors[k],
                label=name,
            )
        ax.set_title(f"{setting}: median gap closed")
        ax.set_xlabel("D3P iterations N_d (baselines: same model-evaluation budget)")
        ax.set_ylabel("gap closed (1 = optimum / reference)")
        ax.set_ylim(-0.1, 1.05)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.axhline(0.9, color="gray", lw=0.5, ls=":")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(RESULTS / "planner_lq.png", dpi=110)


SETTINGS: dict[str, dict] = {
    "standard": {},
    "coupled": {"coupling": 1.0, "action_gain": 2.0},
    "nonlinear": {},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problems", type=int, default=20)
    parser.add_argument("--iterations", type=int, nargs="+", default=[0, 1, 2, 3, 5, 10, 20])
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = run(args.problems, args.iterations, SETTINGS)
    write_outputs(rows, args.iterations)


if __name__ == "__main__":
    main()
