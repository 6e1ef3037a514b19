"""Tests of the planning module: the objective, D3P's backward/forward passes, LQ optima, and the contract."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from settings import CountingModel
from torch import Tensor, nn

from sb3_pomp.planning import (
    D3P_PAPER_SETTINGS,
    PLANNERS,
    CEMPlanner,
    D3PPlanner,
    GradientPlanner,
    MPPIPlanner,
    PlanningProblem,
    PlanResult,
    RandomShootingPlanner,
    d3p_backward_pass,
    d3p_forward_pass,
    make_planner,
)
from sb3_pomp.planning.base import BasePlanner
from sb3_pomp.planning.d3p import StepSchedule
from sb3_pomp.planning.lq import LQ_SETTINGS, gap_closed, make_lq

torch.set_num_threads(1)


# --------------------------------------------------------------------------------------------- test problems
class MLPModel(nn.Module):
    """A small random tanh MLP model: residual dynamics and a reward head."""

    def __init__(self, n: int, m: int, hidden: int = 16, bad_threshold: float | None = None) -> None:
        super().__init__()
        self.n = n
        self.net = nn.Sequential(nn.Linear(n + m, hidden), nn.Tanh(), nn.Linear(hidden, n + 1))
        self.bad_threshold = bad_threshold

    def forward(self, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(torch.cat([x, a], dim=-1))
        next_x, reward = x + 0.3 * out[:, : self.n], out[:, self.n]
        if self.bad_threshold is not None:
            bad = x[:, :1] > self.bad_threshold
            next_x = torch.where(bad, torch.full_like(next_x, math.nan), next_x)
        return next_x, reward


class MLPValue(nn.Module):
    """A small random critic ``Q(x, a)``."""

    def __init__(self, n: int, m: int, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n + m, hidden), nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, x: Tensor, a: Tensor) -> Tensor:
        return self.net(torch.cat([x, a], dim=-1)).squeeze(-1)


def mlp_problem(
    seed: int = 0,
    n: int = 4,
    m: int = 2,
    dtype: torch.dtype = torch.float64,
    bad_dynamics: float | None = None,
    bad_value: float | None = None,
    bad_proposal: float | None = None,
    policy_scale: float = 1.0,
    **kwargs,
) -> tuple[PlanningProblem, list[nn.Module]]:
    """A random nonlinear problem; the ``bad_*`` thresholds make outputs NaN for rows with ``x[:, 0]`` above."""
    torch.manual_seed(seed)
    model = MLPModel(n, m, bad_threshold=bad_dynamics).to(dtype)
    value = MLPValue(n, m).to(dtype)
    policy = nn.Linear(n, m).to(dtype)

    def terminal_value(x: Tensor, a: Tensor) -> Tensor:
        q = value(x, a)
        if bad_value is not None:
            q = torch.where(x[:, 0] > bad_value, torch.full_like(q, math.nan), q)
        return q

    def proposal(x: Tensor) -> Tensor:
        act = torch.tanh(policy_scale * policy(x))
        if bad_proposal is not None:
            act = torch.where(x[:, :1] > bad_proposal, torch.full_like(act, math.nan), act)
        return act

    problem = PlanningProblem(model, terminal_value, proposal, gamma=0.95, **kwargs)
    return problem, [model, value, policy]


def random_obs(batch: int, n: int = 4, seed: int = 1, dtype: torch.dtype = torch.float64) -> Tensor:
    return torch.randn(batch, n, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def proposal_plan(problem: PlanningProblem, obs: Tensor, horizon: int) -> Tensor:
    with torch.no_grad():
        return problem.proposal_plan(obs, horizon).stacked_actions()


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


H = 3
FACTORIES: dict[str, Callable[..., BasePlanner]] = {
    "d3p": lambda **kw: D3PPlanner(horizon=H, n_iterations=3, n_step_sizes=8, **kw),
    "d3p_feedback_paper": lambda **kw: D3PPlanner(
        horizon=H, n_iterations=3, n_step_sizes=8, feedback=True, value_gradient="paper", **kw
    ),
    "d3p_line": lambda **kw: D3PPlanner(horizon=H, n_iterations=3, n_step_sizes=8, search="line", **kw),
    "d3p_func": lambda **kw: D3PPlanner(horizon=H, n_iterations=3, n_step_sizes=8, backward="func", **kw),
    "d3p_random_init": lambda **kw: D3PPlanner(horizon=H, n_iterations=3, n_step_sizes=8, init="random", **kw),
    "gradient": lambda **kw: GradientPlanner(horizon=H, n_iterations=5, **kw),
    "gradient_sgd": lambda **kw: GradientPlanner(
        horizon=H, n_iterations=5, optimizer="sgd", lr=0.1, step_clip=0.05, **kw
    ),
    "cem": lambda **kw: CEMPlanner(horizon=H, n_iterations=3, n_samples=16, n_elites=4, **kw),
    "mppi": lambda **kw: MPPIPlanner(horizon=H, n_iterations=3, n_samples=16, n_elites=4, **kw),
    "random_shooting": lambda **kw: RandomShootingPlanner(horizon=H, n_samples=32, **kw),
}
POLICY_INIT = [name for name in FACTORIES if name != "d3p_random_init"]


# ------------------------------------------------------------------------------------------------ objective
def test_objective_masks_after_termination_and_adds_bonuses() -> None:
    """The objective by hand: termination masks, entropy bonus at each step, conservative term at step 0."""

    def dynamics(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        return x + a, 1.0 + x[:, 0]

    def termination(x: Tensor, a: Tensor, nx: Tensor) -> Tensor:
        return nx[:, 0] > 1.5

    def log_prob(x: Tensor, a: Tensor) -> Tensor:
        return -a[:, 0].square()

    problem = PlanningProblem(
        dynamics,
        lambda x, a: 10.0 * x[:, 0],
        lambda x: torch.zeros_like(x),
        gamma=0.5,
        termination=termination,
        log_prob=log_prob,
        conservative_coef=0.3,
        entropy_coef=0.1,
    )
    obs = torch.tensor([[0.0], [0.0]])
    actions = torch.tensor([[[1.0], [1.0], [0.5]], [[0.5], [0.5], [0.5]]])
    got = problem.evaluate(obs, actions)
    # Row 0: x = 0, 1, 2 -> terminates on the 2nd transition (x_2 = 2 > 1.5): rewards 1, 2 count, value masked.
    row0 = (1.0 + 0.1) + 0.5 * (2.0 + 0.1) + 0.3 * -1.0
    # Row 1: x = 0, .5, 1: never terminates; value 10 * 1 = 10 at step 2.
    row1 = (1.0 + 0.1 * 0.25) + 0.5 * (1.5 + 0.1 * 0.25) + 0.25 * (10.0 + 0.1 * 0.25) + 0.3 * -0.25
    torch.testing.assert_close(got, torch.tensor([row0, row1]))


def test_problem_needs_log_prob_for_bonuses() -> None:
    with pytest.raises(ValueError):
        PlanningProblem(lambda x, a: (x, x[:, 0]), lambda x, a: x[:, 0], lambda x: x, conservative_coef=0.1)


def test_make_planner_names() -> None:
    assert set(PLANNERS) == {"d3p", "cem", "mppi", "gradient", "random_shooting"}
    for name, cls in PLANNERS.items():
        planner = make_planner(name, horizon=2)
        assert isinstance(planner, cls) and planner.horizon == 2
    with pytest.raises(ValueError):
        make_planner("mcts")


# ------------------------------------------------------------------------------------------ D3P components
def _backward_setup(value_gradient: str) -> tuple[PlanningProblem, Tensor, object]:
    problem, _ = mlp_problem(
        seed=3,
        termination=lambda x, a, nx: nx[:, 1] > 0.8,
        log_prob=lambda x, a: -(a - 0.1 * x[:, :2]).square().sum(-1),
        entropy_coef=0.2,
        conservative_coef=0.1,
    )
    obs = random_obs(16, seed=4)
    trajectory = problem.proposal_plan(obs, 4, graph="per_step")
    return problem, obs, trajectory


def test_backprop_value_gradient_equals_autograd() -> None:
    """With ``value_gradient="backprop"``, ``gamma^h Q_a(h)`` is autograd's ``dJ/da_h`` (masks and bonuses on)."""
    problem, obs, trajectory = _backward_setup("backprop")
    assert (trajectory.alive[-1] == 0).any() and (trajectory.alive[-1] == 1).any()  # terminations happen
    backward = d3p_backward_pass(trajectory, problem.gamma, "backprop")
    plan = trajectory.stacked_actions().requires_grad_(True)
    (grad,) = torch.autograd.grad(problem.evaluate(obs, plan).sum(), plan)
    for h in range(4):
        torch.testing.assert_close(problem.gamma**h * backward.q_a[h], grad[:, h])


def test_paper_value_gradient_is_nearly_zero() -> None:
    """
    Eq. 9: ``V_x = Q_x - Q_a K = rho Q_x`` with ``rho = lambda / (||Q_a||^2 + lambda)``, tiny unless ``Q_a`` is
    tiny: before the last step ``Q_a`` is almost the step's own ``r_a``, the future's share shrunk by ``rho``.
    """
    problem, obs, trajectory = _backward_setup("paper")
    own = [
        torch.autograd.grad(trajectory.terms[h], trajectory.actions[h], trajectory.alive[h], retain_graph=True)[0]
        for h in range(3)
    ]
    paper = d3p_backward_pass(trajectory, problem.gamma, "paper")
    full = d3p_backward_pass(problem.proposal_plan(obs, 4, graph="per_step"), problem.gamma, "backprop")
    future_paper = [(paper.q_a[h] - own[h]).norm(dim=-1) for h in range(3)]
    future_full = [(full.q_a[h] - own[h]).norm(dim=-1) for h in range(3)]
    # Step H-2 gets V_x from the last step, whose Q_x is the same in both variants: exactly rho times smaller.
    norm = paper.q_a[3].norm(dim=-1)
    lam = 1e-3 * norm.clamp(1.0, 1000.0)
    torch.testing.assert_close(future_paper[2], lam / (norm.square() + lam) * future_full[2])
    for h in range(3):
        assert future_full[h].max() > 1e-2  # the chain rule does see the future
        big = paper.q_a[h + 1].norm(dim=-1) > 0.1  # rho < 0.1 there
        assert (future_paper[h][big] <= 0.1 * future_full[h][big] + 1e-12).all()
        assert (future_paper[h] <= future_full[h] + 1e-12).all()


def _linear_problem(n: int = 3, m: int = 2, seed: int = 0) -> tuple[PlanningProblem, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    a_mat = torch.eye(n, dtype=torch.float64) + 0.3 * torch.randn(n, n, generator=gen, dtype=torch.float64)
    b_mat = torch.randn(n, m, generator=gen, dtype=torch.float64)
    c_x, c_a = torch.randn(n, generator=gen, dtype=torch.float64), torch.randn(m, generator=gen, dtype=torch.float64)

    def dynamics(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        return x @ a_mat.T + a @ b_mat.T, x @ c_x + a @ c_a

    problem = PlanningProblem(dynamics, lambda x, a: x @ c_x - a @ c_a, lambda x: 0.1 * x[:, :m], gamma=0.9)
    return problem, torch.randn(5, n, generator=gen, dtype=torch.float64)


def test_forward_pass_hits_the_linearised_target_with_feedback() -> None:
    """Eq. 3 / 15 on a linear problem: ``Q_a . delta_a_h + Q_x . delta_x_h = Delta`` at every step."""
    problem, obs = _linear_problem()
    with torch.enable_grad():
        ref = problem.proposal_plan(obs, 4, graph="per_step")
        backward = d3p_backward_pass(ref, problem.gamma, "backprop", reg=0.0)
        delta = torch.full((obs.shape[0],), 0.05, dtype=obs.dtype)
        schedule = StepSchedule(delta, 0, 4, 1.0, "step", 0.0)
        new = d3p_forward_pass(problem, obs, ref, backward, schedule, step_clip=10.0, feedback=True)
    for h in range(4):
        d_a = new.actions[h].detach() - ref.actions[h].detach()
        d_x = new.states[h].detach() - ref.states[h].detach()
        achieved = (backward.q_a[h] * d_a).sum(-1) + (backward.q_x[h] * d_x).sum(-1)
        torch.testing.assert_close(achieved, delta)
    assert all((a.abs() < 1).all() for a in new.actions)  # no bound was hit


def test_forward_pass_without_feedback_and_clipping() -> None:
    """Without feedback the update is ``clip(Delta u_h)`` whatever the state change; each part is clipped."""
    problem, obs = _linear_problem(seed=1)
    with torch.enable_grad():
        ref = problem.proposal_plan(obs, 3, graph="per_step")
        backward = d3p_backward_pass(ref, problem.gamma, "backprop")
        schedule = StepSchedule(torch.full((5,), 30.0, dtype=obs.dtype), 0, 3, 1.0, "step", 0.0)
        new = d3p_forward_pass(problem, obs, ref, backward, schedule, step_clip=0.01, feedback=False)
        fb = d3p_forward_pass(problem, obs, ref, backward, schedule, step_clip=0.01, feedback=True)
    for h in range(3):
        expected = (30.0 * backward.direction[h]).clamp(-0.01, 0.01)
        torch.testing.assert_close(new.actions[h].detach() - ref.actions[h].detach(), expected)
        assert (fb.actions[h].detach() - ref.actions[h].detach()).abs().max() <= 0.02 + 1e-12


def test_step_schedule_decays_per_step_or_iteration() -> None:
    base = torch.tensor([1.0, 0.02])
    step = StepSchedule(base, 2, 4, 0.5, "step", 1e-4)
    torch.testing.assert_close(step(1), torch.tensor([0.5**9, 1e-4]))  # exponent i * H + h = 9
    it = StepSchedule(base, 2, 4, 0.5, "iteration", 0.01)
    torch.testing.assert_close(it(3), torch.tensor([0.25, 0.01]))  # exponent i = 2, then the floor


def test_step_size_grid() -> None:
    grid = D3PPlanner(n_step_sizes=64, min_improvement=0.01, max_improvement=20.0).step_size_grid(torch.zeros(1))
    assert grid.shape == (64,)
    torch.testing.assert_close(grid[[0, -1]], torch.tensor([0.01, 20.0]))
    ratios = grid[1:] / grid[:-1]
    torch.testing.assert_close(ratios, ratios[:1].expand(63))  # log-spaced


# ------------------------------------------------------------------------------------------ LQ with optima
PAPER = dict(D3P_PAPER_SETTINGS)  # the LQ study's measurements are at the paper's settings
PAPER20 = {**PAPER, "n_iterations": 20}


def gaps(planner: BasePlanner, problems: list) -> Tensor:
    return torch.cat([gap_closed(lq, planner, i)[0] for i, lq in enumerate(problems)])


@pytest.fixture(scope="module")
def standard_lq() -> list:
    return [make_lq(seed) for seed in range(12)]


@pytest.fixture(scope="module")
def coupled_lq() -> list:
    return [make_lq(seed, **LQ_SETTINGS["coupled"]) for seed in range(12)]


def test_lq_optimum_is_interior_and_stationary(standard_lq: list) -> None:
    for lq in standard_lq[:3]:
        plans, j_star = lq.optimum()
        assert plans.abs().max() <= 0.6 + 1e-9
        u = plans.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(lq.problem().evaluate(lq.obs, u).sum(), u)
        assert grad.abs().max() < 1e-9
        perturbed = plans + 0.01 * torch.randn(plans.shape, generator=generator(), dtype=plans.dtype)
        assert (lq.problem().evaluate(lq.obs, perturbed) < j_star).all()
        assert (lq.problem().evaluate(lq.obs, proposal_plan(lq.problem(), lq.obs, lq.horizon)) < j_star).all()


def test_d3p_backprop_closes_90_percent_of_the_gap(standard_lq: list) -> None:
    """The paper's settings with value_gradient="backprop" (our choice), 10 iterations: median >= 90%;
    20 iterations: more."""
    at_10 = gaps(D3PPlanner(horizon=4, **PAPER), standard_lq)
    at_20 = gaps(D3PPlanner(horizon=4, **PAPER20), standard_lq)
    assert at_10.median() >= 0.9
    assert at_20.median() > at_10.median() and at_20.median() >= 0.97
    assert (at_10 >= -1e-9).all()


def test_fast_default_trades_lq_convergence_for_latency(standard_lq: list) -> None:
    """
    Measured (docs/planning.md): the constructor's fast default (3 iterations x 4 step sizes, clip 0.25 / 3)
    closes about 76% of the LQ gap (the paper's settings: 94%). LQ keeps rewarding more iterations; on the
    trained agents' models the fast default matched or beat the paper's settings (docs/results.md).
    """
    fast = gaps(D3PPlanner(horizon=4), standard_lq)
    paper = gaps(D3PPlanner(horizon=4, **PAPER), standard_lq)
    assert 0.7 <= fast.median() < paper.median() - 0.1
    assert (fast >= -1e-9).all()
    assert D3PPlanner(horizon=4).cost() < D3PPlanner(horizon=4, **PAPER).cost() / 20


def test_corollary_1_feedback_is_slower_on_coupled_problems(coupled_lq: list) -> None:
    """
    Measured (docs/planning.md): with the chain-rule V_x, the feedback term slows D3P down on coupled LQ
    problems, contrary to Corollary 1; with the paper's V_x it helps a little, from a low level.
    """
    for n_iter in (3, 10):
        with_fb = gaps(D3PPlanner(horizon=4, **{**PAPER, "n_iterations": n_iter}, feedback=True), coupled_lq).median()
        without = gaps(D3PPlanner(horizon=4, **{**PAPER, "n_iterations": n_iter}, feedback=False), coupled_lq).median()
        assert with_fb < without - 0.1
    paper_fb = gaps(D3PPlanner(horizon=4, **PAPER, value_gradient="paper", feedback=True), coupled_lq).median()
    paper_no_fb = gaps(D3PPlanner(horizon=4, **PAPER, value_gradient="paper", feedback=False), coupled_lq).median()
    assert paper_no_fb < paper_fb < 0.5


def test_paper_value_gradient_stalls_and_needs_the_never_worse_rule(standard_lq: list) -> None:
    """The paper's V_x stalls well short of the optimum; without never-worse some plans end below the proposal."""
    backprop = gaps(D3PPlanner(horizon=4, **PAPER20), standard_lq)
    paper = gaps(D3PPlanner(horizon=4, **PAPER20, value_gradient="paper", feedback=True), standard_lq)
    assert paper.median() < 0.7 < 0.95 < backprop.median()
    assert (paper >= -1e-9).all()  # never worse, thanks to the rule
    unguarded = gaps(
        D3PPlanner(horizon=4, **PAPER20, value_gradient="paper", feedback=True, never_worse=False), standard_lq
    )
    assert (unguarded < -1e-6).float().mean() > 0.03  # measured: 6% of the observations


def test_conservative_term_keeps_the_plan_closer_to_the_proposal(standard_lq: list) -> None:
    lq = standard_lq[0]
    plain = lq.problem()
    anchor = proposal_plan(plain, lq.obs, lq.horizon)[:, 0]
    conservative = PlanningProblem(
        lq.dynamics,
        lq.terminal_value,
        lq.proposal,
        gamma=lq.gamma,
        log_prob=lambda x, a: -50.0 * (a - lq.proposal(x)).square().sum(-1),
        conservative_coef=1.0,
    )
    free = D3PPlanner(horizon=4, **PAPER).plan(lq.obs, plain).first_action
    held = D3PPlanner(horizon=4, **PAPER).plan(lq.obs, conservative).first_action
    assert (held - anchor).norm(dim=-1).mean() < 0.5 * (free - anchor).norm(dim=-1).mean()


def test_baselines_improve_on_lq(standard_lq: list) -> None:
    budget = D3PPlanner(horizon=4, **{**PAPER, "n_iterations": 3}).cost()
    for cls in (GradientPlanner, CEMPlanner, MPPIPlanner):
        assert gaps(cls(horizon=4, budget=budget), standard_lq[:4]).median() > 0.5


# ------------------------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("name", list(FACTORIES))
def test_bounds_and_finite_on_random_mlp(name: str) -> None:
    problem, _ = mlp_problem(seed=5, dtype=torch.float32, policy_scale=8.0)  # saturated proposals
    obs = 2.0 * random_obs(7, seed=6, dtype=torch.float32)
    for deterministic in (True, False):
        result = FACTORIES[name]().plan(obs, problem, deterministic=deterministic, generator=generator())
        assert isinstance(result, PlanResult)
        assert result.actions.shape == (7, H, 2) and result.first_action.shape == (7, 2)
        assert result.objective.shape == result.initial_objective.shape == (7,)
        assert torch.isfinite(result.actions).all() and result.actions.abs().max() <= 1.0
        assert torch.isfinite(result.objective).all() and int(result.n_fallback) == 0
        for value in result.diagnostics.values():
            assert isinstance(value, Tensor)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_batch_equals_single_calls(name: str) -> None:
    problem, _ = mlp_problem(seed=7)
    obs = random_obs(4, seed=8)
    batched = FACTORIES[name]().plan(obs, problem, generator=generator(3))
    for i in range(4):
        single = FACTORIES[name]().plan(obs[i : i + 1], problem, generator=generator(3))
        torch.testing.assert_close(single.actions[0], batched.actions[i], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(single.objective[0], batched.objective[i], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("name", POLICY_INIT)
def test_zero_budget_returns_the_proposal_plan(name: str) -> None:
    problem, _ = mlp_problem(seed=9)
    obs = random_obs(5, seed=10)
    expected = proposal_plan(problem, obs, H)
    for planner in (FACTORIES[name](budget=0), FACTORIES[name](budget=1)):
        result = planner.plan(obs, problem, generator=generator())
        torch.testing.assert_close(result.actions, expected)
        torch.testing.assert_close(result.objective, result.initial_objective)
        assert int(result.diagnostics["model_evals"]) == H - 1


def test_zero_iterations_returns_the_proposal_plan() -> None:
    problem, _ = mlp_problem(seed=9)
    obs = random_obs(5, seed=10)
    expected = proposal_plan(problem, obs, H)
    planners = [
        D3PPlanner(horizon=H, n_iterations=0),
        GradientPlanner(horizon=H, n_iterations=0),
        CEMPlanner(horizon=H, n_iterations=0),
        MPPIPlanner(horizon=H, n_iterations=0),
        RandomShootingPlanner(horizon=H, n_samples=0),
    ]
    for planner in planners:
        torch.testing.assert_close(planner.plan(obs, problem).actions, expected)


@pytest.mark.parametrize("name", POLICY_INIT)
@pytest.mark.parametrize("seed", [11, 12])
def test_never_worse_than_the_proposal(name: str, seed: int) -> None:
    problem, _ = mlp_problem(seed=seed)
    obs = 1.5 * random_obs(16, seed=seed + 100)
    result = FACTORIES[name]().plan(obs, problem, generator=generator())
    with torch.no_grad():
        planned = problem.evaluate(obs, result.actions)
        proposed = problem.evaluate(obs, proposal_plan(problem, obs, H))
    assert (planned >= proposed - 1e-9).all()
    torch.testing.assert_close(result.initial_objective, proposed)
    torch.testing.assert_close(result.objective, planned)
    assert (result.diagnostics["improvement"] >= 0).all()


def _optimal_proposal_problem() -> PlanningProblem:
    """The proposal's plan is the unique maximiser: reward and value are ``-||a - pi(x)||^2``."""

    def proposal(x: Tensor) -> Tensor:
        return 0.5 * torch.tanh(x[:, :2])

    def dynamics(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        return 0.9 * x + 0.1 * torch.cat([a, a], dim=-1), -(a - proposal(x)).square().sum(-1)

    return PlanningProblem(dynamics, lambda x, a: -(a - proposal(x)).square().sum(-1), proposal, gamma=0.9)


@pytest.mark.parametrize("name", POLICY_INIT)
def test_an_optimal_proposal_is_kept(name: str) -> None:
    """Every candidate is worse than an optimal proposal: the rule must return it; without the rule, not."""
    problem = _optimal_proposal_problem()
    obs = random_obs(4, seed=30)
    expected = proposal_plan(problem, obs, H)
    result = FACTORIES[name]().plan(obs, problem, generator=generator())
    torch.testing.assert_close(result.actions, expected)
    unguarded = FACTORIES[name](never_worse=False).plan(obs, problem, generator=generator())
    assert (unguarded.objective <= result.objective).all()


def test_any_nonfinite_output_met_while_planning_triggers_the_fallback() -> None:
    """The proposal's plan is finite but plans that push ``a_0`` above 0.3 make the model return NaN."""

    def dynamics(x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        next_x = torch.where(a[:, :1] > 0.3, torch.full_like(x, math.nan), x)
        return next_x, a[:, 0]

    problem = PlanningProblem(
        dynamics, lambda x, a: a[:, 0], lambda x: torch.full((x.shape[0], 2), 0.25, dtype=x.dtype), gamma=0.9
    )
    obs = random_obs(3, seed=31)
    for name in POLICY_INIT:
        result = FACTORIES[name]().plan(obs, problem, generator=generator())
        assert int(result.n_fallback) == 3, name
        torch.testing.assert_close(result.first_action, torch.full((3, 2), 0.25, dtype=obs.dtype))


@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.parametrize("where", ["dynamics", "value", "proposal"])
def test_nonfinite_outputs_fall_back_to_the_proposal(name: str, where: str) -> None:
    problem, _ = mlp_problem(seed=13, **{f"bad_{where}": 10.0})
    obs = random_obs(6, seed=14)
    obs[[1, 4], 0] = 100.0  # these rows produce NaN (the states move too little to cross back)
    result = FACTORIES[name]().plan(obs, problem, deterministic=False, generator=generator())
    if name == "d3p_random_init" and where == "proposal":
        # A random initial plan never uses the proposal, so nothing non-finite is met; the plan stays finite.
        assert int(result.n_fallback) == 0 and torch.isfinite(result.actions).all()
        return
    assert int(result.n_fallback) == 2
    assert result.diagnostics["fallback"].tolist() == [False, True, False, False, True, False]
    assert torch.isfinite(result.actions).all() and result.actions.abs().max() <= 1.0
    expected = torch.zeros(2, 2, dtype=obs.dtype) if where == "proposal" else problem.propose(obs[[1, 4]]).detach()
    torch.testing.assert_close(result.first_action[[1, 4]], expected)
    good = [0, 2, 3, 5]
    assert torch.isfinite(result.objective[good]).all()
    clean_problem, _ = mlp_problem(seed=13)
    clean = FACTORIES[name]().plan(obs[good], clean_problem, deterministic=False, generator=generator())
    torch.testing.assert_close(result.actions[good], clean.actions, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_no_grad_context_and_no_parameter_grads(name: str) -> None:
    problem, modules = mlp_problem(seed=15)
    obs = random_obs(5, seed=16)
    free = FACTORIES[name]().plan(obs, problem, generator=generator(1))
    with torch.no_grad():
        guarded = FACTORIES[name]().plan(obs, problem, generator=generator(1))
    torch.testing.assert_close(free.actions, guarded.actions)
    for module in modules:
        for param in module.parameters():
            assert param.grad is None
    assert not free.actions.requires_grad and not free.objective.requires_grad


@pytest.mark.parametrize("name", list(FACTORIES))
def test_reproducible_with_a_seeded_generator_or_global_seed(name: str) -> None:
    problem, _ = mlp_problem(seed=17)
    obs = random_obs(5, seed=18)
    for deterministic in (True, False):
        first = FACTORIES[name]().plan(obs, problem, deterministic, generator(5))
        second = FACTORIES[name]().plan(obs, problem, deterministic, generator(5))
        assert torch.equal(first.actions, second.actions)
        torch.manual_seed(4)
        third = FACTORIES[name]().plan(obs, problem, deterministic)
        torch.manual_seed(4)
        fourth = FACTORIES[name]().plan(obs, problem, deterministic)
        assert torch.equal(third.actions, fourth.actions)


@pytest.mark.parametrize("name", ["cem", "mppi", "random_shooting", "d3p_random_init"])
def test_random_planners_depend_on_the_seed(name: str) -> None:
    problem, _ = mlp_problem(seed=19)
    obs = random_obs(3, seed=20)
    first = FACTORIES[name]().plan(obs, problem, generator=generator(1))
    second = FACTORIES[name]().plan(obs, problem, generator=generator(2))
    assert not torch.equal(first.actions, second.actions)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_model_evaluations_match_the_declared_cost(name: str) -> None:
    base, _ = mlp_problem(seed=21)
    counter = CountingModel(base.dynamics)
    problem = PlanningProblem(counter, base.terminal_value, base.proposal, gamma=base.gamma)
    obs = random_obs(3, seed=22)
    planner = FACTORIES[name]()
    result = planner.plan(obs, problem, generator=generator())
    spent = counter.forward_rows + counter.backward_rows
    assert spent == 3 * planner.cost() == 3 * int(result.diagnostics["model_evals"])


@pytest.mark.parametrize("cls", [D3PPlanner, GradientPlanner, CEMPlanner, MPPIPlanner, RandomShootingPlanner])
@pytest.mark.parametrize("budget", [50, 400, 3000])
def test_budget_is_respected(cls: type[BasePlanner], budget: int) -> None:
    planner = cls(horizon=4, budget=budget)
    assert planner.cost() <= budget
    if budget == 3000:
        assert planner.cost() > budget / 2  # and mostly used


def test_horizon_one_and_stochastic_d3p_selection() -> None:
    problem, _ = mlp_problem(seed=23)
    obs = random_obs(4, seed=24)
    for name in FACTORIES:
        planner = FACTORIES[name]()
        planner.horizon = 1
        result = planner.plan(obs, problem, generator=generator())
        assert result.actions.shape == (4, 1, 2) and torch.isfinite(result.objective).all()
    planner = D3PPlanner(horizon=3, n_iterations=3, n_step_sizes=16, temperature=1e-6)
    sharp = planner.plan(obs, problem, deterministic=False, generator=generator())
    greedy = planner.plan(obs, problem, deterministic=True)
    torch.testing.assert_close(sharp.actions, greedy.actions)  # temperature -> 0 is the argmax
    hot = D3PPlanner(horizon=3, n_iterations=3, n_step_sizes=16, temperature=1e6)
    draws = {tuple(hot.plan(obs, problem, False, generator(s)).diagnostics["step_size"].tolist()) for s in range(5)}
    assert len(draws) > 1


@pytest.mark.parametrize("name", list(FACTORIES))
def test_no_host_synchronisation(name: str) -> None:
    """
    Run on PyTorch's "meta" device, whose tensors have no data: anything that reads values on the host
    (``.item()``, ``bool(tensor)``, boolean-mask indexing, ``nonzero``, ``.tolist()``) raises there.
    """
    with torch.device("meta"):
        model, value, policy = MLPModel(4, 2), MLPValue(4, 2), nn.Linear(4, 2)
        obs = torch.randn(3, 4)
    problem = PlanningProblem(
        model,
        value,
        lambda x: torch.tanh(policy(x)),
        termination=lambda x, a, nx: nx[:, 0] > 2.0,
        log_prob=lambda x, a: -a.square().sum(-1),
        entropy_coef=0.1,
        conservative_coef=0.1,
    )
    for deterministic in (True, False):
        result = FACTORIES[name]().plan(obs, problem, deterministic=deterministic)
        assert result.actions.device.type == "meta" and result.actions.shape == (3, H, 2)
