"""
Is the model's Bellman target optimistic? The critic's one-step target through the learned model against the
same target through the real env, on a run's own recent real states, under its current policy.

For real buffer states ``s`` (the last 5000 of the run's buffer at the snapshot's step) and ``a ~ pi(.|s)``::

    target_model = r_m + gamma (1 - d_m) V(s'_m)    (a random elite, sampled: what the model rollouts store)
    target_real  = r   + gamma (1 - d)   V(s')      (the real env, its MuJoCo state set from the observation)
    V(x) = E_a'[min Q_target(x, a') - alpha log pi(a' | x)]   (8 samples)

A mean gap ``g`` per step shifts the fixed point the critic is trained toward by about ``g / (1 - gamma)``.
Hopper observes ``qpos[1:]`` and the clipped ``qvel``: the state is set exactly from an observation (x = 0, which
nothing depends on) unless a velocity was clipped; those states are skipped (a test checks the exactness). Walker2d
observes the same, but its contact solver warm-starts from the previous step, which no observation holds, so a
step from a state set this way differs by up to 1e-2: it is refused rather than measured approximately.

A snapshot at step ``t`` is paired with a replay buffer of a later step of the same run (the study's checkpoint),
cut to its first ``t`` transitions: a buffer that never wraps holds what the run had at ``t``.

    python -m benchmarks.critic_targets --study hopper_ab --runs maac-mbpo-ent1_0 --steps 10000 20000

Writes ``critic_targets_<env>.csv`` (one row per run and step), ``.png`` and ``_machine.json``, and
``_episodes.csv``: the critic along the policy's own episodes by steps before their fall (:func:`along_episodes`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS, default_checkpoints, env_file_name, machine_info, write_rows
from benchmarks.study import STUDIES, RunPaths, read_meta

COLUMNS = ["run", "timestep", "n_states", "alpha", "q_mean", "reward_gap", "done_model", "done_real"]
COLUMNS += ["value_gap", "target_gap", "target_gap_se", "implied_bias", "q_minus_real_target", "state_error"]


def set_planar_state(env: Any, obs: np.ndarray) -> None:
    """The MuJoCo state of a planar task from its observation (``qpos[1:]``, ``qvel``), with x = 0."""
    nq = env.unwrapped.model.nq
    env.unwrapped.set_state(np.concatenate([[0.0], obs[: nq - 1]]), obs[nq - 1 :])


def soft_value(model: Any, x: Any, alpha: float, samples: int = 8) -> Any:
    """``E_a[min Q_target(x, a) - alpha log pi(a | x)]`` over ``samples`` draws of the policy."""
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    with th.no_grad():
        draws = [model.actor.action_log_prob(x) for _ in range(samples)]
        return th.stack([min_q(model.critic_target, x, a) - alpha * lp for a, lp in draws]).mean(0)


def measure(model: Any, env_id: str, n_states: int, seed: int) -> dict[str, float]:
    """One snapshot with its real buffer loaded: the gaps of :data:`COLUMNS` (Hopper only, see the module)."""
    import gymnasium as gym
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    if gym.spec(env_id).name != "Hopper":
        raise ValueError(
            f"critic_targets sets the env's state from an observation exactly on Hopper only, not {env_id}"
        )

    real = model._real_view()
    data = real.all()
    gen = np.random.default_rng(seed)
    th.manual_seed(seed)
    recent = np.arange(max(0, real.size() - 5000), real.size())
    obs = data.observations[gen.choice(recent, size=min(n_states, len(recent)), replace=False)]
    obs = obs[(obs[:, -(obs.shape[1] // 2) :].abs() < 9.99).all(1)]  # a clipped velocity: not an exact state
    alpha, gamma = float(model.learner.temperature.value()), float(model.gamma)
    with th.no_grad(), model.dynamics.frozen_elites():
        actions, _ = model.actor.action_log_prob(obs)
        next_model, reward_model = model.dynamics.step_random_elite(obs, actions, sample=True)
        done_model = model.termination_fn(obs, actions, next_model).float()
        q = min_q(model.critic, obs, actions)
    env = gym.make(env_id)
    env.reset(seed=seed)
    steps = []
    for o, a in zip(obs.numpy().astype(np.float64), actions.numpy()):
        set_planar_state(env, o)
        next_obs, reward, terminated, _, _ = env.unwrapped.step(a)
        steps.append((next_obs, reward, float(terminated)))
    next_real = th.as_tensor(np.array([s[0] for s in steps]), dtype=th.float32)
    reward_real = th.as_tensor([s[1] for s in steps], dtype=th.float32)
    done_real = th.as_tensor([s[2] for s in steps])
    v_model, v_real = soft_value(model, next_model, alpha), soft_value(model, next_real, alpha)
    target_model = reward_model + gamma * (1 - done_model) * v_model
    target_real = reward_real + gamma * (1 - done_real) * v_real
    gap = target_model - target_real
    alive = (done_model == 0) & (done_real == 0)
    return {
        "n_states": len(obs),
        "alpha": alpha,
        "q_mean": float(q.mean()),
        "reward_gap": float((reward_model - reward_real).mean()),
        "done_model": float(done_model.mean()),
        "done_real": float(done_real.mean()),
        "value_gap": float((v_model - v_real)[alive].mean()),
        "target_gap": float(gap.mean()),
        "target_gap_se": float(gap.std() / len(gap) ** 0.5),
        "implied_bias": float(gap.mean()) / (1 - gamma),
        "q_minus_real_target": float((q - target_real).mean()),
        "state_error": float((next_model - next_real).abs().mean()),
    }


#: Bins of "steps before the fall" for :func:`along_episodes` (the last bin: 100 and more, or no fall).
FALL_BINS = ((0, 0), (1, 4), (5, 9), (10, 49), (50, 99), (100, 10**9))
EPISODE_COLUMNS = ["run", "timestep", "steps_before_fall", "n_states", "residual", "bias", "q_mean", "return_mean"]


def along_episodes(model: Any, env_id: str, n_episodes: int, seed: int) -> list[dict[str, Any]]:
    """
    The critic along the policy's own episodes (stochastic actions: the policy it values), by steps before the
    episode's fall: the one-step residual ``Q(s_t, a_t) - (r_t + gamma (1 - d_t) V(s_t+1))`` and the bias
    ``Q(s_t, a_t) - G_t`` against the soft return ``G_t`` the episode then gave (a truncated episode's tail valued
    by ``V``). Needs no buffer.
    """
    import gymnasium as gym
    import torch as th

    from sb3_pomp.pomp.losses import min_q

    alpha, gamma = float(model.learner.temperature.value()), float(model.gamma)
    env = gym.make(env_id)
    th.manual_seed(seed)
    cells: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    returns = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        steps = []
        while True:
            with th.no_grad():
                action, log_prob = model.actor.action_log_prob(th.as_tensor(obs, dtype=th.float32)[None])
            next_obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
            steps.append((obs, action[0].numpy(), reward, float(log_prob), float(terminated), next_obs))
            obs = next_obs
            if terminated or truncated:
                break
        states, actions, rewards, log_probs, dones, next_states = (np.array(column) for column in zip(*steps))
        with th.no_grad():
            q = min_q(model.critic, th.as_tensor(states, dtype=th.float32), th.as_tensor(actions)).numpy()
        v_next = soft_value(model, th.as_tensor(next_states, dtype=th.float32), alpha).numpy()
        residual = q - (rewards + gamma * (1 - dones) * v_next)
        soft_return, tail = np.zeros(len(rewards)), (0.0 if dones[-1] else v_next[-1])
        for t in reversed(range(len(rewards))):
            soft_return[t] = rewards[t] + gamma * (1 - dones[t]) * tail
            tail = soft_return[t] - alpha * log_probs[t]  # the soft value of s_t along this episode
        returns.append(float(rewards.sum()))
        for t in range(len(rewards)):
            left = len(rewards) - 1 - t if dones[-1] else 10**9  # no fall: the last bin
            cell = next(b for b in FALL_BINS if b[0] <= left <= b[1])
            cells.setdefault(cell, []).append((residual[t], q[t] - soft_return[t], q[t]))
    rows = []
    for cell in FALL_BINS:
        if cell in cells:
            values = np.array(cells[cell])
            last = cell[1] >= 10**9
            label = f"{cell[0]}+" if last else (f"{cell[0]}" if cell[0] == cell[1] else f"{cell[0]}-{cell[1]}")
            rows.append(
                {
                    "steps_before_fall": label,
                    "n_states": len(values),
                    "residual": float(values[:, 0].mean()),
                    "bias": float(values[:, 1].mean()),
                    "q_mean": float(values[:, 2].mean()),
                    "return_mean": float(np.mean(returns)),
                }
            )
    return rows


def load_at(paths: RunPaths, timestep: int) -> Any:
    """The run's snapshot at ``timestep`` (or its checkpoint there) with its real buffer as it was then."""
    from sb3_pomp import POMP

    meta = read_meta(paths)
    if meta is None:
        raise SystemExit(f"no checkpoint of {paths.stem} under {paths.checkpoints}")
    last = int(meta["timestep"])
    snapshot = paths.at(last, ".zip") if timestep == last else paths.snapshot(timestep)
    if not snapshot.exists():
        raise SystemExit(f"no snapshot {snapshot.name}: snapshots are kept every 10k steps")
    model = POMP.load(snapshot, device="cpu")
    model.load_replay_buffer(paths.at(last, ".pkl"))
    buffer = model.replay_buffer
    if buffer.full or buffer.pos < timestep:
        raise SystemExit(f"{paths.stem}'s buffer does not hold its first {timestep} transitions")
    buffer.pos = timestep  # the transitions stored after the snapshot are left out
    return model


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    labels = [f"{r['run']}\n{int(r['timestep']) // 1000}k" for r in rows]
    ax.bar(labels, [r["target_gap"] for r in rows], yerr=[2 * r["target_gap_se"] for r in rows], color="tab:blue")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("model target - real target per step")
    ax.set_title("Optimism of the model's Bellman target (2 standard errors)")
    ax.tick_params(axis="x", labelsize=7, labelrotation=35)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    import torch as th

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", default="hopper_ab", choices=sorted(STUDIES))
    parser.add_argument("--runs", nargs="+", required=True, help="run names of the study, e.g. maac-mbpo-ent1_0")
    parser.add_argument("--steps", nargs="+", type=int, default=[10_000, 20_000])
    parser.add_argument("--n-states", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tag", default="")
    parser.add_argument("--episodes", type=int, default=10, help="episodes for the along-episodes table (0: none)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    study = STUDIES[args.study]
    specs = {spec.name: spec for spec in study.runs}
    rows, episode_rows = [], []
    for run in args.runs:
        paths = RunPaths(RESULTS, default_checkpoints(), study.env_id, specs[run])
        for timestep in args.steps:
            model = load_at(paths, timestep)
            row = {"run": run, "timestep": timestep, **measure(model, study.env_id, args.n_states, args.seed)}
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
            rows.append(row)
            for cell in along_episodes(model, study.env_id, args.episodes, 1000 + args.seed) if args.episodes else []:
                episode_rows.append({"run": run, "timestep": timestep, **cell})
                print(f"  along episodes: {cell}", flush=True)
    stem = RESULTS / f"critic_targets_{env_file_name(study.env_id)}{args.tag}"
    write_rows(stem.with_suffix(".csv"), rows, COLUMNS)
    if episode_rows:
        write_rows(Path(f"{stem}_episodes.csv"), episode_rows, EPISODE_COLUMNS)
    plot(rows, stem.with_suffix(".png"))
    info = machine_info() | {"arguments": vars(args)}
    study_file = RESULTS / f"study_{study.name}_machine.json"
    if study_file.exists():  # the code that trained the snapshots (this file's "commit" is the measurement's)
        info["snapshots_trained_at_commit"] = json.loads(study_file.read_text())["commit"]
    Path(f"{stem}_machine.json").write_text(json.dumps(info, indent=2) + "\n")


if __name__ == "__main__":
    main()
