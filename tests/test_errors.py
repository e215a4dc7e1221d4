"""Bad input, faults and misuse: each a clear error naming the cause, nothing lost on a failed write, exact resume."""

from __future__ import annotations

import errno
import importlib
import os
import sys
import uuid
import warnings
import zipfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import minari
import numpy as np
import pytest
import rl_zoo3.enjoy
import rl_zoo3.train
import rl_zoo3.utils
import torch as th
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from test_modap import TINY, make_pendulum_dataset

from helpers import ACT_DIM, OBS_DIM, offline_data
from sb3_modap import MoDAP, zoo
from sb3_modap.collect import main as collect_main
from sb3_modap.common import save_util
from sb3_modap.common.dataset_errors import DatasetError, DatasetNotFoundError
from sb3_modap.common.dataset_lookup import resolve_dataset
from sb3_modap.common.divergence import NonFiniteError, NonFiniteMonitor
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.embedded import EMBEDDED_DATASETS
from sb3_modap.datasets import collect_dataset, recipe
from sb3_modap.datasets.writing import resolve_ref_scores

PENDULUM_DATASET = EMBEDDED_DATASETS["Pendulum-v1"]


@pytest.fixture(scope="module")
def dataset() -> minari.MinariDataset:
    return make_pendulum_dataset()


@pytest.fixture(scope="module")
def saved_model(dataset, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("saved") / "modap.zip"
    MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY).save(path)
    return path


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.setenv("SB3_MODAP_OFFLINE", "1")


def small_ensemble() -> DynamicsEnsemble:
    return DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=2, n_models=1, net_arch=[8], max_epochs=1, device="cpu")


def transitions(n: int):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, OBS_DIM))
    return offline_data(obs, rng.normal(size=(n, ACT_DIM)), rng.normal(size=n), obs + 0.1)


# ---------------------------------------------------------------------------------------------------- too little data
@pytest.mark.parametrize("n", [1, 4])
def test_too_little_data_to_fit(n):
    with pytest.raises(DatasetError, match=rf"has {n} transition\(s\).*needs at least 5"):
        small_ensemble().fit(transitions(n))


def test_the_smallest_fittable_data_fits():
    ensemble = small_ensemble()
    summary = ensemble.fit(transitions(ensemble.min_transitions()))
    assert np.isfinite(summary["holdout_mse"]).all()


def test_a_one_transition_dataset_is_refused_by_learn():
    buffer = minari.data_collector.EpisodeBuffer(
        id=0,
        observations=np.zeros((2, 3), np.float32),
        actions=np.zeros((1, 1), np.float32),
        rewards=np.zeros(1),
        terminations=np.zeros(1, bool),
        truncations=np.ones(1, bool),
        infos={},
    )
    tiny = minari.create_dataset_from_buffers(f"test/pendulum/one{uuid.uuid4().hex[:6]}-v0", [buffer], env="Pendulum-v1")
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=tiny, **TINY)
    with pytest.raises(DatasetError, match="has 1 transition"):
        model.learn(4)


# ---------------------------------------------------------------------------------------------------- atomic writes
def _fail_midway(real, path_arg: int = 0):
    """A writer that writes part of its output, then fails as on a full disk."""

    def failing(*args, **kwargs):
        target = Path(args[path_arg]) if not isinstance(args[path_arg], Path) else args[path_arg]
        if target.suffix or not target.exists():
            target.write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    return failing


def _debris(folder: Path, keep: set[str]) -> list[str]:
    return sorted(name for name in os.listdir(folder) if name not in keep)


@pytest.mark.parametrize("writer", ["model.save", "DynamicsEnsemble.save", "save_replay_buffer"])
def test_a_failed_save_keeps_the_old_file(writer, dataset, tmp_path, monkeypatch):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(4)
    if writer == "model.save":
        path, save = tmp_path / "model.zip", model.save
        import stable_baselines3.common.base_class as base_class

        patch = (base_class, "save_to_zip_file", _fail_midway(base_class.save_to_zip_file))
    elif writer == "DynamicsEnsemble.save":
        path, save = tmp_path / "dynamics.pt", model.dynamics.save
        patch = (th, "save", _fail_midway(th.save, path_arg=1))
    else:
        path, save = tmp_path / "buffer.pkl", model.save_replay_buffer
        patch = (th, "save", _fail_midway(th.save, path_arg=1))
    save(path)
    old = path.read_bytes()
    monkeypatch.setattr(*patch)
    with pytest.raises(OSError, match="No space left"):
        save(path)
    assert path.read_bytes() == old
    assert _debris(tmp_path, {path.name}) == []


def test_saved_files_have_an_ordinary_mode_and_the_last_model_update(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.learn(TINY["rollout_freq"])  # ends on an iteration boundary: that iteration's model update has run
    assert "mle_loss" in model.dynamics_stats
    umask = os.umask(0)
    os.umask(umask)
    for path, save in ((tmp_path / "m.zip", model.save), (tmp_path / "d.pt", model.dynamics.save)):
        save(path)
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path  # as open() would write it, not private


def test_a_failed_dataset_overwrite_keeps_the_old_dataset(monkeypatch):
    dataset_id = f"test/atomic/data{uuid.uuid4().hex[:6]}-v0"
    collect_dataset("Pendulum-v1", "random", 30, dataset_id)
    folder = minari.storage.get_dataset_path(dataset_id)
    real = minari.create_dataset_from_buffers

    def fails_after_writing(*args, **kwargs):
        real(*args, **kwargs)  # a complete write into the staging folder, then the failure
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", fails_after_writing)
    with pytest.raises(OSError, match="No space left"):
        collect_dataset("Pendulum-v1", "random", 10, dataset_id, overwrite=True)
    monkeypatch.undo()
    assert minari.load_dataset(dataset_id).total_steps == 30
    assert _debris(folder.parent, {folder.name, "namespace_metadata.json"}) == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "Misconfigured dataset" from a folder left behind
        minari.list_local_datasets()
    # and the retry works
    assert collect_dataset("Pendulum-v1", "random", 10, dataset_id, overwrite=True).total_steps == 10
    assert _debris(folder.parent, {folder.name, "namespace_metadata.json"}) == []


def test_a_failed_first_dataset_write_leaves_no_folder(monkeypatch):
    dataset_id = f"test/atomic{uuid.uuid4().hex[:6]}/new-v0"
    monkeypatch.setattr(minari, "create_dataset_from_buffers", _fail_midway(None))
    with pytest.raises(OSError):
        collect_dataset("Pendulum-v1", "random", 10, dataset_id)
    folder = minari.storage.get_dataset_path(dataset_id)
    assert not folder.exists() and _debris(folder.parent, {"namespace_metadata.json"}) == []


# ---------------------------------------------------------------------------------------------------- divergence
class _PoisonCritic(BaseCallback):
    """Sets a critic weight to NaN after ``step`` gradient steps."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            with th.no_grad():
                next(self.model.critic.parameters()).fill_(float("nan"))
        return True


@pytest.mark.parametrize(
    "case, match",
    [
        ("learning_rate=10", r"Training diverged: .*learning_rate \(now 10"),
        ("NaN critic", r"Training diverged: train/\w+_loss was NaN or infinite at gradient step 6"),
    ],
)
def test_divergence_is_stopped_and_never_saved(case, match, dataset, tmp_path):
    kwargs = {**TINY, "learning_rate": 10.0} if case == "learning_rate=10" else dict(TINY)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **kwargs)
    checkpoints = CheckpointCallback(save_freq=1, save_path=str(tmp_path))
    # the poison after the step-5 checkpoint: the next step's losses are NaN, and so is its checkpoint (refused)
    callbacks = [checkpoints, _PoisonCritic(5)] if case == "NaN critic" else [checkpoints]
    with pytest.raises(NonFiniteError, match=match):
        model.learn(300, callback=callbacks)
    assert model.num_timesteps < 300
    # every checkpoint written is finite: the diverged model was refused
    for path in tmp_path.glob("*.zip"):
        loaded = MoDAP.load(path)
        assert all(th.isfinite(p).all() for p in loaded.policy.parameters())
    with pytest.raises(NonFiniteError, match="Refusing to save"):
        model.save(tmp_path / "diverged.zip")
    assert not (tmp_path / "diverged.zip").exists()
    # weights restored from a checkpoint clear the flags
    model.set_parameters(str(min(tmp_path.glob("rl_model_*.zip"))))
    model.save(tmp_path / "restored.zip")
    assert (tmp_path / "restored.zip").is_file()


def test_non_finite_ensemble_is_not_saved(tmp_path):
    ensemble = small_ensemble()
    with th.no_grad():
        ensemble.output_layer.bias.fill_(float("inf"))
    with pytest.raises(NonFiniteError, match=r"output_layer\.bias"):
        ensemble.save(tmp_path / "dynamics.pt")
    assert os.listdir(tmp_path) == []


def test_monitor_keeps_the_first_bad_step():
    monitor = NonFiniteMonitor()
    monitor.watch(1, actor_loss=th.tensor(1.0), critic_loss=th.tensor(2.0))
    assert monitor.first_non_finite() is None
    monitor.watch(2, actor_loss=th.tensor(1.0), critic_loss=th.tensor(float("inf")))
    monitor.watch(3, actor_loss=th.tensor(float("nan")), critic_loss=th.tensor(float("nan")))
    assert monitor.first_non_finite() == ("critic_loss", 2)


# ---------------------------------------------------------------------------------------------------- dataset ids
@pytest.mark.parametrize(
    "dataset_id, expected",
    [
        ("sb3-modap/pendulum/medium-v1", f"Did you mean '{PENDULUM_DATASET}'"),
        ("sb3-modap/pendulm/medium-v0", f"Did you mean '{PENDULUM_DATASET}'"),
        ("mujoco/hoper/medium-v0", "Did you mean 'mujoco/hopper/medium-v0'"),
        ("sb3-modap/pendulum/expert-v0", "--env Pendulum-v1 "),
        ("mujoco/walker2d/medium-v7", "--env Walker2d-v5 "),
    ],
)
def test_not_found_hints(dataset_id, expected, offline):
    with pytest.raises(DatasetNotFoundError) as info:
        resolve_dataset(dataset_id)
    assert expected in str(info.value)


def test_not_found_hint_names_the_given_env(offline):
    with pytest.raises(DatasetNotFoundError, match="--env Pendulum-v1 ") as info:
        MoDAP("MlpGruPolicy", "Pendulum-v1", dataset="local/my-data-v0", **TINY)
    assert "<EnvId>" not in str(info.value)


def test_read_only_store_with_the_embedded_default(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))

    def read_only(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr("sb3_modap.common.embedded.tempfile.mkdtemp", read_only)
    with pytest.raises(DatasetError, match=r"embedded dataset .*Permission denied.*MINARI_DATASETS_PATH"):
        MoDAP("MlpGruPolicy", "Pendulum-v1", **TINY)


# ---------------------------------------------------------------------------------------------------- loading
_REGULARIZER_MODULE = """
import torch as th
from sb3_modap.modap.diversity import DiversityRegularizer


class ZeroRegularizer(DiversityRegularizer):
    def loss(self, dynamics, policy, start, termination_fn=None):
        return th.zeros((), requires_grad=True), {}
"""


@pytest.mark.parametrize("gone", ["module", "class"])
def test_custom_regularizer_missing_at_load(gone, dataset, tmp_path, monkeypatch):
    name = f"my_regularizers_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(_REGULARIZER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module(name)
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, diversity_regularizer=module.ZeroRegularizer(), **TINY)
    model.save(tmp_path / "model.zip")
    del sys.modules[name]
    if gone == "module":
        (tmp_path / f"{name}.py").unlink()
    else:
        (tmp_path / f"{name}.py").write_text("# the class was renamed\n")
    importlib.invalidate_caches()
    with pytest.raises(ValueError, match=rf"'diversity_regularizer' is an instance of {name}.ZeroRegularizer.*custom_objects"):
        MoDAP.load(tmp_path / "model.zip")
    # never a silent fall back to the default regulariser; a replacement is explicit
    loaded = MoDAP.load(tmp_path / "model.zip", custom_objects={"diversity_regularizer": None})
    assert loaded.diversity_regularizer is None


def _zip_without(source: Path, target: Path, entry: str) -> Path:
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            if item.filename != entry:
                new.writestr(item, old.read(item.filename))
    return target


@pytest.mark.parametrize("case", ["space mismatch", "SAC zip", "no policy.pth", "nope.zip", "nope", "not a zip"])
def test_load_errors_name_the_cause(case, saved_model, tmp_path):
    env = None
    if case == "space mismatch":
        path, error, match = saved_model, ValueError, "env given to MoDAP.load.* does not fit.*Observation spaces do not match"
        env = gym.make("MountainCarContinuous-v0")
    elif case == "SAC zip":
        path, error, match = tmp_path / "sac.zip", ValueError, "holds a SAC model \\(policy SACPolicy\\), not a MoDAP model"
        SAC("MlpPolicy", "Pendulum-v1", buffer_size=10, policy_kwargs=dict(net_arch=[8])).save(path)
    elif case == "no policy.pth":
        path, error, match = _zip_without(saved_model, tmp_path / "cut.zip", "policy.pth"), ValueError, "has no policy.pth"
    elif case == "not a zip":
        path, error, match = tmp_path / "notes.txt", ValueError, "is not a zip file"
        path.write_text("hello")
    else:
        path, error, match = tmp_path / case, FileNotFoundError, f"No saved model at '{tmp_path / case}'"
    with pytest.raises(error, match=match) as info:
        MoDAP.load(path, env=env)
    assert "nope.zip.zip" not in str(info.value)
    assert case in ("no policy.pth",) or "policy.optimizer" not in str(info.value)


def test_cuda_without_gpu_warns(dataset):
    if th.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.warns(UserWarning, match="no CUDA GPU is available"):
        model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, device="cuda", **TINY)
    assert model.device.type == "cpu"


@pytest.mark.parametrize("folder", ["read-only", "parent is a file"])
def test_dynamics_save_into_an_unwritable_folder(folder, tmp_path, monkeypatch):
    if folder == "read-only":
        path = tmp_path / "ro" / "dynamics.pt"

        def read_only(*args, **kwargs):
            raise PermissionError(errno.EACCES, "Permission denied")

        monkeypatch.setattr(save_util.tempfile, "mkstemp", read_only)
        error: type[OSError] = PermissionError
    else:
        (tmp_path / "file").write_text("")
        path, error = tmp_path / "file" / "dynamics.pt", OSError
    with pytest.raises(error, match=f"Could not write the dynamics ensemble to {path}"):
        small_ensemble().save(path)


# ---------------------------------------------------------------------------------------------------- collect, zoo
def test_collect_policy_not_a_zip(tmp_path, capsys):
    policy = tmp_path / "policy.txt"
    policy.write_text("not a model")
    with pytest.raises(SystemExit) as info:
        collect_main(["--env", "Pendulum-v1", "--policy", str(policy), "--steps", "5", "--dataset-id", "test/x/y-v0"])
    assert info.value.code == 1
    err = capsys.readouterr().err
    assert err.count("error") == 1 and "is not a zip file" in err


def test_collect_algo_with_random_policy(capsys):
    with pytest.raises(SystemExit) as info:
        collect_main(["--env", "Pendulum-v1", "--algo", "sac", "--steps", "5", "--dataset-id", "test/x/algo-v0"])
    assert info.value.code == 2 and "--algo" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="algo='sac' has no effect on random actions"):
        collect_dataset("Pendulum-v1", "random", 5, f"test/x/algo{uuid.uuid4().hex[:6]}-v0", algo="sac")


@pytest.mark.parametrize(
    "args, match",
    [
        (["--env", "CartPole-v1"], r"MoDAP needs continuous \(Box\) actions, and CartPole-v1 has Discrete\(2\)"),
        (["--env", "Pendulum-v1", "-params", "batch_size:0"], "batch_size must be an integer >= 1, got 0"),
    ],
)
def test_train_failed_start_leaves_no_run_folder(args, match, tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train", *args, "-f", str(tmp_path), "--no-optim-plots"])
    monkeypatch.setattr(rl_zoo3.train, "ExperimentManager", rl_zoo3.train.ExperimentManager)  # restored after
    with pytest.raises(ValueError, match=match):
        zoo.main("train", rl_zoo3.train.train)
    assert not any(path.is_file() or path.name.endswith("_1") for path in tmp_path.rglob("*"))


def test_enjoy_without_a_trained_model(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["enjoy", "--env", "Pendulum-v1", "-f", str(tmp_path), "--no-render"])
    for module in (rl_zoo3.enjoy, rl_zoo3.utils):  # restored after
        monkeypatch.setattr(module, "get_model_path", module.get_model_path)
    with pytest.raises(SystemExit) as info:
        zoo.main("enjoy", rl_zoo3.enjoy.enjoy)
    message = str(info.value.code)
    assert "No trained MoDAP model for Pendulum-v1" in message and str(tmp_path / "modap") in message
    assert "train one first" in message


# ---------------------------------------------------------------------------------------------------- d4rl recipe
def test_recipe_refuses_an_expert_below_random(tmp_path, monkeypatch):
    returns = iter([np.array([-100.0]), np.array([-200.0])])  # random actions, then the final policy
    monkeypatch.setattr(recipe, "evaluate_returns", lambda *args, **kwargs: next(returns))
    monkeypatch.setattr(recipe, "_train_behaviour", lambda *args, **kwargs: (None, []))
    with pytest.raises(ValueError, match=r"mean return \(-200.0 .*\) is not above that of random actions \(-100.0\)"):
        recipe.d4rl_recipe("Pendulum-v1", f"test/recipe{uuid.uuid4().hex[:6]}", train_steps=10, save_dir=tmp_path, verbose=0)
    with pytest.raises(ValueError, match="must be below ref_max_score"):
        resolve_ref_scores(None, 10.0, 1.0)


# ---------------------------------------------------------------------------------------------------- resume
def _record_mix(model: MoDAP, log: list[tuple[int, float]]) -> None:
    """Record, at every minibatch, the share of real segments in it."""
    sample = model._sample_batch

    def recording(batch_size: int):
        buffer = model.model_buffer
        real = 1.0 if buffer is None or len(buffer) == 0 else round(model.real_ratio * batch_size) / batch_size
        log.append((model.num_timesteps, real))
        return sample(batch_size)

    model._sample_batch = recording  # type: ignore[method-assign]


def _weights(model: MoDAP) -> list[th.Tensor]:
    return [p.detach().clone() for p in [*model.policy.parameters(), *model.dynamics.parameters()]]


@pytest.mark.parametrize("stop", [24, 32])  # inside an iteration, at an iteration's end
def test_resume_with_the_buffer_is_exact(stop, dataset, tmp_path):
    kwargs = {**TINY, "real_ratio": 0.25, "hidden_refresh_freq": 2}
    straight = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **kwargs)
    straight_mix: list[tuple[int, float]] = []
    _record_mix(straight, straight_mix)
    straight.learn(2 * stop)

    first = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **kwargs)
    first.learn(stop)
    first.save(tmp_path / "model.zip")
    first.save_replay_buffer(tmp_path / "buffer")  # .pkl appended, as SB3 does
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset)
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    # saved again before any training (a copy of the checkpoint): what is pending is what is saved
    loaded.save(tmp_path / "copy.zip")
    loaded.save_replay_buffer(tmp_path / "copy.pkl")
    resumed = MoDAP.load(tmp_path / "copy.zip", dataset=dataset)
    resumed.load_replay_buffer(tmp_path / "copy.pkl")
    resumed_mix: list[tuple[int, float]] = []
    _record_mix(resumed, resumed_mix)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no "rollout buffer is empty"
        resumed.learn(stop, reset_num_timesteps=False)

    assert resumed_mix == straight_mix[stop:] and all(real == 0.25 for _, real in resumed_mix)
    counters = ("num_timesteps", "_n_updates", "_iteration", "_iteration_start_step")
    assert [getattr(resumed, name) for name in counters] == [getattr(straight, name) for name in counters]
    # the same random streams and GRU states: the same weights, bit for bit, on the CPU
    assert all(th.equal(a, b) for a, b in zip(_weights(straight), _weights(resumed)))


def test_checkpoints_and_the_zoo_save_the_buffer(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    assert model.replay_buffer is None
    with pytest.raises(ValueError, match="no buffered data to save yet"):
        model.save_replay_buffer(tmp_path / "early.pkl")
    model.learn(20, callback=CheckpointCallback(save_freq=20, save_path=str(tmp_path), save_replay_buffer=True))
    assert (tmp_path / "rl_model_replay_buffer_20_steps.pkl").is_file()
    # rl_zoo3's --save-replay-buffer, and its -i (continue training) that loads replay_buffer.pkl
    manager = SimpleNamespace(save_path=str(tmp_path), env_name="Pendulum-v1", save_replay_buffer=True, normalize=False)
    ExperimentManager.save_trained_model(manager, model)  # type: ignore[arg-type]
    loaded = MoDAP.load(tmp_path / "Pendulum-v1.zip", dataset=dataset)
    loaded.load_replay_buffer(tmp_path / "replay_buffer.pkl", truncate_last_traj=True)
    assert loaded.model_buffer is not None and len(loaded.model_buffer) == len(model.model_buffer)
    assert th.equal(loaded.model_buffer.storage["rewards"], model.model_buffer.storage["rewards"])


def test_load_replay_buffer_errors(dataset, tmp_path):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    with pytest.raises(FileNotFoundError, match="No replay buffer"):
        model.load_replay_buffer(tmp_path / "missing.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"is not a buffer written by MoDAP\.save_replay_buffer"):
        model.load_replay_buffer(tmp_path / "junk.pkl")
    model.learn(4)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    other = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **{**TINY, "rollout_length": 2})
    with pytest.raises(ValueError, match="rollout_length=3"):
        other.load_replay_buffer(tmp_path / "buffer.pkl")
    # a buffer of another step than the model's is loaded with a warning (the resumed run would differ)
    model.save(tmp_path / "model.zip")
    model.learn(4, reset_num_timesteps=False)
    model.save_replay_buffer(tmp_path / "later.pkl")
    loaded = MoDAP.load(tmp_path / "model.zip", dataset=dataset)
    with pytest.warns(UserWarning, match="saved at step 8, the model is at step 4"):
        loaded.load_replay_buffer(tmp_path / "later.pkl")


def test_load_names_a_bad_device_and_passes_machine_errors_through(dataset, tmp_path, monkeypatch):
    model = MoDAP("MlpGruPolicy", "Pendulum-v1", dataset=dataset, **TINY)
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match="device='gpu' is not a torch device"):
        MoDAP.load(tmp_path / "model.zip", device="gpu")

    def out_of_memory(*args, **kwargs):
        raise MemoryError("no memory left")

    monkeypatch.setattr(OffPolicyAlgorithm, "load", out_of_memory)
    with pytest.raises(MemoryError, match="no memory left"):  # not "is it a zip written by save()?"
        MoDAP.load(tmp_path / "model.zip")


def test_check_offline_env_closes_the_env_it_makes(monkeypatch):
    from sb3_modap.common import offline_algorithm

    closed: list[bool] = []

    def make(*args, **kwargs):
        env = gym.make("Pendulum-v1")
        env.close = lambda: closed.append(True)  # type: ignore[method-assign]
        return env

    monkeypatch.setattr(offline_algorithm.gym, "spec", lambda env_id: SimpleNamespace(make=make))
    offline_algorithm.check_offline_env("Pendulum-v1")
    assert closed == [True]
