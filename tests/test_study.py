"""Learning studies (issue 11): exact env snapshots (sb3_pomp.envstate), resumable runs (benchmarks/study.py)."""

from __future__ import annotations

import csv
import fcntl
import importlib
import json
import math
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from settings import TINY_POMP_KWARGS
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

import benchmarks.arms as arms
import benchmarks.study as study
from sb3_pomp import POMP
from sb3_pomp.envstate import capture_env_state, restore_env_state
from sb3_pomp.planning.d3p import D3PPlanner
from sb3_pomp.pomp.model_pipeline import rollout_length_at

REPO = Path(__file__).resolve().parents[1]
ENV = "Hopper-v5"


# ------------------------------------------------------------------------------------------------ helpers
def nested_equal(a: Any, b: Any, where: str = "") -> None:
    """``a == b`` exactly, through dicts, lists, tuples, tensors and arrays (``where`` names the first difference)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            nested_equal(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            nested_equal(x, y, f"{where}[{i}]")
    elif isinstance(a, th.Tensor):
        assert isinstance(b, th.Tensor) and a.dtype == b.dtype and th.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where, strict=True)
    else:
        assert a == b, (where, a, b)


# ------------------------------------------------------------------------------------------------ 1. envstate
N_ENVS = 2
MAX_STEPS = 30  # short time limit: the rollouts below end episodes both by falling and by truncation


def hopper(seed: int, n_envs: int = N_ENVS, reset: bool = True, **kwargs: Any) -> DummyVecEnv:
    env = make_vec_env(ENV, n_envs=n_envs, seed=seed, env_kwargs=dict(max_episode_steps=MAX_STEPS), **kwargs)
    if reset:
        env.reset()
    return env


def fixed_actions(n: int, n_envs: int = N_ENVS, seed: int = 0) -> np.ndarray:
    # Small torques: Hopper falls in about a third of the episodes before the time limit ends them.
    return np.random.default_rng(seed).uniform(-0.3, 0.3, size=(n, n_envs, 3)).astype(np.float32)


def rollout(env: DummyVecEnv, actions: np.ndarray) -> list[tuple]:
    out = []
    for action in actions:
        obs, rewards, dones, infos = env.step(action)
        kept = []
        for info in infos:
            episode = info.get("episode")
            kept.append(
                dict(
                    episode=None if episode is None else (episode["r"], episode["l"]),  # not "t": wall-clock time
                    truncated=info.get("TimeLimit.truncated"),
                    terminal_observation=info.get("terminal_observation"),
                )
            )
        out.append((obs.copy(), rewards.copy(), dones.copy(), kept))
    return out


def monitor_totals(env: DummyVecEnv) -> tuple:
    return (
        env.env_method("get_episode_rewards"),
        env.env_method("get_episode_lengths"),
        env.env_method("get_total_steps"),
    )


def elapsed_steps(env: DummyVecEnv) -> list[int]:
    out = []
    for sub in env.envs:
        layer = sub
        while not hasattr(layer, "_max_episode_steps"):
            layer = layer.env
        out.append(layer._elapsed_steps)
    return out


def check_exact_continuation(n_before: int, n_after: int) -> tuple[gym.Env, list[tuple]]:
    """Step an env, snapshot it, keep stepping; two fresh envs (other seeds) restored from the snapshot (one in
    memory, taken before the original moved on; one through pickle and never reset, as in a study's resume:
    SB3's load with force_reset=False does not reset the env) then give exactly the same data."""
    actions = fixed_actions(n_before + n_after)
    original = hopper(seed=0)
    rollout(original, actions[:n_before])
    assert min(elapsed_steps(original)) > 0  # the snapshot falls inside episodes
    states = capture_env_state(original)
    blob = pickle.dumps(states)
    expected = rollout(original, actions[n_before:])  # the snapshot must not follow the original env

    for seed, saved, reset in ((123, states, True), (456, pickle.loads(blob), False)):
        env = hopper(seed=seed, reset=reset)
        restore_env_state(env, saved)
        got = rollout(env, actions[n_before:])
        assert len(got) == len(expected)
        for k, (step, want) in enumerate(zip(got, expected)):
            np.testing.assert_array_equal(step[0], want[0], err_msg=f"obs at step {k}", strict=True)
            np.testing.assert_array_equal(step[1], want[1], err_msg=f"rewards at step {k}", strict=True)
            np.testing.assert_array_equal(step[2], want[2], err_msg=f"dones at step {k}", strict=True)
            nested_equal(step[3], want[3], f"infos at step {k}")
        assert monitor_totals(env) == monitor_totals(original)  # episodes before the snapshot included

    # The episodes running at the snapshot end one by the time limit, one by a fall (TimeLimit state matters).
    first_ends = [next(step[3][i]["truncated"] for step in expected if step[2][i]) for i in range(N_ENVS)]
    assert sorted(first_ends) == [False, True]
    infos = [info for step in expected for info in step[3] if info["episode"] is not None]
    n_truncated = sum(bool(info["truncated"]) for info in infos)
    assert n_truncated >= 2 and len(infos) - n_truncated >= 10  # both kinds of episode end, and many resets
    return original.envs[0], expected


def test_restored_hopper_continues_exactly():
    check_exact_continuation(n_before=300, n_after=3000)


def test_snapshots_with_rl_zoo3_time_limit(monkeypatch):
    """rl_zoo3 replaces gymnasium's TimeLimit by a subclass when imported; snapshots still work (and this test
    puts gymnasium's own class back afterwards, whether or not rl_zoo3 had been imported before)."""
    import gymnasium.envs.registration as registration
    import gymnasium.wrappers.common as common

    modules = (gym.wrappers, common, registration)
    for module in modules:
        # Recorded now (an absent attribute as absent), restored at teardown.
        monkeypatch.setattr(module, "TimeLimit", getattr(module, "TimeLimit", None), raising=False)
    monkeypatch.setattr(np, "bool8", np.bool_, raising=False)  # the patch module also sets this
    patched = importlib.import_module("rl_zoo3.gym_patches").PatchedTimeLimit
    for module in modules:  # in case it had been imported (and undone by a test like this one) before
        monkeypatch.setattr(module, "TimeLimit", patched)

    first, expected = check_exact_continuation(n_before=100, n_after=1000)
    assert type(first.env) is patched  # Monitor(PatchedTimeLimit(...)): the subclass really was used
    assert any(info["truncated"] for step in expected for info in step[3] if info["episode"] is not None)


def test_snapshots_refuse_what_they_cannot_restore_exactly():
    pendulum = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    with pytest.raises(TypeError):
        capture_env_state(pendulum)
    clipped = make_vec_env(ENV, n_envs=1, seed=0, wrapper_class=gym.wrappers.ClipAction)
    clipped.reset()
    with pytest.raises(TypeError, match="ClipAction"):
        capture_env_state(clipped)

    source = hopper(seed=0)
    rollout(source, fixed_actions(10))
    states = capture_env_state(source)
    normalized = VecNormalize(hopper(seed=1))
    with pytest.raises(TypeError, match="DummyVecEnv"):
        capture_env_state(normalized)
    with pytest.raises(TypeError, match="DummyVecEnv"):
        restore_env_state(normalized, states)
    sub = SubprocVecEnv([lambda: gym.make(ENV)], start_method="fork")
    try:
        with pytest.raises(TypeError, match="DummyVecEnv"):
            capture_env_state(sub)
        with pytest.raises(TypeError, match="DummyVecEnv"):
            restore_env_state(sub, states[:1])
    finally:
        sub.close()

    with pytest.raises(ValueError, match="2 saved sub-env states for 1 sub-envs"):
        restore_env_state(hopper(seed=1, n_envs=1), states)
    pendulum_states = capture_env_state(make_vec_env("InvertedPendulum-v5", n_envs=N_ENVS, seed=0))
    with pytest.raises(ValueError, match="another model"):
        restore_env_state(hopper(seed=1), pendulum_states)
    no_monitor = DummyVecEnv([lambda: gym.make(ENV)] * N_ENVS)  # TimeLimit outermost, no Monitor
    no_monitor.reset()
    with pytest.raises(
        ValueError, match=r"the snapshot has wrappers \[.Monitor., .TimeLimit.\], this env \[.TimeLimit.\]"
    ):
        restore_env_state(no_monitor, states)


def test_restore_refuses_an_env_that_lacks_a_saved_wrapper():
    source = hopper(seed=0, n_envs=1)
    rollout(source, fixed_actions(10, n_envs=1))
    states = capture_env_state(source)  # wrappers: Monitor, TimeLimit
    without_time_limit = DummyVecEnv([lambda: Monitor(gym.make(ENV).unwrapped)])
    without_time_limit.reset()
    with pytest.raises(ValueError):
        restore_env_state(without_time_limit, states)


# ------------------------------------------------------------------------------------------------ 2-3. run()
def tiny_sac(arm: str, env_id: str, env: Any, seed: int) -> SAC:
    assert arm == "sac"
    kwargs = dict(learning_starts=100, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[32, 32]))
    return SAC("MlpPolicy", env, seed=seed, device="cpu", **kwargs)


def tiny_pomp(arm: str, env_id: str, env: Any, seed: int, **overrides: Any) -> POMP:
    assert arm == "pomp" and overrides == {"compile_updates": False}  # the study's default: eager
    # Refits at 101, 201, ...: every checkpoint (multiples of eval_freq=100) is followed by a refit, which is
    # where a resume is exact (docs/reliability.md, "How exact is a resume?").
    kwargs = {**TINY_POMP_KWARGS, "learning_starts": 100, "model_train_freq": 100}
    planner = dict(planner="d3p", planner_kwargs=dict(n_iterations=3, n_step_sizes=8))
    return POMP("MlpPolicy", env, seed=seed, device="cpu", **kwargs, **planner, **overrides)


#: arm -> (make, budget, where run B stops and is resumed, protocol).
CASES = {
    "sac": (tiny_sac, 600, 400, dict(eval_freq=200, planner_eval_freq=400, snapshot_freq=400)),
    "pomp": (tiny_pomp, 300, 200, dict(eval_freq=100, planner_eval_freq=200, snapshot_freq=200)),
}
DETERMINISTIC_COLUMNS = ["algo", "seed", "timestep", "mean_return", "std_return", "decision"]


def deterministic(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """A CSV's rows without the wall-clock columns."""
    return [{k: r[k] for k in DETERMINISTIC_COLUMNS} for r in rows]


def dirs(root: Path) -> tuple[Path, Path]:
    return root / "results", root / "checkpoints"


def checkpoint_files(checkpoints: Path, arm: str) -> list[str]:
    return sorted(p.name for p in checkpoints.glob(f"{ENV}_{arm}_0_resume*"))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Any]:
    """Per arm: run A straight to its budget, run B stopped half-way and resumed (new envs, agent loaded from
    the files), both with n_eval=1; also B's checkpoint files right after it stopped."""
    root = tmp_path_factory.mktemp("study")
    out: dict[str, Any] = {"A": root / "A", "B": root / "B", "stopped": {}, "stopped_rows": {}, "made": {}}
    for arm, (make, steps, stop_at, protocol) in CASES.items():
        made = []

        def counted(*args: Any, make: Any = make, made: list = made, **overrides: Any) -> Any:
            made.append(args[0])
            return make(*args, **overrides)

        protocol = dict(protocol, n_eval=1, n_planner_eval=1, make=counted)
        study.run(ENV, study.RunSpec(arm, 0, steps), *dirs(out["A"]), **protocol)
        study.run(ENV, study.RunSpec(arm, 0, stop_at), *dirs(out["B"]), **protocol)
        out["stopped"][arm] = checkpoint_files(dirs(out["B"])[1], arm)
        out["stopped_rows"][arm] = read_rows(paths_of(out["B"], arm).csv)
        study.run(ENV, study.RunSpec(arm, 0, steps), *dirs(out["B"]), **protocol)
        out["made"][arm] = made  # one agent for A, one for B's first part; the resumed part loads B's
    return out


def paths_of(root: Path, arm: str) -> Any:
    return study.RunPaths(*dirs(root), ENV, study.RunSpec(arm, 0, CASES[arm][1]))


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def latest_checkpoint(root: Path | Any, arm: str) -> tuple[Any, dict, Any]:
    """The agent of the run's latest checkpoint (as the meta file names it), its meta and its state pickle."""
    paths = paths_of(root, arm) if isinstance(root, Path) else root
    meta = json.loads(paths.meta.read_text())
    t = int(meta["timestep"])
    model = (SAC if arm == "sac" else POMP).load(paths.at(t, ".zip"), device="cpu")
    model.load_replay_buffer(paths.at(t, ".pkl"))
    return model, meta, pickle.loads(paths.at(t, ".state.pkl").read_bytes())


def without_keys(row: dict, *keys: str) -> dict:
    return {k: v for k, v in row.items() if k not in keys}


def without_wall_clock(state: dict) -> dict:
    """The env/RNG state pickle minus the Monitor's episode wall-clock times."""
    state = dict(state, env=[dict(s, wrappers=[list(w) for w in s["wrappers"]]) for s in state["env"]])
    for sub in state["env"]:
        for wrapper in sub["wrappers"]:
            if wrapper[0] == "Monitor":
                wrapper[1] = {k: v for k, v in wrapper[1].items() if k != "episode_times"}
    return state


@pytest.mark.parametrize("arm", list(CASES))
def test_resumed_run_equals_uninterrupted_run(runs, arm):
    a_rows, b_rows = (read_rows(paths_of(runs[r], arm).csv) for r in "AB")
    # B really resumed: no new agent, and the rows from before the stop kept as they were (wall times too).
    assert runs["made"][arm] == [arm, arm]
    stopped_rows = runs["stopped_rows"][arm]
    assert 0 < len(stopped_rows) < len(b_rows) and b_rows[: len(stopped_rows)] == stopped_rows
    assert deterministic(b_rows) == deterministic(a_rows)
    (a, a_meta, a_state), (b, b_meta, b_state) = (latest_checkpoint(runs[r], arm) for r in "AB")
    assert a_meta["timestep"] == b_meta["timestep"] == CASES[arm][1]
    nested_equal(b.get_parameters(), a.get_parameters(), "parameters")  # networks (and ensemble), optimisers
    for name in ("num_timesteps", "_n_updates", "_episode_num"):
        assert getattr(b, name) == getattr(a, name), name
    n = a.replay_buffer.size()
    assert b.replay_buffer.size() == n == CASES[arm][1]
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(b.replay_buffer, key)[:n], getattr(a.replay_buffer, key)[:n], key)
    nested_equal(without_wall_clock(b_state), without_wall_clock(a_state), "state.pkl")  # env and RNGs
    # The training log too: the same dumps with the same values (the refit's wall time aside).
    a_log, b_log = (read_rows(paths_of(runs[r], arm).train_csv) for r in "AB")
    assert len(a_log) > 1 and [without_keys(r, "model/fit_seconds") for r in b_log] == [
        without_keys(r, "model/fit_seconds") for r in a_log
    ]
    if arm == "pomp":
        assert a.model_pipeline.n_fits == b.model_pipeline.n_fits == 2  # steps 101 and 201: the resumed half refitted
        assert a.model_pipeline.last_fit_timestep == b.model_pipeline.last_fit_timestep == 201
        assert a.policy.planner is not None and b.policy.planner is not None  # the planner arm stays one


@pytest.mark.parametrize("arm", list(CASES))
def test_run_files(runs, arm):
    _, steps, stop_at, protocol = CASES[arm]
    eval_freq, planner_eval_freq, snapshot_freq = (
        protocol[k] for k in ("eval_freq", "planner_eval_freq", "snapshot_freq")
    )
    for root in (runs["A"], runs["B"]):
        paths = paths_of(root, arm)
        with paths.csv.open() as f:
            assert f.readline().strip() == "algo,seed,timestep,mean_return,std_return,wall_s,decision,eval_s"
        rows = read_rows(paths.csv)
        evals = list(range(eval_freq, steps + 1, eval_freq))
        assert [int(r["timestep"]) for r in rows if r["decision"] == "policy"] == evals
        planned = [int(r["timestep"]) for r in rows if r["decision"] == "planner"]
        assert planned == ([t for t in evals if t % planner_eval_freq == 0] if arm == "pomp" else [])
        assert bool(planned) == (arm == "pomp")  # the pomp case does have planner rows
        # Rows in time order, the planner row right after the policy row of its step.
        assert [(int(r["timestep"]), r["decision"] == "planner") for r in rows] == sorted(
            (int(r["timestep"]), r["decision"] == "planner") for r in rows
        )
        assert {r["algo"] for r in rows} == {arm} and {r["seed"] for r in rows} == {"0"}
        wall = [float(r["wall_s"]) for r in rows]
        assert wall == sorted(wall) and wall[-1] > 0
        assert all(float(r["eval_s"]) >= 0 and math.isfinite(float(r["mean_return"])) for r in rows)

        meta = json.loads(paths.meta.read_text())
        assert meta["timestep"] == steps
        # The training log: SB3's train/ (and for POMP planner/ and model/) values, a dump at the end of every
        # interval once training started (learning_starts=100 in both cases), in time order.
        log = read_rows(paths.train_csv)
        steps_logged = [int(r["timestep"]) for r in log]
        assert steps_logged == sorted(steps_logged) and {t for t in evals if t > 100} <= set(steps_logged)
        assert not any(k.startswith("time/") for k in log[0])
        assert not any(k.startswith("planner_eval/") for row in log for k in row)  # evaluation decisions
        assert any(r.get("train/critic_loss") for r in log)
        if arm == "pomp":
            improvements = [float(r["planner/improvement"]) for r in log if r.get("planner/improvement")]
            assert improvements and all(math.isfinite(v) for v in improvements)
            assert any(r.get("model/holdout_mse") for r in log)
            compiled = meta["compile_updates"]
            assert compiled[0] == [0, "eager"] and len(compiled) == (1 if root == runs["A"] else 2)
        assert [{k: str(v) for k, v in row.items()} for row in meta["rows"]] == rows  # the CSV matches the checkpoint
        files = (".zip", ".pkl", ".state.pkl") + ((study.MODEL_BUFFER_SUFFIX,) if arm == "pomp" else ())
        assert checkpoint_files(paths.checkpoints, arm) == sorted(
            [paths.meta.name] + [paths.at(steps, s).name for s in files]
        )  # older checkpoints deleted
        snapshots = sorted(int(p.name.split("_")[-2]) for p in paths.checkpoints.glob(f"{paths.stem}_*_steps.zip"))
        assert snapshots == [t for t in evals if t % snapshot_freq == 0]
        assert not list(paths.checkpoints.glob("*.tmp")) and not list(paths.results.glob("*.tmp"))
    b = paths_of(runs["B"], arm)
    assert runs["stopped"][arm] == sorted([b.meta.name] + [b.at(stop_at, s).name for s in files])
    snapshot = (SAC if arm == "sac" else POMP).load(b.snapshot(snapshots[0]), device="cpu")
    assert snapshot.num_timesteps == snapshots[0]


def no_new_agent(*args: Any) -> Any:
    raise AssertionError("the run should have gone on from its checkpoint")


def test_fork_enlarges_the_buffer_and_goes_on_exactly(runs, tmp_path):
    """A forked run (tagged, larger buffer) continues as its source would have."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    source = study.RunPaths(results, checkpoints, ENV, study.RunSpec("sac", 0, 800))
    target = study.RunPaths(results, checkpoints, ENV, study.RunSpec("sac", 0, 800, tag="long", buffer_size=2000))
    study.fork(source, target)
    assert target.csv.name == f"long_{ENV}_sac_0.csv" and read_rows(target.csv) == read_rows(source.csv)
    assert target.snapshot(400).read_bytes() == source.snapshot(400).read_bytes()
    with pytest.raises(SystemExit, match="exists already"):
        study.fork(source, target)

    protocol = dict(CASES["sac"][3], n_eval=1, n_planner_eval=1, make=no_new_agent)
    for paths in (source, target):
        study.run(ENV, paths.run, results, checkpoints, **protocol)
    source_rows, target_rows = (read_rows(p.csv) for p in (source, target))
    assert deterministic(target_rows) == deterministic(source_rows)
    assert [int(r["timestep"]) for r in target_rows] == [200, 400, 600, 800]
    (a, _, a_state), (b, _, b_state) = (latest_checkpoint(p, "sac") for p in (source, target))
    assert (a.replay_buffer.buffer_size, b.replay_buffer.buffer_size, b.buffer_size) == (1000, 2000, 2000)
    nested_equal(b.get_parameters(), a.get_parameters(), "parameters")
    np.testing.assert_array_equal(b.replay_buffer.observations[:800], a.replay_buffer.observations[:800])
    nested_equal(without_wall_clock(b_state), without_wall_clock(a_state), "state.pkl")


def test_a_run_continued_with_overrides_takes_them_at_its_resume_and_records_them(runs, tmp_path):
    """A study that continues a finished run under a new setting (hopper_ab8_75k: MBPO's rollout schedule)."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    schedule = (0, 400, 1, 3)  # length 3 from step 300 on: the continued part's refit at 301 rolls 3 steps
    spec = study.RunSpec("pomp", 0, 400, overrides=(("rollout_length", schedule),))
    paths = study.RunPaths(results, checkpoints, ENV, spec)
    assert paths.at(300, study.MODEL_BUFFER_SUFFIX).exists()  # the model buffer of its last part is loaded
    protocol = dict(CASES["pomp"][3], n_eval=1, n_planner_eval=1, make=no_new_agent)
    study.run(ENV, spec, results, checkpoints, **protocol)
    model, meta, _ = latest_checkpoint(paths, "pomp")
    assert meta["timestep"] == 400 and meta["overrides"] == [[300, {"rollout_length": repr(schedule)}]]
    assert model.rollout_length == schedule
    n = model.rollout_batch_size
    assert model.model_buffer.capacity == model.model_buffer_retain * n * 3  # the ring sized for the new schedule
    model.load_model_buffer(paths.at(400, study.MODEL_BUFFER_SUFFIX))
    assert model.model_buffer.blocks[-1] > n  # the refit after the resume rolled more than one step per start
    assert [int(r["timestep"]) for r in read_rows(paths.csv) if r["decision"] == "policy"] == [100, 200, 300, 400]


def test_pack_and_unpack_carry_an_unfinished_run_to_a_new_machine(runs, tmp_path):
    """pack -> (checkpoint folder lost) -> unpack -> the run goes on and ends as the uninterrupted one."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    mini = study.Study("mini", ENV, (study.RunSpec("pomp", 0, 400), study.RunSpec("sac", 0, 800)))
    study.pack(mini, results, checkpoints)
    packed = sorted(p.name for p in study.packs_dir(results).iterdir())
    assert packed == [f"{ENV}_pomp_0.tar.xz"]  # the cheap SAC arm is not packed
    shutil.rmtree(checkpoints)
    study.unpack(mini, results, checkpoints)
    local = checkpoint_files(dirs(runs["A"])[1], "pomp")
    # Every checkpoint file but the model buffer (43 MB per run on Hopper), which a resumed run regenerates.
    assert [f for f in local if f.endswith(study.MODEL_BUFFER_SUFFIX)] == [f"{ENV}_pomp_0_resume_300.model_buffer.pt"]
    assert checkpoint_files(checkpoints, "pomp") == [f for f in local if not f.endswith(study.MODEL_BUFFER_SUFFIX)]
    before, after = (load_from_pkl(d / f"{ENV}_pomp_0_resume_300.pkl") for d in (dirs(runs["A"])[1], checkpoints))
    nested_equal(vars(after), vars(before), "replay buffer")  # restored exactly, next observations included
    study.unpack(mini, results, checkpoints)  # the local checkpoint is as new: nothing to do
    protocol = dict(CASES["pomp"][3], n_eval=1, n_planner_eval=1, make=no_new_agent)
    study.run(ENV, mini.runs[0], results, checkpoints, **protocol)
    assert [int(r["timestep"]) for r in read_rows(paths_of(tmp_path / "copy", "pomp").csv)][-1] == 400
    study.pack(mini, results, checkpoints)  # finished now: its pack is removed
    assert not any(study.packs_dir(results).iterdir())


def test_a_run_forked_from_a_pack_goes_on_with_its_overrides(runs, tmp_path):
    """fork --from-pack (hopper_ab8_h3: a pack from the history) -> a tagged run that changes the actor's loss."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    source = study.RunSpec("pomp", 0, 400)
    study.pack(study.Study("mini", ENV, (source,)), results, checkpoints)
    pack_file = tmp_path / "old_pack.tar.xz"  # as `git show <commit>:benchmarks/results/resume/...` writes it
    shutil.move(study.packs_dir(results) / f"{ENV}_pomp_0.tar.xz", pack_file)
    new_results, new_checkpoints = tmp_path / "new" / "results", tmp_path / "new" / "checkpoints"
    overrides = (("horizon", 1), ("actor_grad_clip_value", 2.0))
    spec = study.RunSpec("pomp", 0, 400, tag="h1", buffer_size=5000, overrides=overrides)  # the tiny run's buffer
    target = study.RunPaths(new_results, new_checkpoints, ENV, spec)
    study.fork_from_pack(pack_file, ENV, source, target)
    assert read_rows(target.csv) == read_rows(paths_of(runs["A"], "pomp").csv)[:4]  # its rows to 300 (two planner)
    before, after = (
        load_from_pkl(d / f"{stem}_resume_300.pkl")
        for d, stem in ((checkpoints, f"{ENV}_pomp_0"), (new_checkpoints, target.stem))
    )
    nested_equal(vars(after), vars(before), "replay buffer")
    protocol = dict(CASES["pomp"][3], n_eval=1, n_planner_eval=1, make=no_new_agent)
    study.run(ENV, spec, new_results, new_checkpoints, **protocol)
    model, meta, _ = latest_checkpoint(target, "pomp")
    assert meta["forked_from"] == f"{ENV}_pomp_0" and meta["timestep"] == 400
    assert (model.horizon, model.actor_grad_clip_value) == (1, 2.0)
    assert meta["overrides"] == [[300, {"horizon": "1", "actor_grad_clip_value": "2.0"}]]
    assert [int(r["timestep"]) for r in read_rows(target.csv) if r["decision"] == "policy"] == [100, 200, 300, 400]
    with pytest.raises(SystemExit, match="fork into one run"):
        study.main(["fork", "--study", "hopper_ab8_h3", "--from-study", "hopper_ab8_75k", "--from-run", "mbpo_0"])


@pytest.mark.parametrize("steps", [240, 500])  # the ring partly filled, and wrapped (its newest row mid-array)
def test_a_packed_replay_buffer_leaves_out_the_next_observations_and_restores_them_exactly(steps, tmp_path):
    """Packs keep a real buffer's next observations only where they are not the next row's observation."""
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.save_util import save_to_pkl

    env = gym.make(ENV)
    buffer = ReplayBuffer(300, env.observation_space, env.action_space, device="cpu")
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    ends = 0
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        infos = [{"TimeLimit.truncated": truncated and not terminated}]
        buffer.add(obs[None], next_obs[None], action[None], np.array([reward]), np.array([terminated]), infos)
        obs = env.reset()[0] if terminated or truncated else next_obs
        ends += terminated or truncated
    assert ends > 3  # random Hopper episodes end every few dozen steps
    save_to_pkl(tmp_path / "buffer.pkl", buffer)  # SB3's own pickle, as save_replay_buffer writes it
    original = (tmp_path / "buffer.pkl").read_bytes()
    compact = study.compact_replay_buffer(original)
    assert len(compact) < 0.6 * len(original)
    assert pickle.loads(compact).next_observations is None
    restored = pickle.loads(study.restore_replay_buffer(compact))
    for key in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        a, b = getattr(buffer, key), getattr(restored, key)
        assert a.dtype == b.dtype and np.array_equal(a, b), key
    assert (restored.pos, restored.full, restored.buffer_size) == (buffer.pos, buffer.full, buffer.buffer_size)
    assert study.restore_replay_buffer(original) == original  # an old pack's buffer is left as it is


def tiny_crossq(arm: str, env_id: str, env: Any, seed: int) -> Any:
    from sb3_contrib import CrossQ

    assert arm == "crossq"
    kwargs = dict(learning_starts=100, batch_size=32, buffer_size=1000, policy_delay=3)
    return CrossQ("MlpPolicy", env, seed=seed, device="cpu", policy_kwargs=dict(net_arch=[32, 32]), **kwargs)


def test_pack_carries_a_crossq_run_to_a_new_machine(tmp_path):
    """CrossQ (about 30 SAC steps per step) is packed too, and its packed run resumes to the uninterrupted one."""
    protocol = dict(eval_freq=100, planner_eval_freq=200, snapshot_freq=0, n_eval=1, make=tiny_crossq)
    straight, interrupted = (dirs(tmp_path / name) for name in ("straight", "interrupted"))
    study.run(ENV, study.RunSpec("crossq", 0, 300), *straight, **protocol)
    study.run(ENV, study.RunSpec("crossq", 0, 200), *interrupted, **protocol)
    mini = study.Study("mini", ENV, (study.RunSpec("crossq", 0, 300),))
    study.pack(mini, *interrupted)
    assert [p.name for p in study.packs_dir(interrupted[0]).iterdir()] == [f"{ENV}_crossq_0.tar.xz"]
    shutil.rmtree(interrupted[1])  # a new machine: only the tracked files
    study.unpack(mini, *interrupted)
    study.run(ENV, mini.runs[0], *interrupted, **dict(protocol, make=None))  # make=None: it must resume
    a_rows, b_rows = (read_rows(study.RunPaths(*d, ENV, mini.runs[0]).csv) for d in (straight, interrupted))
    assert [int(r["timestep"]) for r in b_rows] == [100, 200, 300]
    assert deterministic(b_rows) == deterministic(a_rows)
    a, b = (
        arms.agent_class("crossq").load(study.RunPaths(*d, ENV, mini.runs[0]).at(300, ".zip"))
        for d in (straight, interrupted)
    )
    nested_equal(b.get_parameters(), a.get_parameters(), "parameters")  # networks, batch-renorm statistics, Adam


def test_run_gives_the_pomp_arm_the_env_pomp_yml_configures(tmp_path):
    """Runs of the pomp arm train on the env ``hyperparams/pomp.yml`` configures for the task (or refuse)."""
    seen = {}

    class Built(Exception):
        pass

    def probe(arm: str, env_id: str, env: Any, seed: int, **overrides: Any) -> Any:
        seen["space"] = env.observation_space
        raise Built

    env_kwargs = arms.pomp_hyperparams("Ant-v5")["env_kwargs"]
    expected = make_vec_env("Ant-v5", n_envs=1, env_kwargs=env_kwargs).observation_space
    assert expected.shape == (27,)  # MBPO's truncated observation
    try:
        study.run("Ant-v5", study.RunSpec("pomp", 0, 100), *dirs(tmp_path), make=probe)
    except Built:
        pass
    except ValueError:
        return  # refusing an entry it cannot apply is fine too; silently using another env is not
    assert seen["space"].shape == expected.shape


def test_a_suite_task_study_runs_every_arm_on_flat_observations_with_files_named_without_slashes(tmp_path):
    """The dmc_cheetah study: SAC with the zoo's HalfCheetah-v4 settings (its stand-in), POMP with pomp.yml's
    suite entry, both on the flattened observations; its files are named like the zoo's (``dm_control-...``)."""
    env_id = "dm_control/cheetah-run-v0"
    assert [s.name for s in study.STUDIES["dmc_cheetah"].runs] == ["sac_0", "pomp_0"]
    env = make_vec_env(arms.study_env_maker(env_id), n_envs=1, seed=0)
    assert env.observation_space.shape == (17,)
    sac = study.make_agent("sac", env_id, env, 0)
    assert sac.learning_starts == 10_000  # the zoo's HalfCheetah-v4 entry
    pomp = study.make_agent("pomp", env_id, env, 0, compile_updates=False)
    assert pomp.observation_space.shape == (17,) and pomp.planner == "d3p"
    spec = study.RunSpec("sac", 0, 400)
    csv_path = study.run(env_id, spec, *dirs(tmp_path), eval_freq=200, n_eval=1, make=tiny_sac)
    paths = study.RunPaths(*dirs(tmp_path), env_id, spec)
    assert csv_path == paths.csv and csv_path.name == "learning_dm_control-cheetah-run-v0_sac_0.csv"
    assert paths.stem == "dm_control-cheetah-run-v0_sac_0" and paths.meta.parent == dirs(tmp_path)[1]
    assert [int(r["timestep"]) for r in read_rows(csv_path)] == [200, 400]


# ------------------------------------------------------------------------------------------ 4. status, report, lane
def copy_of(root: Path, tmp_path: Path) -> tuple[Path, Path]:
    shutil.copytree(root, tmp_path / "copy")
    return dirs(tmp_path / "copy")


def test_status(runs, tmp_path, capsys):
    results, checkpoints = copy_of(runs["A"], tmp_path)
    mini = study.Study(
        "mini", ENV, (study.RunSpec("sac", 0, 600), study.RunSpec("pomp", 0, 1000), study.RunSpec("maac", 0, 300))
    )
    lines = {line["run"]: line for line in study.status(mini, results, checkpoints)}
    assert list(lines) == ["sac_0", "pomp_0", "maac_0"]
    assert "sac_0" in capsys.readouterr().out

    sac_rows, pomp_rows = (read_rows(paths_of(runs["A"], arm).csv) for arm in ("sac", "pomp"))
    sac, pomp, maac = lines["sac_0"], lines["pomp_0"], lines["maac_0"]
    assert (sac["state"], sac["timestep"], sac["steps"]) == ("done", 600, 600)
    assert sac["last_policy"] == float(sac_rows[-1]["mean_return"]) and "last_planner" not in sac
    # The last (up to) 5 evaluation intervals: here the 2 of the run, 200 -> 600.
    wall = {int(r["timestep"]): float(r["wall_s"]) for r in sac_rows}
    assert math.isfinite(sac["s_per_1k"]) and sac["s_per_1k"] == pytest.approx((wall[600] - wall[200]) / 400 * 1000)
    assert sac["hours_left"] == 0

    assert (pomp["state"], pomp["timestep"], pomp["steps"]) == ("stopped", 300, 1000)
    assert pomp["last_policy"] == float(pomp_rows[-1]["mean_return"])
    assert pomp["last_planner"] == float(next(r for r in pomp_rows if r["decision"] == "planner")["mean_return"])
    assert pomp["hours_left"] == pytest.approx(700 / 1000 * pomp["s_per_1k"] / 3600)
    assert (maac["state"], maac["timestep"]) == ("queued", 0) and math.isnan(maac["s_per_1k"])
    assert not any(key.startswith("last_") for key in maac)

    lock = study.RunPaths(results, checkpoints, ENV, mini.runs[1]).lock
    with lock.open("w") as held:  # as a lane holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert study.status(mini, results, checkpoints)[1]["state"] == "running"
    assert study.status(mini, results, checkpoints)[1]["state"] == "stopped"

    # Without checkpoints (e.g. another machine), the CSVs alone give the same steps and numbers.
    from_csv = {line["run"]: line for line in study.status(mini, results, tmp_path / "none")}
    assert from_csv["sac_0"] == sac
    assert from_csv["pomp_0"] == pomp


def test_arm_of_inverts_run_names():
    """``arm_of`` reads the arm back from any run name, tagged and hyphenated arms included."""
    specs = [spec for s in study.STUDIES.values() for spec in s.runs]
    assert {spec.tag for spec in specs} >= {"", "long"} and "pomp-nobonus" in {spec.arm for spec in specs}
    assert all(arms.arm_of(spec.name) == spec.arm for spec in specs)


def test_lane_pid_files_are_the_studys_own(tmp_path):
    """``stop --study halfcheetah`` stops halfcheetah's lanes, not those of halfcheetah_nobonus beside them."""
    for name in ("lane_halfcheetah_0.pid", "lane_halfcheetah_1.pid", "lane_halfcheetah_nobonus_0.pid", "x.pid"):
        (tmp_path / name).write_text("1\n")
    names = {key: [p.name for p in study.lane_pid_files(study.STUDIES[key], tmp_path)] for key in study.STUDIES}
    assert names["halfcheetah"] == ["lane_halfcheetah_0.pid", "lane_halfcheetah_1.pid"]
    assert names["halfcheetah_nobonus"] == ["lane_halfcheetah_nobonus_0.pid"]
    assert names["hopper"] == []


def test_lane_skips_done_held_and_unselected_runs(runs, tmp_path):
    """A lane starts no run that is done, held by another lane or not selected (it would write its log first)."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    mini = study.Study(
        "mini", ENV, (study.RunSpec("sac", 0, 600), study.RunSpec("maac", 0, 1), study.RunSpec("crossq", 0, 1))
    )
    held = study.RunPaths(results, checkpoints, ENV, mini.runs[1])
    with held.lock.open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        study.lane(mini, results, checkpoints, threads=1, only=["sac_0", "maac_0"])
    assert not list(checkpoints.glob("*.log"))


def study_rows(algo: str, seed: int, wall: list[float], returns: list[float], planner: bool) -> list[dict]:
    rows = []
    for i, (w, ret) in enumerate(zip(wall, returns)):
        t = 5000 * (i + 1)
        row = dict(algo=algo, seed=seed, timestep=t, mean_return=ret, std_return=1.0, wall_s=w, eval_s=0.5)
        rows.append(dict(row, decision="policy"))
        if planner and t % 10_000 == 0:
            rows.append(dict(row, mean_return=ret + 50, decision="planner", eval_s=3.0))
    return rows


def test_report(tmp_path):
    """Known numbers: returns at every 10k steps and training seconds per 1k steps over 10k segments."""
    results = tmp_path / "results"
    results.mkdir()
    wall = {("sac", 0): [5, 10, 20, 30, 45], ("sac", 1): [6, 12, 24, 36, 54]}  # s per 1k: 1|2|3 and 1.2|2.4|3.6
    wall |= {("pomp", s): [10 * w for w in wall[("sac", s)]] for s in (0, 1)}
    returns = {0: [10.0, 100.0, 150.0, 200.0, 250.0], 1: [20.0, 300.0, 350.0, 400.0, 450.0]}
    for (algo, seed), w in wall.items():
        rows = study_rows(algo, seed, w, returns[seed], planner=algo == "pomp")
        study.write_csv(results / f"learning_{ENV}_{algo}_{seed}.csv", rows)
    # Ignored: another env's study CSV and a CSV without the study's columns.
    study.write_csv(results / "learning_Walker2d-v5_sac_0.csv", study_rows("sac", 0, [1, 2], [1e6, 1e6], False))
    pd.DataFrame(dict(timestep=[10_000], mean_return=[1e6])).to_csv(results / f"learning_{ENV}_by_step.csv")

    mini = study.Study("mini", ENV, ())
    png = study.report(mini, results)
    assert png == results / f"learning_{ENV}.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    outputs = [results / f"learning_{ENV}_by_10k.csv", results / f"learning_{ENV}_cost.csv"]
    first = [p.read_text() for p in outputs]

    table = pd.read_csv(outputs[0]).set_index(["timestep", "algo", "decision"])
    assert sorted(table.index) == sorted(
        (t, algo, d)
        for t in (10_000, 20_000)
        for algo, d in (("pomp", "planner"), ("pomp", "policy"), ("sac", "policy"))
    )
    assert table.loc[(10_000, "sac", "policy"), "mean"] == pytest.approx(200.0)  # (100 + 300) / 2
    assert table.loc[(20_000, "pomp", "planner"), "mean"] == pytest.approx(350.0)  # (200 + 400) / 2 + 50
    assert table.loc[(20_000, "sac", "policy"), "std"] == pytest.approx(np.std([200, 400], ddof=1), abs=0.05)
    assert set(table["count"]) == {2}

    cost = pd.read_csv(outputs[1]).set_index("segment")
    assert list(cost.index) == ["000-010k", "010-020k", "020-030k"] and set(cost.columns) == {"pomp", "sac"}
    # Median over the two seeds (1 | 1.2 -> 1.1, ...); segments start from the last evaluation at or before them.
    assert list(cost["sac"]) == pytest.approx([1.1, 2.2, 3.3])
    assert list(cost["pomp"]) == pytest.approx([11.0, 22.0, 33.0])

    # Every run's evaluations up to the POMP/MAAC budget (30k), by seed, then arm, policy before planner.
    lines = (results / f"learning_{ENV}_runs.md").read_text().splitlines()
    assert lines[0] == "| env steps (k) | 5 | 10 | 15 | 20 | 25 |" and lines[1] == "|---" * 6 + "|"
    assert lines[2:] == [
        "| pomp seed 0, policy | 10 | 100 | 150 | 200 | 250 |",
        "| pomp seed 0, planner |  | 150 |  | 250 |  |",
        "| sac seed 0 | 10 | 100 | 150 | 200 | 250 |",
        "| pomp seed 1, policy | 20 | 300 | 350 | 400 | 450 |",
        "| pomp seed 1, planner |  | 350 |  | 450 |  |",
        "| sac seed 1 | 20 | 300 | 350 | 400 | 450 |",
    ]
    outputs.append(results / f"learning_{ENV}_runs.md")
    first.append(outputs[-1].read_text())
    # The issue's comparisons: POMP (policy: 5k..25k; planner: 10k, 20k) against SAC from 10k, equal returns
    # here (no MAAC or CrossQ runs: those rows are left out).
    comparisons = pd.read_csv(results / f"learning_{ENV}_comparisons.csv").set_index(["first", "second"])
    assert list(comparisons.index) == [("pomp policy", "sac policy"), ("pomp planner", "sac policy")]
    policy, planner = comparisons.loc[("pomp policy", "sac policy")], comparisons.loc[("pomp planner", "sac policy")]
    assert (policy["evaluations"], policy["first_at_least_second"], policy["last_step"]) == (4, 4, 25_000)
    assert policy["first_mean"] == pytest.approx(policy["second_mean"]) == pytest.approx((200 + 250 + 300 + 350) / 4)
    assert (planner["evaluations"], planner["first_at_least_second"], planner["seeds_at_last"]) == (2, 2, "2/2")
    assert planner["first_at_last"] - planner["second_at_last"] == pytest.approx(50.0)
    outputs.append(results / f"learning_{ENV}_comparisons.csv")
    first.append(outputs[-1].read_text())

    study.report(mini, results)  # again: its own outputs in the results folder do not change it
    assert [p.read_text() for p in outputs] == first

    with pytest.raises(SystemExit):
        study.report(study.Study("none", "Swimmer-v5", ()), results)


def test_report_takes_in_the_nobonus_arm_beside_pomp_and_maac(tmp_path):
    """The halfcheetah_nobonus study's CSVs (a hyphenated arm) enter its task's report and its comparisons."""
    results = tmp_path / "results"
    results.mkdir()
    runs = {"pomp": [100.0, 200.0, 300.0, 400.0], "maac": [90.0, 150.0, 350.0, 380.0]}
    runs["pomp-nobonus"] = [110.0, 190.0, 360.0, 420.0]
    for algo, returns in runs.items():
        rows = study_rows(algo, 0, [1, 2, 3, 4], returns, planner=algo != "maac")
        study.write_csv(results / f"learning_{ENV}_{algo}_0.csv", rows)
    study.report(study.Study("mini", ENV, ()), results)

    lines = (results / f"learning_{ENV}_runs.md").read_text().splitlines()
    assert lines[2:] == [
        "| pomp seed 0, policy | 100 | 200 | 300 | 400 |",
        "| pomp seed 0, planner |  | 250 |  | 450 |",
        "| maac seed 0 | 90 | 150 | 350 | 380 |",
        "| pomp-nobonus seed 0, policy | 110 | 190 | 360 | 420 |",
        "| pomp-nobonus seed 0, planner |  | 240 |  | 470 |",
    ]
    comparisons = pd.read_csv(results / f"learning_{ENV}_comparisons.csv").set_index(["first", "second"])
    against_pomp = comparisons.loc[("pomp-nobonus policy", "pomp policy")]  # from 10k: 10k, 15k, 20k
    assert (against_pomp["evaluations"], against_pomp["first_at_least_second"]) == (3, 2)
    against_maac = comparisons.loc[("pomp-nobonus planner", "maac policy")]  # from 20k: 20k only
    assert (against_maac["evaluations"], against_maac["first_at_least_second"]) == (1, 1)
    assert against_maac["first_at_last"] == pytest.approx(470.0)
    table = pd.read_csv(results / f"learning_{ENV}_by_10k.csv").set_index(["timestep", "algo", "decision"])
    assert table.loc[(20_000, "pomp-nobonus", "planner"), "mean"] == pytest.approx(470.0)


def test_report_window_means_and_paired_seeds(tmp_path):
    """Known numbers: each seed's mean over a window of evaluations, the spread over seeds, and paired differences
    on the seeds and evaluations both arms have (a run short of the window's end is left out of it)."""
    results = tmp_path / "results"
    results.mkdir()

    def write(algo: str, seed: int, last: int, value: Any, planner: bool = False) -> None:
        rows = []
        for t in range(1000, last + 1, 1000):
            row = dict(algo=algo, seed=seed, timestep=t, mean_return=value(t), std_return=1.0, wall_s=t / 100)
            rows.append(dict(row, decision="policy", eval_s=0.5))
            if planner and t % 5000 == 0:
                rows.append(dict(row, mean_return=value(t) + 100, decision="planner", eval_s=3.0))
        study.write_csv(results / f"learning_{ENV}_{algo}_{seed}.csv", rows)

    for seed in (0, 1, 2):  # pomp: t / 10 + 100 * seed
        write("pomp", seed, 30_000, lambda t, seed=seed: t / 10 + 100 * seed, planner=True)
    write("maac", 0, 30_000, lambda t: t / 10 - 50)
    write("maac", 1, 25_000, lambda t: t / 10 + 400)  # stopped at 25k: complete in 11k-20k only
    study.report(study.Study("mini", ENV, ()), results)

    windows = pd.read_csv(results / f"learning_{ENV}_windows.csv").set_index(["algo", "decision", "window"])
    # pomp policy, 21k-30k: per seed mean of t/10 over 21k..30k = 2550, plus 0 / 100 / 200.
    row = windows.loc[("pomp", "policy", "21k-30k")]
    assert (row["evaluations"], row["seeds"]) == (10, 3)
    assert (row["mean"], row["min"], row["max"]) == pytest.approx((2650.0, 2550.0, 2750.0))
    assert row["std"] == pytest.approx(100.0) and row["per_seed"] == "0: 2550; 1: 2650; 2: 2750"
    planner = windows.loc[("pomp", "planner", "11k-20k")]  # evaluations at 15k and 20k: 1750 + 100 + 100 * seed
    assert (planner["evaluations"], planner["mean"]) == (2, pytest.approx(1950.0))
    assert windows.loc[("maac", "policy", "21k-30k")]["seeds"] == 1  # seed 1 has no evaluation past 25k
    assert windows.loc[("maac", "policy", "11k-20k")]["per_seed"] == "0: 1500; 1: 1950"

    paired = pd.read_csv(results / f"learning_{ENV}_paired.csv").set_index(["first", "second", "window"])
    early = paired.loc[("pomp policy", "maac policy", "11k-20k")]  # seeds 0 and 1: (1550 - 1500), (1650 - 1950)
    assert (early["seeds"], early["evaluations"]) == ("0,1", 10)
    assert (early["first_mean"], early["second_mean"]) == pytest.approx((1600.0, 1725.0))
    assert early["mean_difference"] == pytest.approx(-125.0)
    assert early["difference_std"] == pytest.approx(np.std([50.0, -300.0], ddof=1), abs=0.05)
    assert early["first_at_least_second"] == 1
    late = paired.loc[("pomp policy", "maac policy", "21k-30k")]  # seed 0 only
    assert (str(late["seeds"]), late["mean_difference"], late["first_at_least_second"]) == ("0", 50.0, 1)
    assert np.isnan(late["difference_std"])
    vs_planner = paired.loc[("pomp planner", "maac policy", "21k-30k")]  # the planner's steps: 25k and 30k
    assert (vs_planner["evaluations"], vs_planner["mean_difference"]) == (2, pytest.approx(2750 + 100 - 2700))


def test_seconds_per_1k_uses_the_last_five_intervals():
    rows = [dict(timestep=t, wall_s=(t / 1000) ** 2) for t in range(1000, 10_001, 1000)]
    rows += [dict(timestep=t, wall_s=(t / 1000) ** 2, decision="planner") for t in (5000, 10_000)]  # same steps
    assert study._seconds_per_1k(rows) == pytest.approx((100 - 25) / 5000 * 1000)  # 5000 -> 10000
    assert study._seconds_per_1k(rows[:3]) == pytest.approx((9 - 1) / 2000 * 1000)  # fewer: from the first
    assert math.isnan(study._seconds_per_1k(rows[:1]))


# ------------------------------------------------------------------------------------------------ 5. configuration
def test_pomp_hyperparams_follow_pomp_yml():
    with (REPO / "hyperparams" / "pomp.yml").open() as f:
        config = yaml.safe_load(f)
    hopper = arms.pomp_hyperparams(ENV)
    assert hopper == {**config[ENV], "rollout_length": tuple(config[ENV]["rollout_length"])}
    assert hopper["rollout_length"] == (20_000, 150_000, 1, 15) and isinstance(hopper["rollout_length"], tuple)
    assert hopper["planner"] == "d3p"
    assert hopper["planner_kwargs"] == dict(n_iterations=10, n_step_sizes=64, step_clip=0.025, max_improvement=20.0)
    assert (hopper["horizon"], hopper["n_policy_updates"], hopper["batch_size"]) == (3, 10, 256)
    assert arms.pomp_hyperparams("Swimmer-v5") == config["default"]  # no entry: the shared settings


def hyperparameters(model: Any) -> dict[str, Any]:
    plain = (int, float, str, tuple, dict, type(None))
    return {k: v for k, v in vars(model).items() if isinstance(v, plain) and k not in ("planner", "planner_kwargs")}


def test_make_agent_builds_each_arm():
    from sb3_contrib import CrossQ

    env = make_vec_env(ENV, n_envs=1, seed=0)
    pomp, maac, sac, crossq = (study.make_agent(arm, ENV, env, 0) for arm in ("pomp", "maac", "sac", "crossq"))

    assert isinstance(pomp, POMP) and pomp.planner == "d3p"
    d3p = pomp.policy.planner.planner
    assert isinstance(d3p, D3PPlanner)
    assert (d3p.n_iterations, d3p.n_step_sizes, d3p.step_clip, d3p.max_improvement) == (10, 64, 0.025, 20.0)
    assert d3p.horizon == pomp.horizon == 3
    assert (pomp.n_policy_updates, pomp.model_train_freq, pomp.n_ensemble, pomp.n_elites) == (10, 250, 7, 5)
    assert pomp.rollout_length == (20_000, 150_000, 1, 15) and pomp.learning_rate == 3e-4

    assert isinstance(maac, POMP) and maac.policy.planner is None and maac.planner is None
    assert hyperparameters(maac) == hyperparameters(pomp)
    assert len(hyperparameters(pomp)) > 30  # the comparison really covers the hyper-parameters

    # pomp-nobonus: pomp without D3P's entropy bonus in data collection; nothing else differs.
    nobonus = study.make_agent("pomp-nobonus", ENV, env, 0)
    assert hyperparameters(nobonus) == hyperparameters(pomp) and nobonus.planner == "d3p"
    assert nobonus.planner_kwargs == pomp.planner_kwargs and nobonus.decision.entropy_bonus == "never"
    assert pomp.decision.entropy_bonus == "collection"  # the authors' data collection
    with_bonus, without = (m.policy.planner.rule.settings for m in (pomp, nobonus))
    assert (with_bonus.entropy_in(False), with_bonus.entropy_in(True)) == (True, False)
    assert (without.entropy_in(False), without.entropy_in(True)) == (False, False)
    other = nobonus.policy.planner.planner
    assert (other.n_iterations, other.n_step_sizes, other.step_clip, other.horizon) == (10, 64, 0.025, 3)

    assert type(sac) is SAC and sac.learning_starts == 10_000  # the zoo's Hopper-v4 entry
    assert type(crossq) is CrossQ and crossq.policy_delay == 3 and crossq.learning_starts == 5000
    assert crossq.policy_kwargs["net_arch"] == dict(pi=[256, 256], qf=[2048, 2048])
    for model in (pomp, maac, sac, crossq):
        assert model.buffer_size == model.replay_buffer.buffer_size == study.BUFFER_SIZE
        assert model.seed == 0 and model.get_env() is env
    assert study.make_agent("sac", ENV, env, 0, buffer_size=1234).replay_buffer.buffer_size == 1234  # tagged runs
    with pytest.raises(ValueError, match="unknown arm"):
        study.make_agent("ppo", ENV, env, 0)


def test_the_learner_ab_arms_change_only_what_they_name():
    """Issue 31's arms: maac-mbpo is maac (on code with MBPO's model data) with MBPO's MSE-scored refits, -ent1 adds
    MBPO's target entropy -1, -np20 also MBPO's 20 updates per env step; maac-mbpo-nll is maac (today's default,
    the NLL-scored refits)."""
    env = make_vec_env(ENV, n_envs=1, seed=0)
    arms = ("maac", "maac-mbpo", "maac-mbpo-ent1", "maac-mbpo-np20", "maac-mbpo-nll")
    maac, mbpo, ent1, np20, nll = (study.make_agent(arm, ENV, env, 0) for arm in arms)
    assert all(m.planner is None and m.policy.planner is None for m in (mbpo, ent1, np20, nll))
    assert hyperparameters(nll) == hyperparameters(maac) and maac.target_entropy == -3.0
    assert nll.model_pipeline.trainer.holdout_metric == "nll"
    changed = {k: v for k, v in hyperparameters(mbpo).items() if hyperparameters(maac).get(k) != v}
    mse_settings = maac.policy_kwargs["model_settings"].replace({"holdout_metric": "mse"})
    assert changed.pop("policy_kwargs") == {**maac.policy_kwargs, "model_settings": mse_settings}
    assert changed == {"model_kwargs": {"holdout_metric": "mse"}}
    assert mbpo.model_pipeline.trainer.holdout_metric == "mse"
    changed = {k: v for k, v in hyperparameters(ent1).items() if hyperparameters(mbpo).get(k) != v}
    assert changed == {"target_entropy": -1.0}
    changed = {k: v for k, v in hyperparameters(np20).items() if hyperparameters(mbpo).get(k) != v}
    assert changed == {"target_entropy": -1.0, "n_policy_updates": 20}
    assert [s.name for s in study.STUDIES["hopper_ab2"].runs] == ["maac-mbpo-nll_0", "maac-mbpo-nll_1"]
    h1, np20_nll = (study.make_agent(arm, ENV, env, 0) for arm in ("maac-mbpo-nll-h1", "maac-mbpo-nll-np20"))
    changed = {k: v for k, v in hyperparameters(h1).items() if hyperparameters(nll).get(k) != v}
    assert changed == {"horizon": 1} and h1.planner is None
    changed = {k: v for k, v in hyperparameters(np20_nll).items() if hyperparameters(nll).get(k) != v}
    assert changed == {"target_entropy": -1.0, "n_policy_updates": 20}
    k5 = study.make_agent("maac-mbpo-nll-k5", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(k5).items() if hyperparameters(nll).get(k) != v}
    assert changed == {"rollout_length": (5000, 15000, 1, 5)} and k5.planner is None
    assert k5.model_buffer.capacity == 4 * 100_000 * 5  # four refits of 100k rollouts of up to 5 steps
    assert [s.name for s in study.STUDIES["hopper_ab4"].runs] == ["maac-mbpo-nll-k5_0", "maac-mbpo-nll-k5_1"]
    ln = study.make_agent("maac-mbpo-nll-ln", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(ln).items() if hyperparameters(nll).get(k) != v}
    assert changed == {"policy_kwargs": {**nll.policy_kwargs, "critic_layer_norm": True}} and ln.planner is None
    assert ln.critic.norms is not None and ln.critic_target.norms is not None and nll.critic.norms is None
    assert [s.name for s in study.STUDIES["hopper_ab5"].runs] == ["maac-mbpo-nll-ln_0", "maac-mbpo-nll-ln_1"]
    k5np20 = study.make_agent("maac-mbpo-nll-k5-np20", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(k5np20).items() if hyperparameters(k5).get(k) != v}
    assert changed == {"n_policy_updates": 20} and k5np20.planner is None
    assert [s.name for s in study.STUDIES["hopper_ab6"].runs] == ["maac-mbpo-nll-k5-np20_0", "maac-mbpo-nll-k5-np20_1"]
    k5np20ln = study.make_agent("maac-mbpo-nll-k5-np20-ln", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(k5np20ln).items() if hyperparameters(k5np20).get(k) != v}
    assert changed == {"policy_kwargs": {**k5np20.policy_kwargs, "critic_layer_norm": True}}
    assert k5np20ln.critic.norms is not None and k5np20ln.planner is None
    assert [s.name for s in study.STUDIES["hopper_ab7"].runs] == [
        "maac-mbpo-nll-k5-np20-ln_0",
        "maac-mbpo-nll-k5-np20-ln_1",
    ]
    mbpo_arm = study.make_agent("mbpo", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(mbpo_arm).items() if hyperparameters(nll).get(k) != v}
    mbpo_settings = nll.policy_kwargs["model_settings"].replace({"holdout_metric": "mse", "bootstrap": True})
    assert changed.pop("policy_kwargs") == {**nll.policy_kwargs, "model_settings": mbpo_settings}
    assert changed == {
        "horizon": 1,
        "n_policy_updates": 20,
        "target_entropy": -1.0,
        "model_kwargs": {"holdout_metric": "mse", "bootstrap": True},
        "actor_grad_clip_value": None,
        "rollout_length": (30_143, 160_143, 1, 15),
    }
    assert mbpo_arm.planner is None and mbpo_arm.model_pipeline.trainer.bootstrap
    assert mbpo_arm.model_buffer.capacity == 4 * 100_000 * 15  # MBPO's pool: one epoch of rollouts, up to 15 long
    # MBPO's schedule (epochs after its 5000 exploration steps, floored, constant within an epoch): each length
    # starts within 501 env steps of MBPO's, and the length is 1 throughout hopper_ab8's 20k.
    lengths = [rollout_length_at(mbpo_arm.rollout_length, t) for t in range(200_000)]
    mbpo = [1 if t < 25_000 else min(15, 1 + ((t - 5000) // 1000 - 20) * 14 // 130) for t in range(200_000)]
    for length in range(2, 16):
        assert abs(lengths.index(length) - mbpo.index(length)) <= 501, length
    assert max(lengths[:20_001]) == 1 and (lengths[35_000], lengths[75_000]) == (2, 6) == (mbpo[35_000], mbpo[75_000])
    assert [s.name for s in study.STUDIES["hopper_ab8"].runs] == ["mbpo_0", "mbpo_1"]
    raw = study.make_agent("mbpo-raw", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(raw).items() if hyperparameters(mbpo_arm).get(k) != v}
    raw_settings = mbpo_settings.replace({"standardize_targets": False})
    assert changed.pop("policy_kwargs") == {**mbpo_arm.policy_kwargs, "model_settings": raw_settings}
    assert changed == {"model_kwargs": {"holdout_metric": "mse", "bootstrap": True, "standardize_targets": False}}
    assert raw.dynamics.standardize_targets is False and mbpo_arm.dynamics.standardize_targets is True
    assert [s.name for s in study.STUDIES["hopper_ab9"].runs] == ["mbpo-raw_0", "mbpo-raw_1"]
    k5 = study.make_agent("mbpo-k5", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(k5).items() if hyperparameters(mbpo_arm).get(k) != v}
    assert changed == {"rollout_length": (5000, 15000, 1, 5)} and k5.model_pipeline.trainer.bootstrap
    assert [(s.name, s.steps) for s in study.STUDIES["hopper_ab10"].runs] == [
        ("mbpo-k5_0", 30_000),
        ("mbpo-k5_1", 30_000),
    ]
    maac_loss = study.make_agent("mbpo-k5-maac", ENV, env, 0)
    changed = {k: v for k, v in hyperparameters(maac_loss).items() if hyperparameters(k5).get(k) != v}
    assert changed == {"horizon": 3, "actor_grad_clip_value": 5.0} and maac_loss.planner is None
    assert (maac_loss.horizon, maac_loss.actor_grad_clip_value) == (3, 5.0) == (nll.horizon, nll.actor_grad_clip_value)
    assert [(s.name, s.steps) for s in study.STUDIES["hopper_ab11"].runs] == [
        ("mbpo-k5-maac_0", 30_000),
        ("mbpo-k5-maac_1", 30_000),
    ]
    continued = study.STUDIES["hopper_ab8_75k"].runs  # hopper_ab8's runs, continued: the same names and files
    assert [(s.name, s.steps) for s in continued] == [("mbpo_0", 75_000), ("mbpo_1", 75_000)]
    assert all(dict(s.overrides) == {"rollout_length": mbpo_arm.rollout_length} for s in continued)
    longer = study.STUDIES["hopper_ab4_30k"].runs  # hopper_ab4's runs, continued: the same names and files
    assert [s.name for s in longer] == [s.name for s in study.STUDIES["hopper_ab4"].runs]
    assert [s.steps for s in longer] == [30_000, 30_000]
    assert [s.name for s in study.STUDIES["hopper_ab3"].runs] == [
        "maac-mbpo-nll-h1_0",
        "maac-mbpo-nll-h1_1",
        "maac-mbpo-nll-np20_0",
        "maac-mbpo-nll-np20_1",
    ]
    assert [s.name for s in study.STUDIES["hopper_ab"].runs] == [
        "maac-mbpo_0",
        "maac-mbpo-ent1_0",
        "maac-mbpo_1",
        "maac-mbpo-ent1_1",
    ]


def test_the_learned_termination_arm_changes_only_the_rule_and_its_studies_keep_the_first_studys_files():
    """Issue 33's pomp-learned arm is pomp with termination_fn="learned" (Hopper has a written rule)."""
    from sb3_pomp.learned_termination import LearnedTermination
    from sb3_pomp.termination import HopperTermination

    env = make_vec_env(ENV, n_envs=1, seed=0)
    pomp, learned, rule = (
        study.make_agent(arm, ENV, env, 0, compile_updates=False) for arm in ("pomp", "pomp-learned", "pomp-rule")
    )
    assert hyperparameters(rule) == hyperparameters(pomp) and rule.planner_kwargs == pomp.planner_kwargs
    assert isinstance(rule.termination_fn, HopperTermination) and not rule._learned_termination
    assert isinstance(pomp.termination_fn, HopperTermination) and not pomp._learned_termination
    assert isinstance(learned.termination_fn, LearnedTermination) and learned._learned_termination
    assert learned.policy.planner.rule.termination_fn is learned.termination_fn
    changed = {k: v for k, v in hyperparameters(learned).items() if hyperparameters(pomp).get(k) != v}
    assert changed.pop("policy_kwargs") == {**pomp.policy_kwargs, "termination_kwargs": {}}  # the classifier's
    assert changed == {"_learned_termination": True} and learned.planner_kwargs == pomp.planner_kwargs
    assert [s.name for s in study.STUDIES["learned_pendulum"].runs] == [f"pomp-learned_{i}" for i in range(3)]
    assert [s.name for s in study.STUDIES["hopper_learned"].runs] == ["pomp-learned_0", "pomp-rule_0"]
    assert study.RunPaths(*dirs(Path("r")), ENV, study.STUDIES["hopper_learned"].runs[1]).csv.name == (
        "learning_Hopper-v5_pomp-rule_0.csv"
    )


def test_a_zoo_linear_learning_rate_follows_the_zoos_budget_across_chunks_and_resumes(tmp_path):
    """The lunar study (no written termination rule): SAC with the zoo's LunarLanderContinuous-v3 entry, whose
    ``lin_7.3e-4`` decays over the zoo's 500k steps whatever the chunks a run learns in; POMP with pomp.yml's
    default entry and a learned rule."""
    from sb3_pomp.learned_termination import LearnedTermination

    env_id = "LunarLanderContinuous-v3"
    assert [s.name for s in study.STUDIES["lunar"].runs] == ["sac_0", "pomp_0", "sac_1", "pomp_1"]
    env = make_vec_env(env_id, n_envs=1, seed=0)
    pomp = study.make_agent("pomp", env_id, env, 0, compile_updates=False)
    assert isinstance(pomp.termination_fn, LearnedTermination) and pomp.horizon == 4  # the default entry's H

    def small_zoo_sac(arm: str, env_id: str, env: Any, seed: int) -> SAC:
        agent = study.make_agent(arm, env_id, env, seed)
        assert agent.zoo_linear_rate == (7.3e-4, 500_000) and agent.learning_rate == pytest.approx(7.3e-4)
        assert agent.policy_kwargs["net_arch"] == [400, 300] and agent.tau == 0.01
        agent.learning_starts, agent.batch_size = 100, 32  # train from step 100, in a test's time
        return agent

    with pytest.raises(ValueError, match="only 'lin_<value>'"):
        arms.zoo_linear_rate("exp_1e-3", 1000)
    for steps in (200, 400):  # two processes: the second resumes the first's checkpoint
        study.run(env_id, study.RunSpec("sac", 0, steps), *dirs(tmp_path), eval_freq=200, n_eval=1, make=small_zoo_sac)
    paths = study.RunPaths(*dirs(tmp_path), env_id, study.RunSpec("sac", 0, 400))
    agent = SAC.load(paths.at(400, ".zip"), device="cpu")
    agent.load_replay_buffer(paths.at(400, ".pkl"))
    assert tuple(agent.zoo_linear_rate) == (7.3e-4, 500_000)
    # Box2D has no exact env snapshot: the resume at 200 went on from a new episode, the old one truncated there.
    assert json.loads(paths.meta.read_text())["inexact_resumes"] == [200]
    buffer = agent.replay_buffer
    assert buffer.dones[199, 0] == 1.0 and buffer.timeouts[199, 0] == 1.0
    assert buffer.timeouts[:400].sum() == 1.0  # LunarLander's 1000-step limit is not reached in 400 steps
    # The last chunk (steps 200-400) trained at the zoo's rate at step 200, not SB3's restarted progress.
    assert agent.actor.optimizer.param_groups[0]["lr"] == pytest.approx(7.3e-4 * (1 - 200 / 500_000))
    assert agent.critic.optimizer.param_groups[0]["lr"] == pytest.approx(7.3e-4 * (1 - 200 / 500_000))


def test_sac_arm_does_not_import_rl_zoo3():
    """Importing rl_zoo3 patches gymnasium's TimeLimit: the zoo arms read its files without importing it."""
    code = (
        "import sys, gymnasium\n"
        "from stable_baselines3.common.env_util import make_vec_env\n"
        "from benchmarks.study import make_agent\n"
        "time_limit = gymnasium.wrappers.TimeLimit\n"
        "agent = make_agent('sac', 'Hopper-v5', make_vec_env('Hopper-v5', n_envs=1, seed=0), 0)\n"
        "assert agent.learning_starts == 10000, agent.learning_starts\n"
        "assert 'rl_zoo3' not in sys.modules, sorted(m for m in sys.modules if m.startswith('rl_zoo3'))\n"
        "assert gymnasium.wrappers.TimeLimit is time_limit\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]


def test_a_run_done_by_its_tracked_csv_is_done_without_checkpoints(runs, tmp_path):
    """On a new machine (no checkpoints) a finished run's CSV in git says it is done: no lane runs it again."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    spec = study.RunSpec("sac", 0, 600)
    paths = study.RunPaths(results, checkpoints, ENV, spec)
    assert study._run_is_done(paths)
    for file in checkpoints.iterdir():
        file.unlink()
    assert study.read_meta(paths) is None and study._run_is_done(paths)  # from the CSV alone
    longer = study.RunPaths(results, checkpoints, ENV, study.RunSpec("sac", 0, 10_000))
    assert not study._run_is_done(longer)


def test_lanes_are_handed_only_the_unfinished_runs(runs, tmp_path):
    """``launch`` names the unfinished runs for the lanes, so a lane at an older commit never re-runs a done one."""
    results, checkpoints = copy_of(runs["A"], tmp_path)
    mini = study.Study("mini", ENV, (study.RunSpec("sac", 0, 600), study.RunSpec("sac", 1, 600)))
    for file in checkpoints.iterdir():
        file.unlink()  # a finished run whose checkpoints are gone: only its tracked CSV says it is done
    assert study.unfinished_runs(mini, results, checkpoints) == ["sac_1"]
    assert study.unfinished_runs(mini, results, checkpoints, only=["sac_0"]) == []
    longer = study.Study("longer", ENV, (study.RunSpec("sac", 0, 10_000),))
    assert study.unfinished_runs(longer, results, checkpoints) == ["sac_0"]


def test_compile_updates_follow_the_compiler_on_the_path(tmp_path):
    """'auto' compiles the whole update only where a C++ compiler is found (and says which); 'off' never does."""
    empty, with_gxx = tmp_path / "empty", tmp_path / "bin"
    empty.mkdir(), with_gxx.mkdir()
    (with_gxx / "g++").write_text("#!/bin/sh\n")
    (with_gxx / "g++").chmod(0o755)
    assert study.resolve_compile_updates("auto", {"PATH": str(with_gxx)}) == (
        "update",
        f"compile_updates: 'update' (each update one torch.compile graph; C++ compiler {with_gxx / 'g++'})",
    )
    mode, message = study.resolve_compile_updates("auto", {"PATH": str(empty)})
    assert mode is False and "no C++ compiler" in message
    assert study.resolve_compile_updates("off", {"PATH": str(with_gxx)})[0] is False
    with pytest.raises(ValueError, match="compile_updates must be one of"):
        study.resolve_compile_updates("on")
    assert study.STUDIES["halfcheetah"].compile_updates == "auto" and study.STUDIES["hopper"].compile_updates == "off"


def test_walker2d_baselines_take_the_zoos_walker2d_entries():
    """Issue 31's Walker2d references: SAC (3 seeds to 100k) and CrossQ (one seed to 30k) with the zoo's Walker2d-v4
    entries on Walker2d-v5, the same observations and rewards as the POMP arms' task."""
    runs = study.STUDIES["walker2d_baselines"].runs
    assert [(s.name, s.steps) for s in runs] == [
        ("sac_0", 100_000),
        ("crossq_0", 30_000),
        ("sac_1", 100_000),
        ("sac_2", 100_000),
    ]
    env_id = "Walker2d-v5"
    env = make_vec_env(env_id, n_envs=1, seed=0)
    sac = study.make_agent("sac", env_id, env, 0)
    assert sac.learning_starts == 10_000 and sac.observation_space.shape == (17,)
    crossq = study.make_agent("crossq", env_id, env, 0)
    assert (crossq.learning_rate, crossq.learning_starts, crossq.policy_delay) == (1e-3, 5000, 3)
    assert crossq.policy_kwargs["net_arch"] == {"pi": [256, 256], "qf": [2048, 2048]}


@pytest.mark.parametrize("name", sorted(study.STUDIES))
def test_a_lanes_run_command_carries_the_whole_run_spec(name):
    """What a lane starts resolves to the study's own run spec, overrides included: hopper_ab8_75k's lanes started
    ``run --env --arm --seed --steps`` and so lost MBPO's rollout schedule (its runs rolled 1 step from 35k to 49k)."""
    s = study.STUDIES[name]
    for spec in s.runs:
        command = study.run_command(s, spec, 1, Path("r"), Path("c"))
        assert command[1:4] == ["-m", "benchmarks.study", "run"]
        args = study.parser().parse_args(command[3:])
        assert study.resolve_run(args) == (s.env_id, spec, s.compile_updates)
        assert (args.threads, args.results, args.checkpoints) == (1, Path("r"), Path("c"))
    if name == "hopper_ab8_75k":
        assert all(dict(spec.overrides)["rollout_length"] == (30_143, 160_143, 1, 15) for spec in s.runs)


def test_a_run_outside_a_study_and_a_wrong_run_name():
    args = study.parser().parse_args(["run", "--env", ENV, "--arm", "sac", "--seed", "2", "--steps", "300"])
    assert study.resolve_run(args) == (ENV, study.RunSpec("sac", 2, 300), "off")
    with pytest.raises(SystemExit, match="study hopper_ab8_75k has no run 'mbpo_2'; its runs: mbpo_0, mbpo_1"):
        study.resolve_run(study.parser().parse_args(["run", "--study", "hopper_ab8_75k", "--run", "mbpo_2"]))
    with pytest.raises(SystemExit, match="run needs --study and --run"):
        study.resolve_run(study.parser().parse_args(["run", "--arm", "sac"]))


def test_a_study_started_again_keeps_its_earlier_commit_and_where_each_run_was(runs, tmp_path):
    results, checkpoints = copy_of(runs["A"], tmp_path)
    mini = study.Study("mini", ENV, (study.RunSpec("pomp", 0, 400), study.RunSpec("sac", 1, 600)))
    earlier = {"commit": "a" * 40, "started": "2026-12-21 20:40", "runs": ["x"], "history": [{"commit": "b" * 40}]}
    history = study.continued_history(mini, earlier, results, checkpoints)
    assert history[0] == {"commit": "b" * 40}
    assert {k: history[1][k] for k in ("commit", "started", "runs")} == {
        k: earlier[k] for k in ("commit", "started", "runs")
    }
    assert history[1]["steps_reached"] == {"pomp_0": 300, "sac_1": 0}
