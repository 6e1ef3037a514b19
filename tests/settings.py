"""Settings shared by the test modules (importable: the tests folder is on sys.path under pytest)."""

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
