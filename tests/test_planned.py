"""PlannedAgent: D3P (and the other planners) on top of trained SB3 / sb3-contrib agents, on real MuJoCo envs."""

import logging
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import DQN, PPO, SAC, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_pomp import POMP, PlannedAgent
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.plan import compare_returns, main, zoo_run_folder
from sb3_pomp.planned import PLANNED_D3P_DEFAULTS
from sb3_pomp.planning import D3P_PAPER_SETTINGS
from sb3_pomp.termination import never_terminates

ENV = "Hopper-v5"
DATA = Path(__file__).parent / "data"
MODEL = dict(n_members=3, n_elites=2, hidden_sizes=(32, 32), max_epochs=5)
FIT = dict(model_kwargs=MODEL, min_transitions=200, progress_bar=False, seed=0)


def small(**policy_kwargs):
    """Small agent settings (a fresh dict each time: SB3 writes into ``policy_kwargs``)."""
    return dict(
        learning_starts=100, batch_size=32, buffer_size=2000, policy_kwargs=policy_kwargs or dict(net_arch=[32, 32])
    )


AGENTS = {
    "sac": lambda env: SAC("MlpPolicy", env, seed=0, **small()),
    "td3": lambda env: TD3("MlpPolicy", env, seed=0, **small()),
    "tqc": lambda env: TQC("MlpPolicy", env, seed=0, top_quantiles_to_drop_per_net=2, **small()),
    "crossq": lambda env: CrossQ("MlpPolicy", env, seed=0, **small(net_arch=dict(pi=[32, 32], qf=[64, 64]))),
}


@pytest.fixture(scope="module", params=sorted(AGENTS))
def trained(request):
    """A briefly trained agent of each class with 400 transitions in its replay buffer."""
    th.manual_seed(0)
    agent = AGENTS[request.param](make_vec_env(ENV, n_envs=1, seed=0))
    agent.learn(400)
    return request.param, agent


@pytest.fixture(scope="module")
def sac_agent():
    agent = AGENTS["sac"](make_vec_env(ENV, n_envs=1, seed=1))
    agent.learn(400)
    return agent


def _states(agent, n=16):
    return th.as_tensor(agent.replay_buffer.observations[:n, 0], dtype=th.float32)


def test_every_agent_class_plans_and_evaluates(trained):
    name, agent = trained
    planned = PlannedAgent(agent, **FIT)
    assert planned.dynamics.is_fitted and planned.fit_info.epochs >= 1
    # SB3's evaluation loop takes the wrapper unchanged (few steps: the agents are barely trained).
    env = make_vec_env(ENV, n_envs=1, seed=3)
    mean, _ = evaluate_policy(planned, env, n_eval_episodes=1, deterministic=True)
    assert np.isfinite(mean)
    # The planned first action differs from the policy's and scores higher under the model.
    obs = _states(agent)
    result = planned.plan(obs, deterministic=True)
    with th.no_grad():
        policy_action = agent.policy.actor(obs, deterministic=True) if name != "td3" else agent.policy.actor(obs)
    assert not th.allclose(result.first_action, policy_action, atol=1e-4)
    assert bool((result.objective >= result.initial_objective - 1e-5).all())
    assert float((result.objective - result.initial_objective).max()) > 0
    assert int(result.n_fallback) == 0
    # SB3's predict shapes: one observation -> one action, a batch -> a batch, in the env's bounds.
    single, state = planned.predict(obs[0].numpy(), deterministic=True)
    batch, _ = planned.predict(obs[:3].numpy(), deterministic=True)
    assert single.shape == agent.action_space.shape and batch.shape == (3, *agent.action_space.shape)
    assert state is None
    assert np.all(batch <= agent.action_space.high) and np.all(batch >= agent.action_space.low)


def test_terminal_value_is_the_agents_own_critic(trained):
    name, agent = trained
    planned = PlannedAgent(agent, **FIT)
    obs = _states(agent)
    actions = th.rand(obs.shape[0], agent.action_space.shape[0]) * 2 - 1
    critic = agent.policy.critic
    with th.no_grad():
        value = planned.terminal_value(obs, actions)
        if name == "tqc":
            quantiles = critic(obs, actions).reshape(obs.shape[0], -1).sort(dim=1).values
            expected = quantiles[:, : critic.quantiles_total - 2 * critic.n_critics].mean(dim=1)
        else:
            expected = th.minimum(*[q.squeeze(1) for q in critic(obs, actions)])
    th.testing.assert_close(value, expected)
    if name == "crossq":  # batch (re)norm in eval mode while planning: the value of a row ignores the others
        th.testing.assert_close(planned.terminal_value(obs[:1], actions[:1]).detach(), value[:1])


def test_deterministic_actor_plans_without_conservative_term(caplog):
    agent = AGENTS["td3"](make_vec_env(ENV, n_envs=1, seed=0))
    agent.learn(300)
    with caplog.at_level(logging.INFO, logger="sb3_pomp.planned"):
        planned = PlannedAgent(agent, **FIT)
    assert planned.decision.conservative_coef == 0.0 and planned.decision.entropy_bonus == "never"
    assert "deterministic actor" in caplog.text
    problem = planned.problem(deterministic=True)
    assert problem.log_prob is None and problem.conservative_coef == 0.0


def test_d3p_defaults_to_the_paper_settings_and_keeps_the_given_ones(sac_agent, tmp_path):
    """On a fixed agent D3P runs the paper's 10 x 64 x 0.025 unless planner_kwargs says otherwise (issue 12's
    study: the constructor's fast default lowered the best policy's real return); saved files keep them."""
    planned = PlannedAgent(sac_agent, planner_kwargs=dict(step_clip=0.05), **FIT)
    assert (planned.planner.n_iterations, planned.planner.n_step_sizes, planned.planner.step_clip) == (10, 64, 0.05)
    assert PLANNED_D3P_DEFAULTS == D3P_PAPER_SETTINGS
    planned.save(tmp_path / "paper")
    again = PlannedAgent.load(tmp_path / "paper.zip")
    assert (again.planner.n_iterations, again.planner.n_step_sizes, again.planner.step_clip) == (10, 64, 0.05)
    cem = PlannedAgent(sac_agent, planner="cem", **FIT)
    assert cem.planner_kwargs == {}


def test_save_load_gives_the_same_actions(sac_agent, tmp_path):
    planned = PlannedAgent(sac_agent, planner_kwargs=dict(n_iterations=2), **FIT)
    obs = _states(sac_agent, 8).numpy()
    before, _ = planned.predict(obs, deterministic=True)
    planned.save(tmp_path / "embedded")  # the agent goes inside the file
    again = PlannedAgent.load(tmp_path / "embedded.zip")
    after, _ = again.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    assert again.planner.n_iterations == 2 and again.env_id == ENV
    # Referenced agent zip instead of an embedded one.
    sac_agent.save(tmp_path / "sac.zip")
    planned.save(tmp_path / "referenced.zip", agent_path=tmp_path / "sac.zip")
    again = PlannedAgent.load(tmp_path / "referenced.zip")
    np.testing.assert_array_equal(before, again.predict(obs, deterministic=True)[0])
    (tmp_path / "sac.zip").unlink()
    with pytest.raises(FileNotFoundError, match="pass agent="):
        PlannedAgent.load(tmp_path / "referenced.zip")
    # The same fitted model, another agent given explicitly.
    again = PlannedAgent.load(tmp_path / "referenced.zip", agent=sac_agent)
    np.testing.assert_array_equal(before, again.predict(obs, deterministic=True)[0])


def test_unknown_model_kwargs_are_refused_with_the_valid_keys(sac_agent):
    with pytest.raises(ValueError, match=r"Unknown model argument\(s\) \['max_epoch'\]\. Valid keys: n_members"):
        PlannedAgent(sac_agent, **{**FIT, "model_kwargs": dict(MODEL, max_epoch=3)})


def test_fit_on_the_first_transitions_only(sac_agent):
    planned = PlannedAgent(sac_agent, n_transitions=250, **FIT)
    assert planned.fit_info.n_train + planned.fit_info.n_holdout == 250
    # Explicit arrays (actions in the agent's [-1, 1] space) instead of the buffer.
    b = sac_agent.replay_buffer
    arrays = (b.observations[:300, 0], b.actions[:300, 0], b.rewards[:300, 0], b.next_observations[:300, 0])
    planned = PlannedAgent(sac_agent, transitions=arrays, **FIT)
    assert planned.fit_info.n_train + planned.fit_info.n_holdout == 300


def test_pomp_agent_plans_with_its_own_model_at_the_same_cost_as_its_predict(tiny_pomp_kwargs):
    agent = POMP("MlpPolicy", ENV, seed=0, **tiny_pomp_kwargs)
    agent.learn(160)
    planned = PlannedAgent(agent, progress_bar=False)
    assert planned.dynamics is agent.policy.dynamics and planned.horizon == agent.horizon
    assert planned.planner_kwargs == {}  # the agent's own planner settings (its constructor's defaults here)
    assert planned._trainer_for(planned.dynamics) is agent.model_pipeline.trainer  # refits train the agent's model
    obs = _states(agent, 4).numpy()
    th.manual_seed(0)
    mine, _ = planned.predict(obs, deterministic=True)
    th.manual_seed(0)
    theirs, _ = agent.predict(obs, deterministic=True)
    np.testing.assert_allclose(mine, theirs, atol=1e-6)
    # The agent's own planner settings (not the decision rule's) become the wrapper's; given ones win.
    agent.set_planner("d3p", dict(conservative_coef=0.2), n_iterations=2, n_step_sizes=8)
    planned = PlannedAgent(agent, planner_kwargs=dict(n_step_sizes=4), progress_bar=False)
    assert planned.planner_kwargs == dict(n_iterations=2, n_step_sizes=4)
    agent.set_planner(None)
    assert PlannedAgent(agent, progress_bar=False).planner_kwargs == PLANNED_D3P_DEFAULTS


def test_errors_users_can_act_on(sac_agent, tmp_path):
    with pytest.raises(ValueError, match="not a Box"):
        PlannedAgent(DQN("MlpPolicy", "CartPole-v1", learning_starts=0), **FIT)
    with pytest.raises(ValueError, match="state value V"):
        PlannedAgent(PPO("MlpPolicy", ENV, n_steps=64), **FIT)
    other = ProbabilisticEnsemble(5, 2, **{k: v for k, v in MODEL.items() if k != "max_epochs"})
    with pytest.raises(ValueError, match="not a model of this agent's env"):
        PlannedAgent(sac_agent, other, **FIT)
    unfitted = ProbabilisticEnsemble(11, 3, n_members=3, n_elites=2, hidden_sizes=(32, 32))
    with pytest.raises(ValueError, match="never been fitted"):
        PlannedAgent(sac_agent, unfitted, **FIT)
    with pytest.raises(ValueError, match="fewer than min_transitions=1000"):
        PlannedAgent(sac_agent, **{**FIT, "min_transitions": 1000})
    sac_agent.save(tmp_path / "sac.zip")
    loaded = SAC.load(tmp_path / "sac.zip", env=make_vec_env(ENV, n_envs=1))
    with pytest.raises(ValueError, match="replay buffer is empty"):
        PlannedAgent(loaded, **FIT)
    car = SAC("MlpPolicy", "MountainCarContinuous-v0", **small())  # can terminate, no known rule: learned
    car.learn(250)
    learned = PlannedAgent(car, **FIT)
    assert learned.termination_fn is learned.termination_model is not None
    assert learned.termination_fit_info.n_terminations == 0 and not learned.termination_fit_info.trained
    data = car.replay_buffer
    four = (data.observations[:250, 0], data.actions[:250, 0], data.rewards[:250, 0], data.next_observations[:250, 0])
    with pytest.raises(ValueError, match=r"needs the terminations: pass transitions=\(obs, actions, rewards"):
        PlannedAgent(car, transitions=four, termination_fn="learned", **{**FIT, "min_transitions": 100})
    with pytest.raises(ValueError, match="must return a bool tensor"):
        PlannedAgent(car, termination_fn=lambda o, a, n: n[:, 0], **FIT)
    planned = PlannedAgent(car, termination_fn=never_terminates, **FIT)
    assert planned.predict(np.zeros(2, dtype=np.float32), deterministic=True)[0].shape == (1,)
    no_env = SAC.load(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match="pass env="):
        PlannedAgent(no_env, transitions=sac_agent.replay_buffer, **FIT)


def test_plan_command_on_a_zoo_layout(sac_agent, tmp_path, capsys):
    """`python -m sb3_pomp.plan` reads the zoo's run folder (agent zip + replay_buffer.pkl) and compares returns."""
    run = tmp_path / "logs" / "sac" / f"{ENV}_2"
    run.mkdir(parents=True)
    (tmp_path / "logs" / "sac" / f"{ENV}_1").mkdir()
    sac_agent.save(run / f"{ENV}.zip")
    sac_agent.save_replay_buffer(run / "replay_buffer.pkl")
    assert zoo_run_folder(tmp_path / "logs", "sac", ENV) == run
    base = ["--algo", "sac", "--env", ENV, "-f", str(tmp_path / "logs"), "-n", "2"]
    fit = ["--model-kwargs", "dict(n_members=3, n_elites=2, hidden_sizes=(32, 32), max_epochs=3)"]
    fit += ["--planner-kwargs", "dict(n_iterations=2)", "--save-model", str(tmp_path / "planned.zip")]
    # The default min_transitions is 1000: this buffer holds 400, so the command must say so.
    with pytest.raises(ValueError, match="min_transitions"):
        main(base + fit)
    assert main(base + fit + ["--min-transitions", "200"]) == 0
    out = capsys.readouterr().out
    assert "model: fitted on 400 transitions" in out and "saved the planner" in out
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [int(r[0]) for r in rows] == [0, 1] and "improvement" in out
    # The saved model is reused without a fit and plans the same way.
    assert main(base + ["--load-model", str(tmp_path / "planned.zip")]) == 0
    again = capsys.readouterr().out
    assert "model: " + str(tmp_path / "planned.zip") in again
    assert [line.split() for line in again.splitlines() if line.strip()[:1].isdigit()] == rows


def test_compare_returns_pairs_episodes_by_seed(sac_agent):
    planned = PlannedAgent(sac_agent, planner_kwargs=dict(n_iterations=1), **FIT)
    seen = []
    result = compare_returns(sac_agent, planned, ENV, [5, 6], on_episode=lambda *a: seen.append(a))
    assert result.seeds == [5, 6] and len(seen) == 2
    # The policy-alone returns are those of the agent's own deterministic episodes from the same seeds.
    env = gym.make(ENV)
    obs, _ = env.reset(seed=5)
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, _ = env.step(sac_agent.predict(obs, deterministic=True)[0])
        total, done = total + r, term or trunc
    assert result.policy[0] == pytest.approx(total)
    mean, low, high = result.interval()
    assert low <= mean <= high


def test_terminal_action_policy_scores_the_last_state_with_the_policys_action(sac_agent, tmp_path):
    # Without the entropy bonus (its -alpha log pi(a_{H-1} | x_{H-1}) term would move the last action).
    planned = PlannedAgent(sac_agent, decision=dict(terminal_action="policy", entropy_bonus="never"), **FIT)
    obs = _states(sac_agent, 8)
    problem = planned.problem(deterministic=True)
    actions = th.rand(8, 3) * 2 - 1
    with th.no_grad():
        mean = sac_agent.policy.actor(obs, deterministic=True)
        th.testing.assert_close(problem.terminal_value(obs, actions), planned.terminal_value(obs, mean))
        initial = problem.proposal_plan(obs, planned.horizon).stacked_actions()
    result = planned.plan(obs, deterministic=True)
    # dQ/da of the last action is zero: D3P leaves it where the policy put it, and moves the others.
    th.testing.assert_close(result.actions[:, -1], initial[:, -1])
    assert not th.allclose(result.actions[:, 0], initial[:, 0])
    planned.save(tmp_path / "p.zip")
    assert PlannedAgent.load(tmp_path / "p.zip").decision.terminal_action == "policy"
    with pytest.raises(ValueError, match="terminal_action"):
        PlannedAgent(sac_agent, decision=dict(terminal_action="critic"), **FIT)
