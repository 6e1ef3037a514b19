import copy
import os

import pytest
import torch as th
from reliability import ENV, SCHEDULE, SMALL_D3P, TINY
from settings import TINY_POMP_KWARGS

from sb3_pomp import POMP

# Two cores on CI: keep torch from oversubscribing when tests run next to subprocesses.
th.set_num_threads(int(os.environ.get("SB3_POMP_TEST_THREADS", "1")))


def _tiny_pomp_kwargs() -> dict:
    """A fresh (deep) copy of the tiny settings."""
    return copy.deepcopy(TINY_POMP_KWARGS)


@pytest.fixture(scope="session")
def tiny_pomp_config():
    """Factory of fresh copies of the tiny settings (usable from module-scoped fixtures)."""
    return _tiny_pomp_kwargs


@pytest.fixture
def tiny_pomp_kwargs():
    return _tiny_pomp_kwargs()


@pytest.fixture(scope="module")
def fitted_pendulum():
    """A tiny InvertedPendulum agent after two refits, D3P on (the reliability tests' agent; one per module)."""
    model = POMP("MlpPolicy", ENV, seed=2, rollout_length=SCHEDULE, **TINY, **SMALL_D3P)
    model.learn(160)  # fits at 101 and 151
    return model
