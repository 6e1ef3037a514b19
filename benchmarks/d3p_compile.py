"""D3P decision latency: eager with autograd, eager with ``torch.func``, and compiled (issue 13, item 4).

    python -m benchmarks.d3p_compile                    # Hopper dimensions, 1 torch thread, cold compile cache
    python -m benchmarks.d3p_compile --rounds 5 --repeats 10
    python -m benchmarks.d3p_compile --device cuda      # on a GPU, with a CUDA-graphs row (gpu_check.sh)

Builds POMP's decision problem at Hopper-v5's dimensions (observation 11, action 3, H = 3) with random weights:
the default 7/5 ensemble of 4 x 200 SiLU members (normalisers set from random-action Hopper transitions, marked
fitted), the 2 x 256 twin critic and actor of POMP's ``MlpPolicy``, Hopper's termination rule, the conservative
term and the entropy bonus, as ``POMP.predict`` plans at evaluation. It then times, interleaved in one process
(so that load on a shared machine hits every row alike), single-observation ``POMP.predict`` decisions for D3P's
default settings (3 iterations x 4 step sizes) and the paper's (``D3P_PAPER_SETTINGS``: 10 x 64, clip 0.025),
each with ``backward="autograd"`` (the default), ``backward="func"`` and ``compile=True``, next to SB3 SAC's
``predict`` and one SAC training step (``sac.train(1, 256)`` after ``sac.learn(300)``) as yardsticks.

Every row is the median over ``--rounds`` interleaved rounds of the median of ``--repeats`` calls; its ratios
(to SAC's training step and ``predict``, and the speed-up over eager autograd) are medians of the per-round
ratios, each taken within one round. The issue's targets are given in SAC training steps measured in the same
run (default <= 0.93, paper <= 5.5: 10 ms and 60 ms on a day when a SAC Hopper training step takes about
11 ms). Compile times are those of the first call, from an empty inductor cache unless ``--warm-cache``.
Writes ``benchmarks/results/d3p_compile_latency.csv`` and ``d3p_compile_latency_machine.json`` and prints a
table.

Everything runs on ``--device`` (the agents and the observation; SAC's yardstick too). On CUDA a fourth row,
``compiled cudagraphs`` (``compile=True, compile_mode="reduce-overhead"``), replays the compiled units as CUDA
graphs; on CPU it would be the ``compiled`` row again, so it is left out there unless ``--modes`` names it.
``--modes`` and ``--settings`` pick rows (``eager autograd``, the baseline of the speed-ups, always runs).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import tempfile
import time
from typing import Any

#: Where the rows' settings come from: the label, and ``D3PPlanner`` keyword arguments.
MODES: dict[str, dict[str, Any]] = {
    "eager autograd": {"backward": "autograd"},
    "eager func": {"backward": "func"},
    "compiled": {"compile": True},
    "compiled cudagraphs": {"compile": True, "compile_mode": "reduce-overhead"},
}
#: Rows that only differ from another one on CUDA (CUDA graphs).
CUDA_ONLY_MODES = ("compiled cudagraphs",)
BASELINE = "eager autograd"
#: The issue's latency targets, in SAC Hopper training steps (10 ms and 60 ms at 11 ms per step, rounded down).
TARGETS = {"default": 0.93, "paper": 5.5}


def hopper_agent(seed: int, device: str = "cpu") -> tuple[Any, Any]:
    """A POMP agent at Hopper's dimensions with random weights (the model marked fitted) and a Hopper state."""
    import gymnasium as gym
    import numpy as np
    import torch as th

    from sb3_pomp import POMP

    model = POMP(
        "MlpPolicy", "Hopper-v5", horizon=3, buffer_size=1000, rollout_batch_size=100, seed=seed, device=device
    )  # fmt: skip
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=seed)
    rows, targets = [], []
    for _ in range(500):  # random-action transitions, only for the model's input and target normalisers
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append(np.concatenate([obs, action]))
        targets.append(np.concatenate([[reward], next_obs - obs]))
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    dynamics = model.dynamics
    dynamics.set_normalizers(
        th.as_tensor(np.array(rows), dtype=th.float32), th.as_tensor(np.array(targets), dtype=th.float32)
    )
    dynamics.mark_fitted(th.arange(dynamics.n_elites))
    start, _ = env.reset(seed=seed + 1)
    return model, start.astype(np.float32)


def sac_yardstick(seed: int, device: str = "cpu") -> Any:
    from stable_baselines3 import SAC

    sac = SAC("MlpPolicy", "Hopper-v5", learning_starts=256, seed=seed, device=device)
    sac.learn(300)
    return sac


def chosen_modes(requested: str | None, cuda: bool) -> list[str]:
    """
    The rows to time: ``requested`` (comma-separated names of :data:`MODES`), or all that apply on the device
    (the CUDA-graphs row only on CUDA); the baseline ``eager autograd`` always comes first.

    :raises SystemExit: For an unknown name.
    """
    if requested is None:
        names = [mode for mode in MODES if cuda or mode not in CUDA_ONLY_MODES]
    else:
        names = [name.strip() for name in requested.split(",") if name.strip()]
        unknown = sorted(set(names) - set(MODES))
        if unknown:
            raise SystemExit(f"--modes: unknown {unknown}, choose among {list(MODES)}")
    return [BASELINE] + [name for name in names if name != BASELINE]


def graph_counts() -> tuple[int, int]:
    """Graph breaks and compiled graphs Dynamo counted so far in this process."""
    from torch._dynamo.utils import counters

    return sum(counters["graph_break"].values()), int(counters["stats"].get("unique_graphs", 0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=10, help="calls per row and round (paper settings: half)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warm-cache", action="store_true", help="reuse the inductor cache (compile times drop)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--modes", default=None, help=f"comma-separated, of {list(MODES)} (default: all that apply)")
    parser.add_argument("--settings", default="default,paper", help="comma-separated: default, paper")
    args = parser.parse_args()
    if not args.warm_cache:  # before torch reads it: the compile times below are cold ones
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="d3p_compile_inductor_")

    import numpy as np
    import torch as th

    from benchmarks.common import RESULTS, median_ms, write_machine_info
    from sb3_pomp.planning import D3P_PAPER_SETTINGS, D3PPlanner

    th.set_num_threads(args.threads)
    cuda = th.device(args.device).type == "cuda"
    modes = chosen_modes(args.modes, cuda)
    all_settings = {"default": {}, "paper": dict(D3P_PAPER_SETTINGS)}
    names = [name.strip() for name in args.settings.split(",") if name.strip()]
    unknown = sorted(set(names) - set(all_settings))
    if unknown or not names:
        parser.error(f"--settings: unknown {unknown}, choose among {list(all_settings)}")
    settings = {name: all_settings[name] for name in names}
    loads = [os.getloadavg()[0]]
    model, obs = hopper_agent(args.seed, args.device)
    sac = sac_yardstick(args.seed, args.device)
    print(f"device: POMP {model.device}, SAC {sac.device}; rows {modes}", flush=True)
    decision = model.policy.planner
    planners = {
        (name, mode): D3PPlanner(horizon=3, **kw, **MODES[mode]) for name, kw in settings.items() for mode in modes
    }

    def predict(key: tuple[str, str]) -> np.ndarray:
        decision.planner = planners[key]
        return model.predict(obs, deterministic=True)[0]

    compile_s: dict[tuple[str, str], float] = {}
    actions: dict[tuple[str, str], np.ndarray] = {}
    for key in planners:
        start = time.perf_counter()
        actions[key] = predict(key)
        compile_s[key] = time.perf_counter() - start
        predict(key)  # the compiled planners' second call: any recompile shows up here, not in the timings
    breaks, graphs = graph_counts()
    for name in settings:
        for mode in modes:
            gap = float(np.abs(actions[(name, mode)] - actions[(name, "eager autograd")]).max())
            print(f"{name:8s} {mode:15s} first call {compile_s[(name, mode)]:6.1f} s, |action - autograd| = {gap:.1e}")
    print(f"Dynamo: {graphs} compiled graphs, {breaks} graph breaks", flush=True)

    obs_sac = sac.observation_space.sample()
    rows = {key: [] for key in planners}
    sac_predict, sac_train = [], []
    for r in range(args.rounds):
        for key in planners:
            rows[key].append(
                median_ms(lambda key=key: predict(key), args.repeats // 2 if key[0] == "paper" else args.repeats)
            )
        sac_predict.append(median_ms(lambda: sac.predict(obs_sac, deterministic=True), 10 * args.repeats))
        sac_train.append(median_ms(lambda: sac.train(1, 256), args.repeats))
        loads.append(os.getloadavg()[0])
        print(f"round {r + 1}/{args.rounds} done (SAC train step {sac_train[-1]:.1f} ms)", flush=True)
    if graph_counts() != (breaks, graphs):
        print(f"WARNING: Dynamo compiled again during the timings: {graph_counts()} (breaks, graphs)")

    train_ms, predict_ms = statistics.median(sac_train), statistics.median(sac_predict)
    load = statistics.mean(loads)
    table: list[dict[str, Any]] = []
    for (name, mode), samples in rows.items():
        ms = statistics.median(samples)
        # Ratios paired by round (each round's row over the same round's yardstick), then the median.
        steps = statistics.median(t / u for t, u in zip(samples, sac_train))
        speedup = statistics.median(e / t for e, t in zip(rows[(name, BASELINE)], samples))
        table.append(
            dict(
                settings=name,
                mode=mode,
                device=str(model.device),
                ms=round(ms, 2),
                sac_train_steps=round(steps, 3),
                target_sac_train_steps=TARGETS[name],
                meets_target=steps <= TARGETS[name],
                x_sac_predict=round(statistics.median(t / u for t, u in zip(samples, sac_predict)), 1),
                speedup_vs_eager_autograd=round(speedup, 2),
                first_call_s=round(compile_s[(name, mode)], 1),
                load_avg=round(load, 2),
            )
        )
    for label, ms in (("SAC predict", predict_ms), ("SAC train(1, 256)", train_ms)):
        table.append(
            dict(
                settings="sac",
                mode=label,
                device=str(sac.device),
                ms=round(ms, 3),
                sac_train_steps=round(ms / train_ms, 3),
                load_avg=round(load, 2),
            )
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "d3p_compile_latency.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    write_machine_info("d3p_compile_latency")

    print(
        f"\n{time.strftime('%Y-%m-%d %H:%M')}, {model.device}, {args.threads} torch thread(s), {os.cpu_count()} cores, "
        f"load average {min(loads):.1f}-{max(loads):.1f} during the run (shared cores: other jobs were running "
        "if it exceeds the thread count)"
    )
    print(
        f"{'settings':8s} {'mode':19s} {'ms':>8s} {'SAC steps':>9s} {'target':>6s} {'x eager':>7s} {'1st call s':>10s}"
    )
    for row in table:
        target = row.get("target_sac_train_steps", "")
        ok = {True: " ok", False: " MISS"}.get(row.get("meets_target", ""), "")
        print(
            f"{row['settings']:8s} {row['mode']:19s} {row['ms']:8.2f} {row['sac_train_steps']:9.3f} "
            f"{str(target):>6s}{ok:5s} {str(row.get('speedup_vs_eager_autograd', '')):>7s} "
            f"{str(row.get('first_call_s', '')):>10s}"
        )
    print(f"written: {path}")


if __name__ == "__main__":
    main()
