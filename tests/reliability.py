"""What the reliability tests share (docs/reliability.md): their env and settings, counters and state of an agent."""

from __future__ import annotations

import numpy as np
import torch as th
from settings import TINY_POMP_KWARGS

from sb3_pomp import POMP
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.model_trainer import EnsembleTrainer
from sb3_pomp.pomp.model_pipeline import rollout_length_at

ENV = "InvertedPendulum-v5"
TINY = TINY_POMP_KWARGS  # refits at steps 101, 151, 201, ...
SMALL_D3P = dict(planner="d3p", planner_kwargs=dict(n_iterations=3, n_step_sizes=8))
SCHEDULE = (100, 300, 1, 3)  # rollout length 1 -> 3 between steps 100 and 300


def counters(model: POMP) -> dict[str, object]:
    return dict(
        num_timesteps=model.num_timesteps,
        agent_timesteps=model._agent_timesteps,
        n_updates=model._n_updates,
        n_model_fits=model.model_pipeline.n_fits,
        last_model_fit=model.model_pipeline.last_fit_timestep,
        rollout_length=rollout_length_at(model.rollout_length, model._agent_timesteps),
        episodes=model._episode_num,
    )


def replay(model: POMP) -> dict[str, np.ndarray]:
    rb = model.replay_buffer
    n = rb.size()
    data = {k: getattr(rb, k)[:n].copy() for k in ("observations", "next_observations", "actions", "rewards", "dones")}
    data["pos_full"] = np.array([rb.pos, rb.full])
    return data


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], th.Tensor):
            assert th.equal(a[key], b[key]), key
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def all_finite(model: POMP) -> bool:
    return all(bool(th.isfinite(p).all()) for p in model.policy.parameters())


def real_obs(model: POMP, n: int = 4, seed: int = 0) -> np.ndarray:
    data = model._real_view().all().observations
    idx = th.randperm(data.shape[0], generator=th.Generator().manual_seed(seed))[:n]
    return data[idx].numpy()


def in_bounds(model: POMP, actions: np.ndarray) -> bool:
    low, high = model.action_space.low, model.action_space.high
    return bool(np.isfinite(actions).all() and (actions >= low).all() and (actions <= high).all())


def random_transitions(n: int, seed: int, obs_dim: int = 3, action_dim: int = 2) -> tuple[th.Tensor, ...]:
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, obs_dim, generator=g)
    actions = th.rand(n, action_dim, generator=g) * 2 - 1
    weights = th.randn(obs_dim + action_dim, obs_dim, generator=g)
    next_obs = obs + 0.1 * th.tanh(th.cat([obs, actions], dim=1) @ weights)
    return obs, actions, obs.sum(dim=1) + actions[:, 0], next_obs


def small_trainer(seed: int = 0) -> EnsembleTrainer:
    th.manual_seed(seed)
    return EnsembleTrainer(ProbabilisticEnsemble(3, 2, n_members=3, n_elites=2, hidden_sizes=(16, 16)), max_epochs=5)


def ensemble_state(trainer: EnsembleTrainer) -> dict[str, th.Tensor]:
    """The model's state dict and its trainer's Adam moments."""
    state = {k: v.clone() for k, v in trainer.ensemble.state_dict().items()}
    for pid, st in trainer.optimizer.state_dict()["state"].items():
        state.update({f"opt.{pid}.{k}": th.as_tensor(v).clone() for k, v in st.items()})
    return state
