"""
Check that a long training run's resident memory plateaus once its buffers are full.

:class:`RSSRecorder` is an SB3 callback that samples the process's resident set size (after a full garbage
collection, so that it reflects what is retained) and the buffer fill levels every ``every`` environment steps;
:func:`buffers_full_step` finds the first sample after which nothing should grow any more and
:func:`rss_slope` fits the growth rate from there:

.. code-block:: python

    from sb3_pomp import POMP
    from benchmarks.memory_check import RSSRecorder, buffers_full_step, rss_slope

    model = POMP("MlpPolicy", "Hopper-v5", buffer_size=5000)
    recorder = RSSRecorder(every=1000)
    model.learn(20_000, callback=recorder)
    start = buffers_full_step(recorder.records, 5000, model.learning_starts)
    print(rss_slope(recorder.records, start), "MiB per 1k steps once full")

``benchmarks/soak.py`` runs this on Hopper (``docs/reliability.md``).
"""

from __future__ import annotations

import gc
import os
import sys
import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["RSSRecorder", "buffers_full_step", "rss_mib", "rss_slope"]


def rss_mib() -> float:
    """
    :return: Current resident set size of this process in MiB (Linux ``/proc``; the peak RSS elsewhere)
    """
    try:
        with open("/proc/self/statm") as f:
            resident_pages = int(f.read().split()[1])
        return resident_pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class RSSRecorder(BaseCallback):
    """
    Samples the resident memory (after a full garbage collection) at the start of training and every ``every``
    environment steps. Each sample in :attr:`records` has ``step`` (env steps), ``rss_mib``, ``real_buffer``
    (transitions in the replay buffer, all envs; SB3 calls the callback before it stores the step's transition),
    ``model_buffer`` (transitions in POMP's model buffer; only for agents that have one) and ``seconds`` since
    the start of training.

    :param every: Sampling period in environment steps
    """

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = int(every)
        self.records: list[dict[str, float]] = []
        self._start = time.perf_counter()

    def _sample(self) -> None:
        gc.collect()
        model: Any = self.model
        record = {
            "step": int(model.num_timesteps),
            "rss_mib": round(rss_mib(), 2),
            "real_buffer": int(model.replay_buffer.size() * model.replay_buffer.n_envs),
        }
        if getattr(model, "model_buffer", None) is not None:
            record["model_buffer"] = int(model.model_buffer.size())
        record["seconds"] = round(time.perf_counter() - self._start, 2)
        self.records.append(record)

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        self._sample()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            self._sample()
        return True


def rss_slope(records: list[dict[str, float]], from_step: int) -> float:
    """
    Least-squares growth rate of the resident memory.

    :param records: The samples of an :class:`RSSRecorder`
    :param from_step: Use the samples at or after this env step
    :return: The RSS slope in MiB per 1000 env steps (NaN with fewer than two samples)
    """
    points = [(r["step"], r["rss_mib"]) for r in records if r["step"] >= from_step]
    if len(points) < 2:
        return float("nan")
    x, y = np.array(points, dtype=float).T
    return float(np.polyfit(x / 1000.0, y, 1)[0])


def buffers_full_step(records: list[dict[str, float]], buffer_size: int, learning_starts: int, warmup: int = 0) -> int:
    """
    First sampled step at which the real buffer is full and training has run for ``warmup`` steps (the first
    updates and model fits allocate their workspaces: that is a one-off, not growth).

    :param records: The samples of an :class:`RSSRecorder`
    :param buffer_size: Capacity of the replay buffer (transitions, all envs)
    :param learning_starts: The agent's ``learning_starts``
    :param warmup: Training steps to wait for after ``learning_starts``
    :return: That step, or the last sampled step if the buffer never filled
    """
    for r in records:
        if r["real_buffer"] >= buffer_size and r["step"] >= learning_starts + warmup:
            return int(r["step"])
    return int(records[-1]["step"])
