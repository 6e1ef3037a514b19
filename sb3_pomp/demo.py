"""The main job: a short POMP training with a progress bar, then a planner-vs-policy evaluation.

python -m sb3_pomp.demo                       # InvertedPendulum-v5, 2000 steps (minutes on a CPU, see docs/usage.md)
python -m sb3_pomp.demo --env Hopper-v5 --steps 20000 --net 256 256 --model-net 200 200 200 200 --save pomp_hopper.zip

The demo trains POMP as the paper does (N_p = 10 updates per step, H = 4, a 7/5 ensemble refit every 250
steps, D3P in the loop) with networks sized for a 4-dimensional task: 64 x 64 actor and critic, 4 x 64 ensemble
members (``--net`` / ``--model-net``; the paper's 256 x 256 and 4 x 200 are ``hyperparams/pomp.yml``'s), which
makes it several times faster than with the full-size networks (docs/usage.md has the timing). Each update is one
``torch.compile`` graph (``compile_updates="update"``, about twice as fast as eager on these sizes) when a C++
compiler is found (``--compile auto``, the default; ``on`` / ``off`` force it); the choice is printed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_pomp import POMP
from sb3_pomp.torch_compile import CPP_COMPILERS, find_cpp_compiler

#: The values of ``--compile``.
COMPILE_CHOICES = ("auto", "on", "off")


def resolve_compile(choice: str, environ: dict[str, str] | None = None) -> tuple[bool, str]:
    """
    Whether the demo compiles its updates, and the line it prints about that choice.

    :param choice: ``"on"``, ``"off"`` or ``"auto"`` (on when a C++ compiler is on the ``PATH``: ``$CXX`` first,
        then :data:`sb3_pomp.torch_compile.CPP_COMPILERS`; torch.compile needs one on CPU).
    :param environ: The environment to read ``CXX`` and ``PATH`` from (default: ``os.environ``).
    :return: ``(compile, message)``.
    """
    if choice not in COMPILE_CHOICES:
        raise ValueError(f"--compile must be auto, on or off, got {choice!r}.")
    if choice == "off":
        return False, "updates run eagerly (--compile off)"
    if choice == "on":
        return True, "each update compiled with torch.compile (--compile on; the first updates take up to a minute)"
    found = find_cpp_compiler(environ)
    if found:
        return True, (
            f"each update compiled with torch.compile (C++ compiler {found}; the first updates take up to a "
            "minute; --compile off runs them eagerly)"
        )
    return False, (
        "no C++ compiler found ($CXX, " + ", ".join(CPP_COMPILERS) + "): updates run eagerly, about 2x slower; "
        "install one (e.g. `apt install g++`) to compile them, or pass --compile off to skip this check"
    )


def demo_agent(
    env_id: str = "InvertedPendulum-v5",
    seed: int = 0,
    learning_starts: int = 500,
    updates: int = 10,
    horizon: int = 4,
    net: tuple[int, ...] = (64, 64),
    model_net: tuple[int, ...] = (64, 64, 64, 64),
    compile_updates: bool = False,
    device: str = "auto",
    **kwargs: object,
) -> POMP:
    """
    The demo's agent (the paper's schedule with networks sized for a small task).

    :param env_id: The env.
    :param seed: Its seed.
    :param learning_starts: Random-action steps before the first refit and update.
    :param updates: N_p, critic and actor updates per step.
    :param horizon: H of the MAAC loss and of the planner.
    :param net: Actor and critic hidden sizes.
    :param model_net: Ensemble member hidden sizes.
    :param compile_updates: Compile each whole update (``compile_updates="update"``).
    :param device: The torch device.
    :param kwargs: Further POMP arguments (e.g. ``model_fit_steps``, ``model_kwargs``).
    """
    return POMP(
        "MlpPolicy",
        env_id,
        learning_starts=learning_starts,
        n_policy_updates=updates,
        horizon=horizon,
        compile_updates="update" if compile_updates else False,
        policy_kwargs={"net_arch": list(net)},
        model_hidden_sizes=tuple(model_net),
        rollout_batch_size=20_000,
        seed=seed,
        device=device,
        verbose=0,
        **kwargs,
    )


def evaluate_planner_vs_policy(
    model: POMP, env_id: str, n_episodes: int, seed: int, max_steps: int
) -> dict[str, tuple[float, float, float]]:
    """Mean/std return (and seconds) of the agent with its planner and with the policy alone, same seeds."""
    results = {}
    planner, planner_kwargs = model.planner, dict(model.planner_kwargs)
    for label, name in (("policy only (MAAC)", None), (f"planner ({planner})", planner)):
        model.set_planner(name, **(planner_kwargs if name else {}))
        eval_env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=dict(max_episode_steps=max_steps))
        start = time.perf_counter()
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=n_episodes, deterministic=True)
        results[label] = (float(mean), float(std), time.perf_counter() - start)
    model.set_planner(planner, **planner_kwargs)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--updates", type=int, default=10, help="n_policy_updates: critic and actor updates per step")
    parser.add_argument("--horizon", type=int, default=4, help="H of the MAAC loss and of the planner")
    parser.add_argument("--fit-steps", type=int, default=None, help="model_fit_steps (flat refits); default MBPO's")
    parser.add_argument(
        "--net", type=int, nargs="+", default=[64, 64], help="actor and critic hidden sizes (SAC's: 256 256)"
    )
    parser.add_argument(
        "--model-net", type=int, nargs="+", default=[64] * 4, help="ensemble member hidden sizes (the paper's: 200 x 4)"
    )
    parser.add_argument(
        "--compile",
        default="auto",
        choices=COMPILE_CHOICES,
        help="compile each update with torch.compile (auto: when a C++ compiler is found)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--eval-max-steps", type=int, default=300, help="episode cap during the evaluation")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--save", default=None, help="where to save the trained agent (.zip)")
    args = parser.parse_args()

    compile_updates, compile_message = resolve_compile(args.compile)
    model = demo_agent(
        args.env,
        args.seed,
        learning_starts=args.learning_starts,
        updates=args.updates,
        horizon=args.horizon,
        net=tuple(args.net),
        model_net=tuple(args.model_net),
        compile_updates=compile_updates,
        device=args.device,
        model_fit_steps=args.fit_steps,
    )
    print(f"Training POMP (D3P planner) on {args.env} for {args.steps} steps on {model.device}: {compile_message} ...")
    start = time.perf_counter()
    model.learn(args.steps, progress_bar=True)
    print(f"trained in {time.perf_counter() - start:.0f} s; dynamics model refit {model.model_pipeline.n_fits} times")
    if args.save:
        model.save(args.save)
        print(f"saved to {args.save}")
    results = evaluate_planner_vs_policy(
        model, args.env, args.eval_episodes, seed=args.seed + 100, max_steps=args.eval_max_steps
    )
    print(
        f"\nEvaluation on {args.env}, {args.eval_episodes} episodes each, capped at {args.eval_max_steps} steps "
        "(deterministic):"
    )
    print(f"{'decision rule':24s} {'mean return':>12s} {'std':>8s} {'eval s':>8s}")
    for label, (mean, std, seconds) in results.items():
        print(f"{label:24s} {mean:12.1f} {std:8.1f} {seconds:8.1f}")
    np.set_printoptions(precision=3)


if __name__ == "__main__":
    main()
