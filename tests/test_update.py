"""The one POMP update function (:func:`pomp_update`, run eagerly here): the compiled whole update's Adam step and
gradient clipping equal torch's, and its update with those steps equals its update with the optimisers' own."""

import pytest
import torch as th
from settings import assert_close_states, critic_batches, update_fn, updates_from_one_state

from sb3_pomp import POMP
from sb3_pomp.pomp.adam import AdamSettings, AdamTensors, adam_step_
from sb3_pomp.pomp.arguments import update_settings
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
