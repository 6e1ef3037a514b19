"""Settings shared by the test modules (importable: the tests folder is on sys.path under pytest)."""

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

from benchmarks.common import TINY_POMP_SETTINGS
from sb3_pomp import POMP
from sb3_pomp.buffers import TransitionBatch
from sb3_pomp.dynamics import ProbabilisticEnsemble
from sb3_pomp.normalization import Normalization
from sb3_pomp.pomp.arguments import rollout_settings, update_settings
from sb3_pomp.pomp.learner import UpdateFn
from sb3_pomp.pomp.safety import TensorSnapshot
from sb3_pomp.pomp.update import UpdateLosses

#: Small but real POMP settings so that agent-level tests run in seconds (refits at steps 101, 151, 201, ...):
#: the experiments' smoke settings, one definition for both.
TINY_POMP_KWARGS = TINY_POMP_SETTINGS


def random_env_transitions(env_id: str, n: int, seed: int) -> TransitionBatch:
    """
    ``n`` real transitions of a uniformly random policy on ``env_id``, episodes restarted when they end; ``dones``
    are the env's own ``terminated`` flags (1.0), truncations are not.
    """
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, reward, next_obs, float(terminated)))
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return TransitionBatch(*(th.as_tensor(np.array(column), dtype=th.float32) for column in zip(*rows)))


def predict_members(
    model: ProbabilisticEnsemble, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The mean predictions of a :class:`~sb3_pomp.dynamics.ProbabilisticEnsemble`'s members (all, or the given
    ones) on the same inputs, through its public forward pass and normalisers.

    :param model: The ensemble.
    :param obs: ``[N, obs_dim]``.
    :param actions: ``[N, action_dim]``.
    :param members: Member indices ``[M]`` (``None``: every member).
    :return: ``next_obs [M, N, obs_dim]``, ``reward [M, N]`` and the standardised log-variance ``[M, N, obs_dim + 1]``.
    """
    n_members = model.n_members if members is None else len(members)
    x = ((th.cat([obs, actions], dim=-1) - model.input_mean) / model.input_std).unsqueeze(0)
    mean, logvar = model(x.expand(n_members, -1, -1), members)
    out = mean * model.target_std + model.target_mean
    return obs + out[..., 1:], out[..., 0], logvar


class CountingModel(nn.Module):
    """
    Wraps a model and counts the rows it is evaluated on, forward and backward (the backward count through a
    hook on the reward, which ``torch.autograd.grad`` and ``torch.func.vjp`` products both fire).
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.forward_rows = 0
        self.backward_rows = 0

    def _count_backward(self, grad: th.Tensor) -> None:
        self.backward_rows += grad.shape[0]

    def forward(self, x: th.Tensor, a: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        self.forward_rows += x.shape[0]
        next_x, reward = self.model(x, a)
        if reward.requires_grad:
            reward.register_hook(self._count_backward)
        return next_x, reward


def agent_state(model: POMP) -> dict[str, th.Tensor]:
    """Everything a resume must restore that lives in tensors: weights, normalisers, elites, optimisers."""
    state = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    optimizers = {
        "actor": model.actor.optimizer,
        "critic": model.critic.optimizer,
        "dynamics": model.model_pipeline.trainer.optimizer,
        "ent_coef": model.ent_coef_optimizer,
    }
    for name, opt in optimizers.items():
        if opt is None:  # a fixed temperature
            continue
        for pid, st in opt.state_dict()["state"].items():
            for k, v in st.items():
                state[f"opt.{name}.{pid}.{k}"] = th.as_tensor(v).clone()
    if model.log_ent_coef is not None:
        state["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return state


def updates_from_one_state(
    model: POMP, updates: list[Callable[[], UpdateLosses]], seed: int = 11
) -> list[tuple[UpdateLosses, dict[str, th.Tensor]]]:
    """
    Run each update function from the agent's current state with the same torch seed, and put the state back
    after each.

    :param model: The agent.
    :param updates: Functions of no argument that update the agent in place.
    :param seed: The torch seed every update starts from.
    :return: Per update, what it returned and :func:`agent_state` after it.
    """
    results = []
    for update in updates:
        snapshot = TensorSnapshot(model.learner.tensors(), model.learner.optimizers())
        th.manual_seed(seed)
        losses = update()
        results.append((losses, agent_state(model)))
        snapshot.restore()
    return results


def assert_close_states(actual: dict[str, th.Tensor], expected: dict[str, th.Tensor], **tolerance: float) -> None:
    """Two :func:`agent_state` dicts hold the same keys and values within ``tolerance`` (``assert_close``'s)."""
    assert actual.keys() == expected.keys()
    for key, value in expected.items():
        th.testing.assert_close(actual[key], value, msg=lambda m, key=key: f"{key}: {m}", **tolerance)


def critic_batches(model: POMP, n_updates: int, normalization: Normalization | None = None) -> list[TransitionBatch]:
    """``n_updates`` critic batches of the agent, as one of its ``train()`` calls samples them."""
    return model.model_pipeline.critic_batches(model._real_view(), rollout_settings(model), n_updates, normalization)


def update_fn(model: POMP, eager: bool = False, normalization: Normalization | None = None) -> UpdateFn:
    """The agent's update, ``update(step, critic_batch, actor_starts)``, as its ``train()`` runs it (``eager``:
    :func:`~sb3_pomp.pomp.update.pomp_update` with the optimisers' own steps even when it is compiled)."""
    return model.learner.update_function(
        model.dynamics,
        model.termination_fn,
        normalization,
        update_settings(model),
        model.target_update_interval,
        eager=eager,
    )
