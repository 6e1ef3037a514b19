"""Exact resume (docs/reliability.md): at a refit, between refits (with and without the model buffer), from a
checkpoint callback, and with ``reset_num_timesteps``."""

from __future__ import annotations

import math
from pathlib import Path

import torch as th
from reliability import ENV, SCHEDULE, SMALL_D3P, TINY, all_finite, assert_same, counters, replay
from settings import agent_state
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_pomp import POMP
from sb3_pomp.pomp.model_pipeline import rollout_length_at


def _uninterrupted_and_checkpointed(tmp_path, kwargs, n_first, n_second):
    """Train one agent for n_first + n_second steps, and a twin for n_first steps saved (zip + replay buffer)
    to tmp_path; return the uninterrupted agent and the twin's env (it continues its episode after a load
    with force_reset=False)."""
    single = POMP("MlpPolicy", make_vec_env(ENV, n_envs=1, seed=0), seed=0, **kwargs)
    single.learn(n_first + n_second)
    first = POMP("MlpPolicy", make_vec_env(ENV, n_envs=1, seed=0), seed=0, **kwargs)
    first.learn(n_first)
    first.save(tmp_path / "agent.zip")
    first.save_replay_buffer(tmp_path / "replay.pkl")
    first.save_model_buffer(tmp_path / "model_buffer.pt")
    return single, first.get_env()


def test_resume_is_exact_at_a_model_refit(tmp_path):
    """learn(N + M) == learn(N), save, load, learn(M): bit for bit, when step N + 1 refits the model."""
    n_first, n_second = 150, 50  # the resumed run's first train() (step 151) refits the model
    kwargs = dict(TINY, **SMALL_D3P, rollout_length=SCHEDULE, device="cpu")  # CUDA kernels may not be deterministic
    single, env = _uninterrupted_and_checkpointed(tmp_path, kwargs, n_first, n_second)
    loaded = POMP.load(tmp_path / "agent.zip", env=env, force_reset=False, device="cpu")
    th.rand(100)  # draws between load and learn (e.g. a predict) do not matter,
    loaded.save(tmp_path / "again.zip")  # nor does saving again before training
    resumed = POMP.load(tmp_path / "again.zip", env=env, force_reset=False, device="cpu")
    resumed.load_replay_buffer(tmp_path / "replay.pkl")
    assert resumed.model_buffer.size() == 0  # not in the zip: the earlier refits' rollouts are in their own file
    resumed.load_model_buffer(tmp_path / "model_buffer.pt")
    assert resumed.model_buffer.n_blocks == 1  # the rollouts of the refit at step 101, kept beside 151's
    resumed.learn(n_second, reset_num_timesteps=False)

    assert counters(resumed) == counters(single)
    assert_same(agent_state(resumed), agent_state(single))
    assert_same(replay(resumed), replay(single))
    assert resumed.model_pipeline.n_fits == 2 and resumed.model_pipeline.last_fit_timestep == 151


def test_resume_between_refits_diverges_within_the_adam_bound(tmp_path):
    """
    Resuming between refits without the model buffer's file cannot be exact: the single run's model buffer holds
    the rollouts generated at the last refits (steps 101 and 151, with the actors of that time), the resumed run
    regenerates it at step 171 with the current actor, so critic batches differ from there on. What stays
    identical is the schedule and the ensemble (not refit before 201); actor, critic, target and temperature can
    differ by at most what two runs of K Adam steps each can move a weight apart:
    2 K lr (1 - b1) / sqrt((1 - b2)(1 - b1^2 / b2)).
    """
    n_first, n_second = 170, 30
    kwargs = dict(TINY, planner=None, device="cpu")
    single, env = _uninterrupted_and_checkpointed(tmp_path, kwargs, n_first, n_second)
    resumed = POMP.load(tmp_path / "agent.zip", env=env, force_reset=False, device="cpu")
    resumed.load_replay_buffer(tmp_path / "replay.pkl")
    resumed.learn(n_second, reset_num_timesteps=False)

    # Episode counts may differ (the actions differ), the schedule does not.
    schedule = {k: v for k, v in counters(single).items() if k != "episodes"}
    assert {k: v for k, v in counters(resumed).items() if k != "episodes"} == schedule
    a, b = agent_state(single), agent_state(resumed)
    for key in a:
        if key.startswith(("policy.dynamics.", "opt.dynamics.")):
            assert th.equal(a[key], b[key]), key
    beta1, beta2 = single.actor.optimizer.defaults["betas"]
    step_bound = (1 - beta1) / math.sqrt((1 - beta2) * (1 - beta1**2 / beta2))
    n_steps = n_second * TINY["n_policy_updates"]
    bound = 2 * n_steps * single.learning_rate * step_bound
    moved = [(a[k] - b[k]).abs().max().item() for k in a if k.startswith(("policy.actor", "policy.critic", "log_ent"))]
    assert 0 < max(moved) <= bound


def test_resume_between_refits_is_exact_with_the_model_buffer(tmp_path):
    """With ``save_model_buffer``/``load_model_buffer`` a resume between refits is exact too, bit for bit."""
    n_first, n_second = 170, 60  # refits at 101 and 151 before, 201 after
    kwargs = dict(TINY, planner=None, device="cpu")
    single, env = _uninterrupted_and_checkpointed(tmp_path, kwargs, n_first, n_second)
    resumed = POMP.load(tmp_path / "agent.zip", env=env, force_reset=False, device="cpu")
    resumed.load_replay_buffer(tmp_path / "replay.pkl")
    resumed.load_model_buffer(tmp_path / "model_buffer.pt")
    resumed.learn(n_second, reset_num_timesteps=False)
    assert counters(resumed) == counters(single)
    assert_same(agent_state(resumed), agent_state(single))
    assert resumed.model_buffer.state_dict()["blocks"] == single.model_buffer.state_dict()["blocks"] == [200] * 3


class RecordingCheckpoint(CheckpointCallback):
    """SB3's CheckpointCallback that also records the agent's state at each checkpoint."""

    def __init__(self, save_freq: int, save_path: Path) -> None:
        super().__init__(save_freq, str(save_path), name_prefix="pomp", save_replay_buffer=True)
        self.states: dict[int, tuple] = {}

    def _on_step(self) -> bool:
        due = self.n_calls % self.save_freq == 0
        result = super()._on_step()
        if due:
            self.states[self.num_timesteps] = (agent_state(self.model), counters(self.model), replay(self.model))
        return result


def test_checkpoint_callback_restores_the_run(tmp_path):
    model = POMP("MlpPolicy", ENV, seed=1, rollout_length=SCHEDULE, **TINY, planner=None)
    checkpoints = RecordingCheckpoint(80, tmp_path)
    model.learn(170, callback=checkpoints)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "pomp_160_steps.zip",
        "pomp_80_steps.zip",
        "pomp_replay_buffer_160_steps.pkl",
        "pomp_replay_buffer_80_steps.pkl",
    ]  # and no temporary files left behind by the atomic writes

    # A fresh process: new env, the checkpoint and its replay buffer.
    resumed = POMP.load(tmp_path / "pomp_160_steps.zip", env=make_vec_env(ENV, n_envs=1, seed=5))
    resumed.load_replay_buffer(tmp_path / "pomp_replay_buffer_160_steps.pkl")
    state, count, data = checkpoints.states[160]
    assert_same(agent_state(resumed), state)  # ensemble, normalisers, elites, optimisers, temperature
    assert counters(resumed) == count  # rollout schedule position and model-retrain counter
    assert count["last_model_fit"] == 151 and count["rollout_length"] == 2
    assert_same(replay(resumed), data)
    assert resumed.model_buffer.size() == 0

    resumed.learn(60, reset_num_timesteps=False)  # steps 161..220: the model buffer is regenerated at 161
    assert (
        resumed.model_pipeline.last_fit_timestep == 201 and resumed.model_pipeline.n_fits == count["n_model_fits"] + 1
    )
    assert resumed.model_buffer.size() > 0 and all_finite(resumed)


def test_resume_with_reset_num_timesteps_keeps_the_model_schedule(fitted_pendulum, tmp_path):
    """rl_zoo3's `-i agent.zip` calls learn() with reset_num_timesteps=True: SB3 restarts num_timesteps at 0."""
    fitted_pendulum.save(tmp_path / "agent.zip")
    fitted_pendulum.save_replay_buffer(tmp_path / "replay_buffer.pkl")
    resumed = POMP.load(tmp_path / "agent.zip", env=make_vec_env(ENV, n_envs=1, seed=4), learning_starts=0)
    resumed.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    lengths = []
    generate = resumed.generate_model_rollouts

    def recording_generate():
        lengths.append(rollout_length_at(resumed.rollout_length, resumed._agent_timesteps))
        return generate()

    resumed.generate_model_rollouts = recording_generate
    resumed.learn(60)  # reset_num_timesteps=True
    assert resumed.num_timesteps == 60 and resumed._agent_timesteps == 220
    # The schedule continues from step 160: rollouts of length 2 at 161, a refit at 201 (50 after 151).
    assert lengths[0] == rollout_length_at(SCHEDULE, 161) == 2
    assert (
        resumed.model_pipeline.last_fit_timestep == 201
        and resumed.model_pipeline.n_fits == fitted_pendulum.model_pipeline.n_fits + 1
    )
