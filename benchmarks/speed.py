"""Training speed: POMP (paper settings, planner off) vs SB3 SAC per environment step, side by side.

    python benchmarks/speed.py                      # Hopper-v5, 5 repeats
    python -m benchmarks.speed --repeats 3 --threads 2
    python -m benchmarks.speed --device cuda --real-transitions 5000 --repeats 3   # on a GPU (gpu_check.sh)
    python -m benchmarks.speed --updates-only --repeats 15 --real-transitions 5000 --model-max-epochs 5

Measures, in the same process and interleaved (so machine noise hits both alike):
* SAC: wall time of one env step of ``learn`` (collection + one gradient step), median over windows;
* POMP: the same end-to-end, plus a breakdown: critic updates, actor (MAAC) updates, model training
  (amortised over ``model_train_freq``), model rollouts (amortised) and action selection;
* the ensemble refit time on 20k real transitions (from scratch and warm-started);
* POMP with ``compile_updates=True`` (torch.compile'd losses) and with ``compile_updates="update"`` (one compiled
  graph per whole update), started from the same saved agent and replay buffer as the eager POMP and timed in
  the same interleaved windows (``--no-compiled`` skips both).
Both agents run on ``--device`` (``auto``: CUDA if available); on CUDA every timed call ends with a device
synchronisation (``benchmarks.common.median_ms``). ``--rollout-batch-size`` shrinks the model rollouts of each
refit (100k, the paper's) and ``--model-max-epochs`` caps the refits' epochs, for quick runs.
Writes ``benchmarks/results/speed_<env>.csv`` and ``.png`` and prints a table with the POMP/SAC ratio.

``--updates-only`` measures the policy updates alone (what ``compile_updates`` changes): the three POMPs run
``train()``'s ``N_p`` critic and actor updates on the same batches, in windows whose order rotates, and the
result is the time per update (median over a window's calls) and each compiled mode's ratio to eager in the same
window. Writes ``benchmarks/results/speed_updates_<env>.csv``.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from benchmarks.common import RESULTS, median_ms, synchronize, write_machine_info, write_rows
from sb3_pomp import POMP
from sb3_pomp.pomp.arguments import rollout_settings
from sb3_pomp.pomp.update import OptimizerStepper, clip_gradients_, gradients


class StepTimer(BaseCallback):
    """Wall time between consecutive env steps (collection + training) after warm-up."""

    def __init__(self) -> None:
        super().__init__()
        self.times: list[float] = []
        self._last = None

    def _on_step(self) -> bool:
        synchronize()  # the step's queued CUDA work belongs to this step
        now = time.perf_counter()
        if self._last is not None:
            self.times.append(now - self._last)
        self._last = now
        return True


def pomp_breakdown(model: POMP, n: int, with_model_work: bool = True) -> dict[str, float]:
    """Per-env-step cost of each part of POMP training (ms), through the model's own (eager or compiled) losses."""
    n_p = model.n_policy_updates
    batch = model.model_pipeline.critic_batches(model._real_view(), rollout_settings(model), 1)[0]
    starts = model._real_view().sample(model.batch_size).observations

    actor_step = OptimizerStepper(model.actor.optimizer)

    def critic_update() -> None:
        loss = model.learner.objectives.critic_loss(
            batch, model.actor, model.critic, model.critic_target, model.learner.temperature.value(), model.gamma
        )
        model.critic.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        model.critic.optimizer.step()

    def actor_update() -> None:
        with model.dynamics.frozen_elites():
            loss, _ = model.learner.objectives.actor_loss(
                starts,
                model.actor,
                model.critic,
                model.dynamics,
                model.termination_fn,
                model.horizon,
                model.gamma,
                model.learner.temperature.value(),
            )
            grads = gradients(loss, actor_step.params)
            clip_gradients_(grads, model.actor_grad_clip_value, model.actor_max_grad_norm)
            actor_step(grads)

    obs = model._last_obs
    out = {
        "critic updates": n_p * median_ms(critic_update, n),
        "actor updates": n_p * median_ms(actor_update, n),
        "action selection": median_ms(lambda: model.predict(obs, deterministic=False), n),
    }
    if not with_model_work:
        return out
    start = time.perf_counter()
    model.generate_model_rollouts()
    out["model rollouts (amortised)"] = 1000 * (time.perf_counter() - start) / model.model_train_freq
    start = time.perf_counter()
    info = model.train_dynamics()
    out["model training (amortised)"] = 1000 * (time.perf_counter() - start) / model.model_train_freq
    out["_refit_s"] = info.seconds
    out["_refit_epochs"] = info.epochs
    out["train(1) total"] = median_ms(lambda: model.train(1, model.batch_size), max(3, n // 5))
    return out


#: The compiled copies of the eager POMP, by name: their ``compile_updates``.
COMPILED_MODES: dict[str, bool | str] = {"compiled": True, "whole_update": "update"}


def compiled_copy(pomp: POMP, env_id: str, compile_updates: bool | str = True) -> POMP:
    """The same agent and replay buffer (saved and reloaded, on its device) training with ``compile_updates``."""
    with tempfile.TemporaryDirectory() as folder:
        pomp.save(f"{folder}/agent.zip")
        pomp.save_replay_buffer(f"{folder}/buffer.pkl")
        compiled = POMP.load(
            f"{folder}/agent.zip", env=gym.make(env_id), device=pomp.device, compile_updates=compile_updates
        )
        compiled.load_replay_buffer(f"{folder}/buffer.pkl")
    start = time.perf_counter()
    compiled.learn(5, reset_num_timesteps=False)
    compiled.first_updates_s = time.perf_counter() - start  # type: ignore[attr-defined]
    print(f"compile_updates={compile_updates!r}: first updates (compilation) took {compiled.first_updates_s:.1f} s")
    return compiled


def update_times(contenders: dict[str, POMP], calls: int, window: int) -> dict[str, float]:
    """
    One window: ms per policy update of each agent, ``calls`` train()-sized calls of ``N_p`` updates each on the
    same batches (median over the calls), the agents in the order given.

    :param contenders: The agents (the first one samples the batches).
    :param calls: Timed calls per agent (after one untimed call).
    :param window: The window's index (in the returned row).
    """
    first = next(iter(contenders.values()))
    n_updates = int(first.n_policy_updates or 1)
    batches = first.model_pipeline.critic_batches(first._real_view(), rollout_settings(first), n_updates)
    starts = first._real_view().sample(first.batch_size * n_updates).observations.split(first.batch_size)
    row: dict[str, float] = {"window": window, "load_1min": os.getloadavg()[0]}
    for name, model in contenders.items():
        model.policy.set_training_mode(True)  # as in train()
        with model.dynamics.frozen_elites():
            row[f"{name}_update_ms"] = median_ms(lambda m=model: m._policy_updates(batches, starts), calls) / n_updates
    return row


def updates_only(pomp: POMP, args: argparse.Namespace) -> None:
    """``--updates-only``: eager vs compiled losses vs compiled whole update, per update, interleaved windows."""
    contenders = {"eager": pomp, **{name: compiled_copy(pomp, args.env, mode) for name, mode in COMPILED_MODES.items()}}
    names = list(contenders)
    rows = []
    for window in range(args.repeats):
        order = names[window % len(names) :] + names[: window % len(names)]  # rotate: drift hits all alike
        row = update_times({name: contenders[name] for name in order}, args.calls, window)
        for name in names[1:]:
            row[f"{name}_over_eager"] = row[f"{name}_update_ms"] / row["eager_update_ms"]
        row["whole_update_over_compiled"] = row["whole_update_update_ms"] / row["compiled_update_ms"]
        rows.append(row)
        print(", ".join(f"{k} {v:.3f}" for k, v in row.items()), flush=True)
    for name in names[1:]:
        rows[0][f"{name}_first_updates_s"] = contenders[name].first_updates_s  # type: ignore[attr-defined]
    keys = list(dict.fromkeys(k for row in rows for k in row))
    RESULTS.mkdir(parents=True, exist_ok=True)
    with (RESULTS / f"speed_updates_{args.env}{args.tag}.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    print(f"\n{args.env}, {args.repeats} windows x {args.calls} calls of {pomp.n_policy_updates} updates, medians:")
    for key in keys[2:]:
        values = [row[key] for row in rows if key in row]
        print(f"  {key:34s} {statistics.median(values):8.3f} (range {min(values):.3f}-{max(values):.3f})")


def end_to_end(model, steps: int) -> float:
    timer = StepTimer()
    model.learn(steps, callback=timer, reset_num_timesteps=False)
    return 1000 * statistics.median(timer.times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--real-transitions", type=int, default=20_000)
    parser.add_argument("--window", type=int, default=100, help="env steps of learn() timed per repeat")
    parser.add_argument("--tag", default="", help="suffix of the result file names (e.g. _1thread)")
    parser.add_argument("--no-compiled", action="store_true", help="skip the POMPs with compile_updates")
    parser.add_argument("--updates-only", action="store_true", help="time the policy updates of the 3 POMPs only")
    parser.add_argument("--calls", type=int, default=5, help="--updates-only: timed train()-sized calls per window")
    parser.add_argument("--device", default="auto", help="device of both agents (auto: CUDA if available)")
    parser.add_argument("--rollout-batch-size", type=int, default=100_000, help="POMP's model rollouts per refit")
    parser.add_argument("--model-max-epochs", type=int, default=None, help="cap on epochs per refit (quick runs)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    write_machine_info(f"speed{'_updates' if args.updates_only else ''}{args.tag}")

    n_real = args.real_transitions
    # Paper settings for Hopper: N_p=10, H=3, ensemble 7 / 5 elites, 4x200 model, batch 256, model every 250
    # steps, 100k rollouts of length 1 (the schedule starts at 1), planner off.
    pomp = POMP(
        "MlpPolicy", args.env, horizon=3, n_policy_updates=10, learning_starts=n_real, planner=None, seed=0,
        rollout_batch_size=args.rollout_batch_size, model_max_epochs=args.model_max_epochs, device=args.device,
    )  # fmt: skip
    print(f"device: {pomp.device}", flush=True)
    start = time.perf_counter()
    pomp.learn(n_real + 1)  # random warm-up, then the first fit from scratch on n_real transitions
    first_fit = time.perf_counter() - start
    fit_info = pomp.model_pipeline.last_fit_info
    print(
        f"first ensemble fit on {n_real} transitions (incl. {n_real} random env steps): {first_fit:.1f} s, "
        f"{fit_info.epochs} epochs, fit alone {fit_info.seconds:.1f} s"
    )
    if args.updates_only:
        updates_only(pomp, args)
        return
    sac = SAC("MlpPolicy", args.env, learning_starts=n_real, seed=0, device=args.device)
    sac.learn(n_real + 1)

    compiled = None if args.no_compiled else compiled_copy(pomp, args.env)
    whole = None if args.no_compiled else compiled_copy(pomp, args.env, "update")

    rows = []
    for r in range(args.repeats):
        sac_step = end_to_end(sac, args.window)
        pomp_step = end_to_end(pomp, args.window)
        compiled_row = {}
        if compiled is not None and whole is not None:
            compiled_step = end_to_end(compiled, args.window)
            compiled_parts = pomp_breakdown(compiled, 20, with_model_work=False)
            whole_step = end_to_end(whole, args.window)
            compiled_row = {
                "compiled_pomp_step_ms": compiled_step,
                "compiled_ratio": compiled_step / sac_step,
                "compiled critic updates": compiled_parts["critic updates"],
                "compiled actor updates": compiled_parts["actor updates"],
                "whole_update_pomp_step_ms": whole_step,
                "whole_update_ratio": whole_step / sac_step,
            }
        sac_train = median_ms(lambda: sac.train(1, sac.batch_size), 20)
        parts = pomp_breakdown(pomp, 20)
        row = {"repeat": r, "sac_step_ms": sac_step, "pomp_step_ms": pomp_step, "sac_train_ms": sac_train, **parts}
        row["ratio"] = pomp_step / sac_step
        # The median step above never contains a refit (1 step in 250 does): the all-in cost adds it back.
        amortised = parts["model training (amortised)"] + parts["model rollouts (amortised)"]
        row["pomp_all_in_ms"] = pomp_step + amortised
        row["ratio_all_in"] = row["pomp_all_in_ms"] / sac_step
        if compiled_row:
            compiled_row["compiled_ratio_all_in"] = (compiled_row["compiled_pomp_step_ms"] + amortised) / sac_step
            compiled_row["whole_update_ratio_all_in"] = (whole_step + amortised) / sac_step
        row.update(compiled_row)
        rows.append(row)
        write_rows(RESULTS / f"speed_{args.env}{args.tag}.csv", rows)  # after every repeat: a cut-off run keeps them
        print(
            f"repeat {r}: SAC {sac_step:.1f} ms/step, POMP {pomp_step:.1f} ms/step, ratio {row['ratio']:.1f}x, "
            f"refit {parts['_refit_s']:.1f} s ({parts['_refit_epochs']} epochs)"
            + (
                f", compiled POMP {row['compiled_pomp_step_ms']:.1f} ms/step ({row['compiled_ratio']:.1f}x)"
                if compiled
                else ""
            ),
            flush=True,
        )

    keys = list(rows[0])
    med = {k: statistics.median(r[k] for r in rows) for k in keys if k != "repeat"}
    breakdown = [
        "critic updates",
        "actor updates",
        "model training (amortised)",
        "model rollouts (amortised)",
        "action selection",
    ]
    print(f"\n{args.env} on {pomp.device}, {args.repeats} repeats, medians ({args.threads} torch threads):")
    print(f"{'SB3 SAC env step':34s} {med['sac_step_ms']:8.1f} ms")
    print(f"{'POMP env step (end to end)':34s} {med['pomp_step_ms']:8.1f} ms")
    print(f"{'ratio POMP / SAC':34s} {statistics.median(r['ratio'] for r in rows):8.1f} x")
    print(f"{'POMP all-in (+ amortised refit)':34s} {med['pomp_all_in_ms']:8.1f} ms")
    print(f"{'ratio all-in POMP / SAC':34s} {statistics.median(r['ratio_all_in'] for r in rows):8.1f} x")
    for k in breakdown:
        print(f"  {k:32s} {med[k]:8.1f} ms")
    if compiled is not None:
        print(f"{'POMP compile_updates=True step':34s} {med['compiled_pomp_step_ms']:8.1f} ms")
        print(f"{'ratio compiled POMP / SAC':34s} {statistics.median(r['compiled_ratio'] for r in rows):8.1f} x")
        all_in_ratio = statistics.median(r["compiled_ratio_all_in"] for r in rows)
        print(f"{'ratio all-in compiled POMP / SAC':34s} {all_in_ratio:8.1f} x")
        print(f"  {'compiled critic updates':32s} {med['compiled critic updates']:8.1f} ms")
        print(f"  {'compiled actor updates':32s} {med['compiled actor updates']:8.1f} ms")
        print(f"{'POMP compile_updates=update step':34s} {med['whole_update_pomp_step_ms']:8.1f} ms")
        print(
            f"{'ratio whole-update POMP / SAC':34s} {statistics.median(r['whole_update_ratio'] for r in rows):8.1f} x"
        )
    print(f"{'ensemble refit on real buffer':34s} {med['_refit_s']:8.1f} s")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.4))
    left = 0.0
    for k in breakdown:
        ax.barh(["POMP"], [med[k]], left=left, label=k)
        left += med[k]
    if compiled is not None:
        left = 0.0
        for k in ("critic updates", "actor updates"):
            ax.barh(["POMP compiled"], [med[f"compiled {k}"]], left=left, color=f"C{breakdown.index(k)}")
            left += med[f"compiled {k}"]
        rest = med["compiled_pomp_step_ms"] - left
        ax.barh(["POMP compiled"], [max(rest, 0.0)], left=left, color="lightgray", label="rest of the env step")
    ax.barh(["SAC"], [med["sac_step_ms"]], color="gray", label="SAC env step")
    ax.set_xlabel("ms per environment step (median)")
    ratio = statistics.median(r["ratio"] for r in rows)
    title = f"{args.env}: POMP/SAC = {ratio:.1f}x"
    if compiled is not None:
        title += f", compiled {statistics.median(r['compiled_ratio'] for r in rows):.1f}x"
    ax.set_title(f"{title} ({args.threads} torch threads, medians of {args.repeats} repeats)", fontsize=10)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(RESULTS / f"speed_{args.env}{args.tag}.png", dpi=120)
    np.set_printoptions(precision=2)


if __name__ == "__main__":
    main()
