import os

import pytest
import torch as th

# Two cores on CI: keep torch from oversubscribing when tests run next to subprocesses.
th.set_num_threads(int(os.environ.get("SB3_POMP_TEST_THREADS", "1")))


def _tiny_pomp_kwargs() -> dict:
    """Small but real POMP settings so that agent-level tests run in seconds."""
    return dict(
        learning_starts=100,
        batch_size=32,
        n_policy_updates=2,
        horizon=3,
        model_train_freq=50,
        n_ensemble=3,
        n_elites=2,
        model_hidden_sizes=(32, 32),
        model_max_epochs=3,
        rollout_batch_size=200,
        buffer_size=5000,
        policy_kwargs=dict(net_arch=[32, 32]),
    )


@pytest.fixture(scope="session")
def tiny_pomp_config():
    """Factory of fresh copies of the tiny settings (usable from module-scoped fixtures)."""
    return _tiny_pomp_kwargs


@pytest.fixture
def tiny_pomp_kwargs():
    return _tiny_pomp_kwargs()
