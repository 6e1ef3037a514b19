"""Settings shared by the test modules (importable: the tests folder is on sys.path under pytest)."""

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

#: Small but real POMP settings so that agent-level tests run in seconds (refits at steps 101, 151, 201, ...).
TINY_POMP_KWARGS = dict(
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


def load_benchmark(name: str) -> ModuleType:
    """Load ``benchmarks/<name>.py`` by path (the tests reuse its problem generators and helpers)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module
