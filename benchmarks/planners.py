"""Planner benchmarks on trained POMP agents: quality at equal budget, N_d sweep, conservative term, latency.

    python -m benchmarks.planners quality --checkpoint benchmarks/results/checkpoints/pomp_InvertedPendulum-v5_0.zip
    python -m benchmarks.planners latency --checkpoint benchmarks/results/checkpoints/pomp_Hopper-v5_0.zip

``quality`` plans from states visited by the agent's policy and reports, for every planner configuration,
the planning-objective improvement over the policy's plan (mean over states) and the real-env return of
the planner-driven agent (``--episodes`` episodes, run as one batched VecEnv so that every decision plans a
batch; episodes are capped at ``--max-steps`` steps to keep the benchmark affordable on 2 cores).
``latency`` times ``model.predict`` (1 observation and a batch of 16) for each planner at the paper's
settings, and D3P's quality-vs-latency trade-off over the number of step sizes and iterations.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import RESULTS, write_machine_info, write_rows
from sb3_pomp import POMP, DecisionSettings
from sb3_pomp.planning import D3P_PAPER_SETTINGS

PAPER_DELTA = {"InvertedPendulum-v5": 50.0, "Hopper-v5": 20.0, "Walker2d-v5": 10.0, "HalfCheetah-v5": 20.0}


def env_id_of(checkpoint: str) -> str:
    """``pomp_<env>_<seed>[_<suffix>].zip`` (the learning benchmark's naming, e.g. ``..._0_ckpt``) -> ``<env>``."""
    parts = Path(checkpoint).stem.split("_")
    seeds = [i for i, p in enumerate(parts) if p.isdigit() and i >= 2]
    if len(parts) < 3 or not seeds:
        raise SystemExit(f"cannot tell the env from {checkpoint!r}: pass --env")
    return "_".join(parts[1 : seeds[-1]])


def collect_states(model: POMP, env_id: str, n: int, seed: int) -> th.Tensor:
    """States visited by the policy alone (deterministic), with resets, as a ``[n, obs_dim]`` tensor."""
    model.set_planner(None)
    env = make_vec_env(env_id, n_envs=8, seed=seed)
    obs, states = env.reset(), []
    while sum(len(s) for s in states) < n:
        states.append(obs.copy())
        actions, _ = model.predict(obs, deterministic=True)
        obs, *_ = env.step(actions)
    return th.as_tensor(np.concatenate(states)[:n], dtype=th.float32)


def configs(delta: float, horizon: int) -> dict[str, tuple[str, dict[str, Any]]]:
    """Planner configurations of the comparison (D3P variants at the paper's settings unless named);
    baselines get the budget of D3P at the paper's settings."""
    from sb3_pomp.planning import D3PPlanner

    d3p = {**D3P_PAPER_SETTINGS, "max_improvement": delta, "horizon": horizon}
    budget = D3PPlanner(**d3p).cost()
    return {
        "D3P paper settings (backprop V_x)": ("d3p", d3p),
        "D3P sb3_pomp default (fast)": ("d3p", {"max_improvement": delta, "horizon": horizon}),
        "D3P paper V_x (Eq. 9)": ("d3p", {**d3p, "value_gradient": "paper"}),
        "D3P + feedback": ("d3p", {**d3p, "feedback": True}),
        "D3P paper V_x + feedback (as published)": ("d3p", {**d3p, "value_gradient": "paper", "feedback": True}),
        "D3P RAND init": ("d3p", {**d3p, "init": "random"}),
        "D3P 8 step sizes": ("d3p", {**d3p, "n_step_sizes": 8}),
        "D3P line search, 8 step sizes": ("d3p", {**d3p, "n_step_sizes": 8, "search": "line"}),
        "gradient (equal budget)": ("gradient", {"horizon": horizon, "budget": budget}),
        "CEM (equal budget)": ("cem", {"horizon": horizon, "budget": budget}),
        "MPPI (equal budget)": ("mppi", {"horizon": horizon, "budget": budget}),
        "random shooting (equal budget)": ("random_shooting", {"horizon": horizon, "budget": budget}),
    }


def improvement(model: POMP, states: th.Tensor, name: str | None, kwargs: dict[str, Any]) -> tuple[float, float]:
    """Mean planning-objective improvement over the policy's plan (evaluation mode) and ms per state."""
    if name is None:
        return 0.0, 0.0
    model.set_planner(name, **kwargs)
    decision = model.policy.planner
    start = time.perf_counter()
    with th.no_grad():
        result = decision.plan(model.policy, states, deterministic=True)
    ms = 1000 * (time.perf_counter() - start) / states.shape[0]
    # Score both plans with the same (evaluation-mode) objective; the policy's plan is the baseline even for
    # the RAND initialisation, whose own initial plan is random.
    problem = decision.problem(model.policy, deterministic=True)
    with th.no_grad(), model.dynamics.frozen_elites():
        horizon = result.actions.shape[1]
        policy_plan = problem.proposal_plan(states, horizon, graph="actions").stacked_actions()
        gain = problem.evaluate(states, result.actions) - problem.evaluate(states, policy_plan)
    return float(gain.mean()), ms


def real_return(
    model: POMP, env_id: str, name: str | None, kwargs: dict[str, Any], episodes: int, max_steps: int, seed: int
) -> tuple[float, float]:
    """Return of ``episodes`` episodes (capped at ``max_steps``) run side by side, planner-driven."""
    model.set_planner(name, **kwargs) if name is not None else model.set_planner(None)
    env = make_vec_env(env_id, n_envs=episodes, seed=seed)
    obs = env.reset()
    returns = np.zeros(episodes)
    alive = np.ones(episodes, dtype=bool)
    for _ in range(max_steps):
        actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, dones, _ = env.step(actions)
        returns += rewards * alive
        alive &= ~dones
        if not alive.any():
            break
    return float(returns.mean()), float(returns.std())


def quality(args: argparse.Namespace) -> None:
    model = POMP.load(args.checkpoint, device="cpu")
    env_id = args.env or env_id_of(args.checkpoint)
    model.set_env(make_vec_env(env_id, n_envs=1, seed=args.seed))
    delta = PAPER_DELTA.get(env_id, 20.0)
    horizon = int(model.horizon)
    states = collect_states(model, env_id, args.states, args.seed)
    rows = []

    def record(group: str, label: str, name: str | None, kwargs: dict[str, Any], with_return: bool = True) -> None:
        imp, ms = improvement(model, states, name, kwargs)
        ret, ret_std = (
            real_return(model, env_id, name, kwargs, args.episodes, args.max_steps, args.seed + 7)
            if with_return
            else (float("nan"), float("nan"))
        )
        rows.append(
            dict(
                env=env_id,
                group=group,
                planner=label,
                improvement=imp,
                ms_per_state=ms,
                real_return=ret,
                real_return_std=ret_std,
            )
        )
        print(
            f"{group:13s} {label:42s} improvement {imp:9.4f}  {ms:7.1f} ms/state  return {ret:8.1f} +- {ret_std:6.1f}",
            flush=True,
        )

    record("planners", "policy alone (MAAC)", None, {})
    for label, (name, kwargs) in configs(delta, horizon).items():
        record("planners", label, name, kwargs)
    base = {**D3P_PAPER_SETTINGS, "max_improvement": delta, "horizon": horizon}
    for n_d in range(0, 11, 2 if args.quick else 1):
        record("N_d sweep", f"N_d={n_d}", "d3p", {**base, "n_iterations": n_d}, with_return=not args.quick)
    for coef in (0.0, 0.1):
        record(
            "conservative",
            f"conservative_coef={coef}",
            "d3p",
            {**base, "decision": DecisionSettings(conservative_coef=coef)},
            with_return=not args.quick,
        )
    for coef in (0.0, 0.1):
        record(
            "conservative",
            f"RAND init, conservative_coef={coef}",
            "d3p",
            {**base, "init": "random", "decision": DecisionSettings(conservative_coef=coef)},
        )

    RESULTS.mkdir(parents=True, exist_ok=True)
    write_rows(RESULTS / f"planners_quality_{env_id}.csv", rows)
    plot_quality(rows, RESULTS / f"planners_quality_{env_id}.png", env_id)


def plot_quality(rows: list[dict[str, Any]], path: Path, env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    planners = [r for r in rows if r["group"] == "planners"]
    labels = [r["planner"] for r in planners]
    axes[0].barh(labels, [r["improvement"] for r in planners])
    axes[0].set_xlabel("planning objective improvement over the policy")
    axes[0].tick_params(axis="y", labelsize=7)
    axes[1].barh(labels, [r["real_return"] for r in planners], xerr=[r["real_return_std"] for r in planners])
    axes[1].set_xlabel("real-env return")
    axes[1].set_yticklabels([])
    sweep = [r for r in rows if r["group"] == "N_d sweep"]
    n_d = [int(r["planner"].split("=")[1]) for r in sweep]
    axes[2].plot(n_d, [r["improvement"] for r in sweep], "o-", label="objective improvement")
    axes[2].set_xlabel("N_d (D3P iterations)")
    axes[2].set_ylabel("objective improvement")
    if not np.isnan(sweep[0]["real_return"]):
        twin = axes[2].twinx()
        twin.plot(n_d, [r["real_return"] for r in sweep], "s--", color="C1", label="real return")
        twin.set_ylabel("real-env return")
    fig.suptitle(f"{env_id}: planners on a trained POMP agent")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def time_predict(model: POMP, obs: np.ndarray, repeats: int) -> float:
    model.predict(obs, deterministic=True)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        model.predict(obs, deterministic=True)
        samples.append(time.perf_counter() - start)
    return 1000 * statistics.median(samples)


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def matmul_ms_per_predict(model: POMP, obs: np.ndarray, repeats: int = 3) -> float:
    """CPU time spent inside matrix-multiply kernels per ``predict`` (torch profiler, self time): the
    arithmetic floor of a decision on this machine, whatever the per-op overhead around it."""
    from torch.profiler import ProfilerActivity, profile

    model.predict(obs, deterministic=True)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            model.predict(obs, deterministic=True)
    total_us = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMUL_OPS)
    return total_us / 1000.0 / repeats


def distinct_copies(model: POMP, states: th.Tensor, kwargs: dict[str, Any]) -> np.ndarray:
    """
    How many of D3P's ``n_step_sizes`` parallel copies hold distinct plans after each iteration
    (``[n_states, n_iterations]``). Copies with equal plans would have equal backward and forward passes, so
    this is what de-duplicating them could save. Runs the parallel search's iterations (Algorithm 1 with
    the step-size grid) with the planner's own backward and forward steps, without the final selection.
    """
    model.set_planner("d3p", **kwargs)
    planner = model.policy.planner.planner
    s = planner.n_step_sizes
    problem = model.policy.planner.problem(model.policy, deterministic=True)
    obs = states.repeat_interleave(s, dim=0)
    base = planner.step_size_grid(states).repeat(states.shape[0])
    counts = []
    with model.dynamics.frozen_elites():
        reference = problem.proposal_plan(obs, planner.horizon, graph="per_step")
        for i in range(planner.n_iterations):
            backward = planner._backward(reference, problem)
            reference = planner._forward(problem, obs, reference, backward, planner._schedule(base, i), "per_step")
            plans = reference.stacked_actions().reshape(states.shape[0], s, -1)
            counts.append([len(th.unique(p, dim=0)) for p in plans])
    return np.array(counts).T


def latency(args: argparse.Namespace) -> None:
    model = POMP.load(args.checkpoint, device="cpu")
    env_id = args.env or env_id_of(args.checkpoint)
    model.set_env(make_vec_env(env_id, n_envs=1, seed=args.seed))
    states = collect_states(model, env_id, max(args.states, 16), args.seed)
    one, batch = states[:1].numpy(), states[:16].numpy()
    horizon = args.horizon
    rows: list[dict[str, Any]] = []
    paper = {**D3P_PAPER_SETTINGS, "horizon": horizon, "max_improvement": PAPER_DELTA.get(env_id, 20.0)}
    paper_imp, _ = improvement(model, states, "d3p", paper)
    copies = distinct_copies(model, states[:16], paper)
    print("distinct plans among the 64 copies after each iteration (paper settings, median over 16 states):")
    print("  " + " ".join(f"{int(c)}" for c in np.median(copies, axis=0)))
    RESULTS.mkdir(parents=True, exist_ok=True)
    np.savetxt(RESULTS / f"planners_d3p_copies_{env_id}{args.tag}.csv", copies, fmt="%d", delimiter=",")

    def measure(group: str, label: str, name: str, kwargs: dict[str, Any], with_batch: bool) -> None:
        model.set_planner(name, **kwargs)
        t1 = time_predict(model, one, args.repeats)
        t16 = time_predict(model, batch, args.repeats) if with_batch else float("nan")
        # Profiled for the D3P rows only: the profiler keeps every op event, and the equal-budget baselines run
        # hundreds of thousands of ops per decision (enough events to exhaust the memory).
        profiled = group == "planners" and name == "d3p"
        matmul = matmul_ms_per_predict(model, one) if profiled else float("nan")
        imp, _ = improvement(model, states, name, kwargs)
        share = imp / paper_imp if paper_imp else 0.0
        rows.append(
            dict(
                env=env_id,
                group=group,
                planner=label,
                n_step_sizes=kwargs.get("n_step_sizes", "") if group != "planners" else "",
                n_iterations=kwargs.get("n_iterations", "") if group != "planners" else "",
                ms_1=t1,
                ms_16=t16,
                matmul_ms_1=matmul,
                improvement=imp,
                share_of_paper=share,
            )
        )
        print(
            f"{group:16s} {label:42s} 1 obs {t1:7.1f} ms (matmuls {matmul:5.1f})  16 obs {t16:8.1f} ms "
            f"({t16 / t1:4.1f}x)  "
            f"improvement {imp:.4f} ({100 * share:5.1f}% of paper settings)",
            flush=True,
        )

    for label, (name, kwargs) in configs(paper["max_improvement"], horizon).items():
        measure("planners", label, name, kwargs, with_batch=True)
    out = RESULTS / f"planners_latency_{env_id}{args.tag}"
    if args.no_sweep:
        write_rows(out.with_suffix(".csv"), rows)
        return
    for search in ("parallel", "line"):
        for n_s in (1, 2, 4, 8, 16, 32, 64):
            for n_it in (1, 3, 5, 10):
                if search == "line" and n_s > 16:
                    continue
                kwargs = {**paper, "n_step_sizes": n_s, "n_iterations": n_it, "search": search}
                measure(f"d3p {search}", f"D3P {search} S={n_s} N_d={n_it}", "d3p", kwargs, with_batch=False)
    # Fewer iterations with a proportionally larger per-iteration clip: the same total trust region
    # (N_d * step_clip = 10 * 0.025) reached in fewer, cheaper iterations.
    for n_it in (2, 3, 5):
        for n_s in (2, 4, 8):
            kwargs = {**paper, "n_step_sizes": n_s, "n_iterations": n_it, "step_clip": 0.025 * 10 / n_it}
            measure("d3p scaled clip", f"D3P S={n_s} N_d={n_it} clip={0.25 / n_it:.3f}", "d3p", kwargs, True)
    write_rows(out.with_suffix(".csv"), rows)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for group, marker in (("d3p parallel", "o"), ("d3p line", "s"), ("d3p scaled clip", "^")):
        pts = [r for r in rows if r["group"] == group]
        ax.scatter([r["ms_1"] for r in pts], [r["share_of_paper"] for r in pts], marker=marker, label=group)
    ax.axhline(0.9, color="gray", ls=":")
    ax.axvline(25, color="gray", ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("ms per single-observation decision (median)")
    ax.set_ylabel("improvement / paper-settings improvement")
    ax.set_title(f"{env_id}: D3P quality vs latency (H={horizon})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["quality", "latency"])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--env", default=None)
    parser.add_argument("--states", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--quick", action="store_true", help="N_d sweep on even values; sweep and conservative rows: objective only"
    )
    parser.add_argument("--no-sweep", action="store_true", help="latency: the planner rows only, no D3P sweeps")
    parser.add_argument("--tag", default="", help="suffix of the result file names (e.g. _2threads)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    write_machine_info(f"planners_{args.what}{args.tag}")
    quality(args) if args.what == "quality" else latency(args)


if __name__ == "__main__":
    main()
