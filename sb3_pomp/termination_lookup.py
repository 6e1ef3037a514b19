"""
Termination function of a known env, read from the env itself.

:func:`termination_fn_for_env` identifies a gymnasium env (or the first sub-env of an SB3 ``VecEnv``) by its
spec, reads its actual configuration from the unwrapped env (``healthy_z_range``, ``terminate_when_unhealthy``,
``exclude_current_positions_from_observation``...) and builds the matching rule of :mod:`sb3_pomp.termination`
with the observation indices and ranges that configuration implies, so non-default env kwargs are honoured.
Options, versions, models or wrappers that cannot be honoured raise a ``ValueError`` asking for an explicit
``termination_fn=``; unknown envs get ``None``, never another env's rule. The DeepMind Control Suite's tasks
(``dm_control/<domain>-<task>-v0``, :mod:`sb3_pomp.dmc`) never terminate, ``lqr``'s aside.

The per-env factories (``make_*_termination``) are kept in :data:`TERMINATION_FNS` and can be called directly
with an :class:`EnvConfig`. The versions whose layouts were checked are in :data:`SUPPORTED_VERSIONS`; the rules
and observation layouts are tabulated in :mod:`sb3_pomp.termination`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecNormalize

from sb3_pomp.dmc import TERMINATING_DOMAINS, suite_task_of
from sb3_pomp.termination import (
    TERMINATION_FN_HINT,
    AntTermination,
    HopperTermination,
    HumanoidTermination,
    InvertedDoublePendulumTermination,
    InvertedPendulumTermination,
    TerminationFn,
    Walker2dTermination,
    never_terminates,
)

__all__ = [
    "SUPPORTED_VERSIONS",
    "TERMINATION_FNS",
    "EnvConfig",
    "make_ant_termination",
    "make_hopper_termination",
    "make_humanoid_termination",
    "make_inverted_double_pendulum_termination",
    "make_inverted_pendulum_termination",
    "make_never_terminates",
    "make_walker2d_termination",
    "termination_fn_for_env",
]


class EnvConfig:
    """
    Read-only view of the configuration of an env (a gymnasium env, possibly wrapped, or the first sub-env of
    an SB3 ``VecEnv``), as seen by the termination-function factories of :data:`TERMINATION_FNS`.

    :param env_id: The env id (``spec.id``)
    :param name: The env name, without namespace and version (e.g. ``"Hopper"``)
    :param version: The env version (e.g. ``5``), ``None`` if unversioned
    :param obs_dim: Size of the observations the termination function will receive
    :param getter: Returns an attribute of the unwrapped env by name, raises ``AttributeError`` if missing
    :param model_getter: Returns the ``mujoco.MjModel`` of the env (MuJoCo envs only)
    """

    def __init__(
        self,
        env_id: str,
        name: str,
        version: int | None,
        obs_dim: int,
        getter: Callable[[str], Any],
        model_getter: Callable[[], Any] | None = None,
    ) -> None:
        self.env_id = env_id
        self.name = name
        self.version = version
        self.obs_dim = obs_dim
        self._getter = getter
        self._model_getter = model_getter

    def get(self, attribute: str) -> Any:
        """
        :param attribute: Name of an attribute of the unwrapped env (e.g. ``"_healthy_z_range"``)
        :return: Its value
        """
        try:
            return self._getter(attribute)
        except AttributeError as e:
            raise ValueError(
                f"Cannot read the option `{attribute.lstrip('_')}` of {self.env_id} (attribute {attribute!r} "
                f"missing on the unwrapped env), so its termination rule cannot be derived. {TERMINATION_FN_HINT}"
            ) from e

    def model(self) -> Any:
        """
        :return: The ``mujoco.MjModel`` of the env
        """
        if self._model_getter is None:
            raise ValueError(f"Cannot access the MuJoCo model of {self.env_id}. {TERMINATION_FN_HINT}")
        return self._model_getter()

    def __repr__(self) -> str:
        return f"EnvConfig(env_id={self.env_id!r}, obs_dim={self.obs_dim})"


def _skipped_qpos(config: EnvConfig, n_skipped: int) -> int:
    """
    Number of leading ``qpos`` entries missing from the observation.

    :param config: The env configuration
    :param n_skipped: How many are dropped when ``exclude_current_positions_from_observation=True``
    :return: ``n_skipped`` or 0
    """
    exclude = config.get("_exclude_current_positions_from_observation")
    if not isinstance(exclude, (bool, np.bool_)):
        raise ValueError(
            f"Unexpected value {exclude!r} of `exclude_current_positions_from_observation` for {config.env_id}. "
            f"{TERMINATION_FN_HINT}"
        )
    return n_skipped if exclude else 0


def _check_planar_root(config: EnvConfig) -> None:
    """
    Check that the first three joints of a planar walker are (rootx slide, rootz slide, rooty hinge), the
    ``qpos[0:3]`` layout the Hopper/Walker2d rules rely on.

    :param config: The env configuration
    """
    import mujoco

    model = config.model()
    expected = [mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE]
    if (
        model.njnt < 3
        or [int(t) for t in model.jnt_type[:3]] != [int(t) for t in expected]
        or list(model.jnt_qposadr[:3]) != [0, 1, 2]
        or not np.allclose(model.jnt_axis[1], [0.0, 0.0, 1.0])
    ):
        raise ValueError(
            f"The model of {config.env_id} (`xml_file`) does not start with the (rootx, rootz, rooty) joints of "
            f"gymnasium's model, so the height/angle observation indices are unknown. {TERMINATION_FN_HINT}"
        )


def _check_free_root(config: EnvConfig) -> None:
    """
    Check that the first joint is a free joint, so that ``qpos[2]`` is the torso z (Ant, Humanoid).

    :param config: The env configuration
    """
    import mujoco

    model = config.model()
    if model.njnt < 1 or int(model.jnt_type[0]) != int(mujoco.mjtJoint.mjJNT_FREE) or model.jnt_qposadr[0] != 0:
        raise ValueError(
            f"The model of {config.env_id} (`xml_file`) does not start with a free joint, so the torso height "
            f"observation index is unknown. {TERMINATION_FN_HINT}"
        )


def _terminates_when_unhealthy(config: EnvConfig) -> bool:
    """
    :param config: The env configuration
    :return: The env's ``terminate_when_unhealthy`` option
    """
    return bool(config.get("_terminate_when_unhealthy"))


def make_hopper_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the Hopper termination function from the env configuration.

    :param config: The env configuration
    :return: The termination function
    """
    if not _terminates_when_unhealthy(config):
        return never_terminates
    _check_planar_root(config)
    skipped = _skipped_qpos(config, 1)
    return HopperTermination(
        z_index=1 - skipped,
        angle_index=2 - skipped,
        state_start=2 - skipped,
        healthy_z_range=config.get("_healthy_z_range"),
        healthy_angle_range=config.get("_healthy_angle_range"),
        healthy_state_range=config.get("_healthy_state_range"),
        obs_dim=config.obs_dim,
    )


def make_walker2d_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the Walker2d termination function from the env configuration.

    :param config: The env configuration
    :return: The termination function
    """
    if not _terminates_when_unhealthy(config):
        return never_terminates
    _check_planar_root(config)
    skipped = _skipped_qpos(config, 1)
    return Walker2dTermination(
        z_index=1 - skipped,
        angle_index=2 - skipped,
        healthy_z_range=config.get("_healthy_z_range"),
        healthy_angle_range=config.get("_healthy_angle_range"),
        obs_dim=config.obs_dim,
    )


def make_ant_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the Ant termination function from the env configuration. The position block comes first in the
    observation, so ``include_cfrc_ext_in_observation`` (v5) / ``use_contact_forces`` (v4) do not move the z index.

    :param config: The env configuration
    :return: The termination function
    """
    if not _terminates_when_unhealthy(config):
        return never_terminates
    _check_free_root(config)
    skipped = _skipped_qpos(config, 2)
    return AntTermination(z_index=2 - skipped, healthy_z_range=config.get("_healthy_z_range"), obs_dim=config.obs_dim)


def make_humanoid_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the Humanoid termination function from the env configuration. The position block comes first in the
    observation, so the ``include_*_in_observation`` options do not move the z index.

    :param config: The env configuration
    :return: The termination function
    """
    if not _terminates_when_unhealthy(config):
        return never_terminates
    _check_free_root(config)
    skipped = _skipped_qpos(config, 2)
    return HumanoidTermination(
        z_index=2 - skipped, healthy_z_range=config.get("_healthy_z_range"), obs_dim=config.obs_dim
    )


def make_inverted_pendulum_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the InvertedPendulum termination function (the rule has no options in gymnasium).

    :param config: The env configuration
    :return: The termination function
    """
    if config.obs_dim != 4:
        raise ValueError(
            f"{config.env_id} has {config.obs_dim} observations instead of 4 (custom model?). {TERMINATION_FN_HINT}"
        )
    return InvertedPendulumTermination(angle_index=1, max_abs_angle=0.2, obs_dim=config.obs_dim)


def make_inverted_double_pendulum_termination(config: EnvConfig) -> TerminationFn:
    """
    Build the InvertedDoublePendulum termination function. The env thresholds the world height of its first
    site (the pole tip); the geometry (hinge height and link lengths) is fitted on the env's MuJoCo model by
    forward kinematics and verified, so a custom ``xml_file`` is honoured or refused.

    :param config: The env configuration
    :return: The termination function
    """
    import mujoco

    model = config.model()
    if model.nq != 3 or model.nsite < 1:
        raise ValueError(
            f"The model of {config.env_id} is not a cart with two hinged poles and a tip site. {TERMINATION_FN_HINT}"
        )
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    qpos = np.column_stack([rng.uniform(-1.0, 1.0, 32), rng.uniform(-np.pi, np.pi, (32, 2))])
    heights = np.empty(len(qpos))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        heights[i] = data.site_xpos[0, 2]
    features = np.column_stack([np.ones(len(qpos)), np.cos(qpos[:, 1]), np.cos(qpos[:, 1] + qpos[:, 2])])
    coefs = np.linalg.lstsq(features, heights, rcond=None)[0]
    if np.max(np.abs(features @ coefs - heights)) > 1e-8:
        raise ValueError(
            f"The tip height of {config.env_id} is not h0 + l1*cos(q1) + l2*cos(q1+q2) (custom `xml_file`?). "
            f"{TERMINATION_FN_HINT}"
        )
    return InvertedDoublePendulumTermination(
        # rounding only removes the least-squares noise (e.g. 3.5e-17 instead of 0) from the reprs
        base_height=round(float(coefs[0]), 12),
        first_link_length=round(float(coefs[1]), 12),
        second_link_length=round(float(coefs[2]), 12),
        min_tip_height=1.0,
        sin_index=1,
        cos_index=3,
        obs_dim=config.obs_dim,
    )


def make_never_terminates(config: EnvConfig) -> TerminationFn:
    """
    Factory for envs that never terminate.

    :param config: The env configuration (unused)
    :return: :func:`never_terminates`
    """
    return never_terminates


#: Env name (no namespace, no version) -> factory building its termination function from an :class:`EnvConfig`.
TERMINATION_FNS: dict[str, Callable[[EnvConfig], TerminationFn]] = {
    "Hopper": make_hopper_termination,
    "Walker2d": make_walker2d_termination,
    "Ant": make_ant_termination,
    "Humanoid": make_humanoid_termination,
    "InvertedPendulum": make_inverted_pendulum_termination,
    "InvertedDoublePendulum": make_inverted_double_pendulum_termination,
    "HalfCheetah": make_never_terminates,
    "Swimmer": make_never_terminates,
    "Reacher": make_never_terminates,
    "Pusher": make_never_terminates,
    "HumanoidStandup": make_never_terminates,
    "Pendulum": make_never_terminates,
}

#: Env name -> versions whose observation layout and termination rule were checked (gymnasium 1.4.0).
#: MuJoCo v2/v3 (mujoco-py) are not supported.
SUPPORTED_VERSIONS: dict[str, tuple[int, ...]] = {name: (4, 5) for name in TERMINATION_FNS}
SUPPORTED_VERSIONS["Pendulum"] = (1,)


def _entry_point_name(entry_point: Any) -> str | None:
    """
    :param entry_point: A gymnasium ``EnvSpec.entry_point`` (string or callable)
    :return: ``"module:name"``, or ``None`` if unknown
    """
    if isinstance(entry_point, str):
        return entry_point
    if callable(entry_point):
        return f"{entry_point.__module__}:{getattr(entry_point, '__qualname__', entry_point.__name__)}"
    return None


def _spec_from_class(env_class: type) -> Any:
    """
    Find the registered (namespace-free) spec whose entry point is ``env_class``, for envs built without ``make``.

    :param env_class: Class of the unwrapped env
    :return: The spec, or ``None``
    """
    target = f"{env_class.__module__}:{env_class.__qualname__}"
    matches = [
        spec
        for spec in gym.registry.values()
        if spec.namespace is None and _entry_point_name(spec.entry_point) == target
    ]
    return matches[0] if len(matches) == 1 else None


def _check_gym_wrappers(env: gym.Env, env_id: str) -> None:
    """
    Refuse gymnasium wrappers that change the observations the termination function would see.

    :param env: The (possibly wrapped) gymnasium env
    :param env_id: The env id, for the error messages
    """
    wrapper: gym.Env = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, gym.wrappers.NormalizeObservation):
            raise ValueError(
                f"{env_id} is wrapped in NormalizeObservation: termination functions need raw observations. "
                f"{TERMINATION_FN_HINT}"
            )
        wrapper = wrapper.env
    outer, inner = env.observation_space, env.unwrapped.observation_space
    if getattr(outer, "shape", None) != getattr(inner, "shape", None):
        raise ValueError(
            f"The wrappers change the observation space of {env_id} from {inner} to {outer}; termination functions "
            f"need raw observations. {TERMINATION_FN_HINT}"
        )


def _check_vec_wrappers(env: VecEnv, env_id: str, allow_vec_normalize: bool = False) -> None:
    """
    Refuse VecEnv wrappers (and, where reachable, sub-env wrappers) that change the observations the termination
    function would see.

    :param env: The (possibly wrapped) VecEnv
    :param env_id: The env id, for the error messages
    :param allow_vec_normalize: Accept ``VecNormalize(norm_obs=True)`` (the caller de-normalises the observations)
    """
    inner: VecEnv = env
    while isinstance(inner, VecEnvWrapper):
        if isinstance(inner, VecNormalize) and inner.norm_obs and not allow_vec_normalize:
            raise ValueError(
                f"{env_id} is wrapped in VecNormalize(norm_obs=True): termination functions need raw (unnormalized) "
                "observations. Call the function on de-normalised observations (VecNormalize.unnormalize_obs) and "
                "pass allow_vec_normalize=True (POMP does both itself), or use VecNormalize(norm_obs=False)."
            )
        inner = inner.venv
    sub_space = env.get_attr("observation_space", indices=[0])[0]
    if getattr(sub_space, "shape", None) != getattr(env.observation_space, "shape", None):
        raise ValueError(
            f"The VecEnv wrappers change the observation space of {env_id} from {sub_space} to "
            f"{env.observation_space}; termination functions need raw observations. {TERMINATION_FN_HINT}"
        )
    if isinstance(inner, DummyVecEnv):
        _check_gym_wrappers(inner.envs[0], env_id)
    elif env.has_attr("obs_rms"):  # the sub-envs live elsewhere (SubprocVecEnv): look for NormalizeObservation
        raise ValueError(
            f"The sub-envs of {env_id} normalize their observations: termination functions need raw observations. "
            f"{TERMINATION_FN_HINT}"
        )


def _vec_env_config(env: VecEnv, spec: Any, allow_vec_normalize: bool = False) -> EnvConfig:
    """
    :param env: An SB3 VecEnv; its first sub-env is read through ``has_attr``/``get_attr`` (works across processes)
    :param spec: The spec of the first sub-env
    :param allow_vec_normalize: Accept ``VecNormalize(norm_obs=True)`` (see :func:`termination_fn_for_env`)
    :return: The configuration of the first sub-env
    """
    _check_vec_wrappers(env, spec.id, allow_vec_normalize)

    def getter(name: str) -> Any:
        # Never ask a SubprocVecEnv for a missing attribute: the worker would die on the AttributeError
        if not env.has_attr(name):
            raise AttributeError(name)
        return env.get_attr(name, indices=[0])[0]

    def model_getter() -> Any:
        import mujoco

        return mujoco.MjModel.from_xml_path(getter("fullpath"))

    obs_dim = int(env.observation_space.shape[-1])
    return EnvConfig(spec.id, spec.name, spec.version, obs_dim, getter, model_getter)


def _gym_env_config(env: gym.Env, spec: Any) -> EnvConfig:
    """
    :param env: A gymnasium env, possibly wrapped
    :param spec: Its spec
    :return: The configuration of the unwrapped env
    """
    _check_gym_wrappers(env, spec.id)
    unwrapped = env.unwrapped

    def getter(name: str) -> Any:
        return getattr(unwrapped, name)

    def model_getter() -> Any:
        return unwrapped.model

    obs_dim = int(unwrapped.observation_space.shape[-1])
    return EnvConfig(spec.id, spec.name, spec.version, obs_dim, getter, model_getter)


def env_id_of(env: gym.Env | VecEnv | None) -> str | None:
    """The gymnasium id of a (vectorised) env (its first sub-env's), ``None`` without an env or a spec."""
    if env is None:
        return None
    try:
        spec = env.get_attr("spec", indices=[0])[0] if isinstance(env, VecEnv) else env.spec
    except AttributeError:
        return None
    return getattr(spec, "id", None)


def termination_fn_for_env(env: gym.Env | VecEnv, allow_vec_normalize: bool = False) -> TerminationFn | None:
    """
    Return the termination function of a known env, configured with the env's actual options.

    The env is identified by its spec (``spec.name`` and ``spec.version``, i.e. the id without namespace and
    version); an env built without ``gym.make`` is identified by the class of the unwrapped env.

    :param env: A gymnasium env (possibly wrapped) or an SB3 VecEnv (possibly wrapped, e.g. in ``VecMonitor``)
    :param allow_vec_normalize: Accept a ``VecNormalize(norm_obs=True)`` wrapper: the caller promises to call the
        function with raw observations (POMP does: its model works in raw units and it maps normalised
        observations back with the current statistics). Other observation-changing wrappers are still refused.
    :return: ``fn(obs, act, next_obs) -> bool tensor``, or ``None`` if the env is unknown (the caller should warn
        and ask for an explicit ``termination_fn=``)
    :raises ValueError: When the env is known but an option, version, wrapper (``VecNormalize(norm_obs=True)``,
        ``NormalizeObservation``, observation-changing wrappers) or model cannot be honoured
    """
    if isinstance(env, VecEnv):
        spec = env.get_attr("spec", indices=[0])[0]
    elif isinstance(env, gym.Env):
        spec = env.unwrapped.spec or env.spec or _spec_from_class(type(env.unwrapped))
    else:
        raise TypeError(f"Expected a gymnasium.Env or a stable_baselines3 VecEnv, got {type(env).__name__}")
    suite_task = suite_task_of(spec)
    if suite_task is not None:
        # The DeepMind Control Suite ends episodes by a time limit (a truncation), lqr's aside: its "never" rule
        # holds for any observation layout, so the flattening wrapper needs no check.
        return None if suite_task[0] in TERMINATING_DOMAINS else never_terminates
    if spec is None or spec.name not in TERMINATION_FNS:
        return None

    name, version = spec.name, spec.version
    if version not in SUPPORTED_VERSIONS[name]:
        supported = ", ".join(f"v{v}" for v in SUPPORTED_VERSIONS[name])
        raise ValueError(
            f"{spec.id}: only {supported} of {name} have a checked termination function (got version {version}). "
            f"{TERMINATION_FN_HINT}"
        )
    # A namespaced or user-registered id must be built by gymnasium's own class, never borrow its rule otherwise
    reference = gym.registry.get(f"{name}-v{version}")
    if reference is None or _entry_point_name(spec.entry_point) != _entry_point_name(reference.entry_point):
        raise ValueError(
            f"{spec.id} is named like gymnasium's {name}-v{version} but is built by {spec.entry_point!r}, so its "
            f"termination rule is unknown. {TERMINATION_FN_HINT}"
        )
    if isinstance(env, VecEnv):
        config = _vec_env_config(env, spec, allow_vec_normalize)
    else:
        config = _gym_env_config(env, spec)
    return TERMINATION_FNS[name](config)
