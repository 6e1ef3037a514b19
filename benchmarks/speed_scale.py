"""
POMP's all-in cost per environment step as the real buffer grows (issue 13): refits, model rollouts and the D3P
decision in the collection loop included, at real Hopper-v5 buffers of 20k, 50k and 100k transitions, against
SB3 SAC in the same process and interleaved windows.

    python -m benchmarks.speed_scale                         # the learning study's SAC buffer, 20k/50k/100k
    python -m benchmarks.speed_scale --sizes 2000,4000 --quick   # a smoke run (small model, short windows)

The real transitions come from a saved SB3 replay buffer (``--buffer``; by default the learning study's SAC seed 0
at 100k steps, ``benchmarks/results/checkpoints/Hopper-v5_sac_0_resume_100000.pkl``), never regenerated. For each
size, in increasing order, POMP (``hyperparams/pomp.yml``'s Hopper settings: H=3, N_p=10, 7/5 ensemble, D3P at
the paper's settings in the loop) gets the first ``size`` transitions and refits its ensemble on them (warm, from
the previous size's model, as refits are in a training run; the first size from scratch), then:

* ``refit_s``, ``refit_epochs``: one more refit on the same buffer (MBPO's rule: what every 250 steps cost);
* ``rollouts_ms``: one regeneration of the model buffer (the schedule's length at that many steps);
* ``step_ms``: the median env step of ``learn`` (collection with D3P, N_p critic and actor updates), in windows
  interleaved with SAC's (``sac_step_ms``) and with no refit inside the window;
* ``ratio_all_in = (step_ms + (refit_s * 1000 + rollouts_ms) / model_train_freq) / sac_step_ms``.

Contenders: ``eager``, ``compiled`` (``compile_updates=True``: the two update losses, the same agent reloaded) and
``compiled_update`` (``compile_updates="update"``: each whole update one graph), with MBPO's refit rule, and
``<compiled contender>_flat<S>``: that step with the flat refit (``model_fit_steps=S``, ``--flat-steps``), timed on
the same buffer right after MBPO's refit. Writes
``benchmarks/results/speed_scale_Hopper-v5.csv`` (one row per size and contender, medians over repeats), a PNG of
the cost against the buffer size and a machine file.
"""

from __future__ import annotations

import argparse
import pickle
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer

from benchmarks.common import RESULTS, write_machine_info, write_rows
from benchmarks.speed import compiled_copy, end_to_end
from benchmarks.study import pomp_hyperparams
from sb3_pomp import POMP

ENV_ID = "Hopper-v5"
DEFAULT_BUFFER = RESULTS / "checkpoints" / f"{ENV_ID}_sac_0_resume_100000.pkl"
COLUMNS = ["buffer", "contender", "step_ms", "sac_step_ms", "ratio_all_in", "refit_s", "refit_epochs", "rollouts_ms"]
QUICK = dict(model_hidden_sizes=(64, 64), n_ensemble=3, n_elites=2, rollout_batch_size=2000, model_max_epochs=3)


def load_transitions(path: Path) -> ReplayBuffer:
    """The saved SB3 replay buffer (a clear error if it is missing)."""
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: pass --buffer with a saved SB3 ReplayBuffer of Hopper-v5 transitions (e.g. "
            "model.save_replay_buffer(...) after a SAC run), or resume the learning study's sac run."
        )
    with path.open("rb") as f:
        return pickle.load(f)


def fill(agent: Any, source: ReplayBuffer, n: int) -> None:
    """Give ``agent`` a fresh replay buffer holding the first ``n`` transitions of ``source``."""
    buffer = ReplayBuffer(
        max(n + 10_000, 1), agent.observation_space, agent.action_space, device="cpu", n_envs=1,
        handle_timeout_termination=True,
    )  # fmt: skip
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        getattr(buffer, name)[:n] = getattr(source, name)[:n]
    buffer.pos, buffer.full = n, False
    agent.replay_buffer = buffer


def timed_refit(pomp: POMP) -> tuple[float, int, float]:
    """One refit on the whole buffer and one model-buffer regeneration: ``(refit s, epochs, rollouts ms)``."""
    info = pomp.train_dynamics()
    pomp.model_buffer.reset()
    start = time.perf_counter()
    pomp.generate_model_rollouts()
    return info.seconds, info.epochs, 1000 * (time.perf_counter() - start)


def measure(pomp: POMP, sac: SAC, window: int, repeats: int) -> tuple[float, float]:
    """Median env step of POMP and of SAC in interleaved windows, with no refit due inside POMP's windows."""
    pomp_steps, sac_steps = [], []
    for _ in range(repeats):
        pomp._last_model_fit_timestep = pomp._agent_timesteps  # the next refit is model_train_freq steps away
        sac_steps.append(end_to_end(sac, window))
        pomp_steps.append(end_to_end(pomp, window))
    return statistics.median(pomp_steps), statistics.median(sac_steps)


def run(
    sizes: list[int],
    buffer_path: Path,
    window: int,
    repeats: int,
    quick: bool,
    compiled: bool,
    flat_steps: int = 0,
    out: Path | None = None,
) -> list[dict]:
    source = load_transitions(buffer_path)
    if source.size() < max(sizes):
        raise ValueError(f"{buffer_path} holds {source.size()} transitions, fewer than the largest size {max(sizes)}.")
    # hyperparams/pomp.yml's entry, as the learning study's pomp arm trains it.
    yml = {k: v for k, v in pomp_hyperparams(ENV_ID).items() if k not in ("n_timesteps", "policy")}
    settings = {**yml, **(QUICK if quick else {})}
    if quick:
        settings["planner_kwargs"] = dict(n_iterations=2, n_step_sizes=4)
    pomp = POMP("MlpPolicy", ENV_ID, learning_starts=0, seed=0, **settings)
    sac = SAC("MlpPolicy", ENV_ID, learning_starts=0, seed=0)
    rows = []
    for size in sorted(sizes):
        fill(pomp, source, size)
        fill(sac, source, size)
        pomp.num_timesteps = sac.num_timesteps = size  # the schedule (rollout length) of a run at this point
        pomp._setup_learn(1, reset_num_timesteps=False)  # an env and a logger for the refit's records
        pomp.train_dynamics()  # warm from the previous size (the first from scratch): a run's refit
        refit_s, epochs, rollouts_ms = timed_refit(pomp)
        refits = {"mbpo": (refit_s, epochs)}
        if flat_steps:
            trainer = pomp.policy.dynamics_trainer
            trainer.steps_per_fit = flat_steps  # model_fit_steps: the same refit on the same buffer, flat
            flat_s, flat_epochs, _ = timed_refit(pomp)
            trainer.steps_per_fit = None
            refits["flat"] = (flat_s, flat_epochs)
        contenders = {"eager": pomp}
        if compiled:
            contenders["compiled"] = compiled_copy(pomp, ENV_ID)  # the two update losses compiled
            contenders["compiled_update"] = compiled_copy(pomp, ENV_ID, "update")  # each whole update one graph
        for name, agent in contenders.items():
            step_ms, sac_ms = measure(agent, sac, window, repeats)
            for rule, (seconds, n_epochs) in refits.items():
                if rule == "flat" and name == "eager":
                    continue
                all_in = step_ms + (seconds * 1000 + rollouts_ms) / pomp.model_train_freq
                row = dict(
                    buffer=size, contender=name if rule == "mbpo" else f"{name}_flat{flat_steps}",
                    step_ms=round(step_ms, 2), sac_step_ms=round(sac_ms, 2), ratio_all_in=round(all_in / sac_ms, 2),
                    refit_s=round(seconds, 2), refit_epochs=n_epochs, rollouts_ms=round(rollouts_ms, 1),
                )  # fmt: skip
                rows.append(row)
                print(row, flush=True)
                if out is not None:
                    write_rows(out, rows, COLUMNS)  # after every row: a stopped run keeps what it measured
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in sorted({r["contender"] for r in rows}):
        mine = [r for r in rows if r["contender"] == name]
        ax.plot([r["buffer"] for r in mine], [r["ratio_all_in"] for r in mine], marker="o", label=name)
    ax.set_xlabel("real transitions in the buffer")
    ax.set_ylabel("all-in POMP step / SB3 SAC step")
    ax.set_title(f"{ENV_ID}: POMP's all-in cost vs buffer size")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="20000,50000,100000")
    parser.add_argument("--buffer", type=Path, default=DEFAULT_BUFFER)
    parser.add_argument("--window", type=int, default=30, help="env steps of learn() timed per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="a small model and planner: a smoke run")
    parser.add_argument("--no-compiled", action="store_true")
    parser.add_argument(
        "--flat-steps", type=int, default=250, help="also the compiled step with flat refits (model_fit_steps); 0: off"
    )
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    np.set_printoptions(precision=3)
    write_machine_info(f"speed_scale{args.tag}")
    sizes = [int(s) for s in args.sizes.split(",")]
    out = RESULTS / f"speed_scale_{ENV_ID}{args.tag}.csv"
    rows = run(sizes, args.buffer, args.window, args.repeats, args.quick, not args.no_compiled, args.flat_steps, out)
    plot(rows, out.with_suffix(".png"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
