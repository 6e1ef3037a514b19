"""
RL Zoo integration: ``python -m rl_zoo3.<script> --algo pomp`` in real subprocesses of the installed package.

Budgets are tiny (a few hundred env steps, 2-layer 32-unit nets, 3-member ensembles, 2 D3P iterations over 8
step sizes), so the whole file takes about two minutes on two cores. Nothing here uses the network: the Hub
tests replace only ``HfApi.create_repo`` / ``HfApi.snapshot_download`` / ``HfApi.upload_folder`` and
``huggingface_hub.hf_hub_download`` by a local folder (with ``HF_HUB_OFFLINE=1`` as a safety net).
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import venv
import zipfile
from argparse import Namespace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml

import sb3_pomp.zoo
from sb3_pomp import POMP
from sb3_pomp.decision_rule import DecisionSettings
from sb3_pomp.dmc import register_dm_control
from sb3_pomp.termination import never_terminates
from sb3_pomp.zoo import hub, pomp_config_path
from sb3_pomp.zoo.experiment import check_pomp_hyperparams

REPO = Path(__file__).resolve().parents[1]

#: Tiny POMP settings for every subprocess run (passed with -params, so they override pomp.yml).
TINY = [
    "learning_starts:100",
    "batch_size:32",
    "n_policy_updates:1",
    "model_train_freq:100",
    "rollout_batch_size:500",
    "n_ensemble:3",
    "n_elites:2",
    "model_hidden_sizes:(32, 32)",
    "model_max_epochs:3",
    "buffer_size:2000",
    "policy_kwargs:dict(net_arch=[32, 32])",
    "planner_kwargs:dict(n_iterations=2, n_step_sizes=8, max_improvement=20.0)",
]

#: The same as a user YAML entry for InvertedPendulum-v5 (exercises --conf-file).
USER_YAML = """
InvertedPendulum-v5:
  n_timesteps: 300
  policy: MlpPolicy
  learning_starts: 100
  batch_size: 32
  horizon: 2
  n_policy_updates: 1
  model_train_freq: 100
  n_ensemble: 3
  n_elites: 2
  model_hidden_sizes: [32, 32]
  model_max_epochs: 3
  rollout_batch_size: 500
  buffer_size: 2000
  policy_kwargs: "dict(net_arch=[32, 32])"
  planner: d3p
  planner_kwargs:
    n_iterations: 2
    n_step_sizes: 8
    max_improvement: 50.0
  callback:
    - sb3_pomp.diagnose.ModelDiagnosticsCallback:
        env_id: InvertedPendulum-v5
        eval_freq: 250
        n_episodes: 1
        horizon: 2
        log_path: diag
"""

#: Runs an rl_zoo3 module as ``__main__`` with the Hub's network calls redirected to $SB3_POMP_FAKE_HUB.
FAKE_HUB_DRIVER = """
import os, runpy, shutil, sys
from pathlib import Path

import httpx2
import huggingface_hub
from huggingface_hub import HfApi
from huggingface_hub.errors import RemoteEntryNotFoundError

HUB = Path(os.environ["SB3_POMP_FAKE_HUB"])


def create_repo(self, repo_id, **kwargs):
    (HUB / repo_id).mkdir(parents=True, exist_ok=True)
    return f"file://{HUB / repo_id}"


def snapshot_download(self, repo_id, *, local_dir=None, **kwargs):
    Path(local_dir).mkdir(parents=True, exist_ok=True)
    if (HUB / repo_id).is_dir():
        shutil.copytree(HUB / repo_id, local_dir, dirs_exist_ok=True)
    return str(local_dir)


def upload_folder(self, *, repo_id, folder_path, **kwargs):
    shutil.copytree(folder_path, HUB / repo_id, dirs_exist_ok=True)  # copy: the source is a temp dir


def hf_hub_download(repo_id, filename, **kwargs):
    path = HUB / repo_id / filename
    if not path.is_file():  # what the real call raises for a file the repo does not have
        url = f"https://huggingface.co/{repo_id}/resolve/main/{filename}"
        raise RemoteEntryNotFoundError(
            f"404 Client Error: Entry Not Found for url: {url}",
            response=httpx2.Response(404, request=httpx2.Request("GET", url)),
        )
    return str(path)


HfApi.create_repo = create_repo
HfApi.snapshot_download = snapshot_download
HfApi.upload_folder = upload_folder
huggingface_hub.hf_hub_download = hf_hub_download
module = sys.argv[1]
sys.argv = [module, *sys.argv[2:]]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
        MPLBACKEND="Agg",
        HF_HUB_OFFLINE="1",
        PYTHONWARNINGS="ignore",
    )
    env.pop("SB3_POMP_NO_ZOO_HOOK", None)
    env.update(extra)
    return env


def run(
    args: list[str], cwd: Path, python: str = sys.executable, timeout: int = 300, check: bool = True, **env: str
) -> subprocess.CompletedProcess[str]:
    """Run ``python <args>`` and return the completed process (stdout and stderr merged into ``.stdout``)."""
    proc = subprocess.run(
        [python, *args],
        cwd=cwd,
        env=_env(**env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed with {proc.returncode}:\n{proc.stdout[-6000:]}")
    return proc


def zoo(command: str, *extra: str, cwd: Path, **kwargs: object) -> subprocess.CompletedProcess[str]:
    """``python -m rl_zoo3.<command>``: ``command`` is split on spaces, ``extra`` arguments are appended as is."""
    script, *args = command.split()
    return run(["-m", f"rl_zoo3.{script}", *args, *extra], cwd, **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def can_render() -> bool:
    """Whether MuJoCo can render offscreen here (EGL); video checks are skipped otherwise."""
    probe = "import gymnasium as g; e = g.make('InvertedPendulum-v5', render_mode='rgb_array'); e.reset(); e.render()"
    return run(["-c", probe], Path.cwd(), check=False, timeout=120).returncode == 0


@pytest.fixture(scope="module")
def pendulum_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``rl_zoo3.train --algo pomp --env Pendulum-v1 -n 500`` with the plugin's pomp.yml and SAC-like flags."""
    work = tmp_path_factory.mktemp("pendulum")
    command = (
        "train --algo pomp --env Pendulum-v1 -n 500 -f logs --seed 3 --device cpu --eval-freq 250 "
        "--eval-episodes 2 --save-freq 250 -tb tb --progress -params"
    )
    proc = zoo(command, *TINY, cwd=work)
    return work, proc.stdout


@pytest.fixture(scope="module")
def pendulum_ip_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny InvertedPendulum-v5 run from a user YAML (``--conf-file``), for videos and the Hub."""
    work = tmp_path_factory.mktemp("inverted_pendulum")
    (work / "my_pomp.yml").write_text(USER_YAML)
    zoo("train --algo pomp --env InvertedPendulum-v5 -f logs --conf-file my_pomp.yml --eval-freq -1 --seed 1", cwd=work)
    return work


# ------------------------------------------------------------------------------------------- start-up hook
def test_startup_hook_is_installed_and_inert(tmp_path: Path) -> None:
    code = textwrap.dedent(
        """
        import sys
        heavy = [m for m in ("torch", "stable_baselines3", "sb3_pomp", "rl_zoo3", "numpy") if m in sys.modules]
        assert not heavy, heavy
        assert any(getattr(f, "_sb3_pomp_zoo_hook", False) for f in sys.meta_path), sys.meta_path
        print("ok")
        """
    )
    assert run(["-c", code], tmp_path).stdout.strip() == "ok"
    # The hook's own import cost at start-up (it is stdlib-only and small).
    timing = run(["-X", "importtime", "-c", "pass"], tmp_path).stdout
    line = next(line for line in timing.splitlines() if line.rstrip().endswith("sb3_pomp_zoo_hook"))
    cumulative_us = int(line.split("|")[1])
    assert cumulative_us < 15_000, line


def test_explicit_register_is_idempotent() -> None:
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    init = ExperimentManager.__init__
    sb3_pomp.zoo.register()
    sb3_pomp.zoo.register()
    assert ALGOS["pomp"] is POMP
    assert sb3_pomp.zoo.is_registered()
    assert HYPERPARAMS_SAMPLER["pomp"].__name__ == "sample_pomp_params"
    assert HYPERPARAMS_CONVERTER["pomp"].__name__ == "convert_pomp_params"
    assert ExperimentManager.__init__ is init  # patched once, not wrapped again
    assert not hasattr(ExperimentManager.__init__.__wrapped__, "__wrapped__")


# ------------------------------------------------------------------------------------------- train / enjoy
def test_zoo_resume_with_replay_buffer_restores_the_run(tmp_path: Path) -> None:
    """``--save-replay-buffer`` then ``-i <zip>``: the continued run has the real buffer, the fitted model and
    the refit schedule of the first one (rl_zoo3 restarts num_timesteps at 0; POMP's schedule does not)."""
    common = "--algo pomp --env Pendulum-v1 -f logs --device cpu --eval-freq -1 --save-replay-buffer"
    zoo(f"train {common} -n 300 --seed 5 -params", *TINY, cwd=tmp_path)
    first_dir = tmp_path / "logs" / "pomp" / "Pendulum-v1_1"
    first = POMP.load(first_dir / "Pendulum-v1.zip", device="cpu")
    assert first.model_pipeline.n_fits == 2 and first._agent_timesteps == 300  # refits at steps 101 and 201
    # -params learning_starts:0: rl_zoo3 restarts num_timesteps, so SB3 would warm up again (docs/reliability.md).
    resume = f"train {common} -n 100 --seed 6 -i {first_dir / 'Pendulum-v1.zip'} -params"
    zoo(resume, *TINY, "learning_starts:0", cwd=tmp_path)
    resumed = POMP.load(tmp_path / "logs" / "pomp" / "Pendulum-v1_2" / "Pendulum-v1.zip", device="cpu")
    assert resumed._agent_timesteps == 400 and resumed.model_pipeline.n_fits == 3  # the 3rd refit at step 301
    resumed.load_replay_buffer(tmp_path / "logs" / "pomp" / "Pendulum-v1_2" / "replay_buffer.pkl")
    assert resumed.replay_buffer.size() == 400  # 300 restored + 100 new transitions
    # The first run's transitions are the restored buffer's first 300 rows.
    first.load_replay_buffer(first_dir / "replay_buffer.pkl")
    np.testing.assert_array_equal(resumed.replay_buffer.observations[:300], first.replay_buffer.observations[:300])


def test_train_with_plugin_yaml_then_enjoy(pendulum_logs: tuple[Path, str]) -> None:
    work, out = pendulum_logs
    assert f"Loading hyperparameters from: {pomp_config_path()}" in out
    run_dir = work / "logs" / "pomp" / "Pendulum-v1_1"
    expected = "Pendulum-v1.zip best_model.zip evaluations.npz rl_model_250_steps.zip rl_model_500_steps.zip"
    for name in [*expected.split(), "0.monitor.csv"]:
        assert (run_dir / name).is_file(), name
    assert list((work / "tb" / "Pendulum-v1").glob("POMP_1/events.out.tfevents.*"))
    config = yaml.load((run_dir / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["n_policy_updates"] == 1 and config["horizon"] == 3 and config["planner"] == "d3p"
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["seed"] == 3 and args["device"] == "cpu" and args["algo"] == "pomp"

    model = POMP.load(run_dir / "Pendulum-v1.zip", device="cpu")
    assert model.num_timesteps == 500 and model._n_updates == 400
    assert model.planner == "d3p" and model.policy.planner is not None
    assert model.planner_kwargs["n_iterations"] == 2

    enjoy = zoo("enjoy --algo pomp --env Pendulum-v1 -f logs -n 200 --no-render", cwd=work).stdout
    assert "Loading logs/pomp/Pendulum-v1_1/Pendulum-v1.zip" in enjoy
    assert re.search(r"Mean reward: -?\d", enjoy), enjoy[-2000:]


def test_unknown_algo_typo_keeps_rl_zoo3_error(tmp_path: Path) -> None:
    proc = zoo("train --algo pmop --env Pendulum-v1", cwd=tmp_path, check=False)
    assert proc.returncode == 2
    assert "argument --algo: invalid choice: 'pmop'" in proc.stdout
    assert "'pomp'" in proc.stdout  # and pomp is among the choices


def test_bad_key_in_pomp_yml_names_the_key(tmp_path: Path) -> None:
    (tmp_path / "pomp.yml").write_text("Pendulum-v1:\n  n_timesteps: 100\n  policy: MlpPolicy\n  horizn: 3\n")
    proc = zoo("train --algo pomp --env Pendulum-v1 --conf-file pomp.yml", cwd=tmp_path, check=False)
    assert proc.returncode != 0
    assert "Unknown POMP hyper-parameter 'horizn' (did you mean 'horizon'?)" in proc.stdout, proc.stdout[-3000:]
    assert "pomp.yml" in proc.stdout
    assert not (tmp_path / "logs").exists()  # rejected before any env/model/log folder is made


def test_bad_params_key_and_eval_env_kwargs_in_process(tmp_path: Path) -> None:
    from rl_zoo3.exp_manager import ExperimentManager

    def manager(env_id: str, **kwargs: object) -> ExperimentManager:
        args = Namespace(env_kwargs=None)
        return ExperimentManager(args, "pomp", env_id, str(tmp_path), **kwargs)  # type: ignore[arg-type]

    with pytest.raises(ValueError, match=r"'n_policy_update' \(did you mean 'n_policy_updates'\?\)"):
        m = manager("Pendulum-v1", hyperparams={"n_policy_update": 3})
        m._preprocess_hyperparams(m.read_hyperparameters()[0])
    check_pomp_hyperparams({"horizon": 3, "planner_kwargs": {}, "n_timesteps": 1, "env_kwargs": {}}, "test")

    # YAML env_kwargs (Ant's truncated observation) reach the evaluation env and args.yml too.
    m = manager("Ant-v5")
    m._preprocess_hyperparams(m.read_hyperparameters()[0])
    assert m.env_kwargs == {"include_cfrc_ext_in_observation": False}
    assert m.eval_env_kwargs == m.env_kwargs
    assert m.args.env_kwargs == m.env_kwargs
    # Other algorithms keep rl_zoo3's behaviour (and their own default config path).
    other = ExperimentManager(Namespace(env_kwargs=None), "sac", "Pendulum-v1", str(tmp_path))
    assert other.config.endswith(os.path.join("hyperparams", "sac.yml"))
    # An env without an entry uses `default`.
    hyperparams, _ = manager("Swimmer-v5").read_hyperparameters()
    assert hyperparams["n_timesteps"] == 1e5 and hyperparams["planner"] == "d3p"


# ------------------------------------------------------------------------------------------- pomp.yml
TABLE_1 = {  # env: (steps, H, N_p, N_d, Delta_max)
    "InvertedPendulum-v5": (15_000, 4, 10, 10, 50.0),
    "Hopper-v5": (100_000, 3, 10, 10, 20.0),
    "Walker2d-v5": (100_000, 4, 10, 10, 10.0),
    "HalfCheetah-v5": (100_000, 4, 10, 10, 20.0),
    "Ant-v5": (150_000, 4, 10, 10, 20.0),
    "Humanoid-v5": (150_000, 4, 10, 10, 50.0),
}
MBPO_ROLLOUTS = {
    "InvertedPendulum-v5": 1,
    "Hopper-v5": (20_000, 150_000, 1, 15),
    "Walker2d-v5": 1,
    "HalfCheetah-v5": 1,
    "Ant-v5": (20_000, 100_000, 1, 25),
    "Humanoid-v5": (20_000, 300_000, 1, 25),
}
OBS_DIMS = {"Ant-v5": 27, "Humanoid-v5": 45}


def test_every_yaml_entry_builds_its_agent() -> None:
    from rl_zoo3.utils import get_wrapper_class

    register_dm_control()
    entries = yaml.safe_load(pomp_config_path().read_text())
    assert set(TABLE_1) | {"Pendulum-v1", "default"} <= set(entries)
    for env_id, entry in entries.items():
        check_pomp_hyperparams(entry, f"pomp.yml[{env_id}]")
        kwargs = dict(entry)
        n_timesteps = int(kwargs.pop("n_timesteps"))
        wrapper = get_wrapper_class({"env_wrapper": kwargs.pop("env_wrapper")}) if "env_wrapper" in kwargs else None
        env = gym.make("Swimmer-v5" if env_id == "default" else env_id, **kwargs.pop("env_kwargs", {}))
        env = env if wrapper is None else wrapper(env)
        model = POMP(env=env, device="cpu", **kwargs)
        assert model.policy.planner is not None
        if env_id in TABLE_1:
            steps, horizon, n_p, n_d, delta = TABLE_1[env_id]
            assert (n_timesteps, model.horizon, model.n_policy_updates) == (steps, horizon, n_p), env_id
            assert model.planner == "d3p"
            paper_d3p = {"n_iterations": n_d, "n_step_sizes": 64, "step_clip": 0.025, "max_improvement": delta}
            assert model.planner_kwargs == paper_d3p and model.decision == DecisionSettings(), env_id
            assert (model.batch_size, model.learning_rate, model.model_train_freq) == (256, 3e-4, 250), env_id
            assert (model.n_ensemble, model.n_elites) == (7, 5), env_id
            assert model.rollout_length == MBPO_ROLLOUTS[env_id], env_id
            if env_id in OBS_DIMS:
                assert model.observation_space.shape == (OBS_DIMS[env_id],), env_id
            assert model.termination_fn is not None or env_id == "HalfCheetah-v5"
        if env_id.startswith("dm_control/"):  # flattened, and the suite's rule: never terminates
            assert len(model.observation_space.shape) == 1 and model.termination_fn is never_terminates, env_id
        env.close()
        del model


def test_enjoy_style_load_does_not_allocate_buffers(tmp_path: Path) -> None:
    """rl_zoo3's enjoy/record_video/push_to_hub shrink buffer_size for their own off-policy list only: a POMP
    agent is loaded with its saved buffer_size (1M here). The real buffer is np.zeros (pages are only
    committed when written) and the model buffer is allocated on first use, so loading costs no memory."""
    env = gym.make("Humanoid-v5", **yaml.safe_load(pomp_config_path().read_text())["Humanoid-v5"]["env_kwargs"])
    POMP("MlpPolicy", env, rollout_length=(20_000, 300_000, 1, 25), device="cpu").save(tmp_path / "agent.zip")

    def rss_mb() -> float:
        status = Path("/proc/self/status")
        if not status.is_file():
            pytest.skip("needs /proc")
        return int(re.search(r"VmRSS:\s+(\d+)", status.read_text()).group(1)) / 1024  # type: ignore[union-attr]

    before = rss_mb()
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    model = POMP.load(tmp_path / "agent.zip", custom_objects=custom_objects, device="cpu", seed=0)
    assert model.buffer_size == 1_000_000 and model.replay_buffer.observations.nbytes > 100e6
    assert model.model_buffer._storage is None
    assert rss_mb() - before < 150


# ------------------------------------------------------------------------------------------- video / plots
def test_the_model_diagnostics_callback_runs_from_a_yaml_entry(pendulum_ip_logs: Path) -> None:
    """The user YAML's ``callback:`` entry: one check at 250 steps, written where the zoo ran."""
    with (pendulum_ip_logs / "diag" / "model_errors_250.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {int(r["horizon"]) for r in rows} == {1, 2} and (
        pendulum_ip_logs / "diag" / "model_errors_250.png"
    ).is_file()


def test_record_video_writes_mp4(pendulum_ip_logs: Path, can_render: bool) -> None:
    if not can_render:
        pytest.skip("no offscreen OpenGL (MUJOCO_GL=egl) here")
    zoo("record_video --algo pomp --env InvertedPendulum-v5 -f logs -n 30", cwd=pendulum_ip_logs)
    videos = list((pendulum_ip_logs / "logs" / "pomp" / "InvertedPendulum-v5_1" / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_plots_run_on_the_logs(pendulum_logs: tuple[Path, str]) -> None:
    work, _ = pendulum_logs
    out = zoo("plots.plot_train -a pomp -e Pendulum-v1 -f logs -w 1", cwd=work).stdout
    assert "Traceback" not in out
    zoo("plots.all_plots -a pomp -e Pendulum-v1 -f logs --no-display -o all_plots", cwd=work)
    assert (work / "all_plots.pkl").is_file()


# ------------------------------------------------------------------------------------------- optimize
def test_optimize_two_workers_share_one_storage(tmp_path: Path) -> None:
    import optuna

    storage = tmp_path / "study.log"
    options = (
        f"-m rl_zoo3.train --algo pomp --env Pendulum-v1 -f logs -optimize --storage {storage} "
        "--study-name pomp-pendulum --n-trials 1 --n-startup-trials 1 --n-evaluations 1 --eval-episodes 1 "
        "--pruner none --no-optim-plots -n 120"
    )
    workers = [
        subprocess.Popen(
            [sys.executable, *options.split(), "--seed", str(seed), "-params", *TINY],
            cwd=tmp_path,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (1, 2)
    ]
    outputs = [w.communicate(timeout=300)[0] for w in workers]
    for w, out in zip(workers, outputs):
        assert w.returncode == 0, out[-4000:]
    study = optuna.load_study(
        study_name="pomp-pendulum",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 2
    for trial in complete:
        searched = "horizon n_policy_updates real_ratio rollout_length planner_n_iterations planner_max_improvement"
        assert {*searched.split(), "learning_rate", "batch_size_pow", "one_minus_gamma"} <= set(trial.params)
    assert any("Number of finished trials:  2" in out for out in outputs)

    # --trial-id 0 (ignored by rl_zoo3 2.9.2 itself): the trial's values, its planner values merged into the
    # configured planner_kwargs (pomp.yml's Pendulum entry and -params), as during the search.
    from rl_zoo3.exp_manager import ExperimentManager

    custom = {"planner_kwargs": {"n_step_sizes": 8}}
    manager = ExperimentManager(
        Namespace(),
        "pomp",
        "Pendulum-v1",
        str(tmp_path),
        hyperparams=custom,
        storage=str(storage),
        study_name="pomp-pendulum",
        trial_id=0,
    )
    hyperparams, _ = manager.read_hyperparameters()
    trial = study.trials[0]
    assert hyperparams["planner_kwargs"] == {
        "n_step_sizes": 8,
        "n_iterations": trial.params["planner_n_iterations"],
        "max_improvement": trial.params["planner_max_improvement"],
    }
    assert hyperparams["batch_size"] == 2 ** trial.params["batch_size_pow"]
    assert hyperparams["horizon"] == trial.params["horizon"]


# ------------------------------------------------------------------------------------------- Hub
def test_hub_push_load_enjoy_round_trip(pendulum_ip_logs: Path, can_render: bool, tmp_path: Path) -> None:
    work = pendulum_ip_logs
    driver = tmp_path / "fake_hub_driver.py"
    driver.write_text(FAKE_HUB_DRIVER)
    fake_hub = tmp_path / "hub"
    env = dict(SB3_POMP_FAKE_HUB=str(fake_hub), TRUST_REMOTE_CODE="True")
    push_args = "--algo pomp --env InvertedPendulum-v5 -f logs -orga me -n 30".split()
    if not can_render:
        push_args.append("--no-render")
    run([str(driver), "rl_zoo3.push_to_hub", *push_args], work, **env)

    repo = fake_hub / "me" / "pomp-InvertedPendulum-v5"
    expected = (
        "pomp-InvertedPendulum-v5.zip config.yml args.yml env_kwargs.yml results.json README.md "
        "train_eval_metrics.zip pomp-InvertedPendulum-v5/policy.pth"
    )
    for name in expected.split():
        assert (repo / name).is_file(), name
    if can_render:
        assert (repo / "replay.mp4").stat().st_size > 1000
    with zipfile.ZipFile(repo / "pomp-InvertedPendulum-v5.zip") as archive:
        assert "model_pipeline.trainer.optimizer.pth" in archive.namelist()
        with archive.open("policy.pth") as f:
            state = th.load(f, map_location="cpu", weights_only=True)
    assert any(key.startswith("dynamics.") for key in state)  # the ensemble travels inside the policy
    results = json.loads((repo / "results.json").read_text())
    assert results["algorithm"] == "POMP" and results["planner"] == "d3p" and results["is_deterministic"]
    planner_kwargs = {"n_iterations": 2, "n_step_sizes": 8, "max_improvement": 50.0}
    assert results["planner_kwargs"] == planner_kwargs
    assert results["decision"] == DecisionSettings().as_dict()  # the objective, "collection" bonus included
    card = (repo / "README.md").read_text()
    assert "# **POMP** Agent playing **InvertedPendulum-v5**" in card
    assert "## POMP with the D3P planner" in card and "| `max_improvement` | 50.0 |" in card
    assert "| `decision.entropy_bonus` | collection |" in card
    assert "- pomp" in card and "- d3p" in card and "name: POMP" in card

    load_args = "rl_zoo3.load_from_hub --algo pomp --env InvertedPendulum-v5 -orga me -f downloaded".split()
    run([str(driver), *load_args], work, **env)
    loaded_dir = work / "downloaded" / "pomp" / "InvertedPendulum-v5_1"
    assert (loaded_dir / "InvertedPendulum-v5.zip").is_file()
    assert (loaded_dir / "InvertedPendulum-v5" / "config.yml").is_file()
    out = zoo("enjoy --algo pomp --env InvertedPendulum-v5 -f downloaded -n 50 --no-render", cwd=work).stdout
    assert "Episode Reward" in out

    original = POMP.load(work / "logs" / "pomp" / "InvertedPendulum-v5_1" / "InvertedPendulum-v5.zip", device="cpu")
    reloaded = POMP.load(loaded_dir / "InvertedPendulum-v5.zip", device="cpu")
    assert reloaded.planner == "d3p" and reloaded.policy.planner is not None
    env_ = gym.make("InvertedPendulum-v5")
    obs = np.stack([env_.reset(seed=s)[0] for s in range(8)])
    th.manual_seed(0)
    a, _ = original.predict(obs, deterministic=True)
    th.manual_seed(0)
    b, _ = reloaded.predict(obs, deterministic=True)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)


def test_hub_shims_are_still_needed_and_narrow(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fails when upstream fixes an incompatibility: then delete that shim from sb3_pomp/zoo/hub.py."""
    import huggingface_sb3
    import requests
    import rl_zoo3
    from huggingface_hub.errors import EntryNotFoundError, RemoteEntryNotFoundError

    zoo_dir = Path(rl_zoo3.__file__).parent
    push_module = sys.modules["huggingface_sb3.push_to_hub"]
    # 1. rl_zoo3 imports generate_metadata, huggingface_sb3 only has _generate_metadata: our shim provides it.
    imported = re.findall(r"from huggingface_sb3.push_to_hub import (.*)", (zoo_dir / "push_to_hub.py").read_text())
    assert "generate_metadata" in imported[0]
    assert getattr(push_module.generate_metadata, "_sb3_pomp_shim", False), "upstream has generate_metadata again"
    for name in ("SAC", "POMP"):
        metadata = push_module.generate_metadata(name, "Hopper-v5", 1.0, 0.5)
        expected = push_module._generate_metadata(name, "Hopper-v5", 1.0, 0.5).to_dict()
        assert isinstance(metadata, dict) and metadata["model-index"] == expected["model-index"]
        assert (metadata == expected) == (name == "SAC")  # only POMP cards get extra tags

    # 2. rl_zoo3 catches requests' HTTPError for a missing optional file; huggingface_hub no longer raises one.
    assert "except HTTPError" in (zoo_dir / "load_from_hub.py").read_text()
    assert not issubclass(RemoteEntryNotFoundError, requests.exceptions.HTTPError), "upstream fixed it"
    assert getattr(huggingface_sb3.load_from_hub, "_sb3_pomp_shim", False)
    import httpx2
    import huggingface_hub

    def missing(repo_id: str, filename: str, **kwargs: object) -> str:
        url = f"https://huggingface.co/{repo_id}/resolve/main/{filename}"
        raise RemoteEntryNotFoundError("404", response=httpx2.Response(404, request=httpx2.Request("GET", url)))

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", missing)
    monkeypatch.setenv("TRUST_REMOTE_CODE", "True")
    with pytest.raises(requests.exceptions.HTTPError) as info:
        huggingface_sb3.load_from_hub("me/repo", "vec_normalize.pkl")
    assert isinstance(info.value, EntryNotFoundError)

    # 3. The replay video calls `ffmpeg` from PATH; without one, imageio-ffmpeg's binary is used.
    with hub._ffmpeg_on_path():
        assert shutil.which("ffmpeg") is not None


# ------------------------------------------------------------------------------------------- wheel install
def test_wheel_install_in_a_fresh_venv(tmp_path: Path) -> None:
    """A normal (non-editable) install: wheel contents, start-up hook, and `--algo pomp` with the packaged YAML."""
    import importlib.util
    import sysconfig

    # Build offline with this environment's setuptools when it can make wheels itself (>= 70.1), else isolated.
    isolation = ["--no-build-isolation"]
    if importlib.util.find_spec("setuptools") is None:
        isolation = []
    else:
        import setuptools

        version = tuple(int(p) for p in re.findall(r"\d+", setuptools.__version__)[:2])
        if version < (70, 1) and importlib.util.find_spec("wheel") is None:
            isolation = []
    src = tmp_path / "src"
    skipped = ".git .venv build dist *.egg-info __pycache__ logs benchmarks tests .*_cache".split()
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*skipped))
    run(["-m", "pip", "wheel", "-q", "--no-deps", *isolation, "-w", str(tmp_path / "dist"), str(src)], tmp_path)
    wheel = next((tmp_path / "dist").glob("sb3_pomp-*.whl"))
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        record = archive.read(next(n for n in names if n.endswith(".dist-info/RECORD"))).decode()
    expected = (
        "sb3_pomp_zoo_hook.pth sb3_pomp_zoo_hook.py sb3_pomp/hyperparams/pomp.yml sb3_pomp/zoo/__init__.py "
        "sb3_pomp/zoo/sampler.py sb3_pomp/zoo/hub.py"
    )
    for name in expected.split():
        assert name in names, name
    assert "sb3_pomp_zoo_hook.pth," in record  # so that `pip uninstall` removes it

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False, symlinks=os.name != "nt")
    python = env_dir / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    purelib = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    site = Path(run(["-c", purelib], tmp_path, python=str(python)).stdout.strip())
    # Dependencies from this environment through a plain path line (its own .pth files, e.g. an editable
    # install of sb3_pomp and its hook, are NOT run), then the wheel itself.
    (site / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    run(["-m", "pip", "--python", str(python), "install", "-q", "--no-deps", "--no-index", str(wheel)], tmp_path)

    check = "import sys; assert 'torch' not in sys.modules; import sb3_pomp.zoo as z; print(z.pomp_config_path())"
    packaged_yaml = Path(run(["-c", check], tmp_path, python=str(python)).stdout.strip().splitlines()[-1])
    assert packaged_yaml == site / "sb3_pomp" / "hyperparams" / "pomp.yml"
    command = "train --algo pomp --env Pendulum-v1 -n 120 -f logs --eval-freq -1 -params"
    out = zoo(command, *TINY, cwd=tmp_path, python=str(python)).stdout
    assert f"Loading hyperparameters from: {packaged_yaml}" in out
    assert (tmp_path / "logs" / "pomp" / "Pendulum-v1_1" / "Pendulum-v1.zip").is_file()
