"""The offline training loop: an ``OffPolicyAlgorithm`` that trains on a Minari dataset and never steps its env."""

from __future__ import annotations

import io
import operator
import pathlib
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import minari
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecNormalize

from sb3_modap.common.checks import as_int
from sb3_modap.common.data import OfflineData, d4rl_score, load_offline_data
from sb3_modap.common.dataset_errors import DatasetError
from sb3_modap.common.dataset_lookup import default_dataset_id, make_env_from_dataset, resolve_dataset
from sb3_modap.common.divergence import NonFiniteError, NonFiniteMonitor, non_finite_tensors
from sb3_modap.common.env_ids import env_id_of, env_spec_of
from sb3_modap.common.moved_paths import quiet_moved_paths
from sb3_modap.common.save_util import (
    atomic_path,
    check_saved_zip,
    existing_zip,
    get_rng_state,
    load_buffer_state,
    save_buffer_state,
    set_rng_state,
)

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
            made = gym.spec(env).make()
        except Exception as exc:
            raise ValueError(f"Could not make env {env!r}: {exc}") from exc
        space = made.action_space
        made.close()
    else:
        space = env.action_space
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"This algorithm needs a continuous (Box) action space, the env has {space}. "
            "Discrete actions are not supported: use a continuous-control env."
        )


def _check_device(device: th.device | str) -> None:
    """Refuse a device that is no torch device, or a GPU this machine lacks, naming it (not as a bad file)."""
    if isinstance(device, str) and device == "auto":
        return
    try:
        parsed = th.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device={device!r} is not a torch device: use 'auto', 'cpu', 'cuda' or 'cuda:N'") from exc
    if parsed.type == "cuda" and parsed.index is not None and th.cuda.is_available():
        if parsed.index >= th.cuda.device_count():
            raise ValueError(f"device={device!r}: this machine has {th.cuda.device_count()} CUDA GPU(s), numbered from 0")


def _warn_if_no_cuda(device: th.device | str) -> None:
    """SB3 quietly falls back to the CPU when CUDA is asked for and missing: say so."""
    asked = device.type if isinstance(device, th.device) else str(device).split(":")[0]
    if asked == "cuda" and not th.cuda.is_available():
        warnings.warn(f"device={str(device)!r} was requested but no CUDA GPU is available: running on the CPU.")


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

    # settings added after earlier versions: each is also a class attribute holding the value that reproduces the
    # algorithm of a zip saved before it existed (load sets it when the zip lacks it)
    _settings_added_later: ClassVar[tuple[str, ...]] = ()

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
        _warn_if_no_cuda(device)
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
            minari_dataset = resolve_dataset(dataset, env_id=env_id_of(env))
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
        # first non-finite loss, flagged on the device by train() and read back at the checks (_check_finite)
        self._non_finite = NonFiniteMonitor()
        # the random generators' states, set while saving and after loading (see save)
        self._rng_state: dict[str, Any] | None = None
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
        if not isinstance(dataset, minari.MinariDataset):  # the constructor passes the dataset it resolved
            dataset = resolve_dataset(dataset, env_id=self.env_id)
        assert self.observation_space is not None and self.action_space is not None
        self.offline_data = load_offline_data(dataset, self.observation_space, self.action_space)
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
            try:
                if self._iteration_start_step is None:
                    self._iteration += 1
                    self._iteration_start_step = self.num_timesteps
                    self._on_iteration_start()
                # learning-rate schedules read the progress (SB3 updates it after each env step)
                self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                self.train(gradient_steps=1, batch_size=self.batch_size)
                self.num_timesteps += 1
                if self.num_timesteps - self._iteration_start_step >= self.iteration_length:
                    # at once, not at the next step: a run that stops here has had this iteration's model update
                    # (the policy is checked before the update uses it, the models after)
                    self._check_finite()
                    self._on_iteration_end()
                    self._check_finite()
                    self._iteration_start_step = None
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self._dump_logs()
            except NonFiniteError:
                raise
            except Exception as exc:
                # non-finite weights make torch fail far from the cause ("Expected parameter loc ..."): name the cause
                self._check_finite(cause=exc)
                raise
        self._check_finite()
        callback.on_training_end()
        return self

    # ------------------------------------------------------------------ divergence
    def _watch_losses(self, **losses: th.Tensor) -> None:
        """
        Flag non-finite losses of this gradient step on the device (no host synchronisation); ``train`` calls it.

        :param losses: the losses by their logged name (``critic_loss=...``)
        """
        self._non_finite.watch(self._n_updates, **losses)

    def _named_weights(self) -> Iterator[tuple[str, th.Tensor]]:
        """The trained parameters and tensors that ``save`` writes (modules' parameters and torch variables)."""
        state_dicts, variables = self._get_torch_save_params()
        for name in state_dicts:
            module = operator.attrgetter(name)(self)
            if isinstance(module, th.nn.Module):
                for param_name, param in module.named_parameters():
                    yield f"{name}.{param_name}", param
        for name in variables:
            value = operator.attrgetter(name)(self)
            if isinstance(value, th.Tensor):
                yield name, value

    def _divergence_advice(self) -> str:
        lr = self.learning_rate if isinstance(self.learning_rate, float | int) else "a schedule"
        return (
            f"Try a lower learning_rate (now {lr}), a smaller gamma or batch size, or check the dataset's reward and "
            "observation scales; resume from the last checkpoint saved before this step."
        )

    def _check_finite(self, cause: BaseException | None = None) -> None:
        """
        Raise :class:`NonFiniteError` if a watched loss or a weight is not finite (one host synchronisation).

        :param cause: the error that made the loop check (chained to the report; nothing is raised without divergence)
        """
        first = self._non_finite.first_non_finite()
        if first is not None:
            name, step = first  # kept: a diverged model stays refused (by save too)
            raise NonFiniteError(
                f"Training diverged: train/{name} was NaN or infinite at gradient step {step} "
                f"(num_timesteps={self.num_timesteps}). {self._divergence_advice()}"
            ) from cause
        bad = non_finite_tensors(self._named_weights())
        if bad:
            shown = ", ".join(bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
            raise NonFiniteError(
                f"Training diverged: the weights {shown} hold NaN or infinite values after gradient step "
                f"{self._n_updates} (num_timesteps={self.num_timesteps}). {self._divergence_advice()}"
            ) from cause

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
            self._iteration, self._iteration_start_step = 0, None  # a new run: the refresh schedule starts again
        else:
            total_timesteps += self.num_timesteps
            # a continued run after load(): the random streams go on from where save() left them
            set_rng_state(getattr(self, "_rng_state", None))
        self._rng_state = None
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        if not isinstance(self._logger, NormalizedScoreLogger):
            self._logger = NormalizedScoreLogger(self._logger, self.normalized_score)
        # SB3's _init_callback, with a progress bar over gradient steps instead of SB3's over env steps
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, GradientStepProgressBar()])
        callback.init_callback(self)  # once, the list and every callback in it
        return total_timesteps, callback

    def record_on_device(self, key: str, value: th.Tensor) -> None:
        """
        Log a tensor's value at the next log dump, keeping it on the device until then (no host synchronisation
        per gradient step on a GPU).

        :param key: the logger key
        :param value: a scalar tensor (the latest one per key is logged)
        """
        if not hasattr(self, "_device_records"):
            self._device_records: dict[str, th.Tensor] = {}
        self._device_records[key] = value.detach()

    def _dump_logs(self) -> None:
        """Write the logs, with the throughput over gradient steps (offline: no episode statistics)."""
        self._check_finite()
        for key, value in getattr(self, "_device_records", {}).items():
            self.logger.record(key, value.item())
        self._device_records = {}
        elapsed = max(time.time() - self._learn_start_time, 1e-8)
        self.logger.record("time/iterations", self._iteration)
        self.logger.record("time/updates_per_second", int((self._n_updates - self._learn_start_updates) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ save / load
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """
        Save the model to a zip file (SB3's ``save``), atomically: written beside ``path`` and then renamed, so a
        failed save leaves an existing file intact. A model with non-finite weights is never saved. The random
        generators' states are saved too, so that ``load`` then ``learn(reset_num_timesteps=False)`` continues
        the run exactly (with :meth:`save_replay_buffer` for the buffered data).

        :param path: the file (``.zip`` is appended when it has no suffix, as SB3 does) or a file object
        :param exclude: names of attributes not to save, in addition to the default ones
        :param include: names of attributes to save even though they are excluded by default
        """
        try:
            self._check_finite()
        except NonFiniteError as exc:
            raise NonFiniteError(f"Refusing to save a model that diverged: {exc}") from None
        # a loaded model that has not trained yet saves the streams it will resume from, and keeps them pending
        pending = getattr(self, "_rng_state", None)
        self._rng_state = pending if pending is not None else get_rng_state()
        try:
            if isinstance(path, io.BufferedIOBase):
                super().save(path, exclude, include)
                return
            target = pathlib.Path(path)
            target = target if target.suffix else target.with_name(target.name + ".zip")
            with atomic_path(target, f"the {type(self).__name__} model") as tmp:
                super().save(tmp, exclude, include)
        finally:
            self._rng_state = pending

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
        saved: set[str] | None = None  # the attributes the zip holds (unknown for a stream that cannot seek)
        # zips of earlier versions pickled classes under their old module paths (moved_paths): no warning for those
        with quiet_moved_paths():
            if isinstance(path, str | pathlib.Path):
                path = existing_zip(path)
                saved = check_saved_zip(path, cls.__name__, custom_objects)
            elif hasattr(path, "seekable") and path.seekable():
                position = path.tell()
                saved = check_saved_zip(path, cls.__name__, custom_objects)  # type: ignore[arg-type]
                path.seek(position)
            _check_device(device)
            try:
                model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
            except (OSError, MemoryError, th.cuda.OutOfMemoryError):
                raise  # the machine's failure (missing file, full disk, out of memory), not the zip's
            except Exception as exc:
                if isinstance(exc, ValueError) and "spaces do not match" in str(exc):
                    raise ValueError(
                        f"The env given to {cls.__name__}.load() does not fit the model saved in {str(path)!r}: {exc}. "
                        "Pass the env the model was trained on (or none: prediction works without it)."
                    ) from exc
                raise ValueError(
                    f"Could not load a {cls.__name__} model from {str(path)!r}: {exc}. "
                    f"Is it a zip written by {cls.__name__}.save()?"
                ) from exc
        # SB3 builds the model with the constructor's defaults: a setting added after the zip was saved takes the value
        # that reproduces the algorithm the zip was trained with instead, so a resumed run does not change algorithm
        for name in cls._settings_added_later:
            if saved is not None and name not in saved and name not in kwargs:
                setattr(model, name, getattr(cls, name))
        if isinstance(dataset, minari.MinariDataset):
            model.set_dataset(dataset)
        elif dataset is not None:
            # an id is resolved at the next learn(): loading touches no data
            model.dataset_id, model.offline_data = dataset, None
            model._on_dataset_change()
        return model

    # ------------------------------------------------------------------ the buffer a resumed run needs
    def _resume_buffer(self) -> Any:
        """The buffer a resumed run needs (``None``: none yet); what ``replay_buffer`` returns."""
        return None

    def _replay_buffer_state(self) -> dict[str, Any] | None:
        """What :meth:`save_replay_buffer` writes: CPU tensors and plain values (``None``: nothing to save yet)."""
        return None

    def _set_replay_buffer_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`_replay_buffer_state` returned."""
        raise NotImplementedError

    @property  # type: ignore[override]
    def replay_buffer(self) -> Any:
        """The buffer :meth:`save_replay_buffer` saves (SB3's ``CheckpointCallback`` saves it when not ``None``)."""
        return self._resume_buffer()

    @replay_buffer.setter
    def replay_buffer(self, value: Any) -> None:
        # OffPolicyAlgorithm.__init__ sets it to None: offline algorithms have their own buffers
        if value is not None:
            raise AttributeError(f"{type(self).__name__} has no replay buffer to set: use load_replay_buffer()")

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the buffered training data a resumed run needs (SB3's name; for MoDAP the model-rollout segments),
        atomically; ``CheckpointCallback(save_replay_buffer=True)`` and the zoo's ``--save-replay-buffer`` call it.

        :param path: the file (``.pkl`` is appended when it has no suffix, as SB3 does) or a file object
        """
        state = self._replay_buffer_state()
        if state is None:
            raise ValueError(f"{type(self).__name__} has no buffered data to save yet: call learn() first.")
        save_buffer_state(
            {"format": f"{type(self).__name__} replay buffer", "num_timesteps": self.num_timesteps, **state}, path
        )

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load data written by :meth:`save_replay_buffer`, for ``learn(reset_num_timesteps=False)``.

        :param path: the file
        :param truncate_last_traj: unused (SB3's argument for online episodes)
        """
        name = type(self).__name__
        state = load_buffer_state(path, f"{name} replay buffer", f"{name}.save_replay_buffer()")
        self._set_replay_buffer_state(state)
        saved_at = state.get("num_timesteps")  # absent in buffers saved before 0.2.0
        if saved_at is not None and saved_at != self.num_timesteps:
            warnings.warn(
                f"The replay buffer {str(path)!r} was saved at step {saved_at}, the model is at step {self.num_timesteps}: "
                "a resumed run then differs from the uninterrupted one. Load the buffer saved with this model's checkpoint."
            )

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``; new weights clear the divergence flags of the old ones."""
        super().set_parameters(load_path_or_dict, exact_match, device)
        self._non_finite.reset()

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "offline_data", "_non_finite", "_device_records"]
