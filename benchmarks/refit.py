"""
The ensemble refit rule (issue 13): MBPO's epochs over the whole buffer (the default) against a fixed budget of
gradient steps per refit (``POMP(model_fit_steps=...)``), on the same real Hopper-v5 transitions.

    python -m benchmarks.refit                     # 20k/50k/100k, 6 refits each: MBPO's rule, flat 250 and 500
    python -m benchmarks.refit --chain 250         # a whole run's refits under the flat rule (another process)
    python -m benchmarks.refit --report            # summary and PNG of the rows so far
    python -m benchmarks.refit --sizes 6000,7000 --refits 2 --steps 50 --quick --tag _smoke   # a smoke run

Protocol, for each buffer size ``C`` (increasing; the transitions are the SAC study run's, from a saved SB3 replay
buffer, ``--buffer``, never regenerated):

1. a start model: the previous size's start model refit with MBPO's rule on the first ``C - refits * 250``
   transitions (the first size: fitted from scratch), as a run's model would be there;
2. every arm (``mbpo``, ``flat_<S>``) starts from a copy of that model and its Adam state, and refits ``refits``
   times, 250 more transitions each time (a run's refits every ``model_train_freq=250`` steps);
3. each refit of every arm uses the same seed, hence the same holdout split (the same 5000 transitions) and the
   same normalisers: ``holdout_mse`` (the elites' mean MSE on the standardised targets, what the trainer selects
   elites by) is compared on the same data. ``future_mse``: the elites' mean prediction on the next 5000
   transitions of the run (never trained on by any arm), per dimension scaled by those targets' std.

4. ``run_flat_<S>`` (``--chain S``, its own process): the model of a whole run under the flat rule, MBPO's rule
   on the first 5000 transitions and a flat refit every 250 from there, scored at the same refits and seeds.

Each finished refit is appended to ``benchmarks/results/refit_Hopper-v5.csv`` at once and the start models are
kept in the checkpoints folder, so a stopped run resumes (complete arms are skipped). ``_summary.csv`` (per size
and arm: medians over the refits and the ratios to ``mbpo``), a PNG and a machine file. Timings are wall seconds
on the threads given; compare them only within one run.
"""

from __future__ import annotations

import argparse
import copy
import csv
import pickle
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from benchmarks.arms import pomp_hyperparams
from benchmarks.common import RESULTS, write_machine_info, write_rows
from benchmarks.common import append_row as append_csv_row
from sb3_pomp import POMP
from sb3_pomp.buffers import RealBufferView, TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleTrainer

ENV_ID = "Hopper-v5"
DEFAULT_BUFFER = RESULTS / "checkpoints" / f"{ENV_ID}_sac_long_0_resume_158000.pkl"
REFIT_EVERY = 250
N_FUTURE = 5000
COLUMNS = [
    "size", "arm", "refit", "n_transitions", "seconds", "gradient_steps", "epochs", "holdout_mse", "future_mse",
]  # fmt: skip
QUICK = dict(model_hidden_sizes=(64, 64), n_ensemble=3, n_elites=2)


def load_data(path: Path) -> TransitionBatch:
    """Every valid transition of a saved SB3 replay buffer, in the order they were collected."""
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: pass --buffer with a saved SB3 ReplayBuffer of {ENV_ID} transitions."
        )
    with path.open("rb") as f:
        buffer = pickle.load(f)
    return RealBufferView(buffer, th.device("cpu")).all()


def first(data: TransitionBatch, n: int) -> tuple[th.Tensor, ...]:
    return data.observations[:n], data.actions[:n], data.rewards[:n], data.next_observations[:n]


def arm_trainer(start: EnsembleTrainer, steps: int | None) -> EnsembleTrainer:
    """A copy of ``start``'s model and Adam state under the refit rule ``steps`` (``None``: MBPO's)."""
    ensemble: ProbabilisticEnsemble = copy.deepcopy(start.ensemble)
    trainer = EnsembleTrainer(ensemble, **{**start.config(), "steps_per_fit": steps})
    trainer.optimizer.load_state_dict(copy.deepcopy(start.optimizer.state_dict()))
    return trainer


@th.no_grad()
def future_mse(ensemble: ProbabilisticEnsemble, data: TransitionBatch, start: int) -> float:
    """The elites' mean prediction error on the ``N_FUTURE`` transitions after ``start``, per dim scaled by std."""
    obs, act, rew, next_obs = (t[start : start + N_FUTURE] for t in first(data, len(data.observations)))
    next_pred, rew_pred = ensemble.step_elite_mean(obs, act)
    target = th.cat([rew[:, None], next_obs - obs], dim=1)
    predicted = th.cat([rew_pred[:, None], next_pred - obs], dim=1)
    return float((((predicted - target) / target.std(dim=0).clamp_min(1e-6)) ** 2).mean())


def checkpoint(name: str) -> Path:
    """A saved model and Adam state of this benchmark (the name ends with the results file's stem)."""
    return RESULTS / "checkpoints" / f"refit_{name}.pt"


def save_trainer(trainer: EnsembleTrainer, path: Path, **extra: Any) -> None:
    """The model and Adam state (and ``extra`` entries), written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    th.save({"model": trainer.ensemble.state_dict(), "optimizer": trainer.optimizer.state_dict(), **extra}, tmp)
    tmp.replace(path)


def load_trainer(trainer: EnsembleTrainer, path: Path) -> dict[str, Any] | None:
    """Restore a saved model and Adam state into ``trainer``; the saved entries (with the extras), or ``None``."""
    if not path.exists():
        return None
    state = th.load(path, weights_only=False)
    trainer.ensemble.load_state_dict(state["model"])
    trainer.optimizer.load_state_dict(state["optimizer"])
    return state


def append_row(path: Path, row: dict[str, Any]) -> None:
    """One finished refit, appended at once (a stopped run keeps it; a restart skips what is there)."""
    append_csv_row(path, row, COLUMNS)
    print(row, flush=True)


def done_rows(path: Path) -> set[tuple[int, str, int]]:
    if not path.exists():
        return set()
    return {(int(r["size"]), r["arm"], int(r["refit"])) for r in csv.DictReader(path.open())}


def refit_row(size: int, arm: str, k: int, n: int, seconds: float, info: Any, ensemble: Any, data: Any) -> dict:
    return dict(
        size=size, arm=arm, refit=k, n_transitions=n, seconds=round(seconds, 2), gradient_steps=info.gradient_steps,
        epochs=info.epochs, holdout_mse=round(info.holdout_mse, 5), future_mse=round(future_mse(ensemble, data, n), 5),
    )  # fmt: skip


def run_windows(
    data: TransitionBatch, settings: dict[str, Any], sizes: list[int], refits: int, steps: list[int], out: Path
) -> None:
    """Every window arm at every size (see the module docstring); arms already complete in ``out`` are skipped,
    and the start models are kept in the checkpoints folder, so a stopped run goes on where it was."""
    agent = POMP("MlpPolicy", ENV_ID, seed=0, **settings)  # the ensemble and trainer a study run builds
    start = agent.model_pipeline.trainer
    arms: dict[str, int | None] = {"mbpo": None, **{f"flat_{s}": s for s in steps}}
    done = done_rows(out)
    for size in sizes:
        n0 = size - refits * REFIT_EVERY
        if load_trainer(start, checkpoint(f"start_{n0}{out.stem}")) is not None:
            print(f"start model at {n0}: loaded")
        else:
            info = start.fit(*first(data, n0), generator=th.Generator().manual_seed(n0))
            save_trainer(start, checkpoint(f"start_{n0}{out.stem}"))
            print(
                f"start model at {n0}: {info.epochs} epochs, {info.seconds:.1f} s, holdout mse {info.holdout_mse:.4f}"
            )
        for arm, arm_steps in arms.items():
            if all((size, arm, k) in done for k in range(1, refits + 1)):
                continue
            trainer = arm_trainer(start, arm_steps)
            for k in range(1, refits + 1):
                n = n0 + k * REFIT_EVERY
                t0 = time.perf_counter()
                info = trainer.fit(*first(data, n), generator=th.Generator().manual_seed(n))
                row = refit_row(size, arm, k, n, time.perf_counter() - t0, info, trainer.ensemble, data)
                if (size, arm, k) not in done:
                    append_row(out, row)


def run_chain(
    data: TransitionBatch,
    settings: dict[str, Any],
    sizes: list[int],
    refits: int,
    steps: int,
    out: Path,
    checkpoint_every: int = 20,
) -> None:
    """
    The arm ``run_flat_<steps>``: a run's model under the flat rule from its first fit on (MBPO's rule on the
    first 5000 transitions, then a flat refit every 250), recorded at the same refits (same transitions, same
    seeds, so the same holdout splits) as the window arms. Checkpointed at every recorded refit and every
    ``checkpoint_every`` refits between them (a stopped chain loses at most that many refits); rows already in
    ``out`` are not written again.
    """
    fresh = POMP("MlpPolicy", ENV_ID, seed=0, **settings)  # a new model, as at the start of a run
    trainer = EnsembleTrainer(fresh.dynamics, **{**fresh.model_pipeline.trainer.config(), "steps_per_fit": steps})
    arm = f"run_flat_{steps}"
    recorded = {s - refits * REFIT_EVERY + k * REFIT_EVERY: (s, k) for s in sizes for k in range(1, refits + 1)}
    done = done_rows(out)
    latest = checkpoint(f"{arm}_latest{out.stem}")
    first_n = 5000
    saved = load_trainer(trainer, latest)
    if saved is not None:
        first_n = int(saved["n"]) + REFIT_EVERY
        print(f"{arm}: resumed after {first_n - REFIT_EVERY} transitions")
    for i, n in enumerate(range(first_n, sizes[-1] + 1, REFIT_EVERY), start=1):
        t0 = time.perf_counter()
        info = trainer.fit(*first(data, n), generator=th.Generator().manual_seed(n))
        if n in recorded:
            size, k = recorded[n]
            row = refit_row(size, arm, k, n, time.perf_counter() - t0, info, trainer.ensemble, data)
            if (size, arm, k) in done:
                print(f"already recorded, not written again: {row}", flush=True)
            else:
                append_row(out, row)
        if n in recorded or i % checkpoint_every == 0:
            save_trainer(trainer, latest, n=n)


def read_rows(path: Path) -> list[dict[str, Any]]:
    rows = []
    for r in csv.DictReader(path.open()):
        rows.append({k: (v if k == "arm" else float(v)) for k, v in r.items()})
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per size and arm: medians over the refits, and the ratios to the ``mbpo`` arm's medians."""
    out = []
    for size in sorted({r["size"] for r in rows}):
        medians = {}
        for arm in dict.fromkeys(r["arm"] for r in rows if r["size"] == size):
            mine = [r for r in rows if r["size"] == size and r["arm"] == arm]
            medians[arm] = {k: statistics.median(r[k] for r in mine) for k in ("seconds", "holdout_mse", "future_mse")}
            medians[arm]["gradient_steps"] = statistics.median(r["gradient_steps"] for r in mine)
        base = medians.get("mbpo")
        if base is None:
            continue
        for arm, m in medians.items():
            out.append(
                dict(
                    size=size,
                    arm=arm,
                    seconds=round(m["seconds"], 2),
                    gradient_steps=m["gradient_steps"],
                    holdout_mse=round(m["holdout_mse"], 5),
                    future_mse=round(m["future_mse"], 5),
                    holdout_mse_vs_mbpo=round(m["holdout_mse"] / base["holdout_mse"], 3),
                    future_mse_vs_mbpo=round(m["future_mse"] / base["future_mse"], 3),
                    seconds_vs_mbpo=round(m["seconds"] / base["seconds"], 3),
                )  # fmt: skip
            )
    return out


def plot(summary: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for arm in dict.fromkeys(r["arm"] for r in summary):
        mine = [r for r in summary if r["arm"] == arm]
        sizes = [r["size"] for r in mine]
        axes[0].plot(sizes, [r["seconds"] for r in mine], marker="o", label=arm)
        axes[1].plot(sizes, [r["holdout_mse_vs_mbpo"] for r in mine], marker="o", label=arm)
    axes[0].set_ylabel("seconds per refit (median)")
    axes[1].set_ylabel("holdout MSE / MBPO rule's (median)")
    for ax in axes:
        ax.set_xlabel("real transitions in the buffer")
        ax.legend()
    fig.suptitle(f"{ENV_ID}: ensemble refit rule")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="20000,50000,100000")
    parser.add_argument("--refits", type=int, default=6, help="refits per arm and size, 250 transitions apart")
    parser.add_argument("--steps", default="250,500", help="steps_per_fit of the flat window arms ('' for none)")
    parser.add_argument("--chain", type=int, default=0, help="run only the arm run_flat_<chain>: a whole run's refits")
    parser.add_argument("--report", action="store_true", help="only the summary, PNG of the rows there are")
    parser.add_argument("--buffer", type=Path, default=DEFAULT_BUFFER)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="a small ensemble: a smoke run")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    np.set_printoptions(precision=4)
    out = RESULTS / f"refit_{ENV_ID}{args.tag}.csv"
    if not args.report:
        write_machine_info(f"refit{args.tag}{'_chain' if args.chain else ''}")
        data = load_data(args.buffer)
        sizes = sorted(int(s) for s in args.sizes.split(","))
        if len(data.observations) < sizes[-1] + N_FUTURE:
            raise ValueError(f"{args.buffer} holds {len(data.observations)} transitions, need {sizes[-1] + N_FUTURE}.")
        yml = pomp_hyperparams(ENV_ID)
        settings = {k: yml[k] for k in ("n_ensemble", "n_elites") if k in yml}
        settings.update(QUICK if args.quick else {})
        if args.chain:
            run_chain(data, settings, sizes, args.refits, args.chain, out)
        else:
            steps = [int(s) for s in args.steps.split(",") if s]
            run_windows(data, settings, sizes, args.refits, steps, out)
    rows = read_rows(out)
    summary = summarise(rows)
    if not summary:
        print(f"no size of {out} has the mbpo arm's rows yet: nothing to summarise")
        return
    write_rows(out.with_name(f"{out.stem}_summary.csv"), summary)
    plot(summary, out.with_suffix(".png"))
    for row in summary:
        print(row)
    print(f"wrote {out.with_name(f'{out.stem}_summary.csv')}")


if __name__ == "__main__":
    main()
