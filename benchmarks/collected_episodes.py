"""
What a study's learners do while they learn: the episodes they collected, and whether their model sees their falls
coming (issue 31).

Evaluations say how good the deterministic policy is every 1000 steps; they do not say what the learner is doing
wrong. A run's real replay buffer holds every episode it collected with its stochastic policy. Per window of env
steps (by episode start), this script writes the episodes' number, lengths, returns and forward speed, and the share
that ended in a termination, for each run. A hopper that stands still, one that hops fast and falls after 200 steps
and one that hops for 1000 steps have the same kind of evaluation curve and very different rows here.

Then, on the run's snapshot, it plays deterministic episodes and asks whether the model foresees their falls: from
the state ``k`` steps before each real fall, the elites' mean prediction rolled open loop with the episode's own
actions, and whether the termination rule calls one of those ``k`` model transitions terminal. With ``--refit``
it asks the same of models refit from scratch on the snapshot's buffer by the given rules (MBPO's or ours): is
what the run's own model misses in the data, or in its history of warm-started refits?

    python -m benchmarks.collected_episodes --study hopper_ab4_30k --runs maac-mbpo-nll-k5_0 maac-mbpo-nll-k5_1

writes ``collected_episodes_<env><tag>.csv`` (per run and window), ``..._foresight.csv`` (per run, snapshot and
``k``), a PNG and a machine file under ``benchmarks/results/``. The runs' checkpoints must be on this machine (a
packed run: ``python -m benchmarks.study unpack`` first).
"""

from __future__ import annotations

import argparse
import json
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, default_checkpoints, env_file_name, machine_info, write_rows
from benchmarks.study import STUDIES, RunPaths, read_meta

WINDOW_COLUMNS = [
    "run",
    "window_start",
    "n_episodes",
    "length_median",
    "length_max",
    "return_median",
    "return_max",
    "speed_median",
    "speed_max",
    "terminated_share",
]
FORESIGHT_COLUMNS = [
    "run",
    "timestep",
    "model",
    "k",
    "falls",
    "foreseen",
    "non_falls",
    "false_alarms",
    "episode_length_mean",
    "episode_return_mean",
]


def forward_speed_index(env_id: str) -> int:
    """
    Where a MuJoCo locomotion env's observation holds the torso's forward velocity: the first velocity, right after
    ``qpos[1:]`` (the x position is left out of the observation), i.e. index ``nq - 1``.
    """
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        unwrapped = env.unwrapped
        if not getattr(unwrapped, "_exclude_current_positions_from_observation", False):
            raise ValueError(f"{env_id}'s observation does not start with qpos[1:]: no forward speed index")
        return int(unwrapped.model.nq) - 1
    finally:
        env.close()


def episode_windows(buffer: Any, speed_index: int, window: int = 5000, run: str = "") -> list[dict[str, Any]]:
    """
    The collected episodes of an SB3 replay buffer (one env), by window of their start step.

    An episode ends where ``dones`` is set (a termination or a time-limit truncation, ``timeouts``); a last
    unfinished episode is left out.

    :param buffer: An SB3 ``ReplayBuffer`` that has not wrapped.
    :param speed_index: Observation index of the forward velocity (:func:`forward_speed_index`).
    :param window: Env steps per window.
    :param run: The run's name, for the rows.
    :return: One row of :data:`WINDOW_COLUMNS` per window that holds an episode start.
    """
    if buffer.full:
        raise ValueError("episode_windows needs a replay buffer that has not wrapped (its episodes in order)")
    n = int(buffer.pos)
    dones = buffer.dones[:n, 0] > 0
    terminated = dones & (buffer.timeouts[:n, 0] == 0)
    ends = np.flatnonzero(dones)
    if not len(ends):
        return []
    starts = np.r_[0, ends[:-1] + 1]
    length = ends - starts + 1
    finished = ends[-1] + 1  # up to the last episode's end: reduceat's last segment then stops there
    returns = np.add.reduceat(buffer.rewards[:finished, 0], starts)
    speeds = np.add.reduceat(buffer.observations[:finished, 0, speed_index], starts) / length
    rows = []
    for lo in range(0, n, window):
        sel = (starts >= lo) & (starts < lo + window)
        if not sel.any():
            continue
        rows.append(
            {
                "run": run,
                "window_start": lo,
                "n_episodes": int(sel.sum()),
                "length_median": float(np.median(length[sel])),
                "length_max": int(length[sel].max()),
                "return_median": float(np.median(returns[sel])),
                "return_max": float(returns[sel].max()),
                "speed_median": float(np.median(speeds[sel])),
                "speed_max": float(speeds[sel].max()),
                "terminated_share": float(terminated[ends[sel]].mean()),
            }
        )
    return rows


def fall_foresight(
    model: Any,
    env_id: str,
    n_episodes: int,
    horizon: int,
    seed: int = 100,
    termination_fn: Callable[..., Any] | None = None,
    episodes: list[Any] | None = None,
) -> list[dict[str, Any]]:
    """
    Whether ``model``'s learned model sees the falls of its own deterministic episodes ``k = 1..horizon`` steps
    ahead: from the state ``k`` steps before each fall, the elites' mean rolled open loop with the episode's actions,
    and whether ``termination_fn`` (default: the agent's own) calls one of the ``k`` model transitions terminal
    (``foreseen`` of ``falls``). Its counterpart: from every state with no real termination in the ``k`` steps after
    it (``non_falls``), how often the same call is made (``false_alarms``), so that a model that calls every
    rollout a fall does not score as one that foresees them.

    :param episodes: The episodes to score (default: ``n_episodes`` fresh deterministic ones of ``model``).
    :return: One row of :data:`FORESIGHT_COLUMNS` per ``k`` (``model``, ``run`` and ``timestep`` left empty).
    """
    from sb3_pomp.diagnose import play_episodes

    terminate = termination_fn or model.termination_fn
    if episodes is None:
        episodes = play_episodes(model, env_id, n_episodes, seed=seed)
    summary = {
        "episode_length_mean": float(np.mean([len(e.actions) for e in episodes])),
        "episode_return_mean": float(np.mean([e.rewards.sum() for e in episodes])),
    }
    rows = []
    for k in range(1, horizon + 1):
        fall_starts = [(e, len(e.actions) - k) for e in episodes if e.terminated and len(e.actions) >= k]
        # States with k real steps after them and no termination among those steps.
        quiet = [
            (e, t)
            for e in episodes
            for t in range(len(e.actions) - k + 1)
            if not (e.terminated and t + k == len(e.actions))
        ]
        foreseen = _calls_within(model, terminate, fall_starts, k)
        alarms = _calls_within(model, terminate, quiet, k)
        rows.append(
            {
                "run": "",
                "timestep": "",
                "model": "",
                "k": k,
                "falls": len(fall_starts),
                "foreseen": int(foreseen.sum()),
                "non_falls": len(quiet),
                "false_alarms": int(alarms.sum()),
                **summary,
            }
        )
    return rows


def _calls_within(model: Any, terminate: Callable[..., Any], starts: list[tuple[Any, int]], k: int) -> Any:
    """For each ``(episode, t)``: does the rule call one of the model's ``k`` open-loop transitions from ``t`` (the
    elites' mean, the episode's actions ``t .. t + k - 1``) terminal? All starts rolled at once."""
    import torch as th

    if not starts:
        return np.zeros(0, dtype=bool)
    x = th.as_tensor(np.stack([e.observations[t] for e, t in starts]), dtype=th.float32)
    called = th.zeros(len(starts), dtype=th.bool)
    with th.no_grad(), model.dynamics.frozen_elites():
        for j in range(k):
            a = th.as_tensor(np.stack([e.actions[t + j] for e, t in starts]), dtype=th.float32)
            next_x, _ = model.dynamics.step_elite_mean(x, a)
            called |= terminate(x, a, next_x).reshape(-1).to(th.bool)
            x = next_x
    return called.numpy()


#: The refit rules ``--refit`` can compare, as ``model_kwargs`` changes over the defaults.
REFIT_RULES: dict[str, dict[str, Any]] = {
    "nll": {"holdout_metric": "nll", "bootstrap": False},  # sb3_pomp's default: NLL score, all data per member
    "mse-bootstrap": {"holdout_metric": "mse", "bootstrap": True},  # MBPO's (the mbpo arm's)
}


def refit_from_scratch(model: Any, rule: str, seed: int = 0) -> tuple[dict[str, Any], Any]:
    """
    A new ensemble of ``model``'s architecture fitted from its initial weights on ``model``'s real buffer by one of
    :data:`REFIT_RULES`: what that rule makes of the same data without the run's history of warm-started refits.

    :return: The new ensemble's state dict (to load into ``model.dynamics``) and the fit's info.
    """
    import torch as th

    settings = model.policy.model_settings.replace(REFIT_RULES[rule])
    ensemble = settings.ensemble(model.dynamics.obs_dim, model.dynamics.action_dim)
    data = model._real_view().all()
    th.manual_seed(seed)
    info = settings.trainer(ensemble).fit(
        data.observations,
        data.actions,
        data.rewards,
        data.next_observations,
        generator=th.Generator().manual_seed(seed),
    )
    return ensemble.state_dict(), info


def foresight_of_models(
    model: Any, env_id: str, n_episodes: int, horizon: int, refits: list[str]
) -> list[dict[str, Any]]:
    """:func:`fall_foresight` of ``model``'s own ensemble (``model="own"``) and of each rule's refit from scratch
    (``model="refit-<rule>"``, :func:`refit_from_scratch`), all on the same deterministic episodes."""
    from sb3_pomp.diagnose import play_episodes

    episodes = play_episodes(model, env_id, n_episodes, seed=100)
    rows = [{**r, "model": "own"} for r in fall_foresight(model, env_id, 0, horizon, episodes=episodes)]
    own = {k: v.clone() for k, v in model.dynamics.state_dict().items()}
    try:
        for rule in refits:
            state, info = refit_from_scratch(model, rule)
            model.dynamics.load_state_dict(state)
            print(f"refit {rule}: {info.epochs} epochs, holdout MSE {info.holdout_mse:.4f}", flush=True)
            rows += [
                {**r, "model": f"refit-{rule}"} for r in fall_foresight(model, env_id, 0, horizon, episodes=episodes)
            ]
    finally:
        model.dynamics.load_state_dict(own)
    return rows


def latest_checkpoint_step(paths: RunPaths) -> int:
    """The env step of the run's latest checkpoint."""
    meta = read_meta(paths)
    if meta is None:
        raise SystemExit(f"no checkpoint of {paths.stem} under {paths.checkpoints} (unpack it first)")
    return int(meta["timestep"])


def load_buffer(paths: RunPaths, timestep: int) -> Any:
    """The run's real replay buffer at its checkpoint of ``timestep``."""
    with paths.at(timestep, ".pkl").open("rb") as f:
        return pickle.load(f)


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for run in dict.fromkeys(r["run"] for r in rows):
        mine = [r for r in rows if r["run"] == run]
        k = [(r["window_start"] + 2500) / 1000 for r in mine]
        axes[0].plot(k, [r["speed_median"] for r in mine], marker="o", label=run)
        axes[1].plot(k, [r["length_median"] for r in mine], marker="o", label=run)
    axes[0].set(xlabel="env steps (k), window middle", ylabel="median forward speed of the episodes (m/s)")
    axes[1].set(xlabel="env steps (k), window middle", ylabel="median episode length (steps)")
    axes[0].legend(fontsize=7)
    fig.suptitle("The episodes each run collected (stochastic policy), by 5k window")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    import torch as th

    from sb3_pomp import POMP

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", required=True, choices=sorted(STUDIES))
    parser.add_argument("--runs", nargs="+", required=True, help="run names of the study, e.g. mbpo_0")
    parser.add_argument("--window", type=int, default=5000)
    parser.add_argument("--snapshot", type=int, default=None, help="snapshot step for the foresight (default: last)")
    parser.add_argument("--episodes", type=int, default=10, help="deterministic episodes for the foresight (0: none)")
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument(
        "--refit",
        nargs="*",
        default=[],
        choices=sorted(REFIT_RULES),
        help="also refit models from scratch on the snapshot's buffer by these rules, scored on the same episodes",
    )
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    study = STUDIES[args.study]
    specs = {spec.name: spec for spec in study.runs}
    speed_index = forward_speed_index(study.env_id)
    windows, foresight = [], []
    for run in args.runs:
        paths = RunPaths(RESULTS, default_checkpoints(), study.env_id, specs[run])
        last = latest_checkpoint_step(paths)
        windows += episode_windows(load_buffer(paths, last), speed_index, args.window, run)
        if args.episodes:
            timestep = args.snapshot or last
            snapshot = paths.snapshot(timestep)
            model = POMP.load(snapshot if snapshot.exists() else paths.at(timestep, ".zip"), device="cpu")
            model.load_replay_buffer(paths.at(last, ".pkl"))
            model.replay_buffer.pos = min(model.replay_buffer.pos, timestep)  # the buffer as it was at the snapshot
            for row in foresight_of_models(model, study.env_id, args.episodes, args.horizon, args.refit):
                foresight.append({**row, "run": run, "timestep": timestep})
                print(
                    f"{run} {timestep} {row['model']}: k={row['k']} foreseen {row['foreseen']} of {row['falls']} "
                    f"falls, false alarms {row['false_alarms']} of {row['non_falls']}",
                    flush=True,
                )
    stem = f"collected_episodes_{env_file_name(study.env_id)}{args.tag}"
    write_rows(RESULTS / f"{stem}.csv", windows, WINDOW_COLUMNS)
    if foresight:
        write_rows(RESULTS / f"{stem}_foresight.csv", foresight, FORESIGHT_COLUMNS)
    plot(windows, RESULTS / f"{stem}.png")
    info = machine_info()
    info.update(
        study=args.study,
        runs=args.runs,
        window=args.window,
        episodes=args.episodes,
        horizon=args.horizon,
        refit=args.refit,
    )
    study_file = RESULTS / f"study_{args.study}_machine.json"
    if study_file.exists():
        info["runs_trained_at_commit"] = json.loads(study_file.read_text())["commit"]
    (RESULTS / f"{stem}_machine.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"wrote {stem}.csv, {stem}.png and {stem}_machine.json under {RESULTS}")


if __name__ == "__main__":
    main()
