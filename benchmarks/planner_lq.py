"""
Planner quality on random linear-quadratic (LQ) problems with known optima.

The LQ problems are those of ``sb3_pomp.planning.lq``: dynamics ``x' = A x + B a``, a concave quadratic reward
and a concave quadratic terminal value, so the planning objective is a concave quadratic in the stacked action
vector, whose maximiser is found in closed form (one linear solve) and scaled to lie inside ``[-1, 1]``. The
proposal is a linear policy near the optimal first-step policy (plus noise). A third setting uses a random
tanh-MLP model, with the best of long gradient-ascent runs as the reference instead of a known optimum. For each
planner the "gap closed" (``sb3_pomp.planning.lq.gap_closed``) is
``(J(plan) - J(proposal plan)) / (J* - J(proposal plan))`` (1 = optimum, 0 = no better than the proposal,
< 0 = worse). Medians over random problems and observations.

Run ``python benchmarks/planner_lq.py`` (about 2.5 minutes on one core); it writes
``benchmarks/results/planner_lq.csv`` and ``.png`` and prints a table.
"""

from __future__ import annotations

import argparse
import csv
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
from sb3_pomp.planning.lq import LQ_SETTINGS, gap_closed, make_lq

RESULTS = Path(__file__).resolve().parent / "results"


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


SETTINGS: dict[str, dict] = {**LQ_SETTINGS, "nonlinear": {}}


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
