"""Property tests (hypothesis) for every planner and for the dynamics ensemble, over random sizes and seeds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from settings import predict_members

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleFitInfo, EnsembleTrainer
from sb3_pomp.planning import PLANNERS, PlanningProblem, make_planner

torch.set_num_threads(1)

# Few examples (CI has two cores) but derandomised, so that a failure reproduces; no example database.
PROPERTY = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

# Cheap settings of each planner; the keys must cover every registered planner.
FAST_PLANNERS = {
    "d3p": dict(n_iterations=2, n_step_sizes=4),
    "cem": dict(n_iterations=2, n_samples=16, n_elites=4),
    "mppi": dict(n_iterations=2, n_samples=16, n_elites=4),
    "gradient": dict(n_iterations=3),
    "random_shooting": dict(n_samples=32),
}

BAD_ABOVE = 0.8  # rows whose first state coordinate exceeds this get NaN dynamics in "faulty" problems


def test_every_planner_is_covered():
    assert set(FAST_PLANNERS) == set(PLANNERS)


@dataclass
class Case:
    """A random planning problem: a tanh model, a quadratic critic, a tanh-linear policy."""

    batch: int
    n: int
    m: int
    horizon: int
    seed: int
    terminate: bool
    objective_terms: bool
    faulty: bool

    def build(self) -> tuple[PlanningProblem, torch.Tensor]:
        g = torch.Generator().manual_seed(self.seed)
        n, m, dt = self.n, self.m, torch.float64
        hidden = 8
        w_in = 0.5 * torch.randn(n + m, hidden, generator=g, dtype=dt)
        w_out = 0.5 * torch.randn(hidden, n + 1, generator=g, dtype=dt)
        w_pi = torch.randn(n, m, generator=g, dtype=dt)
        w_q = torch.randn(m, generator=g, dtype=dt)
        faulty = self.faulty

        def dynamics(x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            out = torch.tanh(torch.cat([x, a], dim=1) @ w_in) @ w_out
            next_x = x + 0.3 * out[:, :n]
            reward = out[:, n] - 0.1 * a.pow(2).sum(dim=1)
            if faulty:
                next_x = torch.where(x[:, :1] > BAD_ABOVE, torch.full_like(next_x, math.nan), next_x)
            return next_x, reward

        def value(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return -0.5 * x.pow(2).sum(dim=1) + a @ w_q

        def proposal(x: torch.Tensor) -> torch.Tensor:
            return torch.tanh(x @ w_pi)

        def log_prob(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return -0.5 * (a - proposal(x)).pow(2).sum(dim=1)  # finite on the closed box

        def termination(x: torch.Tensor, a: torch.Tensor, next_x: torch.Tensor) -> torch.Tensor:
            return next_x[:, 0] < -1.0

        problem = PlanningProblem(
            dynamics,
            value,
            proposal,
            gamma=0.95,
            termination=termination if self.terminate else None,
            log_prob=log_prob if self.objective_terms else None,
            conservative_coef=0.1 if self.objective_terms else 0.0,
            entropy_coef=0.05 if self.objective_terms else 0.0,
        )
        obs = torch.randn(self.batch, n, generator=g, dtype=dt)
        return problem, obs


cases = st.builds(
    Case,
    batch=st.integers(1, 5),
    n=st.integers(1, 5),
    m=st.integers(1, 3),
    horizon=st.integers(1, 4),
    seed=st.integers(0, 2**16),
    terminate=st.booleans(),
    objective_terms=st.booleans(),
    faulty=st.booleans(),
)


def _plan(name: str, case: Case, deterministic: bool, seed: int):
    problem, obs = case.build()
    planner = make_planner(name, horizon=case.horizon, **FAST_PLANNERS[name])
    result = planner.plan(obs, problem, deterministic=deterministic, generator=torch.Generator().manual_seed(seed))
    return problem, obs, result


@pytest.mark.parametrize("name", sorted(FAST_PLANNERS))
@PROPERTY
@given(case=cases, deterministic=st.booleans())
def test_planner_contract(name, case, deterministic):
    problem, obs, result = _plan(name, case, deterministic, seed=case.seed)
    b, h, m = case.batch, case.horizon, case.m

    # Shapes.
    assert result.actions.shape == (b, h, m) and result.first_action.shape == (b, m)
    assert result.objective.shape == (b,) and result.initial_objective.shape == (b,)
    assert result.n_fallback.shape == ()
    # Bounds and finiteness: always, whatever the model does.
    assert torch.isfinite(result.actions).all()
    assert (result.actions.abs() <= 1.0).all()
    fallback = result.diagnostics["fallback"]
    assert int(result.n_fallback) == int(fallback.sum())
    assert torch.isfinite(result.objective[~fallback]).all()
    with torch.no_grad():
        proposal = problem.proposal_plan(obs, h).stacked_actions()
        # Rows whose first model call is NaN must fall back, to the proposal's first action.
        if case.faulty and h >= 2:
            assert fallback[obs[:, 0] > BAD_ABOVE].all()
        torch.testing.assert_close(result.first_action[fallback], proposal[fallback, 0], rtol=0, atol=0)
        # Never worse than the proposal (deterministic selection, deterministic proposal).
        if deterministic:
            planned = problem.evaluate(obs, result.actions)
            initial = problem.evaluate(obs, proposal)
            ok = ~fallback
            assert (planned[ok] >= initial[ok] - 1e-9 * (1 + initial[ok].abs())).all()
            torch.testing.assert_close(planned[ok], result.objective[ok], rtol=1e-9, atol=1e-9)

    # Determinism under a seed (the generator), in both modes.
    _, _, again = _plan(name, case, deterministic, seed=case.seed)
    assert torch.equal(again.actions, result.actions)
    torch.testing.assert_close(again.objective, result.objective, rtol=0, atol=0, equal_nan=True)


# ------------------------------------------------------------------------------------------------ ensemble
@dataclass
class EnsembleCase:
    obs_dim: int
    action_dim: int
    members: int
    elites: int
    hidden: int
    n_layers: int
    batch: int
    seed: int

    def build(self) -> ProbabilisticEnsemble:
        torch.manual_seed(self.seed)
        return ProbabilisticEnsemble(
            self.obs_dim,
            self.action_dim,
            n_members=self.members,
            n_elites=self.elites,
            hidden_sizes=(self.hidden,) * self.n_layers,
        )

    def fit(self, ensemble: ProbabilisticEnsemble, *transitions: torch.Tensor) -> EnsembleFitInfo:
        """Fit ``ensemble`` with small training settings and a generator seeded with the case's seed."""
        trainer = EnsembleTrainer(ensemble, batch_size=32, max_epochs=2)
        return trainer.fit(*transitions, generator=torch.Generator().manual_seed(self.seed))

    def inputs(self, n: int | None = None, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(self.seed + seed)
        n = self.batch if n is None else n
        return torch.randn(n, self.obs_dim, generator=g), torch.rand(n, self.action_dim, generator=g) * 2 - 1

    def transitions(self, n: int) -> tuple[torch.Tensor, ...]:
        obs, actions = self.inputs(n, seed=1)
        g = torch.Generator().manual_seed(self.seed + 2)
        w = torch.randn(self.obs_dim + self.action_dim, self.obs_dim, generator=g)
        next_obs = obs + 0.1 * torch.tanh(torch.cat([obs, actions], dim=1) @ w)
        return obs, actions, obs[:, 0] - actions.pow(2).sum(dim=1), next_obs


@st.composite
def ensemble_cases(draw) -> EnsembleCase:
    members = draw(st.integers(1, 5))
    return EnsembleCase(
        obs_dim=draw(st.integers(1, 6)),
        action_dim=draw(st.integers(1, 3)),
        members=members,
        elites=draw(st.integers(1, members)),
        hidden=draw(st.sampled_from([4, 8, 16])),
        n_layers=draw(st.integers(1, 3)),
        batch=draw(st.integers(1, 20)),
        seed=draw(st.integers(0, 2**16)),
    )


def _check_predictions(ensemble: ProbabilisticEnsemble, case: EnsembleCase) -> None:
    obs, actions = case.inputs()
    n, e, b = case.obs_dim, case.members, case.batch
    with torch.no_grad():
        next_all, reward_all, logvar = predict_members(ensemble, obs, actions)
        assert next_all.shape == (e, b, n) and reward_all.shape == (e, b) and logvar.shape == (e, b, n + 1)
        mean_next, mean_reward = ensemble.step_elite_mean(obs, actions)
        assert mean_next.shape == (b, n) and mean_reward.shape == (b,)
        # The elite mean is the mean of the elites' predictions.
        elites = ensemble.elites
        torch.testing.assert_close(mean_next, next_all[elites].mean(dim=0), rtol=1e-5, atol=1e-5)
        for sample in (False, True):
            next_obs, reward = ensemble.step_random_elite(obs, actions, sample=sample)
            assert next_obs.shape == (b, n) and reward.shape == (b,)
            assert torch.isfinite(next_obs).all() and torch.isfinite(reward).all()
        # Without sampling, every row went through exactly one of the elites.
        next_obs, _ = ensemble.step_random_elite(obs, actions, sample=False)
        gap = (next_obs.unsqueeze(0) - next_all[elites]).abs().amax(dim=2).amin(dim=0)
        assert (gap <= 1e-4 * (1 + next_obs.abs().amax(dim=1))).all()
        for member in range(e):
            one_next, one_reward, _ = predict_members(ensemble, obs, actions, torch.tensor([member]))
            torch.testing.assert_close(one_next[0], next_all[member], rtol=1e-5, atol=1e-5)
    assert all(torch.isfinite(t).all() for t in (next_all, reward_all, logvar, mean_next, mean_reward))


@PROPERTY
@given(case=ensemble_cases())
def test_ensemble_shapes_finiteness_and_seeding(case):
    ensemble = case.build()
    _check_predictions(ensemble, case)
    # Same seed, same weights; same RNG state, same random elites and Gaussian samples.
    twin = case.build()
    assert all(torch.equal(a, b) for a, b in zip(ensemble.state_dict().values(), twin.state_dict().values()))
    obs, actions = case.inputs()
    with torch.no_grad():
        torch.manual_seed(case.seed)
        first = ensemble.step_random_elite(obs, actions, sample=True)
        torch.manual_seed(case.seed)
        second = twin.step_random_elite(obs, actions, sample=True)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


@PROPERTY
@given(case=ensemble_cases(), n_bad=st.integers(0, 5))
def test_ensemble_fit_properties(case, n_bad):
    n = 40
    clean = case.transitions(n)
    ensemble = case.build()
    info = case.fit(ensemble, *clean)
    assert info.improved and ensemble.is_fitted
    elites = ensemble.elites.tolist()
    assert len(elites) == case.elites and len(set(elites)) == case.elites
    assert all(0 <= i < case.members for i in elites) and info.elites == elites
    assert (ensemble.input_std > 0).all() and (ensemble.target_std > 0).all()
    assert all(torch.isfinite(p).all() for p in ensemble.parameters())
    _check_predictions(ensemble, case)

    # Non-finite rows are dropped: fitting with them equals fitting without them (same seed, same generator).
    dirty = [t.clone() for t in clean]
    rows = torch.arange(n_bad) * 7 % n
    for i, row in enumerate(rows.tolist()):
        dirty[i % 4][row] = math.inf if i % 2 else math.nan
    keep = torch.ones(n, dtype=torch.bool)
    keep[rows] = False
    reference, polluted = case.build(), case.build()
    case.fit(reference, *(t[keep] for t in clean))
    case.fit(polluted, *dirty)
    for (key, a), b in zip(reference.state_dict().items(), polluted.state_dict().values()):
        assert torch.equal(a, b), key
