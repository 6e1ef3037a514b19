"""Settings shared by the test modules (importable: the tests folder is on sys.path under pytest)."""

import torch as th
from torch import nn

from sb3_pomp.dynamics import ProbabilisticEnsemble

#: Small but real POMP settings so that agent-level tests run in seconds (refits at steps 101, 151, 201, ...).
TINY_POMP_KWARGS = dict(
    learning_starts=100,
    batch_size=32,
    n_policy_updates=2,
    horizon=3,
    model_train_freq=50,
    n_ensemble=3,
    n_elites=2,
    model_hidden_sizes=(32, 32),
    model_max_epochs=3,
    rollout_batch_size=200,
    buffer_size=5000,
    policy_kwargs=dict(net_arch=[32, 32]),
)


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
