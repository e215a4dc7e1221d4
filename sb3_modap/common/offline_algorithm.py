"""The offline training loop: an ``OffPolicyAlgorithm`` that trains on a Minari dataset and never steps its env."""

from __future__ import annotations

import io
import pathlib
import time
import warnings
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

import gymnasium as gym
import minari
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecNormalize

from sb3_modap.common.checks import as_int
from sb3_modap.common.data import (
    DatasetError,
    OfflineData,
    d4rl_score,
    default_dataset_id,
    load_offline_data,
    make_env_from_dataset,
    resolve_dataset,
)
from sb3_modap.common.env_ids import env_id_of, env_spec_of

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")


class NormalizedScoreLogger(Logger):
    """
    SB3 logger that adds ``eval/normalized_score`` next to ``eval/mean_reward`` whenever an evaluation is dumped.

    :param base: the logger to write through (its outputs and level are kept)
    :param normalized_score: maps a return to the normalised score (``None`` without reference scores); read at
        every dump, so a dataset attached later is used
    """

    def __init__(self, base: Logger, normalized_score: Callable[[float], Any]):
        super().__init__(base.dir, base.output_formats)
        self.level = base.level
        self.normalized_score = normalized_score

    def dump(self, step: int = 0) -> None:
        if "eval/mean_reward" in self.name_to_value and "eval/normalized_score" not in self.name_to_value:
            score = self.normalized_score(self.name_to_value["eval/mean_reward"])
            if score is not None:
                self.record("eval/normalized_score", float(score))
        super().dump(step)


class GradientStepProgressBar(ProgressBarCallback):
    """Progress over gradient steps: one per call, whatever the env (possibly none)."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True


def check_offline_env(env: GymEnv | str | None) -> None:
    """
    Refuse envs an offline continuous-control algorithm cannot serve: discrete actions, normalised observations.

    :param env: the env, its id, or ``None``
    """
    if env is None:
        return
    if isinstance(env, VecNormalize) and env.norm_obs:
        raise ValueError(
            "The env normalises observations (VecNormalize with norm_obs=True) but the dataset holds raw ones: "
            "the policy would act on observations it never saw. Use VecNormalize(..., norm_obs=False) or no VecNormalize."
        )
    if isinstance(env, str):
        try:
            space = gym.spec(env).make().action_space
        except Exception as exc:
            raise ValueError(f"Could not make env {env!r}: {exc}") from exc
    else:
        space = env.action_space
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"This algorithm needs a continuous (Box) action space, the env has {space}. "
            "Discrete actions are not supported: use a continuous-control env."
        )


class OfflineAlgorithm(OffPolicyAlgorithm):
    """
    Base class of the offline algorithms: trains on a Minari dataset, counting policy gradient steps.

    It attaches and validates the dataset (once), runs the offline ``learn`` loop in iterations of
    :attr:`iteration_length` gradient steps with a hook at each iteration's start and end, logs the normalised
    score next to every evaluation, and saves/loads without the data. Subclasses implement ``_setup_model``,
    ``train``, :meth:`_on_learn_start`, :meth:`_on_iteration_start` and :meth:`_on_iteration_end`.

    :param policy: the policy model to use
    :param env: the environment (spaces and evaluation only), a Gymnasium id, or ``None`` to recover it from the dataset
    :param dataset: a Minari dataset id or ``minari.MinariDataset``; ``None`` uses the env's default dataset
    :param learning_rate: learning rate (or a schedule)
    :param batch_size: minibatch size
    :param tau: soft update coefficient of the target networks
    :param gamma: discount factor
    :param policy_kwargs: keyword arguments of the policy
    :param stats_window_size: SB3's episode-statistics window (unused: offline training runs no episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the pseudo-random generators
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``
    :param load_dataset: resolve and attach ``dataset`` now (``False`` when SB3's ``load`` rebuilds the object)
    :param supported_action_spaces: the action spaces the algorithm supports
    """

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str | None,
        dataset: str | minari.MinariDataset | None,
        learning_rate: float | Schedule,
        batch_size: int,
        tau: float,
        gamma: float,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        load_dataset: bool = True,
        supported_action_spaces: tuple[type[spaces.Space], ...] = (spaces.Box,),
    ):
        minari_dataset = None
        if load_dataset:
            check_offline_env(env)
            if dataset is None:
                given_id = env_id_of(env)
                default = default_dataset_id(given_id) if given_id is not None else None
                if default is None:
                    raise DatasetError(
                        f"There is no default dataset for env {given_id!r}: pass `dataset=` (a Minari dataset id or "
                        "minari.MinariDataset); `python -m sb3_modap.collect` makes one from any Gymnasium env."
                    )
                dataset = default
            minari_dataset = resolve_dataset(dataset)
            if env is None:
                env = make_env_from_dataset(minari_dataset)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size=1,
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=supported_action_spaces,
        )
        # the spec (kwargs included) picks env-specific rules, also after loading without env
        self.env_spec = env_spec_of(self.env)
        self.env_id = env_id_of(self.env) or env_id_of(env)
        self.offline_data: OfflineData | None = None
        self.dataset_id: str | None = None
        self.ref_scores: tuple[float | None, float | None] = (None, None)
        self._iteration = 0
        self._iteration_start_step: int | None = None
        if minari_dataset is not None:
            self.set_dataset(minari_dataset)

    # ------------------------------------------------------------------ data
    @property
    def iteration_length(self) -> int:
        """Policy gradient steps per iteration."""
        raise NotImplementedError

    def set_dataset(self, dataset: str | minari.MinariDataset) -> None:
        """
        Use ``dataset`` for the next ``learn()``: resolved, checked against the model's spaces and loaded, once.

        :param dataset: a Minari dataset id or ``minari.MinariDataset``
        """
        minari_dataset = resolve_dataset(dataset)
        assert self.observation_space is not None and self.action_space is not None
        self.offline_data = load_offline_data(minari_dataset, self.observation_space, self.action_space)
        data_env_id = self.offline_data.metadata.get("env_id")
        if data_env_id is not None and self.env_id is not None and data_env_id != self.env_id:
            warnings.warn(
                f"Dataset '{self.offline_data.dataset_id}' was collected on {data_env_id}, the env is {self.env_id}: "
                "their spaces match, but the dynamics, rewards and reference scores may not."
            )
        self.dataset_id = self.offline_data.dataset_id
        self.ref_scores = (self.offline_data.ref_min_score, self.offline_data.ref_max_score)
        self.env_id = self.env_id or data_env_id
        self._on_dataset_change()

    def _on_dataset_change(self) -> None:
        """Called after :meth:`set_dataset`: drop whatever was built from the previous data."""

    def normalized_score(self, returns: Any) -> Any:
        """D4RL-normalised score of episode return(s) (``None`` when the dataset has no reference scores)."""
        return d4rl_score(returns, *self.ref_scores)

    def _require_offline_data(self) -> OfflineData:
        """The attached data, loading the saved dataset id after ``load`` when needed."""
        if self.offline_data is None:
            if self.dataset_id is None:
                raise DatasetError("This model has no dataset: call model.set_dataset(...) before learn().")
            self.set_dataset(self.dataset_id)
        assert self.offline_data is not None
        return self.offline_data

    # ------------------------------------------------------------------ the loop
    def _on_learn_start(self, progress_bar: bool) -> None:
        """Called by ``learn`` before its first gradient step (e.g. to fit models on the data)."""

    def _on_iteration_start(self) -> None:
        """Called before the first gradient step of each iteration."""

    def _on_iteration_end(self) -> None:
        """Called after the last gradient step of each iteration, before the next one starts."""

    def learn(
        self: SelfOfflineAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineAlgorithm:
        """
        Offline training: ``total_timesteps`` policy gradient steps (no environment step is taken).

        :param total_timesteps: number of policy gradient steps
        :param callback: callback(s) called after every gradient step (``EvalCallback``, ``CheckpointCallback``, ...)
        :param log_interval: dump the logs every this many gradient steps (``None`` or ``<= 0``: never)
        :param tb_log_name: the name of the run for tensorboard (``None``: the algorithm's class name)
        :param reset_num_timesteps: whether to reset the step counter
        :param progress_bar: display a progress bar (tqdm and rich)
        :return: the trained model
        """
        total_timesteps = as_int("total_timesteps", total_timesteps, minimum=0)
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        self._require_offline_data()
        self._on_learn_start(progress_bar)
        callback.on_training_start(locals(), globals())
        self._learn_start_time, self._learn_start_updates = time.time(), self._n_updates
        while self.num_timesteps < total_timesteps:
            in_iteration = self._iteration_start_step is not None
            if in_iteration and self.num_timesteps - self._iteration_start_step >= self.iteration_length:  # type: ignore[operator]
                self._on_iteration_end()
                self._iteration_start_step = None
            if self._iteration_start_step is None:
                self._iteration += 1
                self._iteration_start_step = self.num_timesteps
                self._on_iteration_start()
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
                self._dump_logs()
        callback.on_training_end()
        return self

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        # SB3's, without the env reset: a model loaded without env keeps training
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
            self._iteration_start_step = None
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        if not isinstance(self._logger, NormalizedScoreLogger):
            self._logger = NormalizedScoreLogger(self._logger, self.normalized_score)
        callback = self._init_callback(callback, progress_bar=False)
        if progress_bar:
            callback = CallbackList([callback, GradientStepProgressBar()])
            callback.init_callback(self)
        return total_timesteps, callback

    def _dump_logs(self) -> None:
        """Write the logs, with the throughput over gradient steps (offline: no episode statistics)."""
        elapsed = max(time.time() - self._learn_start_time, 1e-8)
        self.logger.record("time/iterations", self._iteration)
        self.logger.record("time/updates_per_second", int((self._n_updates - self._learn_start_updates) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ save / load
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfOfflineAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfOfflineAlgorithm:
        """
        Load a model saved with ``save`` (SB3's ``load``); the dataset is not loaded until the next ``learn()``.

        :param path: the zip file
        :param env: the environment (optional: prediction and evaluation work without it)
        :param device: the device to load onto
        :param custom_objects: objects replacing saved ones, as in SB3
        :param print_system_info: print the system info of the saving and loading machines
        :param force_reset: reset the env before training (SB3)
        :param kwargs: attributes to set on the loaded model, as in SB3; ``dataset=`` (an id or a ``MinariDataset``)
            replaces the saved dataset for further training
        :return: the model
        """
        dataset = kwargs.pop("dataset", None)
        try:
            model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise ValueError(
                f"Could not load a {cls.__name__} model from {path!r}: {exc}. Is it a zip written by {cls.__name__}.save()?"
            ) from exc
        if isinstance(dataset, minari.MinariDataset):
            model.set_dataset(dataset)
        elif dataset is not None:
            # an id is resolved at the next learn(): loading touches no data
            model.dataset_id, model.offline_data = dataset, None
            model._on_dataset_change()
        return model

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "offline_data"]
