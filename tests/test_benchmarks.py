"""The benchmarks' own bookkeeping: a stopped refit chain resumes bit for bit, speed_scale merges its rows."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from benchmarks import refit, speed_scale
from sb3_pomp.buffers import RealBufferView

SIZES = [5500, 6000]  # the chain's first fit is on 5000 transitions, then one refit every 250


@pytest.fixture(scope="module")
def hopper_transitions():
    """6000 + the 5000 future transitions the chain scores on: random actions on the real Hopper-v5."""
    env = gym.make("Hopper-v5")
    n = SIZES[-1] + refit.N_FUTURE
    buffer = ReplayBuffer(n, env.observation_space, env.action_space, device="cpu", n_envs=1)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs[None], next_obs[None], action[None], np.array([reward]), np.array([terminated]), [{}])
        obs = env.reset()[0] if terminated or truncated else next_obs
    return RealBufferView(buffer, th.device("cpu")).all()


def _chain(data, sizes, out, monkeypatch, tmp_path):
    monkeypatch.setattr(refit, "RESULTS", tmp_path)  # the chain's checkpoints go under the test's folder
    th.manual_seed(0)
    refit.run_chain(data, dict(refit.QUICK), sizes, refits=2, steps=20, out=out, checkpoint_every=1)
    with out.open() as f:
        return list(csv.DictReader(f))


def test_a_stopped_refit_chain_resumes_bit_for_bit_and_writes_no_row_twice(
    hopper_transitions, tmp_path, monkeypatch, capsys
):
    whole = _chain(hopper_transitions, SIZES, tmp_path / "whole" / "refit.csv", monkeypatch, tmp_path / "whole")
    assert [(r["size"], r["refit"]) for r in whole] == [("5500", "1"), ("5500", "2"), ("6000", "1"), ("6000", "2")]
    pieces = tmp_path / "pieces" / "refit.csv"
    _chain(hopper_transitions, SIZES[:1], pieces, monkeypatch, tmp_path / "pieces")  # stopped after 5500
    capsys.readouterr()
    resumed = _chain(hopper_transitions, SIZES, pieces, monkeypatch, tmp_path / "pieces")
    assert "resumed after 5500 transitions" in capsys.readouterr().out  # from the checkpoint, not from scratch
    again = _chain(hopper_transitions, SIZES, pieces, monkeypatch, tmp_path / "pieces")  # nothing left to do
    keys = ("size", "refit", "n_transitions", "gradient_steps", "holdout_mse", "future_mse")
    assert [[r[k] for k in keys] for r in resumed] == [[r[k] for k in keys] for r in whole]
    assert len(again) == len(whole)


def test_speed_scale_merges_rows_by_buffer_and_contender(tmp_path):
    path = tmp_path / "speed.csv"

    def row(buffer, contender, step_ms):
        values = dict(sac_step_ms=10.0, ratio_all_in=step_ms / 10, refit_s=1.0, refit_epochs=5, rollouts_ms=1.0)
        return dict(buffer=buffer, contender=contender, step_ms=step_ms, **values)

    speed_scale.merge_rows(path, [row(20000, "compiled", 150.0), row(20000, "eager", 200.0)])
    speed_scale.merge_rows(path, [row(100000, "eager", 210.0)])
    speed_scale.merge_rows(path, [row(20000, "eager", 190.0), row(20000, "compiled_update_flat250", 140.0)])
    with path.open() as f:
        rows = [(int(r["buffer"]), r["contender"], float(r["step_ms"])) for r in csv.DictReader(f)]
    assert rows == [
        (20000, "eager", 190.0),  # replaced, and in the order of speed_scale.CONTENDERS
        (20000, "compiled", 150.0),
        (20000, "compiled_update_flat250", 140.0),
        (100000, "eager", 210.0),
    ]


def test_machine_info_names_this_checkouts_commit_from_any_working_directory(tmp_path, monkeypatch):
    import subprocess
    from pathlib import Path

    from benchmarks.common import machine_info

    repo = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=repo, text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    monkeypatch.chdir(tmp_path)  # not a git repository: the benchmarks are run from /tmp with PYTHONPATH too
    assert machine_info()["commit"].split("+")[0] == head


def test_machine_info_names_the_commit_the_process_loaded_after_the_checkout_moves(tmp_path):
    """A benchmark that ran while the checkout moved on records the code it loaded, and the move."""
    import json
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if shutil.which("git") is None:
        pytest.skip("no git")
    repo = tmp_path / "checkout"
    (repo / "benchmarks").mkdir(parents=True)
    shutil.copy(Path(__file__).resolve().parent.parent / "benchmarks" / "common.py", repo / "benchmarks")
    (repo / "benchmarks" / "__init__.py").write_text("")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "add", "."], cwd=repo, check=True)
    subprocess.run([*git, "commit", "-qm", "first"], cwd=repo, check=True)
    first = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=repo, text=True).strip()
    script = (
        "import json, subprocess, sys; sys.path.insert(0, sys.argv[1]); import benchmarks.common as c; "
        f"subprocess.run({git!r} + ['commit', '-q', '--allow-empty', '-m', 'second'], cwd=sys.argv[1], check=True); "
        "print(json.dumps(c.machine_info()))"
    )
    info = json.loads(subprocess.check_output([sys.executable, "-c", script, str(repo)], cwd=tmp_path, text=True))
    second = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=repo, text=True).strip()
    assert second != first
    assert info["commit"] == first and info["checkout_commit_when_written"] == second


def test_refit_score_runs_the_demo_agent_with_the_asked_score_and_logs_each_refit():
    from benchmarks import refit_score

    row, refits = refit_score.run_one("mse", seed=0, steps=560, n_episodes=1, compile_updates=False)
    assert row["metric"] == "mse" and row["n_refits"] == len(refits) == 1 and refits[0]["timestep"] == 502
    # MBPO's patience: more than 5 epochs without progress, so at least 7 epochs; the values are the refit's own.
    assert refits[0]["model/epochs"] >= 7 and refits[0]["model/holdout_loss"] == row["first_refit_holdout_nll"]
    assert 0 <= row["policy_mean"] <= 300


def test_critic_targets_sets_hoppers_state_from_its_observation_exactly():
    """What benchmarks/critic_targets.py's real targets rest on: stepping from a state set from an observation
    (x = 0) gives the observation, reward and termination the env gave from the state it came from."""
    from benchmarks.critic_targets import measure, set_planar_state

    env_id = "Hopper-v5"
    with pytest.raises(ValueError, match="Hopper only"):
        measure(None, "Walker2d-v5", 10, seed=0)  # its contact solver's warm start is not in the observation
    env, copy = gym.make(env_id), gym.make(env_id)
    obs, _ = env.reset(seed=0)
    copy.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(30):
        action = rng.uniform(-1, 1, env.action_space.shape)
        set_planar_state(copy, obs.astype(np.float64))
        expected = env.step(action)
        got = copy.unwrapped.step(action)
        np.testing.assert_allclose(got[0], expected[0], rtol=0, atol=1e-9)
        assert got[1] == pytest.approx(expected[1], abs=1e-9) and got[2] == expected[2]
        if expected[2]:
            break
        obs = expected[0]


def test_critic_targets_measures_a_pomp_agents_gaps_on_its_own_recent_states():
    from settings import TINY_POMP_KWARGS

    from benchmarks.critic_targets import COLUMNS, measure
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(300)
    row = measure(model, "Hopper-v5", 200, seed=0)
    assert set(row) == set(COLUMNS) - {"run", "timestep"} and 0 < row["n_states"] <= 200
    assert all(np.isfinite(v) for v in row.values())
    # The rule applies to the model's and the env's next states alike: over 200 states they rarely disagree.
    assert abs(row["done_model"] - row["done_real"]) < 0.05
    assert row["implied_bias"] == pytest.approx(row["target_gap"] / (1 - model.gamma))


def test_critic_targets_along_episodes_bins_every_step_and_the_fall_step_has_no_tail():
    from settings import TINY_POMP_KWARGS

    from benchmarks.critic_targets import along_episodes
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(200)  # an untrained policy: every episode falls within a few dozen steps
    rows = {row["steps_before_fall"]: row for row in along_episodes(model, "Hopper-v5", 3, seed=0)}
    assert rows["0"]["n_states"] == 3 and "100+" not in rows  # three falls, none after 100 steps
    # At the fall the soft return is the reward and the target has no tail: the bias is the residual.
    assert rows["0"]["bias"] == pytest.approx(rows["0"]["residual"], abs=1e-4)
    assert len({row["return_mean"] for row in rows.values()}) == 1


def test_collected_episodes_splits_a_buffer_into_its_episodes_by_window():
    """Three episodes (a termination, a truncation, a termination) and an unfinished one, in windows of 5 steps."""
    from benchmarks.collected_episodes import episode_windows, forward_speed_index

    env = gym.make("Hopper-v5")
    speed = forward_speed_index("Hopper-v5")
    assert speed == 5  # Hopper-v5's observation: qpos[1:] (5 values), then qvel, whose first is the forward speed
    buffer = ReplayBuffer(20, env.observation_space, env.action_space, device="cpu", n_envs=1)
    # (length, reward per step, forward speed, how it ends): steps 0-3, 4-6, 7-8, then 9-10 unfinished.
    for length, reward, velocity, end in (
        (4, 1.0, 2.0, "terminated"),
        (3, 2.0, 1.0, "truncated"),
        (2, 3.0, 3.0, "terminated"),
        (2, 5.0, 9.0, None),
    ):
        for t in range(length):
            obs = np.zeros((1, 11), dtype=np.float32)
            obs[0, speed] = velocity
            last = t == length - 1 and end is not None
            infos = [{"TimeLimit.truncated": last and end == "truncated"}]
            buffer.add(obs, obs, np.zeros((1, 3)), np.array([reward]), np.array([last]), infos)
    rows = episode_windows(buffer, speed, window=5, run="r")
    assert [(r["window_start"], r["n_episodes"]) for r in rows] == [(0, 2), (5, 1)]  # the unfinished one left out
    first, second = rows
    assert (first["length_median"], first["length_max"], first["return_median"], first["return_max"]) == (
        3.5,
        4,
        5.0,
        6.0,
    )
    assert (first["speed_median"], first["speed_max"], first["terminated_share"]) == (1.5, 2.0, 0.5)
    assert (second["length_median"], second["return_max"], second["speed_median"], second["terminated_share"]) == (
        2.0,
        6.0,
        3.0,
        1.0,
    )
    buffer.full = True
    with pytest.raises(ValueError, match="has not wrapped"):
        episode_windows(buffer, speed)
    with pytest.raises(ValueError, match="no forward speed index"):
        forward_speed_index("InvertedPendulum-v5")


def test_fall_foresight_counts_the_falls_the_rule_calls_on_the_models_rollouts():
    from settings import TINY_POMP_KWARGS

    from benchmarks.collected_episodes import fall_foresight
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(200)  # an untrained policy: every episode falls within a few dozen steps
    rows = fall_foresight(model, "Hopper-v5", 3, horizon=4)
    assert [r["k"] for r in rows] == [1, 2, 3, 4] and all(r["falls"] == 3 for r in rows)
    assert all(0 <= r["foreseen"] <= 3 for r in rows) and rows[0]["episode_length_mean"] < 100
    # Every state with k real steps after it is a fall start or a quiet one: sum(length - k + 1) over the episodes.
    total = 3 * rows[0]["episode_length_mean"]
    assert all(r["falls"] + r["non_falls"] == round(total) - 3 * (r["k"] - 1) for r in rows)
    assert all(0 <= r["false_alarms"] <= r["non_falls"] for r in rows)

    def always(obs, act, next_obs):
        return th.ones(obs.shape[0], dtype=th.bool)

    def never(obs, act, next_obs):
        return th.zeros(obs.shape[0], dtype=th.bool)

    rows = fall_foresight(model, "Hopper-v5", 3, horizon=4, termination_fn=always)
    assert all(r["foreseen"] == 3 and r["false_alarms"] == r["non_falls"] > 0 for r in rows)
    rows = fall_foresight(model, "Hopper-v5", 3, horizon=4, termination_fn=never)
    assert all(r["foreseen"] == 0 and r["false_alarms"] == 0 for r in rows)


def test_foresight_of_a_refit_from_scratch_scores_the_same_episodes_and_restores_the_agents_model():
    from settings import TINY_POMP_KWARGS

    from benchmarks.collected_episodes import foresight_of_models, refit_from_scratch
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(200)
    before = {k: v.clone() for k, v in model.dynamics.state_dict().items()}
    rows = foresight_of_models(model, "Hopper-v5", 2, 3, ["nll", "mse-bootstrap"])
    assert [(r["model"], r["k"]) for r in rows] == [
        (m, k) for m in ("own", "refit-nll", "refit-mse-bootstrap") for k in (1, 2, 3)
    ]
    own = {r["k"]: r for r in rows if r["model"] == "own"}
    for r in rows:  # the same episodes: the same falls and quiet states for every model
        assert (r["falls"], r["non_falls"], r["episode_return_mean"]) == (
            own[r["k"]]["falls"],
            own[r["k"]]["non_falls"],
            own[r["k"]]["episode_return_mean"],
        )
    assert all(th.equal(v, model.dynamics.state_dict()[k]) for k, v in before.items())
    state, info = refit_from_scratch(model, "mse-bootstrap")
    assert info.improved and info.epochs >= 1 and info.n_train + info.n_holdout == model.replay_buffer.size()
    assert not all(th.equal(state[k], before[k]) for k in before if k.startswith("hidden_layers"))


def test_planned_snapshots_plays_the_same_seeds_with_and_without_the_planner_and_resumes(tmp_path):
    from settings import TINY_POMP_KWARGS

    from benchmarks.planned_snapshots import COLUMNS, attach_planner, play_snapshot, summarise
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(200)
    kwargs = attach_planner(model, "Hopper-v5", {"n_iterations": 2, "n_step_sizes": 4})
    assert model.policy.planner is not None and kwargs["n_iterations"] == 2 and kwargs["max_improvement"] == 20.0
    assert attach_planner(model, "Hopper-v5", {"horizon": 5}, planner="cem") == {"planner": "cem", "horizon": 5}
    assert type(model.policy.planner.planner).__name__ == "CEMPlanner" and model.policy.planner.planner.horizon == 5
    attach_planner(model, "Hopper-v5", {"n_iterations": 2, "n_step_sizes": 4})
    assert type(model.policy.planner.planner).__name__ == "D3PPlanner"
    out = tmp_path / "planned.csv"
    rows = play_snapshot(model, "Hopper-v5", "tiny_0", 200, [5, 6], out)
    assert [(r["seed"], r["decision"]) for r in rows] == [(5, "policy"), (5, "planner"), (6, "policy"), (6, "planner")]
    assert model.policy.planner is not None  # the policy-alone episodes put the planner back
    planned = [r for r in rows if r["decision"] == "planner"]
    alone = [r for r in rows if r["decision"] == "policy"]
    # An untrained policy falls within a few dozen steps; the planner changes the actions, so the episodes differ.
    assert all(r["terminated"] == 1 and 0 < r["length"] < 200 for r in rows)
    # The speed is the torso's forward velocity: over an episode it adds up to the distance moved.
    dt = gym.make("Hopper-v5").unwrapped.dt
    assert all(r["speed"] * r["length"] * dt == pytest.approx(r["distance"], rel=0.1, abs=1e-3) for r in rows)
    assert [r["return"] for r in planned] != [r["return"] for r in alone]
    # Deterministic: the policy alone replays its episodes exactly.
    again = play_snapshot(model, "Hopper-v5", "tiny_0", 0, [5], tmp_path / "again.csv", decisions=("policy",))
    assert again[0]["return"] == alone[0]["return"]
    assert [r["seed"] for r in play_snapshot(model, "Hopper-v5", "tiny_0", 200, [5, 6, 7], out)] == [7, 7]
    with out.open() as f:
        stored = list(csv.DictReader(f))
    assert list(stored[0]) == COLUMNS and len(stored) == 6  # seed 7 added, 5 and 6 not played twice
    summary = {r["decision"]: r for r in summarise(out)}
    assert summary["policy"]["episodes"] == summary["planner"]["episodes"] == 3
    assert summary["policy"]["falls"] == 3


def test_the_oracle_plans_on_the_real_env_stepped_from_each_rows_observation(tmp_path):
    from settings import TINY_POMP_KWARGS

    from benchmarks.planned_snapshots import RealDynamics, attach_planner, oracle_act, play_snapshot
    from sb3_pomp import POMP

    model = POMP("MlpPolicy", "Hopper-v5", seed=0, planner=None, **TINY_POMP_KWARGS)
    model.learn(200)
    # A batch of real states and actions: the oracle's next observations and rewards are the env's own.
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=3)
    starts, actions, expected, rewards = [], [], [], []
    for a in np.random.default_rng(0).uniform(-1, 1, (6, 3)).astype(np.float32):
        starts.append(obs)
        actions.append(a)
        obs, r, *_ = env.step(a)
        expected.append(obs)
        rewards.append(r)
    next_obs, reward = RealDynamics("Hopper-v5", model)(th.as_tensor(np.array(starts)), th.as_tensor(np.array(actions)))
    assert next_obs.shape == (6, 11) and reward.shape == (6,)
    np.testing.assert_allclose(next_obs.numpy(), np.array(expected), atol=1e-4)
    np.testing.assert_allclose(reward.numpy(), np.array(rewards), atol=1e-4)
    # The oracle needs a planner that does not differentiate the dynamics.
    attach_planner(model, "Hopper-v5", {"n_iterations": 1, "n_step_sizes": 2})
    with pytest.raises(ValueError, match="sampling planner"):
        oracle_act(model, RealDynamics("Hopper-v5", model))
    attach_planner(model, "Hopper-v5", {"horizon": 3, "n_iterations": 2, "n_samples": 16, "n_elites": 4}, "cem")
    rows = play_snapshot(model, "Hopper-v5", "tiny_0", 200, [5], tmp_path / "oracle.csv", ("policy", "oracle"))
    assert [r["decision"] for r in rows] == ["policy", "oracle"] and all(r["length"] > 0 for r in rows)


def test_planned_snapshots_machine_file_keeps_every_invocations_commit_and_arguments(tmp_path):
    import json

    from benchmarks.planned_snapshots import write_machine_file

    path = tmp_path / "m.json"
    path.write_text(json.dumps({"date": "d0", "commit": "c0", "arguments": {"runs": ["a_0"]}, "cpu": "x"}))
    write_machine_file(path, {"date": "d1", "commit": "c1", "arguments": {"runs": ["a_1"]}, "cpu": "y"})
    write_machine_file(path, {"date": "d2", "commit": "c2", "arguments": {"runs": ["a_0"]}, "cpu": "y"})
    info = json.loads(path.read_text())
    assert info["commit"] == "c2" and info["cpu"] == "y"
    assert [(i["commit"], i["arguments"]["runs"]) for i in info["invocations"]] == [
        ("c0", ["a_0"]),
        ("c1", ["a_1"]),
        ("c2", ["a_0"]),
    ]
