"""Numerical faults in training (docs/reliability.md): faulty env transitions, non-finite updates undone, NaN model
losses, failed refits."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from reliability import ENV, TINY, all_finite, assert_same, ensemble_state, random_transitions, small_trainer
from settings import agent_state

from sb3_pomp import POMP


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
def test_a_faulty_policy_update_is_undone(fitted_pendulum, fault):
    """Real faulty states, no patched code: a dynamics model whose output layer holds an inf (the MAAC actor loss
    turns NaN), or a critic whose output layer is so large that its TD loss overflows float32."""

    def policy_state() -> dict[str, th.Tensor]:
        return {k: v for k, v in agent_state(fitted_pendulum).items() if "dynamics" not in k}

    if fault == "blown_up_model":
        corrupted, value = fitted_pendulum.dynamics.output_layer.bias, math.inf
    else:
        corrupted, value = fitted_pendulum.critic.layers[-1].weight, 1e25
    good = corrupted.detach().clone()
    with th.no_grad():
        if fault == "blown_up_model":
            corrupted[..., 1] = value  # the mean of the first observation change, in every member
        else:
            corrupted.mul_(value)
    try:
        before, n_updates, skipped = policy_state(), fitted_pendulum._n_updates, fitted_pendulum.learner.n_skipped_calls
        with pytest.warns(RuntimeWarning, match=r"non-finite values \(NaN/inf\) in the critic/actor updates.*Likely"):
            fitted_pendulum.train(gradient_steps=1)
        assert_same(policy_state(), before)
        assert fitted_pendulum._n_updates == n_updates and fitted_pendulum.learner.n_skipped_calls == skipped + 1
    finally:
        with th.no_grad():
            corrupted.copy_(good)
    before = policy_state()
    fitted_pendulum.train(gradient_steps=1)
    after = policy_state()
    assert fitted_pendulum._n_updates == n_updates + TINY["n_policy_updates"]
    assert not th.equal(after["policy.actor.latent_pi.0.weight"], before["policy.actor.latent_pi.0.weight"])
    assert all(bool(th.isfinite(v).all()) for v in after.values())


def _set_lr(optimizer: th.optim.Optimizer, lr: float) -> float:
    old = optimizer.param_groups[0]["lr"]
    for group in optimizer.param_groups:
        group["lr"] = lr
    return old


def test_a_nan_model_loss_leaves_a_trainable_model():
    """A real fault, no patched code: a learning rate so large that the first step sends the weights to inf."""
    trainer = small_trainer()
    data = random_transitions(400, seed=0)
    assert trainer.fit(*data).improved
    before = ensemble_state(trainer)
    lr = _set_lr(trainer.optimizer, 1e35)
    info = trainer.fit(*(2.0 * t for t in data))  # new normalisers too
    assert not info.improved and "non-finite holdout loss in epoch 1" in info.message
    _set_lr(trainer.optimizer, lr)
    after = ensemble_state(trainer)
    assert_same(after, before)  # weights, normalisers, elites, Adam moments
    # The next fit trains normally (with NaN Adam moments every later fit would stop after one epoch).
    info = trainer.fit(*data)
    assert info.improved and info.message == "" and info.epochs == 5
    assert all(bool(th.isfinite(p).all()) for p in trainer.ensemble.parameters())


def test_a_failed_model_retrain_keeps_the_previous_model(fitted_pendulum):
    before = {k: v.clone() for k, v in fitted_pendulum.dynamics.state_dict().items()}
    fits, failed = fitted_pendulum.model_pipeline.n_fits, fitted_pendulum.model_pipeline.n_failed_fits
    lr = _set_lr(fitted_pendulum.model_pipeline.trainer.optimizer, 1e35)  # a real failing fit: the first step overflows
    try:
        with pytest.warns(RuntimeWarning, match="previous model is kept.*Likely causes: NaN/inf or unnormalised"):
            fitted_pendulum.train_dynamics()
    finally:
        _set_lr(fitted_pendulum.model_pipeline.trainer.optimizer, lr)
    assert fitted_pendulum.model_pipeline.n_fits == fits and fitted_pendulum.model_pipeline.n_failed_fits == failed + 1
    assert_same({k: v for k, v in fitted_pendulum.dynamics.state_dict().items()}, before)
    assert fitted_pendulum.train_dynamics().improved  # and the next refit works
