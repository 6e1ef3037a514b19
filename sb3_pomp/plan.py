"""
Plan on top of an RL Zoo agent: load it and its replay buffer, fit (or load) a model, and compare the real
return with and without the planner, episode by episode, on the same episode seeds.

    python -m rl_zoo3.train --algo sac --env Hopper-v5 --save-replay-buffer -f logs/
    python -m sb3_pomp.plan --algo sac --env Hopper-v5 -f logs/ -n 5
    python -m sb3_pomp.plan --algo sac --env Hopper-v5 -f logs/ --save-model logs/planned.zip   # keep the model
    python -m sb3_pomp.plan --algo sac --env Hopper-v5 -f logs/ --load-model logs/planned.zip   # reuse it
"""

from __future__ import annotations

import argparse
import ast
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Agent classes by the RL Zoo's algo names (imported lazily).
AGENT_CLASSES = {
    "sac": ("stable_baselines3", "SAC"),
    "td3": ("stable_baselines3", "TD3"),
    "ddpg": ("stable_baselines3", "DDPG"),
    "tqc": ("sb3_contrib", "TQC"),
    "crossq": ("sb3_contrib", "CrossQ"),
    "pomp": ("sb3_pomp", "POMP"),
}


def agent_class(algo: str) -> type:
    """The SB3 class of an RL Zoo algo name (``sac``, ``td3``, ``ddpg``, ``tqc``, ``crossq``, ``pomp``)."""
    import importlib

    if algo not in AGENT_CLASSES:
        raise ValueError(
            f"--algo {algo}: planning needs an off-policy agent with a Q-function critic, one of "
            f"{sorted(AGENT_CLASSES)}"
        )
    module, name = AGENT_CLASSES[algo]
    return getattr(importlib.import_module(module), name)


def zoo_run_folder(folder: str | pathlib.Path, algo: str, env_id: str, exp_id: int = 0) -> pathlib.Path:
    """``<folder>/<algo>/<env_id>_<exp_id>``; ``exp_id=0`` picks the latest run, as ``rl_zoo3.enjoy`` does."""
    base = pathlib.Path(folder) / algo
    runs = sorted(
        (int(p.name.rsplit("_", 1)[1]), p)
        for p in base.glob(f"{env_id}_*")
        if p.is_dir() and p.name.rsplit("_", 1)[1].isdigit()
    )
    if not runs:
        raise FileNotFoundError(f"no RL Zoo run of {algo} on {env_id} under {base} (expected {base}/{env_id}_<id>/)")
    if exp_id == 0:
        return runs[-1][1]
    for run_id, path in runs:
        if run_id == exp_id:
            return path
    raise FileNotFoundError(f"no run {env_id}_{exp_id} under {base}; found {[p.name for _, p in runs]}")


@dataclass
class EpisodeReturns:
    """Paired real returns of the policy alone and of the planner, one pair per episode seed."""

    seeds: list[int]
    policy: list[float]
    planner: list[float]
    planner_seconds: float

    @property
    def improvement(self) -> np.ndarray:
        return np.asarray(self.planner) - np.asarray(self.policy)

    def interval(self, level: float = 0.95) -> tuple[float, float, float]:
        """Mean paired improvement and its t-interval (``(mean, low, high)``; NaN bounds for one episode)."""
        d = self.improvement
        mean = float(d.mean())
        if len(d) < 2:
            return mean, math.nan, math.nan
        from scipy import stats

        half = float(stats.t.ppf(0.5 + level / 2, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d)))
        return mean, mean - half, mean + half


def episode_return(
    predict: Callable[[np.ndarray], np.ndarray], env_id: str, seed: int, env_kwargs: dict | None = None
) -> float:
    """The undiscounted return of one full episode of ``predict`` (deterministic) from ``reset(seed=seed)``."""
    from sb3_pomp.dmc import make_env

    env = make_env(env_id, render_mode=None, **(env_kwargs or {}))
    try:
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(predict(obs))
            total += float(reward)
            done = terminated or truncated
        return total
    finally:
        env.close()


def compare_returns(
    agent: Any,
    planned: Any,
    env_id: str,
    seeds: Sequence[int],
    env_kwargs: dict | None = None,
    on_episode: Callable[[int, float, float], None] | None = None,
) -> EpisodeReturns:
    """
    Real returns of ``agent`` alone and of ``planned`` on the same episode seeds (deterministic decisions).

    :param on_episode: Called as ``(seed, policy_return, planner_return)`` after each pair.
    """
    out = EpisodeReturns([], [], [], 0.0)
    for seed in seeds:
        alone = episode_return(lambda o: agent.predict(o, deterministic=True)[0], env_id, seed, env_kwargs)
        start = time.perf_counter()
        with_planner = episode_return(lambda o: planned.predict(o, deterministic=True)[0], env_id, seed, env_kwargs)
        out.planner_seconds += time.perf_counter() - start
        out.seeds.append(int(seed))
        out.policy.append(alone)
        out.planner.append(with_planner)
        if on_episode is not None:
            on_episode(int(seed), alone, with_planner)
    return out


def _literal_dict(text: str | None) -> dict[str, Any]:
    """Parse ``"dict(a=1, b=2.0)"`` or ``"{'a': 1}"`` (literals only) as the zoo's ``-params`` do."""
    if not text:
        return {}
    tree = ast.parse(text, mode="eval").body
    if isinstance(tree, ast.Call) and isinstance(tree.func, ast.Name) and tree.func.id == "dict" and not tree.args:
        return {kw.arg: ast.literal_eval(kw.value) for kw in tree.keywords}
    value = ast.literal_eval(tree)
    if not isinstance(value, dict):
        raise ValueError(f"expected a dict, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", required=True, help=f"the zoo agent's algo: {', '.join(sorted(AGENT_CLASSES))}")
    parser.add_argument("--env", required=True, help="env id, e.g. Hopper-v5")
    parser.add_argument("-f", "--folder", default="logs", help="the zoo's log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run id (0: the latest)")
    parser.add_argument("--load-best", action="store_true", help="use best_model.zip (the zoo's --eval-freq)")
    parser.add_argument("--load-checkpoint", type=int, help="use rl_model_<N>_steps.zip (the zoo's --save-freq)")
    parser.add_argument("--replay-buffer", type=pathlib.Path, help="default: replay_buffer.pkl of the run")
    parser.add_argument("--n-transitions", type=int, help="fit the model on the first N transitions only")
    parser.add_argument("--min-transitions", type=int, default=1000, help="refuse smaller buffers")
    parser.add_argument("--load-model", type=pathlib.Path, help="a PlannedAgent zip saved before (skips the fit)")
    parser.add_argument("--save-model", type=pathlib.Path, help="save the fitted PlannedAgent here")
    parser.add_argument("--planner", default="d3p")
    parser.add_argument(
        "--planner-kwargs",
        help='D3P: the paper\'s 10 x 64 x 0.025 by default; e.g. "dict(compile=True)" (faster decisions) or '
        '"dict(n_iterations=3, n_step_sizes=4, step_clip=0.0833)" (the fast settings)',
    )
    parser.add_argument(
        "--model-kwargs", help='ensemble and training arguments, e.g. "dict(n_members=7, max_epochs=50)"'
    )
    parser.add_argument("--horizon", type=int, help="plan length (default 3; a POMP agent's own horizon)")
    parser.add_argument("--conservative-coef", type=float, default=0.1)
    parser.add_argument("--uncertainty-coef", type=float, default=0.0)
    parser.add_argument("-n", "--n-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="episode seeds are seed, seed + 1, ...")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)

    import torch as th

    from sb3_pomp.planned import PlannedAgent

    th.manual_seed(args.seed)
    run = zoo_run_folder(args.folder, args.algo, args.env, args.exp_id)
    if args.load_best:
        agent_zip = run / "best_model.zip"
    elif args.load_checkpoint is not None:
        agent_zip = run / f"rl_model_{args.load_checkpoint}_steps.zip"
    else:
        agent_zip = run / f"{args.env}.zip"
    if not agent_zip.exists():
        raise SystemExit(f"no agent at {agent_zip}")
    agent = agent_class(args.algo).load(agent_zip, device=args.device)
    print(f"agent: {agent_zip}")
    if args.load_model is not None:
        planned = PlannedAgent.load(args.load_model, agent=agent, env=args.env)
        print(f"model: {args.load_model}")
    else:
        buffer = args.replay_buffer or run / "replay_buffer.pkl"
        if not buffer.exists():
            raise SystemExit(
                f"no replay buffer at {buffer}: train with --save-replay-buffer, or pass --replay-buffer / --load-model"
            )
        agent.load_replay_buffer(buffer)
        planned = PlannedAgent(
            agent,
            planner=args.planner,
            planner_kwargs=_literal_dict(args.planner_kwargs),
            model_kwargs=_literal_dict(args.model_kwargs),
            horizon=args.horizon,
            decision=dict(conservative_coef=args.conservative_coef, uncertainty_coef=args.uncertainty_coef),
            env=args.env,
            n_transitions=args.n_transitions,
            min_transitions=args.min_transitions,
            seed=args.seed,
        )
        info = planned.fit_info
        if info is not None:
            print(
                f"model: fitted on {info.n_train + info.n_holdout} transitions, {info.epochs} epochs, "
                f"{info.seconds:.0f} s"
            )
    if args.save_model is not None:
        planned.save(args.save_model, agent_path=agent_zip)
        print(f"saved the planner to {args.save_model}")
    print(f"planner: {planned.planner!r}\n")
    print(f"{'episode seed':>12s} {'policy':>10s} {'planner':>10s} {'difference':>11s}")

    def show(seed: int, alone: float, with_planner: float) -> None:
        print(f"{seed:12d} {alone:10.1f} {with_planner:10.1f} {with_planner - alone:+11.1f}", flush=True)

    result = compare_returns(agent, planned, args.env, range(args.seed, args.seed + args.n_episodes), on_episode=show)
    mean, low, high = result.interval()
    print(
        f"\nmean return: policy {np.mean(result.policy):.1f}, planner {np.mean(result.planner):.1f}; "
        f"improvement {mean:+.1f} (95% interval {low:+.1f} .. {high:+.1f}, paired by seed); "
        f"planner {result.planner_seconds / max(1, args.n_episodes):.0f} s per episode"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
