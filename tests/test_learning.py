"""A short, real learning run: POMP on InvertedPendulum-v5 must end clearly above a random policy."""

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_pomp import POMP


def _random_return(n_episodes: int = 10) -> float:
    env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=100)
    env.action_space.seed(0)
    returns, ret, obs = [], 0.0, env.reset()
    while len(returns) < n_episodes:
        obs, reward, done, _ = env.step(np.array([env.action_space.sample()]))
        ret += float(reward[0])
        if done[0]:
            returns.append(ret)
            ret = 0.0
    return float(np.mean(returns))


def test_pomp_learns_inverted_pendulum():
    # Scaled-down settings (N_p=2, 5 x (64, 64) model, 1500 steps) so that this fits CI on 2 cores.
    model = POMP(
        "MlpPolicy",
        "InvertedPendulum-v5",
        seed=0,
        learning_starts=300,
        batch_size=128,
        n_policy_updates=2,
        horizon=3,
        model_train_freq=100,
        n_ensemble=5,
        n_elites=3,
        model_hidden_sizes=(64, 64),
        model_max_epochs=20,
        rollout_batch_size=5000,
        planner=None,
        policy_kwargs=dict(net_arch=[64, 64]),
    )
    model.learn(1500)
    env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=100)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=5)
    random = _random_return()
    assert random < 15
    assert mean > 40 and mean > 4 * random, (mean, random)
    # The planner-driven agent is evaluated too: finite and still well above random.
    model.set_planner("d3p", n_step_sizes=8)
    planned, _ = evaluate_policy(model, env, n_eval_episodes=2)
    assert planned > 4 * random, (planned, random)
