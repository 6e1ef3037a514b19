"""
D3P: Deep Differential Dynamic Programming (Sec. 4.1, Algorithm 1, App. C.1 and App. E of the POMP paper).

Notation (paper, App. E): at step ``h`` of the rolled plan, ``b = Q_a(x_h, a_h)`` (``[m]``) and
``Q_x(x_h, a_h)`` (``[n]``) are the derivatives of the return-to-go ``Q_h = r(x_h, a_h) + gamma V(x_{h+1})``.
With the maximum expected improvement ``Delta = V_max - Q`` (so ``Q - V_max = -Delta``), Eq. 14 with the
regularised inverse of the rank-one ``b b^T`` reads::

    u   = b / (||b||^2 + lambda),        lambda = reg * clamp(||b||, 1, 1000)
    k   = (Q - V_max) u = -Delta u       (Eq. 14, first line)
    K   = u Q_x^T                        (Eq. 14, second line; [m, n])

and the action update of Eq. 3 / Eq. 15 is ``delta_a = -k - K delta_x = Delta u - u (Q_x . delta_x)``: the
first part asks the linearised ``Q_h`` to rise by ``Delta``, the feedback part removes what the state change
``delta_x`` caused by the earlier updates already delivers. Each part is clipped per dimension to
``+-step_clip`` (as in the authors' code), the sum is clipped to ``[-1, 1]``, and the model is re-rolled.

The value gradient handed back to the previous step is either the paper's Eq. 9 / Eq. 17,
``V_x = Q_x - Q_a K = (1 - ||b||^2 / (||b||^2 + lambda)) Q_x``, which is almost exactly zero (so steps before
the last only see their own reward), or, with ``value_gradient="backprop"``, the chain-rule gradient of the
return-to-go, ``V_x = Q_x`` (the adjoint recursion; it equals autograd's gradient of the objective).

The per-step vector-Jacobian products come from one of two places (``D3PPlanner(backward=...)``):
``"autograd"`` keeps each step's local graph from a ``graph="per_step"`` rollout and calls
``torch.autograd.grad`` on it (:func:`d3p_backward_pass`); ``"func"`` rolls without any graph and
re-evaluates each step from ``(x_h, a_h)`` under ``torch.func.vjp`` (:func:`d3p_backward_pass_func`), which
Dynamo can capture, so that ``compile=True`` turns a whole D3P iteration into one compiled graph.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from sb3_pomp.planning.base import (
    BasePlanner,
    PlanOutcome,
    rollout_cost,
    row_has_nonfinite,
    safe_objective,
    select_plan,
)
from sb3_pomp.planning.problem import PlanningProblem, Trajectory
from sb3_pomp.torch_compile import CompiledFunction, mode_options

VALUE_GRADIENTS = ("backprop", "paper")
#: Where the backward pass's per-step vector-Jacobian products come from (see the module docstring).
BACKWARD_MODES = ("autograd", "func")

#: ``(h, term weight [R], next-state weight [R, n] or None at the last step) -> (d/da_h [R, m], d/dx_h [R, n]
#: or None at h = 0)``: one vector-Jacobian product of step ``h``'s term and next state.
StepVJP = Callable[[int, Tensor, Tensor | None], tuple[Tensor, Tensor | None]]

#: The paper's decision-time D3P settings (Table 1: N_d = 10; App. C.1: 64 step sizes; the authors' code:
#: a 0.025 per-dimension clip per iteration). ``D3PPlanner(**D3P_PAPER_SETTINGS)`` plans as the paper does;
#: the constructor's defaults are sb3_pomp's faster ones (see ``docs/planning.md``, "Defaults and why").
D3P_PAPER_SETTINGS: dict[str, float | int] = {"n_iterations": 10, "n_step_sizes": 64, "step_clip": 0.025}


@dataclass
class BackwardPass:
    """
    Per-step results of the D3P backward pass (lists indexed by the step ``h``).

    :param q_a: ``Q_a(x_h, a_h)``, each ``[R, m]``.
    :param q_x: ``Q_x(x_h, a_h)``, each ``[R, n]`` (zeros at ``h = 0``, where it is never used).
    :param direction: ``u_h = Q_a / (||Q_a||^2 + lambda)``, each ``[R, m]``: ``k_h = -Delta u_h`` and
        ``K_h = u_h Q_x^T``.
    """

    q_a: list[Tensor]
    q_x: list[Tensor]
    direction: list[Tensor]

    def repeat(self, n: int) -> BackwardPass:
        """Every row repeated ``n`` times (row ``b`` becomes rows ``b * n .. b * n + n - 1``)."""

        def rep(tensors: list[Tensor]) -> list[Tensor]:
            return [t.repeat_interleave(n, dim=0) for t in tensors]

        return BackwardPass(rep(self.q_a), rep(self.q_x), rep(self.direction))


def regularised_direction(q_a: Tensor, reg: float = 1e-3) -> Tensor:
    """
    ``u = b / (||b||^2 + lambda)`` with ``lambda = reg * clamp(||b||, 1, 1000)``: the regularised
    pseudo-inverse of the rank-one ``b b^T`` applied to ``b`` (App. E, Eq. 14).

    :param q_a: ``b = Q_a``, shape ``[R, m]``.
    :param reg: The regulariser scale.
    :return: ``u``, shape ``[R, m]`` (zero where ``b`` is zero).
    """
    norm = q_a.norm(dim=-1, keepdim=True)
    lam = reg * norm.clamp(1.0, 1000.0)
    return q_a / (norm.square() + lam)


def _local_vjp(outputs: list[Tensor], inputs: list[Tensor], grad_outputs: list[Tensor]) -> list[Tensor]:
    """Vector-Jacobian product of a step's local graph; unused inputs get zeros."""
    grads = torch.autograd.grad(outputs, inputs, grad_outputs, allow_unused=True)
    return [torch.zeros_like(x) if g is None else g for g, x in zip(grads, inputs)]


def _backward_recursion(
    trajectory: Trajectory, gamma: float, value_gradient: str, reg: float, step_vjp: StepVJP
) -> BackwardPass:
    """The D3P backward recursion (Algorithm 1, lines 5-9) around a per-step vector-Jacobian product."""
    if value_gradient not in VALUE_GRADIENTS:
        raise ValueError(f"value_gradient must be one of {VALUE_GRADIENTS}, got {value_gradient!r}")
    horizon = len(trajectory.actions)
    q_a_list: list[Tensor] = [torch.empty(0)] * horizon
    q_x_list: list[Tensor] = [torch.empty(0)] * horizon
    u_list: list[Tensor] = [torch.empty(0)] * horizon
    v_x: Tensor | None = None
    for h in reversed(range(horizon)):
        alive = trajectory.alive[h][:, None] > 0
        next_weight = None
        if v_x is not None:
            # Eq. 4 / 5: the V_x(f(x_h, a_h)) . f_a and . f_x products, masked after a termination.
            alive_next = trajectory.alive[h + 1][:, None] > 0
            next_weight = gamma * torch.where(alive_next, v_x, torch.zeros_like(v_x))
        grad_a, grad_x = step_vjp(h, trajectory.alive[h], next_weight)
        q_a = torch.where(alive, grad_a, torch.zeros_like(grad_a))
        q_x = (
            torch.zeros_like(trajectory.states[h])
            if grad_x is None
            else torch.where(alive, grad_x, torch.zeros_like(grad_x))
        )
        u = regularised_direction(q_a, reg)  # Eq. 14 (App. E), regularised rank-one inverse
        if value_gradient == "paper":
            # Eq. 9 / Eq. 17: V_x = Q_x - Q_a K with K = u Q_x^T, i.e. (1 - Q_a . u) Q_x (almost zero).
            v_x = (1.0 - (q_a * u).sum(-1, keepdim=True)) * q_x
        else:
            # Chain rule (adjoint recursion): the gradient of the return-to-go w.r.t. x_h, later actions fixed.
            v_x = q_x
        q_a_list[h], q_x_list[h], u_list[h] = q_a.detach(), q_x.detach(), u.detach()
        v_x = v_x.detach()
    return BackwardPass(q_a_list, q_x_list, u_list)


def d3p_backward_pass(
    trajectory: Trajectory, gamma: float, value_gradient: str = "backprop", reg: float = 1e-3
) -> BackwardPass:
    """
    The D3P backward pass (Algorithm 1, lines 5-9) with vector-Jacobian products only.

    Going from the last step back, for each step ``h`` one vector-Jacobian product of the step's local graph
    gives (Eq. 4 and 5, Eq. 16 in vector form)::

        Q_a = r_a + gamma V_x(x_{h+1}) f_a,     Q_x = r_x + gamma V_x(x_{h+1}) f_x

    (``r`` is the step's objective term: the reward plus bonuses, or the terminal value at the last step,
    where ``V_x`` is absent), then ``u_h`` (Eq. 14) and the ``V_x`` handed back (Eq. 9 / Eq. 17 for
    ``"paper"``, ``V_x = Q_x`` for ``"backprop"``). Steps after a termination get zero derivatives.

    :param trajectory: A plan rolled with ``graph="per_step"``.
    :param gamma: Discount factor.
    :param value_gradient: ``"backprop"`` or ``"paper"``.
    :param reg: Regulariser scale of the rank-one inverse.
    :return: Per-step ``Q_a``, ``Q_x`` and directions ``u``.
    """

    def step_vjp(h: int, term_weight: Tensor, next_weight: Tensor | None) -> tuple[Tensor, Tensor | None]:
        outputs, weights = [trajectory.terms[h]], [term_weight]
        if next_weight is not None:
            outputs.append(trajectory.next_states[h])
            weights.append(next_weight)
        inputs = [trajectory.actions[h], trajectory.states[h]] if h > 0 else [trajectory.actions[h]]
        grads = _local_vjp(outputs, inputs, weights)
        return grads[0], grads[1] if h > 0 else None

    return _backward_recursion(trajectory, gamma, value_gradient, reg, step_vjp)


def d3p_backward_pass_func(
    problem: PlanningProblem, trajectory: Trajectory, value_gradient: str = "backprop", reg: float = 1e-3
) -> BackwardPass:
    """
    The D3P backward pass of :func:`d3p_backward_pass` with ``torch.func.vjp`` instead of kept graphs.

    Each step is evaluated again from its ``(x_h, a_h)`` (:meth:`PlanningProblem.step_outputs`: the step's
    objective term and, before the last step, ``f(x_h, a_h)``) under ``torch.func.vjp``, and the same
    vector-Jacobian product as there gives ``Q_a`` and ``Q_x`` (Eq. 4 and 5, Eq. 16). The trajectory needs no
    graph (roll it under ``torch.no_grad()``), the pass works inside ``torch.no_grad()`` too, and Dynamo can
    capture it. Each step's model evaluation is done once more than with kept graphs.

    :param problem: The planning problem the trajectory was rolled with.
    :param trajectory: The plan (its ``states``, ``actions`` and ``alive`` are read).
    :param value_gradient: ``"backprop"`` or ``"paper"``.
    :param reg: Regulariser scale of the rank-one inverse.
    :return: Per-step ``Q_a``, ``Q_x`` and directions ``u`` (equal to :func:`d3p_backward_pass`'s up to
        float rounding).
    """
    horizon = len(trajectory.actions)

    def step_vjp(h: int, term_weight: Tensor, next_weight: Tensor | None) -> tuple[Tensor, Tensor | None]:
        x_h, a_h = trajectory.states[h].detach(), trajectory.actions[h].detach()

        def outputs(a: Tensor, x: Tensor = x_h) -> Tensor | tuple[Tensor, Tensor]:
            term, next_x = problem.step_outputs(h, horizon, x, a)
            return term if next_x is None else (term, next_x)  # no next state at the last step

        primals = (a_h, x_h) if h > 0 else (a_h,)  # Q_x(x_0) is never used
        _, vjp_fn = torch.func.vjp(outputs, *primals)
        grads = vjp_fn(term_weight if next_weight is None else (term_weight, next_weight))
        return grads[0], grads[1] if h > 0 else None

    return _backward_recursion(trajectory, problem.gamma, value_gradient, reg, step_vjp)


def d3p_forward_pass(
    problem: PlanningProblem,
    obs: Tensor,
    reference: Trajectory,
    backward: BackwardPass,
    step_size: StepSchedule | Tensor,
    step_clip: float,
    feedback: bool,
    graph: str = "per_step",
) -> Trajectory:
    """
    The D3P forward pass (Algorithm 1, lines 10-14): update the actions one step after the other, each
    from the new state reached with the already updated earlier actions (Eq. 3 / Eq. 15)::

        delta_x_h = x'_h - x_h
        delta_a_h = clip(Delta_h u_h) - clip(u_h (Q_x . delta_x_h))     (-k_h and -K_h delta_x_h)
        a'_h = clip(a_h + delta_a_h, -1, 1),   x'_{h+1} = f(x'_h, a'_h)

    :param problem: The planning problem.
    :param obs: ``x_0``, shape ``[R, n]``.
    :param reference: The plan the backward pass was taken on (``R`` rows).
    :param backward: Its backward pass.
    :param step_size: ``Delta`` per row and step: a schedule, or its values (:meth:`StepSchedule.table`,
        ``[R, H]``).
    :param step_clip: Per-dimension clip of each of the two parts of ``delta_a``.
    :param feedback: Include the ``-K delta_x`` term (``False``: the no-feedback variant of Corollary 1).
    :param graph: Graph mode of the new rollout (see :meth:`PlanningProblem.rollout`).
    :return: The new trajectory.
    """
    ref_states = [x.detach() for x in reference.states]
    ref_actions = [a.detach() for a in reference.actions]
    table = step_size if isinstance(step_size, Tensor) else step_size.table()

    def action_fn(h: int, x: Tensor) -> Tensor:
        u = backward.direction[h]
        delta = (table[:, h, None] * u).clamp(-step_clip, step_clip)  # -k_h (Eq. 15), clipped
        if feedback and h > 0:
            delta_x = x.detach() - ref_states[h]
            correction = -u * (backward.q_x[h] * delta_x).sum(-1, keepdim=True)  # -K_h delta_x_h (Eq. 15)
            delta = delta + correction.clamp(-step_clip, step_clip)
        return (ref_actions[h] + delta).clamp(-1.0, 1.0)

    return problem.rollout(obs, len(ref_actions), action_fn, graph)


class StepSchedule:
    """
    ``Delta`` per row at every (iteration, step): ``max(Delta_0 * decay^t, floor)``.

    ``t`` counts time steps over all iterations (``decay_mode="step"``, the authors' "legacy" option:
    ``t = i * H + h``) or iterations (``decay_mode="iteration"``: ``t = i``).

    :param base: ``Delta_0`` per row, shape ``[R]``.
    :param iteration: The iteration ``i``.
    :param horizon: ``H``.
    :param decay: Decay factor per time step or iteration.
    :param decay_mode: ``"step"`` or ``"iteration"``.
    :param floor: Lower bound of ``Delta``.
    """

    def __init__(self, base: Tensor, iteration: int, horizon: int, decay: float, decay_mode: str, floor: float) -> None:
        self.base = base
        self.iteration = iteration
        self.horizon = horizon
        self.decay = decay
        self.decay_mode = decay_mode
        self.floor = floor

    def exponent(self, h: int) -> int:
        """The decay exponent at step ``h`` of this iteration."""
        return self.iteration * self.horizon + h if self.decay_mode == "step" else self.iteration

    def __call__(self, h: int) -> Tensor:
        return (self.base * self.decay ** self.exponent(h)).clamp_min(self.floor)

    def table(self) -> Tensor:
        """``Delta`` of every row at every step of this iteration, ``[R, H]`` (column ``h`` is ``self(h)``)."""
        return torch.stack([self(h) for h in range(self.horizon)], dim=1)


class D3PPlanner(BasePlanner):
    """
    The D3P planner of POMP (Algorithm 1), batched over observations x step sizes.

    The initial plan is the proposal rolled through the model (``init="policy"``) or uniform random actions
    (``init="random"``, the paper's "RAND" ablation). Each iteration runs the backward pass
    (:func:`d3p_backward_pass`, or :func:`d3p_backward_pass_func` with ``backward="func"``) and
    :func:`d3p_forward_pass`. The maximum expected improvement ``Delta`` is searched over a grid of
    ``n_step_sizes`` log-spaced values in ``[min_improvement, max_improvement]`` (App. C.1), as parallel copies
    in one batch of ``B * n_step_sizes`` rows:

    * ``search="parallel"`` (the paper's): every copy keeps its own ``Delta`` and plan through all iterations;
      at the end one copy is selected.
    * ``search="line"`` (a faster variant): one backward pass per iteration on the current plan, the forward
      pass tried for every ``Delta``, and the best result (if better) becomes the current plan: a per-iteration
      line search. One backward pass instead of ``n_step_sizes`` per iteration.

    Selection (``search="parallel"``): the candidates are the copies' final plans (or, with ``keep_best``,
    each copy's best iterate) plus, with ``never_worse``, the initial plan. Deterministic calls take the
    argmax of the objective; stochastic calls draw from ``softmax(improvement / temperature)`` as in the
    authors' code (improvement = objective - initial objective). ``search="line"`` always keeps the best.

    The defaults are sb3_pomp's faster settings, ``N_d = 3`` iterations over 4 step sizes with a per-iteration
    clip of ``0.25 / 3``: the paper's total trust region (10 iterations x 0.025) reached in 3 iterations.
    Measured on trained agents they keep at least the paper-settings improvement at a small fraction of the
    time (``docs/results.md``); ``D3PPlanner(**D3P_PAPER_SETTINGS)`` gives the paper's 10 x 64 x 0.025.

    :param horizon: Plan length ``H``.
    :param n_iterations: ``N_d``, the number of backward/forward iterations (the paper: 10).
    :param n_step_sizes: Size of the ``Delta`` grid (the paper: 64).
    :param min_improvement: Smallest ``Delta`` of the grid.
    :param max_improvement: Largest ``Delta`` of the grid (the paper's "maximum expected improvement").
    :param step_clip: Per-dimension clip of each part of the action update per iteration, in the ``[-1, 1]``
        action units (the authors clip to ``0.025 * action_scale`` with ``action_scale = (high - low) / 2``,
        which is 1 here; they run 10 iterations). Keep ``n_iterations * step_clip`` in mind when changing
        ``n_iterations``: it bounds how far the plan can move from the initial plan.
    :param decay: ``Delta`` decay factor.
    :param decay_mode: ``"step"`` (decay after every time step, the authors' default) or ``"iteration"``.
    :param decay_floor: Lower bound of the decayed ``Delta``.
    :param feedback: Use the feedback term ``-K delta_x`` (Eq. 3 / 15).
    :param value_gradient: ``"backprop"`` (chain-rule ``V_x``) or ``"paper"`` (Eq. 9).
    :param init: ``"policy"`` or ``"random"``.
    :param search: ``"parallel"`` or ``"line"``.
    :param keep_best: With ``search="parallel"``, select among each copy's best iterate instead of its last one.
    :param temperature: Softmax temperature of the stochastic selection.
    :param reg: Regulariser scale ``lambda = reg * clamp(||Q_a||, 1, 1000)``.
    :param budget: Model evaluations per observation; if given, ``n_iterations`` becomes the largest count
        that fits.
    :param never_worse: Keep the initial plan as a candidate.
    :param backward: Where the backward pass's vector-Jacobian products come from: ``"autograd"`` (per-step
        graphs kept by the rollouts, ``torch.autograd.grad``), or ``"func"`` (rollouts without graphs, each step
        evaluated again under ``torch.func.vjp``; one more model evaluation per step and backward pass, which
        :meth:`cost` counts). Both give the same plans up to float rounding. ``None``: ``"func"`` with
        ``compile=True``, else ``"autograd"``.
    :param compile: Compile the planner's units with ``torch.compile`` (inductor, ``fallback_random=True``): the
        start (the proposal's rollout and the first backward pass), and one iteration of the search (the
        forward pass, the keep-best update and the next backward pass; for the line search its re-roll, backward
        pass, trials and selection), each captured whole by Dynamo. Implies (and needs) ``backward="func"``. The
        first calls compile (the parallel search: the start, a middle and a last iteration; a new batch size or
        problem structure compiles again); a random initial plan and the final selection stay eager. A failing
        compiler stack raises a ``RuntimeError`` that names ``compile=False``.
    :param compile_mode: ``torch.compile``'s mode of the compiled units (needs ``compile=True``; ``None``: the
        default mode). ``"reduce-overhead"`` replays them as CUDA graphs on a CUDA device (the launch overhead
        of the iteration's many small kernels goes; the first calls of each shape warm up and record). Each
        ``plan`` call is then one CUDA-graph step (``torch.compiler.cudagraph_mark_step_begin``) and returns
        copies, so results stay valid after later calls. On CPU the mode compiles as the default one.
    """

    def __init__(
        self,
        horizon: int = 4,
        n_iterations: int = 3,
        n_step_sizes: int = 4,
        min_improvement: float = 0.01,
        max_improvement: float = 20.0,
        step_clip: float = 0.25 / 3,
        decay: float = 0.9,
        decay_mode: str = "step",
        decay_floor: float = 0.01,
        feedback: bool = False,
        value_gradient: str = "backprop",
        init: str = "policy",
        search: str = "parallel",
        keep_best: bool = True,
        temperature: float = 1.0,
        reg: float = 1e-3,
        budget: int | None = None,
        never_worse: bool = True,
        backward: str | None = None,
        compile: bool = False,
        compile_mode: str | None = None,
    ) -> None:
        super().__init__(horizon=horizon, budget=budget, never_worse=never_worse)
        backward = ("func" if compile else "autograd") if backward is None else backward
        if backward not in BACKWARD_MODES:
            raise ValueError(f"backward must be one of {BACKWARD_MODES}, got {backward!r}")
        if compile and backward != "func":
            raise ValueError(
                "compile=True needs backward='func' (Dynamo does not capture torch.autograd.grad by default)"
            )
        if compile_mode is not None and not compile:
            raise ValueError(f"compile_mode={compile_mode!r} needs compile=True")
        mode_options(compile_mode)  # an unknown mode fails here, not at the first plan
        if value_gradient not in VALUE_GRADIENTS:
            raise ValueError(f"value_gradient must be one of {VALUE_GRADIENTS}, got {value_gradient!r}")
        if init not in ("policy", "random"):
            raise ValueError(f"init must be 'policy' or 'random', got {init!r}")
        if search not in ("parallel", "line"):
            raise ValueError(f"search must be 'parallel' or 'line', got {search!r}")
        if decay_mode not in ("step", "iteration"):
            raise ValueError(f"decay_mode must be 'step' or 'iteration', got {decay_mode!r}")
        if n_step_sizes < 1 or n_iterations < 0:
            raise ValueError("n_step_sizes must be >= 1 and n_iterations >= 0")
        if not 0.0 < min_improvement <= max_improvement:
            raise ValueError("need 0 < min_improvement <= max_improvement")
        if temperature <= 0.0:
            raise ValueError("temperature must be > 0")
        self.n_step_sizes = int(n_step_sizes)
        self.min_improvement = float(min_improvement)
        self.max_improvement = float(max_improvement)
        self.step_clip = float(step_clip)
        self.decay = float(decay)
        self.decay_mode = decay_mode
        self.decay_floor = float(decay_floor)
        self.feedback = feedback
        self.value_gradient = value_gradient
        self.init = init
        self.search = search
        self.keep_best = keep_best
        self.temperature = float(temperature)
        self.reg = float(reg)
        self.backward = backward
        self.compile = bool(compile)
        self.compile_mode = compile_mode
        self.n_iterations = int(n_iterations) if budget is None else self._iterations_for_budget(budget)
        # The units that compile=True compiles, each called as unit(planner, ...): the start (initial rollout of the
        # proposal and first backward pass; with a random initial plan, drawn from the generator, it stays eager)
        # and one iteration of each search. The shared subexpressions are a step's evaluation in the forward
        # pass and its re-evaluation in the backward pass that follows it in the same unit (backward="func").
        self._units: dict[str, Callable[..., Any]] = {
            "start": _start,
            "parallel": _parallel_iteration,
            "line": _line_iteration,
        }
        if self.compile:
            names = {
                "start": "D3P start (initial rollout, first backward pass)",
                "parallel": "D3P iteration",
                "line": "D3P line-search iteration",
            }
            remedy = "Pass compile=False to plan in eager mode (the same plans, slower decisions)."
            self._units = {
                key: CompiledFunction(fn, names[key], _OWNER, remedy, shared_subexpressions=True, mode=compile_mode)
                for key, fn in self._units.items()
            }
        #: Whether the compiled units replay as CUDA graphs (on a CUDA device).
        self._cudagraphs = any(isinstance(unit, CompiledFunction) and unit.cudagraphs for unit in self._units.values())

    @property
    def needs_grad(self) -> bool:  # type: ignore[override]
        """Autograd only for ``backward="autograd"`` (``torch.func.vjp`` works inside ``torch.no_grad()``)."""
        return self.backward == "autograd"

    @property
    def _graph(self) -> str:
        """The graph mode of rollouts whose backward pass is taken."""
        return "per_step" if self.backward == "autograd" else "auto"

    # ----------------------------------------------------------------------------------------------- budget
    def _cost_of(self, n_iterations: int) -> int:
        """Model evaluations per observation for ``n_iterations`` iterations."""
        c, s, n = rollout_cost(self.horizon), self.n_step_sizes, n_iterations
        if n == 0:
            return c
        # A backward pass goes back through each dynamics row once; backward="func" evaluates it once more first.
        b = c if self.backward == "autograd" else 2 * c
        if self.search == "parallel":
            # Initial rollout and S forwards per iteration; the first backward shared by all copies (they are
            # identical), S backwards per later iteration.
            return c * (1 + s * n) + b * (1 + (n - 1) * s)
        # Initial rollout, S forwards per iteration, later iterations re-roll the chosen plan; one backward each.
        return c * (1 + n * s + (n - 1)) + b * n

    def _iterations_for_budget(self, budget: int) -> int:
        n = 0
        while self._cost_of(n + 1) <= budget:
            n += 1
        return n

    def cost(self, deterministic: bool = True) -> int:
        return self._cost_of(self.n_iterations)

    def step_size_grid(self, like: Tensor) -> Tensor:
        """The ``Delta`` grid (log-spaced, ``[n_step_sizes]``); a single value is ``max_improvement``."""
        if self.n_step_sizes == 1:
            return torch.full((1,), self.max_improvement, device=like.device, dtype=like.dtype)
        return torch.logspace(
            math.log10(self.min_improvement),
            math.log10(self.max_improvement),
            self.n_step_sizes,
            device=like.device,
            dtype=like.dtype,
        )

    # ---------------------------------------------------------------------------------------------- helpers
    def _schedule(self, base: Tensor, iteration: int) -> StepSchedule:
        return StepSchedule(base, iteration, self.horizon, self.decay, self.decay_mode, self.decay_floor)

    def _initial_plan(
        self, obs: Tensor, problem: PlanningProblem, generator: torch.Generator | None
    ) -> tuple[Trajectory, Tensor]:
        """The initial trajectory (with a per-step graph for ``backward="autograd"``) and the fallback plan."""
        if self.init == "policy":
            trajectory = problem.proposal_plan(obs, self.horizon, graph=self._graph)
            return trajectory, trajectory.stacked_actions()
        with torch.no_grad():
            first = problem.propose(obs)  # only for the fallback
        m_dim = first.shape[-1]
        plan = torch.rand(self.horizon, m_dim, generator=generator, device=obs.device, dtype=obs.dtype) * 2 - 1
        trajectory = problem.rollout(obs, self.horizon, lambda h, _x: plan[h].expand(obs.shape[0], -1), self._graph)
        fallback = torch.zeros(obs.shape[0], self.horizon, m_dim, device=obs.device, dtype=obs.dtype)
        fallback[:, 0] = first
        return trajectory, fallback

    def _backward(self, trajectory: Trajectory, problem: PlanningProblem) -> BackwardPass:
        if self.backward == "func":
            return d3p_backward_pass_func(problem, trajectory, self.value_gradient, self.reg)
        return d3p_backward_pass(trajectory, problem.gamma, self.value_gradient, self.reg)

    def _forward(
        self,
        problem: PlanningProblem,
        obs: Tensor,
        reference: Trajectory,
        backward: BackwardPass,
        schedule: StepSchedule | Tensor,
        graph: str,
    ) -> Trajectory:
        with self._maybe_no_grad(graph == "auto"):
            return d3p_forward_pass(
                problem, obs, reference, backward, schedule, self.step_clip, self.feedback, graph=graph
            )

    # ------------------------------------------------------------------------------------------------ search
    def _plan(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        if not (self._cudagraphs and obs.is_cuda):
            return self._search(obs, problem, deterministic, generator)
        # One CUDA-graph step per call: the units' outputs live in the graphs' memory until the next step
        # replays them, so the outcome is copied out (a few small tensors).
        torch.compiler.cudagraph_mark_step_begin()
        outcome = self._search(obs, problem, deterministic, generator)
        return dataclasses.replace(
            outcome,
            actions=outcome.actions.clone(),
            objective=outcome.objective.clone(),
            initial_objective=outcome.initial_objective.clone(),
            fallback_actions=outcome.fallback_actions.clone(),
            nonfinite=outcome.nonfinite.clone(),
            diagnostics={key: value.clone() for key, value in outcome.diagnostics.items()},
        )

    def _search(
        self, obs: Tensor, problem: PlanningProblem, deterministic: bool, generator: torch.Generator | None
    ) -> PlanOutcome:
        """The search of :meth:`_plan` (the parallel or the line search after the start)."""
        obs = obs.detach()
        # The parallel search's copies are identical before the first iteration: they share one backward pass.
        n_copies = self.n_step_sizes if self.search == "parallel" and self.n_iterations > 0 else 0
        start = self._units["start"] if self.init == "policy" else _start
        initial, fallback, reference, backward = start(self, obs, problem, generator, n_copies)
        initial_objective = initial.objective.detach()
        initial_actions = initial.stacked_actions()
        nonfinite = ~torch.isfinite(initial_objective)
        if self.n_iterations == 0:
            zeros = torch.zeros_like(initial_objective)
            return PlanOutcome(
                initial_actions, initial_objective, initial_objective, fallback, nonfinite, self.cost(),
                {"step_size": zeros},
            )  # fmt: skip
        if self.search == "parallel":
            assert reference is not None and backward is not None
            actions, objective, step, bad = self._parallel_search(
                obs, problem, initial, reference, backward, deterministic, generator
            )
        else:
            actions, objective, step, bad = self._line_search(obs, problem, initial)
        return PlanOutcome(
            actions, objective, initial_objective, fallback, nonfinite | bad, self.cost(), {"step_size": step}
        )

    def _parallel_search(
        self,
        obs: Tensor,
        problem: PlanningProblem,
        initial: Trajectory,
        reference: Trajectory,
        backward: BackwardPass,
        deterministic: bool,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The paper's search: ``n_step_sizes`` copies, each with its own ``Delta``, through all iterations."""
        batch, s = obs.shape[0], self.n_step_sizes
        grid = self.step_size_grid(obs)
        base = grid.repeat(batch)  # row b * S + j has Delta_0 = grid[j]
        # x_0 of every copy; the very tensor every rollout's first state is (the compiled iteration sees the same
        # input aliasing in every iteration, so one graph serves the first iteration and the later ones).
        obs_rep = reference.states[0]
        nonfinite = torch.zeros(batch, dtype=torch.bool, device=obs.device)
        best_objective = torch.full((batch * s,), -math.inf, device=obs.device, dtype=obs.dtype)
        best_actions = reference.stacked_actions()
        for i in range(self.n_iterations):
            reference, next_backward, best_objective, best_actions, nonfinite = self._units["parallel"](
                self,
                problem,
                obs_rep,
                reference,
                backward,
                self._schedule(base, i).table(),
                i == self.n_iterations - 1,
                best_objective,
                best_actions,
                nonfinite,
            )
            backward = next_backward if next_backward is not None else backward
        cand_actions = best_actions.reshape(batch, s, self.horizon, -1)
        cand_objective = best_objective.reshape(batch, s)
        cand_steps = grid.expand(batch, s)
        initial_objective = initial.objective.detach()
        if self.never_worse:
            cand_actions = torch.cat([initial.stacked_actions()[:, None], cand_actions], dim=1)
            cand_objective = torch.cat([initial_objective[:, None], cand_objective], dim=1)
            cand_steps = torch.cat([torch.zeros_like(cand_steps[:, :1]), cand_steps], dim=1)
        scores = cand_objective - initial_objective[:, None]
        actions, objective, index = select_plan(
            cand_actions, cand_objective, deterministic, scores, self.temperature, generator
        )
        return actions, objective, cand_steps.gather(1, index[:, None]).squeeze(1), nonfinite

    def _line_search(
        self, obs: Tensor, problem: PlanningProblem, initial: Trajectory
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The faster variant: one backward pass per iteration and a line search over ``Delta``."""
        batch, s = obs.shape[0], self.n_step_sizes
        grid = self.step_size_grid(obs)
        base = grid.repeat(batch)
        obs_rep = obs.repeat_interleave(s, dim=0)
        current_actions = initial.stacked_actions()
        current_objective = safe_objective(initial.objective.detach())
        chosen_step = torch.zeros_like(current_objective)
        nonfinite = torch.zeros(batch, dtype=torch.bool, device=obs.device)
        for i in range(self.n_iterations):
            current_actions, current_objective, chosen_step, nonfinite = self._units["line"](
                self,
                problem,
                obs,
                obs_rep,
                initial if i == 0 else None,  # later iterations re-roll the chosen plan
                self._schedule(base, i).table(),
                grid,
                current_actions,
                current_objective,
                chosen_step,
                nonfinite,
            )
        return current_actions, current_objective, chosen_step, nonfinite


_OWNER = "D3PPlanner(compile=True)"


def _start(
    planner: D3PPlanner, obs: Tensor, problem: PlanningProblem, generator: torch.Generator | None, n_copies: int
) -> tuple[Trajectory, Tensor, Trajectory | None, BackwardPass | None]:
    """
    The initial plan and, for the parallel search (``n_copies = S > 0``), the first backward pass (Algorithm 1,
    lines 5-9), taken once and shared by the ``S`` identical copies; a unit that ``compile=True`` compiles.

    :param planner: The planner.
    :param obs: ``x_0``, ``[B, n]``.
    :param problem: The planning problem.
    :param generator: Source of randomness of a random initial plan.
    :param n_copies: ``S``, or 0 for no backward pass.
    :return: ``(initial trajectory, fallback plans, the copies' trajectory, their backward pass)``, the last
        two ``None`` for ``n_copies = 0``.
    """
    initial, fallback = planner._initial_plan(obs, problem, generator)
    if n_copies == 0:
        return initial, fallback, None, None
    backward = planner._backward(initial, problem).repeat(n_copies)
    return initial, fallback, _repeat_trajectory(initial, n_copies), backward


def _parallel_iteration(
    planner: D3PPlanner,
    problem: PlanningProblem,
    obs: Tensor,
    reference: Trajectory,
    backward: BackwardPass,
    step_sizes: Tensor,
    last: bool,
    best_objective: Tensor,
    best_actions: Tensor,
    nonfinite: Tensor,
) -> tuple[Trajectory, BackwardPass | None, Tensor, Tensor, Tensor]:
    """
    One iteration of the parallel search for every copy: the forward pass (Algorithm 1, lines 10-14), the
    keep-best update and, unless it is the last iteration, the next iteration's backward pass (lines 5-9) on the
    new plans; a unit that ``compile=True`` compiles. (Ending the unit with the backward pass keeps each step's
    forward evaluation and its re-evaluation under ``backward="func"`` in one graph, where the compiler can
    share them.)

    :param planner: The planner.
    :param problem: The planning problem.
    :param obs: ``x_0`` of every copy, ``[B * S, n]``.
    :param reference: The copies' current plans.
    :param backward: Their backward pass.
    :param step_sizes: ``Delta`` per copy and step, ``[B * S, H]``.
    :param last: Whether this is the last iteration (no backward pass after it; the best iterates are updated
        even without ``keep_best``).
    :param best_objective: The copies' best objectives so far (``-inf`` for none, non-finite ones as ``-inf``).
    :param best_actions: Their plans, ``[B * S, H, m]``.
    :param nonfinite: ``[B]``: whether a non-finite objective was met so far.
    :return: ``(new plans, their backward pass or None, best_objective, best_actions, nonfinite)``.
    """
    reference = planner._forward(problem, obs, reference, backward, step_sizes, "auto" if last else planner._graph)
    objective = reference.objective.detach()
    nonfinite = nonfinite | row_has_nonfinite(objective, nonfinite.shape[0])
    if planner.keep_best or last:
        safe = safe_objective(objective)
        better = (safe > best_objective) if planner.keep_best else torch.ones_like(safe, dtype=torch.bool)
        best_objective = torch.where(better, safe, best_objective)
        best_actions = torch.where(better[:, None, None], reference.stacked_actions(), best_actions)
    next_backward = None if last else planner._backward(reference, problem)
    return reference, next_backward, best_objective, best_actions, nonfinite


def _line_iteration(
    planner: D3PPlanner,
    problem: PlanningProblem,
    obs: Tensor,
    obs_rep: Tensor,
    current: Trajectory | None,
    step_sizes: Tensor,
    grid: Tensor,
    current_actions: Tensor,
    current_objective: Tensor,
    chosen_step: Tensor,
    nonfinite: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """
    One iteration of the line search: a backward pass on the current plan, the forward pass for every
    ``Delta`` of the grid, and the best trial adopted if it is better; the unit that ``compile=True`` compiles.

    :param planner: The planner.
    :param problem: The planning problem.
    :param obs: ``x_0``, ``[B, n]``.
    :param obs_rep: ``x_0`` of every trial, ``[B * S, n]``.
    :param current: The current plan's trajectory, or ``None``: roll ``current_actions`` first.
    :param step_sizes: ``Delta`` per trial and step, ``[B * S, H]``.
    :param grid: The ``Delta`` grid, ``[S]``.
    :param current_actions: The current plans, ``[B, H, m]``.
    :param current_objective: Their objectives (non-finite ones as ``-inf``), ``[B]``.
    :param chosen_step: The ``Delta_0`` that gave each current plan (0: the initial plan), ``[B]``.
    :param nonfinite: ``[B]``: whether a non-finite objective was met so far.
    :return: The updated ``(current_actions, current_objective, chosen_step, nonfinite)``.
    """
    batch, s = obs.shape[0], planner.n_step_sizes
    if current is None:
        plan = current_actions
        current = problem.rollout(obs, planner.horizon, lambda h, _x: plan[:, h], planner._graph)
    backward = planner._backward(current, problem).repeat(s)
    trials = planner._forward(problem, obs_rep, _repeat_trajectory(current, s), backward, step_sizes, "auto")
    objective = trials.objective.detach()
    nonfinite = nonfinite | row_has_nonfinite(objective, batch)
    trial_actions = trials.stacked_actions().reshape(batch, s, planner.horizon, -1)
    plan, trial_objective, index = select_plan(trial_actions, objective.reshape(batch, s), True)
    trial_objective = safe_objective(trial_objective)
    adopt = trial_objective > current_objective if planner.never_worse else torch.isfinite(trial_objective)
    current_actions = torch.where(adopt[:, None, None], plan, current_actions)
    current_objective = torch.where(adopt, trial_objective, current_objective)
    chosen_step = torch.where(adopt, grid[index], chosen_step)
    return current_actions, current_objective, chosen_step, nonfinite


def _repeat_trajectory(trajectory: Trajectory, n: int) -> Trajectory:
    """A detached copy of a trajectory with every row repeated ``n`` times (states and actions only)."""

    def rep(tensors: list[Tensor]) -> list[Tensor]:
        return [t.detach().repeat_interleave(n, dim=0) for t in tensors]

    return Trajectory(
        states=rep(trajectory.states),
        actions=rep(trajectory.actions),
        terms=[],
        next_states=[],
        alive=rep(trajectory.alive),
        objective=trajectory.objective.detach().repeat_interleave(n, dim=0),
    )
