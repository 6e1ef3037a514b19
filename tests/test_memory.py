"""Memory (docs/reliability.md): the RSS helpers and a short soak whose memory stays flat."""

from __future__ import annotations

import math

import pytest
from stable_baselines3 import SAC

from benchmarks.memory_check import RSSRecorder, buffers_full_step, rss_slope
from sb3_pomp import POMP


def test_memory_check_helpers():
    """The soak's helpers on known samples, and the recorder on an agent without a model buffer."""
    records = [
        {"step": step, "rss_mib": rss, "real_buffer": min(step, 300)}
        for step, rss in [(0, 100.0), (200, 150.0), (300, 160.0), (400, 162.0), (500, 164.0)]
    ]
    assert buffers_full_step(records, 300, learning_starts=100) == 300
    assert buffers_full_step(records, 300, learning_starts=100, warmup=250) == 400
    assert buffers_full_step(records, 1000, learning_starts=100) == 500  # never full: the last sample
    assert rss_slope(records, 300) == pytest.approx(20.0)  # 2 MiB per 100 steps
    assert math.isnan(rss_slope(records, 500))
    recorder = RSSRecorder(every=10)
    SAC("MlpPolicy", "Pendulum-v1", learning_starts=1000, seed=0).learn(20, callback=recorder)
    assert [r["step"] for r in recorder.records] == [0, 10, 20]
    assert set(recorder.records[0]) == {"step", "rss_mib", "real_buffer", "seconds"}
    assert recorder.records[-1]["real_buffer"] == 19  # sampled before SB3 stores the step's transition
    assert recorder.records[-1]["rss_mib"] > 0


def test_short_soak_memory_is_flat():
    """CI-sized version of benchmarks/soak.py: RSS must not grow once the buffers are full."""
    buffer_size = 300
    kwargs = dict(
        buffer_size=buffer_size,
        rollout_batch_size=300,
        n_policy_updates=1,
        planner=None,
        learning_starts=200,
        batch_size=32,
        horizon=3,
        model_train_freq=100,
        n_ensemble=3,
        n_elites=2,
        model_hidden_sizes=(32, 32),
        model_max_epochs=3,
        policy_kwargs=dict(net_arch=[32, 32]),
    )
    recorder = RSSRecorder(every=125)
    POMP("MlpPolicy", "Hopper-v5", seed=0, **kwargs).learn(1250, callback=recorder)
    records = recorder.records
    start = buffers_full_step(records, buffer_size, kwargs["learning_starts"])
    assert start <= 500
    after = [r for r in records if r["step"] >= start]
    growth = after[-1]["rss_mib"] - after[0]["rss_mib"]
    slope = rss_slope(records, start)
    assert growth < 10.0 and slope < 8.0, (growth, slope, records)
