"""
MoDAP in the RL Zoo (rl_zoo3): registration, the Optuna sampler and the default configuration.

``python -m sb3_modap.train``, ``python -m sb3_modap.enjoy`` and ``python -m sb3_modap.record_video`` are rl_zoo3's
own command lines with ``"modap"`` registered; see ``docs/zoo.md``.
"""

from __future__ import annotations

import argparse
import os
import runpy
import shutil
import sys
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import optuna
from gymnasium import spaces
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import EvalCallback

from sb3_modap.common.callbacks import attach_normalized_scores
from sb3_modap.modap import MoDAP

__all__ = [
    "ALGO",
    "ModapExperimentManager",
    "conf_file",
    "convert_modap_params",
    "default_conf_file",
    "main",
    "register",
    "sample_modap_params",
    "with_defaults",
]

#: The name MoDAP is registered under in ``rl_zoo3.ALGOS``.
ALGO = "modap"
#: ``n_init_models`` the sampler pairs with each ``n_models`` (the paper's 5 of 7 for D4RL, 10 of 15 for NeoRL).
N_INIT_MODELS = {3: 5, 5: 7, 7: 10, 10: 15}


def sample_modap_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any] | None = None
) -> dict[str, Any]:
    """
    Optuna sampler of MoDAP's main hyperparameters, in rl_zoo3's ``HYPERPARAMS_SAMPLER`` signature.

    :param trial: the Optuna trial
    :param n_actions: dimension of the action space (unused)
    :param n_envs: number of environments (unused: training is offline)
    :param additional_args: rl_zoo3's extra arguments (unused)
    :return: keyword arguments of ``MoDAP``
    """
    sampled = {
        "diversity_coef": trial.suggest_float("diversity_coef", 0.1, 10.0, log=True),
        "rollout_length": trial.suggest_categorical("rollout_length", [1, 3, 5, 10]),
        "real_ratio": trial.suggest_float("real_ratio", 0.01, 0.5, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True),
        "n_models": trial.suggest_categorical("n_models", sorted(N_INIT_MODELS)),
    }
    hyperparams = convert_modap_params(sampled)
    trial.set_user_attr("n_init_models", hyperparams["n_init_models"])
    return hyperparams


def convert_modap_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn a trial's sampled values into ``MoDAP`` keyword arguments (rl_zoo3's ``HYPERPARAMS_CONVERTER``,
    used by ``--trial-id``).

    :param sampled_params: ``trial.params`` of a trial sampled by :func:`sample_modap_params`
    :return: keyword arguments of ``MoDAP``
    """
    hyperparams = dict(sampled_params)
    if "n_models" in hyperparams:
        n_models = int(hyperparams["n_models"])
        hyperparams["n_init_models"] = N_INIT_MODELS.get(n_models, n_models + max(2, n_models // 2))
    return hyperparams


def _check_continuous_actions(env_id: str) -> None:
    """Refuse, before reading any configuration, an env whose actions MoDAP cannot learn."""
    try:
        env = gym.make(env_id)
    except Exception:  # an env that cannot be made here: rl_zoo3 reports it
        return
    space = env.action_space
    env.close()
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"MoDAP needs continuous (Box) actions, and {env_id} has {space}: use a continuous-control env "
            "(Pendulum-v1, Hopper-v5, ...) and a dataset collected on it."
        )


def _model_path_or_exit(command: str, get_model_path: Callable[..., Any]) -> Callable[..., Any]:
    """rl_zoo3's ``get_model_path``, ending the program with where it looked and a hint to train first."""
    if getattr(get_model_path, "_sb3_modap", False):
        return get_model_path

    def wrapped(exp_id: int, folder: str, algo: str, env_name: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return get_model_path(exp_id, folder, algo, env_name, *args, **kwargs)
        except (AssertionError, ValueError) as exc:
            if algo != ALGO or "rl-trained-agents" in folder:  # rl_zoo3 downloads those from the hub
                raise
            raise SystemExit(
                f"python -m sb3_modap.{command}: error: {exc}.\nNo trained MoDAP model for {env_name} under "
                f"{os.path.join(folder, algo)}: train one first (python -m sb3_modap.train --env {env_name} saves under "
                "logs/), or point -f/--folder (and --exp-id) at the folder of the run that holds it."
            ) from None

    wrapped._sb3_modap = True  # type: ignore[attr-defined]
    return wrapped


class ModapExperimentManager(ExperimentManager):
    """
    rl_zoo3's experiment manager, storing the normalised score of every MoDAP evaluation in ``evaluations.npz``
    (``normalized_results``, see :class:`~sb3_modap.common.callbacks.NormalizedScoreCallback`).

    ``normalize: True`` needs no check here: ``MoDAP`` itself refuses an env that normalises observations.
    """

    def setup_experiment(self) -> tuple[BaseAlgorithm, dict[str, Any]] | None:
        if self.algo == ALGO:
            _check_continuous_actions(self.env_name.gym_id)
        # a failed start leaves no run folder behind (it would be empty, or hold a monitor file and no model)
        existed = os.path.isdir(self.save_path)
        try:
            return super().setup_experiment()
        except BaseException:
            if not existed:
                shutil.rmtree(self.save_path, ignore_errors=True)
            raise

    def create_callbacks(self) -> None:
        super().create_callbacks()
        if self.algo == ALGO:
            for callback in self.callbacks:
                if isinstance(callback, EvalCallback):
                    attach_normalized_scores(callback)


def register() -> None:
    """Register MoDAP, its sampler and its converter with rl_zoo3 (idempotent)."""
    import rl_zoo3
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    # one dict object shared by rl_zoo3.utils, .train, .enjoy, .exp_manager and .record_video
    rl_zoo3.ALGOS[ALGO] = MoDAP
    HYPERPARAMS_SAMPLER[ALGO] = sample_modap_params
    HYPERPARAMS_CONVERTER[ALGO] = convert_modap_params


def conf_file(name: str = "modap.yml") -> Path:
    """
    The path of one of sb3-modap's zoo configurations, package data of ``sb3_modap.zoo_configs`` (found with
    ``importlib.resources``, whatever the install: regular, ``--user``, ``--target`` or editable).

    :param name: ``"modap.yml"`` (the default of ``python -m sb3_modap.train``) or ``"modap_low_data.yml"``
    :return: the path of the file
    """
    path = Path(str(resources.files("sb3_modap") / "zoo_configs" / name))
    if not path.is_file():
        raise FileNotFoundError(f"sb3-modap's zoo configuration {name} was not found at {path}; pass one with --conf-file")
    return path


def default_conf_file() -> Path:
    """
    :return: the default configuration of ``python -m sb3_modap.train``: sb3-modap's ``zoo_configs/modap.yml``
    """
    return conf_file("modap.yml")


class _QuietParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise ValueError(message)


def _given(argv: Sequence[str], *options: str) -> str | None:
    """The value of the first of ``options`` found in ``argv`` (``--opt value``, ``--opt=value`` or an unambiguous
    prefix of a long option, as argparse accepts them), ``None`` when absent."""
    parser = _QuietParser(add_help=False)
    parser.add_argument(*options, dest="value", default=None)
    try:
        known, _ = parser.parse_known_args(list(argv))
    except ValueError:  # e.g. the option without its value: rl_zoo3's own parser reports it
        return None
    return known.value


def _packaged_conf(conf: str) -> str | None:
    """The path of sb3-modap's configuration ``conf`` when it is a bare file name that does not exist here."""
    if Path(conf).exists() or Path(conf).name != conf or not conf.endswith((".yml", ".yaml")):
        return None
    try:
        return str(conf_file(conf))
    except FileNotFoundError:
        return None


def with_defaults(argv: Sequence[str], command: str) -> list[str]:
    """
    Command-line arguments with sb3-modap's defaults put in front of the user's: ``--algo modap``; for ``train``
    with ``--algo modap``, ``--conf-file`` sb3-modap's ``modap.yml``; for ``enjoy`` and ``record_video``,
    ``--folder logs`` (where ``train`` saves); for ``train`` and ``enjoy``, ``--num-threads 1`` when
    ``OMP_NUM_THREADS`` is unset. A flag the user gives wins (argparse keeps the last value).
    ``--conf-file modap_low_data.yml`` (a bare name that is not a file here) names the packaged configuration.

    :param argv: the arguments, without the program name
    :param command: ``"train"``, ``"enjoy"``, ``"record_video"``, ``"load_from_hub"`` or ``"push_to_hub"``
    :return: the arguments to parse
    """
    argv = list(argv)
    defaults: list[str] = []
    overrides: list[str] = []
    algo = _given(argv, "--algo")
    if algo is None:
        defaults += ["--algo", ALGO]
    if (algo or ALGO) != ALGO:
        return defaults + argv
    # one torch thread unless told otherwise: recurrent updates of small networks run many times faster on CPU
    if command in ("train", "enjoy") and _given(argv, "--num-threads") is None and "OMP_NUM_THREADS" not in os.environ:
        defaults += ["--num-threads", "1"]
    if command == "train":
        conf = _given(argv, "-conf", "--conf-file")
        if conf is None:
            defaults += ["--conf-file", str(default_conf_file())]
        elif (packaged := _packaged_conf(conf)) is not None:
            overrides += ["--conf-file", packaged]
    elif _given(argv, "-f", "--folder") is None:
        defaults += ["--folder", "logs"]
    return defaults + argv + overrides


def main(command: str, entry_point: Callable[[], Any] | None = None) -> None:
    """
    Run one of rl_zoo3's command lines with MoDAP registered.

    :param command: ``"train"``, ``"enjoy"``, ``"record_video"``, ``"load_from_hub"`` or ``"push_to_hub"``
    :param entry_point: the function to call (``rl_zoo3.train.train``...); ``None`` runs the ``rl_zoo3.<command>``
        module as a script (``record_video`` has no function)
    """
    register()
    if command == "train":
        import rl_zoo3.train

        rl_zoo3.train.ExperimentManager = ModapExperimentManager  # type: ignore[misc]
    else:
        import rl_zoo3.utils

        # rl_zoo3.enjoy (imported already) and rl_zoo3.record_video (run below) both take it from rl_zoo3.utils
        wrapped = _model_path_or_exit(command, rl_zoo3.utils.get_model_path)
        for name in ("rl_zoo3.utils", "rl_zoo3.enjoy"):
            if name in sys.modules:
                sys.modules[name].get_model_path = wrapped  # type: ignore[attr-defined]
    if any(arg in ("-h", "--help") for arg in sys.argv[1:]):
        argv = sys.argv[1:]
    else:
        argv = with_defaults(sys.argv[1:], command)
    sys.argv = [sys.argv[0], *argv]
    if entry_point is None:
        runpy.run_module(f"rl_zoo3.{command}", run_name="__main__", alter_sys=True)
    else:
        entry_point()
