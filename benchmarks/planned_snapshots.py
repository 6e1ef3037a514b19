"""
Decision-time planning on a study's snapshots: does D3P hold a gait that the policy alone loses?

The Hopper learners of issue 31 hop at 2.1-2.3 m/s from 15k steps, then every episode dives after 190-260 steps
(``collected_episodes``), and their models foresee the dive 5-10 steps ahead. POMP's planner steers through that
model at decision time. Here a MAAC snapshot (or a POMP one) gets the ``pomp`` arm's planner (``pomp.yml``'s
``planner`` and ``planner_kwargs`` for the study's env, the default decision rule: POMP's evaluation decision) and
plays the same deterministic episodes twice, once with its policy alone and once with the planner, paired by episode
seed (the learning study's evaluation protocol, one episode per row).

    python -m benchmarks.planned_snapshots --study hopper_ab4_30k --runs maac-mbpo-nll-k5_0 maac-mbpo-nll-k5_1 \\
        --steps 30000 --episodes 5 --tag _k5
    python -m benchmarks.planned_snapshots ... --planner-kwargs '{"horizon": 10}' --tag _k5_h10   # D3P, H = 10
    python -m benchmarks.planned_snapshots ... --planner cem --planner-kwargs '{"horizon": 10}' --tag _k5_cem

Per episode it records the return, the length, whether the body fell (``terminated``), the mean forward speed and
the planner's seconds per decision. Rows are appended as each episode ends; a restarted command skips the (run,
step, decision, seed) rows already there. Writes ``planned_snapshots_<env><tag>.csv``, ``..._summary.csv`` (per
run, step and decision), a PNG and ``..._machine.json`` (with the commit that trained the snapshots).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.arms import pomp_hyperparams
from benchmarks.collected_episodes import forward_speed_index
from benchmarks.common import (
    RESULTS,
    append_row,
    default_checkpoints,
    env_file_name,
    machine_info,
    policy_alone,
    write_rows,
)
from benchmarks.critic_targets import load_at
from benchmarks.study import STUDIES, RunPaths

COLUMNS = ["run", "timestep", "decision", "seed", "return", "length", "terminated", "speed", "distance", "decision_s"]
SUMMARY_COLUMNS = ["run", "timestep", "decision", "episodes", "return_mean", "return_min", "return_max"]
SUMMARY_COLUMNS += ["length_mean", "falls", "speed_mean", "decision_s"]
DECISIONS = ("policy", "planner")
#: Planners that need no gradient of the dynamics: the only ones the oracle (the real env as the model) can run.
ORACLE_PLANNERS = ("cem", "mppi", "random_shooting")


def attach_planner(
    model: Any, env_id: str, planner_kwargs: dict[str, Any] | None = None, planner: str | None = None
) -> dict[str, Any]:
    """
    Give ``model`` a planner with the default decision rule and return the planner's arguments: the ``pomp`` arm's
    for ``env_id`` (``pomp.yml``'s ``planner`` and ``planner_kwargs``, updated by ``planner_kwargs``), or, when
    ``planner`` names another one (e.g. ``"cem"``), that planner with ``planner_kwargs`` alone.
    """
    entry = pomp_hyperparams(env_id)
    own = entry.get("planner", "d3p")
    if planner is None or planner == own:
        planner, kwargs = own, {**(entry.get("planner_kwargs") or {}), **(planner_kwargs or {})}
    else:
        kwargs = dict(planner_kwargs or {})
    model.set_planner(planner, None, **kwargs)
    return {"planner": planner, **kwargs}


def play(act: Any, env: Any, seed: int, speed_index: int) -> dict[str, Any]:
    """
    One episode of ``act(obs) -> env action`` from ``env.reset(seed)``;
    ``speed`` is the mean of the observation's entry ``speed_index`` (:func:`forward_speed_index`), ``distance`` how
    far the body moved forward.
    """
    obs, _ = env.reset(seed=seed)
    x0 = float(env.unwrapped.data.qpos[0])
    total, length, terminated, truncated, speeds = 0.0, 0, False, False, []
    start = time.perf_counter()
    while not (terminated or truncated):
        action = act(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, length = total + float(reward), length + 1
        speeds.append(float(obs[speed_index]))
    seconds = time.perf_counter() - start
    return dict(
        seed=seed,
        length=length,
        terminated=int(terminated),
        speed=float(np.mean(speeds)),
        distance=float(env.unwrapped.data.qpos[0]) - x0,
        decision_s=seconds / length,
        **{"return": total},
    )


class RealDynamics:
    """
    The real env as the planning problem's dynamics, ``(obs [B, n], act [B, m]) -> (next_obs, reward)``: each row's
    MuJoCo state is set from its observation (``critic_targets.set_planar_state``: exact for Hopper unless a velocity
    was clipped) and stepped once with its action, one row at a time (a benchmark oracle, not a batched model).
    No gradient flows through it, so only the sampling planners (:data:`ORACLE_PLANNERS`) can plan with it.
    """

    def __init__(self, env_id: str, agent: Any) -> None:
        import gymnasium as gym

        self.env, self.agent = gym.make(env_id), agent
        self.env.reset(seed=0)

    def __call__(self, obs: Any, act: Any) -> tuple[Any, Any]:
        import torch as th

        from benchmarks.common import env_action
        from benchmarks.critic_targets import set_planar_state

        states, rewards = [], []
        for x, a in zip(obs.detach().cpu().numpy(), act.detach().cpu().numpy()):
            set_planar_state(self.env, x)
            next_obs, reward, *_ = self.env.unwrapped.step(env_action(self.agent, a))
            states.append(next_obs)
            rewards.append(reward)
        return th.as_tensor(np.array(states), dtype=obs.dtype), th.as_tensor(np.array(rewards), dtype=obs.dtype)


def oracle_act(model: Any, dynamics: RealDynamics) -> Any:
    """
    ``obs -> env action`` of the attached planner on the agent's own planning problem (its critic at the last step,
    its policy as the initial plan, its termination rule, the evaluation decision's conservative term) with the real
    env in place of the model: what planning could do with a perfect model and this critic.
    """
    import torch as th

    from benchmarks.common import env_action
    from sb3_pomp.planning import PLANNERS

    decision = model.policy.planner
    if not isinstance(decision.planner, tuple(PLANNERS[name] for name in ORACLE_PLANNERS)):
        name = type(decision.planner).__name__
        raise ValueError(f"the oracle needs a sampling planner ({ORACLE_PLANNERS}), not {name}: pass --planner cem")

    model.policy.set_training_mode(False)  # as predict does

    def act(obs: Any) -> Any:
        with th.no_grad():
            problem = decision.problem(model.policy, True)
            problem.dynamics = dynamics
            x = th.as_tensor(obs, dtype=th.float32).reshape(1, -1)
            first = decision.planner.plan(x, problem, deterministic=True).first_action
        return env_action(model, first.numpy()[0])

    return act


def _done(path: Path) -> set[tuple[str, int, str, int]]:
    if not path.exists():
        return set()
    with path.open() as f:
        return {(r["run"], int(r["timestep"]), r["decision"], int(r["seed"])) for r in csv.DictReader(f)}


def play_snapshot(
    model: Any,
    env_id: str,
    run: str,
    timestep: int,
    seeds: list[int],
    out: Path,
    decisions: tuple[str, ...] = DECISIONS,
) -> list[dict[str, Any]]:
    """
    Play each of ``seeds`` with each of ``decisions`` (the policy alone, the attached planner on the model, the same
    planner on the real env: ``"oracle"``, :func:`oracle_act`; all deterministic), interleaved by seed so
    that a slow stretch of the machine weighs on both alike; append each finished episode to ``out``, skipping the
    rows it already holds, and return the new rows.
    """
    import gymnasium as gym

    env, speed_index, done, rows = gym.make(env_id), forward_speed_index(env_id), _done(out), []

    def predict(obs: Any) -> Any:  # the policy alone inside policy_alone, else with the attached planner
        return model.predict(obs, deterministic=True)[0]

    acts = {"policy": predict, "planner": predict}
    if "oracle" in decisions:
        acts["oracle"] = oracle_act(model, RealDynamics(env_id, model))
    for seed in seeds:
        for decision in decisions:
            if (run, timestep, decision, seed) in done:
                continue
            with policy_alone(model) if decision == "policy" else contextlib.nullcontext():
                cell = play(acts[decision], env, seed, speed_index)
            row = {"run": run, "timestep": timestep, "decision": decision, **cell}
            append_row(out, row, COLUMNS)
            rows.append(row)
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
    env.close()
    return rows


def summarise(path: Path) -> list[dict[str, Any]]:
    """Per run, step and decision: the episodes' mean, min and max return, mean length, falls and speed."""
    import pandas as pd

    frame = pd.read_csv(path)
    rows = []
    for (run, timestep, decision), g in frame.groupby(["run", "timestep", "decision"], sort=True):
        rows.append(
            dict(
                run=run,
                timestep=int(timestep),
                decision=decision,
                episodes=len(g),
                return_mean=float(g["return"].mean()),
                return_min=float(g["return"].min()),
                return_max=float(g["return"].max()),
                length_mean=float(g["length"].mean()),
                falls=int(g["terminated"].sum()),
                speed_mean=float(g["speed"].mean()),
                decision_s=float(g["decision_s"].median()),
            )
        )
    return rows


def plot(path: Path, out: Path) -> None:
    """Each episode's return, the policy's against the planner's (and the oracle's) on the same seed."""
    import matplotlib
    import pandas as pd

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = pd.read_csv(path)
    paired = frame.pivot_table(index=["run", "timestep", "seed"], columns="decision", values="return")
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for (run, timestep), g in paired.groupby(level=["run", "timestep"]):
        for decision, marker in (("planner", "o"), ("oracle", "x")):
            if decision in g:
                label = f"{run} at {int(timestep) // 1000}k, {decision}"
                ax.scatter(g["policy"], g[decision], label=label, s=25, marker=marker)
    top = float(np.nanmax(paired.to_numpy())) if len(paired) else 1.0
    ax.plot([0, top], [0, top], color="k", lw=0.8)
    ax.set_xlabel("return, policy alone")
    ax.set_ylabel("return, planned (same episode seed)")
    ax.set_title("Decision-time planning on study snapshots")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def write_machine_file(path: Path, info: dict[str, Any]) -> None:
    """
    Write ``info`` (this invocation's machine, commit and arguments) to ``path``, keeping under ``"invocations"``
    those of every earlier invocation that wrote there: a CSV filled by several resumed or extended commands names
    the code and arguments of each.
    """
    earlier: list[dict[str, Any]] = []
    if path.exists():
        old = json.loads(path.read_text())
        earlier = old.get("invocations") or [{k: old.get(k) for k in ("date", "commit", "arguments")}]
    this = {k: info.get(k) for k in ("date", "commit", "arguments")}
    path.write_text(json.dumps({**info, "invocations": [*earlier, this]}, indent=2) + "\n")


def main(argv: list[str] | None = None) -> None:
    import torch as th

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False
    )
    parser.add_argument("--study", required=True, choices=sorted(STUDIES))
    parser.add_argument("--runs", nargs="+", required=True, help="run names of the study, e.g. maac-mbpo-nll-k5_0")
    parser.add_argument("--steps", nargs="+", type=int, required=True, help="snapshot steps (every 10k, or the last)")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1000, help="the first episode seed")
    parser.add_argument("--planner", default=None, help="another planner than pomp.yml's (e.g. cem, mppi)")
    parser.add_argument("--planner-kwargs", type=json.loads, default=None, help="e.g. '{\"n_iterations\": 3}'")
    parser.add_argument("--oracle", action="store_true", help="also the planner with the real env as its model")
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    study = STUDIES[args.study]
    specs = {spec.name: spec for spec in study.runs}
    unknown = sorted(set(args.runs) - set(specs))
    if unknown:
        raise SystemExit(f"{unknown} are not runs of {args.study}: {sorted(specs)}")
    stem = RESULTS / f"planned_snapshots_{env_file_name(study.env_id)}{args.tag}"
    out = stem.with_suffix(".csv")
    seeds = list(range(args.seed, args.seed + args.episodes))
    planner_kwargs: dict[str, Any] = {}
    for run in args.runs:
        paths = RunPaths(RESULTS, default_checkpoints(), study.env_id, specs[run])
        for timestep in args.steps:
            model = load_at(paths, timestep)
            planner_kwargs = attach_planner(model, study.env_id, args.planner_kwargs, args.planner)
            decisions = (*DECISIONS, "oracle") if args.oracle else DECISIONS
            play_snapshot(model, study.env_id, run, timestep, seeds, out, decisions)
    write_rows(Path(f"{stem}_summary.csv"), summarise(out), SUMMARY_COLUMNS)
    plot(out, stem.with_suffix(".png"))
    info = machine_info() | {"arguments": vars(args), "planner_kwargs": planner_kwargs}
    study_file = RESULTS / f"study_{study.name}_machine.json"
    if study_file.exists():  # the code that trained the snapshots (this file's "commit" is the measurement's)
        info["snapshots_trained_at_commit"] = json.loads(study_file.read_text())["commit"]
    write_machine_file(Path(f"{stem}_machine.json"), info)


if __name__ == "__main__":
    main()
