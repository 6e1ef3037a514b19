"""
The learned termination rule (issue 33) against the written rules, on real transitions it never saw.

For Hopper-v5, Walker2d-v5 and Ant-v5 a :class:`~sb3_pomp.learned_termination.LearnedTermination` is fitted on
the transitions of one set of episodes and scored on another (other reset seeds): agreement with the env's own
``terminated`` flags (which are its written rule's, checked here), recall of the real terminations, precision,
and the calibration of its probability (Brier score, expected calibration error over 10 bins). Two kinds of
data: a uniformly random policy (episodes end within tens of steps), and for Hopper also the three fixed SAC
policies of the offline planning study with Gaussian action noise (0.3), the states a learning agent visits.

    python -m benchmarks.termination_check                 # every env, 30k train / 20k test transitions each
    python -m benchmarks.termination_check --envs Hopper-v5 --n-train 10000 --n-test 5000
    python -m benchmarks.termination_check --envs Ant-v5 --pomp-obs --n-train 100000 --tag _ant_pomp_obs

Results: ``benchmarks/results/termination_check.csv`` (one row per env and data), ``..._calibration.csv``
(per probability bin), ``termination_check.png`` (reliability diagrams) and ``termination_check_machine.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_info

RESULTS = Path(__file__).resolve().parent / "results"
SNAPSHOTS = RESULTS / "resume" / "offline_planning"
SAC_POLICIES = ("Hopper-v5_sac_long_0_130000_steps.zip", "Hopper-v5_sac_long_0_140000_steps.zip")
SAC_POLICIES += ("Hopper-v5_sac_long_0_150000_steps.zip",)


def collect(
    env_id: str, n: int, seed: int, policies: list[Any], noise: float = 0.3, env_kwargs: dict | None = None
) -> tuple[np.ndarray, ...]:
    """``n`` transitions; each episode acts with the next of ``policies`` (``None``: uniformly random), plus noise."""
    import gymnasium as gym

    env = gym.make(env_id, **(env_kwargs or {}))
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    episode = 0
    obs, _ = env.reset(seed=seed)
    rows = []
    while len(rows) < n:
        policy = policies[episode % len(policies)]
        if policy is None:
            action = env.action_space.sample()
        else:
            action = policy.predict(obs, deterministic=True)[0] + noise * rng.standard_normal(env.action_space.shape)
            action = np.clip(action, env.action_space.low, env.action_space.high)
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, terminated))
        obs = next_obs
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
    env.close()
    return tuple(np.array(column) for column in zip(*rows))


def calibration_bins(p: np.ndarray, y: np.ndarray, n_bins: int = 10) -> list[dict[str, float]]:
    """Per probability bin: how many transitions, their mean predicted probability and their termination rate."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, n_bins - 1)
    rows = []
    for b in range(n_bins):
        mask = which == b
        if mask.any():
            rows.append(
                dict(
                    bin=b,
                    low=edges[b],
                    high=edges[b + 1],
                    n=int(mask.sum()),
                    mean_p=float(p[mask].mean()),
                    rate=float(y[mask].mean()),
                )
            )
    return rows


def score(model: Any, data: tuple[np.ndarray, ...]) -> tuple[dict[str, float], list[dict[str, float]]]:
    """Agreement, recall, precision, Brier score and expected calibration error on ``data``."""
    import torch as th

    obs, actions, next_obs, terminated = data
    o, a, n = (th.as_tensor(x, dtype=th.float32) for x in (obs, actions, next_obs))
    decided = model(o, a, n).numpy()
    p = model.probability(o, a, n).numpy()
    y = terminated.astype(bool)
    bins = calibration_bins(p, y.astype(float))
    ece = sum(b["n"] * abs(b["mean_p"] - b["rate"]) for b in bins) / len(y)
    return (
        dict(
            n_test=len(y),
            test_terminations=int(y.sum()),
            agreement=float((decided == y).mean()),
            recall=float((decided & y).sum() / max(y.sum(), 1)),
            precision=float((decided & y).sum() / max(decided.sum(), 1)),
            false_positive_rate=float((decided & ~y).sum() / max((~y).sum(), 1)),
            brier=float(((p - y) ** 2).mean()),
            brier_always_no=float(y.mean()),
            ece=float(ece),
        ),
        bins,
    )


def check(
    env_id: str, data: str, n_train: int, n_test: int, n_steps: int, seed: int, pomp_obs: bool = False
) -> tuple[dict, list[dict]]:
    """Fit on ``n_train`` transitions of ``data`` ("random" or "sac") and score on ``n_test`` others; ``pomp_obs``:
    with ``hyperparams/pomp.yml``'s env options for the task (Ant: MBPO's 27-dim observation)."""
    import gymnasium as gym
    import torch as th

    from sb3_pomp.learned_termination import LearnedTermination, TerminationTrainer
    from sb3_pomp.termination_lookup import termination_fn_for_env

    if data == "random":
        policies: list[Any] = [None]
    else:
        from stable_baselines3 import SAC

        policies = [SAC.load(SNAPSHOTS / name, device="cpu") for name in SAC_POLICIES]
    from benchmarks.arms import study_env_kwargs

    env_kwargs = study_env_kwargs(env_id) if pomp_obs else {}
    train = collect(env_id, n_train, seed, policies, env_kwargs=env_kwargs)
    test = collect(env_id, n_test, seed + 1, policies, env_kwargs=env_kwargs)
    rule = termination_fn_for_env(gym.make(env_id, **env_kwargs))
    for obs, actions, next_obs, terminated in (train, test):
        tensors = (th.as_tensor(x, dtype=th.float32) for x in (obs, actions, next_obs))
        assert np.array_equal(rule(*tensors).numpy(), terminated), f"{env_id}: the written rule disagrees with the env"
    th.manual_seed(seed)
    model = LearnedTermination(train[0].shape[1], train[1].shape[1])
    start = time.perf_counter()
    info = TerminationTrainer(model, n_steps=n_steps).fit(
        th.as_tensor(train[2], dtype=th.float32), th.as_tensor(train[3]), generator=th.Generator().manual_seed(seed)
    )
    fit_s = time.perf_counter() - start
    scores, bins = score(model, test)
    row = dict(
        env=env_id,
        obs_dim=train[0].shape[1],
        data=data,
        n_train=n_train,
        train_terminations=info.n_terminations,
        fit_steps=n_steps,
        fit_s=round(fit_s, 1),
        **scores,
    )
    return row, [dict(env=env_id, data=data, **b) for b in bins]


def plot(bins: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = sorted({(b["env"], b["data"]) for b in bins})
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3.2), squeeze=False)
    for ax, (env, data) in zip(axes[0], cases):
        mine = [b for b in bins if (b["env"], b["data"]) == (env, data)]
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        ax.scatter([b["mean_p"] for b in mine], [b["rate"] for b in mine], s=[8 + 40 * np.log10(b["n"]) for b in mine])
        ax.set_title(f"{env}, {data}", fontsize=9)
        ax.set_xlabel("predicted P(terminated)")
        ax.set_ylabel("termination rate")
    fig.suptitle("learned termination: reliability on unseen transitions (marker size: log count)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_csv(path: Path, rows: list[dict]) -> None:
    import csv

    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", default="Hopper-v5,Walker2d-v5,Ant-v5")
    parser.add_argument("--n-train", type=int, default=30_000)
    parser.add_argument("--n-test", type=int, default=20_000)
    parser.add_argument("--fit-steps", type=int, default=3000, help="gradient steps of the fit (POMP: 1000 per refit)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--pomp-obs", action="store_true", help="pomp.yml's env options (Ant: 27-dim observation)")
    parser.add_argument("--tag", default="", help="suffix of the output files")
    args = parser.parse_args(argv)
    import torch as th

    th.set_num_threads(args.threads)
    rows, bins = [], []
    for env_id in args.envs.split(","):
        for data in ("random", "sac") if env_id == "Hopper-v5" else ("random",):
            row, env_bins = check(env_id, data, args.n_train, args.n_test, args.fit_steps, args.seed, args.pomp_obs)
            print(json.dumps(row), flush=True)
            rows.append(row)
            bins += env_bins
    stem = f"termination_check{args.tag}"
    write_csv(RESULTS / f"{stem}.csv", rows)
    write_csv(RESULTS / f"{stem}_calibration.csv", bins)
    plot(bins, RESULTS / f"{stem}.png")
    info = machine_info()
    info["arguments"] = str(vars(args))
    (RESULTS / f"{stem}_machine.json").write_text(json.dumps(info, indent=2) + "\n")


if __name__ == "__main__":
    main()
