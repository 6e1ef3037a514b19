"""POMP: Policy Optimization with Model Planning (Algorithm 2 of the paper) as an SB3 off-policy algorithm."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import get_parameters_by_name, polyak_update
from stable_baselines3.common.vec_env import VecEnv

from sb3_pomp.buffers import ModelReplayBuffer, TransitionBatch
from sb3_pomp.decision_rule import DEFAULT_ENTROPY_BONUS, DecisionRule, DecisionSettings
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization, VecNormalizeSupport
from sb3_pomp.planning import make_planner
from sb3_pomp.pomp.adam import AdamSettings, AdamTensors
from sb3_pomp.pomp.arguments import (
    check_hyperparameters,
    check_observation_space,
    dynamics_kwargs,
    env_id_of,
    refuse_unsupported_sac_arguments,
    resolve_update_rate,
    termination_fn_for_agent,
)
from sb3_pomp.pomp.compilation import CompiledUpdate, compile_scope, update_losses
from sb3_pomp.pomp.decision import PlannedDecision
from sb3_pomp.pomp.guards import POMPGuards
from sb3_pomp.pomp.losses import maac_actor_loss, sac_critic_loss
from sb3_pomp.pomp.model_data import (
    ModelData,
    RolloutLength,
    model_buffer_capacity,
    validate_rollout_length,
)
from sb3_pomp.pomp.persistence import POMPPersistence
from sb3_pomp.pomp.policies import MlpPolicy, POMPPolicy, no_distribution_validation
from sb3_pomp.pomp.safety import TensorSnapshot, all_finite
from sb3_pomp.pomp.temperature import EntropyTemperature
from sb3_pomp.pomp.update import (
    UpdateLosses,
    UpdateNetworks,
    UpdateSettings,
    UpdateTensors,
    pomp_update,
    soft_update,
)
from sb3_pomp.termination import TerminationFn, is_learned_termination
from sb3_pomp.termination_lookup import termination_fn_for_env

SelfPOMP = TypeVar("SelfPOMP", bound="POMP")
logger = logging.getLogger(__name__)

#: ``(step, critic batch, actor start states) -> logged values``: one update of a ``train()`` call.
UpdateFn = Callable[[int, TransitionBatch, th.Tensor], UpdateLosses]


class POMP(ModelData, EntropyTemperature, POMPGuards, POMPPersistence, VecNormalizeSupport):
    """
    Policy Optimization with Model Planning (POMP) with the D3P planner.

    Paper: "Making Better Decision by Directly Planning in Continuous Control" (ICLR 2023), Algorithm 2.
    A probabilistic ensemble learns dynamics and reward from real data (retrained every ``model_train_freq``
    steps), branched model rollouts fill a model buffer, a SAC twin critic learns from batches mixing real
    and model data (``real_ratio`` real), the actor is trained with the MAAC pathwise loss through the model
    over ``horizon`` steps, and decisions are refined by a planner (D3P by default) at decision time.

    :param policy: The policy model to use (``"MlpPolicy"`` or a :class:`POMPPolicy` subclass).
    :param env: The environment to learn from (Box actions, flat Box observations).
    :param learning_rate: Actor, critic and temperature learning rate (3e-4 in the paper).
    :param buffer_size: Real replay buffer size.
    :param learning_starts: Random-action warm-up steps before the first model fit and update
        (5000 in the authors' code).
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
    :param compile_updates: Compile the updates with ``torch.compile``: ``True`` (or ``"losses"``) compiles the
        critic loss and the MAAC actor loss (forward and backward); ``"update"`` compiles each whole update (both
        losses, their gradients, gradient clipping, the Adam steps of critic, actor and temperature, the target
        update) into one graph, the fastest (needs Adam or AdamW optimisers, the default). Either way a one-off
        compilation at the first update, then faster training (measured in ``docs/results.md``), same results as
        eager mode up to float rounding (eager random streams). Needs a C++ compiler on CPU (Triton on CUDA); a
        failure raises an error, never a silent fallback. ``False`` (the default): eager.
    :param model_train_freq: Refit the dynamics ensemble every this many environment steps (250).
    :param n_ensemble: Ensemble members (7).
    :param n_elites: Elite members (5).
    :param model_hidden_sizes: Hidden layers of each member (4 x 200).
    :param model_learning_rate: Ensemble Adam learning rate (1e-3).
    :param model_batch_size: Ensemble minibatch size (256).
    :param model_holdout_ratio: Holdout fraction for early stopping and elites (0.2).
    :param model_max_holdout: Holdout cap (5000).
    :param model_max_epochs: Cap on epochs per refit (``None``: MBPO early stopping only).
    :param model_fit_steps: A fixed budget of gradient steps per refit (minibatches drawn from the whole real
        buffer, holdout checks every 100 steps with MBPO's snapshots and patience), so that a refit costs the
        same at any buffer size; the first fit still uses MBPO's epochs. ``None`` (default): MBPO's epoch rule
        at every refit (:class:`~sb3_pomp.model_trainer.EnsembleTrainer`'s ``steps_per_fit``).
    :param model_kwargs: Extra arguments of the :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` and its
        :class:`~sb3_pomp.model_trainer.EnsembleTrainer` (split by name).
    :param rollout_batch_size: Number of branched model rollouts started at each refit (100k).
    :param rollout_length: Constant rollout length or ``(start_timestep, end_timestep, min_len, max_len)``.
    :param model_buffer_retain: How many refits' rollouts the model buffer keeps, first in first out (4 = MBPO's
        one epoch of 1000 steps at ``model_train_freq=250``).
    :param model_buffer_size: Explicit model buffer capacity in transitions (overrides ``model_buffer_retain``:
        the buffer then keeps the last ``model_buffer_size`` transitions).
    :param termination_fn: ``(obs, act, next_obs) -> bool`` tensor function for model rollouts, the MAAC loss
        and the planner; ``"learned"``: a classifier of the state after a step
        (:class:`~sb3_pomp.learned_termination.LearnedTermination`) trained with the dynamics model on the real
        buffer's terminations (truncations excluded), saved with the agent; ``None`` (default): the env's written
        rule where one is known (:mod:`sb3_pomp.termination_lookup`), else ``"learned"`` (logged). A function is
        called once at construction and refused unless it returns a bool tensor of the batch's shape.
    :param planner: Decision-time planner name (``"d3p"``, the default, ``"cem"``, ``"mppi"``, ``"gradient"``,
        ``"random_shooting"``) or ``None`` to act with the policy alone (which makes POMP plain MAAC).
    :param planner_kwargs: Keyword arguments of the planner and of the decision rule (see
        :class:`sb3_pomp.pomp.decision.PlannedDecision` and :class:`sb3_pomp.decision_rule.DecisionSettings`;
        its ``entropy_bonus`` is set to ``"collection"``, the bonus in data collection only, unless given, and
        saved with the model).
    :param nonfinite_obs: What ``predict`` does with observation rows holding NaN/inf: ``"fallback"`` (act
        with the policy on a sanitised observation, count and warn) or ``"raise"`` (``ValueError``, also
        during ``learn``). See ``docs/reliability.md``.
    :param max_abs_transition_value: Real transitions with a NaN/inf, or a value larger than this in absolute
        value, in the observation, action, reward or next observation are counted and warned about when
        stored, and kept out of model fits, model rollouts and critic/actor batches (``None``: only NaN/inf).
    :param stats_window_size: Window size for the rollout logging.
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param policy_kwargs: Additional arguments to be passed to the policy on creation.
    :param verbose: Verbosity level: 0 no output, 1 info, 2 debug.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param gradient_steps: SB3's ``gradient_steps``, for SAC users (instead of ``n_policy_updates``): critic and
        actor updates per ``train()`` call, i.e. every ``train_freq``; ``-1``: as many as env transitions collected
        since the last call; ``0``: no training (no model fit either). ``None`` (default): ``n_policy_updates``.
    :param optimize_memory_usage: Must stay ``False`` (SAC's argument; the model needs every next observation).
    :param n_steps: Must stay ``1`` (SAC's n-step returns; POMP's lookahead is ``horizon``).
    :param use_sde: Must stay ``False`` (gSDE changes the actor's distribution that the MAAC loss and the
        planner rely on).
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
        self.target_entropy = target_entropy
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef = ent_coef
        self.target_update_interval = target_update_interval
        self.ent_coef_optimizer: th.optim.Adam | None = None
        self.n_policy_updates = n_policy_updates
        self.horizon = horizon
        self.real_ratio = real_ratio
        self.actor_batch_size = actor_batch_size
        self.actor_grad_clip_value = actor_grad_clip_value
        self.actor_max_grad_norm = actor_max_grad_norm
        self.compile_updates = compile_updates
        self.model_train_freq = model_train_freq
        self.n_ensemble = n_ensemble
        self.n_elites = n_elites
        self.model_hidden_sizes = tuple(model_hidden_sizes)
        self.model_learning_rate = model_learning_rate
        self.model_batch_size = model_batch_size
        self.model_holdout_ratio = model_holdout_ratio
        self.model_max_holdout = model_max_holdout
        self.model_max_epochs = model_max_epochs
        self.model_fit_steps = model_fit_steps
        self.model_kwargs = dict(model_kwargs or {})
        self.rollout_batch_size = rollout_batch_size
        self.rollout_length = rollout_length
        self.model_buffer_retain = model_buffer_retain
        self.model_buffer_size = model_buffer_size
        self.termination_fn = termination_fn
        self.planner = planner
        # Saved with the model, so that it keeps its objective if the default changes again (see _setup_model).
        self.planner_kwargs = {"entropy_bonus": DEFAULT_ENTROPY_BONUS, **(planner_kwargs or {})}
        self.nonfinite_obs = nonfinite_obs
        self.max_abs_transition_value = max_abs_transition_value
        # Counters that make a resumed run continue the same schedule (saved with the agent).
        # `_last_model_fit_timestep` is in agent timesteps (`_agent_timesteps`: env steps over all learn()
        # calls, which SB3's num_timesteps is not after `learn(reset_num_timesteps=True)`).
        self._last_model_fit_timestep: int | None = None
        self._n_model_fits = 0
        self._timestep_offset = 0
        self._last_fit_info: EnsembleFitInfo | None = None
        # Fault counters (saved with the agent, logged under reliability/).
        self._n_failed_model_fits = 0
        self._n_skipped_train_calls = 0
        self._n_invalid_transitions = 0
        # Whether the termination rule is learned (saved; zips from before it existed load with their rule).
        self._learned_termination = False
        if _init_setup_model:
            self._learned_termination = self._resolve_termination()
            self._setup_model()

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        vec_env = OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        check_observation_space(vec_env.observation_space)
        return vec_env

    def _resolve_termination(self) -> bool:
        """At construction: the written rule of the env, the user's function (checked), or a learned rule."""
        if is_learned_termination(self.termination_fn, self._obs_dim, self._action_dim):
            self.termination_fn = None
            return True
        if self.termination_fn is not None:
            return False
        rule = termination_fn_for_env(self.env, allow_vec_normalize=True) if self.env is not None else None
        if rule is not None:
            self.termination_fn = rule
            return False
        logger.warning(
            "POMP: no termination rule is known for env %r: learning one from the real buffer's terminations "
            "(termination_fn='learned'; pass termination_fn=fn to use your own).",
            env_id_of(self.env),
        )
        return True

    def _setup_model(self) -> None:
        check_hyperparameters(self)
        self.rollout_length = validate_rollout_length(self.rollout_length)
        # Fused Adam (one kernel per step instead of one per parameter) unless the user chose otherwise.
        self.policy_kwargs = {"optimizer_kwargs": {"fused": True}, **self.policy_kwargs}
        self.policy_kwargs["dynamics_kwargs"] = dynamics_kwargs(self)
        self.policy_kwargs["termination_kwargs"] = {} if self._learned_termination else None
        super()._setup_model()
        self._create_aliases()
        # Batch-norm running statistics, copied to the target at every target update as in SAC (empty for MLPs).
        self.batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.critic_target, ["running_"])
        self._setup_temperature()
        capacity = model_buffer_capacity(
            self.rollout_batch_size, self.rollout_length, self.model_buffer_retain, self.model_buffer_size
        )
        # FIFO over the last model_buffer_retain refits (MBPO's model pool); an explicit size bounds transitions only.
        retain = None if self.model_buffer_size is not None else int(self.model_buffer_retain)
        self.model_buffer = ModelReplayBuffer(capacity, self._obs_dim, self._action_dim, self.device, retain=retain)
        if self._learned_termination:
            self.termination_fn = self.policy.termination_model
        elif self.termination_fn is None and self.env is not None:  # a zip saved without a rule (before issue 33)
            self.termination_fn = termination_fn_for_agent(self.env)
        scope = compile_scope(self.compile_updates)
        self._critic_loss, self._actor_loss = update_losses(sac_critic_loss, maac_actor_loss, scope == "losses")
        self._compiled_update = CompiledUpdate(pomp_update) if scope == "update" else None
        if self._compiled_update is not None:
            self._update_settings()  # refuses optimisers the compiled update cannot step, before any training
        self._keep_saved_entropy_bonus()
        self.set_planner(self.planner, **self.planner_kwargs)
        self.policy.nonfinite_obs = self.nonfinite_obs
        self.policy.normalization_source = self._normalization

    def _keep_saved_entropy_bonus(self) -> None:
        """
        A model saved before ``entropy_bonus`` had modes (its ``planner_kwargs`` lack the key, which
        ``__init__`` always sets now) planned with the bonus in both modes: it keeps that objective.
        """
        if "entropy_bonus" in self.planner_kwargs:
            return
        self.planner_kwargs = {**self.planner_kwargs, "entropy_bonus": "always"}
        if self.planner is not None:
            logger.info(
                "POMP: this model was saved when D3P's objective had the entropy bonus in both modes; it keeps it "
                "(entropy_bonus='always'). For today's default, without the bonus in the evaluation decision, call "
                "model.set_planner(model.planner, **{**model.planner_kwargs, 'entropy_bonus': %r}).",
                DEFAULT_ENTROPY_BONUS,
            )

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self.dynamics: ProbabilisticEnsemble = self.policy.dynamics

    @property
    def _obs_dim(self) -> int:
        return int(self.observation_space.shape[0])  # type: ignore[index]

    @property
    def _action_dim(self) -> int:
        return int(self.action_space.shape[0])  # type: ignore[index]

    def set_planner(self, planner: str | None, **planner_kwargs: Any) -> None:
        """
        Attach (or, with ``None``, detach) the decision-time planner used by ``predict`` and data collection.

        :param planner: Planner name or ``None``.
        :param planner_kwargs: The decision rule's settings (the fields of
            :class:`~sb3_pomp.decision_rule.DecisionSettings`: ``conservative_coef``, ``train_iterations``,
            ``entropy_bonus``, ``uncertainty_coef``, ``terminal_action``) and the planner's own arguments
            (``horizon`` defaults to the agent's). The rule takes ``gamma`` and ``termination_fn`` as they are
            now: call ``set_planner`` again after changing them.
        """
        self.planner = planner
        self.planner_kwargs = {"entropy_bonus": DEFAULT_ENTROPY_BONUS, **planner_kwargs}  # saved: see __init__
        if planner is None:
            self.policy.planner = None
            return
        settings, own_kwargs = DecisionSettings.split(self.planner_kwargs)
        own_kwargs.setdefault("horizon", int(self.horizon))
        rule = DecisionRule(settings, self.gamma, self.termination_fn, temperature=lambda: float(self._ent_coef()))
        sb3_logger = lambda: getattr(self, "_logger", None)  # noqa: E731 - None until learn() sets it up
        self.policy.planner = PlannedDecision(make_planner(planner, **own_kwargs), rule, sb3_logger)

    # ------------------------------------------------------------------ learning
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
        self._resume_rng_streams()  # after load(): continue the saved run's random streams (docs/reliability.md)
        self._check_vec_normalize()
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    @property
    def _agent_timesteps(self) -> int:
        """Environment steps over the agent's whole life (all learn() calls), for the model schedule."""
        return int(self._timestep_offset) + int(self.num_timesteps)

    def _model_fit_due(self) -> bool:
        return (
            not self.dynamics.is_fitted
            or self._last_model_fit_timestep is None
            or self._agent_timesteps - self._last_model_fit_timestep >= self.model_train_freq
        )

    def _actor_step(self, loss: th.Tensor) -> None:
        params = list(self.actor.parameters())
        self.actor.optimizer.zero_grad(set_to_none=True)
        # Only the actor's parameters receive gradients: the model and the critic are left untouched.
        loss.backward(inputs=params)
        if self.actor_grad_clip_value is not None:
            th.nn.utils.clip_grad_value_(params, self.actor_grad_clip_value)
        if self.actor_max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(params, self.actor_max_grad_norm)
        self.actor.optimizer.step()

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """One POMP training phase: refit the model when due, then N_p critic and actor updates per env step."""
        # NaN from a blown-up model state must reach the finite check of _policy_updates, not raise in torch.
        with no_distribution_validation():
            self._train(gradient_steps)

    def _train(self, gradient_steps: int) -> None:
        # Train mode for the updates, as SAC's train(); the model rollouts below switch to eval mode themselves.
        self.policy.set_training_mode(True)
        self._refresh_vec_normalize_stats(training=True)
        normalization = self._normalization()  # fixed during one call: the env does not step meanwhile
        if self._model_fit_due():
            self.train_dynamics()
            self.generate_model_rollouts()  # a new refit's block; the oldest goes beyond model_buffer_retain
        elif self.model_buffer.size() == 0:
            # E.g. right after load() without load_model_buffer(): regenerate it from the restored model.
            self.generate_model_rollouts()
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)

        # POMP's mode: N_p updates per env step collected; SB3's gradient_steps mode: as given.
        per_step = 1 if self.n_policy_updates is None else int(self.n_policy_updates)
        n_updates = int(gradient_steps) * per_step
        critic_batches = self._sample_critic_batches(n_updates, normalization)
        actor_batch = int(self.actor_batch_size or self.batch_size)
        actor_starts = self._real_view().sample(actor_batch * n_updates).observations.split(actor_batch)
        with self.dynamics.frozen_elites():
            self._policy_updates(critic_batches, actor_starts, normalization)

    def _policy_updates(
        self,
        critic_batches: list[TransitionBatch],
        actor_starts: tuple[th.Tensor, ...],
        normalization: Normalization | None = None,
    ) -> None:
        """
        N_p critic and MAAC actor updates per env step (Algorithm 2, lines 12-15).

        After each critic update on the schedule of ``target_update_interval``, the target critic is Polyak
        averaged and, as in SAC, gets a copy of the critic's batch-norm running statistics (even with ``tau=0``).

        Guarded against numerical faults with one check per call (one host synchronisation, which the loss
        logging needs anyway): if a loss, a weight or an optimiser moment came out NaN/inf, every update of
        this call is undone (weights, target, temperature and optimiser states restored), counted in
        ``reliability/n_skipped_train_calls`` and warned about.
        """
        tensors, optimizers = self._policy_tensors()
        snapshot = TensorSnapshot(tensors, optimizers)
        update = self._update_function(normalization)
        n_updates = len(critic_batches)
        results = [update(step, critic_batches[step], actor_starts[step]) for step in range(n_updates)]
        critic_losses = [result.critic_loss for result in results]
        actor_losses = [result.actor_loss for result in results]
        ent_coef_losses = [result.ent_coef_loss for result in results if result.ent_coef_loss is not None]

        losses = [*critic_losses, *actor_losses, *ent_coef_losses]
        if not all_finite([*losses, *snapshot.current_tensors()]):
            self._undo_train_call(snapshot, critic_losses, actor_losses)
            return
        self._n_updates += n_updates
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", th.stack([result.ent_coef for result in results]).mean().item())
        self.logger.record("train/actor_loss", th.stack(actor_losses).mean().item())
        self.logger.record("train/critic_loss", th.stack(critic_losses).mean().item())
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", th.stack(ent_coef_losses).mean().item())
        self.logger.record("model/buffer_size", self.model_buffer.size())

    def _update_function(self, normalization: Normalization | None) -> UpdateFn:
        """One update of this ``train()`` call: the eager loop body, or the compiled whole update."""
        if self._compiled_update is None:
            return lambda step, batch, starts: self._eager_update(step, batch, starts, normalization)
        compiled, interval = self._compiled_update, int(self.target_update_interval)
        networks = UpdateNetworks(
            self.actor, self.critic, self.critic_target, self.dynamics, self.termination_fn, normalization
        )
        tensors, settings = self._update_tensors(), self._update_settings()
        return lambda step, batch, starts: compiled(batch, starts, networks, tensors, settings, step % interval == 0)

    def _eager_update(
        self, step: int, critic_batch: TransitionBatch, actor_starts: th.Tensor, normalization: Normalization | None
    ) -> UpdateLosses:
        """One update with autograd's ``backward`` and the optimisers' ``step`` (the loss functions may be
        compiled: ``compile_updates=True``)."""
        ent_coef = self._ent_coef()
        critic_loss = self._critic_loss(critic_batch, self.actor, self.critic, self.critic_target, ent_coef, self.gamma)
        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic.optimizer.step()

        actor_loss, log_prob = self._actor_loss(
            actor_starts,
            self.actor,
            self.critic,
            self.dynamics,
            self.termination_fn,
            self.horizon,
            self.gamma,
            ent_coef,
            normalization=normalization,
        )
        self._actor_step(actor_loss)

        ent_coef_loss = None
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            ent_coef_loss = self._temperature_step(log_prob)

        if step % self.target_update_interval == 0:
            soft_update(list(self.critic_target.parameters()), list(self.critic.parameters()), self.tau)
            if self.batch_norm_stats:
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        return UpdateLosses(critic_loss.detach(), actor_loss.detach(), ent_coef, ent_coef_loss)

    def _update_tensors(self) -> UpdateTensors:
        """What the compiled whole update changes in place (optimiser states created where missing)."""
        learned = self.ent_coef_optimizer is not None and self.log_ent_coef is not None
        return UpdateTensors(
            critic=AdamTensors.of(self.critic.optimizer),
            actor=AdamTensors.of(self.actor.optimizer),
            log_ent_coef=self.log_ent_coef if learned else None,
            temperature=AdamTensors.of(self.ent_coef_optimizer) if learned else None,  # type: ignore[arg-type]
            ent_coef=None if learned else self.ent_coef_tensor,
            target_params=list(self.critic_target.parameters()),
            critic_params=list(self.critic.parameters()),
            batch_norm_target=self.batch_norm_stats_target,
            batch_norm_stats=self.batch_norm_stats,
        )

    def _update_settings(self) -> UpdateSettings:
        """The constants of the compiled whole update (a ``ValueError`` for an optimiser it cannot step)."""
        learned = self.ent_coef_optimizer is not None and self.log_ent_coef is not None
        clip_value, max_norm = self.actor_grad_clip_value, self.actor_max_grad_norm
        return UpdateSettings(
            gamma=float(self.gamma),
            horizon=int(self.horizon),
            tau=float(self.tau),
            target_entropy=float(self.target_entropy),
            actor_grad_clip_value=None if clip_value is None else float(clip_value),
            actor_max_grad_norm=None if max_norm is None else float(max_norm),
            critic_adam=AdamSettings.of(self.critic.optimizer, "critic"),
            actor_adam=AdamSettings.of(self.actor.optimizer, "actor"),
            temperature_adam=AdamSettings.of(self.ent_coef_optimizer, "temperature") if learned else None,  # type: ignore[arg-type]
        )
