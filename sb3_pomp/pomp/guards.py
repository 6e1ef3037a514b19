"""
The guards of a POMP agent against faults at its boundary with the env and the user (docs/reliability.md):
invalid transitions from the env, and what an interrupted ``learn`` leaves behind. The guard against
non-finite updates is the learner's (:meth:`sb3_pomp.pomp.learner.Learner.train_call`).
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

import numpy as np

from sb3_pomp.pomp.safety import transition_faults

logger = logging.getLogger(__name__)


def count_invalid_transitions(
    last_obs: Any,
    action: np.ndarray,
    new_obs: Any,
    reward: np.ndarray,
    dones: np.ndarray,
    infos: list[dict[str, Any]],
    limit: float | None,
    n_so_far: int,
    timestep: int,
) -> int:
    """
    Count and warn about real transitions holding NaN/inf or values beyond ``limit`` (they are stored, and kept
    out of training batches by :class:`sb3_pomp.buffers.RealBufferView`).

    :param last_obs: The observations the step started from.
    :param action: The actions taken (buffer units).
    :param new_obs: The observations after the step.
    :param reward: The rewards.
    :param dones: The episode ends.
    :param infos: The step's infos (terminal observations of ended episodes).
    :param limit: Largest absolute value of a valid transition (``None``: only NaN/inf are invalid).
    :param n_so_far: Invalid transitions counted before this step.
    :param timestep: The agent's step, for the warning.
    :return: The number of invalid transitions in this step (0 mostly).
    """
    valid, which = transition_faults(last_obs, action, reward, new_obs, dones, infos, limit)
    if valid.all():
        return 0
    n_bad = int((~valid).sum())
    bound = "NaN/inf" if limit is None else f"NaN/inf or |value| > {limit:g}"
    message = (
        f"POMP: the env returned {bound} in a transition's {which}: such transitions are stored but kept out of "
        "model fits, model rollouts and critic/actor batches. Likely causes: a broken env or wrapper, simulator "
        "instability, or unnormalised huge rewards/observations (raise max_abs_transition_value if such values "
        "are legitimate)."
    )
    logger.warning(
        "%s (step %d, env index %s, %d such transitions so far)",
        message,
        timestep,
        np.flatnonzero(~valid).tolist(),
        n_so_far + n_bad,
    )
    warnings.warn(message, RuntimeWarning, stacklevel=3)
    return n_bad


def log_interrupted_learn(num_timesteps: int, error: BaseException) -> None:
    """Say that ``learn`` stopped (Ctrl-C or an error) and what the agent can still do."""
    logger.warning(
        "POMP.learn stopped at step %d by %s; the agent is usable and can be saved, the next learn() resets the env.",
        num_timesteps,
        type(error).__name__,
    )
