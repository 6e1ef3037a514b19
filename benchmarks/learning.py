"""Learning benchmark: POMP (planner off = MAAC, or with a planner) vs SB3 SAC at equal environment steps.

One process per (algo, seed) so that runs can be spread over cores; ``--report`` aggregates the CSVs into a
table and a learning-curve PNG.

    python benchmarks/learning.py --algo pomp --seed 0          # 15k steps on InvertedPendulum-v5
    python benchmarks/learning.py --algo sac --seed 0
    python benchmarks/learning.py --report
    python benchmarks/learning.py --algo pomp --seed 0 --resume   # go on from the last evaluation
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from benchmarks.common import RESULTS, write_machine_info
from sb3_pomp import POMP

# Paper Table 1 (InvertedPendulum: 15k steps, H=4, N_p=10, model every 250 steps, ensemble 7, batch 256,
# lr 3e-4); warm-up of 1000 random steps (the authors' 5000 is a third of this budget).
POMP_KWARGS = {
    "InvertedPendulum-v5": dict(horizon=4, n_policy_updates=10, learning_starts=1000, model_train_freq=250),
    "Hopper-v5": dict(horizon=3, n_policy_updates=10, learning_starts=5000, rollout_length=(20_000, 150_000, 1, 15)),
}


class PeriodicEval(BaseCallback):
    """Evaluate every ``eval_freq`` steps on a separate env and append a CSV row."""

    def __init__(
        self,
        eval_env,
        eval_freq: int,
        n_episodes: int,
        csv_path: Path,
        algo: str,
        seed: int,
        resume_path: Path | None = None,
        wall_offset: float = 0.0,
        append: bool = False,
    ) -> None:
        super().__init__()
        self.eval_env, self.eval_freq, self.n_episodes = eval_env, eval_freq, n_episodes
        self.csv_path, self.algo, self.seed = csv_path, algo, seed
        self.resume_path, self.wall_offset, self.append = resume_path, wall_offset, append
        self.start = time.perf_counter()

    def _on_training_start(self) -> None:
        if not self.append:  # a fresh run; a resumed one appends to its CSV
            with self.csv_path.open("w", newline="") as f:
                csv.writer(f).writerow(["algo", "seed", "timestep", "mean_return", "std_return", "wall_s"])

    def _save_resume_point(self, wall_s: float) -> None:
        """Model + replay buffer + wall clock so far, so a run cut off by the end of a session can go on."""
        assert self.resume_path is not None
        self.model.save(self.resume_path.with_suffix(".zip"))
        self.model.save_replay_buffer(self.resume_path.with_suffix(".pkl"))
        self.resume_path.with_suffix(".wall").write_text(f"{wall_s}\n")

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.n_episodes, deterministic=True)
            wall_s = round(self.wall_offset + time.perf_counter() - self.start, 1)
            with self.csv_path.open("a", newline="") as f:
                csv.writer(f).writerow([self.algo, self.seed, self.num_timesteps, mean, std, wall_s])
            print(f"{self.algo} seed={self.seed} t={self.num_timesteps} return={mean:.1f}+-{std:.1f}", flush=True)
            if self.resume_path is not None:
                self._save_resume_point(wall_s)
        return True


def run(
    algo: str,
    env_id: str,
    seed: int,
    steps: int,
    eval_freq: int,
    n_episodes: int,
    name: str = "learning",
    resume: bool = False,
    pomp_kwargs: dict | None = None,
) -> Path:
    """Train one (algo, seed) for ``steps`` env steps with periodic evaluation.

    After every evaluation the agent and its replay buffer are saved under ``checkpoints/*_resume.*``; with
    ``resume=True`` a run picks up from there (the exact-resume path of ``docs/reliability.md``), appending
    to its CSV, so a run longer than one session can be finished in the next one.
    """
    RESULTS.mkdir(parents=True, exist_ok=True)
    csv_path = RESULTS / f"{name}_{env_id}_{algo}_{seed}.csv"
    suffix = "" if name == "learning" else f"_{name}"
    ckpt = RESULTS / "checkpoints" / f"{algo}_{env_id}_{seed}{suffix}.zip"
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    resume_path = ckpt.with_name(ckpt.stem + "_resume")
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    eval_env = make_vec_env(env_id, n_envs=1, seed=seed + 1000)
    algo_cls = {"pomp": POMP, "sac": SAC}.get(algo)
    if algo_cls is None:
        raise ValueError(f"unknown algo {algo!r}")
    wall_offset = 0.0
    resumed = resume and resume_path.with_suffix(".zip").exists()
    if resumed:
        model = algo_cls.load(resume_path.with_suffix(".zip"), env=env)
        model.load_replay_buffer(resume_path.with_suffix(".pkl"))
        wall_offset = float(resume_path.with_suffix(".wall").read_text())
        print(f"resuming {algo} seed={seed} from t={model.num_timesteps} ({wall_offset:.0f} s so far)", flush=True)
    elif algo == "pomp":
        kwargs = {**POMP_KWARGS.get(env_id, {}), **(pomp_kwargs or {})}
        model = POMP("MlpPolicy", env, seed=seed, planner=None, **kwargs)
    else:
        model = SAC("MlpPolicy", env, seed=seed)
    remaining = steps - model.num_timesteps
    if remaining > 0:
        callback = PeriodicEval(
            eval_env, eval_freq, n_episodes, csv_path, algo, seed, resume_path, wall_offset, append=resumed
        )
        model.learn(remaining, callback=callback, reset_num_timesteps=not resumed)
    model.save(ckpt)
    return csv_path


def report(env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    files = sorted(RESULTS.glob(f"learning_{env_id}_*_*.csv"))
    if not files:
        raise SystemExit(f"no learning CSVs for {env_id} in {RESULTS}")
    df = pd.concat([pd.read_csv(f) for f in files])
    df.to_csv(RESULTS / f"learning_{env_id}.csv", index=False)
    fig, ax = plt.subplots(figsize=(6, 4))
    rows = []
    for algo, group in df.groupby("algo"):
        curve = group.groupby("timestep")["mean_return"].agg(["mean", "std", "count"])
        ax.plot(curve.index, curve["mean"], label=f"{algo} ({int(curve['count'].max())} seeds)")
        ax.fill_between(curve.index, curve["mean"] - curve["std"], curve["mean"] + curve["std"], alpha=0.2)
        last_t = group["timestep"].max()
        final = group[group["timestep"] == last_t]["mean_return"]
        wall = group.groupby("seed")["wall_s"].max().median()
        rows.append((algo, int(last_t), final.mean(), final.std(ddof=0), len(final), wall))
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (10 episodes)")
    ax.set_title(env_id)
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / f"learning_{env_id}.png", dpi=120)
    print(f"{'algo':8s} {'steps':>7s} {'final mean':>11s} {'std':>7s} {'seeds':>5s} {'median wall s':>13s}")
    for algo, t, mean, std, n, wall in rows:
        print(f"{algo:8s} {t:7d} {mean:11.1f} {std:7.1f} {n:5d} {wall:13.0f}")
    # Equal-steps comparison: mean over the seeds that reached each evaluation step.
    table = df.groupby(["timestep", "algo"])["mean_return"].agg(["mean", "count"]).unstack("algo")
    flat = table.copy()
    flat.columns = [f"{algo}_{stat}" for stat, algo in flat.columns]  # e.g. pomp_mean, sac_count
    flat.index = flat.index.astype(int)
    flat.to_csv(RESULTS / f"learning_{env_id}_by_step.csv")
    print("\nmean return (seeds) at equal environment steps")
    print(table.to_string(float_format=lambda v: f"{v:.1f}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=["pomp", "sac"], default="pomp")
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=15_000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--resume", action="store_true", help="go on from the last evaluation's checkpoint")
    parser.add_argument(
        "--pomp-kwargs",
        type=json.loads,
        default=None,
        help="JSON overrides of the POMP arguments, e.g. '{\"n_policy_updates\": 2}'",
    )
    parser.add_argument(
        "--name", default="learning", help="output prefix; anything but 'learning' is left out of --report"
    )
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    np.set_printoptions(precision=3)
    if args.report:
        report(args.env)
        return
    write_machine_info(args.name)
    run(
        args.algo,
        args.env,
        args.seed,
        args.steps,
        args.eval_freq,
        args.eval_episodes,
        args.name,
        args.resume,
        args.pomp_kwargs,
    )


if __name__ == "__main__":
    main()
