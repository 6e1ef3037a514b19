"""The POMP agent: SB3 behaviour, the MAAC loss, save/load, seeding, errors."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize
from stable_baselines3.sac.policies import Actor

from sb3_pomp import POMP
from sb3_pomp.pomp.losses import maac_actor_loss
from sb3_pomp.pomp.model_pipeline import rollout_length_at
from sb3_pomp.pomp.policies import SquashedGaussianActor
from sb3_pomp.pomp.temperature import temperature_gradient
from sb3_pomp.pomp.update import OptimizerStepper, soft_update


class KeyRecorder(KVWriter):
    """A logger output that remembers every key written in any dump (``name_to_value`` only holds the keys
    recorded since the last dump, which depends on where the episodes ended)."""

    def __init__(self) -> None:
        self.keys: set[str] = set()

    def write(self, key_values, key_excluded, step=0) -> None:
        self.keys.update(key_values)


@pytest.fixture(scope="module")
def trained_hopper_run(tiny_pomp_config) -> tuple[POMP, set[str]]:
    """A tiny agent trained 220 steps on Hopper-v5, and every logger key it wrote."""
    kwargs = tiny_pomp_config()
    model = POMP("MlpPolicy", "Hopper-v5", seed=1, **kwargs)
    recorder = KeyRecorder()
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    model.learn(220)
    model.logger.dump(model.num_timesteps)  # what was recorded after the last episode's dump
    return model, recorder.keys


@pytest.fixture(scope="module")
def trained_hopper(trained_hopper_run) -> POMP:
    return trained_hopper_run[0]


def test_learn_fits_model_fills_buffer_and_logs(trained_hopper_run):
    model, logged_keys = trained_hopper_run
    assert model.dynamics.is_fitted
    assert model.model_pipeline.n_fits >= 2  # at 101 and at >=151, >=201
    assert model.model_buffer.size() > 0
    assert model._n_updates == (220 - 100) * 2
    for key in ("train/actor_loss", "train/critic_loss", "train/ent_coef", "model/holdout_mse", "model/buffer_size"):
        assert key in logged_keys
    for p in model.policy.parameters():
        assert th.isfinite(p).all()
    assert "Hopper" in repr(model.termination_fn)


def test_maac_gradient_reaches_actor_not_model_and_termination_stops(trained_hopper):
    model = trained_hopper
    obs = model._real_view().sample(16).observations
    model.policy.zero_grad(set_to_none=True)
    loss, _ = maac_actor_loss(
        obs, model.actor, model.critic, model.dynamics, model.termination_fn, 3, 0.99, th.tensor(0.1)
    )
    loss.backward(inputs=list(model.actor.parameters()))
    assert all(p.grad is not None and th.isfinite(p.grad).all() for p in model.actor.parameters())
    assert any(p.grad.abs().sum() > 0 for p in model.actor.parameters())
    assert all(p.grad is None for p in model.dynamics.parameters())
    assert all(p.grad is None for p in model.critic.parameters())

    # Same loss through the plain path (no `inputs=`) under frozen elites: still no model gradient.
    with model.dynamics.frozen_elites():
        loss, _ = maac_actor_loss(
            obs, model.actor, model.critic, model.dynamics, model.termination_fn, 3, 0.99, th.tensor(0.1)
        )
        loss.backward()
    assert all(p.grad is None for p in model.dynamics.parameters())

    # A termination function that always fires: only the first reward counts (H=3 -> critic never reached).
    def always(o, a, n):
        return th.ones(o.shape[0], dtype=th.bool)

    def never(o, a, n):
        return th.zeros(o.shape[0], dtype=th.bool)

    th.manual_seed(0)
    done_loss, _ = maac_actor_loss(obs, model.actor, model.critic, model.dynamics, always, 3, 0.99, th.tensor(0.0))
    th.manual_seed(0)
    one_step, _ = maac_actor_loss(obs, model.actor, model.critic, model.dynamics, never, 2, 0.99, th.tensor(0.0))
    th.manual_seed(0)
    # With H=2 the loss is -(r_0 + gamma Q(x_1, a_1)); subtract the critic part to get -r_0.
    a0, _ = model.actor.action_log_prob(obs)
    next_obs, r0 = model.dynamics.step_random_elite(obs, a0, sample=True)
    th.testing.assert_close(done_loss, -r0.mean(), rtol=1e-5, atol=1e-5)
    assert not th.isclose(done_loss, one_step)


def test_maac_loss_at_horizon_one_is_sacs_actor_loss_on_real_states(trained_hopper):
    """H = 1 (the A/B arm maac-mbpo-nll-h1): -min Q(x, a) + alpha log pi(a | x) with a ~ pi(x), no model step."""
    model = trained_hopper
    obs = model._real_view().sample(32).observations
    alpha = th.tensor(0.2)
    th.manual_seed(1)
    loss, log_prob = maac_actor_loss(obs, model.actor, model.critic, model.dynamics, None, 1, 0.99, alpha)
    th.manual_seed(1)
    actions, expected_log_prob = model.actor.action_log_prob(obs)
    q = th.min(th.stack(model.critic(obs, actions)), dim=0).values.reshape(-1)
    th.testing.assert_close(loss, (alpha * expected_log_prob.reshape(-1) - q).mean(), rtol=1e-6, atol=1e-6)
    th.testing.assert_close(log_prob, expected_log_prob)


def test_lean_actor_matches_sb3_actor_values_and_gradients(trained_hopper):
    """POMP's actor writes SB3's squashed-Gaussian sample and log-density out directly: same numbers."""
    actor = trained_hopper.actor
    assert isinstance(actor, SquashedGaussianActor)
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(64, actor.observation_space.shape[0])), dtype=th.float32)
    params = list(actor.parameters())
    results = []
    for impl in (actor.action_log_prob, lambda o: Actor.action_log_prob(actor, o)):
        th.manual_seed(3)
        actions, log_prob = impl(obs)
        grads = th.autograd.grad((log_prob * th.arange(64.0)).sum() + actions.square().sum(), params)
        results.append((actions, log_prob, grads))
    (a1, l1, g1), (a2, l2, g2) = results
    th.testing.assert_close(a1, a2)
    th.testing.assert_close(l1, l2, rtol=1e-5, atol=1e-4)
    for u, v in zip(g1, g2):
        th.testing.assert_close(u, v, rtol=1e-4, atol=1e-4)


def test_temperature_step_matches_autograd_of_sac_loss(tiny_pomp_kwargs):
    """The temperature gradient written in closed form equals autograd's on SAC's loss, and so do the steps."""
    model = POMP("MlpPolicy", "Hopper-v5", seed=0, **tiny_pomp_kwargs)
    log_prob = th.as_tensor(np.random.default_rng(1).normal(-2.0, 1.0, size=64), dtype=th.float32)
    reference = model.log_ent_coef.detach().clone().requires_grad_(True)
    reference_opt = th.optim.Adam([reference], lr=model.lr_schedule(1))
    for _ in range(3):
        ref_loss = -(reference * (log_prob + model.target_entropy)).mean()
        reference_opt.zero_grad()
        ref_loss.backward()
        ref_grad = reference.grad.clone()
        reference_opt.step()
        grad, loss = temperature_gradient(log_prob, model.log_ent_coef, model.target_entropy)
        OptimizerStepper(model.ent_coef_optimizer)([grad])
        th.testing.assert_close(model.log_ent_coef.grad, ref_grad)
        th.testing.assert_close(loss, ref_loss.detach())
        th.testing.assert_close(model.log_ent_coef.detach(), reference.detach())
        log_prob = log_prob + 0.5  # the temperature moves in both directions
    assert not th.equal(model.log_ent_coef.detach(), th.zeros(1))


def test_soft_update_matches_sb3_polyak(trained_hopper):
    source = [p.detach().clone() for p in trained_hopper.critic.parameters()]
    target = [p.detach().clone() + 0.1 for p in trained_hopper.critic.parameters()]
    expected = [t.clone() for t in target]
    polyak_update(source, expected, 0.005)
    soft_update(target, source, 0.005)
    for t, e in zip(target, expected):
        th.testing.assert_close(t, e, rtol=0, atol=1e-6)
    assert not th.equal(target[0], source[0] + 0.1)


def test_save_load_round_trip(trained_hopper, tmp_path):
    model = trained_hopper
    obs = np.stack([model.observation_space.sample() for _ in range(5)]).astype(np.float32)
    before, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "pomp_hopper.zip"
    model.save(path)
    loaded = POMP.load(path)
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(before, after, rtol=1e-6, atol=1e-6)
    for (k, v), (k2, v2) in zip(model.dynamics.state_dict().items(), loaded.dynamics.state_dict().items()):
        assert k == k2
        th.testing.assert_close(v, v2)
    assert loaded.dynamics.is_fitted
    assert loaded.dynamics.elites.tolist() == model.dynamics.elites.tolist()
    assert loaded.model_pipeline.last_fit_timestep == model.model_pipeline.last_fit_timestep
    assert loaded.model_buffer.size() == 0  # not saved, regenerated at the next training step
    opt_a = model.model_pipeline.trainer.optimizer.state_dict()["state"]
    opt_b = loaded.model_pipeline.trainer.optimizer.state_dict()["state"]
    th.testing.assert_close(opt_a[0]["exp_avg"], opt_b[0]["exp_avg"])
    th.testing.assert_close(model.log_ent_coef, loaded.log_ent_coef)
    # The loaded agent keeps training: the model buffer is regenerated from the restored model.
    loaded.set_env(make_vec_env("Hopper-v5", n_envs=1, seed=3))
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.model_buffer.size() > 0


def test_replay_buffer_save_load(trained_hopper, tmp_path):
    model = trained_hopper
    path = tmp_path / "rb.pkl"
    model.save_replay_buffer(path)
    fresh = POMP("MlpPolicy", "Hopper-v5", buffer_size=5000, learning_starts=100)
    fresh.load_replay_buffer(path)
    assert fresh.replay_buffer.size() == model.replay_buffer.size()
    np.testing.assert_array_equal(fresh.replay_buffer.observations, model.replay_buffer.observations)


def test_seed_reproducible(tiny_pomp_kwargs):
    def run():
        model = POMP("MlpPolicy", "InvertedPendulum-v5", seed=7, **tiny_pomp_kwargs)
        model.learn(160)
        return th.cat([p.detach().flatten() for p in model.policy.parameters()])

    th.testing.assert_close(run(), run(), rtol=0, atol=0)


def test_model_fit_steps_gives_flat_refits_after_the_first_fit(tiny_pomp_kwargs, tmp_path):
    """``model_fit_steps``: the first fit of a run uses MBPO's epochs, every later refit the fixed step budget."""
    kwargs = {**tiny_pomp_kwargs, "model_max_epochs": None}
    model = POMP("MlpPolicy", "InvertedPendulum-v5", seed=3, model_fit_steps=30, **kwargs)
    assert model.model_pipeline.trainer.steps_per_fit == 30
    model.learn(101)  # the first fit, at step 101
    first = model.model_pipeline.last_fit_info
    model.learn(100, reset_num_timesteps=False)  # refits at 151 and 201
    assert model.model_pipeline.n_fits == 3 and first.gradient_steps != 30
    assert model.model_pipeline.last_fit_info.gradient_steps == 30 and model.model_pipeline.last_fit_info.improved
    model.save(tmp_path / "flat")
    assert POMP.load(tmp_path / "flat").model_pipeline.trainer.steps_per_fit == 30


def test_n_envs_2(tiny_pomp_kwargs):
    env = make_vec_env("InvertedPendulum-v5", n_envs=2, seed=0)
    model = POMP("MlpPolicy", env, seed=0, **tiny_pomp_kwargs)
    model.learn(200)
    assert model.num_timesteps == 200
    # N_p updates per environment step, whatever the number of envs.
    assert model._n_updates == (200 - 100) * tiny_pomp_kwargs["n_policy_updates"]
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2, 1)


def test_progress_bar_and_callback_stop(tiny_pomp_kwargs, capsys):
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 130

    model = POMP("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny_pomp_kwargs)
    model.learn(1000, callback=StopAt(), progress_bar=True)
    assert model.num_timesteps == 130


def test_tensorboard_logging(tiny_pomp_kwargs, tmp_path):
    model = POMP("MlpPolicy", "InvertedPendulum-v5", seed=0, tensorboard_log=str(tmp_path), **tiny_pomp_kwargs)
    model.learn(120, log_interval=1)
    runs = list(tmp_path.glob("POMP_*"))
    assert len(runs) == 1 and any(runs[0].iterdir())


def test_unsupported_spaces():
    with pytest.raises(AssertionError, match="Box"):
        POMP("MlpPolicy", "CartPole-v1")

    class DictObs(gym.Env):
        observation_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,))})
        action_space = spaces.Box(-1, 1, (1,))

        def reset(self, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}

    with pytest.raises(ValueError, match="flat 1-D Box"):
        POMP("MlpPolicy", DictObs())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_policy_updates=0), "n_policy_updates"),
        (dict(real_ratio=1.5), "real_ratio"),
        (dict(n_ensemble=3, n_elites=5), "n_elites"),
        (dict(rollout_length=(10, 5, 1, 3)), "rollout_length"),
        (dict(horizon=0), "horizon"),
        (dict(ent_coef="auto_0"), "ent_coef"),
        (dict(compile_updates="yes"), "compile_updates must be False, True, 'losses' or 'update'"),
        (dict(model_kwargs=dict(max_epochs=2)), r"model_kwargs sets \[.max_epochs.\].*model_max_epochs="),
        (dict(model_fit_steps=0), r"steps_per_fit must be >= 1 or None"),
        (dict(model_kwargs=dict(max_epoch=2)), r"Unknown model argument\(s\) \['max_epoch'\]\. Valid keys: n_members"),
    ],
)
def test_bad_hyperparameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        POMP("MlpPolicy", "InvertedPendulum-v5", **kwargs)


def test_unknown_env_learns_its_rule_and_custom_termination_fn(tiny_pomp_kwargs):
    model = POMP("MlpPolicy", "MountainCarContinuous-v0", **tiny_pomp_kwargs)  # no rule: learned (issue 33)
    assert model._learned_termination and model.termination_fn is model.policy.termination_model

    def custom(obs, act, next_obs):
        return next_obs[:, 0] > 0.45

    model = POMP("MlpPolicy", "MountainCarContinuous-v0", termination_fn=custom, **tiny_pomp_kwargs)
    assert model.termination_fn is custom


def test_observation_changing_wrappers_rejected(tiny_pomp_kwargs):
    # VecNormalize is supported (tests/test_sac_dropin.py); wrappers whose observations cannot be mapped back to
    # the env's own are refused with a clear message.
    env = VecFrameStack(make_vec_env("Pendulum-v1", n_envs=1), n_stack=2)
    with pytest.raises(ValueError, match="change the observation space"):
        POMP("MlpPolicy", env, **tiny_pomp_kwargs)
    # With a user termination function, a VecNormalize inside the frame stack cannot map the stacked
    # observations back.
    env = VecFrameStack(VecNormalize(make_vec_env("Pendulum-v1", n_envs=1)), n_stack=2)
    model = POMP("MlpPolicy", env, termination_fn=lambda o, a, n: o[:, 0] > 10, **tiny_pomp_kwargs)
    with pytest.raises(ValueError, match="VecNormalize must be the last wrapper"):
        model.learn(10)


def test_rollout_length_schedule():
    assert rollout_length_at(3, 10**6) == 3
    sched = (20_000, 150_000, 1, 15)
    assert rollout_length_at(sched, 0) == 1
    assert rollout_length_at(sched, 20_000) == 1
    assert rollout_length_at(sched, 85_000) == 8
    assert rollout_length_at(sched, 10**6) == 15
