"""Bad input to ``predict`` (docs/reliability.md): wrong shapes and dtypes, NaN/inf observations, far
out-of-distribution observations, non-finite model or policy outputs."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch as th
from reliability import ENV, SMALL_D3P, TINY, in_bounds, real_obs

from sb3_pomp import POMP


def test_predict_rejects_bad_shapes_and_dtypes(fitted_pendulum):
    n = fitted_pendulum.observation_space.shape[0]
    for shape in [(n + 1,), (2, n + 1), (2, 1, n), ()]:
        with pytest.raises(ValueError, match="Unexpected observation shape"):
            fitted_pendulum.predict(np.zeros(shape, dtype=np.float32))
    for bad in [np.array(["a"] * n), np.zeros(n, dtype=complex), np.array([None] * n), [[1.0, "x", 2.0, 3.0]]]:
        with pytest.raises(ValueError, match="dtype"):
            fitted_pendulum.predict(bad)
    with pytest.raises(ValueError, match="dict"):
        fitted_pendulum.predict({"obs": np.zeros(n)})
    actions, _ = fitted_pendulum.predict(np.zeros(n, dtype=np.int64))  # integers are fine
    assert actions.shape == fitted_pendulum.action_space.shape


def test_nonfinite_observations_fall_back_to_the_policy(fitted_pendulum):
    obs = real_obs(fitted_pendulum, n=5, seed=1)
    bad = obs.copy()
    bad[1, 0], bad[3, 2], bad[4, :] = np.nan, np.inf, -np.inf
    count = fitted_pendulum.policy.n_nonfinite_obs
    with pytest.warns(RuntimeWarning, match="NaN/inf in observations"):
        actions, _ = fitted_pendulum.predict(bad, deterministic=True)
    assert in_bounds(fitted_pendulum, actions) and fitted_pendulum.policy.n_nonfinite_obs == count + 3
    clean, _ = fitted_pendulum.predict(obs[[0, 2]], deterministic=True)  # the planner still decides for finite rows
    np.testing.assert_allclose(actions[[0, 2]], clean, atol=1e-5)
    mean_obs = fitted_pendulum.dynamics.input_mean[: obs.shape[1]].numpy()
    sanitised = th.as_tensor(np.where(np.isfinite(bad), bad, mean_obs)[[1, 3, 4]])
    with th.no_grad():
        policy_actions = fitted_pendulum.policy.unscale_action(
            fitted_pendulum.actor(sanitised, deterministic=True).numpy()
        )
    np.testing.assert_allclose(actions[[1, 3, 4]], policy_actions, atol=1e-5)
    with pytest.warns(RuntimeWarning):
        assert in_bounds(fitted_pendulum, fitted_pendulum.predict(bad, deterministic=False)[0])

    fitted_pendulum.policy.nonfinite_obs = "raise"
    try:
        with pytest.raises(ValueError, match=r"NaN/inf values \(3 of 5 row\(s\), indices \[1, 3, 4\]"):
            fitted_pendulum.predict(bad)
        assert in_bounds(fitted_pendulum, fitted_pendulum.predict(obs)[0])
    finally:
        fitted_pendulum.policy.nonfinite_obs = "fallback"
    assert POMP("MlpPolicy", ENV, nonfinite_obs="raise", **TINY).policy.nonfinite_obs == "raise"
    with pytest.raises(ValueError, match="nonfinite_obs"):
        POMP("MlpPolicy", ENV, nonfinite_obs="ignore")


def test_far_out_of_distribution_observations_give_bounded_actions(fitted_pendulum):
    obs = real_obs(fitted_pendulum, n=4, seed=2).astype(np.float32)
    with np.errstate(over="ignore"):  # the last one overflows to inf in places, on purpose
        extreme = [obs * 1e3, obs * 1e6, np.full_like(obs, 3e38), np.full_like(obs, -3e38), obs * np.float32(1e38)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for x in extreme:
            for deterministic in (True, False):
                assert in_bounds(fitted_pendulum, fitted_pendulum.predict(x, deterministic=deterministic)[0])
            single, _ = fitted_pendulum.predict(x[0], deterministic=True)
            assert single.shape == fitted_pendulum.action_space.shape and in_bounds(fitted_pendulum, single)


def test_nonfinite_model_or_policy_outputs_never_reach_the_action(fitted_pendulum):
    obs = real_obs(fitted_pendulum, n=6, seed=3)
    fitted_pendulum.set_planner(None)
    policy_actions, _ = fitted_pendulum.predict(obs, deterministic=True)
    fitted_pendulum.set_planner(SMALL_D3P["planner"], **SMALL_D3P["planner_kwargs"])
    bias = fitted_pendulum.dynamics.output_layer.bias
    good = bias.detach().clone()
    try:
        with th.no_grad():
            bias[..., 1] = math.nan  # a broken model: every prediction is NaN in one observation dimension
        fallbacks = fitted_pendulum.policy.planner.n_fallback_total
        actions, _ = fitted_pendulum.predict(obs, deterministic=True)
    finally:
        with th.no_grad():
            bias.copy_(good)
    assert fitted_pendulum.policy.planner.n_fallback_total == fallbacks + len(obs)
    np.testing.assert_allclose(actions, policy_actions, atol=1e-6)  # every row fell back to the policy action

    weights = [p.detach().clone() for p in fitted_pendulum.actor.parameters()]
    try:
        with th.no_grad():
            next(iter(fitted_pendulum.actor.parameters())).fill_(math.nan)
        # With the planner: its fallback (the proposal is NaN) gives the middle of the action box.
        assert in_bounds(fitted_pendulum, fitted_pendulum.predict(obs, deterministic=True)[0])
        fitted_pendulum.set_planner(None)
        count = fitted_pendulum.policy.n_nonfinite_actions
        with pytest.warns(RuntimeWarning, match="non-finite actions"):
            actions, _ = fitted_pendulum.predict(obs, deterministic=False)
        middle = (fitted_pendulum.action_space.low + fitted_pendulum.action_space.high) / 2
        np.testing.assert_allclose(actions, np.broadcast_to(middle, actions.shape))
        assert fitted_pendulum.policy.n_nonfinite_actions == count + len(obs)
    finally:
        with th.no_grad():
            for p, w in zip(fitted_pendulum.actor.parameters(), weights):
                p.copy_(w)
        fitted_pendulum.set_planner(SMALL_D3P["planner"], **SMALL_D3P["planner_kwargs"])
