"""
How good is the learned model? Its open-loop prediction error against the horizon on real trajectories it did
not train on (issue 33, item 5).

From every state of the given real episodes the model is rolled ``k = 1..horizon`` steps with the episode's own
actions (the elites' mean prediction, as the planner uses it), and compared with what really happened ``k``
steps later: the error of each state dimension (in units of that dimension's standard deviation over the real
states the model was fitted on, so that dimensions compare), of the reward, and whether the termination rule
(written or learned) calls the model's ``k``-th transition terminal where the real one was.

    python -m sb3_pomp.diagnose logs/pomp/Hopper-v5_1/Hopper-v5.zip --env Hopper-v5 --episodes 5 --horizon 10
    python -m sb3_pomp.diagnose agent.zip --replay-buffer replay_buffer.pkl --horizon 10   # its last episodes

It writes ``<out>/model_errors.csv`` (one row per horizon and quantity) and ``<out>/model_errors.png``. Fresh
episodes (``--env``) are played with the agent's own decision rule and were never seen by the model; the last
episodes of a replay buffer were, up to its last refit (the command says how many of their transitions).
POMP also logs ``model/heldout_state_error_1`` and ``..._h`` (``h`` = its ``horizon``) at every refit: the model
about to be refit, on the real transitions collected since its fit. During training, :class:`ModelDiagnosticsCallback`
writes the whole picture every ``eval_freq`` steps on fresh episodes of an evaluation env:

    model.learn(100_000, callback=ModelDiagnosticsCallback("Hopper-v5", eval_freq=10_000, log_path="diag"))
"""

from __future__ import annotations

import argparse
import csv
import logging
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.termination import TerminationFn

logger = logging.getLogger(__name__)

__all__ = [
    "Episode",
    "ModelDiagnosticsCallback",
    "ModelErrors",
    "episodes_from_buffer",
    "open_loop_errors",
    "play_episodes",
]


@dataclass
class Episode:
    """One real trajectory: ``observations [T + 1, n]`` (the last one after the final step), ``actions [T, m]``,
    ``rewards [T]`` and whether its last step was a termination (not a truncation)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool


@dataclass
class ModelErrors:
    """Open-loop errors per horizon ``k = 1..H`` (index ``k - 1``), each averaged over the starts that have ``k``
    real steps after them."""

    #: ``[H, n]``: mean absolute error of each state dimension, in units of its standard deviation.
    state: np.ndarray
    #: ``[H]``: mean absolute error of the reward.
    reward: np.ndarray
    #: ``[H]``: share of the ``k``-th transitions whose termination the rule calls as the real episode did.
    termination_agreement: np.ndarray
    #: ``[H]``: how many starts each horizon averages over.
    n_starts: np.ndarray

    def rows(self) -> list[dict[str, Any]]:
        """The errors as CSV rows: ``horizon, quantity, error, n_starts``."""
        out = []
        for k in range(len(self.reward)):
            base = dict(horizon=k + 1, n_starts=int(self.n_starts[k]))
            out.append(dict(base, quantity="state_mean", error=float(self.state[k].mean())))
            out += [dict(base, quantity=f"state_{i}", error=float(e)) for i, e in enumerate(self.state[k])]
            out.append(dict(base, quantity="reward", error=float(self.reward[k])))
            out.append(dict(base, quantity="termination_agreement", error=float(self.termination_agreement[k])))
        return out


@th.no_grad()
def open_loop_errors(
    dynamics: ProbabilisticEnsemble,
    episodes: Sequence[Episode],
    horizon: int,
    termination_fn: TerminationFn | None = None,
    state_std: np.ndarray | None = None,
) -> ModelErrors:
    """
    The model's ``k``-step open-loop errors from every state of ``episodes``, all starts rolled at once.

    :param dynamics: A fitted ensemble (raw units).
    :param episodes: Real trajectories the model should predict.
    :param horizon: Largest ``k``.
    :param termination_fn: The agent's termination rule (``None``: the termination row is left NaN).
    :param state_std: Per-dimension scale of the state errors (default: the std of the real states the model was
        last fitted on, from its input standardisation).
    """
    if not dynamics.is_fitted:
        raise ValueError("open_loop_errors needs a fitted model: train the agent first.")
    if not episodes:
        raise ValueError("open_loop_errors needs at least one episode.")
    device = dynamics.input_mean.device
    n_obs, n_act = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
    t_max = max(len(e.actions) for e in episodes)
    # Padded [E, T + 1, n] states, [E, T, m] actions and [E, T] rewards; `steps[e]` real steps in episode e.
    states = np.zeros((len(episodes), t_max + 1 + horizon, n_obs), dtype=np.float32)
    actions = np.zeros((len(episodes), t_max + horizon, n_act), dtype=np.float32)
    rewards = np.zeros((len(episodes), t_max + horizon), dtype=np.float32)
    steps = np.array([len(e.actions) for e in episodes])
    for i, e in enumerate(episodes):
        states[i, : steps[i] + 1], actions[i, : steps[i]], rewards[i, : steps[i]] = e.observations, e.actions, e.rewards
    starts = [(i, t) for i in range(len(episodes)) for t in range(steps[i])]
    ep, t0 = (np.array(x) for x in zip(*starts))
    if state_std is None:  # the std of the model's training states: the same scale from refit to refit
        scale = dynamics.input_std[:n_obs].detach().clamp_min(1e-6)
    else:
        scale = th.as_tensor(np.maximum(state_std, 1e-6), dtype=th.float32, device=device)
    x = th.as_tensor(states[ep, t0], device=device)
    state_err, reward_err, agree, counts = [], [], [], []
    with dynamics.frozen_elites():
        for k in range(1, horizon + 1):
            valid = th.as_tensor(t0 + k <= steps[ep], device=device)
            a = th.as_tensor(actions[ep, t0 + k - 1], device=device)
            next_x, r = dynamics.step_elite_mean(x, a)
            real_next = th.as_tensor(states[ep, t0 + k], device=device)
            real_r = th.as_tensor(rewards[ep, t0 + k - 1], device=device)
            n_valid = valid.sum().clamp_min(1)
            state_err.append((((next_x - real_next).abs() / scale) * valid[:, None]).sum(0) / n_valid)
            reward_err.append(((r - real_r).abs() * valid).sum() / n_valid)
            if termination_fn is None:
                agree.append(th.tensor(float("nan")))
            else:
                real_done = th.as_tensor(
                    np.array([episodes[i].terminated for i in ep]) & (t0 + k == steps[ep]), device=device
                )
                called = termination_fn(x, a, next_x)
                agree.append(((called == real_done) & valid).sum() / n_valid)
            counts.append(int(valid.sum()))
            x = next_x
    return ModelErrors(
        state=th.stack(state_err).cpu().numpy(),
        reward=th.stack(reward_err).cpu().numpy(),
        termination_agreement=th.stack(agree).cpu().numpy(),
        n_starts=np.array(counts),
    )


def episodes_from_buffer(
    buffer: Any, last: int | None = None, last_transitions: int | None = None, env: int = 0
) -> list[Episode]:
    """
    The episodes of one env of an SB3 replay buffer, in time order, split at its ``dones`` (an unfinished
    episode counts as truncated).

    :param buffer: An SB3 ``ReplayBuffer`` (``optimize_memory_usage=False``).
    :param last: Only the last ``last`` episodes.
    :param last_transitions: Only the episodes (or their ends) within the last ``last_transitions`` steps.
    :param env: Which of the buffer's ``n_envs`` envs.
    """
    if buffer.full:
        order = np.concatenate([np.arange(buffer.pos, buffer.buffer_size), np.arange(0, buffer.pos)])
    else:
        order = np.arange(buffer.pos)
    if last_transitions is not None:
        order = order[-int(last_transitions) :]
    obs, next_obs = buffer.observations[order, env], buffer.next_observations[order, env]
    acts, rews, dones = buffer.actions[order, env], buffer.rewards[order, env], buffer.dones[order, env]
    timeouts = buffer.timeouts[order, env] if buffer.handle_timeout_termination else np.zeros_like(dones)
    episodes, start = [], 0
    for end in [*np.flatnonzero(dones > 0.5), len(order) - 1]:
        if end < start:
            continue
        sl = slice(start, end + 1)
        observations = np.concatenate([obs[sl], next_obs[end : end + 1]])
        terminated = bool(dones[end] > 0.5 and timeouts[end] < 0.5)
        episodes.append(Episode(observations, acts[sl], rews[sl], terminated))
        start = end + 1
    return episodes[-last:] if last else episodes


def play_episodes(agent: Any, env_id: str, n_episodes: int, seed: int = 0, deterministic: bool = True) -> list[Episode]:
    """``n_episodes`` fresh episodes of ``agent``'s own decision rule (``predict``) in ``env_id``."""
    from sb3_pomp.dmc import make_env

    env = make_env(env_id, render_mode=None)
    episodes = []
    low, high = env.action_space.low, env.action_space.high
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards = [obs], [], []
        while True:
            action, _ = agent.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            # The model's actions are in the policy's [-1, 1] space (what the buffer stores).
            actions.append(2.0 * (np.asarray(action) - low) / (high - low) - 1.0)
            rewards.append(reward)
            if terminated or truncated:
                break
        episodes.append(
            Episode(np.array(observations), np.array(actions), np.array(rewards, dtype=np.float32), terminated)
        )
    env.close()
    return episodes


def write_outputs(
    errors: ModelErrors, out: pathlib.Path, title: str, stem: str = "model_errors"
) -> tuple[pathlib.Path, pathlib.Path]:
    """``<stem>.csv`` and ``<stem>.png`` in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    rows = errors.rows()
    csv_path, png_path = out / f"{stem}.csv", out / f"{stem}.png"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["horizon", "quantity", "error", "n_starts"])
        writer.writeheader()
        writer.writerows(rows)
    k = np.arange(1, len(errors.reward) + 1)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4))
    for i in range(errors.state.shape[1]):
        axes[0].plot(k, errors.state[:, i], color="grey", alpha=0.35, linewidth=0.8)
    axes[0].plot(k, errors.state.mean(axis=1), color="C0", linewidth=2, label="mean over dimensions")
    axes[0].set_title("state error (std units)")
    axes[0].legend(fontsize=8)
    axes[1].plot(k, errors.reward, color="C1")
    axes[1].set_title("reward error (absolute)")
    axes[2].plot(k, errors.termination_agreement, color="C2")
    axes[2].set_ylim(0, 1.02)
    axes[2].set_title("termination agreement")
    for ax in axes:
        ax.set_xlabel("steps ahead (open loop)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return csv_path, png_path


class ModelDiagnosticsCallback(BaseCallback):
    """
    The learned model's open-loop errors during training: every ``eval_freq`` calls (env steps of one env, as SB3's
    ``EvalCallback`` counts), ``n_episodes`` fresh episodes of ``env_id`` played with the agent's own decision rule
    (never seen by the model), then :func:`open_loop_errors` up to ``horizon`` steps ahead. Each check writes
    ``model_errors_<timesteps>.csv`` and ``.png`` to ``log_path`` (when given) and logs, under ``model/``,
    ``open_loop_state_error_<k>``, ``open_loop_reward_error_<k>`` and ``open_loop_termination_agreement_<k>`` for
    ``k = 1`` and ``k = horizon`` (tensorboard's curves of how the model improves). Before the model's first fit
    there is nothing to check: the check is skipped with a log line.

    :param env_id: The env to play fresh episodes in (a gymnasium or ``dm_control/`` id, with the agent's spaces).
    :param eval_freq: Calls between checks.
    :param n_episodes: Episodes per check.
    :param horizon: Largest number of steps ahead.
    :param log_path: Folder for the CSV and PNG of every check (``None``: logs only).
    :param seed: Seed of the first episode's reset (episode ``i`` uses ``seed + i``, the same at every check).
    :param verbose: 1: print a line per check.
    """

    def __init__(
        self,
        env_id: str,
        eval_freq: int = 10_000,
        n_episodes: int = 3,
        horizon: int = 10,
        log_path: str | pathlib.Path | None = None,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if eval_freq < 1 or n_episodes < 1 or horizon < 1:
            raise ValueError(
                f"ModelDiagnosticsCallback: eval_freq, n_episodes and horizon must be at least 1, got {eval_freq}, "
                f"{n_episodes} and {horizon}."
            )
        self.env_id, self.eval_freq, self.n_episodes, self.horizon = env_id, eval_freq, n_episodes, horizon
        self.log_path = None if log_path is None else pathlib.Path(log_path)
        self.seed = seed
        #: ``(num_timesteps, ModelErrors)`` of every check made.
        self.history: list[tuple[int, ModelErrors]] = []

    def _init_callback(self) -> None:
        if not hasattr(self.model, "dynamics"):
            raise TypeError(
                f"ModelDiagnosticsCallback needs an agent with a learned model (POMP), got {type(self.model).__name__}."
            )

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0:
            self.check()
        return True

    def check(self) -> ModelErrors | None:
        """One check now (also callable by hand); ``None`` before the model's first fit."""
        agent = self.model
        if not agent.dynamics.is_fitted:
            logger.info(
                "ModelDiagnosticsCallback: no model fitted yet at %d steps, nothing to check.", self.num_timesteps
            )
            return None
        episodes = play_episodes(agent, self.env_id, self.n_episodes, self.seed)
        horizon = min(self.horizon, max(len(e.actions) for e in episodes))
        errors = open_loop_errors(agent.dynamics, episodes, horizon, agent.termination_fn)
        for k in sorted({1, horizon}):
            self.logger.record(f"model/open_loop_state_error_{k}", float(errors.state[k - 1].mean()))
            self.logger.record(f"model/open_loop_reward_error_{k}", float(errors.reward[k - 1]))
            agreement = float(errors.termination_agreement[k - 1])
            if np.isfinite(agreement):
                self.logger.record(f"model/open_loop_termination_agreement_{k}", agreement)
        if self.log_path is not None:
            title = (
                f"{self.env_id} at {self.num_timesteps} steps: open-loop model error on {len(episodes)} fresh episodes"
            )
            write_outputs(errors, self.log_path, title, stem=f"model_errors_{self.num_timesteps}")
        if self.verbose >= 1:
            print(
                f"model diagnostics at {self.num_timesteps} steps: state error {errors.state[0].mean():.3f} (1 step), "
                f"{errors.state[horizon - 1].mean():.3f} ({horizon} steps, std units)"
            )
        self.history.append((self.num_timesteps, errors))
        return errors


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agent", type=pathlib.Path, help="a POMP zip")
    parser.add_argument("--env", help="play fresh episodes in this env (never seen by the model)")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--replay-buffer", type=pathlib.Path, help="or: the last --episodes episodes of this buffer")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("model_diagnostics"))
    args = parser.parse_args(argv)
    from sb3_pomp import POMP

    agent = POMP.load(args.agent, device="cpu")
    if (args.env is None) == (args.replay_buffer is None):
        parser.error("give either --env (fresh episodes) or --replay-buffer (its last episodes)")
    if args.env is not None:
        episodes = play_episodes(agent, args.env, args.episodes, args.seed)
        source = f"{len(episodes)} fresh episodes of {args.env}"
    else:
        agent.load_replay_buffer(args.replay_buffer)
        episodes = episodes_from_buffer(agent.replay_buffer, args.episodes)
        source = (
            f"the last {len(episodes)} episodes of {args.replay_buffer.name} (seen by the model up to its last refit)"
        )
    errors = open_loop_errors(agent.dynamics, episodes, args.horizon, agent.termination_fn)
    title = f"{args.agent.name}: open-loop model error on {source}"
    csv_path, png_path = write_outputs(errors, args.out, title)
    print(title)
    print(f"{'k':>3} {'state (std)':>12} {'reward':>9} {'termination':>12} {'starts':>7}")
    for k in range(args.horizon):
        state, reward, term = errors.state[k].mean(), errors.reward[k], errors.termination_agreement[k]
        print(f"{k + 1:3d} {state:12.4f} {reward:9.4f} {term:12.4f} {errors.n_starts[k]:7d}")
    print(f"wrote {csv_path} and {png_path}")


if __name__ == "__main__":
    main()
