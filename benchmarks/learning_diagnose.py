"""
Why a POMP learning run is where it is: its model, critic and planner measured against the real env.

The learning study (``benchmarks/study.py``) keeps an agent snapshot every 10k steps
(``<checkpoints>/<env>_<arm>_<seed>_<t>_steps.zip``). For each snapshot this script plays deterministic
episodes of the policy alone, takes states evenly spaced along them and, from each state (the MuJoCo state
is reset to it: Hopper is deterministic given its state, so this retraces the env up to rounding, the
solver's warm start being the only state ``set_state`` leaves out), compares three plans of length H:

* ``policy``: the policy's mean actions rolled through the model (what the MAAC loss differentiates, Eq. 5);
* ``d3p_eval``: POMP's evaluation decision (D3P at the agent's own settings, conservative term included,
  argmax over the step sizes, Eq. 9-11);
* ``d3p_train``: its data-collection decision at the full ``N_d`` (a policy sample as the initial plan, no
  conservative term, softmax selection over the step sizes).

and measures, per plan:

* **model error along the plan**: the model's (elite mean) predicted states ``x_1 .. x_{H-1}`` against the
  real env's for the same open-loop actions, as the RMS over dimensions in the model's own target units
  (``target_std`` of each delta dimension), and the reward error of each model step;
* **the objective it claims and what the real env gives**: ``J`` = the model's discounted H-1 rewards plus
  the critic at the last state (no conservative term, no entropy bonus), against the real env's rewards for
  the same actions plus the critic at the real last state;
* **the decision's real value**: the discounted return of taking the plan's first action and then the policy
  for ``follow`` steps;
* **the critic's bias**: ``min Q(x_0, a_0)`` against that real value (the policy's discounted return, its
  tail beyond ``follow`` steps valued by the critic);
* the chosen step size ``Delta`` (against ``Delta_max``), the conservative term ``c * log pi(a_0 | x_0)`` of
  the evaluation plan, and the planner's claimed improvement (what ``planner/improvement`` logs in training).

    python -m benchmarks.learning_diagnose --run pomp_1 --steps 10000,20000,30000
    python -m benchmarks.learning_diagnose --run pomp_1 --terminal-action policy   # the critic at pi(x_{H-1})
    python -m benchmarks.learning_diagnose --run pomp_1 --horizon 6                # plan longer than the agent's H
    python -m benchmarks.learning_diagnose --run pomp_1 --entropy-bonus off        # no -alpha log pi in the plan
    python -m benchmarks.learning_diagnose --run pomp_1 --buffer <checkpoints>/Hopper-v5_pomp_1_resume_30000.pkl
    python -m benchmarks.learning_diagnose --run sac_1 --steps 20000,30000,100000   # model-free: the critic only

Results: ``benchmarks/results/learning_diagnose_<env>_<run>.csv`` (one row per state and plan),
``..._summary.csv`` (per snapshot and plan), a PNG and ``learning_diagnose_<env>_<run>_machine.json``; with
``--buffer``, ``..._termination.csv``: whether the model's next states terminate where the real ones do on
the run's own transitions (the critic's model data, 95% of its batches, depends on it); ``..._gait.csv``: the
policy's return, episode length, forward distance and time upside down in ``--gait-episodes`` episodes per
snapshot (``--gait-only``: just these, for any arm; ``--flip-rescue``: ``..._flip_rescue.csv``, whether the
planner, or noise of its size, keeps the policy upright from the states before each flip);
``..._paired.csv`` (``--paired-episodes N``): whole episodes from the same seeds with the policy alone and
with the planner, the episode-level effect of planning (``--paired-only``: just these, snapshot by snapshot).

    python -m benchmarks.learning_diagnose --run pomp_1 --steps 30000 --paired-episodes 20 --paired-only
    python -m benchmarks.learning_diagnose --run maac_1 --steps 30000 --gait-episodes 10 --gait-only  # any arm
    python -m benchmarks.learning_diagnose --run maac_1 --steps 30000 --gait-episodes 10 --gait-only --flip-rescue 5,20
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS,
    Episode,
    env_action,
    env_file_name,
    machine_info,
    policy_alone,
    real_decision_return,
    real_plan,
    record_episode,
    write_rows,
)

PLANS = ("policy", "d3p_eval", "d3p_train")
TERMINATION_SOURCES = ("real_next_state", "model_elite_mean", "model_random_elite_sample")


def snapshot_path(checkpoints: Path, env_id: str, run: str, step: int) -> Path:
    """The study's agent snapshot of ``run`` at ``step`` env steps."""
    return checkpoints / f"{env_file_name(env_id)}_{run}_{step}_steps.zip"


def visited_states(agent: Any, env_id: str, n_episodes: int, n_states: int, seed: int) -> list[tuple]:
    """
    ``(obs, qpos, qvel)`` at ``n_states`` evenly spaced steps of each of ``n_episodes`` deterministic episodes
    of the policy alone (the planner detached meanwhile).
    """
    states: list[tuple] = []
    for played in policy_episodes(agent, env_id, n_episodes, seed):
        visited = played.states
        picks = np.linspace(0, len(visited) - 1, min(n_states, len(visited))).round().astype(int)
        states += [visited[i] for i in picks]
    return states


def plain_problem(agent: Any) -> Any:
    """The agent's planning objective without the conservative term and the entropy bonus (model + critic only)."""
    from sb3_pomp.decision_rule import DecisionRule, DecisionSettings
    from sb3_pomp.pomp.decision import policy_parts

    rule = agent.policy.planner.rule
    settings = DecisionSettings(
        conservative_coef=0.0, entropy_bonus="never", terminal_action=rule.settings.terminal_action
    )
    plain = DecisionRule(settings, rule.gamma, rule.termination_fn, rule.temperature)
    return plain.problem(policy_parts(agent.policy), agent.policy.dynamics, deterministic=True)


def plans(agent: Any, obs: Any, seed: int, plain: Any) -> dict[str, Any]:
    """
    The three plans ``[B, H, m]`` from ``obs`` and the planner's own diagnostics for the D3P ones; ``plain`` is
    :func:`plain_problem`'s (its proposal gives the policy's mean plan).
    """
    import torch as th

    decision = agent.policy.planner
    horizon = decision.planner.horizon
    out: dict[str, Any] = {}
    with th.no_grad():
        out["policy"] = (plain.proposal_plan(obs, horizon).stacked_actions(), {})
    th.manual_seed(seed)
    for name, deterministic in (("d3p_eval", True), ("d3p_train", False)):
        with agent.policy.dynamics.frozen_elites():
            problem = decision.problem(agent.policy, deterministic)
            result = decision.planner.plan(obs, problem, deterministic=deterministic)
        info = {k: v.detach() for k, v in result.diagnostics.items() if v.ndim == 1}
        out[name] = (result.actions.detach(), info)
    return out


def diagnose_snapshot(
    agent: Any, env_id: str, step: int, n_episodes: int, n_states: int, follow: int, seed: int
) -> list[dict[str, Any]]:
    """One row per (state, plan) for the snapshot ``agent`` (see the module docstring)."""
    import gymnasium as gym
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    agent.policy.set_training_mode(False)
    states = visited_states(agent, env_id, n_episodes, n_states, seed)
    obs = th.as_tensor(np.stack([s[0] for s in states]), dtype=th.float32)
    problem = plain_problem(agent)
    dynamics = agent.policy.dynamics
    delta_std = dynamics.target_std[1:].detach().numpy()
    gamma = float(agent.gamma)
    decision = agent.policy.planner
    horizon = decision.planner.horizon
    conservative = decision.rule.settings.conservative_coef
    all_plans = plans(agent, obs, seed, problem)
    env = gym.make(env_id)
    rows = []
    for name, (actions, info) in all_plans.items():
        with th.no_grad():
            trajectory = problem.rollout(obs, horizon, lambda h, _x, a=actions: a[:, h])
            claimed = trajectory.objective.numpy()
            model_states = [x.numpy() for x in trajectory.states[1:]]
            model_rewards = [r.numpy() for r in trajectory.terms[:-1]]
            # The claimed J split: the H-1 model rewards, and the critic's discounted value at the last step.
            model_tail = (gamma ** (horizon - 1) * trajectory.alive[-1] * trajectory.terms[-1]).numpy()
            log_p = agent.policy.actor.log_prob(obs, actions[:, 0]).reshape(-1).numpy()
            q_first = min_q(agent.policy.critic, obs, actions[:, 0]).reshape(-1).numpy()
        for i, (_, qpos, qvel) in enumerate(states):
            plan = actions[i].numpy()
            real = real_plan(env, qpos, qvel, states[i][0], plan, agent, problem.terminal_value, gamma)
            real_states, real_rewards, terminated = real.states, real.rewards, real.terminated
            row: dict[str, Any] = dict(step=step, state=i, plan=name, model_J=float(claimed[i]), real_J=real.objective)
            row["model_rewards_part"] = float(claimed[i] - model_tail[i])
            row["real_rewards_part"] = real.rewards_part
            row["terminated"] = int(terminated)
            for h in range(horizon - 1):
                ok = h < len(real_states)
                err = (model_states[h][i] - real_states[h]) / delta_std if ok else None
                row[f"state_err_{h + 1}"] = float(np.sqrt(np.mean(err**2))) if ok else math.nan
                row[f"reward_err_{h}"] = float(model_rewards[h][i] - real_rewards[h]) if ok else math.nan
            row["G_first"] = real_decision_return(env, qpos, qvel, plan[0], agent, follow, gamma)
            row["critic_Q_a0"] = float(q_first[i])
            row["critic_bias"] = float(q_first[i]) - row["G_first"]
            row["log_pi_a0"] = float(log_p[i])
            row["conservative_term"] = conservative * float(log_p[i]) if name == "d3p_eval" else 0.0
            row["first_action_change"] = float(np.abs(plan[0] - all_plans["policy"][0][i, 0].numpy()).max())
            for key in ("improvement", "step_size"):
                row[key] = float(info[key][i]) if key in info else math.nan
            rows.append(row)
    env.close()
    return rows


def upside_down(pitch: np.ndarray, angle: float = np.pi / 2) -> tuple[float, int]:
    """
    The share of steps with the torso upside down (``cos(pitch) < 0``) and the first such step (-1: never).

    :param pitch: the root's pitch angle (``qpos[2]`` in Hopper, Walker2d and HalfCheetah) before each step
    :param angle: the tilt, either way, that counts (``cos(pitch) < cos(angle)``); a quarter turn by default
    """
    down = np.cos(np.asarray(pitch, dtype=float)) < np.cos(angle)
    return float(down.mean()) if down.size else 0.0, int(np.argmax(down)) if down.any() else -1


def pitch_of(episode: Episode) -> np.ndarray:
    """The root's pitch ``qpos[2]`` before each step of a recorded episode (for :func:`upside_down`)."""
    return np.array([qpos[2] for _, qpos, _ in episode.states])


def policy_episodes(agent: Any, env_id: str, n_episodes: int, seed: int) -> list[Episode]:
    """Deterministic episodes of the policy alone (the planner detached) from reset seeds ``seed + i``."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        with policy_alone(agent):
            return [record_episode(agent, env, seed + episode) for episode in range(n_episodes)]
    finally:
        env.close()


def gait_row(step: int, episode: int, played: Episode) -> dict[str, Any]:
    """
    What the policy alone did in one deterministic episode: return, length, forward distance (``qpos[0]``) and
    whether the torso turned over (:func:`upside_down` of the pitch ``qpos[2]``): a Hopper return near 1000
    over 1000 steps with no distance is the alive bonus of standing still; a HalfCheetah that turns over may
    stay on its back, and its episode then scores far below the upright ones.
    """
    down, first_down = upside_down(pitch_of(played))
    return dict(
        step=step,
        episode=episode,
        episode_return=played.total_return,
        length=len(played.states),
        distance=float(played.final_qpos[0]) - float(played.states[0][1][0]),
        upside_down=down,
        first_upside_down=first_down,
    )


def gait_check(agent: Any, env_id: str, step: int, n_episodes: int, seed: int) -> list[dict[str, Any]]:
    """:func:`gait_row` of each of ``n_episodes`` :func:`policy_episodes` from reset seeds ``seed + i``."""
    return [gait_row(step, i, played) for i, played in enumerate(policy_episodes(agent, env_id, n_episodes, seed))]


def play_from(
    env: Any, qpos: Any, qvel: Any, obs: np.ndarray, n_steps: int, act: Callable[[np.ndarray], np.ndarray]
) -> tuple[float, np.ndarray]:
    """
    Set the MuJoCo state to ``(qpos, qvel)`` (whose observation is ``obs``) and play ``n_steps`` steps (fewer on
    a termination) with ``act(obs) -> env action``. Returns the undiscounted return and the pitch ``qpos[2]``
    before each step.
    """
    env.reset()
    env.unwrapped.set_state(qpos, qvel)
    total, pitch = 0.0, []
    for _ in range(n_steps):
        pitch.append(float(env.unwrapped.data.qpos[2]))
        obs, r, terminated, _, _ = env.unwrapped.step(act(obs))
        total += float(r)
        if terminated:
            break
    return total, np.array(pitch)


def policy_actor(agent: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> env action`` of the policy alone (deterministic, the planner detached)."""

    def act(obs: np.ndarray) -> np.ndarray:
        with policy_alone(agent):
            return agent.predict(obs, deterministic=True)[0]

    return act


def planner_actor(agent: Any, changes: list[np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> env action`` of the agent's decision rule; appends its action minus the policy's (in ``[-1, 1]``)."""
    policy = policy_actor(agent)

    def act(obs: np.ndarray) -> np.ndarray:
        planned = agent.predict(obs, deterministic=True)[0]
        changes.append(agent.policy.scale_action(planned) - agent.policy.scale_action(policy(obs)))
        return planned

    return act


def noisy_actor(agent: Any, size: float, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> env action``: the policy's action plus Gaussian noise of std ``size`` in ``[-1, 1]`` (clipped)."""
    policy = policy_actor(agent)

    def act(obs: np.ndarray) -> np.ndarray:
        noisy = agent.policy.scale_action(policy(obs)) + size * rng.standard_normal(agent.action_space.shape)
        return env_action(agent, noisy)

    return act


def flip_rescue(
    agent: Any,
    env_id: str,
    step: int,
    seed: int,
    leads: list[int],
    after: int,
    n_noise: int,
    angle: float = np.pi / 2,
    episode: Episode | None = None,
) -> list[dict[str, Any]]:
    """
    Does the planner keep a policy upright where it turns over, and more often than a random change of its
    actions of the same size does? (A flip is a chaotic event: a whole episode from the same reset seed that
    acts differently from step 1 may miss it by chance alone.)

    The policy alone plays the episode from reset ``seed``. If it turns over (first step ``f`` with
    ``cos(pitch) < 0``), then for each lead ``k`` in ``leads`` (``k <= f``) the env is set to the episode's
    state at ``f - k`` and played ``k + after`` steps:

    * ``policy``: the policy alone (it retraces the flip, up to the solver's warm start);
    * ``planner``: the agent's evaluation decision (D3P) at every step; its ``action_change`` is the RMS, over
      steps and action dimensions, of its action minus the policy's in ``[-1, 1]``;
    * ``noise`` (``n_noise`` draws): the policy with Gaussian noise of that RMS added to every action (clipped
      to ``[-1, 1]``), the control: a perturbation as large as the planner's, in no chosen direction.

    :param angle: the tilt that counts as turned over (:func:`upside_down`)
    :param episode: the policy's episode from reset ``seed`` if already recorded (:func:`policy_episodes`)
    :return: one row per played segment: ``upside_down`` (share of its steps), ``turned_over`` (any step),
        ``segment_return``; nothing when the policy's episode never turns over
    """
    import gymnasium as gym

    if episode is None:
        episode = policy_episodes(agent, env_id, 1, seed)[0]
    _, flip = upside_down(pitch_of(episode), angle)
    if flip < 0:
        return []
    env = gym.make(env_id)
    rows: list[dict[str, Any]] = []
    try:
        for lead in [k for k in leads if k <= flip]:
            obs, qpos, qvel = episode.states[flip - lead]
            n_steps = lead + after
            changes: list[np.ndarray] = []
            segments = [("policy", 0, play_from(env, qpos, qvel, obs, n_steps, policy_actor(agent)))]
            segments.append(("planner", 0, play_from(env, qpos, qvel, obs, n_steps, planner_actor(agent, changes))))
            change = float(np.sqrt(np.mean(np.square(changes))))
            for draw in range(n_noise):
                actor = noisy_actor(agent, change, np.random.default_rng([seed, lead, draw]))
                segments.append(("noise", draw, play_from(env, qpos, qvel, obs, n_steps, actor)))
            for kind, draw, (total, pitch) in segments:
                share, first = upside_down(pitch, angle)
                rows.append(
                    dict(
                        step=step,
                        seed=seed,
                        flip_step=flip,
                        lead=lead,
                        kind=kind,
                        draw=draw,
                        steps=len(pitch),
                        upside_down=share,
                        turned_over=first >= 0,
                        first_upside_down=first,
                        segment_return=total,
                        action_change=change,
                    )
                )
    finally:
        env.close()
    return rows


def paired_returns(agent: Any, env_id: str, step: int, n_episodes: int, seed: int) -> list[dict[str, Any]]:
    """
    Whole deterministic episodes from the same reset seeds, once with the policy alone and once with the
    agent's planner at every step (its evaluation decision): the episode-level effect of planning at decision
    time, paired by seed (the study's evaluation compares the mean of 10 policy episodes with that of 5 planner
    episodes, too few to separate the two).
    """
    import gymnasium as gym

    env = gym.make(env_id)
    rows = []
    try:
        for episode in range(n_episodes):
            episode_seed = seed + 1000 + episode
            with policy_alone(agent):
                alone = record_episode(agent, env, episode_seed)
            start = time.perf_counter()
            planned = record_episode(agent, env, episode_seed)
            rows.append(
                dict(
                    step=step,
                    episode=episode,
                    seed=episode_seed,
                    policy_return=alone.total_return,
                    planned_return=planned.total_return,
                    gain=planned.total_return - alone.total_return,
                    policy_length=len(alone.states),
                    planned_length=len(planned.states),
                    planned_s=time.perf_counter() - start,
                    policy_upside_down=upside_down(pitch_of(alone))[0],
                    planned_upside_down=upside_down(pitch_of(planned))[0],
                )
            )
    finally:
        env.close()
    return rows


def write_paired(stem: Path, paired: list[dict[str, Any]]) -> None:
    """
    ``<stem>_paired.csv`` and a line per snapshot played: mean gain +- SE, wins, mean returns, over all of the
    snapshot's episodes in the file. A new row replaces the file's row of the same snapshot and reset seed; the
    others are kept, so snapshots, and more episodes of a snapshot (another ``--seed``), can be added a call at
    a time.
    """
    if not paired:
        return
    path = Path(f"{stem}_paired.csv")
    played = {(int(r["step"]), int(r["seed"])) for r in paired}
    kept: list[dict[str, Any]] = []
    if path.exists():
        with path.open(newline="") as f:
            kept = [row for row in csv.DictReader(f) if (int(row["step"]), int(row["seed"])) not in played]
    merged = sorted(kept + paired, key=lambda r: (int(r["step"]), int(r["seed"])))
    columns = list(dict.fromkeys(key for r in merged for key in r))  # rows of older calls lack newer columns
    write_rows(path, merged, fieldnames=columns)
    for step in sorted({step for step, _ in played}):
        mine = [r for r in merged if int(r["step"]) == step]
        gains = np.array([float(r["gain"]) for r in mine])
        se = gains.std(ddof=1) / np.sqrt(len(gains)) if len(gains) > 1 else math.nan
        alone = np.mean([float(r["policy_return"]) for r in mine])
        print(
            f"{step:>6} paired episodes ({len(gains)}): policy {alone:.0f}, planner minus policy {gains.mean():+.1f} "
            f"+- {se:.1f} (SE), median {np.median(gains):+.1f}, planner ahead in {(gains > 0).sum()}, "
            f"behind in {(gains < 0).sum()}{turned_over(mine)}"
        )


def turned_over(rows: list[dict[str, Any]]) -> str:
    """``; upside down: policy in k, planner in m of n`` over the rows that measured it (older ones did not)."""
    measured = [r for r in rows if str(r.get("planned_upside_down", "")) != ""]
    if not measured:
        return ""
    policy = sum(float(r["policy_upside_down"]) > 0 for r in measured)
    planner = sum(float(r["planned_upside_down"]) > 0 for r in measured)
    return f"; upside down: policy in {policy}, planner in {planner} of {len(measured)}"


def critic_check(
    agent: Any, env_id: str, step: int, n_episodes: int, n_states: int, follow: int, seed: int
) -> list[dict[str, Any]]:
    """
    The critic's bias for any SB3 actor-critic snapshot (SAC's too): on the states of :func:`visited_states`,
    ``min Q(x, pi(x))`` against the real value of the policy's action there
    (:func:`~benchmarks.common.real_decision_return`). One row per state.
    """
    import gymnasium as gym
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    agent.policy.set_training_mode(False)
    states = visited_states(agent, env_id, n_episodes, n_states, seed)
    obs = th.as_tensor(np.stack([s[0] for s in states]), dtype=th.float32)
    with th.no_grad():
        actions = agent.policy.actor(obs, deterministic=True)
        q = min_q(agent.policy.critic, obs, actions).reshape(-1).numpy()
    env = gym.make(env_id)
    rows = []
    for i, (_, qpos, qvel) in enumerate(states):
        value = real_decision_return(env, qpos, qvel, actions[i].numpy(), agent, follow, float(agent.gamma))
        rows.append(dict(step=step, state=i, critic_Q=float(q[i]), G=value, critic_bias=float(q[i]) - value))
    env.close()
    return rows


def termination_check(agent: Any, step: int, buffer: Any, seed: int = 0) -> list[dict[str, Any]]:
    """
    Whether the critic's model data terminates where the real env does: on the real transitions of ``buffer``
    up to ``step``, the agent's termination function applied to the real next states and to the model's (its
    elite mean, and a random elite's sample as in the branched rollouts), against the real terminations
    (time-limit truncations excluded). One row per source.
    """
    import torch as th

    n = min(step, buffer.buffer_size if buffer.full else buffer.pos)
    keys = ("observations", "next_observations", "actions")
    obs, next_obs, act = (th.as_tensor(getattr(buffer, k)[:n, 0], dtype=th.float32) for k in keys)
    real = th.as_tensor((buffer.dones[:n, 0] > 0) & ~(buffer.timeouts[:n, 0] > 0))
    fn, dynamics = agent.policy.planner.rule.termination_fn, agent.policy.dynamics
    th.manual_seed(seed)
    with th.no_grad():
        sources = {
            "real_next_state": next_obs,
            "model_elite_mean": dynamics.step_elite_mean(obs, act)[0],
            "model_random_elite_sample": dynamics.step_random_elite(obs, act, sample=True)[0],
        }
    rows = []
    for name, predicted_next in sources.items():
        flagged = fn(obs, act, predicted_next).bool()
        rows.append(
            dict(
                step=step,
                next_state=name,
                transitions=n,
                real_terminations=int(real.sum()),
                caught=float(flagged[real].float().mean()),
                false_alarms=float(flagged[~real].float().mean()),
            )
        )
    return rows


def _corr(a: Any, b: Any) -> float:
    """Pearson correlation (NaN where either side is constant, e.g. the policy's plan against itself)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) < 2 or a.std() == 0 or b.std() == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def summarise(rows: list[dict[str, Any]], max_improvement: float) -> list[dict[str, Any]]:
    """Per (snapshot, plan): means (medians) of the measures, and the plan's gains over the policy's plan."""
    import pandas as pd

    df = pd.DataFrame(rows)
    base = df[df.plan == "policy"].set_index(["step", "state"])
    out = []
    for (step, plan), group in df.groupby(["step", "plan"], sort=False):
        g = group.set_index(["step", "state"])
        b = base.loc[g.index]  # the policy's plan from the same states of the same snapshot
        row: dict[str, Any] = dict(step=step, plan=plan, n_states=len(g))
        for col in [c for c in g.columns if c.startswith(("state_err", "reward_err"))]:
            row[f"{col}_mean_abs"] = float(g[col].abs().mean())
        for col in ("model_J", "real_J", "model_rewards_part", "real_rewards_part", "G_first"):
            gain = g[col] - b[col]
            row[f"{col}_gain_mean"] = float(gain.mean())
            row[f"{col}_gain_median"] = float(gain.median())
        row["critic_bias_mean"] = float(g["critic_bias"].mean())
        row["G_first_mean"] = float(g["G_first"].mean())
        # Across states: does the gain the model claims show in the real env, and in the decision's real value?
        d_model, d_real = g["model_J"] - b["model_J"], g["real_J"] - b["real_J"]
        d_value, d_critic = g["G_first"] - b["G_first"], g["critic_Q_a0"] - b["critic_Q_a0"]
        row["corr_claimed_real_J"] = _corr(d_model, d_real)
        row["corr_claimed_G_first"] = _corr(d_model, d_value)
        row["corr_critic_a0_G_first"] = _corr(d_critic, d_value)
        row["G_first_gain_se"] = float(d_value.std() / math.sqrt(len(d_value))) if len(d_value) > 1 else math.nan
        row["real_J_gain_positive_frac"] = float(((g["real_J"] - b["real_J"]) > 0).mean())
        row["G_first_gain_positive_frac"] = float(((g["G_first"] - b["G_first"]) > 0).mean())
        row["claimed_improvement_mean"] = float(g["improvement"].mean())
        row["step_size_mean"] = float(g["step_size"].mean())
        row["step_size_at_max_frac"] = float((g["step_size"] >= 0.99 * max_improvement).mean())
        row["conservative_term_mean"] = float(g["conservative_term"].mean())
        row["first_action_change_mean"] = float(g["first_action_change"].mean())
        row["terminated_frac"] = float(g["terminated"].mean())
        out.append(row)
    return out


def plot(summary: list[dict[str, Any]], path: Path, title: str) -> None:
    """Model error along the plans, and claimed vs real gains over the policy's plan, per snapshot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    steps = sorted({r["step"] for r in summary})
    for plan in PLANS:
        rows = sorted((r for r in summary if r["plan"] == plan), key=lambda r: r["step"])
        errs = [r.get("state_err_2_mean_abs", r["state_err_1_mean_abs"]) for r in rows]
        axes[0].plot([r["step"] for r in rows], errs, marker="o", label=plan)
    axes[0].set(
        xlabel="env steps of the snapshot", ylabel="state error at the plan's last model step\n(RMS, target-std units)"
    )
    axes[0].legend()
    width = 0.25 * (steps[1] - steps[0] if len(steps) > 1 else 5000)
    for k, (plan, key, label) in enumerate(
        (
            ("d3p_eval", "model_J_gain_mean", "claimed by the model"),
            ("d3p_eval", "real_J_gain_mean", "same actions, real env (critic at the real last state)"),
            ("d3p_eval", "G_first_gain_mean", "first action, then policy (real)"),
        )
    ):
        rows = sorted((r for r in summary if r["plan"] == plan), key=lambda r: r["step"])
        axes[1].bar([r["step"] + (k - 1) * width for r in rows], [r[key] for r in rows], width=width, label=label)
    axes[1].axhline(0, color="k", lw=0.5)
    axes[1].set(xlabel="env steps of the snapshot", ylabel="D3P (evaluation) minus the policy's plan")
    axes[1].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass(frozen=True)
class PlannerVariant:
    """
    A variant of the agent's planner: each setting that is not ``None`` replaces the agent's own
    (``entropy_bonus``: ``"on"`` is the authors' objective in both modes, ``"always"``, ``"off"`` none,
    ``"never"``); the variant's files get :attr:`suffix`.
    """

    terminal_action: str | None = None
    horizon: int | None = None
    entropy_bonus: str | None = None

    @property
    def decision(self) -> dict[str, Any]:
        """The decision-rule settings the variant replaces."""
        settings: dict[str, Any] = {"terminal_action": self.terminal_action}
        if self.entropy_bonus is not None:
            settings["entropy_bonus"] = "always" if self.entropy_bonus == "on" else "never"
        return {k: v for k, v in settings.items() if v is not None}

    @property
    def planner_kwargs(self) -> dict[str, Any]:
        """The planner keyword arguments the variant replaces."""
        return {} if self.horizon is None else {"horizon": self.horizon}

    @property
    def suffix(self) -> str:
        """The variant's file-name suffix (empty for the agent's own settings)."""
        suffix = f"_terminal_{self.terminal_action}" if self.terminal_action else ""
        suffix += f"_H{self.horizon}" if self.horizon else ""
        return suffix + (f"_entropy_{self.entropy_bonus}" if self.entropy_bonus else "")

    def apply(self, agent: Any) -> None:
        """Re-attach ``agent``'s planner with the variant's settings (nothing to do for none)."""
        if self.decision or self.planner_kwargs:
            agent.set_planner(agent.planner, self.decision, **{**agent.planner_kwargs, **self.planner_kwargs})


def attach_study_planner(agent: Any, env_id: str) -> None:
    """
    A MAAC snapshot has no planner of its own: give it the POMP arm's (``pomp.yml``'s D3P for ``env_id``),
    with the entropy-bonus mode of the code it was saved by (``"always"`` before the modes, see ``POMP.load``),
    so that its planner is the one a POMP snapshot of the same study plans with. Agents with a planner keep it.
    """
    if agent.policy.planner is not None:
        return
    from benchmarks.arms import pomp_hyperparams

    agent.set_planner("d3p", agent.decision, **pomp_hyperparams(env_id).get("planner_kwargs", {}))


def write_machine_file(args: argparse.Namespace, suffix: str) -> None:
    """``learning_diagnose_<env>_<run><suffix>_machine.json``: the machine, this code's commit and the snapshots'."""
    info = machine_info() | {"run": args.run, "snapshots": args.steps, "arguments": str(vars(args))}
    study_file = RESULTS / f"study_{args.study}_machine.json"
    if study_file.exists():  # the code that trained the snapshots (this file's "commit" is the diagnosis's)
        info["snapshots_trained_at_commit"] = json.loads(study_file.read_text())["commit"]
    path = RESULTS / f"learning_diagnose_{args.env}_{args.run}{suffix}_machine.json"
    if suffix.endswith("_paired"):  # its CSV gathers episodes over calls: so does this file, a call each
        earlier = json.loads(path.read_text()).get("calls", []) if path.exists() else []
        info["calls"] = [*earlier, {"commit": info["commit"], "arguments": info["arguments"]}]
    path.write_text(json.dumps(info, indent=2) + "\n")


def write_gaits(stem: Path, gaits: list[dict[str, Any]]) -> None:
    """``<stem>_gait.csv`` and a line per snapshot (nothing when the gait check was off)."""
    if not gaits:
        return
    write_rows(Path(f"{stem}_gait.csv"), gaits)
    for step in sorted({g["step"] for g in gaits}):
        mine = [g for g in gaits if g["step"] == step]
        print(
            f"{step:>6} gait: return {np.mean([g['episode_return'] for g in mine]):.0f}, length "
            f"{np.mean([g['length'] for g in mine]):.0f}, distance {np.mean([g['distance'] for g in mine]):.2f} m, "
            f"upside down in {sum(g['upside_down'] > 0 for g in mine)} of {len(mine)} episodes"
        )


def gait_only(args: argparse.Namespace, steps: list[int], paths: list[Path]) -> None:
    """
    Only the gait check (:func:`gait_row`) per snapshot (seconds per episode, any arm): ``<stem>_gait.csv`` and
    its machine file; with ``--flip-rescue``, also :func:`flip_rescue` on each of the same episodes that turns
    over (past ``--flip-angle``; POMP and MAAC snapshots, planning with the study's D3P):
    ``<stem>_flip_rescue.csv``.
    """
    from benchmarks.arms import agent_class, arm_of

    gaits: list[dict[str, Any]] = []
    rescues: list[dict[str, Any]] = []
    cls = agent_class(arm_of(args.run))
    leads = [int(k) for k in args.flip_rescue.split(",")] if args.flip_rescue else []
    for path, step in zip(paths, steps):
        agent = cls.load(path, device="cpu")
        played = policy_episodes(agent, args.env, args.gait_episodes, args.seed)
        gaits += [gait_row(step, i, episode) for i, episode in enumerate(played)]
        if leads:
            attach_study_planner(agent, args.env)
            for i, episode in enumerate(played):  # nothing comes back from an episode that does not turn over
                seed, angle = args.seed + i, args.flip_angle
                rescues += flip_rescue(
                    agent, args.env, step, seed, leads, args.flip_after, args.flip_noise, angle, episode=episode
                )
    stem = RESULTS / f"learning_diagnose_{args.env}_{args.run}"
    write_gaits(stem, gaits)
    write_machine_file(args, "_gait")
    if leads:
        write_flip_rescues(stem, rescues)
        write_machine_file(args, "_flip_rescue")


def rescue_summary(rescues: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    Per lead, over the flips: how many the policy, the planner and the noise draws turned over, and the mean
    segment returns; the planner's rate against the noise's is the question :func:`flip_rescue` asks.
    """
    rows = []
    for lead in sorted({int(r["lead"]) for r in rescues}):
        mine = [r for r in rescues if int(r["lead"]) == lead]
        row: dict[str, Any] = dict(lead=lead, flips=sum(r["kind"] == "policy" for r in mine))
        for kind in ("policy", "planner", "noise"):
            of = [r for r in mine if r["kind"] == kind]
            row[f"{kind}_played"] = len(of)
            row[f"{kind}_turned_over"] = sum(str(r["turned_over"]) == "True" for r in of)
            row[f"{kind}_return"] = float(np.mean([float(r["segment_return"]) for r in of])) if of else math.nan
        rows.append(row)
    return rows


def write_flip_rescues(stem: Path, rescues: list[dict[str, Any]]) -> None:
    """
    ``<stem>_flip_rescue.csv`` and a line per flip and lead (who turned over: policy, planner, noise draws);
    ``<stem>_flip_rescue_summary.csv`` and a line per lead (:func:`rescue_summary`).
    """
    if not rescues:
        print("flip rescue: no gait episode turned over, nothing to rescue")
        return
    write_rows(Path(f"{stem}_flip_rescue.csv"), rescues)
    for key in sorted({(r["step"], r["seed"], r["lead"]) for r in rescues}):
        mine = [r for r in rescues if (r["step"], r["seed"], r["lead"]) == key]
        by = {kind: [r for r in mine if r["kind"] == kind] for kind in ("policy", "planner", "noise")}
        noise = by["noise"]
        print(
            f"{key[0]:>6} seed {key[1]} flip at {mine[0]['flip_step']}, from {key[2]} steps before: turned over "
            f"policy {by['policy'][0]['turned_over']}, planner {by['planner'][0]['turned_over']} (change RMS "
            f"{mine[0]['action_change']:.3f}), noise {sum(r['turned_over'] for r in noise)} of {len(noise)}; "
            f"returns {by['policy'][0]['segment_return']:.0f} / {by['planner'][0]['segment_return']:.0f} / "
            f"{np.mean([r['segment_return'] for r in noise]) if noise else math.nan:.0f}"
        )
    summary = rescue_summary(rescues)
    write_rows(Path(f"{stem}_flip_rescue_summary.csv"), summary)
    for r in summary:
        print(
            f"from {r['lead']} steps before {r['flips']} flips: turned over policy {r['policy_turned_over']}, "
            f"planner {r['planner_turned_over']} of {r['planner_played']}, noise {r['noise_turned_over']} of "
            f"{r['noise_played']}; mean returns {r['policy_return']:.0f} / {r['planner_return']:.0f} / "
            f"{r['noise_return']:.0f}"
        )


def critic_only(args: argparse.Namespace, steps: list[int], paths: list[Path]) -> None:
    """A model-free run (SAC, CrossQ): only the critic's bias (:func:`critic_check`), per snapshot."""
    from benchmarks.arms import agent_class, arm_of

    cls = agent_class(arm_of(args.run))
    rows: list[dict[str, Any]] = []
    gaits: list[dict[str, Any]] = []
    for path, step in zip(paths, steps):
        agent = cls.load(path, device="cpu")
        rows += critic_check(agent, args.env, step, args.episodes, args.states, args.follow, args.seed)
        gaits += gait_check(agent, args.env, step, args.gait_episodes, args.seed)
    write_rows(RESULTS / f"learning_diagnose_{args.env}_{args.run}_critic.csv", rows)
    write_gaits(RESULTS / f"learning_diagnose_{args.env}_{args.run}", gaits)
    write_machine_file(args, "_critic")
    for step in steps:
        bias = np.array([r["critic_bias"] for r in rows if r["step"] == step])
        value = np.array([r["G"] for r in rows if r["step"] == step])
        print(f"{args.run} at {step}: G {value.mean():.1f}, critic bias Q - G {bias.mean():+.1f} (+- {bias.std():.1f})")


def main() -> None:
    import torch as th

    from benchmarks.common import default_checkpoints
    from sb3_pomp import POMP

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--study", default="hopper", help="the study the run belongs to (for its commit)")
    parser.add_argument("--run", default="pomp_1", help="the study's run, e.g. pomp_1 or maac_0")
    parser.add_argument("--steps", default="10000,20000,30000", help="its snapshots (env steps), comma-separated")
    parser.add_argument("--episodes", type=int, default=2, help="policy episodes the states are taken from")
    parser.add_argument("--states", type=int, default=32, help="states per episode")
    parser.add_argument("--follow", type=int, default=300, help="policy steps after the decision's first action")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoints", type=Path, default=None)
    parser.add_argument(
        "--terminal-action",
        choices=["plan", "policy"],
        default=None,
        help="plan with this terminal_action instead of the agent's own (a variant; its files get a suffix)",
    )
    parser.add_argument(
        "--buffer",
        type=Path,
        default=None,
        help="a replay buffer of the run (e.g. its latest checkpoint's .pkl): also check the terminations of the "
        "model's next states against the real ones on its transitions up to each snapshot",
    )
    parser.add_argument("--gait-episodes", type=int, default=3, help="policy episodes for the gait check (0: none)")
    parser.add_argument("--horizon", type=int, default=None, help="plan with this H instead of the agent's (a variant)")
    parser.add_argument(
        "--entropy-bonus",
        choices=["on", "off"],
        default=None,
        help="plan with the objective's -alpha log pi bonus on or off instead of the agent's own (a variant)",
    )
    parser.add_argument(
        "--paired-episodes",
        type=int,
        default=0,
        help="also play this many whole episodes per snapshot with the policy alone and with the planner, paired by "
        "seed (minutes each with the paper's D3P)",
    )
    parser.add_argument(
        "--paired-only",
        action="store_true",
        help="only the paired episodes (--paired-episodes), added to <stem>_paired.csv; the other outputs are kept",
    )
    parser.add_argument(
        "--gait-only",
        action="store_true",
        help="only the gait check (--gait-episodes policy episodes per snapshot, any arm), written to <stem>_gait.csv",
    )
    parser.add_argument(
        "--flip-rescue",
        default="",
        help="with --gait-only: for each gait episode that turns over, replay from these many steps before the flip "
        "(comma-separated) with the policy, the planner and the policy plus noise of the planner's size",
    )
    parser.add_argument("--flip-after", type=int, default=100, help="steps played after the flip's step")
    parser.add_argument("--flip-noise", type=int, default=10, help="noise draws per flip and lead")
    parser.add_argument(
        "--flip-angle", type=float, default=math.pi / 2, help="the tilt (rad, either way) that counts as turned over"
    )
    args = parser.parse_args()
    if args.flip_rescue and not args.gait_only:
        parser.error("--flip-rescue goes with --gait-only")
    if args.paired_only and args.paired_episodes < 1:
        parser.error("--paired-only needs --paired-episodes N (N >= 1)")
    if args.gait_only and (args.gait_episodes < 1 or args.paired_only):
        parser.error("--gait-only needs --gait-episodes N (N >= 1) and no --paired-only")
    th.set_num_threads(args.threads)
    checkpoints = args.checkpoints or default_checkpoints()
    rows: list[dict[str, Any]] = []
    terminations: list[dict[str, Any]] = []
    gaits: list[dict[str, Any]] = []
    paired: list[dict[str, Any]] = []
    buffer = None
    if args.buffer is not None:
        from stable_baselines3.common.save_util import load_from_pkl

        buffer = load_from_pkl(args.buffer)
    max_improvement = math.nan
    steps = [int(s) for s in args.steps.split(",")]
    paths = [snapshot_path(checkpoints, args.env, args.run, step) for step in steps]
    for path, step in zip(paths, steps):
        if not path.exists():
            raise SystemExit(f"no snapshot {path}: run the study to {step} steps first (benchmarks/study.py)")
    if args.gait_only:
        gait_only(args, steps, paths)
        return
    from benchmarks.arms import arm_of

    if arm_of(args.run) in ("sac", "crossq"):
        critic_only(args, steps, paths)
        return
    variant = PlannerVariant(args.terminal_action, args.horizon, args.entropy_bonus)
    for path, step in zip(paths, steps):
        agent = POMP.load(path, device="cpu")
        attach_study_planner(agent, args.env)
        variant.apply(agent)
        max_improvement = float(getattr(agent.policy.planner.planner, "max_improvement", math.nan))
        start = time.perf_counter()
        if args.paired_only:
            paired += paired_returns(agent, args.env, step, args.paired_episodes, args.seed)
            print(f"{args.run} at {step}: {len(paired)} paired episodes so far ({time.perf_counter() - start:.0f} s)")
            continue
        rows += diagnose_snapshot(agent, args.env, step, args.episodes, args.states, args.follow, args.seed)
        if buffer is not None:
            terminations += termination_check(agent, step, buffer)
        gaits += gait_check(agent, args.env, step, args.gait_episodes, args.seed)
        paired += paired_returns(agent, args.env, step, args.paired_episodes, args.seed)
        print(f"{args.run} at {step}: {len(rows)} rows so far ({time.perf_counter() - start:.0f} s)", flush=True)
    suffix = variant.suffix
    stem = RESULTS / f"learning_diagnose_{args.env}_{args.run}{suffix}"
    if args.paired_only:
        write_paired(stem, paired)
        write_machine_file(args, f"{suffix}_paired")
        return
    write_rows(stem.with_suffix(".csv"), rows)
    summary = summarise(rows, max_improvement)
    write_rows(Path(f"{stem}_summary.csv"), summary)
    write_gaits(stem, gaits)
    write_paired(stem, paired)
    if terminations:
        write_rows(Path(f"{stem}_termination.csv"), terminations)
        for r in terminations:
            print(
                f"{r['step']:>6} terminations from {r['next_state']:26s} caught {r['caught']:.3f} of "
                f"{r['real_terminations']}, false alarms {r['false_alarms']:.4f} of {r['transitions']} transitions"
            )
    plot(summary, stem.with_suffix(".png"), f"{args.env} {args.run}: model, critic and D3P against the real env")
    write_machine_file(args, suffix)
    for r in summary:
        print(
            f"{r['step']:>6} {r['plan']:9s} err1 {r['state_err_1_mean_abs']:.3f} "
            f"err2 {r.get('state_err_2_mean_abs', math.nan):.3f} rerr0 {r['reward_err_0_mean_abs']:.3f} | "
            f"gain model {r['model_J_gain_mean']:+.3f} real {r['real_J_gain_mean']:+.3f} "
            f"(rewards {r['model_rewards_part_gain_mean']:+.3f} / {r['real_rewards_part_gain_mean']:+.3f}) "
            f"G {r['G_first_gain_mean']:+.3f} (real>0 {r['real_J_gain_positive_frac']:.2f}) | "
            f"claimed {r['claimed_improvement_mean']:+.3f} Delta {r['step_size_mean']:.2f} "
            f"(at max {r['step_size_at_max_frac']:.2f}) cons {r['conservative_term_mean']:+.3f} | "
            f"G {r['G_first_mean']:.1f} Q-G {r['critic_bias_mean']:+.1f} | corr claimed~real "
            f"{r['corr_claimed_real_J']:+.2f} claimed~G {r['corr_claimed_G_first']:+.2f}"
        )


if __name__ == "__main__":
    main()
