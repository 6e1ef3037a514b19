"""Helpers of ``benchmarks/gpu_check.sh`` (issue 13, item 5): the device probe, the machine file, a short POMP run.

    python -m benchmarks.gpu_check device                  # prints cuda or cpu
    python -m benchmarks.gpu_check machine                 # writes gpu_check_machine.json (SB3_POMP_RESULTS)
    python -m benchmarks.gpu_check train --device cuda --steps 3000 --learning-starts 1000 --max-seconds 60
    python -m benchmarks.gpu_check train --device cpu --steps 150 --learning-starts 100 --tiny

``train`` runs POMP (D3P in the loop, Hopper's H = 3 and N_p = 10; ``--tiny``: the test suite's small networks
and few updates, for a CPU smoke run) on Hopper-v5 and writes, into ``$SB3_POMP_RESULTS`` (default
``benchmarks/results``):

* ``train_episodes.csv``: one row per finished training episode, written as it ends (a run stopped by a
  timeout keeps its rows): ``timestep, episode, return, length, wall_s``;
* ``train_summary.csv``: one row, :data:`SUMMARY_FIELDS`: the wall time, the time per env step after the
  random warm-up, the updates and model fits done, the training returns and a short deterministic evaluation
  with the planner (as many of ``--eval-episodes`` as fit in the time left).

``--max-seconds`` stops training at that wall time (the row says ``stopped_early``), so that the run fits
its stage's budget.
"""

from __future__ import annotations

import argparse
import copy
import csv
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import TINY_POMP_SETTINGS

ENV = "Hopper-v5"
EPISODE_FIELDS = ["timestep", "episode", "return", "length", "wall_s"]
SUMMARY_FIELDS = [
    "device",
    "env",
    "settings",
    "steps_requested",
    "steps_done",
    "learning_starts",
    "n_policy_updates",
    "wall_s",
    "ms_per_step_after_warmup",
    "n_updates",
    "n_model_fits",
    "train_episodes",
    "train_return_last5",
    "eval_episodes",
    "eval_return_mean",
    "eval_return_min",
    "stopped_early",
]
#: POMP's settings for the run: Hopper's (H = 3, N_p = 10, the default 7/5 ensemble of 4 x 200, D3P); ``--tiny``
#: takes the tiny ones instead (:data:`benchmarks.common.TINY_POMP_SETTINGS`), for a CPU smoke run. The run's
#: ``learning_starts`` comes from ``--learning-starts`` in both.
HOPPER_SETTINGS: dict[str, Any] = dict(horizon=3, n_policy_updates=10, model_train_freq=250)


def pomp_settings(tiny: bool) -> dict[str, Any]:
    """A fresh copy of the run's POMP settings (see :data:`HOPPER_SETTINGS`)."""
    if not tiny:
        return copy.deepcopy(HOPPER_SETTINGS)
    return copy.deepcopy(TINY_POMP_SETTINGS)


def device_name() -> str:
    """``cuda`` if torch sees a CUDA device, else ``cpu``."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def write_row(path: Path, fields: list[str], row: dict[str, Any], header: bool) -> None:
    with path.open("w" if header else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if header:
            writer.writeheader()
        writer.writerow(row)


def train(args: argparse.Namespace) -> int:
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from benchmarks.common import RESULTS
    from sb3_pomp import POMP

    th.set_num_threads(args.threads)
    RESULTS.mkdir(parents=True, exist_ok=True)
    episodes_csv, summary_csv = RESULTS / "train_episodes.csv", RESULTS / "train_summary.csv"
    with episodes_csv.open("w", newline="") as f:  # the header now: rows follow as episodes end
        csv.DictWriter(f, fieldnames=EPISODE_FIELDS).writeheader()
    settings = "tiny" if args.tiny else "hopper"
    kwargs = dict(pomp_settings(args.tiny), learning_starts=args.learning_starts)
    start = time.perf_counter()
    deadline = start + args.max_seconds

    class Progress(BaseCallback):
        """Episode rows as they end, the time at the end of the warm-up, and the stop at the deadline."""

        def __init__(self) -> None:
            super().__init__()
            self.returns: list[float] = []
            self.warm: tuple[int, float] | None = None
            self.stopped_early = False

        def _on_step(self) -> bool:
            if self.warm is None and self.num_timesteps >= args.learning_starts:
                self.warm = (self.num_timesteps, time.perf_counter())
            for info in self.locals.get("infos", []):
                episode = info.get("episode")
                if episode is not None:
                    self.returns.append(float(episode["r"]))
                    row = {
                        "timestep": self.num_timesteps,
                        "episode": len(self.returns),
                        "return": round(float(episode["r"]), 2),
                        "length": int(episode["l"]),
                        "wall_s": round(time.perf_counter() - start, 2),
                    }
                    write_row(episodes_csv, EPISODE_FIELDS, row, header=False)
            if time.perf_counter() > deadline:
                self.stopped_early = True
                return False
            return True

    model = POMP("MlpPolicy", ENV, seed=args.seed, device=args.device, **kwargs)
    print(f"POMP on {model.device} ({settings} settings), {args.steps} steps, learning_starts {args.learning_starts}")
    progress = Progress()
    model.learn(args.steps, callback=progress)
    train_end = time.perf_counter()
    steps_done = int(model.num_timesteps)
    ms_per_step = float("nan")
    if progress.warm is not None and steps_done > progress.warm[0]:
        ms_per_step = 1000 * (train_end - progress.warm[1]) / (steps_done - progress.warm[0])

    # A short deterministic evaluation with the planner, as many episodes as fit before the deadline.
    env = gym.make(ENV)
    eval_returns = []
    eval_deadline = max(deadline, train_end + args.min_eval_seconds)
    for episode in range(args.eval_episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        total, done, finished = 0.0, False, True
        while not done:
            if time.perf_counter() > eval_deadline:
                finished = False
                break
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        if not finished:
            break
        eval_returns.append(total)

    last = progress.returns[-5:]
    summary = dict(
        device=str(model.device),
        env=ENV,
        settings=settings,
        steps_requested=args.steps,
        steps_done=steps_done,
        learning_starts=args.learning_starts,
        n_policy_updates=model.n_policy_updates,
        wall_s=round(time.perf_counter() - start, 1),
        ms_per_step_after_warmup=round(ms_per_step, 2),
        n_updates=int(model._n_updates),
        n_model_fits=int(model.model_pipeline.n_fits),
        train_episodes=len(progress.returns),
        train_return_last5=round(statistics.mean(last), 1) if last else "",
        eval_episodes=len(eval_returns),
        eval_return_mean=round(statistics.mean(eval_returns), 1) if eval_returns else "",
        eval_return_min=round(min(eval_returns), 1) if eval_returns else "",
        stopped_early=progress.stopped_early,
    )
    write_row(summary_csv, SUMMARY_FIELDS, summary, header=True)
    print(", ".join(f"{k} {v}" for k, v in summary.items()))
    print(f"written: {episodes_csv}, {summary_csv}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("device", help="print cuda or cpu")
    commands.add_parser("machine", help="write gpu_check_machine.json into $SB3_POMP_RESULTS")
    run = commands.add_parser("train", help="a short POMP run on Hopper-v5")
    run.add_argument("--device", default="cuda")
    run.add_argument("--steps", type=int, default=3000)
    run.add_argument("--learning-starts", type=int, default=1000)
    run.add_argument("--max-seconds", type=float, default=60.0, help="stop training at this wall time")
    run.add_argument("--eval-episodes", type=int, default=2)
    run.add_argument("--min-eval-seconds", type=float, default=5.0, help="evaluation time even after the stop")
    run.add_argument("--tiny", action="store_true", help="tiny networks and few updates (CPU smoke)")
    run.add_argument("--threads", type=int, default=1)
    run.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.command == "device":
        print(device_name())
        return 0
    if args.command == "machine":
        from benchmarks.common import write_machine_info

        print(f"written: {write_machine_info('gpu_check')}")
        return 0
    return train(args)


if __name__ == "__main__":
    sys.exit(main())
