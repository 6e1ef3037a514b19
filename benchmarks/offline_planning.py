"""
The paper's Fig. 4 study with real returns: D3P on top of fixed SB3 SAC policies on Hopper-v5.

The policies are snapshots of one SAC run (the learning study's ``sac`` seed 0, ``benchmarks/study.py``,
forked at 100k steps into the study ``hopper_sac_long`` and trained on toward 300k), picked by their
evaluation return; the models are ensembles fitted on the first 10k, 30k and 100k
transitions of that run's replay buffer (Fig. 4a's "model ik"). Every row plays the same episode seeds with
the policy alone and with the planner, so the improvement is paired by seed.

    python -m benchmarks.offline_planning fit        # fit (and keep) the three models
    python -m benchmarks.offline_planning run --grid a    # Fig. 4a: every policy x model, D3P default, 20 episodes
    python -m benchmarks.offline_planning run --grid b    # Fig. 4b/c + baselines: best policy, paper settings
    python -m benchmarks.offline_planning run --grid c    # D3P default + uncertainty penalty / no conservative term
    python -m benchmarks.offline_planning run --grid d    # the paper's settings (compiled) on the weaker policies
    python -m benchmarks.offline_planning run --grid e    # a candidate default (6 x 16, the paper's clip) everywhere
    python -m benchmarks.offline_planning report
    python -m benchmarks.offline_planning pack       # keep the picked policies and the models in results/resume/
    python -m benchmarks.offline_planning latency    # the wrapper's decision cost vs POMP.predict
    python -m benchmarks.offline_planning diagnose --policy-step 140000 --model 30000   # why it helps or hurts

Run it from a worktree of a fixed commit with ``SB3_POMP_RESULTS`` and ``SB3_POMP_STUDY_DIR`` pointing at
the main checkout's ``benchmarks/results`` and checkpoints, as the learning studies do. Rows are resumable:
each finished episode is appended to the CSV at once, and a restarted run skips the (row, seed) pairs
already there. Results: ``benchmarks/results/offline_planning_Hopper-v5.csv`` (+ PNG,
``_summary.csv`` and ``offline_planning_machine.json``; ``diagnose`` writes ``offline_planning_diagnose_machine.json``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, machine_info, real_decision_return, real_plan, record_episode

ENV_ID = "Hopper-v5"
#: The SAC run (``python -m benchmarks.study ... --study hopper_sac_long``): the learning study's sac_0 forked at
#: 100k steps and trained on toward 300k with a buffer that never wraps.
STUDY_STEM = f"{ENV_ID}_sac_long_0"
STUDY_CSV = f"long_{ENV_ID}_sac_0.csv"
MODEL_SIZES = (10_000, 30_000, 100_000)
COLUMNS = ["row", "policy_step", "policy_train_return", "model", "planner", "seed", "policy", "planned", "planner_s"]
#: The paper's D3P (Table 1, Hopper): 10 iterations x 64 step sizes, clip 0.025, Delta_max 20.
PAPER = dict(n_iterations=10, n_step_sizes=64, step_clip=0.025, max_improvement=20.0)


@dataclass(frozen=True)
class Row:
    """One configuration: a policy snapshot, a model, a planner and its settings."""

    name: str
    policy_step: int
    model: int
    planner: str = "d3p"
    planner_kwargs: dict[str, Any] = field(default_factory=dict)
    conservative_coef: float = 0.1
    uncertainty_coef: float = 0.0
    terminal_action: str = "plan"
    n_episodes: int = 20


def checkpoints_dir() -> Path:
    from benchmarks.common import default_checkpoints

    return default_checkpoints()


def policy_snapshots() -> dict[int, float]:
    """Snapshot step -> the study's 10-episode evaluation return at that step (policy alone)."""
    rows = list(csv.DictReader((RESULTS / STUDY_CSV).open()))
    returns = {int(r["timestep"]): float(r["mean_return"]) for r in rows if r["decision"] == "policy"}
    return {
        int(p.name.split("_")[-2]): returns.get(int(p.name.split("_")[-2]), math.nan)
        for p in checkpoints_dir().glob(f"{STUDY_STEM}_*_steps.zip")
    }


def pick_policies(snapshots: dict[int, float], targets: tuple[float, ...] = (1000.0, 2000.0)) -> list[int]:
    """The snapshots closest to each target return, then the best one (Fig. 4a's three policy clusters)."""
    chosen: list[int] = []
    for target in targets:
        step = min(snapshots, key=lambda s: abs(snapshots[s] - target))
        if step not in chosen:
            chosen.append(step)
    best = max(snapshots, key=lambda s: snapshots[s])
    if best not in chosen:
        chosen.append(best)
    return chosen


def model_path(n: int) -> Path:
    return checkpoints_dir() / f"offline_model_{ENV_ID}_{n // 1000}k.zip"


def _buffer_path() -> Path:
    meta = json.loads((checkpoints_dir() / f"{STUDY_STEM}_resume.json").read_text())
    return checkpoints_dir() / f"{STUDY_STEM}_resume_{meta['timestep']}.pkl"


def fit_models(sizes: tuple[int, ...] = MODEL_SIZES, seed: int = 0) -> list[dict[str, Any]]:
    """
    Fit one ensemble per size on the first ``n`` transitions of the SAC run's buffer and save it.

    The smallest model is fitted from scratch (MBPO's early-stopping rule); each larger one goes on from the
    previous model's weights on its larger data set, as a model inside a training run does from refit to
    refit (the paper's "model ik" is the model of the ik-th refit). From scratch, the 100k model needs
    ~100 epochs of ~20-30 s on these cores; warm-started it needs a few.
    """
    import copy

    from stable_baselines3 import SAC

    from sb3_pomp.model_trainer import EnsembleTrainer
    from sb3_pomp.planned import PlannedAgent

    out = []
    snapshots = policy_snapshots()
    agent_zip = checkpoints_dir() / f"{STUDY_STEM}_{max(snapshots)}_steps.zip"
    agent = SAC.load(agent_zip, device="cpu")
    agent.load_replay_buffer(_buffer_path())
    previous: EnsembleTrainer | None = None  # the last model with its trainer (settings and Adam state)
    for n in sizes:
        if model_path(n).exists():
            previous = PlannedAgent.load(model_path(n), agent=agent, env=ENV_ID).dynamics_trainer
            continue
        if agent.replay_buffer.size() < n:
            print(f"model {n}: the buffer holds only {agent.replay_buffer.size()} transitions, skipped")
            continue
        start = time.perf_counter()
        warm = previous is not None
        if previous is None:
            planned = PlannedAgent(agent, env=ENV_ID, n_transitions=n, seed=seed)
        else:
            trainer = copy.deepcopy(previous)  # a copy of the model and of its optimiser state
            planned = PlannedAgent(agent, trainer.ensemble, env=ENV_ID)
            planned.dynamics_trainer = trainer
            planned.fit_dynamics(n_transitions=n, seed=seed)
        info = planned.fit_info
        planned.save(model_path(n), agent_path=agent_zip)
        previous = planned.dynamics_trainer
        record = dict(
            model=n,
            warm_start=warm,
            epochs=info.epochs,
            holdout_mse=info.holdout_mse,
            seconds=round(time.perf_counter() - start, 1),
        )
        print(record, flush=True)
        out.append(record)
        models_csv = RESULTS / f"offline_planning_{ENV_ID}_models.csv"
        new_file = not models_csv.exists()
        with models_csv.open("a") as f:
            if new_file:
                f.write(",".join(record) + "\n")
            f.write(",".join(str(v) for v in record.values()) + "\n")
    return out


def grid_a(policies: list[int]) -> list[Row]:
    return [
        Row(f"a_p{p // 1000}k_m{m // 1000}k", p, m) for p in policies for m in MODEL_SIZES if model_path(m).exists()
    ]


def grid_b(best: int, models: tuple[int, ...] = (30_000, 100_000)) -> list[Row]:
    rows = []
    for m in models:
        tag = f"p{best // 1000}k_m{m // 1000}k"
        for n_d in (0, 2, 4, 6, 8, 10):
            rows.append(Row(f"b_nd{n_d}_{tag}", best, m, "d3p", {**PAPER, "n_iterations": n_d}, n_episodes=10))
        rows.append(Row(f"c_noconservative_{tag}", best, m, "d3p", PAPER, conservative_coef=0.0, n_episodes=10))
        rows.append(Row(f"u_uncertainty_{tag}", best, m, "d3p", PAPER, uncertainty_coef=1.0, n_episodes=10))
        rows.append(Row(f"cem_{tag}", best, m, "cem", {"budget": "d3p_paper"}, n_episodes=10))
        rows.append(Row(f"mppi_{tag}", best, m, "mppi", {"budget": "d3p_paper"}, n_episodes=10))
    return rows


def grid_c(best: int, models: tuple[int, ...] = (30_000, 100_000)) -> list[Row]:
    """Diagnostic variants of D3P's default on the best policy: the uncertainty penalty, no conservative term."""
    rows = []
    for m in models:
        tag = f"p{best // 1000}k_m{m // 1000}k"
        for beta in (1.0, 3.0):
            rows.append(Row(f"cu{beta:g}_{tag}", best, m, uncertainty_coef=beta, n_episodes=10))
        rows.append(Row(f"cc0_{tag}", best, m, conservative_coef=0.0, n_episodes=10))
        rows.append(Row(f"ctpolicy_{tag}", best, m, terminal_action="policy", n_episodes=10))
    return [r for r in rows if model_path(r.model).exists()]


def grid_d(policies: list[int], model: int = 30_000) -> list[Row]:
    """D3P at the paper's settings (compiled) on the weaker policies: does the safer setting keep their gains?"""
    return [
        Row(f"d_paper_p{p // 1000}k_m{model // 1000}k", p, model, "d3p", {**PAPER, "compile": True}, n_episodes=10)
        for p in policies[:-1]
    ]


#: A candidate default between sb3_pomp's (3 iterations x 4 step sizes, clip 0.25/3) and the paper's (10 x 64,
#: clip 0.025): the paper's per-iteration trust region, N_d = 6 (where grid b's gain stopped growing), 16 step sizes.
MIDDLE = {"n_iterations": 6, "n_step_sizes": 16, "step_clip": 0.025, "compile": True}


def grid_e(policies: list[int]) -> list[Row]:
    """The candidate default :data:`MIDDLE` on every policy with the 30k model, and on the best with the 100k."""
    rows = [Row(f"e_middle_p{p // 1000}k_m30k", p, 30_000, "d3p", MIDDLE, n_episodes=10) for p in policies]
    rows.append(Row(f"e_middle_p{policies[-1] // 1000}k_m100k", policies[-1], 100_000, "d3p", MIDDLE, n_episodes=10))
    return rows


def _done(csv_path: Path) -> set[tuple[str, int]]:
    if not csv_path.exists():
        return set()
    return {(r["row"], int(r["seed"])) for r in csv.DictReader(csv_path.open())}


def _planner_kwargs(row: Row) -> dict[str, Any]:
    from sb3_pomp.planned import PLANNED_D3P_DEFAULTS_BEFORE

    # D3P rows without their own settings ran with D3P's constructor default (PlannedAgent's default is now the
    # paper's): the keys a row does not set come from there, so that the rows stay as recorded.
    fast = PLANNED_D3P_DEFAULTS_BEFORE if row.planner == "d3p" else {}
    kwargs = {**fast, **row.planner_kwargs}
    if kwargs.get("budget") == "d3p_paper":
        from sb3_pomp.planning import D3PPlanner

        # Equal budget: as many model evaluations as the paper's D3P spends on one decision.
        kwargs["budget"] = D3PPlanner(horizon=3, **PAPER).cost()
    return kwargs


def _deterministic(agent: Any) -> Any:
    return lambda obs: agent.predict(obs, deterministic=True)[0]


def run_rows(rows: list[Row], seed0: int = 0, round_size: int = 5) -> Path:
    """
    Play every row's episodes (same seeds for every row), appending each finished episode to the CSV.

    Episodes go in rounds: seeds ``seed0 .. seed0 + round_size - 1`` of every row first, then the next
    ``round_size`` seeds of every row, so that an interrupted run has a first answer for every row.
    """
    from stable_baselines3 import SAC

    from sb3_pomp.plan import episode_return
    from sb3_pomp.planned import PlannedAgent

    csv_path = RESULTS / f"offline_planning_{ENV_ID}.csv"
    done = _done(csv_path)
    snapshots = policy_snapshots()
    alone_cache: dict[tuple[int, int], float] = {}
    if csv_path.exists():
        for r in csv.DictReader(csv_path.open()):
            alone_cache[(int(r["policy_step"]), int(r["seed"]))] = float(r["policy"])
    else:
        csv_path.write_text(",".join(COLUMNS) + "\n")
    longest = max((row.n_episodes for row in rows), default=0)
    for first in range(seed0, seed0 + longest, round_size):
        for row in rows:
            last = min(first + round_size, seed0 + row.n_episodes)
            seeds = [s for s in range(first, last) if (row.name, s) not in done]
            if not seeds:
                continue
            agent_zip = checkpoints_dir() / f"{STUDY_STEM}_{row.policy_step}_steps.zip"
            agent = SAC.load(agent_zip, device="cpu")
            decision = dict(conservative_coef=row.conservative_coef, uncertainty_coef=row.uncertainty_coef)
            decision["terminal_action"] = row.terminal_action
            kwargs = dict(decision=decision, planner=row.planner, planner_kwargs=_planner_kwargs(row), env=ENV_ID)
            planned = PlannedAgent.load(model_path(row.model), agent=agent, **kwargs)
            print(f"{row.name}: {planned.planner!r}", flush=True)
            act_alone, act_planned = _deterministic(agent), _deterministic(planned)
            for s in seeds:
                key = (row.policy_step, s)
                if key not in alone_cache:
                    alone_cache[key] = episode_return(act_alone, ENV_ID, s)
                start = time.perf_counter()
                planned_return = episode_return(act_planned, ENV_ID, s)
                seconds = time.perf_counter() - start
                values = [row.name, row.policy_step, snapshots.get(row.policy_step, math.nan), row.model]
                values += [row.planner, s, round(alone_cache[key], 2), round(planned_return, 2), round(seconds, 1)]
                with csv_path.open("a") as f:
                    f.write(",".join(str(v) for v in values) + "\n")
                print(f"  seed {s}: policy {alone_cache[key]:.1f} planned {planned_return:.1f} ({seconds:.0f} s)")
    return csv_path


def summarise(csv_path: Path | None = None) -> Any:
    """Per row: episodes, mean returns, the paired improvement and its 95% t-interval."""
    import numpy as np
    import pandas as pd
    from scipy import stats

    df = pd.read_csv(csv_path or RESULTS / f"offline_planning_{ENV_ID}.csv")
    out = []
    for name, g in df.groupby("row", sort=False):
        d = (g["planned"] - g["policy"]).to_numpy()
        half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else math.nan
        out.append(
            dict(
                row=name,
                policy_step=int(g["policy_step"].iloc[0]),
                policy_train_return=float(g["policy_train_return"].iloc[0]),
                model=int(g["model"].iloc[0]),
                planner=g["planner"].iloc[0],
                episodes=len(d),
                policy=float(g["policy"].mean()),
                planned=float(g["planned"].mean()),
                improvement=float(d.mean()),
                ci_low=float(d.mean() - half),
                ci_high=float(d.mean() + half),
                planner_s_per_episode=float(g["planner_s"].mean()),
            )
        )
    return pd.DataFrame(out)


def report() -> Path:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summarise()
    summary.to_csv(RESULTS / f"offline_planning_{ENV_ID}_summary.csv", index=False, float_format="%.1f")
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))

    def bars(ax: Any, x: Any, g: Any, width: float, label: str) -> None:
        err = [g["improvement"] - g["ci_low"], g["ci_high"] - g["improvement"]]
        ax.bar(x, g["improvement"], width=width, label=label)
        ax.errorbar(x, g["improvement"], yerr=np.nan_to_num(err), fmt="none", color="black", capsize=3)

    a = summary[summary["row"].str.startswith("a_")]
    policies = sorted(
        a["policy_step"].unique(), key=lambda p: float(a[a["policy_step"] == p]["policy_train_return"].iloc[0])
    )
    models = sorted(a["model"].unique())
    for i, model in enumerate(models):
        g = a[a["model"] == model].set_index("policy_step").reindex(policies).dropna(subset=["improvement"])
        x = np.array([policies.index(p) for p in g.index]) + (i - (len(models) - 1) / 2) * 0.25
        bars(axes[0], x, g.reset_index(), 0.25, f"model {model // 1000}k")
    labels = [f"{p // 1000}k ({float(a[a['policy_step'] == p]['policy_train_return'].iloc[0]):.0f})" for p in policies]
    axes[0].set_xticks(range(len(policies)), labels)
    axes[0].set_xlabel("SAC policy snapshot (its evaluation return)")
    axes[0].set_ylabel("real return: D3P - policy (95% CI, paired)")
    axes[0].set_title("(a) D3P default on fixed policies (Fig. 4a)")
    b = summary[summary["row"].str.startswith("b_")]
    if len(b):
        for model, g in b.groupby("model"):
            n_d = g["row"].str.extract(r"nd(\d+)")[0].astype(int)
            err = [g["improvement"] - g["ci_low"], g["ci_high"] - g["improvement"]]
            axes[1].errorbar(n_d, g["improvement"], yerr=err, marker="o", capsize=3, label=f"model {model // 1000}k")
        axes[1].set_xlabel("N_d (D3P iterations, paper settings)")
        axes[1].set_title("(b) improvement vs N_d, best policy (Fig. 4b)")
    else:
        best = a.loc[a["policy_train_return"].idxmax(), "policy_step"] if len(a) else None
        variants = summary[(summary["policy_step"] == best) & ~summary["row"].str.startswith("b_")]
        bars(axes[1], np.arange(len(variants)), variants, 0.6, "D3P default and variants")
        axes[1].set_xticks(range(len(variants)), [r.replace(f"_p{best // 1000}k", "") for r in variants["row"]])
        axes[1].tick_params(axis="x", labelrotation=30)
        axes[1].set_title(f"(b) variants on the best policy ({best // 1000}k)")
    for ax in axes:
        ax.axhline(0, color="grey", lw=0.8)
        ax.legend(fontsize=8)
    fig.tight_layout()
    png = RESULTS / f"offline_planning_{ENV_ID}.png"
    fig.savefig(png, dpi=120)
    return png


def latency(n_calls: int = 200) -> list[dict[str, Any]]:
    """
    Decision cost of the wrapper vs POMP's own ``predict`` with the same model and horizon (D3P default).

    The model is the learning study's POMP seed-0 ensemble (its latest checkpoint); the wrapper is timed on
    that POMP agent and on the SAC snapshot, interleaved call by call with POMP's ``predict`` on the same
    observations; medians over ``n_calls``.
    """
    import numpy as np
    from stable_baselines3 import SAC

    from sb3_pomp import POMP
    from sb3_pomp.planned import PLANNED_D3P_DEFAULTS_BEFORE, PlannedAgent

    meta = json.loads((checkpoints_dir() / f"{ENV_ID}_pomp_0_resume.json").read_text())
    pomp = POMP.load(checkpoints_dir() / f"{ENV_ID}_pomp_0_resume_{meta['timestep']}.zip", device="cpu")
    pomp.load_replay_buffer(checkpoints_dir() / f"{ENV_ID}_pomp_0_resume_{meta['timestep']}.pkl")
    pomp.set_planner("d3p", max_improvement=20.0)
    sac = SAC.load(checkpoints_dir() / f"{STUDY_STEM}_{max(policy_snapshots())}_steps.zip", device="cpu")
    contenders = {
        "POMP.predict": pomp,
        "PlannedAgent(POMP)": PlannedAgent(pomp, planner_kwargs=dict(max_improvement=20.0), env=ENV_ID),
        "PlannedAgent(SAC, POMP's model)": PlannedAgent(
            sac,
            pomp.policy.dynamics,
            horizon=pomp.horizon,
            planner_kwargs={**PLANNED_D3P_DEFAULTS_BEFORE, "max_improvement": 20.0},
            env=ENV_ID,
        ),  # fmt: skip (the same D3P settings as POMP's predict)
    }
    rng = np.random.default_rng(0)
    observations = pomp.replay_buffer.observations[rng.integers(0, meta["timestep"], n_calls), 0]
    times: dict[str, list[float]] = {name: [] for name in contenders}
    for obs in observations:
        for name, agent in contenders.items():
            start = time.perf_counter()
            agent.predict(obs, deterministic=True)
            times[name].append(time.perf_counter() - start)
    base = float(np.median(times["POMP.predict"]))
    rows = []
    for name, values in times.items():
        ms = float(np.median(values)) * 1000
        rows.append(dict(contender=name, median_ms=round(ms, 2), ratio_to_pomp=round(ms / 1000 / base, 3)))
        print(rows[-1], flush=True)
    path = RESULTS / f"offline_planning_latency_{ENV_ID}.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return rows


def _policy_states(agent: Any, n_states: int, seed: int) -> list[tuple[Any, Any, Any]]:
    """``(obs, qpos, qvel)`` at ``n_states`` evenly spaced steps of one deterministic policy episode."""
    import gymnasium as gym

    env = gym.make(ENV_ID)
    visited = record_episode(agent, env, seed).states
    env.close()
    step = max(1, len(visited) // n_states)
    return visited[::step][:n_states]


def diagnose(
    policy_step: int, model: int, n_states: int = 48, follow: int = 300, seed: int = 100, terminal_action: str = "plan"
) -> Path:
    """
    Why D3P helps or hurts a fixed policy: on states of a policy episode, compare for the policy's plan and
    D3P's plan what the model claims (rewards of the H-1 model steps + the critic at the last), what the real
    env gives for the same open-loop actions (+ the critic at the real state reached), the critic's view of the
    first action alone, and the real discounted return of taking the first action and then following the
    policy for ``follow`` steps (the decision's true value, exact: Hopper is deterministic given its state).
    """
    import gymnasium as gym
    import numpy as np
    import torch as th
    from stable_baselines3 import SAC

    from sb3_pomp.planned import PlannedAgent

    agent = SAC.load(checkpoints_dir() / f"{STUDY_STEM}_{policy_step}_steps.zip", device="cpu")
    planned = PlannedAgent.load(
        model_path(model), agent=agent, env=ENV_ID, decision=dict(terminal_action=terminal_action)
    )
    states = _policy_states(agent, n_states, seed)
    obs = th.as_tensor(np.stack([s[0] for s in states]), dtype=th.float32)
    result = planned.plan(obs, deterministic=True)
    plain = PlannedAgent.load(
        model_path(model),
        agent=agent,
        env=ENV_ID,
        decision=dict(conservative_coef=0.0, entropy_bonus="never", terminal_action="plan"),
    )
    problem = plain.problem(deterministic=True)
    with th.no_grad():
        policy_plan = problem.proposal_plan(obs, planned.horizon).stacked_actions()
    d3p_plan = result.actions.detach()
    gamma = float(agent.gamma)
    env = gym.make(ENV_ID)
    rows = []
    with th.no_grad():
        claimed = {k: problem.evaluate(obs, p) for k, p in (("policy", policy_plan), ("d3p", d3p_plan))}
        q_first = {k: planned.terminal_value(obs, p[:, 0]) for k, p in (("policy", policy_plan), ("d3p", d3p_plan))}
    for i, (_, qpos, qvel) in enumerate(states):
        row: dict[str, Any] = {"state": i}
        for name, plan in (("policy", policy_plan), ("d3p", d3p_plan)):
            actions = plan[i].numpy()
            # The plan's own objective in the real env (its H-1 rewards, then the critic at the real state reached).
            real = real_plan(env, qpos, qvel, states[i][0], actions, agent, planned.terminal_value, gamma)
            row[f"{name}_model_J"] = float(claimed[name][i])
            row[f"{name}_real_J"] = real.objective
            row[f"{name}_critic_Q_a0"] = float(q_first[name][i])
            # The decision's real value: its first action, then the policy for follow - 1 steps.
            total = real_decision_return(env, qpos, qvel, actions[0], agent, follow, gamma, bootstrap=False)
            row[f"{name}_true_G_a0"] = total
        row["first_action_change"] = float((d3p_plan[i, 0] - policy_plan[i, 0]).abs().max())
        rows.append(row)
    env.close()
    suffix = "" if terminal_action == "plan" else f"_terminal_{terminal_action}"
    path = RESULTS / f"offline_planning_diagnose_{ENV_ID}_p{policy_step // 1000}k_m{model // 1000}k{suffix}.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    gain = {k: np.array([r[f"d3p_{k}"] - r[f"policy_{k}"] for r in rows]) for k in ("model_J", "real_J")}
    gain.update({k: np.array([r[f"d3p_{k}"] - r[f"policy_{k}"] for r in rows]) for k in ("critic_Q_a0", "true_G_a0")})
    print(f"policy {policy_step}, model {model}, terminal {terminal_action}: D3P minus policy plan, mean (median)")
    for key, label in (
        ("model_J", "objective claimed by the model (H-1 model rewards + critic)"),
        ("real_J", "same open-loop actions in the real env (+ critic at the real state)"),
        ("critic_Q_a0", "critic's Q of the first action alone"),
        ("true_G_a0", f"real discounted return: first action, then the policy ({follow} steps)"),
    ):
        print(f"  {label:75s} {gain[key].mean():+9.3f} ({np.median(gain[key]):+8.3f})")
    change = np.array([r["first_action_change"] for r in rows])
    print(f"  largest change of a first-action component: mean {change.mean():.3f}, max {change.max():.3f}")
    return path


def pack_dir() -> Path:
    return RESULTS / "resume" / "offline_planning"


def pack(policies: list[int]) -> None:
    """Copy the picked policy snapshots and the fitted models into ``results/resume/`` (tracked), so that the
    study goes on from a fresh clone without re-running SAC or re-fitting the models."""
    import shutil

    pack_dir().mkdir(parents=True, exist_ok=True)
    files = [checkpoints_dir() / f"{STUDY_STEM}_{p}_steps.zip" for p in policies]
    files += [model_path(n) for n in MODEL_SIZES if model_path(n).exists()]
    for file in files:
        shutil.copyfile(file, pack_dir() / file.name)
        print(f"packed {file.name}")


def unpack() -> None:
    """Restore what :func:`pack` kept into the checkpoint folder (files already there are kept)."""
    import shutil

    checkpoints_dir().mkdir(parents=True, exist_ok=True)
    for file in sorted(pack_dir().glob("*.zip")) if pack_dir().exists() else []:
        if not (checkpoints_dir() / file.name).exists():
            shutil.copyfile(file, checkpoints_dir() / file.name)
            print(f"unpacked {file.name}")


def main() -> None:
    import torch as th

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = ["fit", "run", "report", "policies", "latency", "diagnose", "pack", "unpack"]
    parser.add_argument("command", choices=commands)
    parser.add_argument("--policy-step", type=int, help="diagnose: the SAC snapshot")
    parser.add_argument("--model", type=int, default=30_000, help="diagnose: the model's transitions")
    parser.add_argument("--terminal-action", default="plan", choices=["plan", "policy"])
    parser.add_argument("--grid", choices=["a", "b", "c", "d", "e"], default="a")
    parser.add_argument("--rows", help="only these rows (comma-separated names)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if args.command == "report":
        report()
        return
    unpack()
    if args.command == "unpack":
        return
    if args.command in ("fit", "run", "latency", "diagnose"):
        info = machine_info()
        info["sac_run_commit"] = json.loads((RESULTS / "study_hopper_sac_long_machine.json").read_text())["commit"]
        # diagnose has its own file: a re-run of it must not overwrite the grids' record (which commits ran them).
        name = "offline_planning_diagnose" if args.command == "diagnose" else "offline_planning"
        (RESULTS / f"{name}_machine.json").write_text(json.dumps(info, indent=2) + "\n")
    snapshots = policy_snapshots()
    if args.command == "policies":
        for step, ret in sorted(snapshots.items()):
            print(f"{step:7d} {ret:8.1f}")
        print("picked:", pick_policies(snapshots))
        return
    if args.command == "fit":
        fit_models()
        return
    if args.command == "pack":
        pack(pick_policies(snapshots))
        return
    if args.command == "latency":
        latency()
        return
    if args.command == "diagnose":
        diagnose(args.policy_step or max(snapshots), args.model, terminal_action=args.terminal_action)
        return
    policies = pick_policies(snapshots)
    grids = {"a": grid_a, "b": lambda p: grid_b(p[-1]), "c": lambda p: grid_c(p[-1]), "d": grid_d, "e": grid_e}
    rows = grids[args.grid](policies)
    if args.rows:
        wanted = set(args.rows.split(","))
        rows = [r for r in rows if r.name in wanted]
    run_rows(rows)


if __name__ == "__main__":
    main()
