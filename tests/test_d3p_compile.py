"""D3P's Dynamo-friendly backward pass (``backward="func"``) and the compiled planner (``compile=True``)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from settings import CountingModel
from torch import Tensor, nn

from sb3_pomp import POMP, DecisionSettings
from sb3_pomp.planning import (
    D3PPlanner,
    PlanningProblem,
    Trajectory,
    d3p_backward_pass,
    d3p_backward_pass_func,
)
from sb3_pomp.planning.d3p import BackwardPass
from sb3_pomp.planning.lq import make_lq
from sb3_pomp.torch_compile import CompiledFunction, SharedSubexpressions, compile_modes, mode_options

torch.set_num_threads(1)

VALUE_GRADIENTS = ["backprop", "paper"]


def both_backward_passes(problem: PlanningProblem, obs: Tensor, horizon: int, value_gradient: str) -> tuple:
    """The backward pass of the proposal's plan, from kept per-step graphs and from ``torch.func.vjp``."""
    with torch.enable_grad():
        kept = problem.proposal_plan(obs, horizon, graph="per_step")
        autograd = d3p_backward_pass(kept, problem.gamma, value_gradient)
    with torch.no_grad():  # no graph at all: the func pass re-evaluates every step
        plain = problem.proposal_plan(obs, horizon)
        func = d3p_backward_pass_func(problem, plain, value_gradient)
    return kept, autograd, func


def assert_same_backward(a: BackwardPass, b: BackwardPass, **tolerance: float) -> None:
    for name in ("q_a", "q_x", "direction"):
        for h, (x, y) in enumerate(zip(getattr(a, name), getattr(b, name))):
            torch.testing.assert_close(y, x, msg=lambda m, name=name, h=h: f"{name}[{h}]: {m}", **tolerance)


def assert_some_terminate(trajectory: Trajectory) -> None:
    last = trajectory.alive[-1]
    assert (last == 0).any() and (last == 1).any(), "the test needs rows that terminate and rows that do not"


# ------------------------------------------------------------------------------------ equal backward passes
@pytest.mark.parametrize("value_gradient", VALUE_GRADIENTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_func_backward_equals_autograd_on_lq_problems(value_gradient: str, seed: int) -> None:
    """Random LQ problems with a termination that masks about half the rows, entropy and conservative terms on."""
    lq = make_lq(seed, n_obs=16)
    with torch.no_grad():  # the rows whose proposal plan reaches a state x[0] above the median maximum terminate
        free = lq.problem().proposal_plan(lq.obs, lq.horizon)
    threshold = torch.stack([x[:, 0] for x in free.next_states]).max(dim=0).values.median()
    problem = PlanningProblem(
        lq.dynamics,
        lq.terminal_value,
        lq.proposal,
        gamma=lq.gamma,
        termination=lambda x, a, nx: nx[:, 0] > threshold,
        log_prob=lambda x, a: -(a - 0.1 * x[:, :2]).square().sum(-1),
        entropy_coef=0.2,
        conservative_coef=0.1,
    )
    kept, autograd, func = both_backward_passes(problem, lq.obs, lq.horizon, value_gradient)
    assert_some_terminate(kept)
    assert_same_backward(autograd, func)
    assert all((q.abs() > 0).any() for q in func.q_x[1:])  # the products are not trivially zero


@pytest.fixture(scope="module")
def agent(tiny_pomp_config) -> POMP:
    """A tiny POMP agent on Hopper: a real ProbabilisticEnsemble (random weights, marked fitted) and twin critic."""
    model = POMP("MlpPolicy", "Hopper-v5", seed=5, **tiny_pomp_config())
    gen = torch.Generator().manual_seed(0)
    inputs = torch.randn(256, model.dynamics.input_dim, generator=gen)
    targets = 0.3 * torch.randn(256, model.dynamics.output_dim, generator=gen)
    model.dynamics.set_normalizers(inputs, targets)
    model.dynamics.mark_fitted(torch.tensor([2, 0]))
    return model


def hopper_obs(n: int, seed: int = 1) -> Tensor:
    """Hopper observations around the healthy height limit (0.7), so that some model rollouts terminate."""
    obs = 0.1 * torch.randn(n, 11, generator=torch.Generator().manual_seed(seed))
    obs[:, 0] = torch.linspace(0.55, 0.95, n)
    return obs


@pytest.mark.parametrize("value_gradient", VALUE_GRADIENTS)
@pytest.mark.parametrize("uncertainty_coef", [0.0, 0.5])
def test_func_backward_equals_autograd_on_ensemble_and_critic(
    agent: POMP, value_gradient: str, uncertainty_coef: float
):
    """POMP's own problem: elite-mean ensemble, min of the twin critic, Hopper's termination, all bonuses on."""
    agent.set_planner("d3p", DecisionSettings(uncertainty_coef=uncertainty_coef, entropy_bonus="always"))  # every term
    obs = hopper_obs(32)
    with agent.dynamics.frozen_elites():
        problem = agent.policy.planner.problem(agent.policy, deterministic=True)
        assert problem.entropy_coef > 0 and problem.conservative_coef > 0 and problem.termination is not None
        kept, autograd, func = both_backward_passes(problem, obs, 3, value_gradient)
    assert_some_terminate(kept)
    assert_same_backward(autograd, func, rtol=1e-5, atol=1e-6)


def test_step_outputs_and_rollout_terms_agree(agent: POMP) -> None:
    """``step_outputs`` (the func pass's step) and ``rollout``'s terms come from the same ``step_term``."""
    agent.set_planner("d3p", DecisionSettings(uncertainty_coef=0.5))
    obs = hopper_obs(8)
    with torch.no_grad(), agent.dynamics.frozen_elites():
        problem = agent.policy.planner.problem(agent.policy, deterministic=True)
        trajectory = problem.proposal_plan(obs, 3)
        for h in range(3):
            term, next_x = problem.step_outputs(h, 3, trajectory.states[h], trajectory.actions[h])
            torch.testing.assert_close(term, trajectory.terms[h], rtol=0, atol=0)
            if h < 2:
                torch.testing.assert_close(next_x, trajectory.next_states[h], rtol=0, atol=0)
            else:
                assert next_x is None


# ------------------------------------------------------------------------------------------- equal planners
class TinyModel(nn.Module):
    """A small random tanh MLP model: residual dynamics and a reward head."""

    def __init__(self, n: int, m: int, hidden: int = 8) -> None:
        super().__init__()
        self.n = n
        self.net = nn.Sequential(nn.Linear(n + m, hidden), nn.Tanh(), nn.Linear(hidden, n + 1))

    def forward(self, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        out = self.net(torch.cat([x, a], dim=-1))
        return x + 0.3 * out[:, : self.n], out[:, self.n]


def tiny_problem(seed: int = 0, n: int = 3, m: int = 2) -> PlanningProblem:
    """A random nonlinear problem with a termination and the entropy bonus (float32, as the agents plan)."""
    torch.manual_seed(seed)
    model, value, policy = TinyModel(n, m), nn.Linear(n + m, 1), nn.Linear(n, m)
    return PlanningProblem(
        model,
        lambda x, a: value(torch.cat([x, a], dim=-1)).squeeze(-1),
        lambda x: torch.tanh(policy(x)),
        gamma=0.95,
        termination=lambda x, a, nx: nx[:, 0] > 1.0,
        log_prob=lambda x, a: -(a - 0.2 * x[:, :m]).square().sum(-1),
        entropy_coef=0.1,
    )


def tiny_obs(batch: int = 6, n: int = 3) -> Tensor:
    return torch.randn(batch, n, generator=torch.Generator().manual_seed(7))


PLANNER_VARIANTS = {
    "default": {},
    "paper_vx_feedback": {"value_gradient": "paper", "feedback": True, "n_step_sizes": 8},
    "line": {"search": "line", "n_step_sizes": 8},
    "no_keep_best": {"keep_best": False, "n_step_sizes": 8},
}


@pytest.mark.parametrize("variant", list(PLANNER_VARIANTS))
@pytest.mark.parametrize("deterministic", [True, False])
def test_func_planner_equals_autograd_planner(variant: str, deterministic: bool) -> None:
    problem, obs = tiny_problem(), tiny_obs()
    results = []
    for backward in ("autograd", "func"):
        planner = D3PPlanner(horizon=3, backward=backward, **PLANNER_VARIANTS[variant])
        results.append(planner.plan(obs, problem, deterministic, torch.Generator().manual_seed(3)))
    torch.testing.assert_close(results[1].actions, results[0].actions, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(results[1].objective, results[0].objective, rtol=1e-5, atol=1e-6)
    assert (results[0].diagnostics["improvement"] > 0).any()


def test_func_planner_needs_no_autograd() -> None:
    assert D3PPlanner(backward="autograd").needs_grad and not D3PPlanner(backward="func").needs_grad
    assert D3PPlanner(compile=True).backward == "func"  # the default with compile=True
    with pytest.raises(ValueError, match="backward='func'"):
        D3PPlanner(compile=True, backward="autograd")
    with pytest.raises(ValueError, match="backward must be one of"):
        D3PPlanner(backward="jax")


@pytest.mark.parametrize("search", ["parallel", "line"])
def test_func_cost_counts_the_re_evaluation(search: str) -> None:
    base = tiny_problem()
    counter = CountingModel(base.dynamics)
    problem = PlanningProblem(counter, base.terminal_value, base.proposal, gamma=base.gamma)
    planner = D3PPlanner(horizon=3, backward="func", search=search, n_step_sizes=3)
    result = planner.plan(tiny_obs(3), problem)
    assert counter.backward_rows > 0
    assert (
        counter.forward_rows + counter.backward_rows == 3 * planner.cost() == 3 * int(result.diagnostics["model_evals"])
    )
    autograd = D3PPlanner(horizon=3, backward="autograd", search=search, n_step_sizes=3)
    assert planner.cost() - autograd.cost() == (planner.n_iterations if search == "line" else 1 + 2 * 3) * 2


# ----------------------------------------------------------------------------------------------- compiled
def assert_one_graph(fn: Callable[..., object], *args: object) -> None:
    explained = torch._dynamo.explain(fn)(*args)
    assert explained.graph_break_count == 0 and explained.graph_count == 1, explained.break_reasons


@pytest.mark.parametrize("deterministic", [True, False])
def test_every_compiled_unit_is_one_graph(agent: POMP, deterministic: bool) -> None:
    """Dynamo captures each unit whole on POMP's own problem (evaluation and data collection): no graph break."""
    from sb3_pomp.planning.d3p import _line_iteration, _parallel_iteration, _start  # the compiled units

    planner = D3PPlanner(horizon=3, backward="func", n_step_sizes=2)
    agent.set_planner("d3p")
    obs = hopper_obs(2)
    with torch.no_grad(), agent.dynamics.frozen_elites():
        problem = agent.policy.planner.problem(agent.policy, deterministic=deterministic)
        assert_one_graph(_start, planner, obs, problem, None, 2)
        initial, _, reference, backward = _start(planner, obs, problem, None, 2)
        steps = planner._schedule(planner.step_size_grid(obs).repeat(2), 0).table()
        best = torch.full((4,), -float("inf")), reference.stacked_actions()
        nonfinite = torch.zeros(2, dtype=torch.bool)
        for last in (False, True):
            assert_one_graph(
                _parallel_iteration,
                planner,
                problem,
                reference.states[0],
                reference,
                backward,
                steps,
                last,
                *best,
                nonfinite,
            )
        current = (initial.stacked_actions(), initial.objective, torch.zeros(2), nonfinite)
        grid = planner.step_size_grid(obs)
        for trajectory in (initial, None):  # the first line-search iteration, and a later one that re-rolls
            assert_one_graph(
                _line_iteration, planner, problem, obs, reference.states[0], trajectory, steps, grid, *current
            )


@pytest.mark.parametrize("search", ["parallel", "line"])
def test_compiled_d3p_equals_eager(search: str) -> None:
    """Compiled and eager D3P give the same plans (deterministic and stochastic selection)."""
    problem, obs = tiny_problem(seed=1, n=2, m=1), tiny_obs(4, n=2)
    kwargs = dict(horizon=2, n_iterations=2, n_step_sizes=3, search=search)
    compiled, eager = D3PPlanner(compile=True, **kwargs), D3PPlanner(**kwargs)
    for deterministic in (True, False):
        got = compiled.plan(obs, problem, deterministic, torch.Generator().manual_seed(2))
        expected = eager.plan(obs, problem, deterministic, torch.Generator().manual_seed(2))
        torch.testing.assert_close(got.actions, expected.actions, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got.objective, expected.objective, rtol=1e-5, atol=1e-6)
    assert (expected.diagnostics["improvement"] > 0).any()


def test_compiler_failure_raises_an_actionable_error() -> None:
    """A broken C++ toolchain gives an error naming the fix, never a silent eager fallback."""
    import torch._inductor.config as inductor_config

    planner = D3PPlanner(horizon=2, n_iterations=1, n_step_sizes=2, compile=True)
    with inductor_config.patch({"cpp.cxx": ("/nonexistent/c++",), "force_disable_caches": True}):
        with pytest.raises(RuntimeError, match=r"D3PPlanner\(compile=True\).*C\+\+ compiler.*compile=False"):
            planner.plan(tiny_obs(2, n=2), tiny_problem(seed=2, n=2, m=1))


def test_shared_subexpressions_merges_pure_repeats_only() -> None:
    """The CSE pass computes a repeated pure op once and leaves random draws and graph outputs alone."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def fn(x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        a, b = torch.sin(x) * 2, torch.sin(x) * 2
        noise = torch.rand_like(x) + torch.rand_like(x)
        return a + b, noise, torch.cos(x)

    graph = make_fx(fn)(torch.randn(3)).graph
    SharedSubexpressions()(graph)
    targets = [str(node.target) for node in graph.nodes if node.op == "call_function"]
    assert targets.count("aten.sin.default") == 1 and targets.count("aten.mul.Tensor") == 1
    assert targets.count("aten.rand_like.default") == 2 and targets.count("aten.cos.default") == 1


def test_compile_mode_is_validated_and_reaches_the_units() -> None:
    """``compile_mode`` (torch.compile's mode, e.g. CUDA graphs) needs ``compile=True`` and a mode torch knows."""
    assert {"default", "reduce-overhead", "max-autotune"} <= set(compile_modes())
    assert mode_options(None) == {} and mode_options("reduce-overhead") == {"triton.cudagraphs": True}
    with pytest.raises(ValueError, match="needs compile=True"):
        D3PPlanner(compile_mode="reduce-overhead")
    with pytest.raises(ValueError, match="unknown torch.compile mode 'fast'"):
        D3PPlanner(compile=True, compile_mode="fast")
    planner = D3PPlanner(compile=True, compile_mode="reduce-overhead")
    assert planner._cudagraphs and planner.compile_mode == "reduce-overhead"
    assert all(unit.cudagraphs and unit.mode == "reduce-overhead" for unit in planner._units.values())
    assert not D3PPlanner(compile=True)._cudagraphs
    assert not D3PPlanner(compile=True, compile_mode="max-autotune-no-cudagraphs")._cudagraphs


def _scaled_sines(x: Tensor) -> Tensor:
    return (x.sin() * 1.5 + x.cos().square()).sum(-1)


def test_compiled_function_with_a_cuda_graphs_mode_runs_on_cpu() -> None:
    """The mode's options merge with the eager-random-stream options; on CPU inductor skips the CUDA graphs."""
    fn = CompiledFunction(_scaled_sines, "test function", "test", "no remedy", mode="reduce-overhead")
    assert fn.cudagraphs and fn.mode == "reduce-overhead"
    x = torch.randn(4, 5, generator=torch.Generator().manual_seed(0))
    for _ in range(2):
        torch.testing.assert_close(fn(x), _scaled_sines(x), rtol=1e-6, atol=1e-6)
