"""Small policies, ensembles and data shared by the dynamics, rollout, buffer and diversity tests."""

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_modap.common.data import OfflineData
from sb3_modap.common.dynamics import DynamicsEnsemble
from sb3_modap.common.recurrent.policies import MlpGruPolicy
from sb3_modap.common.type_aliases import SegmentSamples

OBS_DIM, ACT_DIM = 3, 2
HIDDEN = 8


def make_policy(action_bound: float = 1.0) -> MlpGruPolicy:
    th.manual_seed(0)
    return MlpGruPolicy(
        spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        spaces.Box(-action_bound, action_bound, (ACT_DIM,), np.float32),
        lambda _: 3e-4,
        net_arch=[16],
        gru_hidden_size=HIDDEN,
    )


def make_start(obs: th.Tensor, seed: int = 0) -> SegmentSamples:
    """Start states: only ``observations[:, 0]``, ``previous_actions`` and the hidden states are read."""
    generator = th.Generator().manual_seed(seed)
    n = len(obs)
    return SegmentSamples(
        observations=obs[:, None].float(),
        actions=th.zeros(n, 1, ACT_DIM),
        previous_actions=th.rand(n, ACT_DIM, generator=generator) * 2 - 1,
        rewards=th.zeros(n, 1),
        terminations=th.zeros(n, 1),
        masks=th.ones(n, 1),
        actor_hidden=th.randn(n, HIDDEN, generator=generator),
        critic_hidden=th.randn(n, HIDDEN, generator=generator),
    )


def set_ranges(ensemble: DynamicsEnsemble, obs_range: float = 1e6, reward_range: tuple[float, float] = (-1e6, 1e6)) -> None:
    ensemble.obs_low.fill_(-obs_range)
    ensemble.obs_high.fill_(obs_range)
    ensemble.reward_low.fill_(reward_range[0])
    ensemble.reward_high.fill_(reward_range[1])
    ensemble.data_reward_mean.fill_(0.5 * (reward_range[0] + reward_range[1]))


def constant_ensemble(deltas: np.ndarray, rewards: np.ndarray, elites: list[int]) -> DynamicsEnsemble:
    """Members that predict a fixed ``next_obs - obs`` and reward each, with a negligible std (~1e-13)."""
    n_init = len(deltas)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=n_init, n_models=len(elites), net_arch=[8], device="cpu")
    with th.no_grad():
        ensemble.output_layer.weight.zero_()
        ensemble.output_layer.bias[:, 0, :OBS_DIM] = th.as_tensor(deltas, dtype=th.float32)
        ensemble.output_layer.bias[:, 0, OBS_DIM] = th.as_tensor(rewards, dtype=th.float32)
        ensemble.output_layer.bias[:, 0, OBS_DIM + 1 :] = -40.0
        ensemble.min_logstd.fill_(-30.0)
        ensemble.elite_indices.copy_(th.as_tensor(elites))
    set_ranges(ensemble)
    return ensemble


def random_ensemble() -> DynamicsEnsemble:
    th.manual_seed(1)
    ensemble = DynamicsEnsemble(OBS_DIM, ACT_DIM, n_init_models=4, n_models=3, net_arch=[16], device="cpu")
    set_ranges(ensemble, obs_range=10.0, reward_range=(-5.0, 5.0))
    return ensemble


def offline_data(obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray) -> OfflineData:
    n = len(rewards)
    f32 = np.float32
    return OfflineData(
        observations=obs.astype(f32),
        actions=actions.astype(f32),
        rewards=rewards.astype(f32),
        next_observations=next_obs.astype(f32),
        terminations=np.zeros(n, dtype=bool),
        truncations=np.zeros(n, dtype=bool),
        episode_index=np.zeros(n, dtype=np.int64),
        step_index=np.arange(n),
        episode_starts=np.array([0]),
        episode_lengths=np.array([n]),
    )


def load_script(path: Path) -> ModuleType:
    """A script that is not part of the package (a benchmark, a data maker), imported from its file."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
