"""
Termination functions agree with the real gymnasium envs' ``terminated`` flag (no mocks): the rules of
``sb3_pomp.termination`` as built for each env by ``sb3_pomp.termination_lookup``.
"""

from __future__ import annotations

import ast
import inspect
from functools import partial
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, VecMonitor, VecNormalize

from sb3_pomp.termination import (
    AntTermination,
    HopperTermination,
    HumanoidTermination,
    InvertedDoublePendulumTermination,
    InvertedPendulumTermination,
    TerminationFunction,
    Walker2dTermination,
    finite_rows,
    never_terminates,
)
from sb3_pomp.termination_lookup import (
    SUPPORTED_VERSIONS,
    TERMINATION_FNS,
    EnvConfig,
    env_id_of,
    termination_fn_for_env,
)

INF = float("inf")
ENV_IDS = [
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "HalfCheetah-v5",
    "Swimmer-v5",
    "Ant-v5",
    "Humanoid-v5",
    "Reacher-v5",
    "Pendulum-v1",
]
CAN_TERMINATE = {"InvertedPendulum", "InvertedDoublePendulum", "Hopper", "Walker2d", "Ant", "Humanoid"}
EXPECTED_CLASS = {
    "InvertedPendulum": InvertedPendulumTermination,
    "InvertedDoublePendulum": InvertedDoublePendulumTermination,
    "Hopper": HopperTermination,
    "Walker2d": Walker2dTermination,
    "Ant": AntTermination,
    "Humanoid": HumanoidTermination,
}
# Humanoid is the slowest env; its falls are frequent, so fewer transitions are enough
N_TRANSITIONS = {"Humanoid": 1500, "Ant": 4000}
DEFAULT_N_TRANSITIONS = 3000

_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _name(env_id: str) -> str:
    return gym.spec(env_id).name


def collect(env_id: str, n_steps: int | None = None, seed: int = 0, **env_kwargs: Any):
    """
    Roll the real env with random and perturbed actions (uniform noise, bang-bang actions held for 10 steps,
    a biased random policy per episode) so that falls really happen; reset on terminated or truncated.

    :return: ``(obs, actions, next_obs, terminated)`` arrays of the ``n_steps`` transitions
    """
    if n_steps is None:
        n_steps = N_TRANSITIONS.get(_name(env_id), DEFAULT_N_TRANSITIONS)
    key = (env_id, n_steps, seed, tuple(sorted(env_kwargs.items())))
    if key in _CACHE:
        return _CACHE[key]
    env = gym.make(env_id, **env_kwargs)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=seed)
    bias = rng.uniform(low, high)
    held = low
    all_obs, actions, next_obs, terminated = [], [], [], []
    for step in range(n_steps):
        mode = (step // 50) % 3
        if step % 10 == 0:
            held = np.where(rng.random(low.shape) < 0.5, low, high)
        if mode == 0:
            action = rng.uniform(low, high)
        elif mode == 1:
            action = held
        else:
            action = np.clip(bias + 0.5 * rng.uniform(low, high), low, high)
        new_obs, _, term, trunc, _ = env.step(action.astype(env.action_space.dtype))
        all_obs.append(obs)
        actions.append(action)
        next_obs.append(new_obs)
        terminated.append(term)
        obs = new_obs
        if term or trunc:
            obs, _ = env.reset()
            bias = rng.uniform(low, high)
    env.close()
    result = (np.array(all_obs), np.array(actions), np.array(next_obs), np.array(terminated, dtype=bool))
    _CACHE[key] = result
    return result


def predict(fn, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, dtype=torch.float64) -> np.ndarray:
    out = fn(
        torch.as_tensor(obs, dtype=dtype), torch.as_tensor(actions, dtype=dtype), torch.as_tensor(next_obs, dtype=dtype)
    )
    assert out.dtype == torch.bool and out.shape == (len(next_obs),)
    return out.numpy()


def check_agreement(fn, env_id: str, min_terminations: int = 5, n_steps: int | None = None, **env_kwargs: Any):
    obs, actions, next_obs, terminated = collect(env_id, n_steps, **env_kwargs)
    if min_terminations > 0:
        assert terminated.sum() >= min_terminations, f"{env_id} {env_kwargs}: too few falls ({terminated.sum()})"
        assert (~terminated).sum() >= 100
    for dtype in (torch.float64, torch.float32):
        predicted = predict(fn, obs, actions, next_obs, dtype)
        mismatches = np.flatnonzero(predicted != terminated)
        assert len(mismatches) == 0, (
            f"{env_id} {env_kwargs} {dtype}: {len(mismatches)} mismatches, e.g. {mismatches[:5]}"
        )
    return next_obs, terminated


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_agrees_with_env(env_id: str) -> None:
    env = gym.make(env_id)
    fn = termination_fn_for_env(env)
    env.close()
    name = _name(env_id)
    if name in CAN_TERMINATE:
        assert isinstance(fn, EXPECTED_CLASS[name])
        check_agreement(fn, env_id)
    else:
        assert fn is never_terminates
        check_agreement(fn, env_id, min_terminations=0, n_steps=1000)


def test_default_indices_and_ranges() -> None:
    """The documented layouts of the default v5 envs."""

    def fn_for(env_id: str, **kwargs: Any):
        return termination_fn_for_env(gym.make(env_id, **kwargs))

    assert fn_for("Hopper-v5") == HopperTermination(0, 1, 1, (0.7, INF), (-0.2, 0.2), (-100.0, 100.0), obs_dim=11)
    assert fn_for("Walker2d-v5") == Walker2dTermination(0, 1, (0.8, 2.0), (-1.0, 1.0), obs_dim=17)
    assert fn_for("Ant-v5") == AntTermination(0, (0.2, 1.0), obs_dim=105)
    assert fn_for("Humanoid-v5") == HumanoidTermination(0, (1.0, 2.0), obs_dim=348)
    assert fn_for("InvertedPendulum-v5") == InvertedPendulumTermination(1, 0.2, obs_dim=4)
    assert fn_for("InvertedDoublePendulum-v5") == InvertedDoublePendulumTermination(0.0, 0.6, 0.6, 1.0, 1, 3, obs_dim=9)
    # exclude_current_positions_from_observation=False shifts the indices by the skipped x (and y)
    assert fn_for("Hopper-v5", exclude_current_positions_from_observation=False).z_index == 1
    assert fn_for("Ant-v5", exclude_current_positions_from_observation=False).z_index == 2
    assert set(SUPPORTED_VERSIONS) == set(TERMINATION_FNS)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize(
    "env_id",
    ["Hopper-v4", "Walker2d-v4", "Ant-v4", "Humanoid-v4", "InvertedPendulum-v4", "InvertedDoublePendulum-v4"],
)
def test_v4_layouts(env_id: str) -> None:
    fn = termination_fn_for_env(gym.make(env_id))
    fn_v5 = termination_fn_for_env(gym.make(env_id.replace("-v4", "-v5")))
    assert type(fn) is type(fn_v5)
    assert {k: v for k, v in vars(fn).items() if k != "obs_dim"} == {
        k: v for k, v in vars(fn_v5).items() if k != "obs_dim"
    }
    check_agreement(fn, env_id, min_terminations=0, n_steps=1000)


@pytest.mark.parametrize(
    "env_id, env_kwargs, expected",
    [
        ("Hopper-v5", {"healthy_z_range": (0.9, INF)}, {"healthy_z_range": (0.9, INF)}),
        (
            "Hopper-v5",
            {
                "exclude_current_positions_from_observation": False,
                "healthy_angle_range": (-0.1, 0.1),
                "healthy_state_range": (-5.0, 5.0),
            },
            {"z_index": 1, "angle_index": 2, "state_start": 2, "healthy_state_range": (-5.0, 5.0), "obs_dim": 12},
        ),
        (
            "Walker2d-v5",
            {"exclude_current_positions_from_observation": False, "healthy_z_range": (1.0, 1.5)},
            {"z_index": 1, "angle_index": 2, "healthy_z_range": (1.0, 1.5), "obs_dim": 18},
        ),
        ("Ant-v5", {"include_cfrc_ext_in_observation": False}, {"z_index": 0, "obs_dim": 27}),
        (
            "Ant-v5",
            {"exclude_current_positions_from_observation": False, "healthy_z_range": (0.4, 0.9)},
            {"z_index": 2, "healthy_z_range": (0.4, 0.9), "obs_dim": 107},
        ),
        (
            "Humanoid-v5",
            {
                "include_cinert_in_observation": False,
                "include_cvel_in_observation": False,
                "include_qfrc_actuator_in_observation": False,
                "include_cfrc_ext_in_observation": False,
            },
            {"z_index": 0, "obs_dim": 45},
        ),
        (
            "Humanoid-v5",
            {"exclude_current_positions_from_observation": False, "healthy_z_range": (1.2, 1.8)},
            {"z_index": 2, "healthy_z_range": (1.2, 1.8), "obs_dim": 350},
        ),
    ],
)
def test_non_default_kwargs(env_id: str, env_kwargs: dict, expected: dict) -> None:
    env = gym.make(env_id, **env_kwargs)
    fn = termination_fn_for_env(env)
    assert env.observation_space.shape == (expected.get("obs_dim", env.observation_space.shape[0]),)
    for attribute, value in expected.items():
        assert getattr(fn, attribute) == value, attribute
    check_agreement(fn, env_id, **env_kwargs)


def test_non_default_range_changes_the_outcome() -> None:
    """A stricter range really matters on real data: the default rule would miss some terminations."""
    kwargs = {"healthy_angle_range": (-0.1, 0.1), "healthy_z_range": (1.1, INF)}
    next_obs, terminated = check_agreement(
        termination_fn_for_env(gym.make("Hopper-v5", **kwargs)), "Hopper-v5", **kwargs
    )
    default = termination_fn_for_env(gym.make("Hopper-v5"))(None, None, torch.as_tensor(next_obs)).numpy()
    assert not (default & ~terminated).any()  # the stricter rule terminates whenever the default one does
    assert (terminated & ~default).sum() >= 10


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5"])
def test_terminate_when_unhealthy_false(env_id: str) -> None:
    fn = termination_fn_for_env(gym.make(env_id, terminate_when_unhealthy=False))
    assert fn is never_terminates
    if env_id == "Hopper-v5":  # the env really keeps going in unhealthy states
        next_obs, terminated = check_agreement(
            fn, env_id, min_terminations=0, n_steps=1000, terminate_when_unhealthy=False
        )
        assert not terminated.any()
        unhealthy = termination_fn_for_env(gym.make(env_id))(None, None, torch.as_tensor(next_obs))
        assert unhealthy.sum() > 100


def test_vec_env() -> None:
    make = partial(gym.make, "Hopper-v5", healthy_z_range=(0.9, INF))
    expected = termination_fn_for_env(make())
    assert expected.healthy_z_range == (0.9, INF)
    assert termination_fn_for_env(DummyVecEnv([make])) == expected
    assert termination_fn_for_env(VecMonitor(DummyVecEnv([make, make]))) == expected
    assert termination_fn_for_env(VecNormalize(DummyVecEnv([make]), norm_obs=False, norm_reward=True)) == expected
    with pytest.raises(ValueError, match="raw"):
        termination_fn_for_env(VecNormalize(DummyVecEnv([make]), norm_obs=True))
    with pytest.raises(ValueError, match="termination_fn"):
        termination_fn_for_env(VecFrameStack(DummyVecEnv([make]), n_stack=2))
    with pytest.raises(ValueError, match="raw"):
        termination_fn_for_env(DummyVecEnv([lambda: gym.wrappers.NormalizeObservation(make())]))
    idp = termination_fn_for_env(DummyVecEnv([partial(gym.make, "InvertedDoublePendulum-v5")]))
    assert idp == termination_fn_for_env(gym.make("InvertedDoublePendulum-v5"))


def test_subproc_vec_env() -> None:
    """The options are read across processes, without killing the workers with missing attributes."""
    venv = SubprocVecEnv([partial(gym.make, "Ant-v5", include_cfrc_ext_in_observation=False)], start_method="fork")
    try:
        assert termination_fn_for_env(venv) == AntTermination(0, (0.2, 1.0), obs_dim=27)
        assert venv.get_attr("spec")[0].id == "Ant-v5"  # the worker is still alive
    finally:
        venv.close()


def test_registry_factories() -> None:
    """The factories of ``TERMINATION_FNS`` can be used directly with an ``EnvConfig``."""
    unwrapped = gym.make("Hopper-v5", healthy_angle_range=(-0.3, 0.3)).unwrapped
    config = EnvConfig("Hopper-v5", "Hopper", 5, 11, partial(getattr, unwrapped), lambda: unwrapped.model)
    assert TERMINATION_FNS["Hopper"](config) == HopperTermination(
        0, 1, 1, (0.7, INF), (-0.3, 0.3), (-100.0, 100.0), obs_dim=11
    )

    def missing(name: str) -> Any:
        if name == "_healthy_z_range":
            raise AttributeError(name)
        return getattr(unwrapped, name)

    with pytest.raises(ValueError, match="`healthy_z_range`.*termination_fn"):
        TERMINATION_FNS["Hopper"](EnvConfig("Hopper-v5", "Hopper", 5, 11, missing, lambda: unwrapped.model))
    assert TERMINATION_FNS["HalfCheetah"](config) is never_terminates


@pytest.mark.filterwarnings("ignore:.*precision lowered:UserWarning")
def test_wrapped_env() -> None:
    env = gym.wrappers.RecordEpisodeStatistics(
        gym.wrappers.ClipAction(gym.make("Walker2d-v5", healthy_z_range=(0.7, 2.1)))
    )
    fn = termination_fn_for_env(env)
    assert fn == Walker2dTermination(0, 1, (0.7, 2.1), (-1.0, 1.0), obs_dim=17)
    float_env = gym.wrappers.DtypeObservation(gym.make("Hopper-v5"), np.float32)
    assert termination_fn_for_env(float_env) == termination_fn_for_env(gym.make("Hopper-v5"))
    with pytest.raises(ValueError, match="raw"):
        termination_fn_for_env(gym.wrappers.NormalizeObservation(gym.make("Hopper-v5")))
    with pytest.raises(ValueError, match="raw"):
        termination_fn_for_env(gym.wrappers.FrameStackObservation(gym.make("Hopper-v5"), 2))
    # An env built without gym.make is identified by its class
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

    assert termination_fn_for_env(HopperEnv(healthy_z_range=(0.8, INF))).healthy_z_range == (0.8, INF)


def test_unknown_env_returns_none() -> None:
    assert termination_fn_for_env(gym.make("MountainCarContinuous-v0")) is None
    assert termination_fn_for_env(gym.make("CartPole-v1")) is None
    assert termination_fn_for_env(DummyVecEnv([lambda: gym.make("MountainCarContinuous-v0")])) is None


def test_env_id_of_reads_the_spec_of_an_env_or_of_a_vec_envs_first_sub_env() -> None:
    """The one helper POMP's warnings and PlannedAgent's files name envs by."""
    from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

    assert env_id_of(gym.make("Hopper-v5")) == "Hopper-v5"
    assert env_id_of(DummyVecEnv([lambda: gym.make("MountainCarContinuous-v0")] * 2)) == "MountainCarContinuous-v0"
    assert env_id_of(HopperEnv()) is None  # built without gym.make: no spec
    assert env_id_of(DummyVecEnv([HopperEnv])) is None and env_id_of(None) is None


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_refuses_look_alikes_and_unsupported_versions() -> None:
    car = "gymnasium.envs.classic_control.continuous_mountain_car:Continuous_MountainCarEnv"
    ids = {"pomp_test/Hopper-v5": car, "pomp_test/Hopper-v3": "gymnasium.envs.mujoco.hopper_v5:HopperEnv"}
    ids["pomp_test/Walker2d-v5"] = "gymnasium.envs.mujoco.walker2d_v5:Walker2dEnv"
    for env_id, entry_point in ids.items():
        gym.register(env_id, entry_point=entry_point, max_episode_steps=1000)
    try:
        # Same name, different env: never borrow Hopper's rule
        with pytest.raises(ValueError, match="termination_fn"):
            termination_fn_for_env(gym.make("pomp_test/Hopper-v5"))
        with pytest.raises(ValueError, match="v4, v5"):
            termination_fn_for_env(gym.make("pomp_test/Hopper-v3"))
        # The namespace is stripped when the env is gymnasium's own class
        assert termination_fn_for_env(gym.make("pomp_test/Walker2d-v5")) == termination_fn_for_env(
            gym.make("Walker2d-v5")
        )
    finally:
        for env_id in ids:
            del gym.registry[env_id]
    with pytest.raises(TypeError):
        termination_fn_for_env("Hopper-v5")


def _nan_state(env_id: str, qpos_index: int | None = None, qvel_index: int | None = None):
    """Put a NaN in the real env's state; return ``(obs, env_is_healthy)``."""
    env = gym.make(env_id)
    env.reset(seed=0)
    unwrapped = env.unwrapped
    qpos, qvel = unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy()
    if qpos_index is not None:
        qpos[qpos_index] = np.nan
    if qvel_index is not None:
        qvel[qvel_index] = np.nan
    unwrapped.set_state(qpos, qvel)
    obs = unwrapped._get_obs()
    healthy = unwrapped.is_healthy if hasattr(unwrapped, "is_healthy") else bool(np.isfinite(obs).all())
    return torch.as_tensor(obs[None]), healthy


@pytest.mark.parametrize(
    "env_id, qpos_index, qvel_index",
    [
        ("Hopper-v5", None, 3),  # healthy_state_range test fails on NaN velocities
        ("Hopper-v5", 4, None),
        ("Walker2d-v5", 1, None),  # the height test fails on NaN
        ("Ant-v5", None, 5),  # explicit isfinite test
        ("Humanoid-v5", 2, None),
        ("InvertedPendulum-v5", None, 1),  # explicit isfinite test on the observation
    ],
)
def test_nan_terminates_where_env_would(env_id: str, qpos_index: int | None, qvel_index: int | None) -> None:
    obs, env_healthy = _nan_state(env_id, qpos_index, qvel_index)
    assert not env_healthy
    fn = termination_fn_for_env(gym.make(env_id))
    assert fn(obs, None, obs).tolist() == [True]
    assert fn(obs.float(), None, obs.float()).tolist() == [True]


def test_nan_policy_of_other_envs() -> None:
    """Non-finite predictions also stop rollouts of Walker2d/Humanoid/IDP; never-terminating envs stay False."""
    for env_id, terminal in [
        ("Walker2d-v5", True),
        ("Humanoid-v5", True),
        ("InvertedDoublePendulum-v5", True),
        ("HalfCheetah-v5", False),
        ("Pendulum-v1", False),
    ]:
        env = gym.make(env_id)
        obs = torch.as_tensor(env.reset(seed=0)[0]).repeat(3, 1)
        fn = termination_fn_for_env(env)
        assert not fn(obs, None, obs).any()
        obs[0, -1] = float("nan")
        obs[1, -1] = float("inf")
        assert fn(obs, None, obs).tolist() == [terminal, terminal, False], env_id


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_batched_dtypes_devices_and_pickle(env_id: str) -> None:
    env = gym.make(env_id)
    fn = termination_fn_for_env(env)
    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    obs, actions, next_obs, _ = collect(env_id)
    expected = predict(fn, obs, actions, next_obs)
    # float32, arbitrary leading batch dimensions
    batch = torch.as_tensor(next_obs[:64], dtype=torch.float32).reshape(4, 16, n_obs)
    out = fn(batch, torch.zeros(4, 16, n_act), batch)
    assert out.shape == (4, 16) and out.dtype == torch.bool
    assert out.reshape(-1).tolist() == expected[:64].tolist()
    # meta tensors have no data: any host synchronisation (.item(), `if tensor:`) would fail here
    meta = torch.empty(8, n_obs, device="meta")
    out = fn(meta, torch.empty(8, n_act, device="meta"), meta)
    assert out.shape == (8,) and out.dtype == torch.bool and out.device.type == "meta"
    # picklable (cloudpickle, as SB3 saves its objects) with a useful repr
    clone = cloudpickle.loads(cloudpickle.dumps(fn))
    assert clone == fn
    assert predict(clone, obs, actions, next_obs).tolist() == expected.tolist()
    if isinstance(fn, TerminationFunction):
        assert repr(fn).startswith(type(fn).__name__ + "(") and f"obs_dim={n_obs}" in repr(fn)
        with pytest.raises(ValueError, match="expects observations of size"):
            fn(None, None, torch.zeros(2, n_obs + 1))


def test_repr_shows_ranges() -> None:
    fn = termination_fn_for_env(gym.make("Hopper-v5"))
    assert "healthy_z_range=(0.7, inf)" in repr(fn) and "healthy_angle_range=(-0.2, 0.2)" in repr(fn)
    assert (
        repr(termination_fn_for_env(gym.make("Ant-v5")))
        == "AntTermination(obs_dim=105, z_index=0, healthy_z_range=(0.2, 1.0))"
    )


def test_finite_rows() -> None:
    x = torch.zeros(2, 3, 4)
    x[0, 1, 2] = float("nan")
    x[1, 2, 0] = -float("inf")
    assert finite_rows(x).tolist() == [[True, False, True], [True, True, False]]
    assert finite_rows(torch.zeros(5, 0)).tolist() == [True] * 5  # no entries: nothing non-finite


def test_rules_do_not_import_the_lookup() -> None:
    """The rules are plain torch: the lookup imports them, never the reverse (no import cycle)."""
    import sb3_pomp.termination as rules

    tree = ast.parse(inspect.getsource(rules))
    top_level = [node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
    modules = {alias.name for node in top_level if isinstance(node, ast.Import) for alias in node.names}
    modules |= {node.module for node in top_level if isinstance(node, ast.ImportFrom)}
    assert modules == {"__future__", "collections.abc", "typing", "torch"}


def test_old_import_path_still_works() -> None:
    """``sb3_pomp.termination.termination_fn_for_env`` (the pre-split path) resolves lazily, with a warning."""
    import sb3_pomp.termination as rules

    with pytest.warns(DeprecationWarning, match="sb3_pomp.termination_lookup"):
        assert rules.termination_fn_for_env is termination_fn_for_env
    with pytest.warns(DeprecationWarning):
        from sb3_pomp.termination import TERMINATION_FNS as old_registry
    assert old_registry is TERMINATION_FNS
    with pytest.raises(AttributeError):
        rules.no_such_name  # noqa: B018
    with pytest.raises(AttributeError):
        rules._skipped_qpos  # noqa: B018  (private helpers of the lookup are not re-exported)
