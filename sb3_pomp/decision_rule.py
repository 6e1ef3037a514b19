"""
The decision rule: the planning problem of an actor-critic agent and a learned model at decision time
(paper Sec. 4.2), shared by POMP's own planner (:class:`sb3_pomp.pomp.decision.PlannedDecision`) and the
planning wrapper for any SB3 actor-critic (:class:`sb3_pomp.PlannedAgent`).

It takes explicit inputs (the agent's parts, the model, gamma, the termination function, a temperature getter)
and holds its own typed settings (:class:`DecisionSettings`), apart from the planner's keyword arguments.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import torch as th

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization, normalize_obs, normalize_reward
from sb3_pomp.planning import PlanningProblem
from sb3_pomp.termination import TerminationFn

TERMINAL_ACTIONS = ("plan", "policy")
#: Where the objective carries the entropy bonus ``-alpha log pi``: in both modes (the authors' objective), in
#: data collection only (``deterministic=False``), or nowhere.
ENTROPY_BONUS_MODES = ("always", "collection", "never")
#: The default: the bonus in data collection (as the authors train), not in the evaluation decision.
DEFAULT_ENTROPY_BONUS = "collection"


@dataclass(frozen=True)
class DecisionSettings:
    """
    The decision rule's own settings (the planner's are its constructor's keyword arguments).

    :param conservative_coef: Weight ``c`` of the conservative term ``c * log pi(a_0 | x_0)`` at evaluation
        (``deterministic=True``; 0.1 in the authors' evaluation).
    :param entropy_bonus: Where to add ``-alpha log pi(a_h | x_h)`` to every step of the objective, with the
        agent's temperature: ``"always"`` (the authors' objective, both modes), ``"collection"`` (data
        collection, ``deterministic=False``, only) or ``"never"``; ``True`` / ``False`` (older models) mean
        ``"always"`` / ``"never"``. The default keeps it out of the evaluation decision: for one specific
        planned action the bonus pays for improbability under the policy (``docs/design.md``).
    :param uncertainty_coef: Weight ``beta >= 0`` of the penalty on the ensemble's disagreement along the plan
        (the paper's future work, Sec. 6; 0: off).
    :param terminal_action: ``"plan"`` (the paper): the critic scores the plan's own last action.
        ``"policy"``: it scores the policy's mean action there, ``V(x) = Q(x, pi(x))``.
    :param train_iterations: Data collection (``deterministic=False``): ``"uniform"`` draws the iteration count
        ``N_d`` in ``0 .. n_iterations`` per call as in the authors' code, an int fixes it, ``None`` keeps the
        planner's own.
    """

    conservative_coef: float = 0.1
    entropy_bonus: str = DEFAULT_ENTROPY_BONUS
    uncertainty_coef: float = 0.0
    terminal_action: str = "plan"
    train_iterations: str | int | None = "uniform"

    def __post_init__(self) -> None:
        if isinstance(self.entropy_bonus, bool):  # models saved when the setting was a bool
            object.__setattr__(self, "entropy_bonus", "always" if self.entropy_bonus else "never")
        if self.entropy_bonus not in ENTROPY_BONUS_MODES:
            raise ValueError(
                f"entropy_bonus must be one of {ENTROPY_BONUS_MODES} (or a bool), got {self.entropy_bonus!r}."
            )
        if not self.conservative_coef >= 0:
            raise ValueError(f"conservative_coef must be >= 0, got {self.conservative_coef}.")
        if not self.uncertainty_coef >= 0:
            raise ValueError(f"uncertainty_coef must be >= 0, got {self.uncertainty_coef}.")
        if self.terminal_action not in TERMINAL_ACTIONS:
            raise ValueError(f"terminal_action must be one of {TERMINAL_ACTIONS}, got {self.terminal_action!r}.")
        iterations = self.train_iterations
        valid_int = isinstance(iterations, int) and not isinstance(iterations, bool) and iterations >= 0
        if not (iterations is None or iterations == "uniform" or valid_int):
            raise ValueError(f"train_iterations must be 'uniform', an int >= 0 or None, got {iterations!r}.")

    def entropy_in(self, deterministic: bool) -> bool:
        """Whether the objective of a decision in this mode carries the entropy bonus."""
        return self.entropy_bonus == "always" or (self.entropy_bonus == "collection" and not deterministic)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The settings' names."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def of(
        cls, value: DecisionSettings | Mapping[str, Any] | None, base: DecisionSettings | None = None
    ) -> DecisionSettings:
        """
        The settings an argument ``decision=`` gives (POMP's and :class:`~sb3_pomp.PlannedAgent`'s alike).

        :param value: Settings as they are; a mapping of some fields, which replace those of ``base``; or ``None``
            (``base``).
        :param base: What a mapping changes and ``None`` keeps (default: ``DecisionSettings()``).
        :raises ValueError: For a name that is not a field (the message lists the fields).
        :raises TypeError: For anything else.
        """
        base = cls() if base is None else base
        if value is None:
            return base
        if isinstance(value, cls):
            return value
        if not isinstance(value, Mapping):
            raise TypeError(f"decision must be a DecisionSettings, a dict of its fields or None, got {value!r}.")
        unknown = sorted(set(value) - set(cls.names()))
        if unknown:
            raise ValueError(f"decision: unknown setting(s) {unknown}; the decision rule's are {list(cls.names())}.")
        return replace(base, **value)

    def as_dict(self) -> dict[str, Any]:
        """The fields by name (what files store; ``DecisionSettings(**d)`` rebuilds them)."""
        return {name: getattr(self, name) for name in self.names()}

    @classmethod
    def refuse_in(cls, planner_kwargs: Mapping[str, Any], where: str) -> None:
        """
        Refuse decision-rule settings among a planner's keyword arguments, saying where they go.

        :param planner_kwargs: The planner's keyword arguments.
        :param where: Who was given them, for the message (e.g. ``"POMP"``).
        :raises ValueError: When one of :meth:`names` is among them.
        """
        misplaced = [name for name in cls.names() if name in planner_kwargs]
        if misplaced:
            given = ", ".join(f"{name}={planner_kwargs[name]!r}" for name in misplaced)
            raise ValueError(
                f"{where}: {misplaced} belong to the decision rule, not to the planner: pass decision=dict({given}) "
                "(or a sb3_pomp.DecisionSettings) instead of putting them in the planner's keyword arguments."
            )

    @classmethod
    def split(cls, kwargs: Mapping[str, Any]) -> tuple[DecisionSettings, dict[str, Any]]:
        """
        Split keyword arguments that carry both kinds, as saved files before the ``decision`` argument did (POMP's
        ``planner_kwargs``), into the decision rule's settings and the planner's own arguments.

        :param kwargs: Decision-rule settings (:meth:`names`) and planner arguments.
        :return: ``(settings, planner_kwargs)``.
        """
        own = {k: v for k, v in kwargs.items() if k in cls.names()}
        return cls(**own), {k: v for k, v in kwargs.items() if k not in own}


@dataclass(frozen=True)
class AgentParts:
    """
    What the decision rule needs of an actor-critic agent, on observations as the agent sees them.

    :param proposal: ``(obs [B, n], deterministic) -> actions [B, m]`` in ``[-1, 1]``: the actor (its mean
        action when ``deterministic``).
    :param value: ``(obs [B, n], actions [B, m]) -> [B]``: the critic's state-action value.
    :param log_prob: ``(obs, actions) -> [B]``: the actor's log-density, finite on ``[-1, 1]^m``; ``None`` for
        deterministic actors (TD3), which then get neither the conservative term nor the entropy bonus.
    """

    proposal: Callable[[th.Tensor, bool], th.Tensor]
    value: Callable[[th.Tensor, th.Tensor], th.Tensor]
    log_prob: Callable[[th.Tensor, th.Tensor], th.Tensor] | None = None


class DecisionRule:
    """
    Builds the planning problem of one decision (Sec. 4.2): the model's elite mean as dynamics (over raw
    states), the agent's critic as terminal value, its actor as proposal, the conservative term at evaluation,
    the entropy bonus and, optionally, the uncertainty penalty.

    :param settings: The decision rule's settings.
    :param gamma: Discount factor.
    :param termination_fn: ``(obs, act, next_obs) -> bool`` on raw states, or ``None`` (never terminates).
    :param temperature: Returns the agent's current entropy temperature ``alpha`` (read at every decision).
    """

    def __init__(
        self,
        settings: DecisionSettings,
        gamma: float,
        termination_fn: TerminationFn | None,
        temperature: Callable[[], float],
    ) -> None:
        self.settings = settings
        self.gamma = float(gamma)
        self.termination_fn = termination_fn
        self.temperature = temperature

    def __repr__(self) -> str:
        return f"DecisionRule({self.settings}, gamma={self.gamma})"

    def problem(
        self,
        agent: AgentParts,
        dynamics: ProbabilisticEnsemble,
        deterministic: bool,
        normalization: Normalization | None = None,
    ) -> PlanningProblem:
        """
        The planning problem of the current model, critic and actor, over raw (unnormalised) states.

        :param agent: The agent's actor and critic.
        :param dynamics: The fitted ensemble (raw units).
        :param deterministic: Evaluation (the conservative term) or data-collection mode.
        :param normalization: ``VecNormalize`` statistics: the actor and the critic see normalised states and
            the objective sums normalised rewards, as in training (``None``: no normalisation).
        """
        settings = self.settings

        def proposal(obs: th.Tensor) -> th.Tensor:
            return agent.proposal(normalize_obs(normalization, obs), deterministic)

        def plan_value(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            return agent.value(normalize_obs(normalization, obs), actions)

        def policy_value(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            # V(x) = Q(x, pi(x)); `actions` enters with a zero weight so that the plan's last action gets a zero
            # gradient rather than none.
            policy_obs = normalize_obs(normalization, obs)
            return agent.value(policy_obs, agent.proposal(policy_obs, True)) + 0.0 * actions.sum(dim=-1)

        log_prob = None
        if agent.log_prob is not None:
            actor_log_prob = agent.log_prob

            def log_prob(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
                return actor_log_prob(normalize_obs(normalization, obs), actions)

        gaussian = log_prob is not None
        return PlanningProblem(
            dynamics=self._model_step(dynamics, normalization),
            terminal_value=plan_value if settings.terminal_action == "plan" else policy_value,
            proposal=proposal,
            gamma=self.gamma,
            termination=self.termination_fn,
            log_prob=log_prob,
            conservative_coef=settings.conservative_coef if deterministic and gaussian else 0.0,
            entropy_coef=float(self.temperature()) if settings.entropy_in(deterministic) and gaussian else 0.0,
            uncertainty_coef=settings.uncertainty_coef,
        )

    def _model_step(
        self, dynamics: ProbabilisticEnsemble, normalization: Normalization | None
    ) -> Callable[[th.Tensor, th.Tensor], tuple[th.Tensor, ...]]:
        """The elite mean (with its disagreement when the penalty is on), rewards in the critic's units."""
        step = (
            dynamics.step_elite_mean_with_disagreement
            if self.settings.uncertainty_coef > 0
            else dynamics.step_elite_mean
        )
        if normalization is None or normalization.reward_std is None:
            return step

        def normalized_step(obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
            next_obs, reward, *rest = step(obs, actions)
            return (next_obs, normalize_reward(normalization, reward), *rest)

        return normalized_step
