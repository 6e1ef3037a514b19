"""
Termination rules for model rollouts.

POMP (like MBPO) rolls a learned dynamics model forward and needs to know, for every predicted transition,
whether the real environment would have ended the episode there. A termination function answers that question
from observations alone:

.. code-block:: python

    done = termination_fn(obs, action, next_obs)  # [B, n], [B, m], [B, n] -> bool tensor [B]

This module holds the rules themselves (plain torch, no gymnasium): :func:`never_terminates` and one
:class:`TerminationFunction` subclass per env family, each configured by explicit observation indices and
healthy ranges. :func:`sb3_pomp.termination_lookup.termination_fn_for_env` builds the right rule for a given
env, with the options read from that env.

Conventions:

- Termination is decided from ``next_obs`` (the state *after* the step), exactly like the real env decides
  ``terminated`` after ``do_simulation``. ``obs`` and ``action`` are accepted for API compatibility.
- Time-limit truncation is *not* termination: none of these functions knows about episode length.
- The functions are pure, vectorised torch code (any leading batch shape, any device, any float dtype), with no
  host synchronisation and no Python loop over samples.
- For envs that can terminate, a non-finite ``next_obs`` always counts as terminal. The real env does the same for
  Hopper, Ant and InvertedPendulum; for Walker2d, Humanoid and InvertedDoublePendulum the real env only notices a
  non-finite height/angle, but a non-finite model prediction is meaningless, so the rollout is stopped there.
  Envs that never terminate (HalfCheetah, Swimmer, Reacher, Pusher, HumanoidStandup, Pendulum) stay non-terminal.

The observation index layouts and the health rules below were checked against the gymnasium 1.4.0 sources
(``gymnasium/envs/mujoco/*_v5.py``, ``*_v4.py`` and ``classic_control/pendulum.py``). ``obs`` is ``next_obs``,
``(lo, hi)`` the named env option and ``s = 1`` (Hopper, Walker2d) or ``s = 2`` (Ant, Humanoid) when
``exclude_current_positions_from_observation=True`` (the default), else ``s = 0``:

============================  ==========================================================================
env (versions)                terminated when (after the step)
============================  ==========================================================================
Hopper (v4, v5)               not finite, or not ``lo < obs[2-s:] < hi`` (healthy_state_range), or not
                              ``lo < obs[1-s] < hi`` (height, healthy_z_range), or not
                              ``lo < obs[2-s] < hi`` (torso angle, healthy_angle_range)
Walker2d (v4, v5)             not finite, or height ``obs[1-s]`` / angle ``obs[2-s]`` outside the open
                              healthy_z_range / healthy_angle_range
Ant (v4, v5)                  not finite, or not ``lo <= obs[2-s] <= hi`` (torso z, healthy_z_range)
Humanoid (v4, v5)             not finite, or not ``lo < obs[2-s] < hi`` (torso z, healthy_z_range)
InvertedPendulum (v4, v5)     not finite, or ``|obs[1]| > 0.2`` (pole angle)
InvertedDoublePendulum        not finite, or tip height ``h0 + l1*cos(q1) + l2*cos(q1+q2) <= 1`` with
(v4, v5)                      ``sin q = obs[1:3]``, ``cos q = obs[3:5]`` and the geometry read from the model
HalfCheetah, Swimmer,         never
Reacher, Pusher,
HumanoidStandup (v4, v5),
Pendulum (v1)
============================  ==========================================================================

Known limitation (Hopper): the real env tests ``healthy_state_range`` on the *unclipped* joint velocities, while
the observation clips them to ``[-10, 10]``; a velocity beyond a range wider than that cannot be seen in the
observation (the default range is ``(-100, 100)``, velocities that large do not occur in normal simulation).
The same holds for the ``+-inf`` values the clipping hides.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

#: ``fn(obs, act, next_obs) -> done``: ``[..., n]``, ``[..., m]``, ``[..., n]`` tensors to a bool tensor ``[...]``.
TerminationFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

#: End of the error messages about env options no termination rule can honour.
TERMINATION_FN_HINT = "Pass your own `termination_fn=` to POMP instead."

__all__ = [
    "TERMINATION_FN_HINT",
    "AntTermination",
    "HopperTermination",
    "HumanoidTermination",
    "InvertedDoublePendulumTermination",
    "InvertedPendulumTermination",
    "TerminationFn",
    "TerminationFunction",
    "Walker2dTermination",
    "check_termination_fn",
    "finite_rows",
    "is_learned_termination",
    "never_terminates",
]


def never_terminates(obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """
    Termination function of envs that never terminate (only time-limit truncation ends their episodes).

    :param obs: Observations before the step, shape ``[..., n]`` (unused)
    :param act: Actions, shape ``[..., m]`` (unused)
    :param next_obs: Observations after the step, shape ``[..., n]``
    :return: All-``False`` bool tensor of shape ``[...]`` on the device of ``next_obs``
    """
    return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)


def check_termination_fn(fn: Any, obs_dim: int, action_dim: int) -> None:
    """
    Call a user's termination function once on a batch of 3 transitions and refuse it with a ``ValueError``
    unless it returns a bool tensor of shape ``[3]`` (what model rollouts, the MAAC loss and the planner need).

    :param fn: ``(obs, act, next_obs) -> bool`` tensor function.
    :param obs_dim: Observation size.
    :param action_dim: Action size.
    """
    if not callable(fn):
        raise ValueError(f"termination_fn must be callable (obs, act, next_obs) -> bool tensor, got {fn!r}.")
    obs, act = torch.zeros(3, int(obs_dim)), torch.zeros(3, int(action_dim))
    try:
        done = fn(obs, act, obs.clone())
    except Exception as e:
        raise ValueError(
            f"termination_fn {fn!r} failed on a batch of 3 zero transitions (obs {tuple(obs.shape)}, actions "
            f"{tuple(act.shape)}): {e!r}. It must take batched tensors (obs, act, next_obs)."
        ) from e
    if not isinstance(done, torch.Tensor) or done.dtype != torch.bool or tuple(done.shape) != (3,):
        got = f"a {type(done).__name__}" if not isinstance(done, torch.Tensor) else f"{done.dtype} {tuple(done.shape)}"
        raise ValueError(
            f"termination_fn must return a bool tensor of the batch's shape ([3] for 3 transitions), got {got}. "
            "Return e.g. `next_obs[..., 0] > 0.45`, not a float, an array or a [B, 1] column."
        )


def is_learned_termination(choice: Any, obs_dim: int, action_dim: int) -> bool:
    """
    Read a ``termination_fn`` argument (POMP's and ``PlannedAgent``'s): ``True`` for ``"learned"``; ``False`` for
    ``None`` (the caller looks the rule up) and for a function, which is checked (:func:`check_termination_fn`).

    :raises ValueError: For any other string, or a function that does not return a bool tensor of the batch's shape.
    """
    if isinstance(choice, str):
        if choice != "learned":
            raise ValueError(f"termination_fn must be a function, 'learned' or None, got {choice!r}.")
        return True
    if choice is not None:
        check_termination_fn(choice, obs_dim, action_dim)
    return False


def _as_range(value: Any, name: str) -> tuple[float, float]:
    """
    Convert a ``(low, high)`` pair read from an env into a tuple of two floats.

    :param value: The pair
    :param name: Name of the env option, for the error message
    :return: ``(low, high)``
    """
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"Cannot interpret the env option `{name}`={value!r} as a (low, high) pair. {TERMINATION_FN_HINT}"
        ) from e
    return low, high


def _open_interval(x: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    """``low < x < high`` elementwise (``False`` for NaN)."""
    return (x > bounds[0]) & (x < bounds[1])


def _closed_interval(x: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    """``low <= x <= high`` elementwise (``False`` for NaN)."""
    return (x >= bounds[0]) & (x <= bounds[1])


def finite_rows(x: torch.Tensor) -> torch.Tensor:
    """
    Per-row finiteness: whether every entry along the last dimension is finite.

    :param x: Tensor of shape ``[..., n]``
    :return: Bool tensor of shape ``[...]``, ``True`` where the whole row is finite
    """
    return torch.isfinite(x).all(dim=-1)


class TerminationFunction:
    """
    Base class of the termination functions: a small picklable callable ``fn(obs, act, next_obs) -> done``.

    Subclasses implement :meth:`terminated` on ``next_obs``; ``__call__`` checks the observation size.

    :param obs_dim: Expected observation size (last dimension of ``next_obs``), ``None`` to skip the check
    """

    def __init__(self, obs_dim: int | None = None) -> None:
        self.obs_dim = obs_dim

    def __call__(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """
        :param obs: Observations before the step, shape ``[..., n]`` (unused, termination depends on ``next_obs``)
        :param act: Actions, shape ``[..., m]`` (unused)
        :param next_obs: Observations after the step, shape ``[..., n]``
        :return: Bool tensor of shape ``[...]``, ``True`` where the transition terminates the episode
        """
        if self.obs_dim is not None and next_obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{type(self).__name__} expects observations of size {self.obs_dim}, "
                f"got next_obs of shape {tuple(next_obs.shape)}"
            )
        return self.terminated(next_obs)

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        """
        :param next_obs: Observations after the step, shape ``[..., n]``
        :return: Bool tensor of shape ``[...]``
        """
        raise NotImplementedError

    def __repr__(self) -> str:
        args = ", ".join(f"{key}={value!r}" for key, value in vars(self).items())
        return f"{type(self).__name__}({args})"

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and vars(self) == vars(other)

    def __hash__(self) -> int:
        return hash((type(self).__name__, *sorted(vars(self).items())))


class HopperTermination(TerminationFunction):
    """
    Hopper: healthy while all of ``next_obs[state_start:]`` lies in the open ``healthy_state_range``, the height
    in the open ``healthy_z_range`` and the torso angle in the open ``healthy_angle_range``; terminates otherwise
    (and on non-finite observations).

    :param z_index: Observation index of the torso height (``qpos[1]``)
    :param angle_index: Observation index of the torso angle (``qpos[2]``)
    :param state_start: First observation index of the block checked against ``healthy_state_range``
        (``qpos[2:]`` and ``qvel``)
    :param healthy_z_range: Open interval of healthy heights
    :param healthy_angle_range: Open interval of healthy torso angles
    :param healthy_state_range: Open interval every entry of the checked block must lie in
    :param obs_dim: Expected observation size, ``None`` to skip the check
    """

    def __init__(
        self,
        z_index: int = 0,
        angle_index: int = 1,
        state_start: int = 1,
        healthy_z_range: tuple[float, float] = (0.7, float("inf")),
        healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
        healthy_state_range: tuple[float, float] = (-100.0, 100.0),
        obs_dim: int | None = None,
    ) -> None:
        super().__init__(obs_dim)
        self.z_index = z_index
        self.angle_index = angle_index
        self.state_start = state_start
        self.healthy_z_range = _as_range(healthy_z_range, "healthy_z_range")
        self.healthy_angle_range = _as_range(healthy_angle_range, "healthy_angle_range")
        self.healthy_state_range = _as_range(healthy_state_range, "healthy_state_range")

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        healthy = finite_rows(next_obs)
        healthy &= _open_interval(next_obs[..., self.state_start :], self.healthy_state_range).all(dim=-1)
        healthy &= _open_interval(next_obs[..., self.z_index], self.healthy_z_range)
        healthy &= _open_interval(next_obs[..., self.angle_index], self.healthy_angle_range)
        return ~healthy


class Walker2dTermination(TerminationFunction):
    """
    Walker2d: healthy while the height is in the open ``healthy_z_range`` and the torso angle in the open
    ``healthy_angle_range``; terminates otherwise (and on non-finite observations).

    :param z_index: Observation index of the torso height (``qpos[1]``)
    :param angle_index: Observation index of the torso angle (``qpos[2]``)
    :param healthy_z_range: Open interval of healthy heights
    :param healthy_angle_range: Open interval of healthy torso angles
    :param obs_dim: Expected observation size, ``None`` to skip the check
    """

    def __init__(
        self,
        z_index: int = 0,
        angle_index: int = 1,
        healthy_z_range: tuple[float, float] = (0.8, 2.0),
        healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
        obs_dim: int | None = None,
    ) -> None:
        super().__init__(obs_dim)
        self.z_index = z_index
        self.angle_index = angle_index
        self.healthy_z_range = _as_range(healthy_z_range, "healthy_z_range")
        self.healthy_angle_range = _as_range(healthy_angle_range, "healthy_angle_range")

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        healthy = finite_rows(next_obs)
        healthy &= _open_interval(next_obs[..., self.z_index], self.healthy_z_range)
        healthy &= _open_interval(next_obs[..., self.angle_index], self.healthy_angle_range)
        return ~healthy


class _TorsoHeightTermination(TerminationFunction):
    """
    Healthy while the observation is finite and the torso z lies in ``healthy_z_range`` (closed or open).

    :param z_index: Observation index of the torso z (``qpos[2]``)
    :param healthy_z_range: Interval of healthy torso heights
    :param obs_dim: Expected observation size, ``None`` to skip the check
    """

    #: Whether the env's healthy interval includes its end points.
    closed_interval: bool = False
    default_z_range: tuple[float, float] = (1.0, 2.0)

    def __init__(
        self, z_index: int = 0, healthy_z_range: tuple[float, float] | None = None, obs_dim: int | None = None
    ) -> None:
        super().__init__(obs_dim)
        self.z_index = z_index
        self.healthy_z_range = _as_range(
            self.default_z_range if healthy_z_range is None else healthy_z_range, "healthy_z_range"
        )

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        interval = _closed_interval if self.closed_interval else _open_interval
        healthy = finite_rows(next_obs) & interval(next_obs[..., self.z_index], self.healthy_z_range)
        return ~healthy


class AntTermination(_TorsoHeightTermination):
    """Ant: healthy while finite and the torso z is in the *closed* ``healthy_z_range`` (default (0.2, 1.0))."""

    closed_interval = True
    default_z_range = (0.2, 1.0)


class HumanoidTermination(_TorsoHeightTermination):
    """Humanoid: healthy while finite and the torso z is in the *open* ``healthy_z_range`` (default (1.0, 2.0))."""

    closed_interval = False
    default_z_range = (1.0, 2.0)


class InvertedPendulumTermination(TerminationFunction):
    """
    InvertedPendulum: terminates when the observation is not finite or ``|pole angle| > max_abs_angle``.

    :param angle_index: Observation index of the pole angle (``qpos[1]``)
    :param max_abs_angle: Largest healthy absolute pole angle (hard-coded to 0.2 rad in gymnasium)
    :param obs_dim: Expected observation size, ``None`` to skip the check
    """

    def __init__(self, angle_index: int = 1, max_abs_angle: float = 0.2, obs_dim: int | None = 4) -> None:
        super().__init__(obs_dim)
        self.angle_index = angle_index
        self.max_abs_angle = float(max_abs_angle)

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        return ~finite_rows(next_obs) | (next_obs[..., self.angle_index].abs() > self.max_abs_angle)


class InvertedDoublePendulumTermination(TerminationFunction):
    """
    InvertedDoublePendulum: terminates when the height of the pole tip is ``<= min_tip_height`` (or the
    observation is not finite). The height is rebuilt from the observed sines and cosines of the hinge angles:
    ``base_height + first_link_length * cos(q1) + second_link_length * cos(q1 + q2)``.

    :param base_height: Height of the first hinge
    :param first_link_length: Distance between the two hinges
    :param second_link_length: Distance between the second hinge and the tip site
    :param min_tip_height: The episode terminates when the tip height is ``<=`` this (1 in gymnasium)
    :param sin_index: Observation index of ``sin(q1)`` (``sin(q2)`` follows it)
    :param cos_index: Observation index of ``cos(q1)`` (``cos(q2)`` follows it)
    :param obs_dim: Expected observation size, ``None`` to skip the check
    """

    def __init__(
        self,
        base_height: float = 0.0,
        first_link_length: float = 0.6,
        second_link_length: float = 0.6,
        min_tip_height: float = 1.0,
        sin_index: int = 1,
        cos_index: int = 3,
        obs_dim: int | None = None,
    ) -> None:
        super().__init__(obs_dim)
        self.base_height = float(base_height)
        self.first_link_length = float(first_link_length)
        self.second_link_length = float(second_link_length)
        self.min_tip_height = float(min_tip_height)
        self.sin_index = sin_index
        self.cos_index = cos_index

    def tip_height(self, next_obs: torch.Tensor) -> torch.Tensor:
        """
        :param next_obs: Observations, shape ``[..., n]``
        :return: Height of the pole tip, shape ``[...]``
        """
        sin1, sin2 = next_obs[..., self.sin_index], next_obs[..., self.sin_index + 1]
        cos1, cos2 = next_obs[..., self.cos_index], next_obs[..., self.cos_index + 1]
        cos12 = cos1 * cos2 - sin1 * sin2  # cos(q1 + q2)
        return self.base_height + self.first_link_length * cos1 + self.second_link_length * cos12

    def terminated(self, next_obs: torch.Tensor) -> torch.Tensor:
        # ``~(h > min)`` rather than ``h <= min`` so that a NaN height terminates too
        return ~finite_rows(next_obs) | ~(self.tip_height(next_obs) > self.min_tip_height)


def __getattr__(name: str) -> Any:
    """
    Keep ``from sb3_pomp.termination import termination_fn_for_env`` (and the other names that moved to
    :mod:`sb3_pomp.termination_lookup`) working, with a ``DeprecationWarning``. The lookup module is imported
    lazily, on first use, so the rules never import it at module level (the lookup imports the rules).

    :param name: The attribute not found in this module
    :return: The attribute of :mod:`sb3_pomp.termination_lookup`
    """
    if not name.startswith("_"):
        import warnings

        from sb3_pomp import termination_lookup

        if name in termination_lookup.__all__:
            warnings.warn(
                f"sb3_pomp.termination.{name} moved to sb3_pomp.termination_lookup.{name}; import it from there.",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(termination_lookup, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
