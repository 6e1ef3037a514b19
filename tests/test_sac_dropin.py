"""
POMP as a drop-in for SAC users (issue 15): SAC's arguments, train/eval modes with batch norm and dropout,
``VecNormalize``, float-only ``get_parameters`` and zips saved before the change.

Real envs (Pendulum-v1, Hopper-v5) with tiny settings, in the style of SB3's own algorithm tests.
"""

from __future__ import annotations

import copy
import inspect
import os
import subprocess
import sys
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS, critic_batches
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecNormalize
from torch import nn

from sb3_pomp import POMP
from sb3_pomp.pomp.losses import min_q
from sb3_pomp.termination_lookup import termination_fn_for_env

DATA = Path(__file__).resolve().parent / "data"
BEFORE_ZIP = DATA / "pomp_before_issue15.zip"  # saved by commit 69c6e1e (before this issue), 200 KB


def tiny(**overrides: object) -> dict:
    """The tiny settings with ``overrides`` (``None`` removes a key)."""
    kwargs = copy.deepcopy(TINY_POMP_KWARGS)
    for key, value in overrides.items():
        if value is None:
            kwargs.pop(key, None)
        else:
            kwargs[key] = value
    return kwargs


# ------------------------------------------------------------------------------------------- SAC's arguments
SAC_PARAMETERS = {
    name: p for name, p in inspect.signature(SAC.__init__).parameters.items() if name not in ("self", "policy", "env")
}


def test_every_sac_argument_is_a_pomp_argument():
    pomp = inspect.signature(POMP.__init__).parameters
    assert sorted(set(SAC_PARAMETERS) - set(pomp)) == []


def test_sac_keyword_set_with_sac_defaults_learns():
    """Every SAC keyword with SAC's default value (so ``gradient_steps=1``: one update per env step), plus tiny
    values for POMP's own model-based knobs."""
    kwargs = {name: p.default for name, p in SAC_PARAMETERS.items() if name != "_init_setup_model"}
    assert kwargs["gradient_steps"] == 1 and kwargs["learning_starts"] == 100 and kwargs["use_sde"] is False
    kwargs.update(seed=0, buffer_size=2000)
    pomp_only = tiny(n_policy_updates=None, learning_starts=None, batch_size=None, buffer_size=None, policy_kwargs=None)
    model = POMP("MlpPolicy", "Pendulum-v1", **kwargs, **pomp_only)
    assert (model.gradient_steps, model.n_policy_updates) == (1, None)
    model.learn(130)
    assert model._n_updates == 30  # one train() call per step after learning_starts, one update each
    assert model.dynamics.is_fitted and model.policy.planner is not None


@pytest.mark.parametrize(
    "train_freq, gradient_steps, n_envs, steps, expected",
    [
        ((4, "step"), 3, 1, 140, 10 * 3),  # train() at steps 104, 108, ..., 140: 3 updates each
        ((4, "step"), -1, 1, 140, 10 * 4),  # -1: one update per env step collected
        (2, -1, 2, 140, 10 * 4),  # 2 vectorised steps of 2 envs per train(): 4 updates
        ((1, "episode"), 5, 1, 400, 2 * 5),  # Pendulum episodes end at 200 and 400
    ],
)
def test_gradient_steps_follow_sb3(train_freq, gradient_steps, n_envs, steps, expected):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    kwargs = tiny(n_policy_updates=None, planner="d3p", planner_kwargs=dict(n_iterations=1, n_step_sizes=2))
    model = POMP("MlpPolicy", env, train_freq=train_freq, gradient_steps=gradient_steps, seed=0, **kwargs)
    model.learn(steps)
    assert model._n_updates == expected


def test_n_policy_updates_counts_per_env_step_with_train_freq():
    model = POMP("MlpPolicy", "Pendulum-v1", train_freq=(4, "step"), seed=0, **tiny(n_policy_updates=3))
    model.learn(140)
    assert model._n_updates == 10 * 4 * 3  # 10 train() calls of 4 env steps, N_p = 3 per env step


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(gradient_steps=2, n_policy_updates=3), "got both gradient_steps=2 and n_policy_updates=3; give one"),
        (dict(gradient_steps=-2), "gradient_steps must be an int >= -1"),
        (dict(gradient_steps=1.5), "gradient_steps must be an int >= -1"),
        (dict(optimize_memory_usage=True), "optimize_memory_usage=True is not supported.*jumps to reset states"),
        (dict(use_sde=True), "use_sde=True \\(gSDE\\) is not supported.*squashed_gaussian_log_prob"),
        (dict(n_steps=3), "n-step returns.*set horizon=H"),
        (dict(replay_buffer_class=NStepReplayBuffer), "n-step returns.*NStepReplayBuffer"),
    ],
)
def test_refused_sac_arguments_say_what_to_do(kwargs, match):
    with pytest.raises(ValueError, match=match):
        POMP("MlpPolicy", "Pendulum-v1", **kwargs)


def test_sde_arguments_without_use_sde_are_accepted_as_in_sac():
    model = POMP("MlpPolicy", "Pendulum-v1", use_sde=False, sde_sample_freq=4, use_sde_at_warmup=True, **tiny())
    assert model.use_sde is False and model.sde_sample_freq == 4


def test_other_sac_arguments_behave_as_in_sac(tmp_path):
    """Non-default forms of the SAC arguments POMP shares: what SAC would do with them, POMP does."""

    def schedule(progress_remaining: float) -> float:
        return 1e-3 * progress_remaining

    kwargs = tiny(
        learning_rate=schedule,
        action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)),
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
        ent_coef="auto_0.5",
        target_update_interval=2,
        target_entropy=-0.5,
        stats_window_size=7,
        tensorboard_log=str(tmp_path),
    )
    model = POMP("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    assert model.ent_coef_optimizer is not None and th.exp(model.log_ent_coef).item() == pytest.approx(0.5)
    assert model.target_entropy == -0.5 and model.replay_buffer.handle_timeout_termination is False
    model.learn(120)
    assert model.ep_info_buffer.maxlen == 7
    expected_lr = schedule(model._current_progress_remaining)
    for optimizer in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer):
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected_lr)
    assert list(tmp_path.glob("POMP_1/events.out.tfevents.*"))
    # A fixed temperature, as SAC's ent_coef=0.1: no temperature optimiser, the value is used as is.
    fixed = POMP("MlpPolicy", "Pendulum-v1", ent_coef=0.1, **tiny())
    assert fixed.ent_coef_optimizer is None and fixed.learner.temperature.value().item() == pytest.approx(0.1)


def test_n_critics_and_dict_net_arch_as_in_sac():
    policy_kwargs = dict(n_critics=3, net_arch=dict(pi=[16], qf=[24, 8]))
    model = POMP("MlpPolicy", "Pendulum-v1", seed=0, **tiny(policy_kwargs=policy_kwargs))
    sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=copy.deepcopy(policy_kwargs))
    # The actor is SAC's (same state dict), the critic has 3 Q-networks of SAC's architecture.
    assert {k: v.shape for k, v in model.actor.state_dict().items()} == {
        k: v.shape for k, v in sac.actor.state_dict().items()
    }
    assert [layer.weight.shape for layer in model.critic.layers] == [(3, 4, 24), (3, 24, 8), (3, 8, 1)]
    model.learn(150)
    obs, actions = th.randn(5, 3), th.rand(5, 1) * 2 - 1
    with th.no_grad():
        q = model.critic(obs, actions)
        assert len(q) == 3
        th.testing.assert_close(min_q(model.critic, obs, actions), th.cat(q, dim=1).min(dim=1).values)
        problem = model.policy.planner.problem(model.policy, deterministic=True)
        th.testing.assert_close(problem.terminal_value(obs, actions), th.cat(q, dim=1).min(dim=1).values)
    action, _ = model.predict(obs.numpy()[0], deterministic=True)
    assert action.shape == (1,)


# ------------------------------------------------------------------------------------ train / eval modes
class BatchNormDropoutExtractor(BaseFeaturesExtractor):
    """Linear -> BatchNorm1d -> ReLU -> Dropout, the kind of extractor that needs SB3's train/eval discipline."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 16) -> None:
        super().__init__(observation_space, features_dim)
        self.net = nn.Sequential(
            nn.Linear(int(observation_space.shape[0]), features_dim),
            nn.BatchNorm1d(features_dim),
            nn.ReLU(),
            nn.Dropout(0.2),
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.net(observations)


class PhaseRecorder(BaseCallback):
    """Knows whether SB3 is collecting (between on_rollout_start and on_rollout_end) or training, and checks the
    target critic's batch-norm statistics after every train() call."""

    def __init__(self) -> None:
        super().__init__()
        self.phase = "setup"
        self.stats_copied: list[bool] = []

    def _on_rollout_start(self) -> None:
        self.phase = "collect"
        model = self.model
        if model._n_updates > 0:  # a train() call just ended
            pairs = zip(model.learner.batch_norm_stats, model.learner.batch_norm_stats_target)
            self.stats_copied.append(all(th.equal(a, b) for a, b in pairs))

    def _on_rollout_end(self) -> None:
        self.phase = "train"

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("share_features_extractor", [False, True])
def test_batch_norm_and_dropout_modes_and_target_statistics(share_features_extractor, tmp_path):
    policy_kwargs = dict(
        net_arch=[32, 32],
        features_extractor_class=BatchNormDropoutExtractor,
        share_features_extractor=share_features_extractor,
    )
    kwargs = tiny(policy_kwargs=policy_kwargs, planner_kwargs=dict(n_iterations=2, n_step_sizes=4))
    model = POMP("MlpPolicy", "Pendulum-v1", seed=0, **kwargs)
    recorder = PhaseRecorder()
    records: list[tuple[str, bool, int]] = []
    modules = {id(m): m for net in (model.actor, model.critic) for m in net.modules()}
    for module in modules.values():
        if isinstance(module, (nn.BatchNorm1d, nn.Dropout)):
            module.register_forward_pre_hook(
                lambda mod, args: records.append((recorder.phase, mod.training, int(args[0].shape[0])))
            )
    assert (
        len(model.learner.batch_norm_stats) == 2 == len(model.learner.batch_norm_stats_target)
    )  # running mean and var

    model.learn(160, callback=recorder)  # model fits at 101 and 151, 60 train() calls

    batch, rollouts = kwargs["batch_size"], kwargs["rollout_batch_size"]
    collect = [r for r in records if r[0] == "collect"]
    train = [r for r in records if r[0] == "train"]
    assert collect and not any(training for _, training, _ in collect)  # acting and planning: eval mode
    assert any(n > 1 for _, _, n in collect)  # the planner ran (it evaluates several candidates at once)
    rollout_calls = [r for r in train if r[2] == rollouts]
    update_calls = [r for r in train if r[2] == batch]
    assert len(rollout_calls) + len(update_calls) == len(train)
    assert rollout_calls and not any(training for _, training, _ in rollout_calls)  # model rollouts: eval mode
    assert update_calls and all(training for _, training, _ in update_calls)  # critic and MAAC updates: train mode
    # SAC's copy of the running statistics at every target update (tau only averages the weights).
    assert len(recorder.stats_copied) == 59 and all(recorder.stats_copied)
    for critic_stat, target_stat in zip(model.learner.batch_norm_stats, model.learner.batch_norm_stats_target):
        assert th.equal(critic_stat, target_stat)
    assert not th.equal(
        model.learner.batch_norm_stats[0], th.zeros_like(model.learner.batch_norm_stats[0])
    )  # they did move

    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    first, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(first, model.predict(obs, deterministic=True)[0])  # dropout off in predict

    # Integer state (num_batches_tracked, elites, n_fits) leaves get_parameters() and survives save/load.
    params = model.get_parameters()
    assert not any("num_batches_tracked" in name for name in params["policy"])
    assert all(t.is_floating_point() for t in params["policy"].values())
    model.save(tmp_path / "bn.zip")
    loaded = POMP.load(tmp_path / "bn.zip", device="cpu")
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items()):
        assert th.equal(a, b), name
    np.testing.assert_array_equal(first, loaded.predict(obs, deterministic=True)[0])


def test_shared_features_extractor_passes_the_value_gradient_to_the_state():
    """With a shared extractor SB3's critic computes features without gradient; POMP's keeps the gradient with
    respect to the (model-predicted) state for the MAAC loss and the planner, still none into the extractor."""
    policy_kwargs = dict(net_arch=[32, 32], features_extractor_class=BatchNormDropoutExtractor)
    model = POMP(
        "MlpPolicy", "Pendulum-v1", seed=0, **tiny(policy_kwargs=dict(policy_kwargs, share_features_extractor=True))
    )
    model.policy.set_training_mode(False)
    obs = th.randn(6, 3, requires_grad=True)
    min_q(model.critic, obs, th.zeros(6, 1)).sum().backward()
    assert obs.grad is not None and obs.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.critic.features_extractor.parameters())
    assert all(p.grad is not None for p in model.critic.layers.parameters())
    # Data (no gradient needed): SB3's behaviour, no graph through the extractor.
    assert not model.critic._features(th.randn(6, 3)).requires_grad


# ---------------------------------------------------------------------------- float-only parameters, old zips
def test_get_parameters_are_floats_and_set_parameters_round_trips(tmp_path):
    model = POMP.load(BEFORE_ZIP, device="cpu")
    elites, n_fits = model.dynamics.elites.clone(), model.dynamics.n_fits.clone()
    params = model.get_parameters()
    # Every entry of the policy's state dict is a float tensor: workflows such as SB3's tests' rand_like work.
    random_policy = {name: th.rand_like(p) for name, p in params["policy"].items()}
    model.set_parameters({**params, "policy": random_policy}, exact_match=True)
    for name, value in model.get_parameters()["policy"].items():
        assert th.equal(value, random_policy[name]), name
    assert th.equal(model.dynamics.elites, elites) and th.equal(model.dynamics.n_fits, n_fits)  # kept
    # Partial updates as in SB3 (exact_match=False), and a missing float entry with exact_match=True fails.
    model.set_parameters({"policy": {"actor.mu.bias": th.zeros(1)}}, exact_match=False)
    assert th.equal(model.actor.mu.bias, th.zeros(1))
    with pytest.raises(RuntimeError, match="Missing key"):
        model.set_parameters({**params, "policy": {"actor.mu.bias": th.zeros(1)}}, exact_match=True)
    # A zip path: integer state comes from the zip's data.
    model.save(tmp_path / "saved.zip")
    model.dynamics.n_fits.fill_(0)
    model.set_parameters(str(tmp_path / "saved.zip"))
    assert th.equal(model.dynamics.n_fits, n_fits)
    assert model.dynamics.is_fitted


# --------------------------------------------------------------------------------------------- VecNormalize
class RecordingTermination:
    """A user termination function (Hopper's rule) that records the observations it is given."""

    def __init__(self) -> None:
        self.rule = termination_fn_for_env(gym.make("Hopper-v5"))
        self.obs: list[th.Tensor] = []

    def __call__(self, obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        self.obs.append(obs.detach().clone())
        return self.rule(obs, act, next_obs)


def test_termination_lookup_under_vec_normalize_still_refuses_other_wrappers():
    make = partial(gym.make, "Hopper-v5")
    expected = termination_fn_for_env(make())
    model = POMP("MlpPolicy", VecNormalize(DummyVecEnv([make])), **tiny())
    assert model.termination_fn == expected  # looked up for raw observations, which POMP gives it
    assert termination_fn_for_env(VecNormalize(DummyVecEnv([make])), allow_vec_normalize=True) == expected
    with pytest.raises(ValueError, match="allow_vec_normalize=True"):
        termination_fn_for_env(VecNormalize(DummyVecEnv([make])))  # standalone use: the caller must opt in
    with pytest.raises(ValueError, match="change the observation space"):
        POMP("MlpPolicy", VecFrameStack(VecNormalize(DummyVecEnv([make])), n_stack=2), **tiny())
    with pytest.raises(ValueError, match="NormalizeObservation"):
        POMP("MlpPolicy", VecNormalize(DummyVecEnv([lambda: gym.wrappers.NormalizeObservation(make())])), **tiny())


@pytest.fixture(scope="module")
def hopper_normalized(tiny_pomp_config):
    env = VecNormalize(make_vec_env("Hopper-v5", n_envs=1, seed=0), norm_obs=True, norm_reward=True)
    termination = RecordingTermination()
    model = POMP("MlpPolicy", env, seed=0, termination_fn=termination, **tiny_pomp_config())
    model.learn(220)
    return model, env, termination


def test_vec_normalize_model_is_raw_actor_and_critic_normalised(hopper_normalized):
    model, env, termination = hopper_normalized
    assert model.model_pipeline.n_fits >= 2 and model._n_updates == 240
    # SB3 stores original observations; the model is fitted on them (Hopper's height is about 1.2, not 0).
    raw = model.replay_buffer.observations[: model.replay_buffer.size(), 0]
    np.testing.assert_allclose(raw.mean(axis=0)[0], model.dynamics.input_mean[0].item(), atol=0.05)
    assert model.dynamics.input_mean[0].item() > 1.0
    # The termination function saw raw states in the model rollouts and the MAAC loss.
    seen = th.cat(termination.obs)
    assert 0.9 < seen[:, 0].median().item() < 1.5

    # Critic batches are normalised with the current statistics, like SB3's ReplayBuffer.sample(n, env).
    norm = model._normalization()
    assert norm is not None and norm.reward_std is not None
    th.manual_seed(0)
    raw_batch = critic_batches(model, 1)[0]
    th.manual_seed(0)
    critic_batch = critic_batches(model, 1, norm)[0]
    expected_obs = env.normalize_obs(raw_batch.observations.numpy())
    np.testing.assert_allclose(critic_batch.observations.numpy(), expected_obs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        critic_batch.next_observations.numpy(), env.normalize_obs(raw_batch.next_observations.numpy()), atol=1e-5
    )
    np.testing.assert_allclose(critic_batch.rewards.numpy(), env.normalize_reward(raw_batch.rewards.numpy()), atol=1e-5)
    th.testing.assert_close(critic_batch.actions, raw_batch.actions)


def test_vec_normalize_planner_maps_observations_back(hopper_normalized):
    model, env, termination = hopper_normalized
    env.training = False  # freeze the statistics for this check
    try:
        obs = env.reset()
        original = env.get_original_obs()
        termination.obs.clear()
        model.predict(obs, deterministic=True)
        # The planner's first termination check is on the de-normalised start state.
        np.testing.assert_allclose(termination.obs[0][:1].numpy(), original, rtol=1e-4, atol=1e-4)
        # The policy part of the plan sees normalised states: the proposal equals the actor on the env's obs.
        problem = model.policy.planner.problem(model.policy, True, model._normalization())
        with th.no_grad():
            raw = th.as_tensor(original, dtype=th.float32)
            th.testing.assert_close(problem.proposal(raw), model.actor(th.as_tensor(obs), deterministic=True))
    finally:
        env.training = True


def test_vec_normalize_save_load_the_sb3_way(hopper_normalized, tmp_path):
    model, env, _ = hopper_normalized
    model.save(tmp_path / "agent.zip")
    env.save(tmp_path / "vecnormalize.pkl")
    env.training = False
    try:
        obs = env.reset()
        expected, _ = model.predict(obs, deterministic=True)
    finally:
        env.training = True
    # Without an env (rl_zoo3's enjoy): the statistics saved with the agent map the observations back.
    alone = POMP.load(tmp_path / "agent.zip", device="cpu")
    np.testing.assert_allclose(alone.predict(obs, deterministic=True)[0], expected, atol=1e-5)
    # With the statistics loaded by VecNormalize.load: the env's statistics are used, and training continues.
    fresh = VecNormalize.load(str(tmp_path / "vecnormalize.pkl"), make_vec_env("Hopper-v5", n_envs=1, seed=5))
    loaded = POMP.load(tmp_path / "agent.zip", env=fresh, device="cpu")
    fresh.training = False
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], expected, atol=1e-5)
    fresh.training = True
    loaded.learn(30, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates


# ------------------------------------------------------------------------------------------------ RL Zoo
ZOO_TINY = [
    "learning_starts:100",
    "batch_size:32",
    "model_train_freq:100",
    "rollout_batch_size:300",
    "n_ensemble:3",
    "n_elites:2",
    "model_hidden_sizes:(32, 32)",
    "model_max_epochs:3",
    "buffer_size:1000",
    "policy_kwargs:dict(net_arch=[32, 32])",
    "planner_kwargs:dict(n_iterations=1, n_step_sizes=4)",
]


def _zoo(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``python -m <args>`` in ``cwd`` with one thread, stdout and stderr merged."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    env.pop("SB3_POMP_NO_ZOO_HOOK", None)
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def test_zoo_normalize_and_sac_style_update_rate_train_save_enjoy(tmp_path):
    """``normalize:True`` (obs and reward) and SAC's ``gradient_steps``/``train_freq`` over pomp.yml's N_p."""
    params = [*ZOO_TINY, "normalize:True", "gradient_steps:2", "train_freq:2"]
    train = ["rl_zoo3.train", "--algo", "pomp", "--env", "Pendulum-v1", "-n", "200", "-f", "logs", "--seed", "2"]
    proc = _zoo([*train, "--device", "cpu", "--eval-freq", "-1", "-params", *params], tmp_path)
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert "-params gradient_steps=2 replaces the configuration's n_policy_updates=5" in proc.stdout
    run_dir = tmp_path / "logs" / "pomp" / "Pendulum-v1_1"
    assert (run_dir / "Pendulum-v1" / "vecnormalize.pkl").is_file()
    config = (run_dir / "Pendulum-v1" / "config.yml").read_text()
    assert "gradient_steps" in config and "n_policy_updates" not in config
    model = POMP.load(run_dir / "Pendulum-v1.zip", device="cpu")
    assert (model.gradient_steps, model.n_policy_updates, model._n_updates) == (2, None, 50 * 2)
    assert model._vec_normalize_stats is not None and model._vec_normalize_stats["norm_reward"]

    enjoy = ["rl_zoo3.enjoy", "--algo", "pomp", "--env", "Pendulum-v1", "-f", "logs", "-n", "200", "--no-render"]
    proc = _zoo(enjoy, tmp_path)
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert "Loading running average" in proc.stdout  # the zoo's VecNormalize.load of vecnormalize.pkl
    assert "Mean reward: -" in proc.stdout, proc.stdout[-2000:]


def test_zoo_update_rate_keys_in_process(tmp_path):
    from argparse import Namespace

    from rl_zoo3.exp_manager import ExperimentManager

    import sb3_pomp.zoo

    sb3_pomp.zoo.register()

    def preprocessed(**custom: object) -> dict:
        manager = ExperimentManager(
            Namespace(env_kwargs=None), "pomp", "Pendulum-v1", str(tmp_path), hyperparams=custom
        )
        return manager._preprocess_hyperparams(manager.read_hyperparameters()[0])[0]

    assert preprocessed()["n_policy_updates"] == 5  # pomp.yml's Pendulum-v1 entry
    swapped = preprocessed(gradient_steps=4)
    assert swapped["gradient_steps"] == 4 and "n_policy_updates" not in swapped
    both = preprocessed(gradient_steps=4, n_policy_updates=3)
    with pytest.raises(ValueError, match="got both gradient_steps=4 and n_policy_updates=3"):
        POMP(
            "MlpPolicy", "Pendulum-v1", gradient_steps=both["gradient_steps"], n_policy_updates=both["n_policy_updates"]
        )
    for refused, match in (("optimize_memory_usage", "optimize_memory_usage"), ("use_sde", "gSDE")):
        kwargs = preprocessed(**{refused: True})
        with pytest.raises(ValueError, match=match):
            POMP("MlpPolicy", "Pendulum-v1", **{refused: kwargs[refused]})
