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
* ``step_ms``: the mean env step of ``learn`` in a window (collection with D3P, N_p critic and actor updates, no
  refit inside the window), median over ``--repeats`` rounds; in each round every contender's window comes right
  after a window of SAC (``sac_step_ms``, the same median), in an order that rotates from round to round;
* ``ratio_all_in``: the median over the rounds of ``(step + (refit_s * 1000 + rollouts_ms) / model_train_freq) /
  SAC step``, each contender's window with the SAC window just before it.

Contenders (``--contenders``): ``eager``, ``compiled`` (``compile_updates=True``: the two update losses, the same
agent reloaded), ``compiled_update`` (``compile_updates="update"``: each whole update one graph) and
``compiled_all`` (that, and D3P's iteration compiled in the collection loop), with MBPO's refit rule, and
``<compiled contender>_flat<S>``: that step with the flat refit (``model_fit_steps=S``, ``--flat-steps``), timed on
the same buffer right after MBPO's refit. Merges its rows into
``benchmarks/results/speed_scale_Hopper-v5.csv`` (one row per size and contender, medians over repeats), a PNG of
the cost against the buffer size and a machine file.
"""

from __future__ import annotations

import argparse
import csv
import pickle
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer

from benchmarks.arms import pomp_hyperparams
from benchmarks.common import RESULTS, write_machine_info, write_rows
from benchmarks.speed import compiled_copy
from sb3_pomp import POMP

ENV_ID = "Hopper-v5"
DEFAULT_BUFFER = RESULTS / "checkpoints" / f"{ENV_ID}_sac_0_resume_100000.pkl"
COLUMNS = ["buffer", "contender", "step_ms", "sac_step_ms", "ratio_all_in", "refit_s", "refit_epochs", "rollouts_ms"]
#: ``eager``; ``compiled``: ``compile_updates=True`` (the two update losses); ``compiled_update``:
#: ``compile_updates="update"`` (each whole update one graph); ``compiled_all``: that and D3P compiled in the loop.
#: ``compiled_update_no_planner``: ``compiled_update`` with ``planner=None`` (what D3P in the loop costs).
CONTENDERS = ("eager", "compiled", "compiled_update", "compiled_all", "compiled_update_no_planner")


def _contender_key(name: str) -> tuple[int, str]:
    """Rows in the order of :data:`CONTENDERS`, each flat variant after its contender."""
    base = name.split("_flat")[0]
    return (CONTENDERS.index(base) if base in CONTENDERS else len(CONTENDERS), name)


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


def window_ms(model: Any, steps: int) -> float:
    """The mean wall time of one env step of ``model.learn`` over ``steps`` steps (what a run pays), in ms."""
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return 1000 * (time.perf_counter() - start) / steps


def measure(agents: dict[str, POMP], sac: SAC, window: int, repeats: int) -> dict[str, list[tuple[float, float]]]:
    """
    ``repeats`` rounds; in each, every agent (in an order that rotates from round to round) runs one window right
    after a window of SAC, with no refit due inside it: per agent, the ``(POMP ms, SAC ms)`` pairs.
    """
    pairs: dict[str, list[tuple[float, float]]] = {name: [] for name in agents}
    names = list(agents)
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            pomp = agents[name]
            pomp.model_pipeline.last_fit_timestep = (
                pomp._agent_timesteps
            )  # the next refit is model_train_freq steps away
            sac_ms = window_ms(sac, window)
            pairs[name].append((window_ms(pomp, window), sac_ms))
    return pairs


def run(
    sizes: list[int],
    buffer_path: Path,
    window: int,
    repeats: int,
    quick: bool,
    contenders: tuple[str, ...] = CONTENDERS,
    flat_steps: int = 0,
    out: Path | None = None,
) -> list[dict]:
    """
    Measure ``contenders`` (names of :data:`CONTENDERS`) at every size; with ``out``, the rows are merged into
    that CSV after every row (a row of the same buffer and contender is replaced, others are kept).
    """
    unknown = set(contenders) - set(CONTENDERS)
    if unknown:
        raise ValueError(f"unknown contenders {sorted(unknown)}: choose among {', '.join(CONTENDERS)}")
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
            trainer = pomp.model_pipeline.trainer
            trainer.steps_per_fit = flat_steps  # model_fit_steps: the same refit on the same buffer, flat
            flat_s, flat_epochs, _ = timed_refit(pomp)
            trainer.steps_per_fit = None
            refits["flat"] = (flat_s, flat_epochs)
        agents = {name: make_contender(pomp, name) for name in contenders}
        for name, pairs in measure(agents, sac, window, repeats).items():
            for rule, (seconds, n_epochs) in refits.items():
                if rule == "flat" and name in ("eager", "compiled_update_no_planner"):
                    continue
                amortised = (seconds * 1000 + rollouts_ms) / pomp.model_train_freq
                row = dict(
                    buffer=size, contender=name if rule == "mbpo" else f"{name}_flat{flat_steps}",
                    step_ms=round(statistics.median(p for p, _ in pairs), 2),
                    sac_step_ms=round(statistics.median(s for _, s in pairs), 2),
                    ratio_all_in=round(statistics.median((p + amortised) / s for p, s in pairs), 2),
                    refit_s=round(seconds, 2), refit_epochs=n_epochs, rollouts_ms=round(rollouts_ms, 1),
                )  # fmt: skip
                rows.append(row)
                print(row, flush=True)
                if out is not None:
                    merge_rows(out, [row])  # after every row: a stopped run keeps what it measured
    return rows


def make_contender(pomp: POMP, name: str) -> POMP:
    """``pomp`` itself (``eager``) or a reloaded copy of it with the contender's compilation."""
    if name == "eager":
        return pomp
    agent = compiled_copy(pomp, ENV_ID, True if name == "compiled" else "update")
    if name == "compiled_update_no_planner":  # what the same agent costs without D3P in the loop (MAAC's step)
        agent.set_planner(None)
    if name == "compiled_all":  # and D3P's iteration compiled in the collection loop (the same plans)
        agent.set_planner(agent.planner, **{**agent.planner_kwargs, "compile": True})
        start = time.perf_counter()
        agent.learn(5, reset_num_timesteps=False)
        print(f"compiled D3P: first decisions (compilation) took {time.perf_counter() - start:.1f} s", flush=True)
    return agent


def merge_rows(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` into the CSV at ``path``, replacing the rows there of the same buffer and contender."""
    keys = {(int(r["buffer"]), r["contender"]) for r in rows}
    kept = []
    if path.exists():
        with path.open() as f:
            kept = [r for r in csv.DictReader(f) if (int(r["buffer"]), r["contender"]) not in keys]
    merged = sorted(kept + rows, key=lambda r: (int(r["buffer"]), _contender_key(r["contender"])))
    write_rows(path, merged, COLUMNS)


def plot(rows: list[dict], path: Path, model_train_freq: int = 250) -> None:
    """Left: the all-in ratio to SAC per contender. Right: the refit and the rollouts, amortised per env step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, parts) = plt.subplots(1, 2, figsize=(11, 4))
    for name in sorted({r["contender"] for r in rows}, key=_contender_key):
        mine = sorted((r for r in rows if r["contender"] == name), key=lambda r: r["buffer"])
        ax.plot([r["buffer"] for r in mine], [r["ratio_all_in"] for r in mine], marker="o", label=name)
    ax.set_xlabel("real transitions in the buffer")
    ax.set_ylabel("all-in POMP step / SB3 SAC step")
    ax.set_title(f"{ENV_ID}: POMP's all-in cost vs buffer size")
    ax.legend(fontsize=8)
    for label, flat in (("refit, MBPO's rule", False), ("refit, flat", True)):
        mine = {r["buffer"]: r for r in rows if ("_flat" in r["contender"]) == flat}
        sizes = sorted(mine)
        if sizes:
            parts.plot(sizes, [1000 * mine[b]["refit_s"] / model_train_freq for b in sizes], marker="o", label=label)
    by_size = {r["buffer"]: r for r in rows}
    sizes = sorted(by_size)
    parts.plot(sizes, [by_size[b]["rollouts_ms"] / model_train_freq for b in sizes], marker="o", label="model rollouts")
    parts.set_xlabel("real transitions in the buffer")
    parts.set_ylabel(f"ms per env step (one every {model_train_freq} steps)")
    parts.set_title("amortised model work")
    parts.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="20000,50000,100000")
    parser.add_argument("--buffer", type=Path, default=DEFAULT_BUFFER)
    parser.add_argument("--window", type=int, default=30, help="env steps of learn() timed per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="a small model and planner: a smoke run")
    parser.add_argument(
        "--contenders", default=",".join(CONTENDERS), help=f"comma-separated, of {', '.join(CONTENDERS)}"
    )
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
    contenders = tuple(c for c in args.contenders.split(",") if c)
    run(sizes, args.buffer, args.window, args.repeats, args.quick, contenders, args.flat_steps, out)
    with out.open() as f:
        rows = [{k: (v if k == "contender" else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
    plot(rows, out.with_suffix(".png"))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
