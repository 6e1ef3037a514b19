"""
Decision-time planning on top of any trained SB3 actor-critic (SAC, TD3, sb3-contrib TQC and CrossQ, POMP).

The paper's Fig. 4 study plans with D3P over a fixed policy and a learned model. :class:`PlannedAgent` does
that for any off-policy SB3 agent with a Q-function critic: the proposal is the agent's actor, the terminal
value its critic (min over the twin critics; the mean of the kept quantiles for TQC), the model a
:class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` that the user passes or that is fitted on the agent's
replay buffer. ``predict`` has SB3's signature, so ``evaluate_policy`` and zoo-style loops take it as is.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_pomp import planned_files
from sb3_pomp.buffers import RealBufferView, TransitionBatch
from sb3_pomp.decision_rule import DEFAULT_ENTROPY_BONUS, AgentParts, DecisionRule, DecisionSettings
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.learned_termination import LearnedTermination, TerminationFitInfo, TerminationTrainer
from sb3_pomp.model_settings import ModelSettings
from sb3_pomp.model_trainer import EnsembleFitInfo, EnsembleTrainer
from sb3_pomp.planned_files import SAVE_FORMAT
from sb3_pomp.planning import D3P_PAPER_SETTINGS, BasePlanner, PlanningProblem, PlanResult, make_planner
from sb3_pomp.pomp.losses import min_q
from sb3_pomp.pomp.policies import squashed_gaussian_log_prob
from sb3_pomp.termination import is_learned_termination
from sb3_pomp.termination_lookup import env_id_of, termination_fn_for_env

logger = logging.getLogger(__name__)

#: Fewest valid transitions an ensemble is fitted on (a holdout of 20% must still mean something).
MIN_TRANSITIONS = 1000

#: D3P's settings in a :class:`PlannedAgent` unless ``planner_kwargs`` sets them: the paper's 10 iterations x 64
#: step sizes x 0.025 clip. On fixed SAC policies with models fitted on their earlier data (docs/results.md,
#: issue 12) they raised the real return of every policy, where the constructor's fast default (3 x 4 x 0.25/3,
#: chosen on POMP's own agents, whose model is fitted on the policy's latest data) lowered the best one's by 800.
PLANNED_D3P_DEFAULTS: dict[str, Any] = dict(D3P_PAPER_SETTINGS)

#: The decision rule's settings of a :class:`PlannedAgent` where ``decision`` does not set them: the rule's defaults,
#: with the planner's own iteration count in data collection (``train_iterations=None``: there is no training loop).
PLANNED_DECISION = DecisionSettings(entropy_bonus=DEFAULT_ENTROPY_BONUS, train_iterations=None)

#: What D3P ran with in files saved before :data:`PLANNED_D3P_DEFAULTS` (the constructor's defaults then), for
#: the keys their ``planner_kwargs`` did not set: an old file plans as it did (and benchmark rows recorded then).
PLANNED_D3P_DEFAULTS_BEFORE = {"n_iterations": 3, "n_step_sizes": 4, "step_clip": 0.25 / 3}


def _agent_kind(agent: BaseAlgorithm) -> str:
    """``"tqc"``, ``"deterministic"`` (TD3/DDPG actors) or ``"gaussian"`` (SAC, CrossQ, POMP)."""
    policy = getattr(agent, "policy", None)
    actor, critic = getattr(policy, "actor", None), getattr(policy, "critic", None)
    if actor is None or critic is None:
        raise ValueError(
            f"PlannedAgent needs an agent with an actor and a Q-function critic Q(s, a) (SAC, TD3, TQC, CrossQ, "
            f"POMP); {type(agent).__name__} has none (PPO and A2C learn a state value V(s), which cannot score an "
            "action sequence)."
        )
    if hasattr(critic, "quantiles_total"):
        return "tqc"
    if hasattr(actor, "get_action_dist_params"):
        if getattr(actor, "use_sde", False):
            raise ValueError("PlannedAgent: gSDE actors (use_sde=True) are not supported; train with use_sde=False.")
        return "gaussian"
    return "deterministic"


def _default_planner_kwargs(agent: BaseAlgorithm, planner: str) -> dict[str, Any]:
    """
    The planner's settings where ``planner_kwargs`` does not set them: a POMP agent's own (with the same
    planner, so that the wrapper plans as its ``predict`` does, on a model refit on its own latest data), else
    for D3P the paper's (:data:`PLANNED_D3P_DEFAULTS`), else the planner's constructor defaults.
    """
    own_planner, own_kwargs = getattr(agent, "planner", None), getattr(agent, "planner_kwargs", None)
    if own_planner == planner and isinstance(own_kwargs, dict):  # POMP
        return {k: v for k, v in own_kwargs.items() if k != "horizon"}
    return dict(PLANNED_D3P_DEFAULTS) if planner == "d3p" else {}


def _check_spaces(agent: BaseAlgorithm) -> None:
    if not isinstance(agent.action_space, spaces.Box):
        raise ValueError(
            f"PlannedAgent plans continuous actions: the agent's action space is {agent.action_space}, not a Box."
        )
    if not isinstance(agent.observation_space, spaces.Box) or len(agent.observation_space.shape) != 1:
        raise ValueError(
            f"PlannedAgent needs flat Box observations (the model predicts them); got {agent.observation_space}."
        )
    if agent.get_vec_normalize_env() is not None:
        raise ValueError(
            "PlannedAgent: the agent was trained with VecNormalize; its replay buffer holds raw observations while "
            "its policy sees normalised ones, so a model fitted on the buffer would not match the policy."
        )


def transitions_from_buffer(
    buffer: ReplayBuffer, device: th.device | str = "cpu", n_transitions: int | None = None
) -> TransitionBatch:
    """
    The valid transitions of an SB3 replay buffer, in the order they were stored.

    :param buffer: An SB3 :class:`ReplayBuffer` (``optimize_memory_usage=False``).
    :param device: Device of the returned tensors.
    :param n_transitions: Keep only the first ``n_transitions`` (the paper's "model fitted on the first k
        transitions"); ``None`` keeps them all.
    :return: The transitions (non-finite or absurd rows left out).
    """
    if buffer.full:
        raise ValueError(
            "PlannedAgent: the replay buffer has wrapped around, so it no longer holds the first transitions."
        )
    data = RealBufferView(buffer, device, max_abs=1e6).all()
    if n_transitions is not None:
        data = TransitionBatch(*(t[:n_transitions] for t in data))
    return data


def _lookup_termination(agent: BaseAlgorithm, env: Any) -> tuple[Callable | None, str | None]:
    """The written rule of ``env`` (or of the agent's env) and the env's id."""
    from sb3_pomp.dmc import make_env

    source = env if env is not None else agent.get_env()
    if source is None:
        raise ValueError(
            "PlannedAgent needs the env (or its id) to look up the termination function of the model rollouts: "
            "pass env='Hopper-v5' (or termination_fn=fn)."
        )
    if not isinstance(source, str):
        return termination_fn_for_env(source), env_id_of(source)
    made = make_env(source, render_mode=None)
    try:
        return termination_fn_for_env(made), source
    finally:
        made.close()


def _termination_rule(
    agent: BaseAlgorithm, choice: Any, env: Any
) -> tuple[Callable, LearnedTermination | None, str | None]:
    """
    A :class:`PlannedAgent`'s termination rule: the given one (checked), a learned one, a POMP agent's own, or
    the env's written rule, else a learned one (logged).

    :return: ``(the rule, the learned rule when it is learned, the env's id)``.
    """
    obs_dim, action_dim = int(agent.observation_space.shape[0]), int(agent.action_space.shape[0])
    env_id = env if isinstance(env, str) else None
    if isinstance(choice, LearnedTermination):  # a saved learned rule (load)
        learned = choice.to(agent.device)
        return learned, learned, env_id
    if is_learned_termination(choice, obs_dim, action_dim):
        learned = LearnedTermination(obs_dim, action_dim).to(agent.device)
        return learned, learned, env_id
    if choice is not None:
        return choice, None, env_id
    own = getattr(agent, "termination_fn", None)
    if own is not None and hasattr(agent.policy, "dynamics"):  # a POMP agent plans with its own rule
        source = env if env is not None else agent.get_env()
        return own, None, source if isinstance(source, str) else env_id_of(source)
    rule, env_id = _lookup_termination(agent, env)
    if rule is not None:
        return rule, None, env_id
    logger.warning(
        "PlannedAgent: no termination rule is known for %s: learning one from the transitions' terminations "
        "(termination_fn='learned'; pass termination_fn=fn to use your own).",
        env_id,
    )
    learned = LearnedTermination(obs_dim, action_dim).to(agent.device)
    return learned, learned, env_id


def agent_transitions(
    agent: BaseAlgorithm,
    transitions: Any,
    n_transitions: int | None,
    device: th.device,
    needs_terminations: bool,
) -> TransitionBatch:
    """
    The transitions a :class:`PlannedAgent` fits its model on: ``transitions`` (an SB3 ``ReplayBuffer`` or arrays
    ``(obs, actions, rewards, next_obs[, terminated])``), or the agent's own replay buffer when ``None``.

    :param agent: The agent (its spaces; its replay buffer).
    :param transitions: What to fit on (see :class:`PlannedAgent`).
    :param n_transitions: Keep the first ``n_transitions`` only.
    :param device: Device of the returned tensors.
    :param needs_terminations: A learned termination rule is fitted too: arrays must hold ``terminated``.
    """
    obs_dim, action_dim = int(agent.observation_space.shape[0]), int(agent.action_space.shape[0])
    if transitions is None:
        transitions = getattr(agent, "replay_buffer", None)
        if transitions is None or transitions.size() == 0:
            raise ValueError(
                "PlannedAgent: the agent's replay buffer is empty (a loaded agent has none): load it with "
                "agent.load_replay_buffer(path), or pass transitions= or a fitted dynamics=."
            )
    if isinstance(transitions, ReplayBuffer):
        return transitions_from_buffer(transitions, device, n_transitions)
    if len(transitions) == 4 and needs_terminations:
        raise ValueError(
            "PlannedAgent: a learned termination rule needs the terminations: pass transitions=(obs, actions, "
            "rewards, next_obs, terminated) (true terminations, not time-limit truncations), a ReplayBuffer, "
            "or termination_fn=fn."
        )
    obs, actions, rewards, next_obs = (th.as_tensor(np.asarray(x), dtype=th.float32) for x in transitions[:4])
    terminated = (
        th.as_tensor(np.asarray(transitions[4]), dtype=th.float32).reshape(-1)
        if len(transitions) > 4
        else th.zeros(obs.shape[0])
    )
    if obs.shape[-1] != obs_dim or actions.shape[-1] != action_dim:
        raise ValueError(
            f"PlannedAgent: transitions hold {obs.shape[-1]}-dim observations and {actions.shape[-1]}-dim "
            f"actions, the agent has {obs_dim} and {action_dim}."
        )
    batch = TransitionBatch(obs, actions, rewards.reshape(-1), next_obs, terminated)
    if n_transitions is not None:
        batch = TransitionBatch(*(t[:n_transitions] for t in batch))
    return TransitionBatch(*(t.to(device) for t in batch))


class PlannedAgent:
    """
    A trained SB3 actor-critic that plans its actions with a learned model (D3P by default).

    :param agent: The trained agent: SB3 ``SAC``, ``TD3``, sb3-contrib ``TQC``, ``CrossQ``, or ``POMP``.
    :param dynamics: A fitted :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble`; ``None`` uses a POMP
        agent's own ensemble, or fits a new one on ``transitions`` (default: the agent's replay buffer).
    :param planner: Planner name (``"d3p"``, ``"cem"``, ``"mppi"``, ``"gradient"``, ``"random_shooting"``).
    :param planner_kwargs: Passed to the planner (e.g. ``n_iterations``, ``n_step_sizes``,
        ``max_improvement``, ``budget``, ``compile``); ``horizon`` defaults to ``horizon``. For D3P the keys it
        does not set take the paper's settings (:data:`PLANNED_D3P_DEFAULTS`: 10 iterations x 64 step sizes x
        0.025 clip), not the constructor's faster default: on a fixed agent whose model may be off the policy's
        data the fast default lowered a strong policy's return, the paper's settings did not beyond noise
        (``docs/results.md``). A POMP agent's own planner settings come first (the
        wrapper plans as its ``predict``). Pass ``dict(n_iterations=3, n_step_sizes=4,
        step_clip=0.25 / 3)`` for the fast settings, ``compile=True`` for 1.7-2.4x faster decisions.
    :param model_kwargs: :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` arguments for a fitted model
        (``n_members``, ``n_elites``, ``hidden_sizes``) and :class:`~sb3_pomp.model_trainer.EnsembleTrainer`
        arguments for its fits (``max_epochs``, ``learning_rate``, ...), mixed.
    :param horizon: Plan length H (the critic scores the last step). ``None``: a POMP agent's ``horizon``,
        else 3 (the paper's Hopper value).
    :param decision: The decision rule's settings (:class:`~sb3_pomp.decision_rule.DecisionSettings`, as POMP's
        ``decision``), or a dict of the fields to change in :data:`PLANNED_DECISION` (the defaults here:
        ``conservative_coef`` 0.1 at evaluation as in the authors' code, ``entropy_bonus="collection"`` with the
        agent's own temperature, no uncertainty penalty, ``terminal_action="plan"``; ``train_iterations`` does
        not apply: the planner's ``n_iterations`` holds). Deterministic actors (TD3) have no log-density: they get
        neither the conservative term nor the entropy bonus (a log line says so).
    :param env: The env (or its id) the agent acts in: gives the termination function of the model
        rollouts. ``None``: the agent's env.
    :param termination_fn: Explicit ``(obs, act, next_obs) -> bool`` function (overrides the lookup; checked on a
        small batch); ``"learned"``: a :class:`~sb3_pomp.learned_termination.LearnedTermination` fitted with the
        model on the transitions' terminations. ``None``: a POMP agent's own rule (written or learned), else the
        env's written rule, else ``"learned"`` (logged).
    :param transitions: What to fit the model on when ``dynamics`` is ``None``: an SB3 ``ReplayBuffer`` or
        ``(obs, actions, rewards, next_obs)`` arrays with actions in the agent's ``[-1, 1]`` space
        (``(obs, actions, rewards, next_obs, terminated)`` for a learned termination rule).
    :param n_transitions: Fit on the first ``n_transitions`` only.
    :param min_transitions: Refuse to fit on fewer valid transitions than this.
    :param progress_bar: Show the model fit's epochs with a progress bar.
    :param seed: Seed of the model fit's split and minibatch orders (``None``: torch's global RNG).
    """

    def __init__(
        self,
        agent: BaseAlgorithm,
        dynamics: ProbabilisticEnsemble | None = None,
        *,
        planner: str = "d3p",
        planner_kwargs: dict[str, Any] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        horizon: int | None = None,
        decision: DecisionSettings | dict[str, Any] | None = None,
        env: Any = None,
        termination_fn: Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor] | str | None = None,
        transitions: ReplayBuffer | tuple[Any, ...] | None = None,
        n_transitions: int | None = None,
        min_transitions: int = MIN_TRANSITIONS,
        progress_bar: bool = True,
        seed: int | None = None,
    ) -> None:
        _check_spaces(agent)
        self.kind = _agent_kind(agent)
        self.agent = agent
        self.agent_path: str | None = None
        self.device = agent.device
        self.obs_dim = int(agent.observation_space.shape[0])
        self.action_dim = int(agent.action_space.shape[0])
        self.horizon = int(horizon if horizon is not None else getattr(agent, "horizon", 3))
        self.planner_name = planner
        self.planner_kwargs = {**_default_planner_kwargs(agent, planner), **(planner_kwargs or {})}
        self.model_kwargs = dict(model_kwargs or {})
        #: The fitted model's settings (``model_kwargs`` over the defaults), as POMP's.
        self.model_settings = ModelSettings().replace(
            {k: v for k, v in self.model_kwargs.items() if k not in ("obs_dim", "action_dim")}
        )
        DecisionSettings.refuse_in(planner_kwargs or {}, "PlannedAgent")
        settings = DecisionSettings.of(decision, PLANNED_DECISION)
        if self.kind == "deterministic" and (settings.conservative_coef or settings.entropy_bonus != "never"):
            logger.info(
                "PlannedAgent: %s has a deterministic actor (no log-density): the conservative term and the entropy "
                "bonus are off.",
                type(agent).__name__,
            )
            settings = dataclasses.replace(settings, conservative_coef=0.0, entropy_bonus="never")
        #: The termination rule, and the learned one when it is learned (fitted with the model by
        #: :meth:`fit_dynamics`).
        self.termination_fn, self.termination_model, self.env_id = _termination_rule(agent, termination_fn, env)
        self.rule = DecisionRule(settings, float(agent.gamma), self.termination_fn, temperature=self._temperature)
        self.planner: BasePlanner = make_planner(planner, **{"horizon": self.horizon, **self.planner_kwargs})
        self.fit_info: EnsembleFitInfo | None = None
        #: The trainer of the last fit of :attr:`dynamics` (set one of that model to refit it with its settings and
        #: optimiser state; ``None``: :meth:`fit_dynamics` makes one from ``model_kwargs``).
        self.dynamics_trainer: EnsembleTrainer | None = None
        self.n_fallback_total = 0
        if dynamics is None and getattr(agent.policy, "dynamics", None) is not None and transitions is None:
            dynamics = agent.policy.dynamics  # a POMP agent plans with its own model
        if dynamics is None:
            self.fit_dynamics(transitions, n_transitions, min_transitions, progress_bar, seed)
        else:
            self._set_dynamics(dynamics)
            if self.termination_model is not None and not bool(self.termination_model.active):
                self.fit_termination(self._fit_data(transitions, n_transitions))

    @property
    def decision(self) -> DecisionSettings:
        """The decision rule's settings (the planner's are ``planner_kwargs``), as POMP's ``decision``."""
        return self.rule.settings

    # ------------------------------------------------------------------ set-up
    def _new_ensemble(self) -> ProbabilisticEnsemble:
        return self.model_settings.ensemble(self.obs_dim, self.action_dim).to(self.device)

    def _trainer_for(self, ensemble: ProbabilisticEnsemble) -> EnsembleTrainer:
        """
        The trainer that fits ``ensemble``: :attr:`dynamics_trainer` or a POMP agent's own when it trains that
        model, else a new one with the training arguments of ``model_kwargs``.
        """
        own = getattr(getattr(self.agent, "model_pipeline", None), "trainer", None)  # a POMP agent's
        for trainer in (self.dynamics_trainer, own):
            if trainer is not None and trainer.ensemble is ensemble:
                return trainer
        return self.model_settings.trainer(ensemble)

    def _set_dynamics(self, dynamics: ProbabilisticEnsemble) -> None:
        if (dynamics.obs_dim, dynamics.action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(
                f"PlannedAgent: the model predicts {dynamics.obs_dim}-dim observations from {dynamics.action_dim}-dim "
                f"actions, the agent has {self.obs_dim} and {self.action_dim}: not a model of this agent's env."
            )
        if not dynamics.is_fitted:
            raise ValueError("PlannedAgent: the dynamics model has never been fitted; fit it (or pass dynamics=None).")
        self.dynamics = dynamics.to(self.device)

    def fit_dynamics(
        self,
        transitions: ReplayBuffer | tuple[Any, Any, Any, Any] | None = None,
        n_transitions: int | None = None,
        min_transitions: int = MIN_TRANSITIONS,
        progress_bar: bool = True,
        seed: int | None = None,
    ) -> EnsembleFitInfo:
        """
        Fit the ensemble (MBPO's early-stopping rule) on ``transitions`` (default: the agent's replay buffer).

        :return: What the fit did (epochs, holdout MSE, elites, seconds).
        """
        data = self._fit_data(transitions, n_transitions)
        n = int(data.observations.shape[0])
        if n < min_transitions:
            raise ValueError(
                f"PlannedAgent: {n} valid transitions to fit the model on, fewer than min_transitions={min_transitions}"
                ". Load the agent's replay buffer (agent.load_replay_buffer(...); the zoo saves it with "
                "--save-replay-buffer) or pass transitions=."
            )
        ensemble = getattr(self, "dynamics", None)
        ensemble = self._new_ensemble() if ensemble is None else ensemble
        trainer = self._trainer_for(ensemble)
        generator = th.Generator().manual_seed(seed) if seed is not None else None
        bar = _EpochBar(n) if progress_bar else None
        try:
            info = trainer.fit(
                data.observations,
                data.actions,
                data.rewards,
                data.next_observations,
                generator=generator,
                epoch_callback=bar.update if bar else None,
            )
        finally:
            if bar:
                bar.close()
        if not ensemble.is_fitted:
            raise RuntimeError(f"PlannedAgent: the model fit failed: {info.message}")
        self.fit_info = info
        self._set_dynamics(ensemble)
        self.dynamics_trainer = trainer
        if self.termination_model is not None:
            self.fit_termination(data, generator)
        logger.info(
            "PlannedAgent: model fitted on %d transitions in %d epochs (%.1f s), holdout MSE %.4g",
            n,
            info.epochs,
            info.seconds,
            info.holdout_mse,
        )
        return info

    def fit_termination(self, data: TransitionBatch, generator: th.Generator | None = None) -> TerminationFitInfo:
        """Fit the learned termination rule on ``data``'s true terminations (a warning when there are too few)."""
        assert self.termination_model is not None
        info = TerminationTrainer(self.termination_model).fit(data.next_observations, data.dones > 0.5, generator)
        if not info.trained:
            logger.warning("PlannedAgent: learned termination: %s.", info.message)
        self.termination_fit_info = info
        return info

    def _fit_data(self, transitions: Any, n_transitions: int | None) -> TransitionBatch:
        return agent_transitions(
            self.agent, transitions, n_transitions, self.device, self.termination_model is not None
        )

    # ------------------------------------------------------------------ the planning problem
    def _temperature(self) -> float:
        log_ent_coef = getattr(self.agent, "log_ent_coef", None)
        if log_ent_coef is not None:
            return float(th.exp(log_ent_coef.detach()).reshape(-1)[0])
        ent_coef = getattr(self.agent, "ent_coef_tensor", None)
        return float(ent_coef) if ent_coef is not None else 0.0

    def terminal_value(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The agent's own state-action value ``[B]``: min over twin critics; TQC: mean of the kept quantiles."""
        critic = self.agent.policy.critic
        if self.kind == "tqc":
            quantiles = critic(obs, actions).reshape(obs.shape[0], -1)
            n_kept = critic.quantiles_total - self.agent.top_quantiles_to_drop_per_net * critic.n_critics
            return th.sort(quantiles, dim=1).values[:, :n_kept].mean(dim=1)
        return min_q(critic, obs, actions)

    def agent_parts(self) -> AgentParts:
        """The decision rule's view of the agent: its actor (and log-density, for Gaussian actors), its critic."""
        actor = self.agent.policy.actor
        if self.kind == "deterministic":
            return AgentParts(proposal=lambda obs, _deterministic: actor(obs), value=self.terminal_value)
        return AgentParts(
            proposal=lambda obs, deterministic: actor(obs, deterministic=deterministic),
            value=self.terminal_value,
            log_prob=lambda obs, actions: squashed_gaussian_log_prob(actor, obs, actions),
        )

    def problem(self, deterministic: bool) -> PlanningProblem:
        """The planning problem of the current model, critic and actor (the agent's decision rule)."""
        return self.rule.problem(self.agent_parts(), self.dynamics, deterministic)

    def plan(self, obs: th.Tensor, deterministic: bool = True) -> PlanResult:
        """Plan from a batch of observations ``[B, n]`` (a tensor on the agent's device)."""
        self.agent.policy.set_training_mode(False)
        with self.dynamics.frozen_elites():
            result = self.planner.plan(obs, self.problem(deterministic), deterministic=deterministic)
        n_fallback = int(result.n_fallback)
        if n_fallback:
            self.n_fallback_total += n_fallback
            logger.warning(
                "PlannedAgent: %d observation(s) fell back to the policy action (non-finite plan).", n_fallback
            )
        return result

    # ------------------------------------------------------------------ SB3 interface
    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The planned action for an observation (or a batch), with SB3's ``predict`` signature and shapes.

        :param observation: ``[n]`` or ``[B, n]``.
        :param state: Unused (no recurrent state); returned as is.
        :param episode_start: Unused.
        :param deterministic: Evaluation mode: the policy's mean plan, the conservative term, argmax over the
            planner's candidates. Otherwise a sampled initial plan and the planner's stochastic selection.
        :return: The action in the env's units, and ``state``.
        """
        policy = self.agent.policy
        obs, vectorized = policy.obs_to_tensor(observation)
        actions = self.plan(obs.float(), deterministic=deterministic).first_action.detach().cpu().numpy()
        actions = actions.reshape((-1, *self.agent.action_space.shape))
        if policy.squash_output:
            actions = policy.unscale_action(actions)
        actions = np.clip(actions, self.agent.action_space.low, self.agent.action_space.high)
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, state

    @property
    def observation_space(self) -> spaces.Space:
        return self.agent.observation_space

    @property
    def action_space(self) -> spaces.Space:
        return self.agent.action_space

    def get_env(self) -> Any:
        return self.agent.get_env()

    # ------------------------------------------------------------------ persistence
    def _settings(self) -> dict[str, Any]:
        return {
            "format": SAVE_FORMAT,
            "agent_class": f"{type(self.agent).__module__}:{type(self.agent).__qualname__}",
            "agent_path": self.agent_path,
            "planner": self.planner_name,
            "planner_kwargs": self.planner_kwargs,
            "planner_defaults": "paper",  # planner_kwargs are complete (files without this key: see load)
            "model_kwargs": self.model_kwargs,
            "horizon": self.horizon,
            "decision": self.decision.as_dict(),
            "env_id": self.env_id,
            "ensemble": planned_files.ensemble_config(self.dynamics),
            "learned_termination": None if self.termination_model is None else self.termination_model.config(),
            "trainer": self._trainer_for(self.dynamics).config(),
        }

    def save(self, path: str | pathlib.Path, agent_path: str | pathlib.Path | None = None) -> None:
        """
        Save the fitted model and the planning settings in one zip.

        The agent is referenced by the path of its zip (``agent_path``, or the one it was loaded from by
        :meth:`load`); without one, the agent itself is stored inside the file. A learned termination rule is
        saved with the model; a custom ``termination_fn`` is not (pass it again to :meth:`load`).

        :param path: Target file (``.zip`` is appended when missing).
        :param agent_path: The agent's own zip, to reference instead of embedding the agent.
        """
        path = pathlib.Path(path)
        if path.suffix != ".zip":
            path = path.with_suffix(".zip")
        if agent_path is not None:
            self.agent_path = str(pathlib.Path(agent_path).resolve())
        embedded = self.agent if self.agent_path is None else None
        planned_files.write(path, self._settings(), self.dynamics, self.termination_model, embedded)

    @classmethod
    def load(
        cls,
        path: str | pathlib.Path,
        agent: BaseAlgorithm | None = None,
        device: th.device | str = "auto",
        **kwargs: Any,
    ) -> PlannedAgent:
        """
        Load a :meth:`save`'d planner: the fitted model, the settings, and the agent (from ``agent`` if given,
        else from the referenced or embedded zip).

        :param kwargs: Overrides of the saved settings (e.g. ``planner_kwargs``, ``termination_fn``, ``env``;
            ``decision=dict(...)`` changes the fields it names in the saved decision settings).
        """
        file = planned_files.read(path)
        settings = file.settings
        if agent is None:
            agent = planned_files.load_agent(file, path, device)
        ensemble, model = planned_files.saved_model(file)
        options = {
            key: settings[key]
            for key in ("planner", "planner_kwargs", "model_kwargs", "horizon", "decision")
            if key in settings
        }
        options["env"] = settings["env_id"]
        if settings.get("learned_termination") is not None and file.termination_state is not None:
            learned = LearnedTermination(**settings["learned_termination"])
            learned.load_state_dict(file.termination_state)
            options["termination_fn"] = learned
        if options.get("planner", "d3p") == "d3p" and "planner_defaults" not in settings:
            # Saved before PLANNED_D3P_DEFAULTS: D3P as it ran then.
            options["planner_kwargs"] = {**PLANNED_D3P_DEFAULTS_BEFORE, **options.get("planner_kwargs", {})}
        decision = kwargs.pop("decision", None)  # a dict changes some of the saved settings, as in set_planner
        if decision is not None:
            saved = DecisionSettings.of(options.get("decision"), PLANNED_DECISION)
            options["decision"] = DecisionSettings.of(decision, saved)
        options.update(kwargs)
        planned = cls(agent, ensemble.to(agent.device), **options)
        planned.agent_path = settings["agent_path"]
        planned.dynamics_trainer = model.trainer(planned.dynamics)
        return planned


class _EpochBar:
    """A tqdm bar over the model fit's epochs (their number is set by early stopping, so the bar counts up)."""

    def __init__(self, n_transitions: int) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(desc=f"fitting the model on {n_transitions} transitions", unit="epoch")

    def update(self, epoch: int, holdout_mse: float) -> None:
        self.bar.set_postfix(holdout_mse=f"{holdout_mse:.4g}")
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
