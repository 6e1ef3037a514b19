"""POMP's constructor arguments: SAC's that POMP honours or refuses, POMP's own checks, the ensemble's arguments."""

from __future__ import annotations

import logging
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecEnv

from sb3_pomp.buffers import ModelReplayBuffer
from sb3_pomp.model_settings import ModelSettings
from sb3_pomp.pomp.compilation import compile_scope
from sb3_pomp.pomp.model_pipeline import RolloutSettings, model_buffer_capacity
from sb3_pomp.pomp.policies import NONFINITE_OBS_MODES
from sb3_pomp.pomp.update import UpdateSettings
from sb3_pomp.termination import TerminationFn, is_learned_termination
from sb3_pomp.termination_lookup import env_id_of, termination_fn_for_env

if TYPE_CHECKING:
    from sb3_pomp.pomp.pomp import POMP

logger = logging.getLogger(__name__)


def check_observation_space(space: spaces.Space) -> None:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(
            f"POMP needs a flat 1-D Box observation space, got {space}. Flatten Dict observations with "
            "gymnasium.wrappers.FlattenObservation; image observations are not supported by the dynamics model."
        )


#: N_p when neither ``n_policy_updates`` nor ``gradient_steps`` is given (the paper's value).
DEFAULT_N_POLICY_UPDATES = 10


def resolve_update_rate(gradient_steps: Any, n_policy_updates: Any) -> tuple[int, int | None]:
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


def refuse_unsupported_sac_arguments(
    optimize_memory_usage: bool,
    n_steps: int,
    use_sde: bool,
    replay_buffer_class: type[ReplayBuffer] | None,
    sde_sample_freq: int = -1,
    use_sde_at_warmup: bool = False,
) -> None:
    """
    Refuse the SAC arguments POMP cannot honour, with what to do instead (their default values pass); log that
    gSDE's other two arguments have no effect when they are set.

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
            "sb3_pomp.pomp.policies.squashed_gaussian_log_prob) all assume the squashed Gaussian with independent "
            "noise at every step, which gSDE replaces by a state-dependent noise matrix resampled every "
            "sde_sample_freq steps. Leave use_sde=False: POMP explores with the stochastic policy and the "
            "planner's stochastic selection; add action_noise=... for more."
        )
    if sde_sample_freq != -1 or use_sde_at_warmup:
        logger.info(
            "POMP: sde_sample_freq=%s and use_sde_at_warmup=%s have no effect: gSDE (use_sde) is not supported.",
            sde_sample_freq,
            use_sde_at_warmup,
        )


def check_hyperparameters(algo: POMP) -> None:
    """
    Refuse, with what was wrong, POMP settings out of their range (called when the model is set up).

    :param algo: The agent whose attributes are checked.
    :raises ValueError: For the first setting out of range.
    """

    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ValueError(f"POMP: {msg}")

    need(
        algo.n_policy_updates is None or int(algo.n_policy_updates) >= 1,
        f"n_policy_updates must be >= 1, got {algo.n_policy_updates}.",
    )
    need(int(algo.horizon) >= 1, f"horizon must be >= 1, got {algo.horizon}.")
    need(0.0 <= float(algo.real_ratio) <= 1.0, f"real_ratio must be in [0, 1], got {algo.real_ratio}.")
    need(int(algo.model_train_freq) >= 1, f"model_train_freq must be >= 1, got {algo.model_train_freq}.")
    need(int(algo.rollout_batch_size) >= 1, f"rollout_batch_size must be >= 1, got {algo.rollout_batch_size}.")
    need(int(algo.model_buffer_retain) >= 1, f"model_buffer_retain must be >= 1, got {algo.model_buffer_retain}.")
    need(
        1 <= int(algo.n_elites) <= int(algo.n_ensemble),
        f"n_elites must be in [1, n_ensemble={algo.n_ensemble}], got {algo.n_elites}.",
    )
    need(algo.batch_size >= 1, f"batch_size must be >= 1, got {algo.batch_size}.")
    need(
        compile_scope(algo.compile_updates) is not None,
        f"compile_updates must be False, True, 'losses' or 'update', got {algo.compile_updates!r}.",
    )
    need(
        algo.nonfinite_obs in NONFINITE_OBS_MODES,
        f"nonfinite_obs must be one of {NONFINITE_OBS_MODES}, got {algo.nonfinite_obs!r}.",
    )
    need(
        algo.max_abs_transition_value is None or float(algo.max_abs_transition_value) > 0,
        f"max_abs_transition_value must be > 0 or None, got {algo.max_abs_transition_value}.",
    )
    if algo.optimize_memory_usage:
        raise ValueError("POMP: optimize_memory_usage=True is not supported (the model needs next_observations).")
    check_observation_space(algo.observation_space)


#: The model settings that POMP's own arguments set (``model_kwargs`` sets the others).
POMP_MODEL_SETTINGS = (
    "n_members",
    "n_elites",
    "hidden_sizes",
    "learning_rate",
    "batch_size",
    "holdout_ratio",
    "max_holdout",
    "max_epochs",
    "steps_per_fit",
)


def model_settings(algo: POMP) -> ModelSettings:
    """
    The learned model's settings from POMP's arguments (``n_ensemble``, ``n_elites``, ``model_*``) and, for the
    others, ``model_kwargs``.

    :param algo: The agent.
    :raises ValueError: When ``model_kwargs`` sets one that POMP has an argument for, or one that is no setting.
    """
    settings = ModelSettings(
        n_members=int(algo.n_ensemble),
        n_elites=int(algo.n_elites),
        hidden_sizes=tuple(algo.model_hidden_sizes),
        learning_rate=float(algo.model_learning_rate),
        batch_size=int(algo.model_batch_size),
        holdout_ratio=float(algo.model_holdout_ratio),
        max_holdout=int(algo.model_max_holdout),
        max_epochs=algo.model_max_epochs,
        steps_per_fit=algo.model_fit_steps,
    )
    clash = sorted(set(POMP_MODEL_SETTINGS) & set(algo.model_kwargs))
    if clash:
        raise ValueError(
            f"model_kwargs sets {clash}, which POMP sets from its own arguments: use those (n_ensemble=, n_elites=, "
            "model_hidden_sizes=, model_learning_rate=, model_batch_size=, model_holdout_ratio=, model_max_holdout=, "
            "model_max_epochs=, model_fit_steps=)."
        )
    return settings.replace(algo.model_kwargs)


def model_buffer(algo: POMP) -> ModelReplayBuffer:
    """
    The model buffer of an agent: first in first out over the last ``model_buffer_retain`` refits' rollouts
    (MBPO's model pool), or an explicit ``model_buffer_size`` in transitions (FIFO over transitions only).
    """
    capacity = model_buffer_capacity(
        algo.rollout_batch_size, algo.rollout_length, algo.model_buffer_retain, algo.model_buffer_size
    )
    retain = None if algo.model_buffer_size is not None else int(algo.model_buffer_retain)
    return ModelReplayBuffer(capacity, algo._obs_dim, algo._action_dim, algo.device, retain=retain)


def rollout_settings(algo: POMP) -> RolloutSettings:
    """One refit's rollouts and one ``train()`` call's critic batches, from the agent's arguments."""
    return RolloutSettings(
        int(algo.rollout_batch_size), algo.rollout_length, int(algo.batch_size), float(algo.real_ratio)
    )


def update_settings(algo: POMP) -> UpdateSettings:
    """The update's settings from the agent's arguments (read at every ``train()`` call: they may change)."""
    clip, max_norm = algo.actor_grad_clip_value, algo.actor_max_grad_norm
    return UpdateSettings(
        gamma=float(algo.gamma),
        horizon=int(algo.horizon),
        tau=float(algo.tau),
        target_entropy=float(algo.target_entropy),
        actor_grad_clip_value=None if clip is None else float(clip),
        actor_max_grad_norm=None if max_norm is None else float(max_norm),
    )


def termination_fn_for_agent(env: VecEnv) -> TerminationFn | None:
    """
    The termination function of the agent's env (raw observations, also under ``VecNormalize``), or ``None``
    with a warning that model rollouts, the MAAC loss and the planner will assume no termination.

    :param env: The agent's (vectorised) env.
    """
    fn = termination_fn_for_env(env, allow_vec_normalize=True)
    if fn is None:
        message = (
            f"POMP: no termination function is known for env {env_id_of(env)!r}; model rollouts, the "
            "MAAC loss and the planner will assume episodes never terminate. If this env can terminate, pass "
            "`termination_fn=fn` with fn(obs, action, next_obs) -> bool tensor."
        )
        warnings.warn(message, stacklevel=3)
        logger.warning(message)
    return fn


def resolve_termination(
    termination_fn: TerminationFn | str | None, env: VecEnv | None, obs_dim: int, action_dim: int
) -> tuple[TerminationFn | None, bool]:
    """
    The termination rule of a new agent: the user's function (checked), the env's written rule, or a learned
    rule (asked for, or where no rule is known: logged).

    :param termination_fn: The agent's ``termination_fn`` argument.
    :param env: The agent's env.
    :param obs_dim: The observation size (to check a function on a batch).
    :param action_dim: The action size.
    :return: ``(the function, None when learned; whether it is learned)``.
    """
    if is_learned_termination(termination_fn, obs_dim, action_dim):
        return None, True
    if termination_fn is not None:
        return termination_fn, False  # type: ignore[return-value]
    rule = termination_fn_for_env(env, allow_vec_normalize=True) if env is not None else None
    if rule is not None:
        return rule, False
    logger.warning(
        "POMP: no termination rule is known for env %r: learning one from the real buffer's terminations "
        "(termination_fn='learned'; pass termination_fn=fn to use your own).",
        env_id_of(env),
    )
    return None, True
