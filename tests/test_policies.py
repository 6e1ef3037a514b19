"""The batched critic against SB3's ``ContinuousCritic`` (``q1_forward``, kept for API parity, POMP never calls it)
and against per-member ``nn.LayerNorm`` networks with ``layer_norm=True`` (``critic_layer_norm`` of POMP's policy)."""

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


def test_layer_norm_critic_equals_per_member_linear_layernorm_relu_networks() -> None:
    th.manual_seed(0)
    extractor = FlattenExtractor(OBS_SPACE)
    kwargs = dict(net_arch=NET_ARCH, features_extractor=extractor, features_dim=extractor.features_dim)
    batched = BatchedContinuousCritic(OBS_SPACE, ACTION_SPACE, **kwargs, n_critics=N_CRITICS, layer_norm=True)
    assert BatchedContinuousCritic(OBS_SPACE, ACTION_SPACE, **kwargs).norms is None  # the default: SB3's critic
    with th.no_grad():
        for norm in batched.norms:  # non-trivial scales and shifts, different per member
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.uniform_(-0.5, 0.5)
    obs, actions = batch()
    x = th.cat([obs, actions], dim=1)
    for member in range(N_CRITICS):
        modules: list[nn.Module] = []
        for i, layer in enumerate(batched.layers):
            linear = nn.Linear(layer.in_features, layer.out_features)
            with th.no_grad():
                linear.weight.copy_(layer.weight[member].T)
                linear.bias.copy_(layer.bias[member, 0])
            modules.append(linear)
            if i < len(NET_ARCH):
                norm = nn.LayerNorm(NET_ARCH[i])
                with th.no_grad():
                    norm.weight.copy_(batched.norms[i].weight[member, 0])
                    norm.bias.copy_(batched.norms[i].bias[member, 0])
                modules += [norm, nn.ReLU()]
        with th.no_grad():
            th.testing.assert_close(batched.q_values(obs, actions)[member], nn.Sequential(*modules)(x).squeeze(-1))


def test_pomp_with_a_layer_norm_critic_trains_and_saves_it(tmp_path) -> None:
    from settings import TINY_POMP_KWARGS

    from sb3_pomp import POMP

    kwargs = {**TINY_POMP_KWARGS, "planner": None, "seed": 0}
    ln_kwargs = {**kwargs, "policy_kwargs": {**TINY_POMP_KWARGS["policy_kwargs"], "critic_layer_norm": True}}
    model = POMP("MlpPolicy", "Pendulum-v1", **ln_kwargs)
    assert model.critic.norms is not None and model.critic_target.norms is not None
    before = [norm.weight.detach().clone() for norm in model.critic.norms]
    model.learn(160)
    assert any(not th.equal(b, norm.weight) for b, norm in zip(before, model.critic.norms))  # trained
    model.save(tmp_path / "ln")
    loaded = POMP.load(tmp_path / "ln")
    assert loaded.policy.critic_layer_norm and loaded.critic.norms is not None
    obs, actions = th.rand(4, 3) * 2 - 1, th.rand(4, 1) * 2 - 1
    with th.no_grad():
        th.testing.assert_close(loaded.critic.q_values(obs, actions), model.critic.q_values(obs, actions))
    plain = POMP("MlpPolicy", "Pendulum-v1", **kwargs)
    assert not any("norms" in key for key in plain.policy.state_dict())  # the default keeps the old layout
