"""benchmarks/learning_diagnose.py (and the real-env replay it shares with offline_planning.py, in
benchmarks/common.py): its measurements of a POMP snapshot against the real env are exact."""

import csv
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from settings import TINY_POMP_KWARGS

from benchmarks import common
from benchmarks import learning_diagnose as diag
from sb3_pomp import POMP, DecisionSettings

ENV = "Hopper-v5"


@pytest.fixture(scope="module")
def agent():
    """A briefly trained POMP agent (its model fitted) that plans with a small D3P."""
    model = POMP(
        "MlpPolicy",
        ENV,
        seed=0,
        planner="d3p",
        planner_kwargs=dict(n_iterations=2, n_step_sizes=4),
        **{**TINY_POMP_KWARGS, "policy_kwargs": dict(net_arch=[32, 32])},
    )
    model.learn(260)
    assert model.policy.dynamics.is_fitted
    return model


def policy_episode(agent, seed: int):
    """The policy's own deterministic episode: (qpos, qvel) before each step, its actions, rewards, next obs."""
    env = gym.make(ENV)
    obs, _ = env.reset(seed=seed)
    record, done = [], False
    while not done:
        qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
        with th.no_grad():
            a = agent.policy.actor(th.as_tensor(obs, dtype=th.float32)[None], deterministic=True).numpy()[0]
        obs, r, terminated, truncated, _ = env.step(agent.policy.unscale_action(np.clip(a, -1, 1)))
        record.append((qpos, qvel, a, float(r), obs.copy(), terminated))
        done = terminated or truncated
    env.close()
    return record


def test_open_loop_from_a_reset_state_retraces_the_episode_exactly(agent):
    """
    Resetting MuJoCo to a visited state and replaying the episode's actions gives its states and rewards (up to
    rounding: the solver's warm start is not part of ``set_state``, about 1e-17 here).
    """
    record = policy_episode(agent, seed=5)
    assert len(record) >= 4
    env = gym.make(ENV)
    k = len(record) // 2 - 1
    qpos, qvel = record[k][0], record[k][1]
    plan = np.stack([record[k + h][2] for h in range(3)])
    states, rewards, terminated = common.real_open_loop(env, qpos, qvel, plan, agent)
    assert len(states) == 2 and not terminated
    for h in range(2):
        np.testing.assert_allclose(states[h], record[k + h][4], rtol=1e-9, atol=1e-12)
        assert rewards[h] == pytest.approx(record[k + h][3], rel=1e-9, abs=1e-12)


def test_a_plans_real_objective_values_the_state_before_its_last_action(agent):
    """
    ``real_plan``: the plan's H-1 real rewards, then the terminal value at the real state reached before its last
    action, which is the episode's own state there (and nothing past a termination).
    """
    record = policy_episode(agent, seed=5)
    env, gamma = gym.make(ENV), float(agent.gamma)
    k = len(record) // 2 - 1
    plan = np.stack([record[k + h][2] for h in range(3)])
    seen = []

    def terminal_value(x, a):
        seen.append((x.numpy()[0], a.numpy()[0]))
        return (x.sum() + a.sum()).reshape(1, 1)

    obs_k = record[k - 1][4]
    real = common.real_plan(env, record[k][0], record[k][1], obs_k, plan, agent, terminal_value, gamma)
    assert not real.terminated and len(real.states) == 2
    ((x_last, a_last),) = seen
    np.testing.assert_allclose(x_last, record[k + 1][4].astype(np.float32), rtol=1e-6)
    np.testing.assert_array_equal(a_last, plan[-1])
    rewards = record[k][3] + gamma * record[k + 1][3]
    assert real.rewards_part == pytest.approx(rewards, rel=1e-9)
    tail = float(x_last.sum() + a_last.sum())
    assert real.objective == pytest.approx(rewards + gamma**2 * tail, rel=1e-6)
    # H = 1: the critic at the start state itself, no real step.
    one = common.real_plan(env, record[k][0], record[k][1], obs_k, plan[:1], agent, terminal_value, gamma)
    np.testing.assert_allclose(seen[-1][0], obs_k.astype(np.float32), rtol=1e-6)
    assert one.rewards_part == 0.0 and one.objective == pytest.approx(float(seen[-1][0].sum() + plan[0].sum()))
    # A plan that ends in the episode's fall: its rewards up to the fall, no terminal value.
    fall = next(i for i, step in enumerate(record) if step[5])
    start = max(0, fall - 1)
    plan = np.stack([record[i][2] for i in range(start, fall + 1)] + [record[fall][2]])
    n_seen = len(seen)
    real = common.real_plan(env, record[start][0], record[start][1], None, plan, agent, terminal_value, gamma)
    assert real.terminated and len(seen) == n_seen
    assert real.objective == pytest.approx(sum(gamma**t * record[start + t][3] for t in range(fall - start + 1)))


def test_a_decisions_real_return_is_the_policy_episodes_discounted_return(agent):
    """From the episode's first state, the first action then the policy is the episode's own discounted return."""
    record = policy_episode(agent, seed=6)
    assert record[-1][5], "the barely trained hopper falls within its episode"
    gamma = float(agent.gamma)
    expected = sum(gamma**t * step[3] for t, step in enumerate(record))
    env = gym.make(ENV)
    value = common.real_decision_return(env, record[0][0], record[0][1], record[0][2], agent, follow=1000, gamma=gamma)
    assert value == pytest.approx(expected, rel=1e-9, abs=1e-9)
    # Cut short, the rest of a live episode is valued by the critic, not dropped.
    short = common.real_decision_return(env, record[0][0], record[0][1], record[0][2], agent, follow=2, gamma=gamma)
    assert short != pytest.approx(sum(gamma**t * step[3] for t, step in enumerate(record[:2])))


def test_snapshot_rows_and_summary(agent):
    """One row per state and plan; the policy's plan is the baseline of every gain; D3P moves the first action."""
    rows = diag.diagnose_snapshot(agent, ENV, step=260, n_episodes=1, n_states=4, follow=5, seed=0)
    plans = [r["plan"] for r in rows]
    n = plans.count("policy")
    assert n >= 2 and plans.count("d3p_eval") == n and plans.count("d3p_train") == n
    for r in rows:
        assert r["state_err_1"] >= 0 and math.isfinite(r["model_J"]) and math.isfinite(r["G_first"])
        if r["plan"] == "policy":
            assert r["first_action_change"] == 0.0 and r["conservative_term"] == 0.0
    assert any(r["first_action_change"] > 1e-4 for r in rows if r["plan"] == "d3p_eval")
    # A second snapshot in the same table: each snapshot's gains are taken against its own policy plans only.
    later = diag.diagnose_snapshot(agent, ENV, step=261, n_episodes=1, n_states=3, follow=5, seed=1)
    summary = {(s["step"], s["plan"]): s for s in diag.summarise(rows + later, max_improvement=20.0)}
    assert summary[260, "policy"]["model_J_gain_mean"] == 0.0 and summary[260, "policy"]["G_first_gain_mean"] == 0.0
    assert summary[260, "d3p_eval"]["claimed_improvement_mean"] >= 0.0  # never worse than the proposal in the model
    for step, table in ((260, rows), (261, later)):
        base = {r["state"]: r for r in table if r["plan"] == "policy"}
        d3p = [r for r in table if r["plan"] == "d3p_eval"]
        gains = np.array([r["real_J"] - base[r["state"]]["real_J"] for r in d3p])
        values = np.array([r["G_first"] - base[r["state"]]["G_first"] for r in d3p])
        s = summary[step, "d3p_eval"]
        assert s["n_states"] == len(d3p)
        assert s["real_J_gain_positive_frac"] == pytest.approx(float((gains > 0).mean()))
        assert s["G_first_gain_mean"] == pytest.approx(float(values.mean()))
        assert s["G_first_gain_se"] == pytest.approx(float(values.std(ddof=1) / np.sqrt(len(values))))


def test_termination_check_is_exact_on_real_next_states(agent):
    """On the agent's own transitions the termination function applied to the real next states is the env's."""
    rows = {r["next_state"]: r for r in diag.termination_check(agent, 260, agent.replay_buffer)}
    real = rows["real_next_state"]
    assert real["transitions"] == 260 and real["real_terminations"] >= 1  # the barely trained hopper falls
    assert real["caught"] == 1.0 and real["false_alarms"] == 0.0
    assert 0.0 <= rows["model_elite_mean"]["caught"] <= 1.0 and set(rows) == set(diag.TERMINATION_SOURCES)


def test_critic_check_of_a_model_free_agent():
    """An SB3 SAC snapshot gets the critic's bias: min Q at the policy's action against its real value there."""
    from stable_baselines3 import SAC

    sac = SAC("MlpPolicy", ENV, seed=0, learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[32, 32]))
    sac.learn(120)
    rows = diag.critic_check(sac, ENV, step=120, n_episodes=1, n_states=3, follow=5, seed=0)
    assert 2 <= len(rows) <= 3
    for r in rows:
        assert r["critic_bias"] == pytest.approx(r["critic_Q"] - r["G"]) and math.isfinite(r["G"])


def test_gait_check_measures_the_policy_alone(agent):
    """Return, length and forward distance of the policy's own episodes, the planner detached meanwhile."""
    record = policy_episode(agent, seed=6)
    (row,) = diag.gait_check(agent, ENV, step=260, n_episodes=1, seed=6)
    assert row["length"] == len(record) and row["episode_return"] == pytest.approx(sum(r[3] for r in record))
    assert math.isfinite(row["distance"]) and agent.policy.planner is not None
    # Hopper ends long before it turns over (|pitch| > 0.2 terminates): its pitch qpos[2] never passes pi/2.
    assert max(abs(r[0][2]) for r in record) < np.pi / 2
    assert (row["upside_down"], row["first_upside_down"]) == (0.0, -1)


def test_upside_down_is_the_share_of_steps_past_a_quarter_turn_either_way():
    """cos(pitch) < 0: a torso turned by more than pi/2, forwards or backwards, any number of turns."""
    pitch = np.array([0.0, 1.5, 1.6, np.pi, -1.6, -1.5, 2 * np.pi, 3 * np.pi, -3 * np.pi + 0.1])
    share, first = diag.upside_down(pitch)
    assert share == pytest.approx(5 / 9) and first == 2
    assert diag.upside_down(np.array([0.3, -1.2, 2 * np.pi - 1.0])) == (0.0, -1)
    assert diag.upside_down(np.array([])) == (0.0, -1)


def test_gait_only_plays_the_snapshots_of_any_arm(agent, tmp_path, monkeypatch):
    """--gait-only: the gait rows of each snapshot, for a POMP and a SAC snapshot, and its own machine file."""
    import json
    import sys

    from stable_baselines3 import SAC

    monkeypatch.setattr(diag, "RESULTS", tmp_path)
    _saved(agent, tmp_path / "Hopper-v5_pomp_0_260_steps.zip")
    sac = SAC("MlpPolicy", ENV, seed=0, learning_starts=50, policy_kwargs=dict(net_arch=[16]))
    sac.learn(60)
    _saved(sac, tmp_path / "Hopper-v5_sac_0_60_steps.zip")
    for run, step in (("pomp_0", 260), ("sac_0", 60)):
        argv = ["learning_diagnose", "--run", run, "--steps", str(step), "--checkpoints", str(tmp_path)]
        monkeypatch.setattr(sys, "argv", [*argv, "--gait-episodes", "2", "--gait-only", "--study", "none"])
        diag.main()
        with open(tmp_path / f"learning_diagnose_Hopper-v5_{run}_gait.csv") as f:
            rows = list(csv.DictReader(f))
        assert [(int(r["step"]), int(r["episode"])) for r in rows] == [(step, 0), (step, 1)]
        loaded = (POMP if run.startswith("pomp") else SAC).load(tmp_path / f"Hopper-v5_{run}_{step}_steps.zip")
        (again,) = diag.gait_check(loaded, ENV, step, n_episodes=1, seed=100)
        assert float(rows[0]["episode_return"]) == pytest.approx(again["episode_return"])
        machine = json.loads((tmp_path / f"learning_diagnose_Hopper-v5_{run}_gait_machine.json").read_text())
        assert machine["run"] == run
    assert not (tmp_path / "learning_diagnose_Hopper-v5_pomp_0.csv").exists()  # no planner diagnosis ran
    # --flip-rescue: each gait episode that tilts past --flip-angle, replayed from 2 steps before.
    argv = ["learning_diagnose", "--run", "pomp_0", "--steps", "260", "--checkpoints", str(tmp_path), "--study", "x"]
    flips = ["--gait-episodes", "2", "--gait-only", "--flip-rescue", "2", "--flip-angle", "0.05", "--flip-noise", "1"]
    monkeypatch.setattr(sys, "argv", [*argv, *flips, "--flip-after", "3"])
    diag.main()
    with open(tmp_path / "learning_diagnose_Hopper-v5_pomp_0_flip_rescue.csv") as f:
        rescued = list(csv.DictReader(f))
    assert sorted({int(r["seed"]) for r in rescued}) == [100, 101] and len(rescued) == 2 * 3
    assert (tmp_path / "learning_diagnose_Hopper-v5_pomp_0_flip_rescue_machine.json").exists()
    with open(tmp_path / "learning_diagnose_Hopper-v5_pomp_0_flip_rescue_summary.csv") as f:
        (per_lead,) = list(csv.DictReader(f))
    assert (per_lead["lead"], per_lead["flips"], per_lead["noise_played"]) == ("2", "2", "2")


def test_flip_rescue_replays_the_states_before_the_policy_tilts(agent):
    """
    From 3 steps before the policy's episode first tilts past the angle (0.05 rad here: Hopper ends long before
    it turns over), the policy retraces the tilt; the planner plays its own actions, which differ from the
    policy's by ``action_change``; the noise draws are the policy plus noise of that size, reproducible.
    """
    angle = 0.05
    rows = diag.flip_rescue(agent, ENV, step=260, seed=6, leads=[3, 10_000], after=4, n_noise=2, angle=angle)
    record = policy_episode(agent, seed=6)
    flip = diag.upside_down(np.array([r[0][2] for r in record]), angle)[1]
    assert flip >= 3
    assert [(r["kind"], r["draw"]) for r in rows] == [("policy", 0), ("planner", 0), ("noise", 0), ("noise", 1)]
    assert all(r["flip_step"] == flip and r["lead"] == 3 and r["seed"] == 6 for r in rows)  # lead 10000 > flip
    policy, planner, *noise = rows
    assert policy["turned_over"] and policy["first_upside_down"] == 3
    replayed = record[flip - 3 : flip - 3 + policy["steps"]]
    assert policy["segment_return"] == pytest.approx(sum(r[3] for r in replayed), rel=1e-6)
    assert policy["steps"] == min(7, len(record) - (flip - 3))
    assert planner["action_change"] > 0 and planner["segment_return"] != pytest.approx(policy["segment_return"])
    assert noise[0]["segment_return"] != pytest.approx(noise[1]["segment_return"])
    again = diag.flip_rescue(agent, ENV, step=260, seed=6, leads=[3], after=4, n_noise=2, angle=angle)
    assert [r["segment_return"] for r in again] == pytest.approx([r["segment_return"] for r in rows])
    assert diag.flip_rescue(agent, ENV, step=260, seed=6, leads=[3], after=4, n_noise=2) == []  # never upside down
    # The per-lead counts, from the rows as played and as read back from a CSV (strings).
    (summary,) = diag.rescue_summary(rows + again)
    assert (summary["lead"], summary["flips"], summary["policy_turned_over"], summary["noise_played"]) == (3, 2, 2, 4)
    assert summary["planner_turned_over"] == 2 * planner["turned_over"]
    assert summary["noise_turned_over"] == 2 * sum(r["turned_over"] for r in noise)
    assert summary["noise_return"] == pytest.approx(np.mean([r["segment_return"] for r in noise]))
    as_read = [{k: str(v) for k, v in r.items()} for r in rows]
    assert diag.rescue_summary(as_read)[0]["policy_turned_over"] == 1


def test_paired_returns_play_the_same_seeds_with_and_without_the_planner(agent, tmp_path):
    """The policy-alone episode is the policy's own; the planned one is what predict (with D3P) plays."""
    (row,) = diag.paired_returns(agent, ENV, step=260, n_episodes=1, seed=7)
    record = policy_episode(agent, seed=row["seed"])
    assert row["policy_length"] == len(record)
    assert row["policy_return"] == pytest.approx(sum(r[3] for r in record))
    env = gym.make(ENV)
    planned = diag.record_episode(agent, env, row["seed"])  # the planner is attached: POMP's decision rule
    env.close()
    assert row["planned_length"] == len(planned.states)
    assert row["planned_return"] == pytest.approx(planned.total_return)
    assert row["planned_return"] != pytest.approx(row["policy_return"], abs=1e-9)  # D3P changed the actions
    assert row["gain"] == pytest.approx(row["planned_return"] - row["policy_return"])
    assert row["planned_upside_down"] == diag.upside_down(np.array([q[2] for _, q, _ in planned.states]))[0]
    assert row["policy_upside_down"] == diag.upside_down(np.array([r[0][2] for r in record]))[0]
    assert agent.policy.planner is not None

    # Snapshots and episodes added a call at a time: a row replaces the one of the same snapshot and seed.
    stem = tmp_path / "diag"
    seed = row["seed"]
    diag.write_paired(stem, [dict(row, step=10_000), dict(row, step=10_000, episode=1, seed=seed + 1)])
    diag.write_paired(stem, [dict(row, step=20_000)])
    diag.write_paired(stem, [dict(row, step=10_000, gain=5.0)])
    diag.write_paired(stem, [dict(row, step=10_000, episode=0, seed=seed + 5, gain=7.0)])  # another --seed
    with open(f"{stem}_paired.csv") as f:
        kept = [(int(r["step"]), int(r["seed"]), float(r["gain"])) for r in csv.DictReader(f)]
    first = pytest.approx(row["gain"])
    assert kept == [(10_000, seed, 5.0), (10_000, seed + 1, first), (10_000, seed + 5, 7.0), (20_000, seed, first)]
    # A file written before a column existed takes rows that have it: the old rows keep it empty.
    older = {k: v for k, v in row.items() if not k.endswith("upside_down")}
    diag.write_paired(tmp_path / "old", [dict(older, step=10_000)])
    diag.write_paired(tmp_path / "old", [dict(row, step=20_000)])
    with open(tmp_path / "old_paired.csv") as f:
        both = list(csv.DictReader(f))
    assert [(r["step"], r["planned_upside_down"]) for r in both] == [
        ("10000", ""),
        ("20000", str(row["planned_upside_down"])),
    ]
    assert diag.turned_over(both[:1]) == ""
    flipped = dict(row, policy_upside_down=0.4, planned_upside_down=0.0)
    assert diag.turned_over([*both, flipped]) == "; upside down: policy in 1, planner in 0 of 2"


def test_entropy_bonus_variant_replans_with_the_authors_objective(agent, tmp_path):
    """``--entropy-bonus on`` re-attaches D3P with ``-alpha log pi`` in both modes (the authors' objective), ``off``
    with none: the evaluation plans move with ``on`` only (the default has no bonus there), files get a suffix."""
    agent.save(tmp_path / "agent.zip")
    variant = POMP.load(tmp_path / "agent.zip", device="cpu")
    assert variant.policy.planner.rule.settings.entropy_bonus == "collection"
    obs = th.as_tensor(np.stack([s[0] for s in diag.visited_states(agent, ENV, 1, 4, seed=3)]), dtype=th.float32)
    plain = diag.plain_problem(variant)
    before = diag.plans(variant, obs, seed=0, plain=plain)["d3p_eval"][0]
    plans = {}
    for mode, expected in (("on", "always"), ("off", "never")):
        diag.PlannerVariant(entropy_bonus=mode).apply(variant)
        settings = variant.policy.planner.rule.settings
        assert settings.entropy_bonus == expected
        assert settings.conservative_coef == agent.policy.planner.rule.settings.conservative_coef
        plans[mode] = diag.plans(variant, obs, seed=0, plain=diag.plain_problem(variant))["d3p_eval"][0]
    assert not th.allclose(before, plans["on"])
    th.testing.assert_close(before, plans["off"])
    assert diag.PlannerVariant(entropy_bonus="off").suffix == "_entropy_off"
    assert diag.PlannerVariant("policy", 6, "on").suffix == "_terminal_policy_H6_entropy_on"
    assert diag.PlannerVariant().suffix == ""


def test_a_maac_snapshot_gets_the_study_planner_with_the_bonus_mode_it_was_saved_with(agent, tmp_path):
    maac = POMP.load(_saved(agent, tmp_path / "pomp.zip"), device="cpu")
    maac.set_planner(None)
    for mode in ("collection", "always"):  # "always": as MAAC runs saved before the modes load (test_saved_formats)
        maac.decision = DecisionSettings(entropy_bonus=mode)
        snapshot = POMP.load(_saved(maac, tmp_path / "maac.zip"), device="cpu")
        assert snapshot.policy.planner is None
        diag.attach_study_planner(snapshot, ENV)
        settings = snapshot.policy.planner.rule.settings
        assert settings.entropy_bonus == mode
        assert snapshot.policy.planner.planner.n_step_sizes == 64  # pomp.yml's D3P for Hopper (the paper's)
    own = agent.policy.planner
    diag.attach_study_planner(agent, ENV)
    assert agent.policy.planner is own


def _saved(model, path):
    model.save(path)
    return path


def test_machine_file_is_named_after_env_and_run(tmp_path, monkeypatch):
    """Two envs' diagnoses of a run with the same name (pomp_0) keep separate machine files."""
    import argparse
    import json

    monkeypatch.setattr(diag, "RESULTS", tmp_path)
    for env in ("Hopper-v5", "HalfCheetah-v5"):
        diag.write_machine_file(argparse.Namespace(env=env, run="pomp_0", steps="10000", study="x"), "_paired")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "learning_diagnose_HalfCheetah-v5_pomp_0_paired_machine.json",
        "learning_diagnose_Hopper-v5_pomp_0_paired_machine.json",
    ]
    assert json.loads((tmp_path / names[0]).read_text())["run"] == "pomp_0"
    # A paired file gathers episodes over calls; its machine file lists every call.
    diag.write_machine_file(argparse.Namespace(env="Hopper-v5", run="pomp_0", steps="20000", study="x"), "_paired")
    calls = json.loads((tmp_path / names[1]).read_text())["calls"]
    assert [c["arguments"].count("'steps': '10000'") for c in calls] == [1, 0]
    assert [c["arguments"].count("'steps': '20000'") for c in calls] == [0, 1]
