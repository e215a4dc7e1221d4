"""One benchmark job or ensemble fit, runnable anywhere (a Ray worker or this process): train, evaluate, checkpoint, report."""

from __future__ import annotations

import functools
import json
import os
import pickle
import platform
import socket
import subprocess
import time
import traceback
import zipfile
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_modap.benchmark.spec import METHOD_LABELS, EnsembleSpec, JobSpec, canonical

MODEL_FILE, STATE_FILE = "model.zip", "state.json"
# a job's own progress (step, last score, updates/s), rewritten at each evaluation: what the suite's progress lines read
JOB_PROGRESS_FILE = "progress.json"
# SB3 CSV logs of each attempt (logs/from-<first step>/progress.csv)
LOG_DIR = "logs"
# the model-rollout buffer of a checkpoint carries the checkpoint's step in its name: a crash between writing it and
# the model leaves a buffer that no model's step names, so a resumed job never pairs a model with another step's buffer
BUFFER_PREFIX = "model_buffer-"
LEGACY_BUFFER_FILE = "model_buffer.pkl"  # checkpoints written before 0.2.0: the buffer of the last checkpoint


def buffer_path(checkpoint_dir: str, step: int) -> str:
    """The model-rollout buffer of the checkpoint at ``step``."""
    return os.path.join(checkpoint_dir, f"{BUFFER_PREFIX}{step}.pkl")


def remove_buffers(checkpoint_dir: str, keep: str | None = None) -> None:
    """Delete the checkpoint's model-rollout buffers, except ``keep``."""
    for name in os.listdir(checkpoint_dir):
        path = os.path.join(checkpoint_dir, name)
        if (name.startswith(BUFFER_PREFIX) or name == LEGACY_BUFFER_FILE) and path != keep:
            os.remove(path)


# ---------------------------------------------------------------------- files
def read_json(path: str) -> dict[str, Any] | None:
    """The JSON object at ``path``, ``None`` when there is none (or it is unreadable: a write cut short)."""
    try:
        with open(path) as file:
            return json.load(file)
    except (OSError, ValueError):
        return None


def write_json(path: str, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` atomically (a reader never sees half a file; values JSON cannot hold as ``repr``)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as file:
        file.write(json.dumps(json.loads(canonical(data)), indent=1))
    os.replace(tmp, path)


@functools.lru_cache(maxsize=1)
def _git_state() -> tuple[str | None, bool | None]:
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return None, None
        dirty = subprocess.run(
            ["git", "-C", root, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=30
        )
        return commit.stdout.strip(), bool(dirty.stdout.strip()) if dirty.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):  # no git, or not a clone (an installed wheel)
        return None, None


def provenance(device: th.device | str | None = None) -> dict[str, Any]:
    """What ran a job: package version and git commit (``None`` outside a clone), library versions, host, device."""
    import sb3_modap

    commit, dirty = _git_state()
    return {
        "sb3_modap": sb3_modap.__version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "torch": th.__version__,
        "python": platform.python_version(),
        "host": socket.gethostname(),
        "device": None if device is None else str(device),
        "torch_threads": th.get_num_threads(),
    }


def _set_threads() -> None:
    # one torch thread unless told otherwise (Ray sets OMP_NUM_THREADS to the task's CPUs): small recurrent
    # updates run several times faster on one thread, and jobs share the cores
    th.set_num_threads(max(1, int(os.environ.get("OMP_NUM_THREADS") or 1)))


def _plain(value: Any) -> Any:
    if isinstance(value, th.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _failure(exc: BaseException) -> dict[str, Any]:
    return {
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": traceback.format_exc(),
        "host": socket.gethostname(),
    }


# ---------------------------------------------------------------------- ensembles
def ensemble_info_path(spec: EnsembleSpec) -> str:
    return os.path.splitext(spec.path)[0] + ".json"


def pretrain_ensemble(spec: EnsembleSpec) -> dict[str, Any]:
    """
    Fit the shared ensemble of ``spec`` and save it to ``spec.path`` (a saved one is reused, not refitted).

    :param spec: the ensemble
    :return: the fit summary, also written next to the ensemble as ``.json``
    """
    from sb3_modap import MoDAP

    if os.path.exists(spec.path):
        return {**(read_json(ensemble_info_path(spec)) or {}), "status": "reused", "path": spec.path}
    _set_threads()
    start = time.time()
    model = MoDAP("MlpGruPolicy", None, dataset=spec.dataset, seed=spec.seed, device=spec.device, **spec.kwargs)
    summary = model.pretrain_dynamics()
    os.makedirs(os.path.dirname(spec.path) or ".", exist_ok=True)
    tmp = f"{spec.path}.{os.getpid()}.tmp"
    model.dynamics.save(tmp)
    os.replace(tmp, spec.path)
    info = {
        "status": "done",
        "path": spec.path,
        "dataset": spec.dataset,
        "kwargs": spec.kwargs,
        "seed": spec.seed,
        "fit_s": time.time() - start,
        "summary": {key: _plain(value) for key, value in summary.items()},
        "provenance": provenance(model.device),
    }
    write_json(ensemble_info_path(spec), info)
    return info


def pretrain_ensemble_safely(spec: EnsembleSpec) -> dict[str, Any]:
    """:func:`pretrain_ensemble`, with an error reported in the returned dict instead of raised."""
    try:
        return pretrain_ensemble(spec)
    except Exception as exc:
        return {**_failure(exc), "path": spec.path, "dataset": spec.dataset}


# ---------------------------------------------------------------------- jobs
class BenchmarkEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` on the model's step counter, so that a resumed run keeps the same evaluation grid, with
    an evaluation at step 0 of a fresh run and a hook after each evaluation (the job records it and checkpoints).

    Each evaluation's episodes start from resets seeded by ``seed`` and the step: a run resumed after a crash
    evaluates on the same starts as the run that was not interrupted (an env seeded once would carry its random
    state across evaluations, and lose it in the crash).

    :param eval_env: the evaluation env
    :param eval_freq: evaluate every this many gradient steps
    :param n_eval_episodes: episodes per evaluation
    :param log_path: folder of SB3's ``evaluations.npz``
    :param on_evaluation: ``(step, episode returns, episode lengths) -> None``, after each evaluation
    :param seed: seed of the evaluation episodes' resets (with the step)
    """

    def __init__(
        self,
        eval_env: gym.Env,
        eval_freq: int,
        n_eval_episodes: int,
        log_path: str,
        on_evaluation: Callable[[int, list[float], list[int]], None],
        seed: int = 0,
    ):
        super().__init__(
            eval_env, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, log_path=log_path, deterministic=True, verbose=0
        )
        self.on_evaluation = on_evaluation
        self.seed = seed
        self.eval_s = 0.0  # evaluations and checkpoints
        # SB3 writes evaluations.npz in place: it writes a hidden partial file instead, then renamed over it
        self.evaluations_path = os.path.join(log_path, "evaluations.npz")
        self.partial_path = os.path.join(log_path, ".evaluations-partial")
        self.log_path = self.partial_path

    def seed_episodes(self) -> None:
        """Seed the next evaluation's resets by the seed and the model's step."""
        assert self.model is not None
        self.eval_env.seed(self.seed + self.model.num_timesteps)

    def _on_training_start(self) -> None:
        if self.num_timesteps == 0:
            self._on_step()

    def _on_step(self) -> bool:
        self.n_calls = self.num_timesteps
        if self.eval_freq <= 0 or self.num_timesteps % self.eval_freq != 0:
            return True
        start = time.time()
        self.seed_episodes()
        continue_training = super()._on_step()
        self._publish_evaluations()
        self.on_evaluation(
            self.num_timesteps,
            [float(r) for r in self.evaluations_results[-1]],
            [int(n) for n in self.evaluations_length[-1]],
        )
        self.eval_s += time.time() - start
        return continue_training

    def _write_evaluations(self) -> None:
        """SB3's ``evaluations.npz``, written atomically: a crash mid-write leaves the previous one whole."""
        np.savez(
            self.partial_path, timesteps=self.evaluations_timesteps, results=self.evaluations_results,
            ep_lengths=self.evaluations_length,
        )  # fmt: skip
        self._publish_evaluations()

    def _publish_evaluations(self) -> None:
        partial = self.partial_path + ".npz"  # np.savez's suffix
        if os.path.exists(partial):
            os.replace(partial, self.evaluations_path)

    def evaluate_now(self) -> None:
        """Evaluate at the model's current step, off the grid (the last step of a run not ending on it)."""
        assert self.model is not None
        start = time.time()
        self.seed_episodes()
        returns, lengths = evaluate_policy(
            self.model, self.eval_env, self.n_eval_episodes, deterministic=True, return_episode_rewards=True
        )
        returns, lengths = [float(r) for r in returns], [int(n) for n in lengths]  # type: ignore[union-attr]
        # in SB3's evaluations.npz too, as EvalCallback writes it
        self.evaluations_timesteps.append(self.model.num_timesteps)
        self.evaluations_results.append(returns)
        self.evaluations_length.append(lengths)
        self._write_evaluations()
        self.on_evaluation(self.model.num_timesteps, returns, lengths)
        self.eval_s += time.time() - start


def saves_model_buffer(algorithm: type[OffPolicyAlgorithm]) -> bool:
    """Whether ``algorithm.save_replay_buffer`` saves the model rollouts (SB3's own pickles its unused replay buffer)."""
    return algorithm.save_replay_buffer is not OffPolicyAlgorithm.save_replay_buffer


def job_status(spec: JobSpec) -> tuple[str, dict[str, Any] | None]:
    """
    Where a job stands in ``spec.results_dir``.

    :param spec: the job
    :return: ``("done", result)`` when its JSON is a finished run of at least ``spec.steps`` steps, else
        ``("resume", result or None)`` when a checkpoint exists, else ``("new", result or None)``
        (the result of an earlier failed or shorter run, if any)
    """
    result = read_json(spec.result_path)
    if result is not None and result.get("status") == "done" and result.get("steps", 0) >= spec.steps:
        return "done", result
    checkpoint = os.path.join(spec.checkpoint_dir, MODEL_FILE)
    resumable = os.path.exists(checkpoint) and read_json(os.path.join(spec.checkpoint_dir, STATE_FILE)) is not None
    return ("resume" if resumable else "new"), result


def _dataset_on_this_node(dataset_id: str) -> Any:
    """The job's dataset, or an error that names this node and where it looked."""
    from sb3_modap.common.dataset_errors import DatasetError
    from sb3_modap.common.dataset_lookup import resolve_dataset

    try:
        return resolve_dataset(dataset_id)
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        where = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets (the default)")
        raise DatasetError(
            f"On node {socket.gethostname()} (MINARI_DATASETS_PATH={where}): {exc}. Every node needs the dataset:"
            " the same Minari store, or MINARI_DATASETS_PATH set to a shared folder where Ray is started on it."
        ) from exc


def _load_checkpoint(path: str, spec: JobSpec, env: gym.Env, dataset: Any) -> Any:
    """The job's checkpoint; one that cannot be read is an error naming it, never a shorter run."""
    from sb3_modap import MoDAP
    from sb3_modap.common.dataset_errors import DatasetError

    try:
        return MoDAP.load(path, env=env, dataset=dataset, device=spec.device)
    except (DatasetError, th.OutOfMemoryError):
        raise  # not the checkpoint's fault
    except (zipfile.BadZipFile, EOFError, pickle.UnpicklingError, KeyError, ValueError, RuntimeError) as exc:
        raise RuntimeError(
            f"The checkpoint {path} cannot be read ({type(exc).__name__}: {exc}); delete {spec.checkpoint_dir} to"
            " restart this job from scratch"
        ) from exc


def run_job(spec: JobSpec) -> dict[str, Any]:
    """
    Run one job: train from its last checkpoint (or from scratch), evaluating every ``spec.eval_freq`` steps.

    The first evaluation ``spec.checkpoint_every`` steps after the last checkpoint, and the end, checkpoint the job in
    ``spec.checkpoint_dir``: the model zip, its model-rollout buffer (``MoDAP.save_replay_buffer``, where MoDAP
    saves it) and the curve so far. The result is written to
    ``spec.result_path`` and returned.

    :param spec: the job
    :return: the result: the normalised-score curve, the final score, timings, settings and provenance
    """
    from sb3_modap import MoDAP
    from sb3_modap.common.dataset_lookup import make_env_from_dataset

    started = time.time()
    _set_threads()
    os.makedirs(spec.checkpoint_dir, exist_ok=True)
    paths = {name: os.path.join(spec.checkpoint_dir, name) for name in (MODEL_FILE, STATE_FILE)}
    dataset = _dataset_on_this_node(spec.dataset)
    env, eval_env = make_env_from_dataset(dataset), Monitor(make_env_from_dataset(dataset, eval_env=True))
    status, _ = job_status(spec)
    state = read_json(paths[STATE_FILE]) if status != "new" else None
    if state is None:
        kwargs = dict(spec.kwargs)
        if spec.ensemble is not None:  # the shared ensemble sets them (n_models and n_init_models agree with it)
            kwargs.pop("dynamics_kwargs", None)
        model = MoDAP(
            "MlpGruPolicy", env, dataset=dataset, dynamics=spec.ensemble, seed=spec.seed, device=spec.device, **kwargs
        )
        state = {"curve": [], "wall_s": 0.0, "train_s": 0.0, "eval_s": 0.0, "trained_steps": 0, "attempts": 0}
        resumed_from, buffer = None, "n/a"
    else:
        model = _load_checkpoint(paths[MODEL_FILE], spec, env, dataset)
        resumed_from = model.num_timesteps
        state["curve"] = [point for point in state["curve"] if point["step"] <= resumed_from]
        buffer = "regenerated"  # MoDAP regenerates rollouts for a resumed run whose buffer was not saved
        saved_buffer = buffer_path(spec.checkpoint_dir, model.num_timesteps)
        legacy_buffer = os.path.join(spec.checkpoint_dir, LEGACY_BUFFER_FILE)
        if not os.path.exists(saved_buffer) and os.path.exists(legacy_buffer):
            saved_buffer = legacy_buffer  # older versions: the step of the model unless they crashed between the two
        if saves_model_buffer(MoDAP) and os.path.exists(saved_buffer):
            model.load_replay_buffer(saved_buffer)
            buffer = "restored"
    state["attempts"] += 1
    first_step, learn_start = model.num_timesteps, time.time()

    def timings() -> dict[str, float]:
        eval_s = callback.eval_s
        train_s = time.time() - learn_start - eval_s
        trained = state["trained_steps"] + model.num_timesteps - first_step
        total_train = state["train_s"] + train_s
        return {
            "wall_s": state["wall_s"] + time.time() - started,
            "train_s": total_train,
            "eval_s": state["eval_s"] + eval_s,
            "trained_steps": trained,
            "updates_per_s": trained / total_train if total_train > 0 else None,
        }

    def checkpoint() -> None:
        # the state last: a checkpoint counts once its state.json names its step
        saved_buffer = buffer_path(spec.checkpoint_dir, model.num_timesteps)
        if saves_model_buffer(MoDAP) and model.num_timesteps < spec.steps:
            model.save_replay_buffer(saved_buffer)  # written atomically
        model.save(paths[MODEL_FILE] + ".tmp.zip")
        os.replace(paths[MODEL_FILE] + ".tmp.zip", paths[MODEL_FILE])
        write_json(paths[STATE_FILE], {**state, **timings(), "step": model.num_timesteps})
        remove_buffers(spec.checkpoint_dir, keep=saved_buffer)

    curve: list[dict[str, Any]] = state["curve"]
    last_checkpoint = model.num_timesteps

    def on_evaluation(step: int, returns: list[float], lengths: list[int]) -> None:
        mean = float(np.mean(returns))
        score = model.normalized_score(mean)
        curve.append(
            {"step": step, "mean_return": mean, "std_return": float(np.std(returns)), "returns": returns,
             "lengths": lengths, "normalized_score": None if score is None else float(score)}
        )  # fmt: skip
        if model.actor_average_tau > 0:  # the trained actor too, on the same starts: what the average changes
            callback.seed_episodes()
            with model.policy.trained_actor_acting():
                trained_mean, _ = evaluate_policy(model, callback.eval_env, spec.eval_episodes, deterministic=True)
            trained = float(trained_mean)  # type: ignore[arg-type]
            trained_score = model.normalized_score(trained)
            curve[-1]["trained_actor_mean_return"] = trained
            curve[-1]["trained_actor_normalized_score"] = None if trained_score is None else float(trained_score)
        elapsed = time.time() - learn_start - callback.eval_s
        rate = (step - first_step) / elapsed if step > first_step and elapsed > 0 else None
        nonlocal last_checkpoint
        if step > 0 and (step - last_checkpoint >= spec.checkpoint_every or step >= spec.steps):
            checkpoint()
            last_checkpoint = step
        # after the checkpoint: a step the progress file names is one a resumed attempt starts from (or after)
        write_json(
            os.path.join(spec.checkpoint_dir, JOB_PROGRESS_FILE),
            {"step": step, "steps": spec.steps, "mean_return": mean, "normalized_score": curve[-1]["normalized_score"],
             "updates_per_s": rate, "eta_s": None if rate is None else (spec.steps - step) / rate, "updated": time.time(),
             "pid": os.getpid(), "host": socket.gethostname(), "attempt": state["attempts"],
             "checkpointed_step": last_checkpoint},
        )  # fmt: skip

    callback = BenchmarkEvalCallback(
        eval_env, spec.eval_freq, spec.eval_episodes, spec.checkpoint_dir, on_evaluation, seed=spec.seed
    )
    # SB3's evaluations.npz keeps the whole run's evaluations
    callback.evaluations_timesteps = [point["step"] for point in curve]
    callback.evaluations_results = [point["returns"] for point in curve]
    # points written before 0.2.0 have no lengths: 0 marks them unknown
    callback.evaluations_length = [point.setdefault("lengths", [0] * len(point["returns"])) for point in curve]
    if model.num_timesteps < spec.steps:
        # SB3's CSV log of train/, rollout/ and dynamics/ once per iteration; one folder per attempt, named by its
        # first step, as SB3's CSV writer truncates an existing file
        log_dir = os.path.join(spec.checkpoint_dir, LOG_DIR, f"from-{model.num_timesteps:09d}")
        model.set_logger(configure(log_dir, ["csv"]))
        model.learn(
            spec.steps - model.num_timesteps, callback=callback, log_interval=model.iteration_length,
            reset_num_timesteps=resumed_from is None,
        )  # fmt: skip
    else:
        callback.init_callback(model)
    if not curve or curve[-1]["step"] != model.num_timesteps:
        callback.evaluate_now()  # and checkpoints: the last step
    remove_buffers(spec.checkpoint_dir)  # a finished job needs no rollouts (they are large at the paper's sizes)
    progress_path = os.path.join(spec.checkpoint_dir, JOB_PROGRESS_FILE)
    if os.path.exists(progress_path):
        os.remove(progress_path)  # its result says it all now
    result = {
        "job_id": spec.job_id,
        "status": "done",
        "dataset": spec.dataset,
        "env_id": model.env_id,
        "method": spec.method,
        "method_label": METHOD_LABELS.get(spec.method, spec.method),
        "seed": spec.seed,
        "point": spec.point,
        "steps": model.num_timesteps,
        "target_steps": spec.steps,
        "final_score": curve[-1]["normalized_score"],
        "final_return": curve[-1]["mean_return"],
        "curve": curve,
        **timings(),
        "attempts": state["attempts"],
        "resumed_from": resumed_from,
        "model_buffer": buffer,
        "posterior_accuracy": model.dynamics_stats.get("posterior_accuracy"),
        # what the method ran with, defaults included
        "regularizer": type(model.diversity_regularizer).__name__ if model.diversity_regularizer is not None else None,
        "diversity_coef": model.diversity_coef,
        "uncertainty_penalty": model.uncertainty_penalty,
        "settings": spec.settings(),
        "provenance": provenance(model.device),
    }
    write_json(spec.result_path, result)
    return result


def failed_result(spec: JobSpec, failure: dict[str, Any]) -> dict[str, Any]:
    """The result of a job that failed with ``failure`` (``status``, ``error``, ``traceback``), written to its JSON."""
    result = {
        "job_id": spec.job_id,
        "dataset": spec.dataset,
        "method": spec.method,
        "method_label": METHOD_LABELS.get(spec.method, spec.method),
        "seed": spec.seed,
        "point": spec.point,
        "target_steps": spec.steps,
        **failure,
        "settings": spec.settings(),
        "provenance": provenance(),
    }
    write_json(spec.result_path, result)
    return result


def run_job_safely(spec: JobSpec) -> dict[str, Any]:
    """:func:`run_job`, with an error reported in the returned (and written) result instead of raised."""
    progress_path = os.path.join(spec.checkpoint_dir, JOB_PROGRESS_FILE)
    try:
        return run_job(spec)
    except Exception as exc:
        if os.path.exists(progress_path):
            os.remove(progress_path)  # no stale step or pid for the next attempt's progress lines
        return failed_result(spec, _failure(exc))
