"""The one POMP update function (:func:`pomp_update`, run eagerly here): the compiled whole update's Adam step and
gradient clipping equal torch's, and its update with those steps equals its update with the optimisers' own."""

import pytest
import torch as th
from settings import assert_close_states, critic_batches, random_env_transitions, update_fn, updates_from_one_state
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import configure
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_pomp import POMP
from sb3_pomp.pomp.adam import AdamSettings, AdamTensors, adam_step_
from sb3_pomp.pomp.arguments import update_settings
from sb3_pomp.pomp.policies import BatchedContinuousCritic
from sb3_pomp.pomp.update import TensorAdamStepper, UpdateNetworks, clip_gradients_, pomp_update


def _adam_params(seed: int) -> list[th.Tensor]:
    generator = th.Generator().manual_seed(seed)
    return [th.randn(shape, generator=generator).requires_grad_(True) for shape in ((5, 3), (3,), (2, 2, 2))]


@pytest.mark.parametrize("options", [dict(fused=True), dict(foreach=True), dict(foreach=False)])
@pytest.mark.parametrize(
    "optimizer_class, weight_decay", [(th.optim.Adam, 0.0), (th.optim.Adam, 0.1), (th.optim.AdamW, 0.1)]
)
def test_adam_step_equals_torch_adam(options, optimizer_class, weight_decay):
    """Six steps with a learning-rate change and a parameter without gradient in one step, from a fresh state."""
    reference, params = _adam_params(0), _adam_params(0)
    kwargs = dict(lr=3e-3, betas=(0.8, 0.99), eps=1e-6, weight_decay=weight_decay, **options)
    reference_opt, opt = optimizer_class(reference, **kwargs), optimizer_class(params, **kwargs)
    settings = AdamSettings.of(opt, "test")
    generator = th.Generator().manual_seed(1)
    for step in range(6):
        grads = [th.randn(p.shape, generator=generator) for p in params]
        if step == 2:
            grads[1] = None  # Adam leaves a parameter without a gradient alone
        for group in (*reference_opt.param_groups, *opt.param_groups):
            group["lr"] = 3e-3 if step < 3 else 1e-3
        for p, g in zip(reference, grads):
            p.grad = None if g is None else g.clone()
        reference_opt.step()
        adam_step_(AdamTensors.of(opt), grads, settings)
        for p, q in zip(params, reference):
            th.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)
            for key in ("exp_avg", "exp_avg_sq", "step"):
                th.testing.assert_close(opt.state[p][key], reference_opt.state[q][key], rtol=1e-6, atol=1e-9)
            assert opt.state[p]["step"].device == reference_opt.state[q]["step"].device
    assert opt.state_dict()["state"].keys() == reference_opt.state_dict()["state"].keys()


@pytest.mark.parametrize("clip_value, max_norm", [(0.5, None), (None, 1.0), (0.5, 1.0), (None, None)])
def test_clip_gradients_equals_torch_clipping(clip_value, max_norm):
    params = _adam_params(2)
    for p in params:
        p.grad = 2.0 * th.randn_like(p)
    grads = [p.grad.clone() for p in params] + [None]
    if clip_value is not None:
        th.nn.utils.clip_grad_value_(params, clip_value)
    if max_norm is not None:
        th.nn.utils.clip_grad_norm_(params, max_norm)
    clip_gradients_(grads, clip_value, max_norm)
    for p, g in zip(params, grads):
        th.testing.assert_close(g, p.grad)
    assert grads[-1] is None


@pytest.mark.parametrize("optimizer_kwargs, match", [(dict(amsgrad=True), "amsgrad=True"), (dict(), "SGD, not Adam")])
def test_optimisers_the_whole_update_cannot_step_are_refused(optimizer_kwargs, match):
    optimizer_class = th.optim.SGD if match.startswith("SGD") else th.optim.Adam
    policy_kwargs = dict(optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs)
    with pytest.raises(ValueError, match=rf"compile_updates='update'.*optimiser (uses|is a) {match}.*compile_updates="):
        POMP("MlpPolicy", "InvertedPendulum-v5", compile_updates="update", policy_kwargs=policy_kwargs)


@pytest.fixture(scope="module", params=["auto", 0.05], ids=["learned_temperature", "fixed_temperature"])
def fitted(request, tiny_pomp_config) -> POMP:
    """A tiny Hopper agent after its first model fit and some updates (eager)."""
    model = POMP("MlpPolicy", "Hopper-v5", seed=2, ent_coef=request.param, **tiny_pomp_config())
    model.learn(130)
    return model


@pytest.mark.parametrize(
    "clip_value, max_norm, step", [(5.0, None, 0), (None, None, 0), (0.01, 0.5, 0), (5.0, None, 1)]
)
def test_tensor_adam_update_equals_the_optimiser_steps(fitted, monkeypatch, clip_value, max_norm, step):
    """:func:`pomp_update` (not compiled) with the compiled update's Adam on tensors and with the optimisers' own
    (fused) steps, as eager training runs it: same losses, weights, target and optimiser states (``step=1`` with
    ``target_update_interval=2``: no target update)."""
    model = fitted
    monkeypatch.setattr(model, "actor_grad_clip_value", clip_value)
    monkeypatch.setattr(model, "actor_max_grad_norm", max_norm)
    monkeypatch.setattr(model, "target_update_interval", 2)
    batch = critic_batches(model, 1)[0]
    starts = model._real_view().sample(model.batch_size).observations
    networks = UpdateNetworks(
        model.actor, model.critic, model.critic_target, model.dynamics, model.termination_fn, None
    )

    def whole() -> object:
        learner, temperature = model.learner, model.learner.temperature
        state = learner.update_state()._replace(
            critic_step=TensorAdamStepper(model.critic.optimizer, "critic"),
            actor_step=TensorAdamStepper(model.actor.optimizer, "actor"),
            temperature_step=None if temperature.optimizer is None else TensorAdamStepper(temperature.optimizer, "t"),
        )
        return pomp_update(batch, starts, networks, state, update_settings(model), update_target=step % 2 == 0)

    with model.dynamics.frozen_elites():
        target_before = [p.detach().clone() for p in model.critic_target.parameters()]
        (losses, state), (eager_losses, eager_state) = updates_from_one_state(
            model, [whole, lambda: update_fn(model, eager=True)(step, batch, starts)]
        )
    for name, value in eager_losses._asdict().items():
        if value is None:
            assert getattr(losses, name) is None, name
        else:
            th.testing.assert_close(getattr(losses, name), value, msg=name)
    assert_close_states(state, eager_state, rtol=1e-5, atol=1e-7)
    target_after = [state[f"policy.critic_target.{name}"] for name, _ in model.critic_target.named_parameters()]
    assert all(th.equal(a, b) for a, b in zip(target_after, target_before)) == (step == 1)
    assert not th.equal(state["policy.actor.mu.weight"], model.actor.mu.weight)


# ------------------------------------------------------------------------ the update against SB3's SAC (issue 31)
class _FixedBatchBuffer(ReplayBuffer):
    """SB3's replay buffer, sampling one given batch every time (set ``fixed`` before training)."""

    fixed: ReplayBufferSamples

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:  # noqa: ARG002 - SB3's signature
        return self.fixed


def _sac_critic_state(critic: BatchedContinuousCritic) -> dict[str, th.Tensor]:
    """The batched critic's weights in the layout of SB3's ``ContinuousCritic`` (``qf{i}.{2 * layer}.weight``)."""
    state = {}
    for i in range(critic.n_critics):
        for j, layer in enumerate(critic.layers):
            state[f"qf{i}.{2 * j}.weight"] = layer.weight[i].detach().T.clone()
            state[f"qf{i}.{2 * j}.bias"] = layer.bias[i, 0].detach().clone()
    return state


def test_update_at_horizon_one_on_real_data_is_sb3_sacs_training_step():
    """
    The learner every POMP arm shares (critic, actor, target) against SB3's own SAC: at H = 1 (the MAAC loss is SAC's
    actor loss, no model step) on the same real Hopper batch, from the same weights, three of POMP's updates give
    SB3 SAC's ``train(gradient_steps=3)`` weights: the soft Bellman targets over terminal and non-terminal
    transitions, the twin critic's step, the actor's step through the just-updated critic and the Polyak updates.

    The temperature is fixed at 0 and the actor's standard deviation pinned at its lower clamp (its head's output
    -30, clamped to -20, so it gets no gradient), because the two draw the policy's noise in different orders; the
    temperature's own step is checked against SAC's loss in test_pomp.py.
    """
    common = dict(
        learning_rate=1e-3,
        gamma=0.99,
        tau=0.05,
        ent_coef=0.0,
        learning_starts=0,
        seed=0,
        policy_kwargs=dict(net_arch=[32, 32]),
    )
    pomp = POMP("MlpPolicy", "Hopper-v5", horizon=1, planner=None, actor_grad_clip_value=None, **common)
    sac = SAC("MlpPolicy", "Hopper-v5", replay_buffer_class=_FixedBatchBuffer, buffer_size=10, **common)
    with th.no_grad():
        pomp.actor.log_std.weight.zero_()
        pomp.actor.log_std.bias.fill_(-30.0)
    sac.actor.load_state_dict(pomp.actor.state_dict())
    sac.critic.load_state_dict(_sac_critic_state(pomp.critic))
    sac.critic_target.load_state_dict(_sac_critic_state(pomp.critic_target))

    batch = random_env_transitions("Hopper-v5", 64, seed=3)
    assert 0 < batch.dones.sum() < 64  # both kinds of Bellman target
    sac.replay_buffer.fixed = ReplayBufferSamples(
        batch.observations, batch.actions, batch.next_observations, batch.dones[:, None], batch.rewards[:, None]
    )
    sac.set_logger(configure(None, []))
    sac.train(gradient_steps=3, batch_size=64)
    update = update_fn(pomp)
    for step in range(3):
        update(step, batch, batch.observations)

    tolerance = dict(rtol=1e-4, atol=1e-6)
    for name, value in sac.actor.state_dict().items():
        th.testing.assert_close(
            pomp.actor.state_dict()[name], value, msg=lambda m, n=name: f"actor {n}: {m}", **tolerance
        )
    for ours, theirs, label in ((pomp.critic, sac.critic, "critic"), (pomp.critic_target, sac.critic_target, "target")):
        for name, value in theirs.state_dict().items():
            th.testing.assert_close(
                _sac_critic_state(ours)[name], value, msg=lambda m, n=name, k=label: f"{k} {n}: {m}", **tolerance
            )
    # The comparison is not vacuous: the updates moved every network.
    assert not th.allclose(
        _sac_critic_state(pomp.critic)["qf1.0.weight"], _sac_critic_state(pomp.critic_target)["qf1.0.weight"]
    )
