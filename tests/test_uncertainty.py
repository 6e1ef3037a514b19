"""Uncertainty-aware planning: the ensemble's disagreement as a penalty of the planning objective (Sec. 6)."""

from __future__ import annotations

import pytest
import torch
from settings import predict_members
from torch import Tensor, nn

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.planning import PLANNERS, CEMPlanner, D3PPlanner, PlanningProblem, d3p_backward_pass

torch.set_num_threads(1)

#: The penalised optimum of the 1-D problem below: d/da (a - 4 a^2) = 0.
PENALISED_OPTIMUM = 1.0 / 8.0


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --------------------------------------------------------------------------------------------- test problems
class UnsureModel(nn.Module):
    """
    1-D state and action: reward ``r = a`` (the penalty-free optimum is ``a = +1``) and a disagreement
    ``4 relu(a)^2`` that grows for ``a > 0``, so that ``r - u`` is maximal at ``a = 1/8``.

    :param with_disagreement: Return ``(next_obs, reward, disagreement)`` instead of ``(next_obs, reward)``.
    """

    def __init__(self, with_disagreement: bool = True) -> None:
        super().__init__()
        self.with_disagreement = with_disagreement

    def forward(self, x: Tensor, a: Tensor) -> tuple[Tensor, ...]:
        next_x, reward = x + 0.1 * a, a[:, 0]
        if not self.with_disagreement:
            return next_x, reward
        return next_x, reward, 4.0 * torch.relu(a[:, 0]).square()


def unsure_problem(uncertainty_coef: float, proposal_action: float = 0.0) -> PlanningProblem:
    """The problem of :class:`UnsureModel`; the terminal value ``-a^2 / 2`` does not depend on the state."""
    return PlanningProblem(
        dynamics=UnsureModel(with_disagreement=uncertainty_coef > 0),  # a 2-tuple when the penalty is off
        terminal_value=lambda x, a: -0.5 * a.square().sum(-1),
        proposal=lambda x: torch.full((x.shape[0], 1), proposal_action, dtype=x.dtype, device=x.device),
        gamma=0.99,
        uncertainty_coef=uncertainty_coef,
    )


class RandomModel(nn.Module):
    """A small random tanh MLP: residual dynamics, a reward head and a softplus disagreement head."""

    def __init__(self, n: int, m: int, hidden: int = 16) -> None:
        super().__init__()
        self.n = n
        self.net = nn.Sequential(nn.Linear(n + m, hidden), nn.Tanh(), nn.Linear(hidden, n + 2))
        self.with_disagreement = False

    def forward(self, x: Tensor, a: Tensor) -> tuple[Tensor, ...]:
        out = self.net(torch.cat([x, a], dim=-1))
        next_x, reward = x + 0.3 * out[:, : self.n], out[:, self.n]
        if not self.with_disagreement:
            return next_x, reward
        return next_x, reward, nn.functional.softplus(out[:, self.n + 1])


def random_parts(seed: int = 0, n: int = 3, m: int = 2) -> tuple[RandomModel, nn.Module, nn.Module]:
    torch.manual_seed(seed)
    model = RandomModel(n, m).double()
    value = nn.Sequential(nn.Linear(n + m, 16), nn.Tanh(), nn.Linear(16, 1)).double()
    policy = nn.Linear(n, m).double()
    return model, value, policy


def random_problem(model: nn.Module, value: nn.Module, policy: nn.Module, **kwargs) -> PlanningProblem:
    return PlanningProblem(
        dynamics=model,
        terminal_value=lambda x, a: value(torch.cat([x, a], dim=-1)),
        proposal=lambda x: torch.tanh(policy(x)),
        gamma=0.95,
        termination=lambda x, a, nx: nx[:, 0] > 1.5,
        **kwargs,
    )


def small_ensemble(seed: int = 0, n_members: int = 4, n_elites: int = 3) -> ProbabilisticEnsemble:
    """An unfitted ensemble with non-trivial normalisers (as after a fit), in float64."""
    torch.manual_seed(seed)
    model = ProbabilisticEnsemble(3, 2, n_members=n_members, n_elites=n_elites, hidden_sizes=(16, 16)).double()
    with torch.no_grad():
        model.input_mean.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0, 0.0]))
        model.input_std.copy_(torch.tensor([1.5, 0.5, 2.0, 0.6, 0.6]))
        model.target_mean.copy_(torch.tensor([0.5, 0.01, -0.02, 0.03]))
        model.target_std.copy_(torch.tensor([2.0, 0.05, 0.3, 1.0]))  # very different scales per dimension
        model.elites.copy_(torch.tensor([3, 0, 1]))
    return model


def ensemble_batch(batch: int = 16, seed: int = 1) -> tuple[Tensor, Tensor]:
    g = generator(seed)
    obs = torch.randn(batch, 3, generator=g, dtype=torch.float64)
    actions = torch.rand(batch, 2, generator=g, dtype=torch.float64) * 2 - 1
    return obs, actions


# ------------------------------------------------------------------------------------------- the objective
def test_zero_coefficient_changes_nothing() -> None:
    model, value, policy = random_parts(seed=3)
    obs = torch.randn(5, 3, generator=generator(4), dtype=torch.float64)
    before = random_problem(model, value, policy)
    off = random_problem(model, value, policy, uncertainty_coef=0.0)
    for planner in (D3PPlanner(horizon=3, n_iterations=3), D3PPlanner(horizon=3, n_iterations=2, search="line")):
        for deterministic in (True, False):
            a = planner.plan(obs, before, deterministic=deterministic, generator=generator(5))
            b = planner.plan(obs, off, deterministic=deterministic, generator=generator(5))
            assert torch.equal(a.actions, b.actions)
            assert torch.equal(a.objective, b.objective)
            assert torch.equal(a.initial_objective, b.initial_objective)
    cem = CEMPlanner(horizon=3, n_iterations=2, n_samples=16)
    a, b = cem.plan(obs, before, generator=generator(6)), cem.plan(obs, off, generator=generator(6))
    assert torch.equal(a.actions, b.actions) and torch.equal(a.objective, b.objective)


def test_penalty_enters_the_objective_and_its_gradient() -> None:
    model, value, policy = random_parts(seed=7)
    obs = torch.randn(6, 3, generator=generator(8), dtype=torch.float64)
    plans = torch.rand(6, 4, 2, generator=generator(9), dtype=torch.float64) * 2 - 1
    beta, gamma = 0.7, 0.95
    plain = random_problem(model, value, policy).rollout(obs, 4, lambda h, _x: plans[:, h])
    model.with_disagreement = True
    problem = random_problem(model, value, policy, uncertainty_coef=beta)
    # J_beta = J_0 - beta * sum_{h < H-1} gamma^h m_h u(x_h, a_h), on the same states.
    penalty = sum(
        gamma**h * plain.alive[h] * model(plain.states[h], plans[:, h])[2] for h in range(len(plain.next_states))
    )
    torch.testing.assert_close(problem.evaluate(obs, plans), plain.objective - beta * penalty)
    # D3P's per-step vector-Jacobian products see the penalty: gamma^h Q_a(h) = dJ_beta / da_h.
    trajectory = problem.rollout(obs, 4, lambda h, _x: plans[:, h], graph="per_step")
    backward = d3p_backward_pass(trajectory, gamma, value_gradient="backprop")
    leaf = plans.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(problem.evaluate(obs, leaf).sum(), leaf)
    for h in range(4):
        torch.testing.assert_close(gamma**h * backward.q_a[h], grad[:, h])


@pytest.mark.parametrize("planner", ["d3p", "cem"])
def test_penalty_keeps_the_plan_where_the_model_is_sure(planner: str) -> None:
    obs = torch.zeros(2, 1, dtype=torch.float64)
    if planner == "d3p":
        make = lambda: D3PPlanner(horizon=2, n_iterations=40, n_step_sizes=8, step_clip=0.025)  # noqa: E731
        proposal_action = 0.0
    else:
        make = lambda: CEMPlanner(horizon=2, n_iterations=8, n_samples=64, n_elites=8)  # noqa: E731
        proposal_action = -0.5
    free = make().plan(obs, unsure_problem(0.0, proposal_action), generator=generator(1)).first_action[:, 0]
    careful = make().plan(obs, unsure_problem(1.0, proposal_action), generator=generator(1)).first_action[:, 0]
    assert (free > 0.75).all()  # far toward the reward's optimum +1
    assert (careful - PENALISED_OPTIMUM).abs().max() < 0.03  # the penalised optimum 1/8
    assert (careful < free).all()


def test_bad_arguments() -> None:
    model, value, policy = random_parts()
    with pytest.raises(ValueError, match="uncertainty_coef must be >= 0"):
        random_problem(model, value, policy, uncertainty_coef=-0.1)
    with pytest.raises(ValueError, match="uncertainty_coef must be >= 0"):
        random_problem(model, value, policy, uncertainty_coef=float("nan"))
    problem = random_problem(model, value, policy, uncertainty_coef=0.5)  # the model returns a 2-tuple
    with pytest.raises(ValueError, match="step_elite_mean_with_disagreement"):
        problem.evaluate(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, 3, 2, dtype=torch.float64))


# -------------------------------------------------------------------------------------------- the ensemble
def test_ensemble_disagreement_matches_its_definition() -> None:
    model = small_ensemble()
    obs, actions = ensemble_batch()
    next_obs, reward, disagreement = model.step_elite_mean_with_disagreement(obs, actions)
    ref_next, ref_reward = model.step_elite_mean(obs, actions)
    assert torch.equal(next_obs, ref_next) and torch.equal(reward, ref_reward)
    all_next, all_reward, _ = predict_members(model, obs, actions)
    targets = torch.cat([all_reward[..., None], all_next - obs], dim=-1)[model.elites]  # [elites, N, 1 + n]
    expected = (targets / model.target_std).std(dim=0, correction=0).norm(dim=-1)
    assert disagreement.shape == (16,) and (disagreement > 0).all()
    torch.testing.assert_close(disagreement, expected)
    with model.frozen_elites():
        frozen = model.step_elite_mean_with_disagreement(obs, actions)
    for x, y in zip(frozen, (next_obs, reward, disagreement)):
        torch.testing.assert_close(x, y)


def test_ensemble_disagreement_is_zero_for_identical_elites_and_differentiable() -> None:
    model = small_ensemble()
    obs, actions = ensemble_batch()
    actions.requires_grad_(True)
    (grad,) = torch.autograd.grad(model.step_elite_mean_with_disagreement(obs, actions)[2].sum(), actions)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    with torch.no_grad():
        for param in model.parameters():
            if param.shape[0] == model.n_members:  # per-member weights: [n_members, ...]
                param.copy_(param[:1].expand_as(param))
    _, _, disagreement = model.step_elite_mean_with_disagreement(obs, actions)
    assert disagreement.shape == (16,) and (disagreement >= 0).all()
    torch.testing.assert_close(disagreement, torch.zeros_like(disagreement), rtol=0.0, atol=1e-9)
    (grad,) = torch.autograd.grad(disagreement.sum(), actions)
    assert torch.isfinite(grad).all()  # the safe square root: no inf * 0 where the elites agree


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_every_planner_plans_with_the_penalised_ensemble(name: str) -> None:
    model = small_ensemble()
    obs, _ = ensemble_batch(batch=4)
    policy = nn.Linear(3, 2).double()
    problem = PlanningProblem(
        dynamics=model.step_elite_mean_with_disagreement,
        terminal_value=lambda x, a: -a.square().sum(-1) - x.square().sum(-1),
        proposal=lambda x: torch.tanh(policy(x)),
        uncertainty_coef=0.5,
    )
    planner = PLANNERS[name](horizon=3, budget=60)
    with model.frozen_elites():
        result = planner.plan(obs, problem, generator=generator(2))
        objective = problem.evaluate(obs, result.actions)
    assert result.actions.shape == (4, 3, 2) and int(result.n_fallback) == 0
    assert (objective >= result.initial_objective - 1e-9).all()  # never worse, under the penalised objective


def test_penalised_planning_has_no_host_synchronisation() -> None:
    """On PyTorch's data-less "meta" device any host read (``.item()``, ``bool(tensor)``, ...) would raise."""
    with torch.device("meta"):
        model = ProbabilisticEnsemble(3, 2, n_members=4, n_elites=3, hidden_sizes=(16, 16))
        policy = nn.Linear(3, 2)
        obs = torch.randn(4, 3)
    problem = PlanningProblem(
        dynamics=model.step_elite_mean_with_disagreement,
        terminal_value=lambda x, a: -a.square().sum(-1),
        proposal=lambda x: torch.tanh(policy(x)),
        uncertainty_coef=0.5,
    )
    for name in sorted(PLANNERS):
        for deterministic in (True, False):
            with model.frozen_elites():
                result = PLANNERS[name](horizon=3).plan(obs, problem, deterministic=deterministic)
            assert result.actions.device.type == "meta" and result.actions.shape == (4, 3, 2)
