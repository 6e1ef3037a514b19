"""The planning problem shared by every planner, and the result every planner returns."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from sb3_pomp.rollout import ModelRollout, discounted_sum, split_step
from sb3_pomp.rollout import rollout as model_rollout
from sb3_pomp.termination import TerminationFn

#: ``(obs, act) -> (next_obs, reward)``, or ``(next_obs, reward, disagreement)`` with an uncertainty penalty.
DynamicsFn = Callable[[Tensor, Tensor], tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]]
ValueFn = Callable[[Tensor, Tensor], Tensor]
ProposalFn = Callable[[Tensor], Tensor]
LogProbFn = Callable[[Tensor, Tensor], Tensor]
ActionFn = Callable[[int, Tensor], Tensor]


@dataclass
class PlanResult:
    """
    What a planner returns for a batch of ``B`` observations.

    :param actions: The chosen plans, shape ``[B, H, m]``, inside ``[-1, 1]``.
    :param objective: The planning objective of ``actions`` as computed while planning, shape ``[B]``.
    :param initial_objective: The objective of the initial plan (the proposal's plan), shape ``[B]``.
    :param n_fallback: Number of observations (0-dim ``long`` tensor) that fell back to the proposal's
        first action because a model, critic or proposal output was non-finite.
    :param diagnostics: Extra per-observation (``[B]``) or scalar (0-dim) tensors, e.g. ``improvement``,
        ``step_size``, ``model_evals``, ``fallback``.
    """

    actions: Tensor
    objective: Tensor
    initial_objective: Tensor
    n_fallback: Tensor
    diagnostics: dict[str, Tensor] = field(default_factory=dict)

    @property
    def first_action(self) -> Tensor:
        """The action to execute now, shape ``[B, m]``."""
        return self.actions[:, 0]


@dataclass
class Trajectory:
    """
    One rolled-out plan, kept step by step so that planners can take per-step vector-Jacobian products.

    :param states: ``x_0 .. x_{H-1}``, each ``[B, n]``.
    :param actions: ``a_0 .. a_{H-1}``, each ``[B, m]``.
    :param terms: The per-step objective terms (reward plus bonuses, minus the uncertainty penalty, for
        ``h < H-1``; terminal value plus bonuses at ``h = H-1``), unmasked and undiscounted, each ``[B]``.
    :param next_states: The dynamics outputs ``f(x_h, a_h)`` for ``h < H-1``, each ``[B, n]`` (kept with
        their graph so that ``f_x`` and ``f_a`` products can be taken).
    :param alive: ``m_0 .. m_{H-1}``, float masks ``[B]``: 1 while no termination happened before step h.
    :param objective: The discounted, masked sum of the terms, ``[B]``; NaN where a state reached before a
        termination is non-finite.
    """

    states: list[Tensor]
    actions: list[Tensor]
    terms: list[Tensor]
    next_states: list[Tensor]
    alive: list[Tensor]
    objective: Tensor

    def stacked_actions(self) -> Tensor:
        """The plan as one ``[B, H, m]`` tensor (detached)."""
        return torch.stack([a.detach() for a in self.actions], dim=1)


class PlanningProblem:
    """
    The finite-horizon planning objective of POMP/D3P.

    For a plan ``a_0 .. a_{H-1}`` from ``x_0``, with ``x_{h+1} = f(x_h, a_h)``::

        J = sum_{h < H-1} gamma^h m_h (r(x_h, a_h) - uncertainty_coef * u(x_h, a_h) + e_h)
            + gamma^{H-1} m_{H-1} (Q(x_{H-1}, a_{H-1}) + e_{H-1})
            + conservative_coef * log_prob(x_0, a_0)

    where ``m_h`` is 1 until a transition before step ``h`` terminated (the terminal transition's own reward
    still counts; later rewards and the terminal value are masked out) and ``e_h = -entropy_coef *
    log_prob(x_h, a_h)`` is the entropy bonus of the authors' training-mode objective (off by default).
    The conservative term (Sec. 4.2 of the paper) is only added when ``conservative_coef != 0``.
    ``u(x_h, a_h) >= 0`` is the model's disagreement on the transition of step ``h`` (e.g. the spread of the
    ensemble's elites, :meth:`sb3_pomp.dynamics.ProbabilisticEnsemble.step_elite_mean_with_disagreement`):
    the uncertainty-aware planning that the paper leaves to future work (Sec. 6). The penalty is off by
    default (``uncertainty_coef = 0``); it is part of the step's term, so gradient planners (D3P's per-step
    vector-Jacobian products included) differentiate through it, and it steers the plan away from where the
    model is unsure. The terminal step has no transition, hence no penalty.

    :param dynamics: ``(obs [B, n], act [B, m]) -> (next_obs [B, n], reward [B])``, differentiable; with
        ``uncertainty_coef > 0`` it must return ``(next_obs [B, n], reward [B], disagreement [B])``.
    :param terminal_value: ``(obs [B, n], act [B, m]) -> value [B]`` (the critic at the last step).
        ``[B, 1]`` outputs are accepted and flattened.
    :param proposal: ``obs [B, n] -> act [B, m]`` in ``[-1, 1]`` (the policy; its outputs are clamped to
        ``[-1, 1]``). It may be stochastic; it is called once per step of the initial rollout.
    :param gamma: Discount factor.
    :param termination: Optional ``(obs, act, next_obs) -> bool [B]``; treated as non-differentiable.
    :param log_prob: Optional ``(obs, act) -> [B]`` log-density of the policy, needed by the conservative
        term and the entropy bonus. It must stay finite on the closed box ``[-1, 1]^m`` (clip inside it
        if it inverts a tanh), otherwise the observation falls back to the proposal.
    :param conservative_coef: Weight ``c`` of the conservative term ``c * log_prob(x_0, a_0)``.
    :param entropy_coef: Weight ``alpha`` of the per-step entropy bonus ``-alpha * log_prob(x_h, a_h)``.
    :param uncertainty_coef: Weight ``beta >= 0`` of the per-step uncertainty penalty
        ``-beta * u(x_h, a_h)`` (``0``: off, and the dynamics returns the usual 2-tuple).
    """

    def __init__(
        self,
        dynamics: DynamicsFn,
        terminal_value: ValueFn,
        proposal: ProposalFn,
        gamma: float = 0.99,
        termination: TerminationFn | None = None,
        log_prob: LogProbFn | None = None,
        conservative_coef: float = 0.0,
        entropy_coef: float = 0.0,
        uncertainty_coef: float = 0.0,
    ) -> None:
        if (conservative_coef != 0.0 or entropy_coef != 0.0) and log_prob is None:
            raise ValueError("conservative_coef and entropy_coef need a log_prob function")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        if not uncertainty_coef >= 0.0:  # also rejects NaN
            raise ValueError(f"uncertainty_coef must be >= 0, got {uncertainty_coef}")
        self.dynamics = dynamics
        self.terminal_value = terminal_value
        self.proposal = proposal
        self.gamma = float(gamma)
        self.termination = termination
        self.log_prob = log_prob
        self.conservative_coef = float(conservative_coef)
        self.entropy_coef = float(entropy_coef)
        self.uncertainty_coef = float(uncertainty_coef)

    def propose(self, obs: Tensor) -> Tensor:
        """One proposal action per row, clamped to ``[-1, 1]``."""
        return self.proposal(obs).clamp(-1.0, 1.0)

    def model_step(self, obs: Tensor, act: Tensor) -> tuple[Tensor, ...]:
        """
        The dynamics' transition out of ``(x_h, a_h)``: ``(next_obs, reward)``, and the disagreement as a third
        value when the uncertainty penalty is on (a clear error if the dynamics does not return it).
        """
        out = self.dynamics(obs, act)
        if self.uncertainty_coef != 0.0 and len(out) != 3:
            raise ValueError(
                f"uncertainty_coef={self.uncertainty_coef} > 0 needs a dynamics that returns the disagreement "
                f"too, (next_obs, reward, disagreement), e.g. ProbabilisticEnsemble.step_elite_mean_with_disagreement;"
                f" got {len(out)} values"
            )
        return out

    def term(self, step: int, horizon: int, model: ModelRollout) -> Tensor:
        """
        The objective term of step ``h`` of a rollout, unmasked and undiscounted, ``[B]`` (see
        :meth:`step_term`).

        :param step: The step index ``h``.
        :param horizon: The plan length ``H``.
        :param model: The rollout (:func:`sb3_pomp.rollout.rollout`) the term is read from.
        """
        transition = step < horizon - 1
        return self.step_term(
            step,
            horizon,
            model.states[step],
            model.actions[step],
            model.rewards[step] if transition else None,
            model.disagreements[step] if transition and self.uncertainty_coef != 0.0 else None,
        )

    def step_term(
        self, step: int, horizon: int, obs: Tensor, act: Tensor, reward: Tensor | None, disagreement: Tensor | None
    ) -> Tensor:
        """
        The objective term of step ``h``, unmasked and undiscounted, ``[B]``: the one definition of the summand
        of ``J``.

        Before the last step: the reward, minus ``uncertainty_coef`` times the dynamics' disagreement when the
        penalty is on; at the last step the terminal value; plus the bonuses (entropy at every step, the
        conservative term at step 0).

        :param step: The step index ``h``.
        :param horizon: The plan length ``H``.
        :param obs: ``x_h``, ``[B, n]``.
        :param act: ``a_h``, ``[B, m]``.
        :param reward: The dynamics' reward ``r(x_h, a_h)``, ``[B]`` (unused at the last step).
        :param disagreement: The dynamics' disagreement ``u(x_h, a_h)``, ``[B]`` (needed before the last step
            when the penalty is on).
        """
        batch = obs.shape[0]
        if step < horizon - 1:
            assert reward is not None
            term = reward
            if self.uncertainty_coef != 0.0:
                assert disagreement is not None
                term = term - self.uncertainty_coef * disagreement
        else:
            term = self.terminal_value(obs, act).reshape(batch)
        if self.entropy_coef != 0.0 or (step == 0 and self.conservative_coef != 0.0):
            assert self.log_prob is not None
            log_p = self.log_prob(obs, act).reshape(batch)
            if self.entropy_coef != 0.0:
                term = term - self.entropy_coef * log_p
            if step == 0 and self.conservative_coef != 0.0:
                term = term + self.conservative_coef * log_p
        return term

    def step_outputs(self, step: int, horizon: int, obs: Tensor, act: Tensor) -> tuple[Tensor, Tensor | None]:
        """
        Step ``h`` of a plan evaluated afresh from ``(x_h, a_h)``: its objective term (:meth:`step_term`) and,
        before the last step, the next state ``x_{h+1} = f(x_h, a_h)``. A pure function of ``(x_h, a_h)``, so
        that ``torch.func.vjp`` can differentiate it (D3P's ``backward="func"``).

        :param step: The step index ``h``.
        :param horizon: The plan length ``H``.
        :param obs: ``x_h``, ``[B, n]``.
        :param act: ``a_h``, ``[B, m]``.
        :return: ``(term [B], next_obs [B, n])``; ``next_obs`` is ``None`` at the last step (the critic's).
        """
        if step == horizon - 1:
            return self.step_term(step, horizon, obs, act, None, None), None
        next_obs, reward, disagreement = split_step(self.model_step(obs, act), obs.shape[0])
        return self.step_term(step, horizon, obs, act, reward, disagreement), next_obs

    def rollout(self, obs: Tensor, horizon: int, action_fn: ActionFn, graph: str = "auto") -> Trajectory:
        """
        Roll a plan through the model, step by step (with :func:`sb3_pomp.rollout.rollout`).

        :param obs: ``x_0``, shape ``[B, n]``.
        :param horizon: ``H >= 1``.
        :param action_fn: ``(h, x_h) -> a_h``; called once per step, in order.
        :param graph: ``"auto"``: whatever graph the current grad mode builds. ``"per_step"``: every ``x_h``
            and ``a_h`` is a fresh leaf that requires grad (the graph is cut between steps), so that
            ``terms[h]`` and ``next_states[h]`` hold exactly the local graph of step ``h`` and
            vector-Jacobian products give ``r_x, r_a, f_x, f_a`` products. ``"actions"``: every ``a_h`` is a
            fresh leaf that requires grad and the states keep their graph through the whole trajectory.
        :return: The trajectory.
        """
        model = model_rollout(obs, horizon, action_fn, self.model_step, self.termination, graph=graph)
        terms = [self.term(h, horizon, model) for h in range(horizon)]
        objective = discounted_sum(terms, model.alive, self.gamma)
        # A non-finite model state on the live part of the plan makes the objective non-finite too, even where
        # the reward and value happen to stay finite: the plan cannot be trusted.
        states_ok = torch.ones(obs.shape[0], dtype=torch.bool, device=obs.device)
        for h, next_x in enumerate(model.next_states):
            states_ok = states_ok & (torch.isfinite(next_x.detach()).all(dim=-1) | (model.alive[h] == 0))
        objective = torch.where(states_ok, objective, torch.full_like(objective, math.nan))
        return Trajectory(model.states, model.actions, terms, model.next_states, model.alive, objective)

    def evaluate(self, obs: Tensor, actions: Tensor) -> Tensor:
        """
        The planning objective of given plans.

        :param obs: ``x_0``, shape ``[B, n]``.
        :param actions: Plans, shape ``[B, H, m]`` (not clamped here).
        :return: The objective, shape ``[B]``.
        """
        return self.rollout(obs, actions.shape[1], lambda h, _x: actions[:, h]).objective

    def proposal_plan(self, obs: Tensor, horizon: int, graph: str = "auto") -> Trajectory:
        """
        The proposal's plan: the proposal rolled through the dynamics for ``horizon`` steps.

        :param obs: ``x_0``, shape ``[B, n]``.
        :param horizon: ``H``.
        :param graph: See :meth:`rollout`.
        :return: The trajectory (its actions are detached from the proposal's parameters).
        """

        def action_fn(_h: int, x: Tensor) -> Tensor:
            with torch.no_grad():
                return self.propose(x.detach())

        return self.rollout(obs, horizon, action_fn, graph)
