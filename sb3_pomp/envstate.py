"""
Exact snapshots of a running vectorised MuJoCo environment, for resuming a training run in a new process.

SB3 saves the agent (and, on request, its replay buffer) but not the environment: a run loaded in a new
process starts a new episode with a new random stream, so it differs from the uninterrupted run from the
first step on (``docs/reliability.md``). :func:`capture_env_state` records what a gymnasium MuJoCo env
needs to continue bit for bit (the simulator's full integration state with its solver warm start, the env's
random generator, the episode's step count and the ``Monitor`` statistics), and :func:`restore_env_state`
puts it back into a freshly made env of the same id. Together with the agent's ``_last_obs`` (saved in its
zip) and its RNG states, a resumed run then continues exactly where the saved one stopped.

Only ``DummyVecEnv`` of gymnasium ``MujocoEnv`` environments wrapped in the standard wrappers is supported;
anything else raises a ``TypeError`` that names the wrapper, never a silent partial snapshot.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

#: Wrappers whose state is either captured below or is not needed to continue an episode.
_MONITOR_FIELDS = ("rewards", "needs_reset", "episode_returns", "episode_lengths", "episode_times", "total_steps")
_STATELESS = ("OrderEnforcing", "PassiveEnvChecker")


def _is(layer: gym.Env, name: str) -> bool:
    """``layer`` is (a subclass of) gymnasium's wrapper ``name``: by name, since rl_zoo3 replaces
    ``gymnasium.wrappers.TimeLimit`` by a subclass when imported, so the class seen here may be either."""
    return any(cls.__name__ == name and cls.__module__.startswith("gymnasium") for cls in type(layer).__mro__)


def _chain(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while isinstance(chain[-1], gym.Wrapper):
        chain.append(chain[-1].env)
    return chain


def _mujoco_state(env: Any) -> np.ndarray:
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(env.model, spec), dtype=np.float64)
    mujoco.mj_getState(env.model, env.data, state, spec)
    return state


def _kind(layer: gym.Env) -> str:
    """``"Monitor"``, ``"TimeLimit"``, ``"mujoco"`` or ``"stateless"``; a ``TypeError`` for anything else."""
    from gymnasium.envs.mujoco import MujocoEnv

    if isinstance(layer, Monitor):
        return "Monitor"
    if _is(layer, "TimeLimit"):
        return "TimeLimit"
    if isinstance(layer, MujocoEnv):
        return "mujoco"
    if any(_is(layer, name) for name in _STATELESS):
        return "stateless"
    raise TypeError(
        f"env snapshots: no exact snapshot for {type(layer).__name__}; only gymnasium MuJoCo envs with the standard "
        "wrappers (TimeLimit, OrderEnforcing, PassiveEnvChecker, SB3's Monitor) are supported."
    )


def _capture_one(env: gym.Env) -> dict[str, Any]:
    state: dict[str, Any] = {"wrappers": []}
    for layer in _chain(env):
        kind = _kind(layer)
        if kind == "TimeLimit":
            state["wrappers"].append(("TimeLimit", {"_elapsed_steps": layer._elapsed_steps}))
        elif kind == "Monitor":
            state["wrappers"].append(("Monitor", {k: copy.deepcopy(getattr(layer, k)) for k in _MONITOR_FIELDS}))
        elif kind == "mujoco":
            rng = layer._np_random
            state["mujoco"] = _mujoco_state(layer)
            state["np_random"] = None if rng is None else copy.deepcopy(rng.bit_generator.state)
    if "mujoco" not in state:
        raise TypeError("capture_env_state: the env is not a gymnasium MujocoEnv.")
    return state


def _restore_one(env: gym.Env, state: dict[str, Any]) -> None:
    import mujoco

    layers = _chain(env)
    kinds = [_kind(layer) for layer in layers]  # refuses unknown wrappers before anything is changed
    saved = [name for name, _ in state["wrappers"]]
    found = [kind for kind in kinds if kind in ("Monitor", "TimeLimit")]
    if saved != found:
        raise ValueError(f"restore_env_state: the snapshot has wrappers {saved}, this env {found}: not the same env.")
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    simulator = layers[kinds.index("mujoco")]
    if state["mujoco"].size != mujoco.mj_stateSize(simulator.model, spec):
        raise ValueError("restore_env_state: the saved simulator state belongs to another model.")
    fields = iter(f for _, f in state["wrappers"])
    for layer, kind in zip(layers, kinds):
        if kind in ("Monitor", "TimeLimit"):
            for key, value in next(fields).items():
                setattr(layer, key, copy.deepcopy(value))
        elif kind == "mujoco":
            mujoco.mj_setState(layer.model, layer.data, state["mujoco"], spec)
            mujoco.mj_forward(layer.model, layer.data)
            if state["np_random"] is not None:
                bit_generator = getattr(np.random, state["np_random"]["bit_generator"])()
                bit_generator.state = copy.deepcopy(state["np_random"])
                layer._np_random = np.random.Generator(bit_generator)
        elif _is(layer, "OrderEnforcing"):
            layer._has_reset = True
        elif _is(layer, "PassiveEnvChecker"):
            # Its one-off checks of the first reset/step have nothing to compare with in a restored env.
            layer.checked_reset = layer.checked_step = layer.checked_data_reuse = True


def _envs(vec_env: VecEnv) -> list[gym.Env]:
    if not isinstance(vec_env, DummyVecEnv):
        raise TypeError(
            f"env snapshots need a DummyVecEnv (got {type(vec_env).__name__}): the sub-processes of a "
            "SubprocVecEnv hold their simulators out of reach."
        )
    return list(vec_env.envs)


def capture_env_state(vec_env: VecEnv) -> list[dict[str, Any]]:
    """
    Snapshot every sub-env of ``vec_env`` (picklable: numpy arrays and plain Python values).

    :param vec_env: A ``DummyVecEnv`` of gymnasium MuJoCo envs.
    :return: One state dict per sub-env.
    """
    return [_capture_one(env) for env in _envs(vec_env)]


def restore_env_state(vec_env: VecEnv, states: list[dict[str, Any]]) -> None:
    """
    Put snapshots taken by :func:`capture_env_state` back into a new env of the same id and wrappers.

    The env need not have been reset; after this call, stepping it with the same actions gives the same
    observations, rewards and episode ends as the env that was captured. Nothing is changed when the env's
    wrappers or simulator do not match the snapshot (``ValueError``) or are not supported (``TypeError``).

    :param vec_env: A ``DummyVecEnv`` with as many sub-envs as were captured.
    :param states: What :func:`capture_env_state` returned.
    """
    envs = _envs(vec_env)
    if len(envs) != len(states):
        raise ValueError(f"restore_env_state: {len(states)} saved sub-env states for {len(envs)} sub-envs.")
    for env, state in zip(envs, states):
        _restore_one(env, state)
