"""
Batched model-based planners for POMP: D3P and the paper's baselines, on a shared planning problem.

:mod:`sb3_pomp.planning.lq` has random linear-quadratic problems with a known optimum, to test planners.
"""

from __future__ import annotations

from typing import Any

from sb3_pomp.planning.base import BasePlanner, rollout_cost
from sb3_pomp.planning.d3p import (
    D3P_PAPER_SETTINGS,
    D3PPlanner,
    d3p_backward_pass,
    d3p_backward_pass_func,
    d3p_forward_pass,
)
from sb3_pomp.planning.gradient import GradientPlanner
from sb3_pomp.planning.lq import LQProblem, make_lq
from sb3_pomp.planning.problem import PlanningProblem, PlanResult, Trajectory
from sb3_pomp.planning.sampling import CEMPlanner, MPPIPlanner, RandomShootingPlanner

#: Planner classes by name, for ``make_planner`` and the POMP agent's ``planner=`` argument.
PLANNERS: dict[str, type[BasePlanner]] = {
    "d3p": D3PPlanner,
    "cem": CEMPlanner,
    "mppi": MPPIPlanner,
    "gradient": GradientPlanner,
    "random_shooting": RandomShootingPlanner,
}


def make_planner(name: str, **kwargs: Any) -> BasePlanner:
    """
    Build a planner by name.

    :param name: One of ``PLANNERS`` (``"d3p"``, ``"cem"``, ``"mppi"``, ``"gradient"``, ``"random_shooting"``).
    :param kwargs: Passed to the planner's constructor (e.g. ``horizon``, ``n_iterations``, ``budget``).
    :return: The planner.
    """
    key = name.lower()
    if key not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose one of {sorted(PLANNERS)}")
    return PLANNERS[key](**kwargs)


__all__ = [
    "D3P_PAPER_SETTINGS",
    "PLANNERS",
    "BasePlanner",
    "CEMPlanner",
    "D3PPlanner",
    "GradientPlanner",
    "LQProblem",
    "MPPIPlanner",
    "PlanResult",
    "PlanningProblem",
    "RandomShootingPlanner",
    "Trajectory",
    "d3p_backward_pass",
    "d3p_backward_pass_func",
    "d3p_forward_pass",
    "make_lq",
    "make_planner",
    "rollout_cost",
]
