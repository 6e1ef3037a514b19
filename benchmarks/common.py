"""Shared helpers for the benchmark scripts (run by hand, not in CI)."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Where results go: ``benchmarks/results`` of this checkout, or ``$SB3_POMP_RESULTS`` (a benchmark run from a
#: worktree of a fixed commit writes into the main checkout's results this way).
RESULTS = Path(os.environ.get("SB3_POMP_RESULTS", Path(__file__).resolve().parent / "results")).resolve()


CHECKOUT = Path(__file__).resolve().parent.parent


#: Small but real POMP settings for smoke runs, behaviour checks and the tests (``tests/settings.py``'s
#: ``TINY_POMP_KWARGS``): refits at steps 101, 151, 201, ... of a run.
TINY_POMP_SETTINGS: dict[str, Any] = dict(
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


def env_file_name(env_id: str) -> str:
    """An env id as it appears in file names: ``/`` (a namespace, e.g. ``dm_control/``) becomes ``-``, as the RL
    Zoo writes it; gymnasium's own ids are unchanged."""
    return env_id.replace("/", "-")


def default_checkpoints() -> Path:
    """Where the learning studies keep their checkpoints and logs: ``$SB3_POMP_STUDY_DIR``, else
    ``benchmarks/results/checkpoints`` (not tracked by git)."""
    return Path(os.environ.get("SB3_POMP_STUDY_DIR", RESULTS / "checkpoints")).resolve()


def checkout_commit(root: Path = CHECKOUT) -> str:
    """The commit of the checkout at ``root`` (whatever the working directory), ``+uncommitted`` after it when
    its code (``sb3_pomp``, ``benchmarks/*.py``, ``hyperparams``; results and docs excluded) has changes."""
    git = dict(text=True, cwd=root, stderr=subprocess.DEVNULL)
    try:
        commit = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], **git).strip()
        changed = subprocess.check_output(
            ["git", "status", "--porcelain", "--", "sb3_pomp", "benchmarks/*.py", "hyperparams"], **git
        ).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+uncommitted" if changed else "")


#: The commit of the code this process loaded: a result written after the checkout moved on (a long benchmark
#: beside ongoing work) still names the code that measured it.
LOADED_COMMIT = checkout_commit()


def machine_info() -> dict[str, str]:
    """What the numbers were measured on (written next to every result file)."""
    import torch

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = "none"
    if torch.cuda.is_available():
        gpu = f"{torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda}, {torch.cuda.device_count()} device(s))"
    info = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "load_average_1_5_15_min": " ".join(f"{load:.2f}" for load in os.getloadavg()),
        "cpu": cpu,
        "gpu": gpu,
        "cores": str(os.cpu_count()),
        "torch_threads": str(torch.get_num_threads()),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "commit": LOADED_COMMIT,
    }
    now = checkout_commit()
    if now != LOADED_COMMIT:
        info["checkout_commit_when_written"] = now
    return info


def write_rows(path: Path, rows: list[dict[str, Any]], fieldnames: list[str] | None = None) -> None:
    """Write ``rows`` as a CSV with a header (the first row's keys unless ``fieldnames`` is given)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames or list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def append_row(path: Path, row: dict[str, Any], fieldnames: list[str]) -> None:
    """Append one row to the CSV at ``path`` (its header first if the file is new): a benchmark that stops keeps every
    row it finished, and a restart skips them."""
    new_file = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        if new_file:
            writer.writeheader()
        writer.writerow(row)


def write_machine_info(name: str) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}_machine.json"
    path.write_text(json.dumps(machine_info(), indent=2) + "\n")
    return path


def synchronize() -> None:
    """Wait for the CUDA device's queued work, if CUDA is in use in this process (a no-op on CPU)."""
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def median_ms(fn: Callable[[], Any], n: int) -> float:
    """Median wall time of ``n`` calls of ``fn`` in ms, after one warm-up call (each call's CUDA work included)."""
    fn()
    synchronize()
    samples = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        synchronize()
        samples.append(time.perf_counter() - start)
    return 1000 * statistics.median(samples)


@contextlib.contextmanager
def policy_alone(agent: Any) -> Iterator[None]:
    """Within the block ``agent.predict`` is its policy alone: a POMP planner is detached, then put back."""
    policy = agent.policy
    planner = getattr(policy, "planner", None)
    if planner is not None:
        policy.planner = None
    try:
        yield
    finally:
        if planner is not None:
            policy.planner = planner


def env_action(agent: Any, action: Any) -> Any:
    """An action in ``[-1, 1]`` (clipped there) mapped to the env's bounds, as SB3 does with squashed actions."""
    import numpy as np

    return agent.policy.unscale_action(np.clip(action, -1.0, 1.0))


def real_open_loop(env: Any, qpos: Any, qvel: Any, actions: Any, agent: Any) -> tuple[list, list, bool]:
    """
    From the simulator state ``(qpos, qvel)``, execute the first ``H-1`` actions of a plan ``[H, m]`` (in
    ``[-1, 1]``, mapped to the env's bounds as ``agent`` maps its own) open loop. Returns the real states
    ``x_1 .. x_{H-1}`` reached (until a termination), the real rewards and whether the env terminated.
    """
    env.reset()
    env.unwrapped.set_state(qpos, qvel)
    states, rewards = [], []
    for a in actions[:-1]:
        obs, r, terminated, _, _ = env.unwrapped.step(env_action(agent, a))
        states.append(obs)
        rewards.append(float(r))
        if terminated:
            return states, rewards, True
    return states, rewards, False


@dataclass
class RealPlan:
    """A plan's first ``H-1`` actions executed in the real env (:func:`real_plan`)."""

    states: list  #: the real states reached, ``x_1 .. x_{H-1}`` (fewer on a termination)
    rewards: list[float]  #: their real rewards
    terminated: bool  #: whether the env terminated on the way
    rewards_part: float  #: the discounted sum of ``rewards``
    objective: float  #: ``rewards_part`` plus ``gamma^(H-1)`` times the terminal value unless terminated


def real_plan(
    env: Any,
    qpos: Any,
    qvel: Any,
    obs: Any,
    plan: Any,
    agent: Any,
    terminal_value: Callable[[Any, Any], Any],
    gamma: float,
) -> RealPlan:
    """
    A plan's objective measured in the real env: from ``(qpos, qvel)`` (whose observation is ``obs``), its first
    ``H-1`` actions open loop (:func:`real_open_loop`), then ``terminal_value(x, a)`` (tensors ``[1, n]``,
    ``[1, m]``; the planner's critic term) at the real state reached before the plan's last action ``a`` (``obs``
    for ``H = 1``), unless the env terminated on the way.
    """
    import torch as th

    states, rewards, terminated = real_open_loop(env, qpos, qvel, plan, agent)
    rewards_part = float(sum(gamma**h * r for h, r in enumerate(rewards)))
    objective = rewards_part
    if not terminated:
        last = th.as_tensor(states[-1] if states else obs, dtype=th.float32).reshape(1, -1)
        with th.no_grad():
            value = terminal_value(last, th.as_tensor(plan[-1], dtype=th.float32).reshape(1, -1))
        objective += gamma ** (len(plan) - 1) * float(value.reshape(-1)[0])
    return RealPlan(states, rewards, terminated, rewards_part, objective)


def real_decision_return(
    env: Any, qpos: Any, qvel: Any, first: Any, agent: Any, follow: int, gamma: float, bootstrap: bool = True
) -> float:
    """
    The real discounted return of the action ``first`` (in ``[-1, 1]``) from ``(qpos, qvel)``, then the actor's
    deterministic action for the next ``follow - 1`` steps, plus, if ``bootstrap`` and the episode is still alive,
    the critic's value of the state reached at step ``follow`` (at the actor's action there, discounted by
    ``gamma^follow``).
    """
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    env.reset()
    env.unwrapped.set_state(qpos, qvel)
    obs, r, done, _, _ = env.unwrapped.step(env_action(agent, first))
    total = float(r)
    for t in range(1, follow + int(bootstrap)):  # t == follow only to bootstrap
        if done:
            break
        with th.no_grad():
            x = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)
            action = agent.policy.actor(x, deterministic=True)
            if t == follow:  # the critic's value of the rest (gamma^follow weighs it little)
                return total + gamma**t * float(min_q(agent.policy.critic, x, action).reshape(-1)[0])
        obs, r, done, _, _ = env.unwrapped.step(env_action(agent, action.numpy()[0]))
        total += gamma**t * float(r)
    return total


@dataclass
class Episode:
    """One deterministic episode: ``(obs, qpos, qvel)`` before each step, its return and the final ``qpos``."""

    states: list[tuple[Any, Any, Any]]
    total_return: float
    final_qpos: Any


def record_episode(agent: Any, env: Any, seed: int) -> Episode:
    """Play one deterministic episode of ``agent.predict`` on a MuJoCo ``env`` reset with ``seed``."""
    obs, _ = env.reset(seed=seed)
    states, total, done = [], 0.0, False
    while not done:
        data = env.unwrapped.data
        states.append((obs.copy(), data.qpos.copy(), data.qvel.copy()))
        obs, r, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True)[0])
        total, done = total + float(r), terminated or truncated
    return Episode(states, total, env.unwrapped.data.qpos.copy())
