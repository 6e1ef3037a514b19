"""
The learning studies' report (``python -m benchmarks.study report --study S``): curves, tables every 10k steps,
issue 11's comparisons, means over windows of evaluations (single Hopper evaluations swing by 300-1000), paired
window means on the seeds both arms have, and the training cost per env step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.arms import ARMS, PLANNER_ARMS
from benchmarks.common import RESULTS, env_file_name

#: The POMP and MAAC arms' budget in the first studies (the runs table lists their evaluations up to it).
POMP_BUDGET = 30_000


def report(study: Any, results: Path = RESULTS, until: int = POMP_BUDGET) -> Path:
    """
    Curves (mean and spread over seeds), a table every 10k steps, every run's evaluations up to the POMP/MAAC
    budget (``learning_<env>_runs.md``), the comparisons, window and paired tables and the training cost per env
    step, from every study CSV of the task in ``results`` (all studies of a task report together).

    :param study: The study (its ``env_id``).
    :param results: Where the CSVs are and the outputs go.
    :param until: The POMP arms' budget, up to which ``learning_<env>_runs.md`` lists the evaluations.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    base = f"learning_{env_file_name(study.env_id)}"  # this report's files: <base>.png, <base>_by_10k.csv, ...
    # The runs' own CSVs (learning_<env>_<arm>_<seed>.csv), not this report's outputs beside them.
    csvs = sorted(results.glob(f"{base}_*_*.csv"))
    frames = [pd.read_csv(p) for p in csvs if p.stem.split("_")[-2] in ARMS and p.stem.split("_")[-1].isdigit()]
    frames = [f for f in frames if "decision" in f.columns and len(f)]
    if not frames:
        raise SystemExit(f"no study CSVs for {study.env_id} in {results}")
    df = pd.concat(frames)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {algo: f"C{i}" for i, algo in enumerate(sorted(df["algo"].unique()))}
    for (algo, decision), group in df.groupby(["algo", "decision"]):
        curve = group.groupby("timestep")["mean_return"].agg(["mean", "min", "max", "count"])
        n, last = int(curve["count"].max()), int(curve["count"].iloc[-1])
        seeds = f"{n} seed{'s' if n > 1 else ''}" + (f", {last} at {curve.index[-1] // 1000}k" if last != n else "")
        label = f"{algo}{' + planner' if decision == 'planner' else ''} ({seeds})"
        style = dict(marker="o", linestyle="--") if decision == "planner" else {}
        ax.plot(curve.index, curve["mean"], label=label, color=colors[algo], **style)
        ax.fill_between(curve.index, curve["min"], curve["max"], alpha=0.15, color=colors[algo])
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (deterministic)")
    ax.set_title(f"{study.env_id}: mean over seeds, band = min..max")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = results / f"{base}.png"
    fig.savefig(png, dpi=120)
    at_10k = df[df["timestep"] % 10_000 == 0]
    table = at_10k.groupby(["timestep", "algo", "decision"])["mean_return"].agg(["mean", "std", "count"])
    table.to_csv(results / f"{base}_by_10k.csv", float_format="%.1f")
    print(table.to_string(float_format=lambda v: f"{v:.1f}"))
    (results / f"{base}_runs.md").write_text(runs_table(df, until))
    comparisons = comparison_table(df)
    comparisons.to_csv(results / f"{base}_comparisons.csv", index=False, float_format="%.1f")
    print("\nissue 11's comparisons (means over seeds at each evaluation both arms have)")
    print(comparisons.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    windows = window_table(df)
    windows.to_csv(results / f"{base}_windows.csv", index=False, float_format="%.1f")
    print("\nmeans over windows of evaluations: each seed's mean over the window, then mean and spread over seeds")
    print(windows.drop(columns="per_seed").to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    paired = paired_table(df)
    paired.to_csv(results / f"{base}_paired.csv", index=False, float_format="%.1f")
    print("\npaired window means: the seeds both arms have, over the evaluations both have")
    print(paired.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    cost = _cost_table(df)
    cost.to_csv(results / f"{base}_cost.csv", float_format="%.1f")
    print("\ntraining seconds per 1000 env steps (all-in: refits, rollouts, in-loop planning), per 10k segment")
    print(cost.to_string(float_format=lambda v: f"{v:.0f}"))
    return png


#: Issue 11's comparisons: (arm, decision) against (arm, decision), at every evaluation from a step on.
COMPARISONS = (
    (("pomp", "policy"), ("sac", "policy"), 10_000),
    (("pomp", "planner"), ("sac", "policy"), 10_000),
    (("pomp", "policy"), ("maac", "policy"), 20_000),
    (("pomp", "planner"), ("maac", "policy"), 20_000),
    (("pomp", "policy"), ("crossq", "policy"), 30_000),
    (("pomp", "planner"), ("crossq", "policy"), 30_000),
    # The entropy bonus in data collection (the halfcheetah_nobonus study): with it (pomp) against without.
    (("pomp-nobonus", "policy"), ("pomp", "policy"), 10_000),
    (("pomp-nobonus", "policy"), ("maac", "policy"), 20_000),
    (("pomp-nobonus", "planner"), ("maac", "policy"), 20_000),
)


def comparison_table(df: Any) -> Any:
    """
    For each of :data:`COMPARISONS`: at how many of the evaluations both have (from its first step on) the
    first's mean over seeds is at least the second's, the two means averaged over those evaluations, and both
    at the last of them (with the seed counts there).
    """
    import pandas as pd

    means = df.groupby(["algo", "decision", "timestep"])["mean_return"].agg(["mean", "count"])
    present = set(means.index.droplevel("timestep"))
    rows = []
    for first, second, start in COMPARISONS:
        if first not in present or second not in present:
            continue
        a, b = means.loc[first], means.loc[second]
        steps = sorted(t for t in set(a.index) & set(b.index) if t >= start)
        if not steps:
            continue
        last = steps[-1]
        rows.append(
            dict(
                first=" ".join(first),
                second=" ".join(second),
                from_step=start,
                evaluations=len(steps),
                first_at_least_second=int(sum(a.loc[t, "mean"] >= b.loc[t, "mean"] for t in steps)),
                first_mean=float(a.loc[steps, "mean"].mean()),
                second_mean=float(b.loc[steps, "mean"].mean()),
                last_step=last,
                first_at_last=float(a.loc[last, "mean"]),
                second_at_last=float(b.loc[last, "mean"]),
                seeds_at_last=f"{int(a.loc[last, 'count'])}/{int(b.loc[last, 'count'])}",
            )
        )
    return pd.DataFrame(rows)


#: Windows of evaluations ``(first, last)`` env steps whose means the report gives (issue 34): single evaluations
#: swing by 300-1000 on Hopper, so arms are compared on the last 10 evaluations of a 20k and of a 30k budget.
WINDOWS = ((11_000, 20_000), (21_000, 30_000))

#: The paired window comparisons of the report: (arm, decision) against (arm, decision), seed by seed.
PAIRS = (
    (("pomp", "policy"), ("maac", "policy")),
    (("pomp", "planner"), ("maac", "policy")),
    (("pomp", "policy"), ("sac", "policy")),
    (("pomp", "policy"), ("crossq", "policy")),
    (("maac", "policy"), ("crossq", "policy")),
    (("pomp-nobonus", "policy"), ("pomp", "policy")),
    (("pomp-nobonus", "planner"), ("pomp", "planner")),
    # Issue 31's A/B on the learner: against today's MAAC (the control) and against each other.
    (("maac-mbpo", "policy"), ("maac", "policy")),
    (("maac-mbpo-ent1", "policy"), ("maac", "policy")),
    (("maac-mbpo-ent1", "policy"), ("maac-mbpo", "policy")),
    (("maac-mbpo-np20", "policy"), ("maac-mbpo-ent1", "policy")),
)


def _window_label(window: tuple[int, int]) -> str:
    return f"{window[0] // 1000}k-{window[1] // 1000}k"


def _seed_windows(df: Any, arm: tuple[str, str], window: tuple[int, int]) -> dict[int, Any]:
    """Per seed of ``arm``, its evaluations (timestep -> mean return) inside ``window``, for the seeds that have
    every evaluation step any seed of the arm has there (a run that has not reached the window's end is left out)."""
    algo, decision = arm
    inside = df[(df["algo"] == algo) & (df["decision"] == decision)]
    inside = inside[(inside["timestep"] >= window[0]) & (inside["timestep"] <= window[1])]
    if inside.empty:
        return {}
    steps = set(inside["timestep"].astype(int))
    series = {int(seed): group.set_index("timestep")["mean_return"] for seed, group in inside.groupby("seed")}
    return {seed: values for seed, values in series.items() if set(values.index.astype(int)) == steps}


def window_table(df: Any, windows: tuple[tuple[int, int], ...] = WINDOWS) -> Any:
    """
    For every arm, decision and window: each complete seed's mean over the window's evaluations, then their mean,
    standard deviation (over seeds, ddof 1), minimum and maximum; ``per_seed`` lists the seeds' means.
    """
    import pandas as pd

    rows = []
    arms = sorted({(str(a), str(d)) for a, d in zip(df["algo"], df["decision"])})
    for window in windows:
        for arm in arms:
            seeds = _seed_windows(df, arm, window)
            if not seeds:
                continue
            means = pd.Series({seed: float(values.mean()) for seed, values in sorted(seeds.items())})
            rows.append(
                dict(
                    algo=arm[0],
                    decision=arm[1],
                    window=_window_label(window),
                    evaluations=len(next(iter(seeds.values()))),
                    seeds=len(means),
                    mean=float(means.mean()),
                    std=float(means.std(ddof=1)) if len(means) > 1 else float("nan"),
                    min=float(means.min()),
                    max=float(means.max()),
                    per_seed="; ".join(f"{seed}: {value:.0f}" for seed, value in means.items()),
                )
            )
    return pd.DataFrame(rows)


def paired_table(df: Any, pairs: tuple = PAIRS, windows: tuple[tuple[int, int], ...] = WINDOWS) -> Any:
    """
    For each of :data:`PAIRS` and window: on the seeds both arms completed, each seed's window mean over the
    evaluation steps both have, the mean over those seeds of either and of their difference (first - second),
    the difference's standard deviation over seeds and on how many seeds the first is at least the second.
    """
    import numpy as np
    import pandas as pd

    rows = []
    for first, second in pairs:
        for window in windows:
            a, b = _seed_windows(df, first, window), _seed_windows(df, second, window)
            seeds = sorted(set(a) & set(b))
            if not seeds:
                continue
            steps = sorted(set(a[seeds[0]].index) & set(b[seeds[0]].index))
            if not steps:
                continue
            first_means = np.array([float(a[s].loc[steps].mean()) for s in seeds])
            second_means = np.array([float(b[s].loc[steps].mean()) for s in seeds])
            diff = first_means - second_means
            rows.append(
                dict(
                    first=" ".join(first),
                    second=" ".join(second),
                    window=_window_label(window),
                    seeds=",".join(str(s) for s in seeds),
                    evaluations=len(steps),
                    first_mean=float(first_means.mean()),
                    second_mean=float(second_means.mean()),
                    mean_difference=float(diff.mean()),
                    difference_std=float(diff.std(ddof=1)) if len(seeds) > 1 else float("nan"),
                    first_at_least_second=int((diff >= 0).sum()),
                )
            )
    return pd.DataFrame(rows)


def runs_table(df: Any, until: int) -> str:
    """
    Every run's evaluations up to ``until`` env steps as a Markdown table (one row per run and decision,
    one column per evaluation step; rounded to whole returns), for ``docs/results.md``.
    """
    steps = sorted(int(t) for t in df["timestep"].unique() if t <= until)
    arm_order = {arm: i for i, arm in enumerate(ARMS)}
    keys = sorted(
        {(int(seed), str(algo), str(decision)) for algo, seed, decision in zip(df["algo"], df["seed"], df["decision"])},
        key=lambda k: (k[0], arm_order.get(k[1], len(ARMS)), k[1], k[2] != "policy"),
    )
    lines = ["| env steps (k) | " + " | ".join(f"{t / 1000:g}" for t in steps) + " |"]
    lines.append("|---" * (len(steps) + 1) + "|")
    for seed, algo, decision in keys:
        mine = df[(df["seed"] == seed) & (df["algo"] == algo) & (df["decision"] == decision)]
        value = dict(zip(mine["timestep"].astype(int), mine["mean_return"]))
        label = f"{algo} seed {seed}" + (f", {decision}" if algo in PLANNER_ARMS else "")
        cells = [f"{value[t]:.0f}" if t in value else "" for t in steps]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cost_table(df: Any) -> Any:
    import pandas as pd

    rows = []
    for (algo, seed), group in df[df["decision"] == "policy"].groupby(["algo", "seed"]):
        wall = group.set_index("timestep")["wall_s"].sort_index()
        for start in range(0, int(wall.index.max()), 10_000):
            inside = wall[(wall.index > start) & (wall.index <= start + 10_000)]
            before = wall[wall.index <= start]
            w0, t0 = (before.iloc[-1], before.index[-1]) if len(before) else (0.0, 0)
            if len(inside):
                span = f"{start // 1000:03d}-{(start + 10_000) // 1000:03d}k"  # the last one may be partial
                rows.append(
                    dict(
                        algo=algo,
                        seed=seed,
                        segment=span,
                        s_per_1k=(inside.iloc[-1] - w0) / (inside.index[-1] - t0) * 1000,
                    )
                )
    return pd.DataFrame(rows).pivot_table(index="segment", columns="algo", values="s_per_1k", aggfunc="median")
