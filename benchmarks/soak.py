"""
Soak benchmark (run by hand, not in CI): the resident memory of a long POMP run must plateau once its
buffers are full.

    OMP_NUM_THREADS=1 python benchmarks/soak.py                      # 20k steps on Hopper-v5, RSS every 1k
    python benchmarks/soak.py --steps 5000 --every 500 --planner d3p  # shorter, with the default planner

Writes ``benchmarks/results/soak_<env>.csv`` (one row per sample: env steps, RSS in MiB, buffer fill levels,
seconds) and ``soak_<env>.png``, prints the RSS slope (MiB per 1k steps) after the buffers are full and
exits non-zero if it exceeds ``--max-slope``.

To keep the run affordable on a small CPU machine the defaults differ from the paper's settings, which does
not change what is measured (the code paths and every allocation pattern are the same, only sizes shrink):
``n_policy_updates=1``, no decision-time planner (``--planner d3p`` adds it), a real buffer of 5000
transitions (full at step 5000), 5000 model rollouts per refit and at most 10 epochs per model fit. RSS
is sampled after a ``gc.collect()`` so that it reflects what is retained, not garbage waiting for collection.
The CI-sized version of this check is ``tests/test_reliability.py::test_short_soak_memory_is_flat``.
"""

from __future__ import annotations

import argparse
import csv
import gc
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from sb3_pomp import POMP  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def rss_mib() -> float:
    """Current resident set size of this process in MiB (Linux ``/proc``; peak RSS elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            resident_pages = int(f.read().split()[1])
        return resident_pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class RSSRecorder(BaseCallback):
    """Samples RSS (after a full garbage collection) every ``every`` environment steps."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = int(every)
        self.records: list[dict[str, float]] = []
        self._start = time.perf_counter()

    def _sample(self) -> None:
        gc.collect()
        model: Any = self.model
        self.records.append(
            {
                "step": int(model.num_timesteps),
                "rss_mib": round(rss_mib(), 2),
                "real_buffer": int(model.replay_buffer.size() * model.replay_buffer.n_envs),
                "model_buffer": int(model.model_buffer.size()),
                "seconds": round(time.perf_counter() - self._start, 2),
            }
        )

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        self._sample()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self._sample()
        return True


def soak_kwargs(
    buffer_size: int = 5000,
    rollout_batch_size: int = 5000,
    n_policy_updates: int = 1,
    planner: str | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """POMP settings of the soak run (see the module docstring for why they differ from the paper's)."""
    kwargs: dict[str, Any] = dict(
        buffer_size=buffer_size,
        learning_starts=1000,
        n_policy_updates=n_policy_updates,
        model_train_freq=250,
        rollout_batch_size=rollout_batch_size,
        model_max_epochs=10,
        planner=planner,
    )
    kwargs.update(overrides)
    return kwargs


def run_soak(env_id: str, steps: int, every: int, seed: int = 0, **kwargs: Any) -> list[dict[str, float]]:
    """Train a POMP agent for ``steps`` env steps and return the RSS samples."""
    model = POMP("MlpPolicy", env_id, seed=seed, **kwargs)
    recorder = RSSRecorder(every)
    model.learn(steps, callback=recorder)
    return recorder.records


def rss_slope(records: list[dict[str, float]], from_step: int) -> float:
    """Least-squares RSS slope in MiB per 1000 env steps over the samples at or after ``from_step``."""
    points = [(r["step"], r["rss_mib"]) for r in records if r["step"] >= from_step]
    if len(points) < 2:
        return float("nan")
    x, y = np.array(points, dtype=float).T
    return float(np.polyfit(x / 1000.0, y, 1)[0])


def full_from(records: list[dict[str, float]], buffer_size: int, learning_starts: int, warmup: int = 0) -> int:
    """
    First sampled step at which the real buffer is full and training has run for ``warmup`` steps (the
    first updates and model fits allocate their workspaces: that is a one-off, not growth).
    """
    for r in records:
        if r["real_buffer"] >= buffer_size and r["step"] >= learning_starts + warmup:
            return int(r["step"])
    return int(records[-1]["step"])


def write_results(records: list[dict[str, float]], env_id: str, start: int, slope: float) -> tuple[Path, Path]:
    RESULTS.mkdir(parents=True, exist_ok=True)
    csv_path = RESULTS / f"soak_{env_id}.csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)
    png_path = RESULTS / f"soak_{env_id}.png"
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in records]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, [r["rss_mib"] for r in records], marker="o", label="RSS")
    ax.axvline(start, color="gray", linestyle="--", label="buffers full")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("RSS (MiB)")
    ax.set_title(f"POMP soak on {env_id}: {slope:+.2f} MiB / 1k steps once full")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return csv_path, png_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--buffer-size", type=int, default=5000)
    parser.add_argument("--rollout-batch-size", type=int, default=5000)
    parser.add_argument("--n-policy-updates", type=int, default=1)
    parser.add_argument("--planner", default=None, help="decision-time planner (default: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-slope", type=float, default=1.0, help="MiB per 1k steps allowed once full")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    kwargs = soak_kwargs(args.buffer_size, args.rollout_batch_size, args.n_policy_updates, args.planner)
    records = run_soak(args.env, args.steps, args.every, args.seed, **kwargs)
    start = full_from(records, args.buffer_size, kwargs["learning_starts"], warmup=2 * kwargs["model_train_freq"])
    slope = rss_slope(records, start)
    csv_path, png_path = write_results(records, args.env, start, slope)
    try:
        from benchmarks.common import write_machine_info

        write_machine_info("soak")
    except ImportError:  # pragma: no cover
        pass
    growth = records[-1]["rss_mib"] - next(r["rss_mib"] for r in records if r["step"] >= start)
    print(f"RSS {records[0]['rss_mib']:.0f} -> {records[-1]['rss_mib']:.0f} MiB over {records[-1]['step']} steps")
    print(f"buffers full at step {start}; since then {growth:+.1f} MiB, slope {slope:+.3f} MiB per 1k steps")
    print(f"wrote {csv_path} and {png_path}")
    ok = slope <= args.max_slope
    print("PLATEAU" if ok else f"GROWING: slope above {args.max_slope} MiB per 1k steps")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
