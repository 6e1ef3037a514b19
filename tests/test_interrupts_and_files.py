"""Interrupts and files (docs/reliability.md): Ctrl-C in ``learn``, in a model fit and inside ``train``; atomic saves;
load errors that name the file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from reliability import (
    ENV,
    SMALL_D3P,
    TINY,
    all_finite,
    assert_same,
    ensemble_state,
    in_bounds,
    random_transitions,
    real_obs,
    small_trainer,
)
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_pomp import POMP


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


def test_ctrl_c_during_a_model_fit_keeps_the_previous_model():
    """A real Ctrl-C (SIGINT to this process) lands in the middle of a fit that would otherwise run for minutes."""
    trainer = small_trainer()
    assert trainer.fit(*random_transitions(300, seed=0)).improved
    before = ensemble_state(trainer)
    trainer.max_epochs, trainer.max_epochs_since_update = 10_000, 10_000
    ctrl_c = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    # A shell starts background jobs with SIGINT ignored; make Ctrl-C raise KeyboardInterrupt as in a terminal.
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    start = time.perf_counter()
    ctrl_c.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            trainer.fit(*(2.0 * t for t in random_transitions(5000, seed=1)))  # new normalisers, many epochs
    finally:
        ctrl_c.cancel()
        signal.signal(signal.SIGINT, previous_handler)
    assert time.perf_counter() - start >= 0.5  # it was inside the fit, after the normalisers had been refit
    assert_same(ensemble_state(trainer), before)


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


def test_save_is_atomic(fitted_pendulum, tmp_path):
    """A real write failure (the OS refuses to grow any file past 4 KiB) in the middle of save and
    save_replay_buffer leaves the previous files intact and no partial or temporary file behind."""
    path = tmp_path / "agent.zip"
    fitted_pendulum.save(path)
    fitted_pendulum.save_replay_buffer(tmp_path / "replay.pkl")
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


def test_load_errors_name_the_file(fitted_pendulum, tmp_path):
    sac = SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, policy_kwargs=dict(net_arch=[8]))
    sac.save(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match=r"sac\.zip was not saved by POMP \(it looks like a SAC model\)"):
        POMP.load(tmp_path / "sac.zip")

    fitted_pendulum.save(tmp_path / "agent.zip")
    data = (tmp_path / "agent.zip").read_bytes()
    (tmp_path / "truncated.zip").write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    (tmp_path / "flipped.zip").write_bytes(bytes(flipped))
    (tmp_path / "text.zip").write_bytes(b"not a zip at all")
    for name in ("truncated.zip", "flipped.zip", "text.zip"):
        with pytest.raises(ValueError, match=rf"POMP.load: .*{name}"):
            POMP.load(tmp_path / name)

    fitted_pendulum.save_replay_buffer(tmp_path / "replay.pkl")
    pkl = (tmp_path / "replay.pkl").read_bytes()
    (tmp_path / "truncated.pkl").write_bytes(pkl[: len(pkl) // 2])
    sac.save_replay_buffer(tmp_path / "sac_replay.pkl")
    buffer = fitted_pendulum.replay_buffer
    with pytest.raises(ValueError, match=r"truncated\.pkl"):
        fitted_pendulum.load_replay_buffer(tmp_path / "truncated.pkl")
    with pytest.raises(ValueError, match=r"sac_replay\.pkl holds observations \(3,\)"):
        fitted_pendulum.load_replay_buffer(tmp_path / "sac_replay.pkl")
    assert fitted_pendulum.replay_buffer is buffer  # left in place
