"""
Exact snapshots of a running vectorised MuJoCo environment, for resuming a training run in a new process.

SB3 saves the agent (and, on request, its replay buffer) but not the environment: a run loaded in a new
process starts a new episode with a new random stream, so it differs from the uninterrupted run from the
first step on (``docs/reliability.md``). :func:`capture_env_state` records what a gymnasium MuJoCo env
needs to continue bit for bit (the simulator's full integration state with its solver warm start, the env's
random generator, the episode's step count and the ``Monitor`` statistics), and :func:`restore_env_state`
puts it back into a freshly made env of the same id. Together with the agent's ``_last_obs`` (saved in its
zip) and its RNG states, a resumed run then continues exactly where the saved one stopped.

Supported: ``DummyVecEnv`` of gymnasium ``MujocoEnv`` environments, or of the DeepMind Control Suite's tasks as
shimmy wraps them (:mod:`sb3_pomp.dmc`: the simulator, the task's random generator, the episode's step count),
in the standard wrappers (``FlattenObservation`` included); anything else raises a ``TypeError`` that names the
wrapper, never a silent partial snapshot. A suite task whose own object keeps state between steps beyond these
would not be restored: the suite's locomotion and control tasks keep none.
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
_STATELESS = ("OrderEnforcing", "PassiveEnvChecker", "FlattenObservation")
#: The simulator layers: a gymnasium MuJoCo env, or shimmy's wrapper of a dm_control env.
_SIMULATORS = ("mujoco", "dm_control")


def _is(layer: gym.Env, name: str) -> bool:
    """``layer`` is (a subclass of) gymnasium's wrapper ``name``: by name, since rl_zoo3 replaces
    ``gymnasium.wrappers.TimeLimit`` by a subclass when imported, so the class seen here may be either."""
    return any(cls.__name__ == name and cls.__module__.startswith("gymnasium") for cls in type(layer).__mro__)


def _chain(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while isinstance(chain[-1], gym.Wrapper):
        chain.append(chain[-1].env)
    return chain


def _mujoco_state(model: Any, data: Any) -> np.ndarray:
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, state, spec)
    return state


def _set_mujoco_state(model: Any, data: Any, state: np.ndarray) -> None:
    import mujoco

    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(model, data)


def _simulator(layer: gym.Env, kind: str) -> tuple[Any, Any]:
    """The MuJoCo ``(model, data)`` of a simulator layer (a gymnasium MuJoCo env, or shimmy's suite env)."""
    if kind == "mujoco":
        return layer.model, layer.data
    physics = layer._env.physics
    return physics.model.ptr, physics.data.ptr


def _saved_physics(state: dict[str, Any], kind: str) -> np.ndarray:
    return state["mujoco"] if kind == "mujoco" else state["dm_control"]["physics"]


def _dm_control_fingerprint(control: Any) -> list[Any]:
    """What tells two suite tasks apart (their state vectors can have the same size: cheetah and walker)."""
    model = control.physics.model
    return [type(control.task).__name__, int(model.nq), int(model.nv), int(model.nu), int(model.nbody)]


def _is_dm_control(layer: gym.Env) -> bool:
    """shimmy's ``DmControlCompatibilityV0`` around a suite task (``dm_control.rl.control.Environment``)."""
    inner = getattr(layer, "_env", None)
    return (
        type(layer).__name__ == "DmControlCompatibilityV0"
        and type(layer).__module__.startswith("shimmy")
        and hasattr(inner, "physics")
        and hasattr(inner, "_step_count")
    )


def _kind(layer: gym.Env) -> str:
    """``"Monitor"``, ``"TimeLimit"``, ``"mujoco"`` or ``"stateless"``; a ``TypeError`` for anything else."""
    from gymnasium.envs.mujoco import MujocoEnv

    if isinstance(layer, Monitor):
        return "Monitor"
    if _is(layer, "TimeLimit"):
        return "TimeLimit"
    if isinstance(layer, MujocoEnv):
        return "mujoco"
    if _is_dm_control(layer):
        return "dm_control"
    if any(_is(layer, name) for name in _STATELESS):
        return "stateless"
    raise TypeError(
        f"env snapshots: no exact snapshot for {type(layer).__name__}; only gymnasium MuJoCo envs and the DeepMind "
        "Control Suite through shimmy, with the standard wrappers (TimeLimit, OrderEnforcing, PassiveEnvChecker, "
        "FlattenObservation, SB3's Monitor), are supported."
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
            state["mujoco"] = _mujoco_state(*_simulator(layer, kind))
            state["np_random"] = None if rng is None else copy.deepcopy(rng.bit_generator.state)
        elif kind == "dm_control":
            control = layer._env
            state["dm_control"] = {
                "model": _dm_control_fingerprint(control),
                "physics": _mujoco_state(*_simulator(layer, kind)),
                "random": copy.deepcopy(control.task.random.get_state()),
                "step_count": int(control._step_count),
                "reset_next_step": bool(control._reset_next_step),
            }
    if not any(kind in state for kind in _SIMULATORS):
        raise TypeError("capture_env_state: the env is not a gymnasium MujocoEnv nor a dm_control task.")
    return state


def _restore_one(env: gym.Env, state: dict[str, Any]) -> None:
    import mujoco

    layers = _chain(env)
    kinds = [_kind(layer) for layer in layers]  # refuses unknown wrappers before anything is changed
    saved = [name for name, _ in state["wrappers"]]
    found = [kind for kind in kinds if kind in ("Monitor", "TimeLimit")]
    if saved != found:
        raise ValueError(f"restore_env_state: the snapshot has wrappers {saved}, this env {found}: not the same env.")
    simulators = [kind for kind in kinds if kind in _SIMULATORS]
    if simulators != [kind for kind in _SIMULATORS if kind in state]:
        raise ValueError(f"restore_env_state: the snapshot's simulator is not this env's ({simulators}).")
    kind = simulators[0]
    simulator = layers[kinds.index(kind)]
    model, _ = _simulator(simulator, kind)
    same_task = kind == "mujoco" or state["dm_control"]["model"] == _dm_control_fingerprint(simulator._env)
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)
    if _saved_physics(state, kind).size != size or not same_task:
        raise ValueError("restore_env_state: the saved simulator state belongs to another model.")
    fields = iter(f for _, f in state["wrappers"])
    for layer, kind in zip(layers, kinds):
        if kind in ("Monitor", "TimeLimit"):
            for key, value in next(fields).items():
                setattr(layer, key, copy.deepcopy(value))
        elif kind == "dm_control":
            _set_mujoco_state(*_simulator(layer, kind), _saved_physics(state, kind))
            control, saved = layer._env, state["dm_control"]
            control.task.random.set_state(copy.deepcopy(saved["random"]))
            control._step_count, control._reset_next_step = saved["step_count"], saved["reset_next_step"]
        elif kind == "mujoco":
            _set_mujoco_state(*_simulator(layer, kind), _saved_physics(state, kind))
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
