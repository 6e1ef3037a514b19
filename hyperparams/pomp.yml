# POMP hyper-parameters for the RL Zoo: `python -m rl_zoo3.train --algo pomp --env Hopper-v5`.
#
# MuJoCo entries: the paper's Table 1 (steps, H = horizon, N_p = n_policy_updates, N_d = planner n_iterations,
# Delta_max = planner max_improvement; for all tasks batch 256, lr 3e-4, model retrain every 250 steps,
# ensemble of 7 with 5 elites; the paper's 64 step sizes and the authors' 0.025 clip per D3P iteration) and the
# authors' per-env choices:
#   - Ant and Humanoid use MBPO's truncated observations (qpos[2:] + qvel: 27 and 45 dims), obtained from the
#     gymnasium v5 envs through `env_kwargs` (the plugin also applies them to the evaluation env and to
#     enjoy / record_video / push_to_hub, see docs/zoo.md);
#   - MBPO's rollout-length schedules [epoch_start, epoch_end, min_len, max_len], converted to POMP's
#     `rollout_length: [start_timestep, end_timestep, min_len, max_len]` in env steps (1 MBPO epoch = 1000
#     steps; 250 for InvertedPendulum, whose schedule is a constant 1 anyway).
# D3P at the paper's settings costs ~55x the model evaluations of sb3_pomp's default (3 iterations x 4 step
# sizes, clip 0.25 / 3), which matched or beat it on our trained agents (docs/results.md); to use it, pass e.g.
# `-params planner_kwargs:"dict(max_improvement=20.0)"`.
# Everything not listed uses POMP's defaults (README "Hyper-parameters"): learning_starts 5000, real_ratio 0.05,
# rollout_batch_size 100k per refit, model 4 x 200 SiLU, the D3P decision rule with conservative_coef 0.1 at
# evaluation and N_d drawn in 0..n_iterations during data collection.
# Speed: `-params compile_updates:"'update'"` compiles each whole update into one graph with torch.compile once
# (10-90 s, needs a C++ compiler), `-params compile_updates:True` the two update losses only (15-19% faster per env
# step on CPU); same results up to float rounding (docs/results.md); off here so that a machine without a
# compiler still runs every entry.
# Memory: the model buffer holds rollout_batch_size * max_len * 4 transitions (Hopper 6M, Ant/Humanoid 10M:
# ~0.65 GB / 2.6 GB / 4.4 GB of float32); pass `-params model_buffer_size:...` to cap it.

InvertedPendulum-v5:
  n_timesteps: !!float 15e3
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: 1  # MBPO [1, 15, 1, 1]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 50.0

Hopper-v5:
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 3
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: [20000, 150000, 1, 15]  # MBPO [20, 150, 1, 15]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 20.0

Walker2d-v5:
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: 1  # MBPO [20, 150, 1, 1]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 10.0

HalfCheetah-v5:
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: 1  # MBPO [20, 150, 1, 1]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 20.0

Ant-v5:
  n_timesteps: !!float 1.5e5
  policy: MlpPolicy
  env_kwargs:
    include_cfrc_ext_in_observation: false  # MBPO's truncated observation: qpos[2:] + qvel, 27 dims
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: [20000, 100000, 1, 25]  # MBPO [20, 100, 1, 25]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 20.0

Humanoid-v5:
  n_timesteps: !!float 1.5e5
  policy: MlpPolicy
  env_kwargs:  # MBPO's truncated observation: qpos[2:] + qvel, 45 dims
    include_cinert_in_observation: false
    include_cvel_in_observation: false
    include_qfrc_actuator_in_observation: false
    include_cfrc_ext_in_observation: false
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: [20000, 300000, 1, 25]  # MBPO [20, 300, 1, 25]
  planner: d3p
  planner_kwargs:
    n_iterations: 10
    n_step_sizes: 64
    step_clip: 0.025
    max_improvement: 50.0

# Small entry for quick demos (not from the paper): ~5 minutes on one CPU core, return about -170 at the end.
Pendulum-v1:
  n_timesteps: 2000
  policy: MlpPolicy
  learning_starts: 500
  learning_rate: !!float 1e-3
  batch_size: 256
  horizon: 3
  n_policy_updates: 5
  model_train_freq: 250
  n_ensemble: 5
  n_elites: 3
  model_hidden_sizes: [128, 128, 128]
  rollout_batch_size: 20000
  rollout_length: 1
  planner: d3p
  planner_kwargs:
    n_iterations: 5
    n_step_sizes: 16
    max_improvement: 20.0

# Any other env: the settings Table 1 shares across tasks.
default:
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: 1
  planner: d3p
  planner_kwargs:  # sb3_pomp's fast D3P default (3 iterations x 4 step sizes, clip 0.25 / 3)
    max_improvement: 20.0

# The DeepMind Control Suite (extra `[dmc]`: `pip install "sb3_pomp[dmc]"`): the suite's tasks through shimmy,
# `--env dm_control/<domain>-<task>-v0`, observations flattened (the suite returns a dict of named arrays).
# Episodes are 1000 steps and never terminate (rewards in [0, 1] per step, returns up to 1000), no action repeat.
# Not from the paper (which has no DMC task): Table 1's shared settings, MBPO's model data, rollouts of length 1,
# sb3_pomp's fast D3P default, target entropy -|A| as for the MuJoCo tasks.
dm_control/cheetah-run-v0: &dm_control
  n_timesteps: !!float 1e5
  policy: MlpPolicy
  env_wrapper: gymnasium.wrappers.FlattenObservation
  learning_rate: !!float 3e-4
  batch_size: 256
  horizon: 4
  n_policy_updates: 10
  model_train_freq: 250
  n_ensemble: 7
  n_elites: 5
  rollout_length: 1
  planner: d3p
  planner_kwargs:
    max_improvement: 20.0
dm_control/walker-stand-v0: *dm_control
dm_control/walker-walk-v0: *dm_control
dm_control/walker-run-v0: *dm_control
dm_control/hopper-stand-v0: *dm_control
dm_control/hopper-hop-v0: *dm_control
dm_control/quadruped-walk-v0: *dm_control
dm_control/quadruped-run-v0: *dm_control
dm_control/humanoid-stand-v0: *dm_control
dm_control/humanoid-walk-v0: *dm_control
dm_control/humanoid-run-v0: *dm_control
dm_control/cartpole-balance-v0: *dm_control
dm_control/cartpole-swingup-v0: *dm_control
dm_control/pendulum-swingup-v0: *dm_control
dm_control/acrobot-swingup-v0: *dm_control
dm_control/finger-spin-v0: *dm_control
dm_control/finger-turn_easy-v0: *dm_control
dm_control/finger-turn_hard-v0: *dm_control
dm_control/reacher-easy-v0: *dm_control
dm_control/reacher-hard-v0: *dm_control
dm_control/ball_in_cup-catch-v0: *dm_control
dm_control/fish-swim-v0: *dm_control
