"""
``ExperimentManager`` patches for ``--algo pomp`` (every other algorithm goes through the original code).

- Default config: rl_zoo3 looks for ``<rl_zoo3>/hyperparams/<algo>.yml`` unless ``--conf-file`` is given; for
  pomp the default becomes the plugin's ``pomp.yml`` (:func:`sb3_pomp.zoo.pomp_config_path`).
- Unknown hyper-parameter keys (a typo in the YAML or in ``-params``) raise a ``ValueError`` that names the key,
  the config file and the closest valid key, before any env or model is built.
- ``env_kwargs`` given in the YAML: rl_zoo3 2.9.2 applies them to the training env only (the evaluation env of
  ``--eval-freq`` gets ``{}``, which for Ant/Humanoid with truncated observations means a different observation
  space), and ``enjoy``/``record_video``/``push_to_hub`` only read ``env_kwargs`` from ``args.yml``. For pomp
  they are used for the evaluation env too (unless ``--eval-env-kwargs`` is given) and written to ``args.yml``.
- ``gradient_steps`` (SB3's updates per ``train()`` call) and ``n_policy_updates`` (POMP's updates per env step)
  set the same thing and POMP refuses both at once; a ``-params`` value of one replaces the other when it comes
  from the YAML (``pomp.yml`` sets ``n_policy_updates``, so ``-params gradient_steps:1`` just works), with a note.
- ``-optimize`` and ``--trial-id``: the sampled / the trial's planner values are merged into the configured
  ``planner_kwargs`` (YAML and ``-params``) instead of replacing the whole dict (see :mod:`sb3_pomp.zoo.sampler`);
  ``--trial-id 0`` works (rl_zoo3 2.9.2 ignores trial 0).
"""

from __future__ import annotations

import difflib
import functools
import inspect
import logging
from typing import Any

from sb3_pomp.zoo import ZOO_ALGO_NAME, pomp_config_path

__all__ = [
    "ZOO_ONLY_KEYS",
    "check_pomp_hyperparams",
    "patch_experiment_manager",
    "resolve_update_rate_keys",
    "valid_pomp_keys",
]

#: Keys that ``ExperimentManager`` removes before building the model, or after ``_preprocess_hyperparams``.
ZOO_ONLY_KEYS = frozenset({"noise_type", "noise_std"})
#: Constructor arguments the zoo passes itself (not allowed in the YAML).
_ZOO_PASSED = frozenset({"env", "tensorboard_log", "seed", "verbose", "device", "_init_setup_model", "self"})

_PATCHED_ATTR = "_sb3_pomp_patched"

logger = logging.getLogger(__name__)


def valid_pomp_keys() -> list[str]:
    """Hyper-parameters accepted in a pomp YAML entry or ``-params`` (constructor arguments and zoo keys)."""
    from sb3_pomp import POMP

    params = inspect.signature(POMP.__init__).parameters
    ctor = [name for name, p in params.items() if p.kind is p.POSITIONAL_OR_KEYWORD or p.kind is p.KEYWORD_ONLY]
    zoo = [
        "n_timesteps",
        "n_envs",
        "env_kwargs",
        "env_wrapper",
        "vec_env_wrapper",
        "callback",
        "frame_stack",
        "normalize",
        "monitor_kwargs",
        *sorted(ZOO_ONLY_KEYS),
    ]
    return sorted({*ctor, *zoo} - _ZOO_PASSED)


def check_pomp_hyperparams(hyperparams: dict[str, Any], source: str) -> None:
    """
    Raise if ``hyperparams`` has a key POMP does not know.

    :param hyperparams: Model keyword arguments (after rl_zoo3's pre-processing) or a raw YAML entry.
    :param source: Where the keys come from, for the message.
    :raises ValueError: Naming the first unknown key and the closest valid one.
    """
    reserved = sorted(set(hyperparams) & _ZOO_PASSED)
    if reserved:
        raise ValueError(
            f"POMP hyper-parameter {reserved[0]!r} in {source} is set by the zoo itself: use the command-line "
            "option instead (--seed, --device, --verbose, -tb)."
        )
    valid = valid_pomp_keys()
    unknown = sorted(set(hyperparams) - set(valid))
    if not unknown:
        return
    parts = []
    for key in unknown:
        close = difflib.get_close_matches(key, valid, n=1)
        parts.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ValueError(f"Unknown POMP hyper-parameter {', '.join(parts)} in {source}. Valid keys: {', '.join(valid)}.")


#: The two spellings of POMP's update rate (POMP refuses both at once).
_UPDATE_RATE_KEYS = ("gradient_steps", "n_policy_updates")


def resolve_update_rate_keys(hyperparams: dict[str, Any], overrides: dict[str, Any] | None) -> str | None:
    """
    Let a command-line (``-params``) update rate replace the configuration file's other spelling of it.

    ``gradient_steps`` (SB3's updates per ``train()`` call) and ``n_policy_updates`` (POMP's updates per env step)
    set the same thing, and POMP refuses both at once. When ``overrides`` gives exactly one of them and the
    configuration (``hyperparams`` minus ``overrides``) the other, the configuration's is dropped. Both given on the
    command line, or both in the YAML, are left for POMP to refuse with its error.

    :param hyperparams: The merged hyper-parameters (YAML entry updated with ``overrides``), changed in place.
    :param overrides: The ``-params`` values (``None``: none).
    :return: A note saying what was dropped, or ``None``.
    """
    overrides = overrides or {}
    given = [key for key in _UPDATE_RATE_KEYS if overrides.get(key) is not None]
    if len(given) != 1:
        return None
    other = next(key for key in _UPDATE_RATE_KEYS if key != given[0])
    if other not in hyperparams or other in overrides:
        return None
    value = hyperparams.pop(other)
    return (
        f"POMP: -params {given[0]}={overrides[given[0]]!r} replaces the configuration's {other}={value!r} "
        "(both set the number of critic and actor updates)."
    )


def _bound_config(original: Any, args: tuple, kwargs: dict) -> tuple[str | None, str | None]:
    try:
        bound = inspect.signature(original).bind(*args, **kwargs)
    except TypeError:
        return None, None
    return bound.arguments.get("algo"), bound.arguments.get("config")


class _TrialIndex(int):
    """A trial number that is truthy even when it is 0: rl_zoo3 2.9.2 loads a trial's values only
    ``if self.storage and self.study_name and self.trial_id``, which silently ignores ``--trial-id 0``."""

    def __bool__(self) -> bool:
        return True


def _config_entry(manager: Any) -> dict[str, Any]:
    """The YAML entry ``manager`` uses (same selection as rl_zoo3: env id, else ``default``), or ``{}``."""
    config = str(manager.config)
    if not config.endswith((".yml", ".yaml")):
        return {}
    import yaml

    with open(config) as f:
        entries = yaml.safe_load(f) or {}
    entry = entries.get(manager.env_name.gym_id, entries.get("default", {}))
    return dict(entry or {})


def patch_experiment_manager() -> None:
    """Install the pomp-only behaviour on ``rl_zoo3.exp_manager.ExperimentManager`` (idempotent)."""
    from rl_zoo3.exp_manager import ExperimentManager

    if getattr(ExperimentManager, _PATCHED_ATTR, False):
        return

    original_init = ExperimentManager.__init__
    original_preprocess = ExperimentManager._preprocess_hyperparams
    original_objective = ExperimentManager.objective
    original_load_trial = ExperimentManager.load_trial
    original_read = ExperimentManager.read_hyperparameters

    @functools.wraps(original_init)
    def __init__(self: ExperimentManager, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        algo, config = _bound_config(original_init, (self, *args), kwargs)
        if algo != ZOO_ALGO_NAME:
            return
        if config is None:
            self.config = str(pomp_config_path())
        if self.trial_id is not None and not isinstance(self.trial_id, _TrialIndex):
            self.trial_id = _TrialIndex(self.trial_id)

    @functools.wraps(original_preprocess)
    def _preprocess_hyperparams(self: ExperimentManager, hyperparams: dict[str, Any]) -> Any:
        if self.algo != ZOO_ALGO_NAME:
            return original_preprocess(self, hyperparams)
        source = f"{self.config} (entry for {self.env_name.gym_id!r}, or the -params overrides)"
        check_pomp_hyperparams(hyperparams, source)
        result = original_preprocess(self, hyperparams)
        if self.env_kwargs:
            if self._eval_env_kwargs_args is None:
                self.eval_env_kwargs = self.env_kwargs
            args = getattr(self, "args", None)
            if args is not None and getattr(args, "env_kwargs", None) is None:
                # args.yml is where enjoy / record_video / push_to_hub read env kwargs from.
                args.env_kwargs = dict(self.env_kwargs)
        return result

    @functools.wraps(original_objective)
    def objective(self: ExperimentManager, trial: Any) -> float:
        if self.algo != ZOO_ALGO_NAME:
            return original_objective(self, trial)
        from sb3_pomp.zoo.sampler import configured_defaults

        with configured_defaults(self._hyperparams):
            return original_objective(self, trial)

    @functools.wraps(original_load_trial)
    def load_trial(self: ExperimentManager, *args: Any, **kwargs: Any) -> dict[str, Any]:
        if self.algo != ZOO_ALGO_NAME:
            return original_load_trial(self, *args, **kwargs)
        from sb3_pomp.zoo.sampler import configured_defaults

        # --trial-id: merge the trial's planner values into the configured planner_kwargs, as during the search.
        entry, custom = _config_entry(self), dict(self.custom_hyperparams or {})
        planner_kwargs = {**dict(entry.get("planner_kwargs") or {}), **dict(custom.get("planner_kwargs") or {})}
        with configured_defaults({**entry, **custom, "planner_kwargs": planner_kwargs}):
            return original_load_trial(self, *args, **kwargs)

    @functools.wraps(original_read)
    def read_hyperparameters(self: ExperimentManager) -> tuple[dict[str, Any], dict[str, Any]]:
        custom = self.custom_hyperparams or {}
        if (
            self.algo == ZOO_ALGO_NAME
            and self.storage
            and self.study_name
            and self.trial_id is not None
            and custom.get("planner_kwargs") is not None
        ):
            # rl_zoo3 applies -params after the trial's values, so `-params planner_kwargs:...` would drop the
            # trial's planner values: make the -params dict the configured + trial one.
            params = self.load_trial(self.storage, self.study_name, self.trial_id)
            if "planner_kwargs" in params:
                self.custom_hyperparams = {**custom, "planner_kwargs": params["planner_kwargs"]}
        hyperparams, saved_hyperparams = original_read(self)
        if self.algo == ZOO_ALGO_NAME:
            # The model's arguments and the config.yml record both lose the replaced spelling.
            note = resolve_update_rate_keys(hyperparams, self.custom_hyperparams)
            resolve_update_rate_keys(saved_hyperparams, self.custom_hyperparams)
            if note is not None:
                logger.info(note)
                print(note)
        return hyperparams, saved_hyperparams

    ExperimentManager.__init__ = __init__  # type: ignore[method-assign]
    ExperimentManager._preprocess_hyperparams = _preprocess_hyperparams  # type: ignore[method-assign]
    ExperimentManager.objective = objective  # type: ignore[method-assign]
    ExperimentManager.load_trial = load_trial  # type: ignore[method-assign]
    ExperimentManager.read_hyperparameters = read_hyperparameters  # type: ignore[method-assign]
    setattr(ExperimentManager, _PATCHED_ATTR, True)
