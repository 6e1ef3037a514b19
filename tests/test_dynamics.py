"""The probabilistic ensemble and its trainer: fitting, noise level, elites, batched vs per-member, random elites."""

import pytest
import torch as th
from settings import predict_members

from sb3_pomp import POMP
from sb3_pomp.dynamics import EnsembleLinear, ProbabilisticEnsemble
from sb3_pomp.model_settings import ModelSettings
from sb3_pomp.model_trainer import EnsembleTrainer, bootstrap_rows, epoch_order, gaussian_nll
from sb3_pomp.planned_files import ensemble_config


def _toy_data(n: int, noise: float, seed: int = 0):
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, 3, generator=g)
    act = th.rand(n, 1, generator=g) * 2 - 1
    delta = th.stack([th.sin(obs[:, 0]) * act[:, 0], 0.3 * obs[:, 1] ** 2, th.tanh(obs[:, 2])], 1)
    rew = obs[:, 0] * act[:, 0]
    next_obs = obs + delta + noise * th.randn(delta.shape, generator=g)
    rew = rew + noise * th.randn(rew.shape, generator=g)
    return obs, act, rew, next_obs, delta


@pytest.fixture(scope="module")
def fitted():
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=5, n_elites=3, hidden_sizes=(64, 64))
    obs, act, rew, next_obs, _ = _toy_data(4000, noise=0.05)
    info = EnsembleTrainer(model).fit(obs, act, rew, next_obs)
    return model, info


def test_fits_nonlinear_function_and_noise(fitted):
    model, info = fitted
    assert model.is_fitted and info.improved and info.epochs > 5
    obs, act, _, _, delta = _toy_data(1000, noise=0.0, seed=1)
    next_obs, reward = model.step_elite_mean(obs, act)
    # Noise variance is 0.0025: the mean prediction must be well below that on clean targets.
    assert ((next_obs - obs - delta) ** 2).mean() < 0.01
    assert ((reward - obs[:, 0] * act[:, 0]) ** 2).mean() < 0.01
    # The predicted standard deviation recovers the noise level (0.05) within a factor of 2.
    _, _, logvar = predict_members(model, obs, act)
    std = (th.exp(0.5 * logvar) * model.target_std).mean(dim=(0, 1))
    assert ((std > 0.025) & (std < 0.1)).all(), std


def test_elites_are_best_holdout_members(fitted):
    model, info = fitted
    mse = th.tensor(info.holdout_mse_per_member)
    assert sorted(info.elites) == sorted(th.argsort(mse)[: model.n_elites].tolist())
    assert model.elites.tolist() == info.elites
    assert info.n_holdout == 800 and info.n_train == 3200


def test_holdout_is_capped():
    model = ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1, hidden_sizes=(8,))
    obs, act, rew, next_obs, _ = _toy_data(1000, noise=0.05)
    info = EnsembleTrainer(model, max_holdout=100, max_epochs=1).fit(obs, act, rew, next_obs)
    assert info.n_holdout == 100 and info.epochs == 1


def test_batched_equals_per_member(fitted):
    model, _ = fitted
    obs, act, *_ = _toy_data(64, noise=0.0, seed=2)
    all_next, all_rew, _ = predict_members(model, obs, act)
    for m in range(model.n_members):
        next_obs, rew, _ = predict_members(model, obs, act, th.tensor([m]))
        th.testing.assert_close(next_obs[0], all_next[m], rtol=1e-5, atol=1e-5)
        th.testing.assert_close(rew[0], all_rew[m], rtol=1e-5, atol=1e-5)
    elite_next, elite_rew = model.step_elite_mean(obs, act)
    th.testing.assert_close(elite_next, all_next[model.elites].mean(0), rtol=1e-5, atol=1e-5)
    with model.frozen_elites():
        frozen_next, _ = model.step_elite_mean(obs, act)
    th.testing.assert_close(frozen_next, elite_next)


def test_ensemble_linear_matches_loop():
    layer = EnsembleLinear(4, 5, 3)
    x = th.randn(4, 7, 5)
    out = layer(x)
    for m in range(4):
        th.testing.assert_close(out[m], x[m] @ layer.weight[m] + layer.bias[m])
    th.testing.assert_close(layer(x[[2, 0]], th.tensor([2, 0])), out[[2, 0]])


def test_random_elite_uses_one_elite_per_sample_uniformly(fitted):
    model, _ = fitted
    obs, act, *_ = _toy_data(300, noise=0.0, seed=3)
    all_next, _, _ = predict_members(model, obs, act)
    counts = th.zeros(model.n_members)
    for _ in range(30):
        next_obs, _ = model.step_random_elite(obs, act, sample=False)
        match = ((all_next - next_obs.unsqueeze(0)).abs().amax(-1) < 1e-5).float()  # [E, N]
        assert (match.sum(0) >= 1).all()
        counts += match.argmax(0).bincount(minlength=model.n_members)
    assert set(th.nonzero(counts).flatten().tolist()) == set(model.elites.tolist())
    frac = counts[model.elites] / counts.sum()
    assert (frac - 1 / model.n_elites).abs().max() < 0.03


def test_frozen_elites_give_no_model_gradient(fitted):
    model, _ = fitted
    obs, act, *_ = _toy_data(32, noise=0.0, seed=4)
    act = act.clone().requires_grad_(True)
    model.zero_grad(set_to_none=True)
    with model.frozen_elites():
        _, rew = model.step_random_elite(obs, act)
        rew.sum().backward()
    assert act.grad is not None and act.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())


def test_non_finite_data_is_dropped_and_bad_fit_keeps_previous_model():
    model = ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1, hidden_sizes=(8,))
    trainer = EnsembleTrainer(model, max_epochs=2)
    obs, act, rew, next_obs, _ = _toy_data(500, noise=0.05)
    rew[:10] = float("nan")
    info = trainer.fit(obs, act, rew, next_obs)
    assert info.improved and info.n_train + info.n_holdout == 490
    before = {k: v.clone() for k, v in model.state_dict().items()}
    info = trainer.fit(obs[:1], act[:1], rew[-1:], next_obs[:1])
    assert not info.improved and "not enough" in info.message
    for k, v in model.state_dict().items():
        th.testing.assert_close(v, before[k])


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_elites"):
        ProbabilisticEnsemble(3, 1, n_members=2, n_elites=3)
    model = ProbabilisticEnsemble(3, 1, hidden_sizes=(8, 8))
    with pytest.raises(ValueError, match=r"weight_decays needs one value per layer \(3 for hidden_sizes=\(8, 8\)\)"):
        EnsembleTrainer(model, weight_decays=(0.1,))
    with pytest.raises(ValueError, match="holdout_ratio"):
        EnsembleTrainer(model, holdout_ratio=1.0)
    assert EnsembleTrainer(model).weight_decays == pytest.approx((2.5e-5, 6.25e-5, 1e-4))
    assert EnsembleTrainer(ProbabilisticEnsemble(3, 1)).weight_decays == (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)


def _fit_small_deterministic(holdout_metric: str | None):
    """A fresh ensemble fitted on 500 near-deterministic transitions (MuJoCo-like), as at the first refit of a
    short run; ``None``: the trainer's default stopping rule."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=5, n_elites=3, hidden_sizes=(64, 64))
    obs, act, rew, next_obs, _ = _toy_data(500, noise=0.002)
    kwargs = {} if holdout_metric is None else {"holdout_metric": holdout_metric}
    info = EnsembleTrainer(model, **kwargs).fit(obs, act, rew, next_obs, generator=th.Generator().manual_seed(0))
    return model, info


def test_default_stopping_rule_scores_the_holdout_by_nll_and_trains_the_variance_on_small_data():
    """With epochs of two minibatches, MBPO's MSE-scored rule stops when the mean is learnt and the predicted
    variance (which the model rollouts sample from) is not: the InvertedPendulum demo stopped learning under it
    (docs/results.md). The default rule scores the NLL: it trains on and ends with a far better holdout NLL."""
    default_model, default = _fit_small_deterministic(None)
    _, mbpo = _fit_small_deterministic("mse")
    assert EnsembleTrainer(default_model).holdout_metric == "nll"
    assert default.epochs > mbpo.epochs
    assert default.holdout_loss < mbpo.holdout_loss - 2.0, (default.holdout_loss, mbpo.holdout_loss)
    with pytest.raises(ValueError, match="holdout_metric must be one of"):
        EnsembleTrainer(default_model, holdout_metric="mae")


def test_model_settings_build_the_ensemble_and_trainer_and_refuse_unknown_names():
    settings = ModelSettings().replace(
        dict(n_members=3, n_elites=2, hidden_sizes=[8], activation_fn=th.nn.ReLU, max_epochs=2, learning_rate=0.1)
    )
    ensemble = settings.ensemble(4, 2)
    assert (ensemble.n_members, ensemble.hidden_sizes, type(ensemble.activation)) == (3, (8,), th.nn.ReLU)
    trainer = settings.trainer(ensemble)
    assert trainer.ensemble is ensemble and (trainer.max_epochs, trainer.learning_rate) == (2, 0.1)
    with pytest.raises(ValueError, match=r"Unknown model argument\(s\) \['lr', 'n_member'\]\. Valid keys: n_members,"):
        ModelSettings().replace(dict(lr=0.1, n_member=3, n_elites=2))
    with pytest.raises(ValueError, match=r"n_elites must be in \[1, n_members=3\]"):
        ModelSettings(n_members=3, n_elites=4)


def test_bootstrap_orders_are_each_members_resample_reshuffled_every_epoch():
    """MBPO's bootstrap: each member's rows are drawn with replacement once per fit (they differ between members
    and repeat rows), and every epoch presents exactly that multiset in a new order; without it an epoch is a
    permutation of the whole split per member."""
    g = th.Generator().manual_seed(0)
    plain = epoch_order(3, 500, g)
    assert (plain.sort(dim=1).values == th.arange(500)).all()
    rows = bootstrap_rows(3, 500, g)
    assert rows.shape == (3, 500) and rows.min() >= 0 and rows.max() < 500
    distinct = [len(set(member.tolist())) for member in rows]
    assert all(250 < d < 380 for d in distinct), distinct  # about 1 - 1/e = 63% of 500 rows
    assert not th.equal(rows[0], rows[1])
    first, second = epoch_order(3, 500, g, rows), epoch_order(3, 500, g, rows)
    assert (first.sort(dim=1).values == rows.sort(dim=1).values).all()
    assert (second.sort(dim=1).values == rows.sort(dim=1).values).all() and not th.equal(first, second)


def _members_spread(bootstrap: bool, seed: int) -> float:
    """The members' disagreement (std of their mean predictions) off the data after a fit on 300 transitions."""
    th.manual_seed(seed)
    model = ProbabilisticEnsemble(3, 1, n_members=5, n_elites=3, hidden_sizes=(64, 64))
    obs, act, rew, next_obs, _ = _toy_data(300, noise=0.05)
    info = EnsembleTrainer(model, bootstrap=bootstrap).fit(
        obs, act, rew, next_obs, generator=th.Generator().manual_seed(seed)
    )
    assert info.improved
    with th.no_grad():
        mean, _, _ = predict_members(model, *_toy_data(1000, noise=0.0, seed=7)[:2])
    return float(mean.std(dim=0).mean())


def test_bootstrapped_members_disagree_more_and_the_setting_reaches_the_trainer():
    """Trained on their own resamples, the members differ more off the data (the spread the random-elite rollouts
    sample from); the setting goes from ``ModelSettings`` / ``model_kwargs`` to the trainer and its saved config."""
    plain = sum(_members_spread(False, seed) for seed in range(3)) / 3
    boot = sum(_members_spread(True, seed) for seed in range(3)) / 3
    assert boot > 1.2 * plain, (boot, plain)
    trainer = ModelSettings(bootstrap=True).trainer(ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1))
    assert trainer.bootstrap and trainer.config()["bootstrap"] is True
    assert EnsembleTrainer(ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1)).bootstrap is False
    # The flat refit draws its minibatches from each member's resample.
    flat = EnsembleTrainer(
        ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1, hidden_sizes=(8,)), steps_per_fit=20, bootstrap=True
    )
    data = _toy_data(400, noise=0.05)[:4]
    flat.fit(*data, generator=th.Generator().manual_seed(0))
    refit = flat.fit(*data, generator=th.Generator().manual_seed(1))
    assert refit.improved and refit.gradient_steps == 20


def _fit_scaled(standardize_targets: bool) -> tuple[ProbabilisticEnsemble, float, float]:
    """A fit on toy data whose reward is 100 times larger than the state deltas: the model, its holdout MSE and
    the raw mean squared error of its elites' mean predictions of ``[reward, delta_obs]`` on fresh data."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(
        3, 1, n_members=3, n_elites=2, hidden_sizes=(64, 64), standardize_targets=standardize_targets
    )
    obs, act, rew, next_obs, _ = _toy_data(2000, noise=0.05)
    info = EnsembleTrainer(model).fit(obs, act, 100 * rew, next_obs, generator=th.Generator().manual_seed(0))
    assert info.improved
    obs, act, rew, next_obs, _ = _toy_data(2000, noise=0.05, seed=5)
    with th.no_grad():
        next_mean, reward_mean, _ = predict_members(model, obs, act, model.elites)
    mean = th.cat([reward_mean.unsqueeze(-1), next_mean - obs], dim=-1)
    target = th.cat([100 * rew[:, None], next_obs - obs], dim=1)
    return model, info.holdout_mse, float(((mean - target) ** 2).mean())


def test_raw_targets_keep_identity_statistics_and_score_the_holdout_in_raw_units():
    """MBPO's raw model targets (``standardize_targets=False``): the fit leaves the target statistics at 0 and 1, the
    holdout MSE (the elites' and MBPO's snapshot score) is in env units, where the large reward dominates it, and
    the setting goes from ``ModelSettings`` / ``model_kwargs`` to the ensemble and into PlannedAgent's files."""
    raw, raw_holdout, raw_error = _fit_scaled(False)
    assert th.equal(raw.target_mean, th.zeros(4)) and th.equal(raw.target_std, th.ones(4))
    assert raw_error < 0.05 * float((100 * _toy_data(2000, noise=0.05, seed=5)[2]).var())  # it learned the reward
    assert 0.5 < raw_holdout / raw_error < 2.0  # the holdout MSE is the raw error
    standardised, std_holdout, std_error = _fit_scaled(True)
    assert standardised.target_std[0] > 50 and std_error < 0.05 * float((100 * _toy_data(2000, 0.05, 5)[2]).var())
    assert std_holdout < 0.05 * raw_holdout  # in standardised units every dimension weighs alike
    assert ModelSettings(standardize_targets=False).ensemble(3, 1).standardize_targets is False
    assert ProbabilisticEnsemble(3, 1).standardize_targets is True
    assert ensemble_config(raw)["standardize_targets"] is False


def test_raw_targets_through_pomps_model_kwargs_survive_save_and_load(tmp_path):
    model = POMP("MlpPolicy", "InvertedPendulum-v5", model_kwargs={"standardize_targets": False}, planner=None)
    assert model.dynamics.standardize_targets is False
    model.save(tmp_path / "raw")
    assert POMP.load(tmp_path / "raw").dynamics.standardize_targets is False
    assert POMP("MlpPolicy", "InvertedPendulum-v5", planner=None).dynamics.standardize_targets is True


def test_model_settings_defaults_are_the_constructors_defaults():
    """One source of the model's defaults for POMP and PlannedAgent: the settings equal what the ensemble and the
    trainer take by default (a default changed in one place and not the other fails here)."""
    ensemble, settings = ProbabilisticEnsemble(3, 1), ModelSettings()
    assert (settings.n_members, settings.n_elites, settings.hidden_sizes) == (
        ensemble.n_members,
        ensemble.n_elites,
        tuple(ensemble.hidden_sizes),
    )
    assert settings.trainer(ensemble).config() == EnsembleTrainer(ensemble).config()


def test_the_model_has_no_optimiser_and_a_new_trainer_refits_a_fitted_model():
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=3, n_elites=2, hidden_sizes=(16,))
    assert not hasattr(model, "optimizer") and not hasattr(model, "fit")
    assert not any(isinstance(v, th.optim.Optimizer) for v in vars(model).values())
    obs, act, rew, next_obs, _ = _toy_data(600, noise=0.05)
    assert EnsembleTrainer(model).fit(obs, act, rew, next_obs).improved and model.n_fits.item() == 1
    # A second trainer attached to the fitted model (a fresh Adam) trains on from the fitted weights: one epoch
    # of it is far better than one epoch of the same trainer settings on a fresh model.
    data = (obs[:400], act[:400], rew[:400], next_obs[:400])
    second = EnsembleTrainer(model, learning_rate=3e-3, max_epochs=1)
    assert second.ensemble is model and not second.optimizer.state
    info = second.fit(*data, generator=th.Generator().manual_seed(0))
    assert info.improved and info.epochs == 1 and info.n_train + info.n_holdout == 400
    assert model.n_fits.item() == 2 and model.elites.tolist() == info.elites
    assert len(second.optimizer.state) == len(list(model.parameters()))
    fresh = ProbabilisticEnsemble(3, 1, n_members=3, n_elites=2, hidden_sizes=(16,))
    scratch = EnsembleTrainer(fresh, learning_rate=3e-3, max_epochs=1).fit(
        *data, generator=th.Generator().manual_seed(0)
    )
    assert info.holdout_mse < 0.5 * scratch.holdout_mse, (info.holdout_mse, scratch.holdout_mse)


def test_weight_decay_gradient_equals_the_l2_term_gradient():
    """Fit adds ``wd_l W_l`` to the weight gradients after backward: the gradient of ``sum wd_l / 2 ||W_l||^2``."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=3, n_elites=2, hidden_sizes=(16, 16))
    trainer = EnsembleTrainer(model, weight_decays=(0.1, 0.2, 0.3))
    obs, act, rew, next_obs, _ = _toy_data(64, noise=0.05)
    x = th.cat([obs, act], dim=1).expand(3, -1, -1)
    target = th.cat([rew[:, None], next_obs - obs], dim=1)

    def grads(l2_in_graph: bool) -> list[th.Tensor]:
        model.zero_grad(set_to_none=True)
        mean, logvar = model(x)
        loss = gaussian_nll(mean, logvar, target).sum()
        if l2_in_graph:
            layers = [*model.hidden_layers, model.output_layer]
            loss = loss + sum(0.5 * wd * layer.weight.pow(2).sum() for wd, layer in zip(trainer.weight_decays, layers))
        loss.backward()
        if not l2_in_graph:
            trainer.add_weight_decay_grads()
        return [p.grad.clone() for p in model.parameters() if p.grad is not None]

    for reference, fused in zip(grads(True), grads(False)):
        th.testing.assert_close(fused, reference)
    weights = [layer.weight.detach() for layer in [*model.hidden_layers, model.output_layer]]
    expected = sum(0.5 * wd * w.pow(2).sum() for wd, w in zip(trainer.weight_decays, weights))
    th.testing.assert_close(trainer.weight_decay_loss(), expected)


def test_flat_refit_takes_the_same_steps_at_every_buffer_size_and_learns():
    """``steps_per_fit``: the first fit uses MBPO's epochs; refits of the fitted model take exactly the budget of
    gradient steps whatever the data size, keep each member's best holdout snapshot and improve the model."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=3, n_elites=2, hidden_sizes=(32, 32))
    trainer = EnsembleTrainer(model, steps_per_fit=120, holdout_every=40, max_epochs=2, max_epochs_since_update=99)
    obs, act, rew, next_obs, _ = _toy_data(5000, noise=0.05)
    first = trainer.fit(obs[:600], act[:600], rew[:600], next_obs[:600])
    n_train = first.n_train
    assert first.epochs == 2 and first.gradient_steps == 2 * -(-n_train // 256)  # MBPO's rule, capped at 2
    small = trainer.fit(obs[:600], act[:600], rew[:600], next_obs[:600])
    large = trainer.fit(obs, act, rew, next_obs)
    assert small.improved and large.improved
    assert small.gradient_steps == large.gradient_steps == 120
    assert large.epochs == -(-120 * 256 // large.n_train) and small.epochs == -(-120 * 256 // small.n_train)
    # The refits trained on: the same data, scored on the same clean held-out points, is predicted better.
    obs_t, act_t, _, _, delta_t = _toy_data(1000, noise=0.0, seed=1)

    @th.no_grad()
    def error() -> float:
        predicted, _ = model.step_elite_mean(obs_t, act_t)
        return float(((predicted - obs_t - delta_t) ** 2).mean())

    before = error()
    for _ in range(3):
        trainer.fit(obs, act, rew, next_obs)
    assert error() < 0.7 * before, (error(), before)


def test_flat_refit_stops_early_without_holdout_progress_and_keeps_the_best_snapshot():
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1, hidden_sizes=(16,))
    obs, act, rew, next_obs, _ = _toy_data(800, noise=0.05)
    EnsembleTrainer(model).fit(obs, act, rew, next_obs)  # converged under MBPO's rule
    # A tiny learning rate cannot improve the converged model by 1% per check: patience 2 stops after 2 checks.
    trainer = EnsembleTrainer(
        model, learning_rate=1e-7, steps_per_fit=1000, holdout_every=10, max_epochs_since_update=2
    )
    info = trainer.fit(obs, act, rew, next_obs)
    assert info.improved and info.gradient_steps == 20


def test_flat_refit_arguments_are_checked():
    model = ProbabilisticEnsemble(3, 1, hidden_sizes=(8,))
    with pytest.raises(ValueError, match=r"steps_per_fit must be >= 1 or None \(MBPO's epoch rule\), got 0"):
        EnsembleTrainer(model, steps_per_fit=0)
    with pytest.raises(ValueError, match="holdout_every must be >= 1"):
        EnsembleTrainer(model, steps_per_fit=10, holdout_every=0)
    with pytest.raises(ValueError, match="max_epochs must be >= 1 or None"):
        EnsembleTrainer(model, max_epochs=0)
    assert EnsembleTrainer(model, steps_per_fit=10).config()["steps_per_fit"] == 10


def test_flat_refit_keeps_improvements_below_mbpos_threshold():
    """A flat refit starts from the pre-refit holdout loss and keeps every gain, even those below MBPO's
    threshold, so many small refits add up (MBPO's rule instead always keeps a refit's first epoch:
    tests/test_model_data.py)."""
    th.manual_seed(0)
    model = ProbabilisticEnsemble(3, 1, n_members=2, n_elites=1, hidden_sizes=(16,))
    obs, act, rew, next_obs, _ = _toy_data(800, noise=0.05)
    EnsembleTrainer(model, max_epochs=3).fit(obs, act, rew, next_obs)
    before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("hidden")}
    strict = dict(improvement_threshold=10.0, max_epochs_since_update=99)  # no gain is ever "progress"
    flat = EnsembleTrainer(model, steps_per_fit=40, holdout_every=20, **strict)
    first = flat.fit(obs, act, rew, next_obs, generator=th.Generator().manual_seed(1))
    for _ in range(3):
        last = flat.fit(obs, act, rew, next_obs, generator=th.Generator().manual_seed(1))  # same split
    assert any(not th.equal(model.state_dict()[k], v) for k, v in before.items())
    assert last.holdout_mse < first.holdout_mse
