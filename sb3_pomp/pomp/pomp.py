"""POMP: Policy Optimization with Model Planning (Algorithm 2 of the paper) as an SB3 off-policy algorithm."""

from __future__ import annotations

import contextlib
import io
import logging
import pathlib
import pickle
import warnings
import zipfile
from collections.abc import Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import get_parameters_by_name, polyak_update
from stable_baselines3.common.vec_env import VecEnv

from sb3_pomp.buffers import ModelReplayBuffer, RealBufferView, TransitionBatch
from sb3_pomp.dynamics import EnsembleFitInfo, ProbabilisticEnsemble
from sb3_pomp.pomp.compilation import update_losses
from sb3_pomp.pomp.losses import TerminationFn, maac_actor_loss, sac_critic_loss
from sb3_pomp.pomp.normalization import (
    Normalization,
    VecNormalizeStats,
    normalize_batch,
    normalize_obs,
)
from sb3_pomp.pomp.policies import NONFINITE_OBS_MODES, MlpPolicy, POMPPolicy, no_distribution_validation
from sb3_pomp.pomp.safety import (
    _all_finite,
    _atomic_write,
    _check_model_zip,
    _TensorSnapshot,
    capture_rng_state,
    restore_rng_state,
)
from sb3_pomp.termination import termination_fn_for_env

SelfPOMP = TypeVar("SelfPOMP", bound="POMP")
logger = logging.getLogger(__name__)

RolloutLength = int | tuple[int, int, int, int]


def rollout_length_at(schedule: RolloutLength, timestep: int) -> int:
    """
    MBPO-style linear rollout-length schedule.

    :param schedule: A constant length, or ``(start_timestep, end_timestep, min_length, max_length)``:
        ``min_length`` until ``start_timestep``, then linear up to ``max_length`` at ``end_timestep``.
    :param timestep: Current number of environment steps.
    :return: The rollout length (>= 1).
    """
    if isinstance(schedule, int):
        return schedule
    start, end, low, high = schedule
    frac = float(np.clip((timestep - start) / max(end - start, 1), 0.0, 1.0))
    return int(round(low + frac * (high - low)))


def _validate_rollout_length(schedule: Any) -> RolloutLength:
    if isinstance(schedule, (int, np.integer)) and int(schedule) >= 1:
        return int(schedule)
    if isinstance(schedule, (list, tuple)) and len(schedule) == 4:
        start, end, low, high = (int(v) for v in schedule)
        if end >= start >= 0 and high >= low >= 1:
            return (start, end, low, high)
    raise ValueError(
        f"rollout_length must be an int >= 1 or (start_timestep, end_timestep, min_length, max_length) with "
        f"end >= start >= 0 and max >= min >= 1, got {schedule!r}."
    )


@th.no_grad()
def _soft_update(target: list[th.Tensor], source: list[th.Tensor], tau: float) -> None:
    """Polyak update ``target <- (1 - tau) target + tau source`` of all tensors in one fused op (SB3's
    ``polyak_update`` runs two ops per tensor)."""
    th._foreach_lerp_(target, source, float(tau))


def _check_observation_space(space: spaces.Space) -> None:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"POMP needs a flat 1-D Box observation space, got {space}. Flatten Dict observations with "
            "gymnasium.wrappers.FlattenObservation; image observations are not supported by the dynamics model."
        )


#: N_p when neither ``n_policy_updates`` nor ``gradient_steps`` is given (the paper's value).
DEFAULT_N_POLICY_UPDATES = 10


def _resolve_update_rate(gradient_steps: Any, n_policy_updates: Any) -> tuple[int, int | None]:
    """
    SB3's ``gradient_steps`` or POMP's ``n_policy_updates``, never both.

    :param gradient_steps: SB3's meaning: critic and actor updates per ``train()`` call (one call every
        ``train_freq`` steps or episodes); ``-1``: as many as env transitions collected since the last call;
        ``0``: no training. ``None``: not given.
    :param n_policy_updates: N_p updates per collected env transition (``None``: not given).
    :return: ``(gradient_steps for SB3, n_policy_updates)``: ``(-1, N_p)`` in POMP's own mode (N_p defaults to
        10), ``(gradient_steps, None)`` in SB3's.
    :raises ValueError: When both are given, or ``gradient_steps`` is not an int >= -1.
    """
    if gradient_steps is None:
        return -1, DEFAULT_N_POLICY_UPDATES if n_policy_updates is None else n_policy_updates
    if n_policy_updates is not None:
        raise ValueError(
            f"POMP: got both gradient_steps={gradient_steps!r} and n_policy_updates={n_policy_updates!r}; give one. "
            "gradient_steps has SB3's meaning (updates per train() call, i.e. every train_freq; -1: one per env "
            "transition collected), n_policy_updates is POMP's N_p (updates per env transition collected, 10 by "
            "default): n_policy_updates=N does what gradient_steps=N * k * n_envs does with train_freq=(k, 'step')."
        )
    if isinstance(gradient_steps, bool) or not isinstance(gradient_steps, (int, np.integer)) or gradient_steps < -1:
        raise ValueError(
            f"POMP: gradient_steps must be an int >= -1 (SB3's meaning: -1 = as many updates as env transitions "
            f"collected, 0 = no training), got {gradient_steps!r}."
        )
    return int(gradient_steps), None


def _refuse_unsupported_sac_arguments(
    optimize_memory_usage: bool,
    n_steps: int,
    use_sde: bool,
    replay_buffer_class: type[ReplayBuffer] | None,
) -> None:
    """
    Refuse the SAC arguments POMP cannot honour, with what to do instead (their default values pass).

    :raises ValueError: For ``optimize_memory_usage=True``, ``n_steps != 1`` (or an ``NStepReplayBuffer``) and
        ``use_sde=True``.
    """
    if optimize_memory_usage:
        raise ValueError(
            "POMP: optimize_memory_usage=True is not supported. The dynamics model learns from (observation, next "
            "observation) pairs, and SB3's memory-optimised buffer does not keep the next observation of an "
            "episode's last step (the next episode's first observation overwrites it), so the model would learn "
            "jumps to reset states. Leave optimize_memory_usage=False (the default; the buffer then stores the "
            "next observations too, twice the observation memory)."
        )
    n_step_buffer = isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, NStepReplayBuffer)
    if n_steps != 1 or n_step_buffer:
        buffer_name = getattr(replay_buffer_class, "__name__", None)
        raise ValueError(
            f"POMP: n-step returns (n_steps={n_steps!r}, replay_buffer_class={buffer_name}) are not supported: "
            "most critic transitions come from the learned model, one step each, and POMP reads one-step "
            "transitions from the real buffer. Its multi-step lookahead is the MAAC horizon: leave "
            "n_steps=1 and set horizon=H (the planner plans over the same horizon by default)."
        )
    if use_sde:
        raise ValueError(
            "POMP: use_sde=True (gSDE) is not supported. The MAAC actor loss, the model rollouts and the planner "
            "(its conservative term and entropy bonus use the log-density of the actor's tanh-squashed Gaussian, "
            "sb3_pomp.pomp.decision.squashed_gaussian_log_prob) all assume the squashed Gaussian with independent "
            "noise at every step, which gSDE replaces by a state-dependent noise matrix resampled every "
            "sde_sample_freq steps. Leave use_sde=False: POMP explores with the stochastic policy and the "
            "planner's stochastic selection; add action_noise=... for more."
        )


#: ProbabilisticEnsemble arguments that POMP sets from its own constructor arguments: ensemble argument ->
#: (POMP attribute, conversion).
_MODEL_ARGUMENTS: dict[str, tuple[str, Any]] = {
    "n_members": ("n_ensemble", int),
    "n_elites": ("n_elites", int),
    "hidden_sizes": ("model_hidden_sizes", tuple),
    "learning_rate": ("model_learning_rate", float),
    "batch_size": ("model_batch_size", int),
    "holdout_ratio": ("model_holdout_ratio", float),
    "max_holdout": ("model_max_holdout", int),
    "max_epochs": ("model_max_epochs", None),
}


# ---------------------------------------------------------------------- reliability helpers (docs/reliability.md)
class POMP(OffPolicyAlgorithm):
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
    :param compile_updates: Compile the critic loss and the MAAC actor loss (forward and backward) with
        ``torch.compile``: a one-off 10-40 s at the first update, then faster training (15-19% less time
        per env step on CPU, see ``docs/results.md``), same results as eager mode up to float rounding (eager
        random streams). Needs a C++ compiler on CPU (Triton on CUDA); a failure raises an error, never a silent
        fallback. Off by default.
    :param model_train_freq: Refit the dynamics ensemble every this many environment steps (250).
    :param n_ensemble: Ensemble members (7).
    :param n_elites: Elite members (5).
    :param model_hidden_sizes: Hidden layers of each member (4 x 200).
    :param model_learning_rate: Ensemble Adam learning rate (1e-3).
    :param model_batch_size: Ensemble minibatch size (256).
    :param model_holdout_ratio: Holdout fraction for early stopping and elites (0.2).
    :param model_max_holdout: Holdout cap (5000).
    :param model_max_epochs: Cap on epochs per refit (``None``: MBPO early stopping only).
    :param model_kwargs: Extra :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble` arguments.
    :param rollout_batch_size: Number of branched model rollouts started at each refit (100k).
    :param rollout_length: Constant rollout length or ``(start_timestep, end_timestep, min_len, max_len)``.
    :param model_buffer_retain: How many refits' worth of rollouts the model buffer keeps (4 = one MBPO
        epoch of 1000 steps at ``model_train_freq=250``).
    :param model_buffer_size: Explicit model buffer capacity (overrides ``model_buffer_retain``).
    :param termination_fn: ``(obs, act, next_obs) -> bool`` tensor function for model rollouts; ``None``
        looks one up for known envs and warns (assuming no termination) for unknown ones.
    :param planner: Decision-time planner name (``"d3p"``, the default, ``"cem"``, ``"mppi"``, ``"gradient"``,
        ``"random_shooting"``) or ``None`` to act with the policy alone (which makes POMP plain MAAC).
    :param planner_kwargs: Keyword arguments of the planner and of the decision rule (see
        :class:`sb3_pomp.pomp.decision.PlannedDecision`).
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
    #: ``VecNormalize`` statistics saved with the agent (:class:`VecNormalizeStats` as a dict), used when it is
    #: loaded without an env; ``None`` for agents trained without normalisation (and zips saved before).
    _vec_normalize_stats: dict[str, Any] | None = None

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
        compile_updates: bool = False,
        model_train_freq: int = 250,
        n_ensemble: int = 7,
        n_elites: int = 5,
        model_hidden_sizes: tuple[int, ...] | list[int] = (200, 200, 200, 200),
        model_learning_rate: float = 1e-3,
        model_batch_size: int = 256,
        model_holdout_ratio: float = 0.2,
        model_max_holdout: int = 5000,
        model_max_epochs: int | None = None,
        model_kwargs: dict[str, Any] | None = None,
        rollout_batch_size: int = 100_000,
        rollout_length: RolloutLength = 1,
        model_buffer_retain: int = 4,
        model_buffer_size: int | None = None,
        termination_fn: TerminationFn | None = None,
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
        _refuse_unsupported_sac_arguments(optimize_memory_usage, n_steps, use_sde, replay_buffer_class)
        sb3_gradient_steps, n_policy_updates = _resolve_update_rate(gradient_steps, n_policy_updates)
        if sde_sample_freq != -1 or use_sde_at_warmup:
            logger.info(
                "POMP: sde_sample_freq=%s and use_sde_at_warmup=%s have no effect: gSDE (use_sde) is not supported.",
                sde_sample_freq,
                use_sde_at_warmup,
            )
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
        self.model_kwargs = dict(model_kwargs or {})
        self.rollout_batch_size = rollout_batch_size
        self.rollout_length = rollout_length
        self.model_buffer_retain = model_buffer_retain
        self.model_buffer_size = model_buffer_size
        self.termination_fn = termination_fn
        self.planner = planner
        self.planner_kwargs = dict(planner_kwargs or {})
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
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        vec_env = OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        _check_observation_space(vec_env.observation_space)
        return vec_env

    def _check_hyperparameters(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"POMP: {msg}")

        need(
            self.n_policy_updates is None or int(self.n_policy_updates) >= 1,
            f"n_policy_updates must be >= 1, got {self.n_policy_updates}.",
        )
        need(int(self.horizon) >= 1, f"horizon must be >= 1, got {self.horizon}.")
        need(0.0 <= float(self.real_ratio) <= 1.0, f"real_ratio must be in [0, 1], got {self.real_ratio}.")
        need(int(self.model_train_freq) >= 1, f"model_train_freq must be >= 1, got {self.model_train_freq}.")
        need(int(self.rollout_batch_size) >= 1, f"rollout_batch_size must be >= 1, got {self.rollout_batch_size}.")
        need(int(self.model_buffer_retain) >= 1, f"model_buffer_retain must be >= 1, got {self.model_buffer_retain}.")
        need(
            1 <= int(self.n_elites) <= int(self.n_ensemble),
            f"n_elites must be in [1, n_ensemble={self.n_ensemble}], got {self.n_elites}.",
        )
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}.")
        need(
            isinstance(self.compile_updates, (bool, np.bool_)),
            f"compile_updates must be True or False, got {self.compile_updates!r}.",
        )
        need(
            self.nonfinite_obs in NONFINITE_OBS_MODES,
            f"nonfinite_obs must be one of {NONFINITE_OBS_MODES}, got {self.nonfinite_obs!r}.",
        )
        need(
            self.max_abs_transition_value is None or float(self.max_abs_transition_value) > 0,
            f"max_abs_transition_value must be > 0 or None, got {self.max_abs_transition_value}.",
        )
        self.rollout_length = _validate_rollout_length(self.rollout_length)
        if self.optimize_memory_usage:
            raise ValueError("POMP: optimize_memory_usage=True is not supported (the model needs next_observations).")
        _check_observation_space(self.observation_space)

    def _dynamics_kwargs(self) -> dict[str, Any]:
        explicit = {}
        for arg, (attr, convert) in _MODEL_ARGUMENTS.items():
            value = getattr(self, attr)
            explicit[arg] = value if convert is None else convert(value)
        clash = sorted(set(explicit) & set(self.model_kwargs))
        if clash:
            hint = ", ".join(f"{k!r} -> POMP(..., {_MODEL_ARGUMENTS[k][0]}=...)" for k in clash)
            raise ValueError(
                f"model_kwargs sets {clash}, which POMP already passes to the ensemble from its own arguments: "
                f"use those instead ({hint})."
            )
        return {**explicit, **self.model_kwargs}

    def _setup_model(self) -> None:
        self._check_hyperparameters()
        # Fused Adam (one kernel per step instead of one per parameter) unless the user chose otherwise.
        self.policy_kwargs = {"optimizer_kwargs": {"fused": True}, **self.policy_kwargs}
        self.policy_kwargs["dynamics_kwargs"] = self._dynamics_kwargs()
        super()._setup_model()
        self._create_aliases()
        # Batch-norm running statistics, copied to the target at every target update as in SAC (empty for MLPs).
        self.batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.critic_target, ["running_"])
        if self.target_entropy == "auto":
            self.target_entropy = float(-np.prod(self.action_space.shape).astype(np.float32))  # type: ignore[union-attr]
        else:
            self.target_entropy = float(self.target_entropy)
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            init_value = float(self.ent_coef.split("_")[1]) if "_" in self.ent_coef else 1.0
            if init_value <= 0.0:
                raise ValueError(f"POMP: the initial value of ent_coef must be > 0, got {self.ent_coef!r}.")
            self.log_ent_coef = th.log(th.ones(1, device=self.device) * init_value).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)
        else:
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)
        self.model_buffer = ModelReplayBuffer(
            self._model_buffer_capacity(), self._obs_dim, self._action_dim, self.device
        )
        self._resolve_termination_fn()
        self._critic_loss, self._actor_loss = update_losses(sac_critic_loss, maac_actor_loss, self.compile_updates)
        self.set_planner(self.planner, **self.planner_kwargs)
        self.policy.nonfinite_obs = self.nonfinite_obs
        self.policy.normalization_source = self._normalization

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

    def _model_buffer_capacity(self) -> int:
        if self.model_buffer_size is not None:
            return int(self.model_buffer_size)
        max_len = self.rollout_length if isinstance(self.rollout_length, int) else self.rollout_length[3]
        return int(self.rollout_batch_size) * int(max_len) * int(self.model_buffer_retain)

    def _resolve_termination_fn(self) -> None:
        if self.termination_fn is not None or self.env is None:
            return
        # POMP hands termination functions raw observations, also under VecNormalize (see _normalization).
        fn = termination_fn_for_env(self.env, allow_vec_normalize=True)
        if fn is None:
            env_id = self._env_id()
            message = (
                f"POMP: no termination function is known for env {env_id!r}; model rollouts, the MAAC loss and "
                "the planner will assume episodes never terminate. If this env can terminate, pass "
                "`termination_fn=fn` with fn(obs, action, next_obs) -> bool tensor."
            )
            warnings.warn(message, stacklevel=2)
            logger.warning(message)
        self.termination_fn = fn

    def _env_id(self) -> str | None:
        try:
            spec = self.env.get_attr("spec")[0] if self.env is not None else None
        except AttributeError:
            spec = None
        return getattr(spec, "id", None)

    def set_planner(self, planner: str | None, **planner_kwargs: Any) -> None:
        """
        Attach (or, with ``None``, detach) the decision-time planner used by ``predict`` and data collection.

        :param planner: Planner name or ``None``.
        :param planner_kwargs: Planner and decision-rule keyword arguments.
        """
        self.planner = planner
        self.planner_kwargs = dict(planner_kwargs)
        if planner is None:
            self.policy.planner = None
            return
        from sb3_pomp.pomp.decision import PlannedDecision

        self.policy.planner = PlannedDecision(self, planner, **self.planner_kwargs)

    # ------------------------------------------------------------------ learning
    def _ent_coef(self) -> th.Tensor:
        if self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def _normalization(self) -> Normalization | None:
        """
        The ``VecNormalize`` statistics to use now: the attached env's (current at the time of the call), else,
        for an agent loaded without an env, the copy saved with it (``None``: nothing is normalised).

        The dynamics model, the model buffer and the termination function work in raw units; the actor and the
        critic see normalised observations and rewards, as in SB3 (see :mod:`sb3_pomp.pomp.normalization`).
        Observations are normalised as the env normalises them now; rewards as during training (the critic's
        units), also when an evaluation env has ``norm_reward=False``.
        """
        venv = self._vec_normalize_env
        saved = None if self._vec_normalize_stats is None else VecNormalizeStats.from_dict(self._vec_normalize_stats)
        if venv is not None:
            stats = VecNormalizeStats.from_vec_normalize(venv)
            if saved is not None:
                stats.norm_reward = saved.norm_reward
            return stats.normalization(self.device)
        if self.env is None and saved is not None:
            return saved.normalization(self.device)
        return None

    def _refresh_vec_normalize_stats(self, training: bool) -> None:
        """
        Copy the env's ``VecNormalize`` statistics into the agent (saved with it, for :meth:`_normalization`).

        :param training: Called by ``train()``: the env's ``norm_reward`` becomes the agent's reward units.
            Otherwise (``save``) the agent keeps the reward units it was trained in.
        """
        venv = self._vec_normalize_env
        if venv is None:
            if self.env is not None and self._vec_normalize_stats is not None:
                self._vec_normalize_stats = None  # trained on without VecNormalize: nothing to map back
            return
        stats = VecNormalizeStats.from_vec_normalize(venv)
        if not training and self._vec_normalize_stats is not None:
            stats.norm_reward = bool(self._vec_normalize_stats["norm_reward"])
        self._vec_normalize_stats = stats.to_dict()

    def _check_vec_normalize(self) -> None:
        """Check that a ``VecNormalize`` env's statistics map this agent's observations (called by ``learn``)."""
        venv = self._vec_normalize_env
        if venv is None:
            saved = self._vec_normalize_stats
            if saved is not None and VecNormalizeStats.from_dict(saved).norm_obs:
                message = (
                    "POMP: this agent was trained on VecNormalize(norm_obs=True) observations, but its env has no "
                    "VecNormalize: wrap the env with VecNormalize.load('vecnormalize.pkl', env) to continue as before."
                )
                warnings.warn(message, stacklevel=3)
                logger.warning(message)
            return
        stats = VecNormalizeStats.from_vec_normalize(venv)
        if stats.norm_obs and (len(stats.obs_mean),) != tuple(self.observation_space.shape):  # type: ignore[arg-type]
            raise ValueError(
                f"POMP: the VecNormalize statistics have {len(stats.obs_mean)} observation entries, the agent's "
                f"observations {self.observation_space.shape}: VecNormalize must be the last wrapper that changes "
                "observations (wrap e.g. VecFrameStack inside it), so that POMP can map them back to raw ones."
            )

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> Any:
        pending_rng = self.__dict__.pop("_pending_rng_state", None)
        if pending_rng is not None:
            # First learn() after load(): continue the random streams of the saved run (docs/reliability.md).
            restore_rng_state(pending_rng, self.action_space)
        if reset_num_timesteps:
            # SB3 restarts num_timesteps at 0 (rl_zoo3's `-i` does this): keep the model schedule's position.
            self._timestep_offset += int(self.num_timesteps)
        self._check_vec_normalize()
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    @property
    def _agent_timesteps(self) -> int:
        """Environment steps over the agent's whole life (all learn() calls), for the model schedule."""
        return int(self._timestep_offset) + int(self.num_timesteps)

    def _real_view(self) -> RealBufferView:
        assert isinstance(self.replay_buffer, ReplayBuffer)
        return RealBufferView(self.replay_buffer, self.device, max_abs=self.max_abs_transition_value)

    def _model_fit_due(self) -> bool:
        return (
            not self.dynamics.is_fitted
            or self._last_model_fit_timestep is None
            or self._agent_timesteps - self._last_model_fit_timestep >= self.model_train_freq
        )

    def train_dynamics(self) -> EnsembleFitInfo:
        """Refit the ensemble on the whole real buffer (Algorithm 2, lines 5-9) and log what happened."""
        data = self._real_view().all()
        info = self.policy.dynamics_trainer.fit(data.observations, data.actions, data.rewards, data.next_observations)
        self._last_model_fit_timestep = self._agent_timesteps
        self._last_fit_info = info
        if info.improved:
            self._n_model_fits += 1
        else:
            self._n_failed_model_fits += 1
            message = (
                f"POMP: the dynamics model was not updated at step {self._agent_timesteps}: {info.message}; the "
                "previous model is kept and the fit is retried after model_train_freq steps. Likely causes: "
                "NaN/inf or unnormalised huge rewards/observations, or a broken env wrapper."
            )
            logger.warning(message)
            warnings.warn(message, RuntimeWarning, stacklevel=3)
            self.logger.record("reliability/n_failed_model_fits", self._n_failed_model_fits)
        self.logger.record("model/holdout_loss", info.holdout_loss)
        self.logger.record("model/holdout_mse", info.holdout_mse)
        self.logger.record("model/train_loss", info.train_loss)
        self.logger.record("model/epochs", info.epochs)
        self.logger.record("model/fit_seconds", info.seconds)
        self.logger.record("model/n_fits", self._n_model_fits)
        self.logger.record("model/elites", ",".join(str(e) for e in info.elites), exclude=("tensorboard",))
        return info

    @th.no_grad()
    def generate_model_rollouts(self) -> int:
        """
        Branched rollouts from real states into the model buffer (Algorithm 2, line 10).

        ``rollout_batch_size`` real start states, each rolled for the scheduled length through a random elite
        (sampled from its Gaussian) with actions from the current stochastic policy. Rollouts that terminate
        stop there. Returns the number of transitions added.

        Data generation, like SB3's ``collect_rollouts``: the policy runs in eval mode (batch norm uses its
        running statistics, dropout is off). The model buffer holds raw transitions (see :meth:`_normalization`).
        """
        length = rollout_length_at(self.rollout_length, self._agent_timesteps)
        obs = self._real_view().sample(int(self.rollout_batch_size)).observations
        with self.dynamics.frozen_elites(), self._eval_mode():
            added, n_bad = self._rollout(obs, length)
        if n_bad:
            logger.warning("POMP: %d model rollout transitions were non-finite and dropped.", n_bad)
        self.logger.record("model/rollout_length", length)
        self.logger.record("model/buffer_size", self.model_buffer.size())
        return added

    @contextlib.contextmanager
    def _eval_mode(self) -> Iterator[None]:
        """The policy in eval mode inside the block, its previous mode restored after."""
        previous = self.policy.training
        self.policy.set_training_mode(False)
        try:
            yield
        finally:
            self.policy.set_training_mode(previous)

    def _rollout(self, obs: th.Tensor, length: int) -> tuple[int, int]:
        """Roll raw states ``length`` steps; the actor sees them normalised under ``VecNormalize``."""
        normalization = self._normalization()
        added, n_bad = 0, 0
        for _ in range(length):
            actions, _ = self.actor.action_log_prob(normalize_obs(normalization, obs))
            next_obs, rewards = self.dynamics.step_random_elite(obs, actions, sample=True)
            if self.termination_fn is not None:
                dones = self.termination_fn(obs, actions, next_obs)
            else:
                dones = th.zeros(obs.shape[0], dtype=th.bool, device=obs.device)
            finite = th.isfinite(next_obs).all(dim=1) & th.isfinite(rewards)
            keep = finite
            n_bad += int((~finite).sum())
            self.model_buffer.add(
                TransitionBatch(obs[keep], actions[keep], rewards[keep], next_obs[keep], dones[keep].float())
            )
            added += int(keep.sum())
            alive = keep & ~dones
            if not bool(alive.any()):
                break
            obs = next_obs[alive]
        return added, n_bad

    def _sample_critic_batches(
        self, n_updates: int, normalization: Normalization | None = None
    ) -> list[TransitionBatch]:
        """
        All critic batches of one ``train`` call at once: ``real_ratio`` real, the rest model data, normalised
        with ``normalization`` (``VecNormalize``'s current statistics, as SB3's ``ReplayBuffer.sample(n, env)``).
        """
        if normalization is not None:
            return [normalize_batch(normalization, b) for b in self._sample_critic_batches(n_updates)]
        n_real = int(round(self.batch_size * self.real_ratio))
        if self.model_buffer.size() == 0:
            n_real = self.batch_size
        n_model = self.batch_size - n_real
        parts = []
        if n_real > 0:
            parts.append(self._real_view().sample(n_real * n_updates).split(n_updates))
        if n_model > 0:
            parts.append(self.model_buffer.sample(n_model * n_updates).split(n_updates))
        if len(parts) == 1:
            return parts[0]
        return [TransitionBatch.cat(r, m) for r, m in zip(*parts)]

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

    def _temperature_step(self, log_prob: th.Tensor) -> th.Tensor:
        """
        One Adam step on SAC's temperature loss ``J(alpha) = -E[log alpha (log pi + target_entropy)]``.

        Its gradient with respect to ``log alpha`` is ``-(E[log pi] + target_entropy)``: written into ``.grad``
        directly, which is what autograd would compute, without building and running a graph per update.

        :param log_prob: Log-probabilities of the actor's actions (any shape; detached here).
        :return: The loss value (before the step), for logging.
        """
        assert self.log_ent_coef is not None and self.ent_coef_optimizer is not None
        grad = -(log_prob.detach().mean() + self.target_entropy)
        loss = (self.log_ent_coef.detach() * grad).sum()
        self.log_ent_coef.grad = grad.reshape_as(self.log_ent_coef)
        self.ent_coef_optimizer.step()
        return loss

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
            self.model_buffer.reset()
            self.generate_model_rollouts()
        elif self.model_buffer.size() == 0:
            # E.g. right after load(): the model buffer is not saved, regenerate it from the restored model.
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

    def _policy_tensors(self) -> tuple[list[th.Tensor], list[th.optim.Optimizer]]:
        """
        What one train() call changes besides the model: actor/critic/target weights and buffers (batch-norm
        statistics), temperature, optimisers.
        """
        networks = (self.actor, self.critic, self.critic_target)
        tensors = [p for net in networks for p in net.parameters()] + [b for net in networks for b in net.buffers()]
        optimizers: list[th.optim.Optimizer] = [self.actor.optimizer, self.critic.optimizer]
        if self.log_ent_coef is not None and self.ent_coef_optimizer is not None:
            tensors.append(self.log_ent_coef)
            optimizers.append(self.ent_coef_optimizer)
        return tensors, optimizers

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
        snapshot = _TensorSnapshot(tensors, optimizers)
        critic_params, target_params = list(self.critic.parameters()), list(self.critic_target.parameters())
        n_updates = len(critic_batches)
        critic_losses, actor_losses, ent_coefs, ent_coef_losses = [], [], [], []
        for step in range(n_updates):
            ent_coef = self._ent_coef()
            ent_coefs.append(ent_coef)
            critic_loss = self._critic_loss(
                critic_batches[step], self.actor, self.critic, self.critic_target, ent_coef, self.gamma
            )
            self.critic.optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()
            self.critic.optimizer.step()
            critic_losses.append(critic_loss.detach())

            actor_loss, log_prob = self._actor_loss(
                actor_starts[step],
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
            actor_losses.append(actor_loss.detach())

            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef_losses.append(self._temperature_step(log_prob))

            if step % self.target_update_interval == 0:
                _soft_update(target_params, critic_params, self.tau)
                if self.batch_norm_stats:
                    polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        losses = [*critic_losses, *actor_losses, *ent_coef_losses]
        if not _all_finite([*losses, *snapshot.current_tensors()]):
            snapshot.restore()
            self._n_skipped_train_calls += 1
            critic_loss, actor_loss = th.stack(critic_losses).mean().item(), th.stack(actor_losses).mean().item()
            message = (
                "POMP: non-finite values (NaN/inf) in the critic/actor updates: the updates of this train() call "
                "were undone. Likely causes: unnormalised or huge rewards, a termination function that misses "
                "terminal states (the critic then bootstraps through them and explodes), a dynamics model that "
                "blows up under the actor's actions, or a too large learning rate."
            )
            logger.warning(
                "%s (step %d, %d updates, mean critic loss %.3g, actor loss %.3g, %d skipped calls so far)",
                message,
                self._agent_timesteps,
                n_updates,
                critic_loss,
                actor_loss,
                self._n_skipped_train_calls,
            )
            # Constant text: Python's default filter shows it once, the logger has every occurrence.
            warnings.warn(message, RuntimeWarning, stacklevel=3)
            self.logger.record("reliability/n_skipped_train_calls", self._n_skipped_train_calls)
            return
        self._n_updates += n_updates
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", th.stack(ent_coefs).mean().item())
        self.logger.record("train/actor_loss", th.stack(actor_losses).mean().item())
        self.logger.record("train/critic_loss", th.stack(critic_losses).mean().item())
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", th.stack(ent_coef_losses).mean().item())
        self.logger.record("model/buffer_size", self.model_buffer.size())

    def learn(
        self: SelfPOMP,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "POMP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPOMP:
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        except BaseException as error:
            # A Ctrl-C (or an error) can land between env.step() and storing that step's transition, leaving
            # the env one step ahead of `_last_obs`. Resetting the env at the next learn() avoids storing a
            # transition that joins two unrelated states. The rest stays usable: an interrupted model fit
            # restores the previous model, policy updates already applied are kept.
            self._last_obs = None  # type: ignore[assignment]
            logger.warning(
                "POMP.learn stopped at step %d by %s; the agent is usable and can be saved, the next learn() "
                "resets the env.",
                self.num_timesteps,
                type(error).__name__,
            )
            raise

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        self._check_transition(buffer_action, new_obs, reward, dones, infos)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _check_transition(
        self,
        action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Count and warn about real transitions holding NaN/inf or huge values (kept out of training batches)."""
        limit = self.max_abs_transition_value
        n_envs = len(dones)

        def ok(x: Any) -> np.ndarray:
            x = np.asarray(x, dtype=np.float64).reshape(n_envs, -1)
            return np.isfinite(x).all(axis=1) if limit is None else (np.abs(x) <= float(limit)).all(axis=1)

        ok_next = ok(new_obs)
        for i, done in enumerate(dones):
            terminal = infos[i].get("terminal_observation") if done else None
            if terminal is not None:
                ok_next[i] = ok(np.broadcast_to(np.asarray(terminal), (n_envs, *np.shape(terminal))))[0]
        parts = {
            "reward": ok(reward),
            "observation": ok(self._last_obs),
            "next observation": ok_next,
            "action": ok(action),
        }
        valid = np.logical_and.reduce(list(parts.values()))
        if valid.all():
            return
        n_bad = int((~valid).sum())
        self._n_invalid_transitions += n_bad
        which = ", ".join(name for name, good in parts.items() if not good.all())
        bound = "NaN/inf" if limit is None else f"NaN/inf or |value| > {limit:g}"
        message = (
            f"POMP: the env returned {bound} in a transition's {which}: such transitions are stored but kept out "
            "of model fits, model rollouts and critic/actor batches. Likely causes: a broken env or wrapper, "
            "simulator instability, or unnormalised huge rewards/observations (raise max_abs_transition_value "
            "if such values are legitimate)."
        )
        logger.warning(
            "%s (step %d, env index %s, %d such transitions so far)",
            message,
            self.num_timesteps,
            np.flatnonzero(~valid).tolist(),
            self._n_invalid_transitions,
        )
        warnings.warn(message, RuntimeWarning, stacklevel=2)
        if getattr(self, "_logger", None) is not None:
            self.logger.record("reliability/n_invalid_transitions", self._n_invalid_transitions)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, with the input and output checks of :meth:`POMPPolicy.predict` (logged here)."""
        before = (self.policy.n_nonfinite_obs, self.policy.n_nonfinite_actions)
        try:
            return self.policy.predict(observation, state, episode_start, deterministic)
        finally:
            after = (self.policy.n_nonfinite_obs, self.policy.n_nonfinite_actions)
            if after != before and getattr(self, "_logger", None) is not None:
                self.logger.record("reliability/n_nonfinite_obs", after[0])
                self.logger.record("reliability/n_nonfinite_actions", after[1])

    # ------------------------------------------------------------------ persistence
    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "dynamics",
            "model_buffer",
            "_pending_rng_state",
            "_critic_loss",
            "_actor_loss",
            "batch_norm_stats",
            "batch_norm_stats_target",
        ]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """
        SB3's ``save``, written atomically (temporary file, then ``os.replace``) and with the process-wide RNG
        states (torch, numpy, python, action space) so that a resumed run continues the same random streams.
        """
        # A loaded agent that has not trained yet keeps the streams of the run it was loaded from.
        pending = self.__dict__.get("_pending_rng_state")
        self._saved_rng_state = pending if pending is not None else capture_rng_state(self.action_space)
        # Integer state leaves get_parameters() (float tensors only) and travels in the zip's data instead.
        self._policy_integer_state = self._integer_state()
        self._refresh_vec_normalize_stats(training=False)
        try:
            _atomic_write(path, "zip", lambda file: super(POMP, self).save(file, exclude=exclude, include=include))
        finally:
            self.__dict__.pop("_saved_rng_state", None)
            self.__dict__.pop("_policy_integer_state", None)

    def _integer_state(self) -> dict[str, Any]:
        """The policy's non-floating-point state (the ensemble's ``elites`` and ``n_fits``, batch-norm counters)."""
        return {name: t.tolist() for name, t in self.policy.state_dict().items() if not t.is_floating_point()}

    def get_parameters(self) -> dict[str, dict]:
        """
        SB3's ``get_parameters`` with floating-point tensors only in the policy's state dict, so that code that
        treats every entry as a parameter (``th.rand_like(p)``, averaging, ...) works. The integer state (the
        ensemble's ``elites`` and ``n_fits``, batch-norm ``num_batches_tracked``) is saved in the zip's data by
        :meth:`save` and restored by :meth:`load`; ``model.policy.state_dict()`` still holds everything.
        """
        params = super().get_parameters()
        params["policy"] = type(params["policy"])(
            (name, t) for name, t in params["policy"].items() if t.is_floating_point()
        )
        return params

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        SB3's ``set_parameters``, for the float-only state dicts of :meth:`get_parameters` as well as for full ones
        (zips saved before the integer state moved to the data still load). Integer entries missing from the
        policy's state dict come from the zip's data when loading a zip, else keep their current values.

        :param load_path_or_dict: A zip saved by :meth:`save`, or a dict as returned by :meth:`get_parameters`.
        :param exact_match: As in SB3: every float parameter of every module must be given.
        :param device: Device to load the tensors on.
        """
        integer_state = self.__dict__.pop("_policy_integer_state", None)  # set by load() from the zip's data
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
        else:
            data, params, _ = load_from_zip_file(load_path_or_dict, device=device)
            integer_state = (data or {}).get("_policy_integer_state")
        if "policy.dynamics.optimizer" in params:  # zips saved before the trainer left the ensemble (issue 14)
            params["policy.dynamics_trainer.optimizer"] = params.pop("policy.dynamics.optimizer")
        if isinstance(params.get("policy"), dict):
            params["policy"] = self._with_integer_state(params["policy"], integer_state)
        super().set_parameters(params, exact_match=exact_match, device=device)

    def _with_integer_state(self, state: dict[str, th.Tensor], integer_state: dict[str, Any] | None) -> dict:
        """``state`` completed with the policy's integer entries it lacks (from ``integer_state``, else current)."""
        full = type(state)(state)
        for name, current in self.policy.state_dict().items():
            if current.is_floating_point() or name in full:
                continue
            if integer_state is not None and name in integer_state:
                value = th.as_tensor(integer_state[name], dtype=current.dtype)
                if value.shape != current.shape:
                    raise ValueError(
                        f"POMP.set_parameters: the saved {name} has shape {tuple(value.shape)}, this agent's "
                        f"{tuple(current.shape)}: the zip was saved by an agent with other settings "
                        "(e.g. n_elites); load it with POMP.load instead."
                    )
                full[name] = value
            else:
                full[name] = current.clone()
        return full

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """SB3's ``save_replay_buffer``, written atomically (the model buffer is not saved: see docs/reliability.md)."""
        assert self.replay_buffer is not None, "The replay buffer is not defined"
        _atomic_write(path, "pkl", lambda file: save_to_pkl(file, self.replay_buffer, self.verbose))

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        SB3's ``load_replay_buffer`` with clear errors: a truncated or corrupted file, or a buffer whose spaces
        do not match this agent, raises a ``ValueError`` naming the file and leaves the current buffer in place.
        """
        try:
            buffer = load_from_pkl(path, self.verbose)
        except FileNotFoundError:
            raise
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as e:
            raise ValueError(f"POMP.load_replay_buffer: could not read {path} (truncated or corrupted?): {e!r}") from e
        if not isinstance(buffer, ReplayBuffer):
            kind = type(buffer).__name__
            raise ValueError(f"POMP.load_replay_buffer: {path} holds a {kind}, not an SB3 ReplayBuffer.")
        if tuple(buffer.obs_shape) != tuple(self.observation_space.shape) or buffer.action_dim != self._action_dim:
            raise ValueError(
                f"POMP.load_replay_buffer: {path} holds observations {tuple(buffer.obs_shape)} and actions of size "
                f"{buffer.action_dim}, this agent has {tuple(self.observation_space.shape)} and {self._action_dim}."
            )
        if not hasattr(buffer, "handle_timeout_termination"):  # pragma: no cover - SB3 < 2.1 buffers
            buffer.handle_timeout_termination = False
            buffer.timeouts = np.zeros_like(buffer.dones)
        buffer.device = self.device
        self.replay_buffer = buffer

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
        SB3's ``load`` with clear errors (a ``ValueError`` naming the file for a truncated or corrupted zip
        and for a zip saved by another algorithm) and an exact resume of the random streams.

        :param resume_rng: Restore the torch/numpy/python/action-space RNG states saved in the zip at the
            next ``learn()`` (so that ``learn(N); save; load; learn(M)`` draws what ``learn(N + M)`` draws).
            ``None`` (default): restore unless a ``seed`` is passed, which then wins.
        :param kwargs: As in SB3 (attributes to change, e.g. ``learning_starts=0``).
        """
        _check_model_zip(path)
        try:
            model = super().load(
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, KeyError) as error:
            raise ValueError(f"POMP.load: could not load {path}: {error}") from error
        rng_state = model.__dict__.pop("_saved_rng_state", None)
        if resume_rng is None:
            resume_rng = "seed" not in kwargs
        if resume_rng and isinstance(rng_state, dict):
            model._pending_rng_state = rng_state
        return model

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "policy.dynamics_trainer.optimizer"]
        if self.ent_coef_optimizer is not None:
            state_dicts.append("ent_coef_optimizer")
            return state_dicts, ["log_ent_coef"]
        return state_dicts, ["ent_coef_tensor"]
