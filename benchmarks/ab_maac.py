"""
Side by side in one process: the MAAC actor update with today's loss (through ``sb3_pomp.rollout``) and with the
loop it replaced in issue 14 (commit 8b6dc19's ``maac_actor_loss``, kept here verbatim for the comparison).

    python -m benchmarks.ab_maac --calls 300

Both losses get the same inputs, alternate call by call, and run with one torch thread; the result is the median
time of a whole actor update (loss, backward restricted to the actor, clipping, Adam step) of each, and their
ratio. Writes ``benchmarks/results/ab_maac_Hopper-v5.csv`` and a machine file.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time

import torch as th

from benchmarks.common import RESULTS, write_machine_info
from sb3_pomp import POMP
from sb3_pomp.normalization import normalize_obs, normalize_reward
from sb3_pomp.pomp.losses import maac_actor_loss, min_q


def maac_actor_loss_8b6dc19(
    obs, actor, critic, dynamics, termination_fn, horizon, gamma, ent_coef, sample_model=True, normalization=None
):
    """The MAAC loss of commit 8b6dc19 (before the one rollout routine), for the comparison only."""
    ret = th.zeros(obs.shape[0], device=obs.device)
    alive = th.ones(obs.shape[0], device=obs.device)
    discount = 1.0
    x = obs
    first_log_prob = None
    for t in range(horizon):
        policy_x = normalize_obs(normalization, x)
        actions, log_prob = actor.action_log_prob(policy_x)
        if first_log_prob is None:
            first_log_prob = log_prob
        if t < horizon - 1:
            next_x, reward = dynamics.step_random_elite(x, actions, sample=sample_model)
            reward = normalize_reward(normalization, reward)
            ret = ret + discount * alive * (reward - ent_coef * log_prob)
            if termination_fn is not None:
                alive = alive * (~termination_fn(x.detach(), actions.detach(), next_x.detach())).float()
            x = next_x
            discount *= gamma
        else:
            ret = ret + discount * alive * (min_q(critic, policy_x, actions) - ent_coef * log_prob)
    assert first_log_prob is not None
    return -ret.mean(), first_log_prob


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--horizon", type=int, default=3)
    args = parser.parse_args()
    th.set_num_threads(1)
    write_machine_info("ab_maac")
    model = POMP(
        "MlpPolicy", "Hopper-v5", horizon=args.horizon, learning_starts=2000, planner=None, seed=0,
        model_max_epochs=2, rollout_batch_size=20_000,
    )  # fmt: skip
    model.learn(2001)  # a fitted (briefly) paper-sized ensemble and a real buffer
    starts = model._real_view().sample(model.batch_size).observations
    losses = {"8b6dc19": maac_actor_loss_8b6dc19, "today": maac_actor_loss}
    times: dict[str, list[float]] = {name: [] for name in losses}
    with model.dynamics.frozen_elites():
        for i in range(args.calls + 10):
            for name, loss_fn in losses.items():
                start = time.perf_counter()
                loss, _ = loss_fn(
                    starts, model.actor, model.critic, model.dynamics, model.termination_fn,
                    model.horizon, model.gamma, model._ent_coef(),
                )  # fmt: skip
                model._actor_step(loss)
                if i >= 10:  # warm-up calls
                    times[name].append((time.perf_counter() - start) * 1e3)
    med = {name: statistics.median(t) for name, t in times.items()}
    ratio = statistics.median(b / a for a, b in zip(times["8b6dc19"], times["today"]))
    RESULTS.mkdir(parents=True, exist_ok=True)
    with (RESULTS / "ab_maac_Hopper-v5.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["loss", "median_ms", "calls"])
        for name, value in med.items():
            writer.writerow([name, round(value, 3), len(times[name])])
        writer.writerow(["ratio today / 8b6dc19 (median of per-call ratios)", round(ratio, 4), args.calls])
    print(f"actor update, median ms: 8b6dc19 {med['8b6dc19']:.2f}, today {med['today']:.2f}, ratio {ratio:.3f}")


if __name__ == "__main__":
    main()
