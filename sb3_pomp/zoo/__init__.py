"""
RL Zoo (``rl_zoo3``) integration of POMP.

After ``pip install sb3_pomp`` (normal or editable), ``python -m rl_zoo3.train --algo pomp --env Hopper-v5``
works: a start-up hook (``sb3_pomp_zoo_hook``, imported by the ``sb3_pomp_zoo_hook.pth`` file in
site-packages) calls :func:`register` as soon as a program imports ``rl_zoo3``. From a source tree without
an install, call :func:`register` yourself before building an ``ExperimentManager`` or parsing rl_zoo3's
command line::

    import sb3_pomp.zoo

    sb3_pomp.zoo.register()

What :func:`register` does (each step is idempotent):

- ``rl_zoo3.utils.ALGOS["pomp"] = POMP`` (the dict shared by all rl_zoo3 scripts);
- ``HYPERPARAMS_SAMPLER["pomp"]`` / ``HYPERPARAMS_CONVERTER["pomp"]`` for ``-optimize`` and ``--trial-id``
  (:mod:`sb3_pomp.zoo.sampler`);
- patches ``ExperimentManager`` for ``--algo pomp`` only (:mod:`sb3_pomp.zoo.experiment`): the default
  config is the plugin's ``pomp.yml`` (see :func:`pomp_config_path`), unknown hyper-parameter keys raise an
  error that names them, YAML ``env_kwargs`` also reach the evaluation env and ``args.yml``;
- shims for the current Hub tools (:mod:`sb3_pomp.zoo.hub`);
- when the command line names a ``dm_control/`` env, registers the DeepMind Control Suite (:mod:`sb3_pomp.dmc`,
  extra ``[dmc]``), so that ``--env dm_control/walker-walk-v0`` needs no ``--gym-packages shimmy``.
"""

from __future__ import annotations

import importlib
import sys
import threading
from pathlib import Path

__all__ = ["ZOO_ALGO_NAME", "is_registered", "pomp_config_path", "register"]

#: The ``--algo`` name of POMP in the RL Zoo.
ZOO_ALGO_NAME = "pomp"

_lock = threading.RLock()
_running = False
_pending = False


def pomp_config_path() -> Path:
    """
    The plugin's ``pomp.yml``: ``sb3_pomp/hyperparams/pomp.yml`` inside an installed package (a normal
    install copies the repository's top-level ``hyperparams/`` folder there), else ``hyperparams/pomp.yml``
    at the root of the source tree (editable install or plain checkout).

    :return: Path of the YAML file.
    :raises FileNotFoundError: If neither exists (broken install).
    """
    package_dir = Path(__file__).resolve().parent.parent
    candidates = (package_dir / "hyperparams" / "pomp.yml", package_dir.parent / "hyperparams" / "pomp.yml")
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        "sb3_pomp: pomp.yml not found (looked for " + ", ".join(str(c) for c in candidates) + "); "
        "reinstall the package or pass --conf-file."
    )


def is_registered() -> bool:
    """Whether ``"pomp"`` is in rl_zoo3's ``ALGOS`` (without importing rl_zoo3)."""
    utils = sys.modules.get("rl_zoo3.utils")
    return utils is not None and ZOO_ALGO_NAME in getattr(utils, "ALGOS", {})


def register(eager: bool = True) -> None:
    """
    Register POMP with the RL Zoo (idempotent, thread-safe).

    :param eager: Import ``rl_zoo3``, ``rl_zoo3.exp_manager`` and ``rl_zoo3.hyperparams_opt`` first, so that
        everything is registered (what users call). The start-up hook passes ``False``: it then only patches
        the rl_zoo3 modules already imported, and is called again after each further one.
    """
    if eager:
        # Order matters: the Hub shims are installed when the `rl_zoo3` package itself is registered, before
        # any module that needs them is imported.
        importlib.import_module("rl_zoo3")
        _apply()
        importlib.import_module("rl_zoo3.hyperparams_opt")
        importlib.import_module("rl_zoo3.exp_manager")
    _apply()


def _apply() -> None:
    global _running, _pending
    with _lock:
        if _running:  # re-entered from an import made by a step below: the running loop picks it up
            _pending = True
            return
        _running = True
    try:
        while True:
            _pending = False
            _apply_once()
            if not _pending:
                break
    finally:
        _running = False


def _loaded(name: str, attribute: str) -> bool:
    """Whether module ``name`` has been imported far enough to define ``attribute`` (a module imported in a
    cycle is in ``sys.modules`` before its body has run: the later hook call after its import handles it)."""
    module = sys.modules.get(name)
    return module is not None and hasattr(module, attribute)


def _apply_once() -> None:
    if not _loaded("rl_zoo3.utils", "ALGOS"):
        return
    from sb3_pomp import dmc

    # rl_zoo3's scripts check --env against gymnasium's registry before anything else runs.
    dmc.register_if_requested(sys.argv)
    from sb3_pomp.zoo import hub

    hub.install_shims()
    from rl_zoo3.utils import ALGOS

    from sb3_pomp import POMP

    if ALGOS.get(ZOO_ALGO_NAME) is not POMP:
        ALGOS[ZOO_ALGO_NAME] = POMP

    if _loaded("rl_zoo3.hyperparams_opt", "HYPERPARAMS_CONVERTER"):
        from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

        from sb3_pomp.zoo.sampler import convert_pomp_params, sample_pomp_params

        HYPERPARAMS_SAMPLER[ZOO_ALGO_NAME] = sample_pomp_params
        HYPERPARAMS_CONVERTER[ZOO_ALGO_NAME] = convert_pomp_params

    if _loaded("rl_zoo3.exp_manager", "ExperimentManager"):
        from sb3_pomp.zoo.experiment import patch_experiment_manager

        patch_experiment_manager()

    if _loaded("rl_zoo3.load_from_hub", "download_from_hub"):
        hub.patch_rl_zoo3_load_from_hub(sys.modules["rl_zoo3.load_from_hub"])
