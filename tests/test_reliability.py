"""Reliability (issue 5): exact resume, interrupts and files, bad predict input, numerical faults, memory."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS, agent_state
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_pomp import POMP
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.memory_check import RSSRecorder, buffers_full_step, rss_slope
from sb3_pomp.model_trainer import EnsembleTrainer
from sb3_pomp.pomp.model_pipeline import rollout_length_at

ENV = "InvertedPendulum-v5"
TINY = TINY_POMP_KWARGS  # refits at steps 101, 151, 201, ...
SMALL_D3P = dict(planner="d3p", planner_kwargs=dict(n_iterations=3, n_step_sizes=8))
SCHEDULE = (100, 300, 1, 3)  # rollout length 1 -> 3 between steps 100 and 300


# ------------------------------------------------------------------------------------------------ helpers
def counters(model: POMP) -> dict[str, object]:
    return dict(
        num_timesteps=model.num_timesteps,
        agent_timesteps=model._agent_timesteps,
        n_updates=model._n_updates,
        n_model_fits=model.model_pipeline.n_fits,
        last_model_fit=model.model_pipeline.last_fit_timestep,
        rollout_length=rollout_length_at(model.rollout_length, model._agent_timesteps),
        episodes=model._episode_num,
    )


def replay(model: POMP) -> dict[str, np.ndarray]:
    rb = model.replay_buffer
    n = rb.size()
    data = {k: getattr(rb, k)[:n].copy() for k in ("observations", "next_observations", "actions", "rewards", "dones")}
    data["pos_full"] = np.array([rb.pos, rb.full])
    return data


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], th.Tensor):
            assert th.equal(a[key], b[key]), key
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def all_finite(model: POMP) -> bool:
    return all(bool(th.isfinite(p).all()) for p in model.policy.parameters())


def real_obs(model: POMP, n: int = 4, seed: int = 0) -> np.ndarray:
    data = model._real_view().all().observations
    idx = th.randperm(data.shape[0], generator=th.Generator().manual_seed(seed))[:n]
    return data[idx].numpy()


def in_bounds(model: POMP, actions: np.ndarray) -> bool:
    low, high = model.action_space.low, model.action_space.high
    return bool(np.isfinite(actions).all() and (actions >= low).all() and (actions <= high).all())


@pytest.fixture(scope="module")
def fitted():
    model = POMP("MlpPolicy", ENV, seed=2, rollout_length=SCHEDULE, **TINY, **SMALL_D3P)
    model.learn(160)  # fits at 101 and 151
    return model


# ------------------------------------------------------------------------------------------------ 1. resume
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


def test_resume_with_reset_num_timesteps_keeps_the_model_schedule(fitted, tmp_path):
    """rl_zoo3's `-i agent.zip` calls learn() with reset_num_timesteps=True: SB3 restarts num_timesteps at 0."""
    fitted.save(tmp_path / "agent.zip")
    fitted.save_replay_buffer(tmp_path / "replay_buffer.pkl")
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
        and resumed.model_pipeline.n_fits == fitted.model_pipeline.n_fits + 1
    )


# ------------------------------------------------------------------------------------ 2. interrupts and files
class TransitionLog(gym.Wrapper):
    """Records every (observation, next observation) pair the env really produced."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.pairs: set[tuple[bytes, bytes]] = set()
        self.last = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.last = np.asarray(obs, dtype=np.float64)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs64 = np.asarray(obs, dtype=np.float64)
        self.pairs.add((self.last.tobytes(), obs64.tobytes()))
        self.last = obs64
        return obs, reward, terminated, truncated, info


def test_ctrl_c_in_learn_leaves_the_agent_usable(tmp_path):
    log = TransitionLog(gym.make(ENV))
    model = POMP("MlpPolicy", log, seed=0, **TINY, planner=None)

    class CtrlC(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 130:  # after env.step(), before its transition is stored
                raise KeyboardInterrupt
            return True

    with pytest.raises(KeyboardInterrupt):
        model.learn(1000, callback=CtrlC())
    assert model.num_timesteps == 130
    model.save(tmp_path / "interrupted.zip")
    loaded = POMP.load(tmp_path / "interrupted.zip")
    assert in_bounds(loaded, loaded.predict(real_obs(model), deterministic=True)[0])

    model.learn(40, reset_num_timesteps=False)
    rb = model.replay_buffer
    stored = {
        (np.float64(rb.observations[i, 0]).tobytes(), np.float64(rb.next_observations[i, 0]).tobytes())
        for i in range(rb.size())
    }
    # No stored transition joins the state before the interrupted step to one after it.
    assert stored <= log.pairs
    assert model.num_timesteps == 170 and all_finite(model)


def _random_transitions(n: int, seed: int, obs_dim: int = 3, action_dim: int = 2) -> tuple[th.Tensor, ...]:
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, obs_dim, generator=g)
    actions = th.rand(n, action_dim, generator=g) * 2 - 1
    weights = th.randn(obs_dim + action_dim, obs_dim, generator=g)
    next_obs = obs + 0.1 * th.tanh(th.cat([obs, actions], dim=1) @ weights)
    return obs, actions, obs.sum(dim=1) + actions[:, 0], next_obs


def _trainer(seed: int = 0) -> EnsembleTrainer:
    th.manual_seed(seed)
    return EnsembleTrainer(ProbabilisticEnsemble(3, 2, n_members=3, n_elites=2, hidden_sizes=(16, 16)), max_epochs=5)


def _ensemble_state(trainer: EnsembleTrainer) -> dict[str, th.Tensor]:
    """The model's state dict and its trainer's Adam moments."""
    state = {k: v.clone() for k, v in trainer.ensemble.state_dict().items()}
    for pid, st in trainer.optimizer.state_dict()["state"].items():
        state.update({f"opt.{pid}.{k}": th.as_tensor(v).clone() for k, v in st.items()})
    return state


def test_ctrl_c_during_a_model_fit_keeps_the_previous_model():
    """A real Ctrl-C (SIGINT to this process) lands in the middle of a fit that would otherwise run for minutes."""
    trainer = _trainer()
    assert trainer.fit(*_random_transitions(300, seed=0)).improved
    before = _ensemble_state(trainer)
    trainer.max_epochs, trainer.max_epochs_since_update = 10_000, 10_000
    ctrl_c = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    # A shell starts background jobs with SIGINT ignored; make Ctrl-C raise KeyboardInterrupt as in a terminal.
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    start = time.perf_counter()
    ctrl_c.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            trainer.fit(*(2.0 * t for t in _random_transitions(5000, seed=1)))  # new normalisers, many epochs
    finally:
        ctrl_c.cancel()
        signal.signal(signal.SIGINT, previous_handler)
    assert time.perf_counter() - start >= 0.5  # it was inside the fit, after the normalisers had been refit
    assert_same(_ensemble_state(trainer), before)


def test_ctrl_c_inside_train_leaves_the_agent_consistent(tmp_path):
    calls = {"actor_batches": 0}

    def termination(obs, actions, next_obs):
        if obs.shape[0] == TINY["batch_size"]:  # the MAAC actor loss, inside the policy updates
            calls["actor_batches"] += 1
            if calls["actor_batches"] == 5:
                raise KeyboardInterrupt
        return th.zeros(obs.shape[0], dtype=th.bool, device=obs.device)

    model = POMP("MlpPolicy", ENV, seed=0, termination_fn=termination, **TINY, **SMALL_D3P)
    # torch's default is True, but torch.compile (tests/test_compile.py) switches it off process-wide.
    previous = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(True)
    try:
        with pytest.raises(KeyboardInterrupt):
            model.learn(300)
        assert th.distributions.Distribution._validate_args is True  # restored by the interrupted learn
    finally:
        th.distributions.Distribution.set_default_validate_args(previous)
    assert model.dynamics._frozen_elites is None
    assert model.policy.planner.planner.n_iterations == model.policy.planner.eval_iterations
    assert all_finite(model)
    model.save(tmp_path / "agent.zip")
    loaded = POMP.load(tmp_path / "agent.zip", env=make_vec_env(ENV, n_envs=1), termination_fn=termination)
    assert in_bounds(loaded, loaded.predict(real_obs(model), deterministic=True)[0])
    model.learn(20, reset_num_timesteps=False)
    assert all_finite(model) and model.num_timesteps > 100


# Run in a child process: the file-size limit would also hit pytest's own capture files.
_SAVE_WITH_A_FULL_DISK = """
import errno, resource, signal, sys
from sb3_pomp import POMP
agent_zip, replay_pkl, new = sys.argv[1:4]
model = POMP.load(agent_zip)
model.load_replay_buffer(replay_pkl)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))  # every file stops at 4 KiB: a disk that fills up
for save, target in ((model.save, agent_zip), (model.save, new), (model.save_replay_buffer, replay_pkl)):
    try:
        save(target)
    except OSError as e:
        print("failed", errno.errorcode.get(e.errno, e.errno))
    else:
        print("saved")
"""


def test_save_is_atomic(fitted, tmp_path):
    """A real write failure (the OS refuses to grow any file past 4 KiB) in the middle of save and
    save_replay_buffer leaves the previous files intact and no partial or temporary file behind."""
    path = tmp_path / "agent.zip"
    fitted.save(path)
    fitted.save_replay_buffer(tmp_path / "replay.pkl")
    good_zip, good_pkl = path.read_bytes(), (tmp_path / "replay.pkl").read_bytes()
    assert len(good_zip) > 4096 and len(good_pkl) > 4096
    args = [str(path), str(tmp_path / "replay.pkl"), str(tmp_path / "new")]  # "new" would be new.zip
    out = subprocess.run(
        [sys.executable, "-c", _SAVE_WITH_A_FULL_DISK, *args], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == ["failed EFBIG"] * 3, out.stdout
    assert path.read_bytes() == good_zip and (tmp_path / "replay.pkl").read_bytes() == good_pkl
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.zip", "replay.pkl"]  # no partial or temp file
    assert POMP.load(path).dynamics.is_fitted


def test_load_errors_name_the_file(fitted, tmp_path):
    sac = SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8]))
    sac.save(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match=r"sac\.zip was not saved by POMP \(it looks like a SAC model\)"):
        POMP.load(tmp_path / "sac.zip")

    fitted.save(tmp_path / "agent.zip")
    data = (tmp_path / "agent.zip").read_bytes()
    (tmp_path / "truncated.zip").write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    (tmp_path / "flipped.zip").write_bytes(bytes(flipped))
    (tmp_path / "text.zip").write_bytes(b"not a zip at all")
    for name in ("truncated.zip", "flipped.zip", "text.zip"):
        with pytest.raises(ValueError, match=rf"POMP.load: .*{name}"):
            POMP.load(tmp_path / name)

    fitted.save_replay_buffer(tmp_path / "replay.pkl")
    pkl = (tmp_path / "replay.pkl").read_bytes()
    (tmp_path / "truncated.pkl").write_bytes(pkl[: len(pkl) // 2])
    sac.save_replay_buffer(tmp_path / "sac_replay.pkl")
    buffer = fitted.replay_buffer
    with pytest.raises(ValueError, match=r"truncated\.pkl"):
        fitted.load_replay_buffer(tmp_path / "truncated.pkl")
    with pytest.raises(ValueError, match=r"sac_replay\.pkl holds observations \(3,\)"):
        fitted.load_replay_buffer(tmp_path / "sac_replay.pkl")
    assert fitted.replay_buffer is buffer  # left in place


# ----------------------------------------------------------------------------------- 3. bad input to predict
def test_predict_rejects_bad_shapes_and_dtypes(fitted):
    n = fitted.observation_space.shape[0]
    for shape in [(n + 1,), (2, n + 1), (2, 1, n), ()]:
        with pytest.raises(ValueError, match="Unexpected observation shape"):
            fitted.predict(np.zeros(shape, dtype=np.float32))
    for bad in [np.array(["a"] * n), np.zeros(n, dtype=complex), np.array([None] * n), [[1.0, "x", 2.0, 3.0]]]:
        with pytest.raises(ValueError, match="dtype"):
            fitted.predict(bad)
    with pytest.raises(ValueError, match="dict"):
        fitted.predict({"obs": np.zeros(n)})
    actions, _ = fitted.predict(np.zeros(n, dtype=np.int64))  # integers are fine
    assert actions.shape == fitted.action_space.shape


def test_nonfinite_observations_fall_back_to_the_policy(fitted):
    obs = real_obs(fitted, n=5, seed=1)
    bad = obs.copy()
    bad[1, 0], bad[3, 2], bad[4, :] = np.nan, np.inf, -np.inf
    count = fitted.policy.n_nonfinite_obs
    with pytest.warns(RuntimeWarning, match="NaN/inf in observations"):
        actions, _ = fitted.predict(bad, deterministic=True)
    assert in_bounds(fitted, actions) and fitted.policy.n_nonfinite_obs == count + 3
    clean, _ = fitted.predict(obs[[0, 2]], deterministic=True)  # the planner still decides for finite rows
    np.testing.assert_allclose(actions[[0, 2]], clean, atol=1e-5)
    mean_obs = fitted.dynamics.input_mean[: obs.shape[1]].numpy()
    sanitised = th.as_tensor(np.where(np.isfinite(bad), bad, mean_obs)[[1, 3, 4]])
    with th.no_grad():
        policy_actions = fitted.policy.unscale_action(fitted.actor(sanitised, deterministic=True).numpy())
    np.testing.assert_allclose(actions[[1, 3, 4]], policy_actions, atol=1e-5)
    with pytest.warns(RuntimeWarning):
        assert in_bounds(fitted, fitted.predict(bad, deterministic=False)[0])

    fitted.policy.nonfinite_obs = "raise"
    try:
        with pytest.raises(ValueError, match=r"NaN/inf values \(3 of 5 row\(s\), indices \[1, 3, 4\]"):
            fitted.predict(bad)
        assert in_bounds(fitted, fitted.predict(obs)[0])
    finally:
        fitted.policy.nonfinite_obs = "fallback"
    assert POMP("MlpPolicy", ENV, nonfinite_obs="raise", **TINY).policy.nonfinite_obs == "raise"
    with pytest.raises(ValueError, match="nonfinite_obs"):
        POMP("MlpPolicy", ENV, nonfinite_obs="ignore")


def test_far_out_of_distribution_observations_give_bounded_actions(fitted):
    obs = real_obs(fitted, n=4, seed=2).astype(np.float32)
    with np.errstate(over="ignore"):  # the last one overflows to inf in places, on purpose
        extreme = [obs * 1e3, obs * 1e6, np.full_like(obs, 3e38), np.full_like(obs, -3e38), obs * np.float32(1e38)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for x in extreme:
            for deterministic in (True, False):
                assert in_bounds(fitted, fitted.predict(x, deterministic=deterministic)[0])
            single, _ = fitted.predict(x[0], deterministic=True)
            assert single.shape == fitted.action_space.shape and in_bounds(fitted, single)


def test_nonfinite_model_or_policy_outputs_never_reach_the_action(fitted):
    obs = real_obs(fitted, n=6, seed=3)
    fitted.set_planner(None)
    policy_actions, _ = fitted.predict(obs, deterministic=True)
    fitted.set_planner(SMALL_D3P["planner"], **SMALL_D3P["planner_kwargs"])
    bias = fitted.dynamics.output_layer.bias
    good = bias.detach().clone()
    try:
        with th.no_grad():
            bias[..., 1] = math.nan  # a broken model: every prediction is NaN in one observation dimension
        fallbacks = fitted.policy.planner.n_fallback_total
        actions, _ = fitted.predict(obs, deterministic=True)
    finally:
        with th.no_grad():
            bias.copy_(good)
    assert fitted.policy.planner.n_fallback_total == fallbacks + len(obs)
    np.testing.assert_allclose(actions, policy_actions, atol=1e-6)  # every row fell back to the policy action

    weights = [p.detach().clone() for p in fitted.actor.parameters()]
    try:
        with th.no_grad():
            next(iter(fitted.actor.parameters())).fill_(math.nan)
        # With the planner: its fallback (the proposal is NaN) gives the middle of the action box.
        assert in_bounds(fitted, fitted.predict(obs, deterministic=True)[0])
        fitted.set_planner(None)
        count = fitted.policy.n_nonfinite_actions
        with pytest.warns(RuntimeWarning, match="non-finite actions"):
            actions, _ = fitted.predict(obs, deterministic=False)
        middle = (fitted.action_space.low + fitted.action_space.high) / 2
        np.testing.assert_allclose(actions, np.broadcast_to(middle, actions.shape))
        assert fitted.policy.n_nonfinite_actions == count + len(obs)
    finally:
        with th.no_grad():
            for p, w in zip(fitted.actor.parameters(), weights):
                p.copy_(w)
        fitted.set_planner(SMALL_D3P["planner"], **SMALL_D3P["planner_kwargs"])


# --------------------------------------------------------------------------------- 4. numerical faults in training
class FaultyEnv(gym.Wrapper):
    """Emits a NaN reward, a huge observation and an inf observation once each, at given steps."""

    def __init__(self, env: gym.Env, faults: dict[int, str]) -> None:
        super().__init__(env)
        self.faults = faults
        self.t = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        kind = self.faults.get(self.t)
        if kind == "nan_reward":
            reward = math.nan
        elif kind == "huge_obs":
            obs = np.full_like(obs, 1e30)
        elif kind == "inf_obs":
            obs = obs.copy()
            obs[0] = np.inf
        return obs, reward, terminated, truncated, info


def test_faulty_env_transitions_never_reach_training():
    env = FaultyEnv(gym.make(ENV), {110: "nan_reward", 125: "huge_obs", 140: "inf_obs"})
    # real_ratio=0.5: half of every critic batch is real data, so a faulty transition would be drawn often.
    model = POMP("MlpPolicy", env, seed=0, **TINY, planner=None, real_ratio=0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(250)
    messages = " ".join(str(w.message) for w in caught)
    assert "NaN/inf or |value| > 1e+06 in a transition's reward" in messages
    assert "in a transition's next observation" in messages and "Likely causes" in messages
    # One faulty reward, and each faulty observation ends one transition and starts the next.
    assert model._n_invalid_transitions == 5
    assert model.learner.n_skipped_calls == 0 and model.model_pipeline.n_failed_fits == 0
    assert model.model_pipeline.last_fit_timestep == 201 and all_finite(model)
    batch = model._real_view().sample(20_000)
    assert all(bool((t.abs() <= 1e6).all()) for t in batch)
    next_obs, reward = model.dynamics.step_elite_mean(batch.observations[:100], batch.actions[:100])
    assert th.isfinite(next_obs).all() and th.isfinite(reward).all()


@pytest.mark.parametrize("fault", ["blown_up_model", "exploding_critic"])
def test_a_faulty_policy_update_is_undone(fitted, fault):
    """Real faulty states, no patched code: a dynamics model whose output layer holds an inf (the MAAC actor loss
    turns NaN), or a critic whose output layer is so large that its TD loss overflows float32."""

    def policy_state() -> dict[str, th.Tensor]:
        return {k: v for k, v in agent_state(fitted).items() if "dynamics" not in k}

    if fault == "blown_up_model":
        corrupted, value = fitted.dynamics.output_layer.bias, math.inf
    else:
        corrupted, value = fitted.critic.layers[-1].weight, 1e25
    good = corrupted.detach().clone()
    with th.no_grad():
        if fault == "blown_up_model":
            corrupted[..., 1] = value  # the mean of the first observation change, in every member
        else:
            corrupted.mul_(value)
    try:
        before, n_updates, skipped = policy_state(), fitted._n_updates, fitted.learner.n_skipped_calls
        with pytest.warns(RuntimeWarning, match=r"non-finite values \(NaN/inf\) in the critic/actor updates.*Likely"):
            fitted.train(gradient_steps=1)
        assert_same(policy_state(), before)
        assert fitted._n_updates == n_updates and fitted.learner.n_skipped_calls == skipped + 1
    finally:
        with th.no_grad():
            corrupted.copy_(good)
    before = policy_state()
    fitted.train(gradient_steps=1)
    after = policy_state()
    assert fitted._n_updates == n_updates + TINY["n_policy_updates"]
    assert not th.equal(after["policy.actor.latent_pi.0.weight"], before["policy.actor.latent_pi.0.weight"])
    assert all(bool(th.isfinite(v).all()) for v in after.values())


def _set_lr(optimizer: th.optim.Optimizer, lr: float) -> float:
    old = optimizer.param_groups[0]["lr"]
    for group in optimizer.param_groups:
        group["lr"] = lr
    return old


def test_a_nan_model_loss_leaves_a_trainable_model():
    """A real fault, no patched code: a learning rate so large that the first step sends the weights to inf."""
    trainer = _trainer()
    data = _random_transitions(400, seed=0)
    assert trainer.fit(*data).improved
    before = _ensemble_state(trainer)
    lr = _set_lr(trainer.optimizer, 1e35)
    info = trainer.fit(*(2.0 * t for t in data))  # new normalisers too
    assert not info.improved and "non-finite holdout loss in epoch 1" in info.message
    _set_lr(trainer.optimizer, lr)
    after = _ensemble_state(trainer)
    assert_same(after, before)  # weights, normalisers, elites, Adam moments
    # The next fit trains normally (with NaN Adam moments every later fit would stop after one epoch).
    info = trainer.fit(*data)
    assert info.improved and info.message == "" and info.epochs == 5
    assert all(bool(th.isfinite(p).all()) for p in trainer.ensemble.parameters())


def test_a_failed_model_retrain_keeps_the_previous_model(fitted):
    before = {k: v.clone() for k, v in fitted.dynamics.state_dict().items()}
    fits, failed = fitted.model_pipeline.n_fits, fitted.model_pipeline.n_failed_fits
    lr = _set_lr(fitted.model_pipeline.trainer.optimizer, 1e35)  # a real failing fit: the first step overflows
    try:
        with pytest.warns(RuntimeWarning, match="previous model is kept.*Likely causes: NaN/inf or unnormalised"):
            fitted.train_dynamics()
    finally:
        _set_lr(fitted.model_pipeline.trainer.optimizer, lr)
    assert fitted.model_pipeline.n_fits == fits and fitted.model_pipeline.n_failed_fits == failed + 1
    assert_same({k: v for k, v in fitted.dynamics.state_dict().items()}, before)
    assert fitted.train_dynamics().improved  # and the next refit works


# ----------------------------------------------------------------------------------------------- 6. memory
def test_memory_check_helpers():
    """The soak's helpers on known samples, and the recorder on an agent without a model buffer."""
    records = [
        {"step": step, "rss_mib": rss, "real_buffer": min(step, 300)}
        for step, rss in [(0, 100.0), (200, 150.0), (300, 160.0), (400, 162.0), (500, 164.0)]
    ]
    assert buffers_full_step(records, 300, learning_starts=100) == 300
    assert buffers_full_step(records, 300, learning_starts=100, warmup=250) == 400
    assert buffers_full_step(records, 1000, learning_starts=100) == 500  # never full: the last sample
    assert rss_slope(records, 300) == pytest.approx(20.0)  # 2 MiB per 100 steps
    assert math.isnan(rss_slope(records, 500))
    recorder = RSSRecorder(every=10)
    SAC("MlpPolicy", "Pendulum-v1", learning_starts=1000, seed=0).learn(20, callback=recorder)
    assert [r["step"] for r in recorder.records] == [0, 10, 20]
    assert set(recorder.records[0]) == {"step", "rss_mib", "real_buffer", "seconds"}
    assert recorder.records[-1]["real_buffer"] == 19  # sampled before SB3 stores the step's transition
    assert recorder.records[-1]["rss_mib"] > 0


def test_short_soak_memory_is_flat():
    """CI-sized version of benchmarks/soak.py: RSS must not grow once the buffers are full."""
    buffer_size = 300
    kwargs = dict(
        buffer_size=buffer_size,
        rollout_batch_size=300,
        n_policy_updates=1,
        planner=None,
        learning_starts=200,
        batch_size=32,
        horizon=3,
        model_train_freq=100,
        n_ensemble=3,
        n_elites=2,
        model_hidden_sizes=(32, 32),
        model_max_epochs=3,
        policy_kwargs=dict(net_arch=[32, 32]),
    )
    recorder = RSSRecorder(every=125)
    POMP("MlpPolicy", "Hopper-v5", seed=0, **kwargs).learn(1250, callback=recorder)
    records = recorder.records
    start = buffers_full_step(records, buffer_size, kwargs["learning_starts"])
    assert start <= 500
    after = [r for r in records if r["step"] >= start]
    growth = after[-1]["rss_mib"] - after[0]["rss_mib"]
    slope = rss_slope(records, start)
    assert growth < 10.0 and slope < 8.0, (growth, slope, records)
