"""
The one model-rollout routine: a policy or a plan rolled through the learned model.

Three parts of POMP roll actions through the model, each with the graph it needs (in the spirit of
mbrl-lib's ``ModelEnv``, written once here):

* POMP's branched rollouts into the model buffer (Algorithm 2, line 10): no graph, every action also steps the
  model, and rows that terminate (or come out non-finite) leave the batch (``compact=True``);
* the MAAC pathwise actor loss (Sec. 3, ``J_pi``): the whole graph, the last action is scored by the critic,
  so ``H`` actions make ``H - 1`` transitions;
* the planning objective of every planner (Sec. 4, :class:`sb3_pomp.planning.PlanningProblem`): the same
  ``H - 1`` transitions, with the graph cut between steps (``graph="per_step"``) for D3P's per-step
  vector-Jacobian products, or kept through the actions (``graph="actions"``) for gradient planners.

Terminations are masked the same way everywhere: the transition that terminates still counts, everything after
it is masked out (``alive``), and :func:`discounted_sum` masks with ``where`` so that values reached after a
termination (even NaN) never leak into an objective or its gradient.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch as th

from sb3_pomp.termination import TerminationFn

#: ``(obs [B, n], act [B, m]) -> (next_obs [B, n], reward [B])``, or ``(next_obs, reward, disagreement [B])``.
ModelStepFn = Callable[[th.Tensor, th.Tensor], tuple[th.Tensor, ...]]
#: ``(h, x_h) -> a_h``, or ``(h, x_h) -> (a_h, log_prob_h)`` for a policy that reports its log-probabilities.
ActFn = Callable[[int, th.Tensor], "th.Tensor | tuple[th.Tensor, th.Tensor]"]

GRAPH_MODES = ("auto", "per_step", "actions")


@dataclass
class ModelRollout:
    """
    What :func:`rollout` returns, step by step (lists indexed by ``h``).

    :param states: ``x_0 .. x_{T-1}`` as the actions saw them (fresh leaves under ``graph="per_step"``).
    :param actions: ``a_0 .. a_{T-1}`` (fresh leaves under ``graph="per_step"`` and ``"actions"``).
    :param log_probs: The log-probabilities the act function returned with its actions (empty if it returned
        actions only).
    :param next_states: The model's ``f(x_h, a_h)`` for every stepped ``h`` (with their graph).
    :param rewards: The model's rewards ``r(x_h, a_h)``, ``[B_h]``.
    :param disagreements: The model's disagreements, when its step function returns them (else empty).
    :param dones: Whether transition ``h`` terminated, bool ``[B_h]`` (all False without a termination function).
    :param alive: Float masks ``m_0 .. m_{T-1}``: 1 while no transition before step ``h`` terminated (all ones
        with ``compact=True``, where such rows leave the batch instead).
    :param valid: With ``compact=True``: the rows of transition ``h`` whose next state and reward are finite
        (the others are dropped); else empty.
    """

    states: list[th.Tensor] = field(default_factory=list)
    actions: list[th.Tensor] = field(default_factory=list)
    log_probs: list[th.Tensor] = field(default_factory=list)
    next_states: list[th.Tensor] = field(default_factory=list)
    rewards: list[th.Tensor] = field(default_factory=list)
    disagreements: list[th.Tensor] = field(default_factory=list)
    dones: list[th.Tensor] = field(default_factory=list)
    alive: list[th.Tensor] = field(default_factory=list)
    valid: list[th.Tensor] = field(default_factory=list)


def split_step(stepped: tuple[th.Tensor, ...], batch: int) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
    """
    The parts of a model step's output (see :data:`ModelStepFn`).

    :param stepped: ``(next_obs, reward)`` or ``(next_obs, reward, disagreement)``.
    :param batch: The number of rows ``B``.
    :return: ``next_obs [B, n]``, ``reward [B]`` and ``disagreement [B]`` (``None`` when the step has none).
    """
    disagreement = stepped[2].reshape(batch) if len(stepped) > 2 else None
    return stepped[0], stepped[1].reshape(batch), disagreement


def rollout(
    obs: th.Tensor,
    n_actions: int,
    act: ActFn,
    model_step: ModelStepFn,
    termination_fn: TerminationFn | None = None,
    *,
    n_transitions: int | None = None,
    graph: str = "auto",
    compact: bool = False,
) -> ModelRollout:
    """
    Roll ``n_actions`` actions through the model from ``obs``.

    :param obs: Start states ``x_0``, ``[B, n]``.
    :param n_actions: ``T``, the number of actions (the plan length ``H`` for plans and the MAAC loss).
    :param act: ``(h, x_h) -> a_h`` or ``(h, x_h) -> (a_h, log_prob_h)``; called once per step, in order.
    :param model_step: The model's transition function (see :data:`ModelStepFn`).
    :param termination_fn: ``(obs, act, next_obs) -> bool [B]`` on detached tensors (not differentiated), or
        ``None``: never terminates.
    :param n_transitions: How many of the actions step the model: ``T - 1`` by default (the last action is
        scored by a critic, not stepped), ``T`` for branched rollouts.
    :param graph: ``"auto"``: whatever the current grad mode builds. ``"per_step"``: every ``x_h`` and ``a_h``
        is a fresh leaf that requires grad (the graph is cut between steps, so each step's outputs hold exactly
        that step's local graph). ``"actions"``: every ``a_h`` is a fresh leaf, the states keep their graph.
    :param compact: Rows whose transition terminated or came out non-finite leave the batch (branched
        rollouts); the rollout stops early when none is left.
    :return: The rollout.
    """
    if graph not in GRAPH_MODES:
        raise ValueError(f"unknown graph mode {graph!r}, expected one of {GRAPH_MODES}")
    n_transitions = n_actions - 1 if n_transitions is None else n_transitions
    out = ModelRollout()
    x = obs
    alive = th.ones(obs.shape[0], dtype=obs.dtype, device=obs.device)
    for h in range(n_actions):
        a = act(h, x)
        if isinstance(a, tuple):
            a, log_prob = a
            out.log_probs.append(log_prob)
        if graph == "per_step":
            x = x.detach().requires_grad_(True)
        if graph != "auto":
            a = a.detach().requires_grad_(True)
        out.states.append(x)
        out.actions.append(a)
        out.alive.append(alive)
        if h >= n_transitions:
            continue
        batch = x.shape[0]
        next_x, reward, disagreement = split_step(model_step(x, a), batch)
        if disagreement is not None:
            out.disagreements.append(disagreement)
        if termination_fn is not None:
            done = termination_fn(x.detach(), a.detach(), next_x.detach()).reshape(batch).to(th.bool)
        else:
            done = th.zeros(batch, dtype=th.bool, device=x.device)
        out.next_states.append(next_x)
        out.rewards.append(reward)
        out.dones.append(done)
        if compact:
            finite = th.isfinite(next_x).all(dim=1) & th.isfinite(reward)
            out.valid.append(finite)
            keep = finite & ~done
            if h == n_transitions - 1 or not bool(keep.any()):
                break
            x = next_x[keep]
            alive = alive[keep]
        else:
            alive = alive * (~done).to(alive.dtype)
            x = next_x
    return out


def discounted_sum(terms: Sequence[th.Tensor], alive: Sequence[th.Tensor], gamma: float) -> th.Tensor:
    """
    ``sum_h gamma^h m_h term_h``, masked with ``where`` so that terms after a termination are ignored even when
    they are non-finite (and pass no gradient).

    :param terms: Per-step terms, each ``[B]``.
    :param alive: The masks ``m_h`` of :class:`ModelRollout` (at least as many as ``terms``).
    :param gamma: Discount factor.
    :return: ``[B]``.
    """
    total = terms[0]  # m_0 = 1: nothing has terminated before the first step
    for h in range(1, len(terms)):
        total = total + (gamma**h) * th.where(alive[h] > 0, terms[h], 0.0)
    return total
