"""POMP: Policy Optimization with Model Planning (Algorithm 2 of the paper) as an SB3 off-policy algorithm."""

from __future__ import annotations

import io
import logging
import pathlib
import pickle
import zipfile
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_pomp.buffers import RealBufferView
from sb3_pomp.decision_rule import DecisionRule, DecisionSettings
from sb3_pomp.dmc import make_env
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization, agent_normalization, check_vec_normalize, refreshed_stats
from sb3_pomp.planning import make_planner
from sb3_pomp.pomp import persistence
from sb3_pomp.pomp.arguments import (
    check_hyperparameters,
    check_observation_space,
    model_buffer,
    model_settings,
    refuse_unsupported_sac_arguments,
    resolve_termination,
    resolve_update_rate,
    rollout_settings,
    termination_fn_for_agent,
    update_settings,
)
from sb3_pomp.pomp.decision import PlannedDecision
from sb3_pomp.pomp.guards import count_invalid_transitions, log_interrupted_learn
from sb3_pomp.pomp.learner import Learner, record_train_call
from sb3_pomp.pomp.model_pipeline import (
    ModelPipeline,
    RolloutLength,
    validate_rollout_length,
)
from sb3_pomp.pomp.policies import MlpPolicy, POMPPolicy, no_distribution_validation
from sb3_pomp.pomp.safety import atomic_write, check_model_zip, restore_rng_state
from sb3_pomp.pomp.temperature import Temperature
from sb3_pomp.termination import TerminationFn

SelfPOMP = TypeVar("SelfPOMP", bound="POMP")
logger = logging.getLogger(__name__)


class POMP(OffPolicyAlgorithm):
    """
    Policy Optimization with Model Planning (POMP) with the D3P planner.

    Paper: "Making Better Decision by Directly Planning in Continuous Control" (ICLR 2023), Algorithm 2.
    A probabilistic ensemble learns dynamics and reward from real data (retrained every ``model_train_freq``
    steps), branched model rollouts fill a model buffer, a SAC twin critic learns from batches mixing real
    and model data (``real_ratio`` real), the actor is trained with the MAAC pathwise loss through the model
    over ``horizon`` steps, and decisions are refined by a planner (D3P by default) at decision time.

    :param policy: The policy model to use (``"MlpPolicy"`` or a :class:`POMPPolicy` subclass).
    :param env: The environment to learn from (Box actions, flat Box observations), or its gymnasium id (``Dict``
        observations of Boxes are then flattened, and ``dm_control/`` ids work with the ``[dmc]`` extra).
    :param learning_rate: Actor, critic and temperature learning rate (3e-4 in the paper).
    :param buffer_size: Real replay buffer size.
    :param learning_starts: Random-action steps before the first model fit and update (5000, authors' code).
    :param batch_size: Critic minibatch size (256).
    :param tau: Soft update coefficient of the target critic.
    :param gamma: Discount factor.
    :param train_freq: Update the agent every ``train_freq`` steps (SB3 semantics: an int, ``(k, "step")`` or
        ``(k, "episode")``).
    :param n_policy_updates: N_p, critic updates and actor updates per environment step (of each env) collected
        (``None``: 10, unless ``gradient_steps`` is given; giving both is an error).
    :param action_noise: Action noise for exploration (usually ``None``).
    :param replay_buffer_class: Real replay buffer class (must keep ``next_observations``).
    :param replay_buffer_kwargs: Keyword arguments of the real replay buffer.
    :param ent_coef: Entropy temperature, ``"auto"`` / ``"auto_0.1"`` to learn it, or a float.
    :param target_update_interval: Target critic update interval in gradient steps.
    :param target_entropy: Target entropy for the automatic temperature (``"auto"``: -dim(A)).
    :param horizon: H, MAAC horizon of the actor loss (the planner has its own, default the same).
    :param real_ratio: Fraction of real data in critic batches (0.05).
    :param actor_batch_size: Real start states per MAAC actor update (``None``: ``batch_size``).
    :param actor_grad_clip_value: Clip actor gradients by value (5.0 in the authors' code, ``None`` to disable).
    :param actor_max_grad_norm: Also clip actor gradients by global norm (``None`` to disable).
    :param compile_updates: ``torch.compile`` the updates (:mod:`sb3_pomp.pomp.compilation`): ``True`` /
        ``"losses"``: the two losses; ``"update"``: each whole update as one graph, the fastest (Adam/AdamW
        optimisers); ``False`` (default): eager. Same results up to float rounding; a compiler failure raises.
    :param model_train_freq: Refit the dynamics ensemble every this many environment steps (250).
    :param n_ensemble: Ensemble members (7).
    :param n_elites: Elite members (5).
    :param model_hidden_sizes: Hidden layers of each member (4 x 200).
    :param model_learning_rate: Ensemble Adam learning rate (1e-3).
    :param model_batch_size: Ensemble minibatch size (256).
    :param model_holdout_ratio: Holdout fraction for early stopping and elites (0.2).
    :param model_max_holdout: Holdout cap (5000).
    :param model_max_epochs: Cap on epochs per refit (``None``: MBPO early stopping only).
    :param model_fit_steps: A fixed budget of gradient steps per refit after the first (the same cost at any
        buffer size; :class:`~sb3_pomp.model_trainer.EnsembleTrainer`'s ``steps_per_fit``); ``None``: MBPO's epochs.
    :param model_kwargs: Extra arguments of the ensemble and its trainer (split by name).
    :param rollout_batch_size: Number of branched model rollouts started at each refit (100k).
    :param rollout_length: Constant rollout length or ``(start_timestep, end_timestep, min_len, max_len)``.
    :param model_buffer_retain: How many refits' rollouts the model buffer keeps, first in first out (4 = MBPO's
        one epoch of 1000 steps at ``model_train_freq=250``).
    :param model_buffer_size: Explicit capacity in transitions (overrides ``model_buffer_retain``; FIFO).
    :param termination_fn: ``(obs, act, next_obs) -> bool`` tensor function (checked once at construction);
        ``"learned"``: a classifier refit with the model (:mod:`sb3_pomp.learned_termination`), saved with the
        agent; ``None`` (default): the env's written rule (:mod:`sb3_pomp.termination_lookup`), else ``"learned"``.
    :param planner: Decision-time planner name (``"d3p"``, the default, ``"cem"``, ``"mppi"``, ``"gradient"``,
        ``"random_shooting"``) or ``None`` to act with the policy alone (which makes POMP plain MAAC).
    :param planner_kwargs: Arguments of the planner (e.g. D3P's ``n_iterations``; saved).
    :param decision: The decision rule's settings (:class:`~sb3_pomp.decision_rule.DecisionSettings`, or a dict of
        its fields over the defaults: ``conservative_coef``, ``entropy_bonus``, ...; saved).
    :param nonfinite_obs: ``predict`` on NaN/inf observation rows: ``"fallback"`` (the policy acts on a sanitised
        observation, counted and warned) or ``"raise"`` (``ValueError``). See ``docs/reliability.md``.
    :param max_abs_transition_value: Real transitions holding NaN/inf or a larger absolute value are counted,
        warned about, and kept out of training (``None``: only NaN/inf).
    :param stats_window_size: Window size for the rollout logging.
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param policy_kwargs: Additional arguments to be passed to the policy on creation.
    :param verbose: Verbosity level: 0 no output, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param gradient_steps: SB3's ``gradient_steps`` (instead of ``n_policy_updates``): updates per ``train()``
        call; ``-1``: one per env transition collected; ``0``: no training. ``None`` (default): ``n_policy_updates``.
    :param optimize_memory_usage: Must stay ``False`` (SAC's argument; the model needs every next observation).
    :param n_steps: Must stay ``1`` (SAC's n-step returns; POMP's lookahead is ``horizon``).
    :param use_sde: Must stay ``False`` (the MAAC loss and the planner need the squashed Gaussian).
    :param sde_sample_freq: SAC's gSDE argument, without effect (``use_sde`` is always ``False``).
    :param use_sde_at_warmup: SAC's gSDE argument, without effect (``use_sde`` is always ``False``).
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: POMPPolicy

    def __init__(
        self,
        policy: str | type[POMPPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 5000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        n_policy_updates: int | None = None,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        horizon: int = 4,
        real_ratio: float = 0.05,
        actor_batch_size: int | None = None,
        actor_grad_clip_value: float | None = 5.0,
        actor_max_grad_norm: float | None = None,
        compile_updates: bool | str = False,
        model_train_freq: int = 250,
        n_ensemble: int = 7,
        n_elites: int = 5,
        model_hidden_sizes: tuple[int, ...] | list[int] = (200, 200, 200, 200),
        model_learning_rate: float = 1e-3,
        model_batch_size: int = 256,
        model_holdout_ratio: float = 0.2,
        model_max_holdout: int = 5000,
        model_max_epochs: int | None = None,
        model_fit_steps: int | None = None,
        model_kwargs: dict[str, Any] | None = None,
        rollout_batch_size: int = 100_000,
        rollout_length: RolloutLength = 1,
        model_buffer_retain: int = 4,
        model_buffer_size: int | None = None,
        termination_fn: TerminationFn | str | None = None,
        planner: str | None = "d3p",
        planner_kwargs: dict[str, Any] | None = None,
        decision: DecisionSettings | dict[str, Any] | None = None,
        nonfinite_obs: str = "fallback",
        max_abs_transition_value: float | None = 1e6,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        *,
        gradient_steps: int | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        _init_setup_model: bool = True,
    ) -> None:
        # SAC's arguments first: a refused one costs no env or network construction.
        refuse_unsupported_sac_arguments(
            optimize_memory_usage, n_steps, use_sde, replay_buffer_class, sde_sample_freq, use_sde_at_warmup
        )
        sb3_gradient_steps, n_policy_updates = resolve_update_rate(gradient_steps, n_policy_updates)
        if isinstance(env, str):  # SB3's gym.make, plus dm_control/ ids and flattened Dict observations
            if verbose >= 1:
                print(f"Creating environment from the given name '{env}'")
            env = make_env(env)
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            # -1: as many as env steps collected, which train() multiplies by n_policy_updates (POMP's N_p), or
            # SB3's gradient_steps as given (n_policy_updates is then None).
            gradient_steps=sb3_gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        # SAC's temperature and target, the MAAC actor's loss and clipping (read at every train() call).
        self.ent_coef, self.target_entropy = ent_coef, target_entropy
        self.target_update_interval = target_update_interval
        self.n_policy_updates, self.horizon, self.real_ratio = n_policy_updates, horizon, real_ratio
        self.actor_batch_size, self.compile_updates = actor_batch_size, compile_updates
        self.actor_grad_clip_value, self.actor_max_grad_norm = actor_grad_clip_value, actor_max_grad_norm
        # The model pipeline's: the ensemble and its refits, the model rollouts and buffer.
        self.model_train_freq, self.n_ensemble, self.n_elites = model_train_freq, n_ensemble, n_elites
        self.model_hidden_sizes, self.model_kwargs = tuple(model_hidden_sizes), dict(model_kwargs or {})
        self.model_learning_rate, self.model_batch_size = model_learning_rate, model_batch_size
        self.model_holdout_ratio, self.model_max_holdout = model_holdout_ratio, model_max_holdout
        self.model_max_epochs, self.model_fit_steps = model_max_epochs, model_fit_steps
        self.rollout_batch_size, self.rollout_length = rollout_batch_size, rollout_length
        self.model_buffer_retain, self.model_buffer_size = model_buffer_retain, model_buffer_size
        self.termination_fn = termination_fn
        self.planner, self.planner_kwargs = planner, dict(planner_kwargs or {})
        # Saved whole, so that a model keeps its objective if a default changes.
        self.decision = DecisionSettings.of(decision)
        self.nonfinite_obs = nonfinite_obs
        self.max_abs_transition_value = max_abs_transition_value
        # Agent timesteps (`_agent_timesteps`): env steps over all learn() calls, which SB3's num_timesteps is not
        # after `learn(reset_num_timesteps=True)`; the model schedule counts them (saved with the agent).
        self._timestep_offset = 0
        # Real transitions with NaN/inf or huge values seen (saved, logged under reliability/).
        self._n_invalid_transitions = 0
        # The VecNormalize statistics, saved for a load without an env (`_normalization`); None without VecNormalize.
        self._vec_normalize_stats: dict[str, Any] | None = None
        # Whether the termination rule is learned (saved; zips from before it existed load with their rule).
        self._learned_termination = False
        if _init_setup_model:
            self.termination_fn, self._learned_termination = resolve_termination(
                self.termination_fn, self.env, self._obs_dim, self._action_dim
            )
            self._setup_model()

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        vec_env = OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        check_observation_space(vec_env.observation_space)
        return vec_env

    def _setup_model(self) -> None:
        """SB3's setup (buffers, policy), then POMP's parts: the model pipeline, the learner, the decision rule."""
        check_hyperparameters(self)
        pipeline_state, learner_state = persistence.upgrade_saved_data(self.__dict__)
        self.rollout_length = validate_rollout_length(self.rollout_length)
        # Fused Adam (one kernel per step instead of one per parameter) unless the user chose otherwise.
        self.policy_kwargs = {"optimizer_kwargs": {"fused": True}, **self.policy_kwargs}
        settings = model_settings(self)
        self.policy_kwargs["model_settings"] = settings
        self.policy_kwargs["termination_kwargs"] = {} if self._learned_termination else None
        super()._setup_model()
        self.actor, self.critic, self.critic_target = self.policy.actor, self.policy.critic, self.policy.critic_target
        self.dynamics: ProbabilisticEnsemble = self.policy.dynamics
        self.model_buffer = model_buffer(self)  # MBPO's model pool: FIFO over the last model_buffer_retain refits
        self.model_pipeline = ModelPipeline(self.policy, self.model_buffer, settings)
        self.model_pipeline.load_state_dict(pipeline_state)
        temperature = Temperature(
            self.ent_coef, self.target_entropy, self._action_dim, self.lr_schedule(1), self.device
        )
        # SAC's attributes, under SAC's names (saved and loaded as SAC's).
        self.target_entropy = temperature.target_entropy
        self.log_ent_coef, self.ent_coef_optimizer = temperature.log_ent_coef, temperature.optimizer
        if temperature.fixed is not None:
            self.ent_coef_tensor = temperature.fixed
        self.learner = Learner(self.actor, self.critic, self.critic_target, temperature, self.compile_updates)
        self.learner.load_state_dict(learner_state)
        if self._learned_termination:
            self.termination_fn = self.policy.termination_model
        elif self.termination_fn is None and self.env is not None:  # a zip saved without a rule (before issue 33)
            self.termination_fn = termination_fn_for_agent(self.env)
        self.set_planner(self.planner, self.decision, **self.planner_kwargs)
        self.policy.nonfinite_obs = self.nonfinite_obs
        self.policy.normalization_source, self.policy.sb3_logger = self._normalization, self._sb3_logger

    def _sb3_logger(self) -> Logger | None:
        """The SB3 logger, ``None`` until ``learn`` sets it up (for the policy's and the planner's records)."""
        return getattr(self, "_logger", None)

    @property
    def _obs_dim(self) -> int:
        return int(self.observation_space.shape[0])  # type: ignore[index]

    @property
    def _action_dim(self) -> int:
        return int(self.action_space.shape[0])  # type: ignore[index]

    def set_planner(
        self, planner: str | None, decision: DecisionSettings | dict[str, Any] | None = None, **planner_kwargs: Any
    ) -> None:
        """
        Attach (or, with ``None``, detach) the decision-time planner used by ``predict`` and data collection.

        :param planner: Planner name or ``None``.
        :param decision: The decision rule's settings (:class:`~sb3_pomp.decision_rule.DecisionSettings`), or a dict
            of the fields to change in the current ones (``None``: keep them).
        :param planner_kwargs: The planner's own arguments (``horizon`` defaults to the agent's). The rule takes
            ``gamma`` and ``termination_fn`` as they are now: call ``set_planner`` again after changing them.
        :raises ValueError: For a decision-rule setting among ``planner_kwargs`` (it belongs in ``decision``).
        """
        DecisionSettings.refuse_in(planner_kwargs, "POMP.set_planner")
        self.planner, self.planner_kwargs = planner, dict(planner_kwargs)  # saved: see __init__
        self.decision = DecisionSettings.of(decision, self.decision)
        if planner is None:
            self.policy.planner = None
            return
        own_kwargs = {"horizon": int(self.horizon), **self.planner_kwargs}
        temperature = self.learner.temperature
        rule = DecisionRule(
            self.decision, self.gamma, self.termination_fn, temperature=lambda: float(temperature.value())
        )
        self.policy.planner = PlannedDecision(make_planner(planner, **own_kwargs), rule, self._sb3_logger)

    def _normalization(self) -> Normalization | None:
        """The ``VecNormalize`` statistics in use now (:func:`~sb3_pomp.normalization.agent_normalization`)."""
        return agent_normalization(self._vec_normalize_env, self.env, self._vec_normalize_stats, self.device)

    # ------------------------------------------------------------------ learning (Algorithm 2)
    def learn(
        self: SelfPOMP,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "POMP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPOMP:
        """SB3's ``learn``; interrupted (Ctrl-C, an error), it leaves a usable agent (docs/reliability.md)."""
        try:
            return super().learn(
                total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
            )
        except BaseException as error:
            # A Ctrl-C can land between env.step() and storing that step's transition, leaving the env one step
            # ahead of `_last_obs`: the next learn() resets the env, so that no stored transition joins two
            # unrelated states. An interrupted model fit restores the previous model.
            self._last_obs = None  # type: ignore[assignment]
            log_interrupted_learn(self.num_timesteps, error)
            raise

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> Any:
        if reset_num_timesteps:
            # SB3 restarts num_timesteps at 0 (rl_zoo3's `-i` does this): keep the model schedule's position.
            self._timestep_offset += int(self.num_timesteps)
        pending_rng = self.__dict__.pop("_pending_rng_state", None)
        if pending_rng is not None:  # after load(): continue the saved run's random streams (docs/reliability.md)
            restore_rng_state(pending_rng, self.action_space)
        check_vec_normalize(self._vec_normalize_env, self._vec_normalize_stats, self.observation_space.shape)
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    @property
    def _agent_timesteps(self) -> int:
        """Environment steps over the agent's whole life (all learn() calls), for the model schedule."""
        return int(self._timestep_offset) + int(self.num_timesteps)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        limit, n_so_far = self.max_abs_transition_value, self._n_invalid_transitions
        n_bad = count_invalid_transitions(
            self._last_obs, buffer_action, new_obs, reward, dones, infos, limit, n_so_far, self.num_timesteps
        )
        if n_bad:
            self._n_invalid_transitions += n_bad
            if getattr(self, "_logger", None) is not None:
                self.logger.record("reliability/n_invalid_transitions", self._n_invalid_transitions)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        One POMP training phase (Algorithm 2, lines 5-15): refit the model and regenerate the model data when
        due, then N_p critic and actor updates per env step collected.
        """
        # Train mode for the updates, as SAC's train(); the model rollouts switch to eval mode themselves.
        self.policy.set_training_mode(True)
        self._vec_normalize_stats = refreshed_stats(self._vec_normalize_env, self.env, self._vec_normalize_stats, True)
        normalization = self._normalization()  # fixed during one call: the env does not step meanwhile
        # NaN from a blown-up model state must reach the learner's finite check, not raise in torch.
        with no_distribution_validation():
            if self.model_pipeline.fit_due(self._agent_timesteps, self.model_train_freq):
                self.train_dynamics()
                self.generate_model_rollouts()  # a new refit's block; the oldest goes beyond model_buffer_retain
            elif self.model_buffer.size() == 0:
                # E.g. right after load() without load_model_buffer(): regenerate it from the restored model.
                self.generate_model_rollouts()
            self._update_learning_rate(self.learner.optimizers())
            # POMP's mode: N_p updates per env step collected; SB3's gradient_steps mode: as given.
            n_updates = int(gradient_steps) * (1 if self.n_policy_updates is None else int(self.n_policy_updates))
            real = self._real_view()
            critic_batches = self.model_pipeline.critic_batches(real, rollout_settings(self), n_updates, normalization)
            actor_batch = int(self.actor_batch_size or self.batch_size)
            actor_starts = real.sample(actor_batch * n_updates).observations.split(actor_batch)
            with self.dynamics.frozen_elites():
                update = self.learner.update_function(
                    self.dynamics,
                    self.termination_fn,
                    normalization,
                    update_settings(self),
                    self.target_update_interval,
                )
                losses = self.learner.train_call(critic_batches, actor_starts, update, self._agent_timesteps)
        self._n_updates = record_train_call(self.logger, losses, self._n_updates, self.learner.n_skipped_calls)
        if losses is not None:
            self.logger.record("model/buffer_size", self.model_buffer.size())

    def train_dynamics(self) -> EnsembleFitInfo:
        """Refit the ensemble (and a learned termination rule) on the whole real buffer (Algorithm 2, lines 5-9)."""
        return self.model_pipeline.refit(
            self._real_view(), self._agent_timesteps, int(self.horizon), self.termination_fn, self.logger
        )

    def generate_model_rollouts(self) -> int:
        """Branched model rollouts into the model buffer (Algorithm 2, line 10); returns the transitions added."""
        return self.model_pipeline.generate_rollouts(
            self._real_view(),
            rollout_settings(self),
            self._agent_timesteps,
            self.termination_fn,
            self._normalization(),
            self.logger,
        )

    def _real_view(self) -> RealBufferView:
        assert isinstance(self.replay_buffer, ReplayBuffer)
        return RealBufferView(self.replay_buffer, self.device, max_abs=self.max_abs_transition_value)

    # ------------------------------------------------------------------ saving and loading
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *persistence.excluded_save_params(self._learned_termination)]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return persistence.torch_save_params(self.policy, self.learner.temperature.learned)

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``, written atomically (a temporary file, then ``os.replace``), with the process-wide RNG
        states so that a resumed run continues the same random streams."""
        self._vec_normalize_stats = refreshed_stats(self._vec_normalize_env, self.env, self._vec_normalize_stats, False)
        parts = {"_model_pipeline_state": self.model_pipeline.state_dict(), "_learner_state": self.learner.state_dict()}
        extras = persistence.saved_extras(
            self.__dict__.get("_pending_rng_state"), self.action_space, self.policy, parts
        )
        self.__dict__.update(extras)
        try:
            atomic_write(path, "zip", lambda file: super(POMP, self).save(file, exclude=exclude, include=include))
        finally:
            for key in extras:
                self.__dict__.pop(key, None)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfPOMP],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        resume_rng: bool | None = None,
        **kwargs: Any,
    ) -> SelfPOMP:
        """
        SB3's ``load`` with clear errors (a ``ValueError`` naming the file for a truncated or corrupted zip and for
        one saved by another algorithm) and an exact resume of the random streams.

        :param resume_rng: Restore the RNG states saved in the zip at the next ``learn()`` (so that
            ``learn(N); save; load; learn(M)`` draws what ``learn(N + M)`` draws). ``None`` (default): restore
            unless a ``seed`` is passed, which then wins.
        :param kwargs: As in SB3 (attributes to change, e.g. ``learning_starts=0``).
        """
        check_model_zip(path)
        try:
            model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, KeyError) as error:
            raise ValueError(f"POMP.load: could not load {path}: {error}") from error
        persistence.keep_saved_rng_state(model, ("seed" not in kwargs) if resume_rng is None else resume_rng)
        return model

    def get_parameters(self) -> dict[str, dict]:
        """SB3's ``get_parameters`` with floating-point tensors only in the policy's state dict; the integer state
        (the ensemble's ``elites``, batch-norm counters) travels in the zip's data (``policy.state_dict()`` has all)."""
        params = super().get_parameters()
        params["policy"] = persistence.float_state(params["policy"])
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, for :meth:`get_parameters`' float-only state dicts as well as full ones; the
        integer entries missing from a state dict come from the zip's data, else keep their current values."""
        integer_state = self.__dict__.pop("_policy_integer_state", None)  # set by load() from the zip's data
        params = persistence.parameters_to_set(self.policy, load_path_or_dict, integer_state, device)
        super().set_parameters(params, exact_match=exact_match, device=device)

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """SB3's ``save_replay_buffer``, written atomically (the model buffer: :meth:`save_model_buffer`)."""
        assert self.replay_buffer is not None, "The replay buffer is not defined"
        atomic_write(path, "pkl", lambda file: save_to_pkl(file, self.replay_buffer, self.verbose))

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``; a truncated or corrupted file, or a buffer of other spaces, raises a
        ``ValueError`` naming the file and leaves the current buffer in place."""
        self.replay_buffer = persistence.load_checked_replay_buffer(
            path, self.verbose, self.observation_space, self._action_dim, self.device
        )

    def save_model_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save the model buffer (the retained refits' rollouts) atomically, so that a resumed run samples the same
        critic batches as an uninterrupted one. Without it a loaded agent regenerates the buffer from its model at
        its next training step, holding one refit's rollouts until ``model_buffer_retain`` refits refill it."""
        persistence.save_model_buffer(self.model_buffer, path)

    def load_model_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Restore a model buffer written by :meth:`save_model_buffer` (a ``ValueError`` for other settings)."""
        persistence.load_model_buffer(self.model_buffer, path)
