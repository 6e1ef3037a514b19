"""
Saving and loading a POMP agent (docs/reliability.md): what the zip holds besides SB3's own data (RNG states for
an exact resume, the policy's integer state, the parts' counters), the conversion of older zips (in one place:
:func:`upgrade_saved_data` and :func:`upgrade_params`), float-only parameters, and checked buffer files.
"""

from __future__ import annotations

import io
import logging
import pathlib
import pickle
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file

from sb3_pomp.buffers import ModelReplayBuffer
from sb3_pomp.decision_rule import DEFAULT_ENTROPY_BONUS, DecisionSettings
from sb3_pomp.pomp.safety import atomic_write, capture_rng_state

logger = logging.getLogger(__name__)

#: The version of what a POMP zip's data holds: 2 since issue 32 (the parts' counters under
#: ``_model_pipeline_state`` and ``_learner_state``, the trainers' optimisers under ``model_pipeline.``); 3 since
#: the refits' stopping rule scores the holdout by NLL by default (zips of versions 1 and 2 keep the MSE that they
#: were refit with: ``model_kwargs["holdout_metric"] = "mse"``); 4 since the decision rule's settings are the
#: ``decision`` argument (a :class:`~sb3_pomp.decision_rule.DecisionSettings`), apart from ``planner_kwargs``, which
#: carried both before. Zips without the key are version 1 (every earlier one). Older versions are converted by
#: :func:`upgrade_saved_data` and :func:`upgrade_params`, each recorded in ``tests/data`` and loaded by a test.
SAVE_FORMAT = 4

#: Attributes of a POMP agent that the zip's data does not hold: rebuilt by ``_setup_model`` from the saved
#: settings, saved by SB3 as state dicts, or added by :func:`saved_extras` under other names.
EXCLUDED_PARAMS = (
    "actor",
    "critic",
    "critic_target",
    "dynamics",
    "model_buffer",
    "model_pipeline",
    "learner",
    "_pending_rng_state",
)

#: Zips saved before the model pipeline owned its counters (issue 32) hold them as agent attributes.
_LEGACY_PIPELINE_KEYS = {
    "_last_model_fit_timestep": "last_fit_timestep",
    "_n_model_fits": "n_fits",
    "_n_failed_model_fits": "n_failed_fits",
    "_last_fit_info": "last_fit_info",
    "_last_termination_fit_info": "last_termination_fit_info",
    "_warned_few_terminations": "warned_few_terminations",
}


def excluded_save_params(learned_termination: bool) -> list[str]:
    """:data:`EXCLUDED_PARAMS`, and the termination rule when it is learned (the policy's module, saved in
    ``policy.pth``)."""
    return [*EXCLUDED_PARAMS, *(["termination_fn"] if learned_termination else [])]


def torch_save_params(policy: BasePolicy, temperature_learned: bool) -> tuple[list[str], list[str]]:
    """SB3's ``_get_torch_save_params`` for POMP (SAC's names for the temperature, so that zips stay SAC-like)."""
    state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "model_pipeline.trainer.optimizer"]
    if getattr(policy, "termination_model", None) is not None:
        state_dicts.append("model_pipeline.termination_trainer.optimizer")
    if temperature_learned:
        return [*state_dicts, "ent_coef_optimizer"], ["log_ent_coef"]
    return state_dicts, ["ent_coef_tensor"]


def saved_extras(
    pending_rng_state: dict[str, Any] | None,
    action_space: spaces.Space,
    policy: BasePolicy,
    parts_state: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """
    What ``save`` adds to SB3's data.

    :param pending_rng_state: The RNG states of the run a loaded agent came from, while it has not trained yet
        (they are kept); ``None``: the process's states now.
    :param action_space: The agent's action space (its sampler's state is saved too).
    :param policy: The policy, whose integer state leaves ``get_parameters`` and is saved here.
    :param parts_state: ``{"_model_pipeline_state": ..., "_learner_state": ...}``, the parts' counters.
    """
    rng_state = pending_rng_state if pending_rng_state is not None else capture_rng_state(action_space)
    return {
        "_save_format": SAVE_FORMAT,
        "_saved_rng_state": rng_state,
        "_policy_integer_state": integer_state(policy),
        **parts_state,
    }


def upgrade_saved_data(data: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    Take the parts' saved counters out of a loaded agent's data (its ``__dict__``), converting older zips: the
    one place where saved formats meet today's.

    :param data: The agent's attributes after SB3 restored the zip's data (nothing for a new agent).
    :return: ``(model pipeline state, learner state)`` for their ``load_state_dict``.
    """
    version = int(data.pop("_save_format", 1 if "_n_model_fits" in data else SAVE_FORMAT))
    if version > SAVE_FORMAT:
        raise ValueError(
            f"POMP.load: the zip's save format is {version}, this sb3_pomp reads up to {SAVE_FORMAT}: upgrade sb3_pomp."
        )
    pipeline = data.pop("_model_pipeline_state", None)
    learner = data.pop("_learner_state", None)
    if version == 1:  # the counters were the agent's attributes
        pipeline = {new: data.pop(old) for old, new in _LEGACY_PIPELINE_KEYS.items() if old in data}
        skipped = data.pop("_n_skipped_train_calls", None)
        learner = {} if skipped is None else {"n_skipped_calls": skipped}
    if version < 3 and "model_kwargs" in data:
        # Refit by the MSE-scored stopping rule (issue 31's first fix) or by the older rule: keep the MSE.
        data["model_kwargs"] = {"holdout_metric": "mse", **data["model_kwargs"]}
    if "dynamics_kwargs" in data.get("policy_kwargs", {}):  # before the model settings were typed (issue 32)
        data["policy_kwargs"] = {k: v for k, v in data["policy_kwargs"].items() if k != "dynamics_kwargs"}
    if version < 4:  # planner_kwargs carried the decision rule's settings too
        data["decision"], data["planner_kwargs"] = _split_planner_kwargs(data.get("planner_kwargs") or {}, data)
    return pipeline or {}, learner or {}


def _split_planner_kwargs(saved: dict[str, Any], data: dict[str, Any]) -> tuple[DecisionSettings, dict[str, Any]]:
    """A format 1-3 zip's ``planner_kwargs`` as ``(decision, planner_kwargs)``."""
    if "entropy_bonus" not in saved:
        # Saved when D3P's objective had the entropy bonus in both modes: it keeps that objective.
        saved = {**saved, "entropy_bonus": "always"}
        if data.get("planner") is not None:
            logger.info(
                "POMP: this model was saved when D3P's objective had the entropy bonus in both modes; it keeps it "
                "(entropy_bonus='always'). For today's default, without the bonus in the evaluation decision, call "
                "model.set_planner(model.planner, decision=dict(entropy_bonus=%r), **model.planner_kwargs).",
                DEFAULT_ENTROPY_BONUS,
            )
    return DecisionSettings.split(saved)


#: Where the trainers' optimisers were saved before (the ensemble's until issue 14, the policy's trainers' until
#: issue 32) -> where they are now.
_LEGACY_OPTIMIZER_NAMES = {
    "policy.dynamics.optimizer": "model_pipeline.trainer.optimizer",
    "policy.dynamics_trainer.optimizer": "model_pipeline.trainer.optimizer",
    "policy.termination_trainer.optimizer": "model_pipeline.termination_trainer.optimizer",
}


def upgrade_params(params: dict[str, Any]) -> dict[str, Any]:
    """The state dicts of a zip under today's names (:data:`_LEGACY_OPTIMIZER_NAMES`)."""
    return {_LEGACY_OPTIMIZER_NAMES.get(name, name): value for name, value in params.items()}


def integer_state(policy: BasePolicy) -> dict[str, Any]:
    """The policy's non-floating-point state (the ensemble's ``elites`` and ``n_fits``, batch-norm counters)."""
    return {name: t.tolist() for name, t in policy.state_dict().items() if not t.is_floating_point()}


def float_state(state: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """A state dict with its floating-point tensors only (the type, e.g. ``OrderedDict``, kept)."""
    return type(state)((name, t) for name, t in state.items() if t.is_floating_point())


def with_integer_state(
    policy: BasePolicy, state: dict[str, th.Tensor], saved: dict[str, Any] | None
) -> dict[str, th.Tensor]:
    """
    ``state`` completed with the policy's integer entries it lacks: from ``saved`` (a zip's data), else the
    policy's current values.

    :raises ValueError: When a saved entry's shape differs from the policy's (another ``n_elites``).
    """
    full = type(state)(state)
    for name, current in policy.state_dict().items():
        if current.is_floating_point() or name in full:
            continue
        if saved is not None and name in saved:
            value = th.as_tensor(saved[name], dtype=current.dtype)
            if value.shape != current.shape:
                raise ValueError(
                    f"POMP.set_parameters: the saved {name} has shape {tuple(value.shape)}, this agent's "
                    f"{tuple(current.shape)}: the zip was saved by an agent with other settings (e.g. n_elites); "
                    "load it with POMP.load instead."
                )
            full[name] = value
        else:
            full[name] = current.clone()
    return full


def parameters_to_set(
    policy: BasePolicy,
    source: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
    integer_state: dict[str, Any] | None,
    device: th.device | str,
) -> dict[str, Any]:
    """
    The state dicts ``POMP.set_parameters`` gives SB3's: from a dict (:meth:`get_parameters`' float-only or full
    state dicts) or a zip, under today's names, with the policy's integer entries from the zip's data (else
    ``integer_state``, else their current values).
    """
    if isinstance(source, dict):
        params = dict(source)
    else:
        data, params, _ = load_from_zip_file(source, device=device)
        integer_state = (data or {}).get("_policy_integer_state")
    params = upgrade_params(params)
    if isinstance(params.get("policy"), dict):
        params["policy"] = with_integer_state(policy, params["policy"], integer_state)
    return params


def keep_saved_rng_state(model: Any, resume: bool) -> None:
    """After a load: keep the zip's RNG states for the next ``learn()`` when ``resume`` (else drop them)."""
    rng_state = model.__dict__.pop("_saved_rng_state", None)
    if resume and isinstance(rng_state, dict):
        model._pending_rng_state = rng_state


def load_checked_replay_buffer(
    path: str | pathlib.Path | io.BufferedIOBase,
    verbose: int,
    observation_space: spaces.Space,
    action_dim: int,
    device: th.device,
) -> ReplayBuffer:
    """
    SB3's ``load_from_pkl`` for a replay buffer, with clear errors.

    :raises ValueError: For a truncated or corrupted file, one holding something else than an SB3
        ``ReplayBuffer``, or a buffer of other spaces (naming the file).
    """
    try:
        buffer = load_from_pkl(path, verbose)
    except FileNotFoundError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as e:
        raise ValueError(f"POMP.load_replay_buffer: could not read {path} (truncated or corrupted?): {e!r}") from e
    if not isinstance(buffer, ReplayBuffer):
        kind = type(buffer).__name__
        raise ValueError(f"POMP.load_replay_buffer: {path} holds a {kind}, not an SB3 ReplayBuffer.")
    if tuple(buffer.obs_shape) != tuple(observation_space.shape) or buffer.action_dim != action_dim:  # type: ignore[arg-type]
        raise ValueError(
            f"POMP.load_replay_buffer: {path} holds observations {tuple(buffer.obs_shape)} and actions of size "
            f"{buffer.action_dim}, this agent has {tuple(observation_space.shape)} and {action_dim}."  # type: ignore[arg-type]
        )
    if not hasattr(buffer, "handle_timeout_termination"):  # pragma: no cover - SB3 < 2.1 buffers
        buffer.handle_timeout_termination = False
        buffer.timeouts = np.zeros_like(buffer.dones)
    buffer.device = device
    return buffer


def save_model_buffer(buffer: ModelReplayBuffer, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Write a model buffer's state atomically (:meth:`ModelReplayBuffer.state_dict`)."""
    atomic_write(path, "pt", lambda file: th.save(buffer.state_dict(), file))


def load_model_buffer(buffer: ModelReplayBuffer, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Restore a model buffer written by :func:`save_model_buffer` (a ``ValueError`` for a bad file or one of
    other settings)."""
    try:
        state = th.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError) as e:
        raise ValueError(f"POMP.load_model_buffer: could not read {path} (truncated or corrupted?): {e!r}") from e
    buffer.load_state_dict(state)
