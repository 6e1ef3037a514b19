"""
The DeepMind Control Suite as gymnasium envs for POMP, ``PlannedAgent`` and the RL Zoo (optional extra ``[dmc]``).

``shimmy`` registers the suite's tasks as ``dm_control/<domain>-<task>-v0`` (e.g. ``dm_control/cheetah-run-v0``)
when it is imported. Their observations are a ``Dict`` of named arrays; POMP's dynamics model needs one flat
vector, so :func:`make_env` flattens them with gymnasium's ``FlattenObservation`` (the keys in the space's
order) and says so in the log. The suite's episodes end by their time limit only (a truncation, never a
termination), except ``lqr``'s, so :func:`sb3_pomp.termination_lookup.termination_fn_for_env` gives every other
suite task (:func:`suite_task_of`) the "never terminates" rule.

Install with ``pip install "sb3_pomp[dmc]"`` (``shimmy[dm-control]``). Without a display, rendering needs
``MUJOCO_GL=egl`` (or ``osmesa``); training does not render.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from gymnasium import spaces

__all__ = [
    "DMC_NAMESPACE",
    "dm_control_installed",
    "is_dm_control_id",
    "make_env",
    "register_dm_control",
    "register_if_requested",
    "suite_task_of",
]

logger = logging.getLogger(__name__)

#: The gymnasium namespace shimmy registers the DeepMind Control Suite under.
DMC_NAMESPACE = "dm_control"

#: Suite domains whose tasks can end in a terminal state (``lqr`` ends when the state norm is near 0).
TERMINATING_DOMAINS = frozenset({"lqr"})

INSTALL_HINT = 'Install the DeepMind Control Suite extra: pip install "sb3_pomp[dmc]" (shimmy and dm-control).'


def is_dm_control_id(env_id: Any) -> bool:
    """Whether ``env_id`` names an env of the ``dm_control/`` namespace (registered or not)."""
    return isinstance(env_id, str) and env_id.startswith(DMC_NAMESPACE + "/")


def dm_control_installed() -> bool:
    """Whether ``shimmy`` and ``dm_control`` can be imported (checked without importing them)."""
    return all(importlib.util.find_spec(name) is not None for name in ("shimmy", "dm_control"))


def register_dm_control() -> None:
    """
    Register the ``dm_control/`` envs with gymnasium (idempotent; importing shimmy does it).

    :raises ImportError: When shimmy or dm_control is missing, with the command that installs them.
    """
    if any(is_dm_control_id(env_id) for env_id in gym.registry):
        return
    if not dm_control_installed():
        raise ImportError(f"The dm_control/ envs need shimmy and dm-control, which are not installed. {INSTALL_HINT}")
    import shimmy

    gym.register_envs(shimmy)
    logger.info("sb3_pomp: registered the DeepMind Control Suite envs (dm_control/...) through shimmy.")


def register_if_requested(argv: Sequence[str]) -> bool:
    """
    Register the ``dm_control/`` envs when a command line names one (for the RL Zoo's scripts, which check
    ``--env`` against gymnasium's registry before building anything). Costs nothing otherwise: importing shimmy
    and dm_control takes seconds.

    :param argv: The command line (``sys.argv``).
    :return: Whether the envs were registered.
    :raises ImportError: When a ``dm_control/`` env is named but the ``[dmc]`` extra is not installed.
    """
    if not any(is_dm_control_id(arg) or (isinstance(arg, str) and "=dm_control/" in arg) for arg in argv):
        return False
    register_dm_control()
    return True


def suite_task_of(spec: Any) -> tuple[str, str] | None:
    """
    ``(domain, task)`` of a spec registered by shimmy for a suite task, ``None`` for anything else (its
    locomotion and manipulation envs, or an id merely named like one).

    :param spec: A gymnasium ``EnvSpec`` (or ``None``).
    """
    if spec is None or getattr(spec, "namespace", None) != DMC_NAMESPACE:
        return None
    entry_point = spec.entry_point
    if not isinstance(entry_point, functools.partial):
        return None
    if not getattr(entry_point.func, "__module__", "").startswith("shimmy."):
        return None
    domain, task = entry_point.keywords.get("domain_name"), entry_point.keywords.get("task_name")
    if not (isinstance(domain, str) and isinstance(task, str)):
        return None
    return domain, task


def _flatten(env: gym.Env, env_id: str) -> gym.Env:
    """Flatten a ``Dict`` observation space of Boxes into one Box (logged); other spaces are returned as is."""
    space = env.observation_space
    if not isinstance(space, spaces.Dict):
        return env
    keys = list(space.spaces)
    if not all(isinstance(sub, spaces.Box) for sub in space.spaces.values()):
        raise ValueError(
            f"{env_id}: POMP can flatten Dict observations of Boxes only, got {space}. Wrap the env yourself "
            "so that it returns one flat Box."
        )
    env = gym.wrappers.FlattenObservation(env)
    logger.info(
        "sb3_pomp: %s returns Dict observations; flattened them into one vector of %d (keys in this order: %s).",
        env_id,
        env.observation_space.shape[0],
        ", ".join(keys),
    )
    return env


def make_env(env_id: str, render_mode: str | None = "rgb_array", **kwargs: Any) -> gym.Env:
    """
    ``gym.make`` for the string envs of POMP, ``PlannedAgent`` and the command-line tools, as SB3's
    ``maybe_make_env`` does it (``render_mode="rgb_array"`` where the env takes one), plus: ``dm_control/`` ids are
    registered first (with a clear error when the extra is missing), and ``Dict`` observations of Boxes are
    flattened (logged).

    :param env_id: A gymnasium id.
    :param render_mode: Asked of envs that take it (``None``: not asked).
    :param kwargs: Passed to ``gym.make``.
    :return: The env.
    """
    if is_dm_control_id(env_id):
        register_dm_control()
    if render_mode is None:
        env = gym.make(env_id, **kwargs)
    else:
        try:
            env = gym.make(env_id, render_mode=render_mode, **kwargs)
        except TypeError:
            env = gym.make(env_id, **kwargs)
    return _flatten(env, env_id)
