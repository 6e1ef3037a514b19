"""
The refits' holdout score on the main job (issue 31's demo regression): the demo's agent (``sb3_pomp.demo``,
InvertedPendulum-v5, 2000 steps) trained with each score of the stopping rule, ``nll`` (the default) and ``mse``
(MBPO's), on several seeds; each run is evaluated like the demo (deterministic episodes capped at 300 steps,
policy alone) and every refit's ``model/`` values are kept (epochs, holdout NLL and MSE, the old model's one-step
and H-step error on the steps it had not seen).

    OMP_NUM_THREADS=1 python -m benchmarks.refit_score                      # nll and mse, seeds 0-2
    OMP_NUM_THREADS=1 python -m benchmarks.refit_score --metrics mse --seeds 0 --tag _mse0

Results: ``benchmarks/results/refit_score_InvertedPendulum-v5<tag>.csv`` (one row per run),
``..._refits.csv`` (one row per refit), ``....png`` (returns and first-refit NLL per seed) and
``..._machine.json`` (the machine and the commit).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from benchmarks.common import RESULTS, checkout_commit, write_machine_info, write_rows

ENV_ID = "InvertedPendulum-v5"


class RefitLog(BaseCallback):
    """Keeps the ``model/`` values the agent records at each refit (read at the first env step after it)."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[dict[str, Any]] = []
        self._last_fit: Any = None

    def _on_step(self) -> bool:
        values = self.model.logger.name_to_value
        n_fits = values.get("model/n_fits")
        if n_fits is not None and n_fits != self._last_fit:
            self._last_fit = n_fits
            scalars = {k: float(v) for k, v in values.items() if k.startswith("model/") and isinstance(v, int | float)}
            self.rows.append({"timestep": self.num_timesteps, **scalars})
        return True


def run_one(metric: str, seed: int, steps: int, n_episodes: int, compile_updates: bool) -> tuple[dict, list[dict]]:
    """One training run of the demo's agent with ``holdout_metric=metric``; its result row and its refits' rows."""
    from stable_baselines3.common.logger import configure

    from sb3_pomp.demo import demo_agent

    model = demo_agent(ENV_ID, seed, compile_updates=compile_updates, model_kwargs={"holdout_metric": metric})
    model.set_logger(configure(None, []))  # record the values, write nothing
    log = RefitLog()
    start = time.perf_counter()
    model.learn(steps, callback=log)
    train_s = time.perf_counter() - start
    model.set_planner(None)
    env = make_vec_env(ENV_ID, n_envs=1, seed=seed + 100, env_kwargs=dict(max_episode_steps=300))
    mean, std = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
    first = log.rows[0] if log.rows else {}
    last = log.rows[-1] if log.rows else {}
    row = {
        "metric": metric,
        "seed": seed,
        "steps": steps,
        "policy_mean": round(float(mean), 1),
        "policy_std": round(float(std), 1),
        "n_refits": len(log.rows),
        "first_refit_epochs": first.get("model/epochs"),
        "first_refit_holdout_nll": first.get("model/holdout_loss"),
        "last_refit_holdout_nll": last.get("model/holdout_loss"),
        "last_refit_state_error_1": last.get("model/heldout_state_error_1"),
        "train_s": round(train_s, 1),
    }
    refits = [{"metric": metric, "seed": seed, **r} for r in log.rows]
    return row, refits


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = sorted({r["metric"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    width = 0.8 / len(metrics)
    for i, metric in enumerate(metrics):
        by_seed = {r["seed"]: r for r in rows if r["metric"] == metric}
        x = np.arange(len(seeds)) + i * width
        axes[0].bar(x, [by_seed[s]["policy_mean"] if s in by_seed else np.nan for s in seeds], width, label=metric)
        nll = [by_seed[s]["first_refit_holdout_nll"] if s in by_seed else np.nan for s in seeds]
        axes[1].bar(x, [np.nan if v is None else v for v in nll], width, label=metric)
    for ax, title in zip(axes, ("policy return (3 episodes, cap 300)", "holdout NLL after the first refit")):
        ax.set_xticks(np.arange(len(seeds)) + 0.4 - width / 2, [f"seed {s}" for s in seeds])
        ax.set_title(title)
        ax.legend(title="holdout score")
    fig.suptitle(f"{ENV_ID}, the demo's agent, 2000 steps: the refits' stopping score")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--metrics", nargs="+", default=["nll", "mse"], choices=["nll", "mse"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--compile", action="store_true", help="compile each update (the demo does where it can)")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    stem = f"refit_score_{ENV_ID}{args.tag}"
    rows, refits = [], []
    for seed in args.seeds:  # interleaved: each seed's arms run back to back on the same machine state
        for metric in args.metrics:
            row, refit_rows = run_one(metric, seed, args.steps, args.eval_episodes, args.compile)
            rows.append(row)
            refits += refit_rows
            print({k: row[k] for k in ("metric", "seed", "policy_mean", "first_refit_epochs", "train_s")}, flush=True)
            write_rows(RESULTS / f"{stem}.csv", rows)
    keys = sorted({k for r in refits for k in r}, key=lambda k: (k not in ("metric", "seed", "timestep"), k))
    write_rows(RESULTS / f"{stem}_refits.csv", refits, fieldnames=keys)
    plot(rows, RESULTS / f"{stem}.png")
    machine = write_machine_info(stem)
    print(f"wrote {RESULTS / stem}.csv, _refits.csv, .png and {machine.name} (commit {checkout_commit()})")


if __name__ == "__main__":
    main()
