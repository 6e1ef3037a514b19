"""Learned termination (issue 33): a classifier of the real buffer's terminations, used where no rule is written."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS, random_env_transitions

from sb3_pomp import POMP
from sb3_pomp.learned_termination import LearnedTermination, TerminationTrainer
from sb3_pomp.planned import agent_transitions
from sb3_pomp.termination import HopperTermination, never_terminates
from sb3_pomp.termination_lookup import termination_fn_for_env

DATA = Path(__file__).parent / "data"


def random_transitions(env_id: str, n: int, seed: int) -> tuple[th.Tensor, ...]:
    """``n`` real transitions of a uniformly random policy: obs, actions, next obs and the env's ``terminated``."""
    batch = random_env_transitions(env_id, n, seed)
    return batch.observations, batch.actions, batch.next_observations, batch.dones.bool()


@pytest.fixture(scope="module")
def hopper_fit():
    """A classifier fitted on 12k random Hopper transitions, and 6k others it never saw."""
    th.manual_seed(0)
    train = random_transitions("Hopper-v5", 12_000, seed=0)
    test = random_transitions("Hopper-v5", 6_000, seed=1)
    model = LearnedTermination(11, 3)
    info = TerminationTrainer(model, n_steps=2000).fit(train[2], train[3], generator=th.Generator().manual_seed(0))
    return model, info, test


def test_it_learns_hoppers_rule_on_transitions_it_never_saw(hopper_fit):
    model, info, (obs, actions, next_obs, terminated) = hopper_fit
    rule = termination_fn_for_env(gym.make("Hopper-v5"))
    assert th.equal(rule(obs, actions, next_obs), terminated)  # the env's flags are the rule's
    decided = model(obs, actions, next_obs)
    assert decided.dtype == th.bool and decided.shape == terminated.shape
    recall = float((decided & terminated).sum() / terminated.sum())
    agreement = float((decided == terminated).float().mean())
    assert int(terminated.sum()) > 100 and recall >= 0.95 and agreement >= 0.97, (recall, agreement)
    assert info.trained and info.n_terminations == int(model.n_terminations) > 100
    assert info.holdout_recall >= 0.9 and info.holdout_agreement >= 0.97
    # The calibrated probability: near the true frequency, and a Brier score far below always-"no" (its base rate).
    p = model.probability(obs, actions, next_obs)
    base_rate = float(terminated.float().mean())
    assert float(((p - terminated.float()) ** 2).mean()) < 0.25 * base_rate
    assert abs(float(p.mean()) - base_rate) < 0.5 * base_rate


def test_it_takes_any_batch_shape_and_nonfinite_states_terminate(hopper_fit):
    model, _, (obs, actions, next_obs, _) = hopper_fit
    grid = next_obs[:24].reshape(2, 3, 4, 11)
    assert th.equal(
        model(grid, grid[..., :3], grid), model(next_obs[:24], actions[:24], next_obs[:24]).reshape(2, 3, 4)
    )
    broken = next_obs[:3].clone()
    broken[1, 4] = float("nan")
    assert model(broken, actions[:3], broken)[1]


def test_too_few_terminations_predict_none_and_say_so():
    obs, _, next_obs, terminated = random_transitions("Hopper-v5", 300, seed=0)
    keep = th.nonzero(terminated).flatten()[:4]
    rows = th.cat([th.nonzero(~terminated).flatten(), keep])
    model = LearnedTermination(11, 3)
    info = TerminationTrainer(model).fit(next_obs[rows], terminated[rows])
    assert not info.trained and info.n_terminations == 4
    assert "4 terminations in" in info.message and "fewer than the 10 needed" in info.message
    assert not model(obs, obs[:, :3], next_obs).any() and not model.probability(obs, obs[:, :3], next_obs).any()


def test_pomp_learns_the_rule_where_none_is_written(caplog):
    """MountainCarContinuous has no rule: POMP learns one without an argument, and says so."""
    with caplog.at_level(logging.WARNING, logger="sb3_pomp.pomp.pomp"):
        model = POMP("MlpPolicy", "MountainCarContinuous-v0", seed=0, planner=None, **TINY_POMP_KWARGS)
    assert "no termination rule is known for env 'MountainCarContinuous-v0'" in caplog.text
    assert (
        isinstance(model.termination_fn, LearnedTermination) and model.termination_fn is model.policy.termination_model
    )
    model.learn(260)  # random actions never reach the goal: no termination seen, it predicts none (no warning)
    info = model.model_pipeline.last_termination_fit_info
    assert info is not None and info.n_terminations == 0 and not info.trained
    obs = model._real_view().all().observations
    assert not model.termination_fn(obs, obs[:, :1], obs).any()


def test_pomp_trains_and_uses_a_learned_rule_on_hopper_and_warns_while_terminations_are_few(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, termination_fn="learned", **TINY_POMP_KWARGS)
        model.learn(400)  # refits at 101 (too few terminations yet) ... 351
    few = [w for w in caught if "fewer than the 10 needed to learn the termination rule" in str(w.message)]
    assert len(few) == 1 and issubclass(few[0].category, RuntimeWarning)  # once, the log has every refit
    learned = model.policy.termination_model
    assert bool(learned.active) and model.model_pipeline.last_termination_fit_info.trained
    # Model rollouts stop where the learned rule says (the same function the MAAC loss and the planner get).
    data = model._real_view().all()
    decided = model.termination_fn(data.observations, data.actions, data.next_observations)
    assert decided.dtype == th.bool and decided.shape == data.dones.shape
    assert float((decided == (data.dones > 0.5)).float().mean()) > 0.95

    model.save(tmp_path / "agent.zip")
    loaded = POMP.load(tmp_path / "agent.zip", env=gym.make("Hopper-v5"))
    assert loaded._learned_termination and loaded.termination_fn is loaded.policy.termination_model
    for name, value in learned.state_dict().items():
        assert th.equal(loaded.policy.termination_model.state_dict()[name], value), name
    optimizer = loaded.model_pipeline.termination_trainer.optimizer.state_dict()
    assert optimizer["state"] and th.equal(
        optimizer["state"][0]["exp_avg"],
        model.model_pipeline.termination_trainer.optimizer.state_dict()["state"][0]["exp_avg"],
    )
    assert th.equal(loaded.termination_fn(data.observations, data.actions, data.next_observations), decided)
    loaded.set_planner("d3p", n_iterations=2, n_step_sizes=4)  # the planner plans with it
    assert loaded.policy.planner.rule.termination_fn is loaded.termination_fn
    loaded.predict(data.observations[:2].numpy(), deterministic=True)


def test_truncations_are_not_terminations():
    """Pendulum only truncates (every 200 steps): a learned rule sees no termination there."""
    model = POMP("MlpPolicy", "Pendulum-v1", seed=0, planner=None, termination_fn="learned", **TINY_POMP_KWARGS)
    model.learn(450)
    assert model._episode_num >= 2 and model.replay_buffer.timeouts[:450].sum() >= 2
    assert model.model_pipeline.last_termination_fit_info.n_terminations == 0


def test_a_written_rule_stays_the_default_and_old_zips_load_with_theirs():
    model = POMP("MlpPolicy", "Hopper-v5", planner=None, **TINY_POMP_KWARGS)
    assert isinstance(model.termination_fn, HopperTermination) and model.policy.termination_model is None
    old = POMP.load(DATA / "pomp_before_issue15.zip")  # Pendulum-v1, saved with its rule, before issue 33
    assert not old._learned_termination and old.policy.termination_model is None
    assert old.termination_fn is never_terminates


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda obs, act, next_obs: next_obs[:, 0] > 0.45, None),
        (lambda obs, act, next_obs: (next_obs[:, 0] > 0.45).float(), r"got torch.float32 \(3,\)"),
        (lambda obs, act, next_obs: next_obs[:, :1] > 0.45, r"got torch.bool \(3, 1\)"),
        (lambda obs, act, next_obs: np.zeros(3, dtype=bool), "got a ndarray"),
        (lambda obs, next_obs: next_obs[:, 0] > 0, "failed on a batch of 3 zero transitions"),
        ("rule", "must be a function, 'learned' or None"),
    ],
)
def test_a_termination_fn_of_the_wrong_kind_is_refused_at_construction(fn, match):
    if match is None:
        model = POMP("MlpPolicy", "MountainCarContinuous-v0", termination_fn=fn, **TINY_POMP_KWARGS)
        assert model.termination_fn is fn and not model._learned_termination
        return
    with pytest.raises(ValueError, match=match):
        POMP("MlpPolicy", "MountainCarContinuous-v0", termination_fn=fn, **TINY_POMP_KWARGS)


def test_planned_agent_learns_saves_and_loads_the_rule(tmp_path):
    from stable_baselines3 import SAC

    from sb3_pomp import PlannedAgent

    sac = SAC("MlpPolicy", "Hopper-v5", seed=0, learning_starts=3000, policy_kwargs=dict(net_arch=[32, 32]))
    sac.learn(3000)  # random actions (no update yet): the hopper falls every ~20 steps
    model_kwargs = dict(n_members=3, n_elites=2, hidden_sizes=(32, 32), max_epochs=2)
    planned = PlannedAgent(
        sac, termination_fn="learned", model_kwargs=model_kwargs, min_transitions=200, progress_bar=False, seed=0
    )
    assert planned.termination_fn is planned.termination_model and planned.termination_fit_info.trained
    assert planned.rule.termination_fn is planned.termination_model
    data = agent_transitions(sac, None, None, planned.device, needs_terminations=True)  # its own replay buffer
    decided = planned.termination_fn(data.observations, data.actions, data.next_observations)
    assert float((decided == (data.dones > 0.5)).float().mean()) > 0.95
    planned.save(tmp_path / "planned.zip")
    loaded = PlannedAgent.load(tmp_path / "planned.zip")
    assert isinstance(loaded.termination_fn, LearnedTermination) and loaded.termination_fn is loaded.termination_model
    for name, value in planned.termination_model.state_dict().items():
        assert th.equal(loaded.termination_model.state_dict()[name], value), name
    obs = data.observations[:3].numpy()
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], planned.predict(obs, deterministic=True)[0])
