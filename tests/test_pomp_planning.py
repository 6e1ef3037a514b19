"""POMP with the planner wired into its decisions (policy._predict)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_pomp import POMP
from sb3_pomp.decision_rule import ENTROPY_BONUS_MODES, DecisionSettings
from sb3_pomp.pomp.decision import PlannedDecision
from sb3_pomp.pomp.policies import squashed_gaussian_log_prob

#: The module agent's planner (tests that change it restore it).
PLANNER_KWARGS = dict(n_iterations=5, n_step_sizes=16, max_improvement=20.0)


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    model = POMP(
        "MlpPolicy",
        "Hopper-v5",
        seed=3,
        learning_starts=200,
        batch_size=64,
        n_policy_updates=1,
        horizon=3,
        model_train_freq=100,
        n_ensemble=3,
        n_elites=2,
        model_hidden_sizes=(64, 64),
        model_max_epochs=20,
        rollout_batch_size=500,
        buffer_size=5000,
        policy_kwargs=dict(net_arch=[64, 64]),
        planner="d3p",
        planner_kwargs=PLANNER_KWARGS,
    )
    model.learn(300)
    return model


def _obs(model, n=8, seed=0):
    data = model._real_view().all().observations
    idx = th.randperm(data.shape[0], generator=th.Generator().manual_seed(seed))[:n]
    return data[idx].numpy()


def test_predict_plans_and_beats_policy_under_model(agent):
    obs = _obs(agent)
    assert isinstance(agent.policy.planner, PlannedDecision)
    planned, _ = agent.predict(obs, deterministic=True)
    planner = agent.policy.planner
    agent.set_planner(None)
    try:
        policy_only, _ = agent.predict(obs, deterministic=True)
    finally:
        agent.set_planner("d3p", DecisionSettings(), **PLANNER_KWARGS)
    assert not np.allclose(planned, policy_only, atol=1e-4)
    obs_t = th.as_tensor(obs)
    result = agent.policy.planner.plan(agent.policy, obs_t, deterministic=True)
    problem = agent.policy.planner.problem(agent.policy, deterministic=True)
    with th.no_grad(), agent.dynamics.frozen_elites():
        proposal = problem.proposal_plan(obs_t, result.actions.shape[1], graph="actions").stacked_actions()
        planned_score = problem.evaluate(obs_t, result.actions)
        proposal_score = problem.evaluate(obs_t, proposal)
    assert (planned_score >= proposal_score - 1e-5).all()
    assert (planned_score > proposal_score + 1e-6).float().mean() >= 0.5
    assert int(result.n_fallback) == 0
    # Planned actions, rescaled, equal what predict returned.
    np.testing.assert_allclose(agent.policy.unscale_action(result.first_action.numpy()), planned, atol=1e-5)
    assert planner is not None


def test_planning_survives_save_load(agent, tmp_path):
    obs = _obs(agent, seed=1)
    before, _ = agent.predict(obs, deterministic=True)
    agent.save(tmp_path / "agent.zip")
    loaded = POMP.load(tmp_path / "agent.zip")
    assert isinstance(loaded.policy.planner, PlannedDecision)
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(before, after, rtol=1e-5, atol=1e-5)


def test_stochastic_decisions_and_logging(agent):
    obs = _obs(agent, n=1, seed=2)[0]
    th.manual_seed(0)
    actions = np.stack([agent.predict(obs, deterministic=False)[0] for _ in range(10)])
    assert np.isfinite(actions).all()
    assert (np.abs(actions) <= agent.action_space.high + 1e-6).all()
    assert actions.std(axis=0).max() > 0
    keys = agent.logger.name_to_value
    assert "planner/improvement" in keys and "planner/n_fallback" in keys


def test_evaluation_decisions_are_logged_apart_from_data_collection(agent):
    # What an EvalCallback does inside learn(): deterministic episodes through predict. Their planner
    # statistics must not mix into planner/, which describes the decisions that collect the data.
    agent.logger.dump(step=agent.num_timesteps)  # start from an empty window
    env = Monitor(gym.make("Hopper-v5", max_episode_steps=5))
    evaluate_policy(agent, env, n_eval_episodes=1, deterministic=True)
    keys = dict(agent.logger.name_to_value)
    assert {"planner_eval/improvement", "planner_eval/objective", "planner_eval/step_size"} <= set(keys)
    assert not {"planner/improvement", "planner/objective", "planner/step_size"} & set(keys)
    assert np.isfinite(keys["planner_eval/improvement"]) and keys["planner_eval/improvement"] >= -1e-5
    agent.logger.dump(step=agent.num_timesteps)
    obs = _obs(agent, n=1, seed=4)[0]
    th.manual_seed(1)
    for _ in range(10):
        agent.predict(obs, deterministic=False)
    keys = dict(agent.logger.name_to_value)
    assert "planner/improvement" in keys and "planner_eval/improvement" not in keys


def test_every_planner_wires_in(agent):
    obs = _obs(agent, n=2, seed=3)
    for name, kwargs in [
        ("cem", dict(budget=400)),
        ("mppi", dict(budget=400)),
        ("gradient", {}),
        ("random_shooting", dict(budget=400)),
    ]:
        agent.set_planner(name, **kwargs)
        actions, _ = agent.predict(obs, deterministic=True)
        assert actions.shape == (2, 3) and np.isfinite(actions).all()
    agent.set_planner("d3p", **PLANNER_KWARGS)
    with pytest.raises(ValueError, match="unknown planner"):
        agent.set_planner("mcts")
    agent.set_planner("d3p", **PLANNER_KWARGS)


def test_squashed_log_prob_matches_sb3(agent):
    obs = th.as_tensor(_obs(agent, n=16, seed=4))
    with th.no_grad():
        actions, log_prob = agent.actor.action_log_prob(obs)
        ours = squashed_gaussian_log_prob(agent.actor, obs, actions)
    th.testing.assert_close(ours, log_prob, rtol=1e-3, atol=1e-3)
    edge = squashed_gaussian_log_prob(agent.actor, obs, th.ones_like(actions))
    assert th.isfinite(edge).all()


def test_entropy_bonus_modes_reach_the_objective(agent):
    """``entropy_bonus``: ``-alpha log pi`` in data collection only (the default), in both modes, or nowhere."""
    alpha = float(agent.learner.temperature.value())
    assert alpha > 0 and agent.policy.planner.rule.settings.entropy_bonus == "collection"
    obs = th.as_tensor(_obs(agent))
    expected = {"collection": (0.0, alpha), "always": (alpha, alpha), "never": (0.0, 0.0)}
    plans = {}
    try:
        for mode, (evaluation, collection) in expected.items():
            agent.set_planner("d3p", dict(entropy_bonus=mode), **PLANNER_KWARGS)
            decision = agent.policy.planner
            assert decision.problem(agent.policy, deterministic=True).entropy_coef == pytest.approx(evaluation)
            assert decision.problem(agent.policy, deterministic=False).entropy_coef == pytest.approx(collection)
            plans[mode] = decision.plan(agent.policy, obs, deterministic=True).actions
    finally:
        agent.set_planner("d3p", DecisionSettings(), **PLANNER_KWARGS)
    # The evaluation decision plans without the bonus by default, and the bonus moves the plans.
    th.testing.assert_close(plans["collection"], plans["never"])
    assert not th.allclose(plans["collection"], plans["always"], atol=1e-4)


def test_the_default_mode_learns_exactly_as_the_authors_objective(tmp_path):
    """``"collection"`` differs from ``"always"`` in the evaluation decision only: a run with planner evaluations
    in between (an ``EvalCallback``, as the learning study evaluates) learns the same parameters bit for bit."""
    from stable_baselines3.common.callbacks import EvalCallback

    actors, evaluations = {}, {}
    for mode in ("always", "collection"):
        model = POMP(
            "MlpPolicy",
            "Hopper-v5",
            seed=0,
            planner="d3p",
            planner_kwargs=dict(n_iterations=2, n_step_sizes=4),
            decision=dict(entropy_bonus=mode),
            **TINY_POMP_KWARGS,
        )
        eval_env = Monitor(gym.make("Hopper-v5", max_episode_steps=30))
        callback = EvalCallback(
            eval_env, eval_freq=110, n_eval_episodes=1, deterministic=True, log_path=str(tmp_path / mode), verbose=0
        )
        model.learn(230, callback=callback)
        actors[mode] = th.nn.utils.parameters_to_vector(model.actor.parameters()).detach()
        evaluations[mode] = callback.evaluations_results
    assert len(evaluations["always"]) == 2
    th.testing.assert_close(actors["always"], actors["collection"], rtol=0, atol=0)
    assert evaluations["always"] != evaluations["collection"]  # the evaluation decisions did plan differently


def test_entropy_bonus_settings_take_modes_and_the_old_bools():
    assert DecisionSettings().entropy_bonus == "collection"
    assert DecisionSettings(entropy_bonus=True).entropy_bonus == "always"
    assert DecisionSettings(entropy_bonus=False).entropy_bonus == "never"
    carries = {
        (mode, deterministic): DecisionSettings(entropy_bonus=mode).entropy_in(deterministic)
        for mode in ENTROPY_BONUS_MODES
        for deterministic in (True, False)
    }
    assert carries == {
        ("always", True): True,
        ("always", False): True,
        ("collection", True): False,
        ("collection", False): True,
        ("never", True): False,
        ("never", False): False,
    }
    with pytest.raises(ValueError, match="entropy_bonus must be one of .*'collection'"):
        DecisionSettings(entropy_bonus="eval")


def test_the_entropy_bonus_mode_is_saved_with_the_model(agent, tmp_path, caplog):
    try:
        for mode in ("always", None):
            agent.set_planner("d3p", DecisionSettings(**({"entropy_bonus": mode} if mode else {})), **PLANNER_KWARGS)
            agent.save(tmp_path / "agent.zip")
            with caplog.at_level("INFO", logger="sb3_pomp.pomp"):
                loaded = POMP.load(tmp_path / "agent.zip", device="cpu")
            assert loaded.policy.planner.rule.settings.entropy_bonus == (mode or "collection")
            assert loaded.decision.entropy_bonus == (mode or "collection") and loaded.planner_kwargs == PLANNER_KWARGS
    finally:
        agent.set_planner("d3p", DecisionSettings(), **PLANNER_KWARGS)
    assert "entropy bonus in both modes" not in caplog.text  # that line is for models saved before the modes


def test_decision_settings_are_one_argument_of_pomp_and_set_planner_and_stay_out_of_planner_kwargs(agent, tmp_path):
    """``decision=``: a DecisionSettings as it is, a dict changing the current settings' named fields; the planner's
    keyword arguments refuse the rule's settings, saying where they go."""
    try:
        agent.set_planner("d3p", DecisionSettings(conservative_coef=0.3), **PLANNER_KWARGS)
        agent.set_planner("d3p", dict(terminal_action="policy"), **PLANNER_KWARGS)  # changes one field
        assert agent.decision == DecisionSettings(conservative_coef=0.3, terminal_action="policy")
        assert agent.policy.planner.rule.settings is agent.decision
        agent.set_planner("d3p", **PLANNER_KWARGS)  # None: kept
        assert agent.decision.conservative_coef == 0.3 and agent.planner_kwargs == PLANNER_KWARGS
        agent.save(tmp_path / "agent.zip")
        assert POMP.load(tmp_path / "agent.zip", device="cpu").decision == agent.decision
        with pytest.raises(ValueError, match=r"belong to the decision rule.*decision=dict\(conservative_coef=0.2\)"):
            agent.set_planner("d3p", conservative_coef=0.2, **PLANNER_KWARGS)
        with pytest.raises(ValueError, match="unknown setting.*'conservative'"):
            agent.set_planner("d3p", dict(conservative=0.2), **PLANNER_KWARGS)
        with pytest.raises(TypeError, match="decision must be"):
            agent.set_planner("d3p", 0.2, **PLANNER_KWARGS)
    finally:
        agent.set_planner("d3p", DecisionSettings(), **PLANNER_KWARGS)
    with pytest.raises(ValueError, match="belong to the decision rule"):
        POMP("MlpPolicy", "Pendulum-v1", planner_kwargs=dict(entropy_bonus="never"), **TINY_POMP_KWARGS)
    made = POMP("MlpPolicy", "Pendulum-v1", decision=dict(entropy_bonus="never"), **TINY_POMP_KWARGS)
    assert made.decision == DecisionSettings(entropy_bonus="never") and made.planner_kwargs == {}


def test_uncertainty_penalty_in_pomps_own_decision_rule(agent):
    """decision's uncertainty_coef reaches POMP's decision rule: the same plans score lower by the penalty."""
    obs = th.as_tensor(_obs(agent))
    try:
        scores = {}
        for beta in (0.0, 5.0):
            agent.set_planner("d3p", dict(uncertainty_coef=beta), **PLANNER_KWARGS)
            assert agent.policy.planner.rule.settings.uncertainty_coef == beta
            result = agent.policy.planner.plan(agent.policy, obs, deterministic=True)
            scores[beta] = result.initial_objective  # the policy's mean plan, the same in both
        assert agent.predict(obs.numpy(), deterministic=True)[0].shape == (8, 3)
    finally:
        agent.set_planner("d3p", DecisionSettings(), **PLANNER_KWARGS)
    assert bool((scores[5.0] < scores[0.0]).all())
