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
is sampled after a ``gc.collect()`` so that it reflects what is retained, not garbage waiting for collection
(``benchmarks.memory_check.RSSRecorder``; the same helpers check any other agent's memory).
The CI-sized version of this check is ``tests/test_memory.py::test_short_soak_memory_is_flat``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.memory_check import RSSRecorder, buffers_full_step, rss_slope  # noqa: E402
from sb3_pomp import POMP  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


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
    start = buffers_full_step(
        records, args.buffer_size, kwargs["learning_starts"], warmup=2 * kwargs["model_train_freq"]
    )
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
