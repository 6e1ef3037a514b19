"""
The DeepMind Control Suite through shimmy (:mod:`sb3_pomp.dmc`): string ids that POMP and PlannedAgent build and
flatten, the suite's termination rule, and ``rl_zoo3.train --algo pomp --env dm_control/...`` in a real process.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS
from stable_baselines3 import SAC
from test_zoo import TINY, run, zoo

from sb3_pomp import POMP, PlannedAgent
from sb3_pomp.dmc import is_dm_control_id, make_env, register_dm_control, register_if_requested, suite_task_of
from sb3_pomp.termination import never_terminates
from sb3_pomp.termination_lookup import termination_fn_for_env

CHEETAH = "dm_control/cheetah-run-v0"


def test_a_suite_id_is_registered_and_made_with_flat_observations(caplog):
    with caplog.at_level(logging.INFO, logger="sb3_pomp.dmc"):
        env = make_env(CHEETAH)
    assert isinstance(env, gym.wrappers.FlattenObservation)
    assert env.observation_space.shape == (17,) and env.action_space.shape == (6,)  # 8 positions + 9 velocities
    assert "flattened them into one vector of 17 (keys in this order: position, velocity)" in caplog.text
    obs, _ = env.reset(seed=0)
    raw = env.unwrapped.render_mode, obs.shape
    assert raw == ("rgb_array", (17,))
    # The flat vector is the dict's arrays in the space's key order.
    assert list(env.env.observation_space.spaces) == ["position", "velocity"]
    env.close()


def test_the_suite_never_terminates_but_lqr_and_look_alikes_get_no_rule():
    register_dm_control()
    env = make_env("dm_control/walker-walk-v0")
    assert termination_fn_for_env(env) is never_terminates and suite_task_of(env.spec) == ("walker", "walk")
    # One episode ends by the time limit only: truncated, never terminated.
    env.reset(seed=0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    assert (steps, terminated, truncated) == (1000, False, True)
    env.close()
    lqr = make_env("dm_control/lqr-lqr_2_1-v0")
    assert suite_task_of(lqr.spec) == ("lqr", "lqr_2_1") and termination_fn_for_env(lqr) is None
    lqr.close()
    # An id merely named like the suite's (not shimmy's maker) gets no rule either.
    fake = gym.envs.registration.EnvSpec(
        "dm_control/fake-task-v0", entry_point=functools.partial(dict, domain_name="walker", task_name="walk")
    )
    assert suite_task_of(fake) is None and suite_task_of(None) is None
    assert is_dm_control_id(CHEETAH) and not is_dm_control_id("Hopper-v5") and not is_dm_control_id(None)


def test_register_if_requested_reads_the_command_line():
    assert register_if_requested(["train.py", "--algo", "pomp", "--env", "Hopper-v5"]) is False
    assert register_if_requested(["train.py", "--env", CHEETAH]) is True
    assert register_if_requested(["train.py", f"--env={CHEETAH}"]) is True
    assert CHEETAH in gym.registry


def test_a_process_without_a_dm_control_id_never_imports_shimmy(tmp_path: Path):
    code = (
        "import sys, rl_zoo3.utils, sb3_pomp.zoo; sb3_pomp.zoo.register();"
        "assert 'pomp' in rl_zoo3.utils.ALGOS; print('shimmy' in sys.modules, 'dm_control' in sys.modules)"
    )
    assert run(["-c", code], tmp_path).stdout.strip().splitlines()[-1] == "False False"


def test_pomp_learns_saves_loads_and_plans_on_a_suite_task(tmp_path: Path):
    model = POMP("MlpPolicy", CHEETAH, seed=0, planner_kwargs=dict(n_iterations=2, n_step_sizes=4), **TINY_POMP_KWARGS)
    assert model.observation_space.shape == (17,) and model.termination_fn is never_terminates
    model.learn(250)
    assert model.model_pipeline.n_fits >= 2 and model._n_updates > 0
    obs = model.get_env().reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1, 6) and np.isfinite(action).all()
    model.save(tmp_path / "cheetah.zip")
    again = POMP.load(tmp_path / "cheetah.zip", device="cpu")
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], action)
    assert again.termination_fn is never_terminates


def test_planned_agent_takes_a_suite_id_for_its_rule(tmp_path: Path):
    th.manual_seed(0)
    agent = SAC("MlpPolicy", make_env(CHEETAH), seed=0, learning_starts=50, batch_size=32, buffer_size=1000)
    agent.learn(300)
    planned = PlannedAgent(
        agent,
        env=CHEETAH,
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16, 16), max_epochs=2),
        planner_kwargs=dict(n_iterations=2),
        min_transitions=200,
        progress_bar=False,
        seed=0,
    )
    assert planned.termination_fn is never_terminates and planned.env_id == CHEETAH
    obs = np.zeros((2, 17), dtype=np.float32)
    assert planned.predict(obs, deterministic=True)[0].shape == (2, 6)


def test_zoo_trains_pomp_on_a_suite_task_from_the_plugin_yaml(tmp_path: Path):
    """``--env dm_control/walker-walk-v0`` with no ``--gym-packages``: the hook registers the suite, the YAML
    entry flattens the observations."""
    command = (
        "train --algo pomp --env dm_control/walker-walk-v0 -n 300 -f logs --seed 0 --device cpu --eval-freq -1 -params"
    )
    proc = zoo(command, *TINY, cwd=tmp_path, timeout=600)
    saved = tmp_path / "logs" / "pomp" / "dm_control-walker-walk-v0_1" / "dm_control-walker-walk-v0.zip"
    assert saved.is_file(), proc.stdout[-3000:]
    model = POMP.load(saved, device="cpu")
    assert model.observation_space.shape == (24,) and model.termination_fn is never_terminates
    # enjoy reads the flattening wrapper from the run's config and plans with D3P.
    enjoyed = zoo("enjoy --algo pomp --env dm_control/walker-walk-v0 -f logs -n 50 --no-render", cwd=tmp_path)
    assert "Loading logs/pomp/dm_control-walker-walk-v0_1/dm_control-walker-walk-v0.zip" in enjoyed.stdout


def test_a_suite_env_snapshot_continues_bit_for_bit_and_refuses_another_task():
    """sb3_pomp.envstate on shimmy's suite envs (the learning studies checkpoint their envs this way)."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_pomp.envstate import capture_env_state, restore_env_state

    def vec(env_id: str = CHEETAH):
        return make_vec_env(functools.partial(make_env, env_id), n_envs=1, seed=0)

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (1300, 1, 6)).astype(np.float32)
    env = vec()
    env.reset()
    for action in actions[:700]:
        env.step(action)
    state = capture_env_state(env)
    tail = [env.step(action) for action in actions[700:]]  # crosses the 1000-step time limit and a reset
    again = vec()
    restore_env_state(again, state)
    for (obs, reward, done, _), action in zip(tail, actions[700:]):
        obs2, reward2, done2, _ = again.step(action)
        np.testing.assert_array_equal(obs2, obs)
        np.testing.assert_array_equal(reward2, reward)
        np.testing.assert_array_equal(done2, done)
    assert any(done for _, _, done, _ in tail)
    with pytest.raises(ValueError, match="another model"):
        restore_env_state(vec("dm_control/walker-walk-v0"), state)
