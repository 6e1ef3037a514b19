"""The batched critic against SB3's ``ContinuousCritic``: ``q1_forward`` (kept for API parity, POMP never calls it)."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_pomp.pomp.policies import BatchedContinuousCritic

N_CRITICS = 3
NET_ARCH = [16, 8]
OBS_SPACE = spaces.Box(-1.0, 1.0, (5,))
ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,))


def make_critics() -> tuple[BatchedContinuousCritic, ContinuousCritic]:
    """A random batched critic and SB3's critic holding the same weights (one ``nn.Linear`` per member layer)."""
    th.manual_seed(0)
    extractor = FlattenExtractor(OBS_SPACE)
    kwargs = dict(net_arch=NET_ARCH, features_extractor=extractor, features_dim=extractor.features_dim)
    kwargs.update(n_critics=N_CRITICS, share_features_extractor=False)
    batched = BatchedContinuousCritic(OBS_SPACE, ACTION_SPACE, **kwargs)
    reference = ContinuousCritic(OBS_SPACE, ACTION_SPACE, **kwargs)
    with th.no_grad():
        for q_net, member in zip(reference.q_networks, range(N_CRITICS)):
            linears = [module for module in q_net if isinstance(module, nn.Linear)]
            assert len(linears) == len(batched.layers)
            for linear, layer in zip(linears, batched.layers):
                linear.weight.copy_(layer.weight[member].T)
                linear.bias.copy_(layer.bias[member, 0])
    return batched, reference


def batch(n: int = 7) -> tuple[th.Tensor, th.Tensor]:
    generator = th.Generator().manual_seed(1)
    return th.rand(n, 5, generator=generator) * 2 - 1, th.rand(n, 2, generator=generator) * 2 - 1


def test_q1_forward_is_the_first_critic() -> None:
    batched, reference = make_critics()
    obs, actions = batch()
    q1 = batched.q1_forward(obs, actions)
    assert q1.shape == (7, 1)
    th.testing.assert_close(q1, batched(obs, actions)[0])
    th.testing.assert_close(q1, batched.q_values(obs, actions)[0].unsqueeze(-1))
    with th.no_grad():
        th.testing.assert_close(q1, reference.q1_forward(obs, actions))
        th.testing.assert_close(batched(obs, actions), reference(obs, actions))
    others = batched.q_values(obs, actions)[1:]
    assert not any(th.allclose(q1.squeeze(-1), q) for q in others)  # the members differ: index 0 is checked


def test_q1_forward_gradient_reaches_the_actions_and_only_the_first_critic() -> None:
    batched, reference = make_critics()
    obs, actions = batch()
    actions.requires_grad_(True)
    (grad,) = th.autograd.grad(batched.q1_forward(obs, actions).sum(), actions)
    (expected,) = th.autograd.grad(reference.q1_forward(obs, actions).sum(), actions)
    th.testing.assert_close(grad, expected)
    batched.zero_grad()
    batched.q1_forward(obs, actions).sum().backward()
    for layer in batched.layers:
        assert layer.weight.grad[0].abs().sum() > 0
        assert not layer.weight.grad[1:].any() and not layer.bias.grad[1:].any()
