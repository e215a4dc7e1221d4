"""The RL Zoo integration: ``python -m sb3_modap.train|enjoy|record_video``, the configs and ``--optimize``."""

import argparse
import importlib.util
import inspect
import os
import pickle
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import rl_zoo3
import yaml
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

from sb3_modap import MoDAP
from sb3_modap.common.d4rl import MUJOCO_DATASET_NAMES, mujoco_dataset_id
from sb3_modap.common.dataset_lookup import default_dataset_id
from sb3_modap.common.embedded import EMBEDDED_DATASETS
from sb3_modap.common.termination import get_termination_fn
from sb3_modap.zoo import (
    ModapExperimentManager,
    conf_file,
    convert_modap_params,
    default_conf_file,
    register,
    sample_modap_params,
    with_defaults,
)

ROOT = Path(__file__).resolve().parents[1]
ENV_ID = "Pendulum-v1"
# Overrides that make the README's main job take seconds; -n and --eval-freq count gradient steps.
TINY = [
    "--seed",
    "0",
    "--eval-episodes",
    "1",
    "-params",
    "rollout_batch_size:256",
    "rollout_freq:50",
    "batch_size:32",
    "diversity_batch_size:64",
    "model_update_steps:2",
    "policy_kwargs:dict(net_arch=[32], gru_hidden_size=8)",
    "dynamics_kwargs:dict(net_arch=[32], max_epochs=2)",
]
# rl_zoo3's keys that do not reach the constructor
ZOO_KEYS = {"n_timesteps", "normalize", "n_envs", "env_wrapper", "callback", "frame_stack", "env_kwargs", "policy"}


def run_module(module: str, *args: str, cwd: Path, timeout: float = 300) -> str:
    """Run ``python -m module args`` in ``cwd`` (inheriting the suite's private MINARI_DATASETS_PATH) and return stdout."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    result = subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert result.returncode == 0, f"{module} {' '.join(args)} failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return result.stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> argparse.Namespace:
    """The README's main job, with tiny overrides: trains on the embedded default and saves under logs/."""
    workdir = tmp_path_factory.mktemp("zoo")
    stdout = run_module(
        "sb3_modap.train",
        *("--algo", "modap", "--env", ENV_ID, "-f", "logs", "-n", "100", "--eval-freq", "50", *TINY),
        cwd=workdir,
    )
    return argparse.Namespace(workdir=workdir, stdout=stdout, run_dir=workdir / "logs" / "modap" / f"{ENV_ID}_1")


def test_train_saves_zip_under_logs(trained):
    assert (trained.run_dir / f"{ENV_ID}.zip").is_file()
    assert (trained.run_dir / "best_model.zip").is_file()
    with open(trained.run_dir / ENV_ID / "config.yml") as file:
        config = yaml.load(file, Loader=yaml.UnsafeLoader)
    # the default conf file was used, and dynamics_kwargs reached the constructor as a dict
    assert config["dataset"] == EMBEDDED_DATASETS[ENV_ID]
    assert config["dynamics_kwargs"] == {"net_arch": [32], "max_epochs": 2}
    model = MoDAP.load(trained.run_dir / f"{ENV_ID}.zip")
    assert model.dataset_id == EMBEDDED_DATASETS[ENV_ID]
    assert model.dynamics.net_arch == [32]
    assert model.num_timesteps == 100


def test_eval_prints_normalized_score_next_to_return(trained):
    # EvalCallback dumps through model.logger, which adds eval/normalized_score next to eval/mean_reward
    rewards = [float(value) for value in re.findall(r"episode_reward=(-?[\d.]+)", trained.stdout)]
    scores = [float(value) for value in re.findall(r"\|\s+normalized_score\s+\|\s+(\S+)\s+\|", trained.stdout)]
    assert len(rewards) == len(scores) == 2, trained.stdout[-3000:]
    model = MoDAP.load(trained.run_dir / f"{ENV_ID}.zip")
    for reward, score in zip(rewards, scores, strict=True):
        assert score == pytest.approx(model.normalized_score(reward), rel=1e-2, abs=0.1)


def test_enjoy_replays_and_prints_return(trained):
    stdout = run_module(
        "sb3_modap.enjoy",
        *("--algo", "modap", "--env", ENV_ID, "-f", "logs", "--exp-id", "1", "--no-render", "-n", "200"),
        cwd=trained.workdir,
    )
    returns = [float(value) for value in re.findall(r"Episode Reward: (-?[\d.]+)", stdout)]
    assert len(returns) == 1, stdout[-2000:]
    assert -2000.0 < returns[0] <= 0.0
    assert "Mean reward" in stdout


def test_enjoy_defaults_to_modap_and_logs(trained):
    stdout = run_module(
        "sb3_modap.enjoy", "--env", ENV_ID, "--exp-id", "1", "--no-render", "-n", "10", "--load-best", cwd=trained.workdir
    )
    assert "best_model.zip" in stdout


def test_continue_training(trained):
    zip_path = trained.run_dir / f"{ENV_ID}.zip"
    run_module(
        "sb3_modap.train",
        *("--algo", "modap", "--env", ENV_ID, "-f", "logs", "-n", "60", "--eval-freq", "-1", "-i", str(zip_path), *TINY),
        cwd=trained.workdir,
    )
    assert MoDAP.load(trained.workdir / "logs" / "modap" / f"{ENV_ID}_2" / f"{ENV_ID}.zip").num_timesteps == 60


@pytest.mark.skipif(
    importlib.util.find_spec("pygame") is None or importlib.util.find_spec("moviepy") is None,
    reason="recording Pendulum-v1 needs pygame and moviepy",
)
def test_record_video(trained):
    run_module(
        "sb3_modap.record_video",
        *("--algo", "modap", "--env", ENV_ID, "-f", "logs", "--exp-id", "1", "-n", "20", "-o", "videos"),
        cwd=trained.workdir,
    )
    assert list((trained.workdir / "videos").glob("*.mp4"))


def test_optimize_with_sqlite_storage(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    run_module(
        "sb3_modap.train",
        *("--algo", "modap", "--env", ENV_ID, "-f", "logs", "-n", "60", "-optimize", "--n-trials", "2"),
        *("--n-evaluations", "1", "--storage", storage, "--study-name", "modap-test", "--sampler", "random"),
        *("--pruner", "none", "--no-optim-plots", "--verbose", "0", *TINY),
        cwd=tmp_path,
    )
    study = optuna.load_study(study_name="modap-test", storage=storage)
    assert len(study.trials) == 2
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in study.trials)
    for trial in study.trials:
        assert set(trial.params) == {"diversity_coef", "rollout_length", "real_ratio", "learning_rate", "n_models"}
        assert trial.user_attrs["n_init_models"] >= trial.params["n_models"]


def test_registration():
    register()
    assert rl_zoo3.ALGOS["modap"] is MoDAP
    assert HYPERPARAMS_SAMPLER["modap"] is sample_modap_params
    assert HYPERPARAMS_CONVERTER["modap"] is convert_modap_params


@pytest.mark.parametrize("seed", range(5))
def test_sampler(seed):
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    trial = study.ask()
    params = sample_modap_params(trial, n_actions=1, n_envs=1, additional_args={})
    assert 0.1 <= params["diversity_coef"] <= 10.0
    assert params["rollout_length"] >= 1
    assert 0.0 <= params["real_ratio"] <= 1.0
    assert 1e-5 <= params["learning_rate"] <= 1e-3
    assert 0 < params["n_models"] <= params["n_init_models"]
    assert set(params) <= set(inspect.signature(MoDAP).parameters)
    # --trial-id rebuilds the same keyword arguments from trial.params
    assert convert_modap_params(trial.params) == params


@pytest.mark.parametrize("name", ["modap.yml", "modap_low_data.yml"])
def test_configs(name):
    path = conf_file(name)
    # package data; the top-level zoo_configs/ links to the same files
    assert path == ROOT / "sb3_modap" / "zoo_configs" / name
    assert (ROOT / "zoo_configs" / name).resolve() == path.resolve()
    with open(path) as file:
        configs = yaml.safe_load(file)
    assert {ENV_ID, "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"} <= set(configs)
    constructor = set(inspect.signature(MoDAP).parameters)
    for env_id, config in configs.items():
        assert set(config) - ZOO_KEYS <= constructor, env_id
        assert config["policy"] == "MlpGruPolicy"
        assert config["normalize"] is False
        assert isinstance(config["policy_kwargs"], dict) and isinstance(config["dynamics_kwargs"], dict)
        assert 0 < config["n_models"] <= config["n_init_models"]
    assert configs[ENV_ID]["dataset"] == EMBEDDED_DATASETS[ENV_ID]
    n_models, n_init_models = (5, 7) if name == "modap.yml" else (10, 15)
    # D4RL entries: the setting measured on D4RL-quality data; low data: the paper's NeoRL algorithm
    real_ratio, actor_bc_coef, actor_average_tau = (0.5, 1.0, 0.001) if name == "modap.yml" else (0.05, 0.0, 0.0)
    for env_id in ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"):
        config = configs[env_id]
        assert (config["n_models"], config["n_init_models"]) == (n_models, n_init_models)
        assert (config["rollout_length"], config["real_ratio"], config["actor_bc_coef"]) == (5, real_ratio, actor_bc_coef)
        assert config["actor_average_tau"] == actor_average_tau
        # the paper's model steps per iteration, whether as 50,000 x 5 or as longer rollouts cut into 5-step segments
        horizon = config.get("rollout_horizon") or config["rollout_length"]
        assert config["rollout_batch_size"] * horizon == 250_000 and horizon % config["rollout_length"] == 0
        assert config["policy_kwargs"] == {"net_arch": [256, 256], "gru_hidden_size": 128}
        assert config["dynamics_kwargs"]["net_arch"] == [200] * 4
        assert int(config["n_timesteps"]) == 1_000_000
        if name == "modap.yml":
            assert config["dataset"] == f"mujoco/{env_id.split('-')[0].lower()}/medium-v0"


def test_with_defaults():
    default = str(default_conf_file())
    assert with_defaults(["--env", ENV_ID], "train") == ["--algo", "modap", "--conf-file", default, "--env", ENV_ID]
    # flags the user gives are kept, and win
    assert with_defaults(["--algo", "modap", "-conf", "my.yml"], "train") == ["--algo", "modap", "-conf", "my.yml"]
    assert with_defaults(["--conf-file=my.yml"], "train") == ["--algo", "modap", "--conf-file=my.yml"]
    # another algorithm keeps rl_zoo3's own defaults
    assert with_defaults(["--algo", "sac"], "train") == ["--algo", "sac"]
    # a bare name of a packaged config
    argv = with_defaults(["-conf", "modap_low_data.yml"], "train")
    assert argv[-2:] == ["--conf-file", str(conf_file("modap_low_data.yml"))]
    assert with_defaults(["--env", ENV_ID], "enjoy") == ["--algo", "modap", "--folder", "logs", "--env", ENV_ID]
    assert with_defaults(["-f", "runs"], "record_video") == ["--algo", "modap", "-f", "runs"]


def test_every_minari_mujoco_env_has_a_config():
    with open(conf_file("modap.yml")) as file:
        configs = yaml.safe_load(file)
    for name in MUJOCO_DATASET_NAMES:
        env_id = f"{name}-v5"
        assert configs[env_id]["dataset"] == mujoco_dataset_id(env_id) == default_dataset_id(env_id), env_id
        gym.spec(env_id)  # a real Gymnasium env
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a termination rule is known (checked against the env in test_termination)
            get_termination_fn(env_id)


def test_normalize_is_refused(tmp_path):
    # MoDAP's own check of the env (VecNormalize normalising observations): no zoo-specific patch
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "sb3_modap.train", "--env", ENV_ID, "-n", "10", "-params", "normalize:True"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode != 0
    assert "VecNormalize with norm_obs=True" in result.stderr
    assert not hasattr(ModapExperimentManager, "_preprocess_normalization") or (
        ModapExperimentManager._preprocess_normalization is ExperimentManager._preprocess_normalization
    )


def test_evaluations_hold_normalized_scores(trained):
    with np.load(trained.run_dir / "evaluations.npz") as file:
        results, scores = file["results"], file["normalized_results"]
    model = MoDAP.load(trained.run_dir / f"{ENV_ID}.zip")
    assert results.shape == scores.shape == (2, 1)
    np.testing.assert_allclose(scores, model.normalized_score(results))


@pytest.mark.parametrize("key", ["results", "normalized_results"])
def test_all_plots_reads_modap_logs(trained, key):
    # rl_zoo3's plots, in returns or in normalised units, over two runs (the run's log twice: rl_zoo3's table needs
    # more than one value when there is one evaluation episode)
    for run in (1, 2):
        run_dir = trained.workdir / "plots" / "modap" / f"{ENV_ID}_{run}"
        run_dir.mkdir(parents=True, exist_ok=True)
        shutil.copy(trained.run_dir / "evaluations.npz", run_dir)
    output = trained.workdir / f"plots_{key}"
    run_module(
        "rl_zoo3.plots.all_plots",
        *("-a", "modap", "-e", ENV_ID, "-f", "plots", "-k", key, "--no-display", "-o", str(output), "--no-million"),
        cwd=trained.workdir,
    )
    with open(f"{output}.pkl", "rb") as file:
        results = pickle.load(file)
    curve = results[ENV_ID]["MODAP-plots"]
    with np.load(trained.run_dir / "evaluations.npz") as file:
        np.testing.assert_allclose(curve["mean"], file[key].mean(axis=1))
    assert curve["timesteps"].tolist() == [50, 100]


@pytest.mark.slow
def test_configs_found_in_a_target_install(tmp_path):
    # a regular (non-editable) install into a folder: the configurations come as package data. Built from a copy of
    # the sources, so that setuptools' build/ folder is not left in the checkout.
    source = tmp_path / "src"
    files = ("setup.cfg", "pyproject.toml", "README.md", "sb3_modap", "zoo_configs")
    for name in files:
        if (ROOT / name).is_dir() and not (ROOT / name).is_symlink():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(ROOT / name, source / name, follow_symlinks=False)
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--target", str(tmp_path / "site"),
         "--quiet", str(source)],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    code = "from sb3_modap.zoo import conf_file; print(conf_file('modap.yml')); print(conf_file('modap_low_data.yml'))"
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "site"))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, check=True)
    paths = out.stdout.split()
    assert all(Path(path).is_file() and path.startswith(str(tmp_path / "site")) for path in paths), out.stdout
