"""
Optuna search space of POMP for ``python -m rl_zoo3.train --algo pomp -optimize``.

Searched (Optuna parameter name -> POMP hyper-parameter):

- ``horizon`` -> ``horizon`` (H of the MAAC actor loss, 1..5; the paper uses 3-4),
- ``n_policy_updates`` -> ``n_policy_updates`` (N_p, 1..20, log scale; the paper uses 10; it replaces a
  configured ``gradient_steps``),
- ``real_ratio`` -> ``real_ratio`` (0.01..0.5, log scale; the authors use 0.05),
- ``rollout_length`` -> ``rollout_length`` (constant model rollout length, 1..10),
- ``learning_rate`` (1e-4..1e-3, log), ``batch_size_pow`` -> ``batch_size = 2**pow`` (64..512),
  ``one_minus_gamma`` -> ``gamma = 1 - x`` (1e-3..5e-2, log), as for SAC,
- only when the configured agent has a decision-time planner (``planner`` set in the YAML or ``-params``):
  ``planner_n_iterations`` -> ``planner_kwargs["n_iterations"]`` (N_d, 1..10) and, for D3P,
  ``planner_max_improvement`` -> ``planner_kwargs["max_improvement"]`` (the step-size bound Delta_max,
  1..100, log; the paper uses 10-50). Sampled planner keys are merged into the configured ``planner_kwargs``.

As for every rl_zoo3 algorithm, sampled values override the YAML and ``-params`` values; everything else
(model size, ``model_train_freq``, ``rollout_batch_size``, ...) is taken from the configuration.

Distributed search: start the same command in several processes or machines with a shared storage, e.g.
``--storage logs/pomp_study.log --study-name pomp-hopper`` (Optuna journal file; use an NFS path or an
RDB URL such as ``sqlite:///pomp.db`` / ``postgresql://...`` across machines).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator
from typing import Any

__all__ = ["configured_defaults", "convert_pomp_params", "sample_pomp_params"]

#: Planner kwargs searched per planner: ``n_iterations`` for all, ``max_improvement`` only for D3P.
_PLANNER_PREFIX = "planner_"

_DEFAULTS: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("sb3_pomp_zoo_defaults", default=None)


@contextlib.contextmanager
def configured_defaults(hyperparams: dict[str, Any]) -> Iterator[None]:
    """
    Make the configured (YAML + ``-params``) hyper-parameters visible to :func:`sample_pomp_params` during one
    trial, so that it knows whether a planner is configured and merges ``planner_kwargs``.

    :param hyperparams: The experiment's model keyword arguments.
    """
    token = _DEFAULTS.set(dict(hyperparams))
    try:
        yield
    finally:
        _DEFAULTS.reset(token)


def sample_pomp_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """
    Sample POMP hyper-parameters (rl_zoo3 ``HYPERPARAMS_SAMPLER`` signature).

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused).
    :param n_envs: Number of envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused: POMP does not support HER).
    :return: Keyword arguments for ``POMP``.
    """
    defaults = _DEFAULTS.get() or {}
    params: dict[str, Any] = {
        "horizon": trial.suggest_int("horizon", 1, 5),
        "n_policy_updates": trial.suggest_int("n_policy_updates", 1, 20, log=True),
        "real_ratio": trial.suggest_float("real_ratio", 0.01, 0.5, log=True),
        "rollout_length": trial.suggest_int("rollout_length", 1, 10),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 6, 9),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 5e-2, log=True),
    }
    planner = defaults.get("planner")
    if planner is not None:
        params["planner_n_iterations"] = trial.suggest_int("planner_n_iterations", 1, 10)
        if planner == "d3p":
            params["planner_max_improvement"] = trial.suggest_float("planner_max_improvement", 1.0, 100.0, log=True)
    trial.set_user_attr("gamma", 1 - params["one_minus_gamma"])
    trial.set_user_attr("batch_size", 2 ** params["batch_size_pow"])
    return convert_pomp_params(params)


def convert_pomp_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn Optuna parameters into POMP keyword arguments (rl_zoo3 ``HYPERPARAMS_CONVERTER`` signature, used by
    the sampler and by ``--storage ... --study-name ... --trial-id N`` to train with a trial's values).

    :param sampled_params: Optuna parameter values (``trial.params``).
    :return: Keyword arguments for ``POMP``; planner values are merged into the configured
        ``planner_kwargs`` while a trial runs.
    """
    hyperparams = dict(sampled_params)
    if "one_minus_gamma" in hyperparams:
        hyperparams["gamma"] = 1 - hyperparams.pop("one_minus_gamma")
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    defaults = _DEFAULTS.get() or {}
    if "n_policy_updates" in hyperparams and defaults.get("gradient_steps") is not None:
        # The searched N_p replaces a configured gradient_steps (POMP refuses both at once).
        hyperparams["gradient_steps"] = None
    planner_keys = [key for key in hyperparams if key.startswith(_PLANNER_PREFIX)]
    planner_kwargs = {key[len(_PLANNER_PREFIX) :]: hyperparams.pop(key) for key in planner_keys}
    if planner_kwargs:
        hyperparams["planner_kwargs"] = {**dict(defaults.get("planner_kwargs") or {}), **planner_kwargs}
    return hyperparams
