"""Ensemble of probabilistic dynamics models, computed in one batched pass over all members."""

from __future__ import annotations

import copy
import itertools
import math
import os
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from sb3_modap.common.data import OfflineData


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied with one batched matmul.

    :param n_members: number of ensemble members
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
        # the same init as nn.Linear, member by member
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: ``(n_selected, batch, in_features)``
        :param members: indices of the members to apply (all when ``None``)
        :return: ``(n_selected, batch, out_features)``
        """
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        return th.baddbmm(bias, x, weight)


class DynamicsEnsemble(nn.Module):
    """
    Probabilistic ensemble predicting a diagonal Gaussian over ``[next_obs - obs, reward]`` from ``[obs, action]``.

    Inputs and targets are normalised with the training data's statistics; the log-std is soft-clamped between
    learned bounds (PETS). After :meth:`fit`, the ``n_models`` members with the lowest holdout MSE are the elites:
    every public method works on the elites unless ``members`` says otherwise.

    :param obs_dim: observation size
    :param action_dim: action size
    :param n_init_models: number of members trained
    :param n_models: number of elites kept
    :param net_arch: hidden layer sizes
    :param activation_fn: activation between layers
    :param learning_rate: Adam learning rate
    :param weight_decay: L2 penalty on the weights
    :param batch_size: minibatch size when fitting
    :param holdout_ratio: fraction of the data held out for early stopping and elite selection
    :param max_epochs: maximum number of epochs when fitting (``None``: until early stopping)
    :param max_epochs_since_update: stop after this many epochs with no member improving its holdout loss by 1%
    :param logstd_bound_coef: weight of the penalty that keeps the learned log-std bounds tight
    :param device: torch device (``"auto"`` picks CUDA when available)
    """

    input_mean: th.Tensor
    input_std: th.Tensor
    target_mean: th.Tensor
    target_std: th.Tensor
    obs_low: th.Tensor
    obs_high: th.Tensor
    reward_low: th.Tensor
    reward_high: th.Tensor
    elite_indices: th.Tensor
    holdout_mse: th.Tensor
    fitted: th.Tensor
    hidden_layers: nn.ModuleList
    output_layer: EnsembleLinear

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_init_models: int = 7,
        n_models: int = 5,
        net_arch: list[int] | tuple[int, ...] = (200, 200, 200, 200),
        activation_fn: type[nn.Module] = nn.SiLU,
        learning_rate: float = 1e-3,
        weight_decay: float = 7.5e-5,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_epochs: int | None = None,
        max_epochs_since_update: int = 5,
        logstd_bound_coef: float = 0.01,
        device: th.device | str = "auto",
    ):
        super().__init__()
        if not 0 < n_models <= n_init_models:
            raise ValueError(f"Need 0 < n_models <= n_init_models, got n_models={n_models}, n_init_models={n_init_models}")
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.n_init_models, self.n_models = n_init_models, n_models
        self.net_arch = list(net_arch)
        self.activation_fn = activation_fn
        self.learning_rate, self.weight_decay, self.batch_size = learning_rate, weight_decay, batch_size
        self.holdout_ratio, self.max_epochs, self.max_epochs_since_update = holdout_ratio, max_epochs, max_epochs_since_update
        self.logstd_bound_coef = logstd_bound_coef

        in_dim, out_dim = obs_dim + action_dim, obs_dim + 1
        sizes = [in_dim, *self.net_arch]
        self.hidden_layers = nn.ModuleList(EnsembleLinear(n_init_models, i, o) for i, o in itertools.pairwise(sizes))
        self.output_layer = EnsembleLinear(n_init_models, sizes[-1], 2 * out_dim)
        self.activation = activation_fn()
        self.max_logstd = nn.Parameter(th.full((1, 1, out_dim), 0.25))
        self.min_logstd = nn.Parameter(th.full((1, 1, out_dim), -5.0))

        for name, size in (("input", in_dim), ("target", out_dim)):
            self.register_buffer(f"{name}_mean", th.zeros(size))
            self.register_buffer(f"{name}_std", th.ones(size))
        # data ranges, used to clip rollouts
        self.register_buffer("obs_low", th.full((obs_dim,), -np.inf))
        self.register_buffer("obs_high", th.full((obs_dim,), np.inf))
        self.register_buffer("reward_low", th.tensor(-np.inf))
        self.register_buffer("reward_high", th.tensor(np.inf))
        self.register_buffer("elite_indices", th.arange(n_models))
        self.register_buffer("holdout_mse", th.full((n_init_models,), np.inf))
        self.register_buffer("fitted", th.tensor(False))
        self.holdout_indices: np.ndarray | None = None
        self.optimizer = self.make_optimizer()
        self.to(get_device(device))

    @property
    def device(self) -> th.device:
        return self.max_logstd.device

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    def make_optimizer(self, learning_rate: float | None = None) -> th.optim.Optimizer:
        """Adam with L2 weight decay on the layer weights only (not on biases or log-std bounds)."""
        weights = [layer.weight for layer in [*self.hidden_layers, self.output_layer]]
        others = [p for name, p in self.named_parameters() if not name.endswith("weight")]
        return th.optim.Adam(
            [{"params": weights, "weight_decay": self.weight_decay}, {"params": others, "weight_decay": 0.0}],
            lr=self.learning_rate if learning_rate is None else learning_rate,
        )

    def _constructor_kwargs(self) -> dict[str, Any]:
        return dict(
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            n_init_models=self.n_init_models,
            n_models=self.n_models,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            learning_rate=self.learning_rate,
            weight_decay=self.weight_decay,
            batch_size=self.batch_size,
            holdout_ratio=self.holdout_ratio,
            max_epochs=self.max_epochs,
            max_epochs_since_update=self.max_epochs_since_update,
            logstd_bound_coef=self.logstd_bound_coef,
        )

    # ------------------------------------------------------------------ forward passes
    def _members(self, members: th.Tensor | str | None) -> th.Tensor | None:
        if isinstance(members, str):
            if members == "all":
                return None
            if members == "elites":
                return self.elite_indices
            raise ValueError(f"members must be 'all', 'elites' or an index tensor, got {members!r}")
        return members

    def forward_normalized(
        self, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | str | None = "elites"
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Mean and log-std of the normalised target ``[next_obs - obs, reward]``.

        :param obs: ``(batch, obs_dim)`` shared by all members, or ``(n_selected, batch, obs_dim)``, one batch each
        :param actions: the actions, shaped like ``obs``
        :param members: ``"elites"``, ``"all"`` or an index tensor
        :return: ``(mean, logstd)``, each ``(n_selected, batch, obs_dim + 1)``
        """
        member_idx = self._members(members)
        n_selected = self.n_init_models if member_idx is None else len(member_idx)
        x = (th.cat([obs, actions], dim=-1) - self.input_mean) / self.input_std
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(n_selected, -1, -1)
        for layer in self.hidden_layers:
            x = self.activation(layer(x, member_idx))
        mean, logstd = self.output_layer(x, member_idx).chunk(2, dim=-1)
        logstd = self.max_logstd - F.softplus(self.max_logstd - logstd)
        logstd = self.min_logstd + F.softplus(logstd - self.min_logstd)
        return mean, logstd

    def normalize_target(self, obs: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> th.Tensor:
        target = th.cat([next_obs - obs, rewards.unsqueeze(-1)], dim=-1)
        return (target - self.target_mean) / self.target_std

    def denormalize_target(self, obs: th.Tensor, target: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Map a normalised target back to ``(next_obs, reward)`` in the data's units."""
        target = target * self.target_std + self.target_mean
        return obs + target[..., :-1], target[..., -1]

    def normalized_log_prob(self, target: th.Tensor, mean: th.Tensor, logstd: th.Tensor) -> th.Tensor:
        """Gaussian log-density of normalised targets, summed over dimensions: ``(..., batch)``."""
        return (-0.5 * ((target - mean) * th.exp(-logstd)) ** 2 - logstd - 0.5 * math.log(2 * math.pi)).sum(-1)

    def sample(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        members: th.Tensor | str | None = "elites",
        deterministic: bool = False,
        generator: th.Generator | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Reparameterised sample of the next observation and reward from every selected member.

        :return: ``(next_obs, reward, normalised_target)`` shaped ``(n_selected, batch, ...)``; gradients flow
            through the sample to the members' parameters
        """
        mean, logstd = self.forward_normalized(obs, actions, members)
        target = mean
        if not deterministic:
            noise = th.randn(mean.shape, device=mean.device, generator=generator, dtype=mean.dtype)
            target = mean + th.exp(logstd) * noise
        next_obs, reward = self.denormalize_target(obs, target)
        return next_obs, reward, target

    def nll_loss(
        self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor, members: th.Tensor | str | None
    ) -> th.Tensor:
        """
        Gaussian NLL of the data under each selected member, plus the log-std bound penalty.

        :param obs: ``(batch, obs_dim)`` shared, or ``(n_selected, batch, obs_dim)`` (one bootstrap batch each)
        :return: scalar loss, summed over members and averaged over samples and dimensions
        """
        mean, logstd = self.forward_normalized(obs, actions, members)
        target = self.normalize_target(obs, next_obs, rewards)
        nll = (((mean - target) * th.exp(-logstd)) ** 2 + 2 * logstd).mean(dim=(1, 2)).sum()
        return nll + self.logstd_bound_coef * (self.max_logstd.sum() - self.min_logstd.sum())

    # ------------------------------------------------------------------ fitting
    def set_normalizers(self, data: OfflineData) -> None:
        """Fit the input/target normalisers and the clipping ranges to the data."""
        inputs = np.concatenate([data.observations, data.actions], axis=1)
        targets = np.concatenate([data.next_observations - data.observations, data.rewards[:, None]], axis=1)

        def to(x: np.ndarray) -> th.Tensor:
            return th.as_tensor(x, device=self.device, dtype=th.float32)

        self.input_mean.copy_(to(inputs.mean(0)))
        self.input_std.copy_(to(np.maximum(inputs.std(0), 1e-6)))
        self.target_mean.copy_(to(targets.mean(0)))
        self.target_std.copy_(to(np.maximum(targets.std(0), 1e-6)))
        all_obs = np.concatenate([data.observations, data.next_observations])
        self.obs_low.copy_(to(all_obs.min(0)))
        self.obs_high.copy_(to(all_obs.max(0)))
        self.reward_low.copy_(to(data.rewards.min()))
        self.reward_high.copy_(to(data.rewards.max()))

    def _tensors(self, data: OfflineData, index: np.ndarray) -> tuple[th.Tensor, ...]:
        return tuple(
            th.as_tensor(arr[index], device=self.device)
            for arr in (data.observations, data.actions, data.next_observations, data.rewards)
        )

    @th.no_grad()
    def holdout_losses(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor) -> th.Tensor:
        """Per-member MSE of the mean prediction in normalised target units, on all members: ``(n_init_models,)``."""
        mse = th.zeros(self.n_init_models, device=self.device)
        for start in range(0, len(rewards), 8192):
            sl = slice(start, start + 8192)
            mean, _ = self.forward_normalized(obs[sl], actions[sl], "all")
            target = self.normalize_target(obs[sl], next_obs[sl], rewards[sl])
            mse += ((mean - target) ** 2).mean(-1).sum(-1)
        return mse / len(rewards)

    def fit(
        self,
        data: OfflineData,
        logger: Logger | None = None,
        progress_bar: bool = False,
        seed: int | None = None,
        verbose: int = 0,
    ) -> dict[str, Any]:
        """
        Train every member with the Gaussian NLL, stop early on the holdout loss, then pick the elites.

        Each member gets its own shuffling of the training split; each keeps the weights of its best holdout epoch.

        :param data: the offline transitions
        :param logger: SB3 logger receiving ``dynamics/holdout_mse`` and ``dynamics/train_nll`` every epoch
        :param progress_bar: show a progress bar over epochs
        :param seed: seed of the split and the shuffling
        :param verbose: print a line per epoch when > 0
        :return: ``epochs``, ``holdout_mse`` (per member), ``elite_indices``
        """
        rng = np.random.default_rng(seed)
        self.set_normalizers(data)
        n = data.n_transitions
        n_holdout = max(int(n * self.holdout_ratio), 1) if n > 1 else 0
        perm = rng.permutation(n)
        # kept (not saved) so that callers can re-evaluate the model on the data it never trained on
        self.holdout_indices = np.sort(perm[:n_holdout])
        holdout = self._tensors(data, perm[:n_holdout])
        train_idx = perm[n_holdout:] if n_holdout < n else perm
        train = self._tensors(data, train_idx)
        n_train = len(train_idx)

        best_mse = self.holdout_losses(*holdout)
        best_state = copy.deepcopy(self.state_dict())
        reference_mse = best_mse.clone()
        epochs_since_update, epoch = 0, 0
        bar = tqdm(desc="dynamics epochs", disable=not progress_bar, unit="epoch")
        self.train()
        while self.max_epochs is None or epoch < self.max_epochs:
            # one independent permutation per member: (n_init_models, n_train)
            order = th.as_tensor(np.argsort(rng.random((self.n_init_models, n_train)), axis=1), device=self.device)
            losses = []
            for start in range(0, n_train, self.batch_size):
                idx = order[:, start : start + self.batch_size]
                obs, actions, next_obs, rewards = (t[idx] for t in train)
                loss = self.nll_loss(obs, actions, next_obs, rewards, members="all")
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                losses.append(loss.item())
            epoch += 1
            mse = self.holdout_losses(*holdout)
            # each member keeps the weights of its lowest holdout MSE so far; only a 1% improvement resets the
            # early-stopping count (MBPO's rule), measured from the last such epoch
            improved = mse < best_mse
            if improved.any():
                self._keep_best(best_state, improved)
                best_mse = th.where(improved, mse, best_mse)
            significant = (reference_mse - mse) / reference_mse.clamp_min(1e-12) > 0.01
            if significant.any():
                reference_mse = th.where(significant, mse, reference_mse)
                epochs_since_update = 0
            else:
                epochs_since_update += 1
            if logger is not None:
                logger.record("dynamics/holdout_mse", float(mse.mean()))
                logger.record("dynamics/train_nll", float(np.mean(losses)) / self.n_init_models)
                logger.record("dynamics/epoch", epoch)
                logger.dump(step=epoch)
            if verbose > 0:
                print(f"dynamics epoch {epoch}: holdout mse {mse.cpu().numpy().round(4)}")
            bar.update(1)
            bar.set_postfix(holdout_mse=f"{float(mse.mean()):.4f}")
            if epochs_since_update >= self.max_epochs_since_update:
                break
        bar.close()
        self.load_state_dict(best_state)
        self.holdout_mse.copy_(best_mse)
        self.elite_indices.copy_(th.argsort(best_mse)[: self.n_models])
        self.fitted.fill_(True)
        self.eval()
        return {"epochs": epoch, "holdout_mse": best_mse.cpu().numpy(), "elite_indices": self.elite_indices.cpu().numpy()}

    def _keep_best(self, best_state: dict[str, th.Tensor], improved: th.Tensor) -> None:
        """Copy the improved members' current layer weights into ``best_state``."""
        for name, value in self.state_dict().items():
            if name.startswith(("hidden_layers", "output_layer")):
                best_state[name][improved] = value[improved]
            elif name in ("max_logstd", "min_logstd"):
                best_state[name].copy_(value)

    @th.no_grad()
    def evaluate_nll(self, data: OfflineData, indices: np.ndarray | None = None) -> float:
        """
        Mean negative log-likelihood per transition under the elites, in the data's units.

        :param data: the offline transitions
        :param indices: the transitions to use (all when ``None``; ``self.holdout_indices`` after :meth:`fit`)
        :return: the NLL averaged over elites and transitions
        """
        index = np.arange(data.n_transitions) if indices is None else np.asarray(indices)
        total = 0.0
        for start in range(0, len(index), 8192):
            sl = index[start : start + 8192]
            log_prob = self.log_prob(data.observations[sl], data.actions[sl], data.next_observations[sl], data.rewards[sl])
            total += float(-log_prob.mean(0).sum())
        return total / len(index)

    # ------------------------------------------------------------------ numpy inspection API
    def _as_tensor(self, x: np.ndarray | th.Tensor) -> th.Tensor:
        return th.as_tensor(np.asarray(x, dtype=np.float32) if not isinstance(x, th.Tensor) else x, device=self.device).float()

    @th.no_grad()
    def predict(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Each elite's Gaussian over ``[next_obs, reward]``, in the data's units.

        :param obs: ``(batch, obs_dim)``
        :param actions: ``(batch, action_dim)`` in the env's units
        :return: ``(mean, std)``, each ``(n_models, batch, obs_dim + 1)``
        """
        obs_t, act_t = self._as_tensor(obs), self._as_tensor(actions)
        mean, logstd = self.forward_normalized(obs_t, act_t)
        next_obs, reward = self.denormalize_target(obs_t, mean)
        std = th.exp(logstd) * self.target_std
        return th.cat([next_obs, reward.unsqueeze(-1)], -1).cpu().numpy(), std.cpu().numpy()

    @th.no_grad()
    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        """
        Log-density of the transitions under each elite, in the data's units.

        :return: ``(n_models, batch)``
        """
        obs_t = self._as_tensor(obs)
        mean, logstd = self.forward_normalized(obs_t, self._as_tensor(actions))
        target = self.normalize_target(obs_t, self._as_tensor(next_obs), self._as_tensor(rewards).reshape(-1))
        # change of variables from normalised to original units
        return (self.normalized_log_prob(target, mean, logstd) - th.log(self.target_std).sum()).cpu().numpy()

    # ------------------------------------------------------------------ save / load on its own
    def save(self, path: str) -> None:
        """Save the ensemble (weights, normalisers, elites and settings) to ``path`` with ``torch.save``."""
        kwargs = self._constructor_kwargs()
        kwargs["activation_fn"] = self.activation_fn.__name__
        th.save({"kwargs": kwargs, "state_dict": self.state_dict()}, path)

    @classmethod
    def load(cls, path: str, device: th.device | str = "auto") -> DynamicsEnsemble:
        """Load an ensemble written by :meth:`save`."""
        if not os.path.exists(path):
            raise FileNotFoundError(f"No dynamics ensemble at '{path}'")
        try:
            saved = th.load(path, map_location="cpu", weights_only=True)
            kwargs = dict(saved["kwargs"])
        except Exception as exc:
            raise ValueError(f"'{path}' is not a dynamics ensemble saved by DynamicsEnsemble.save(): {exc}") from exc
        kwargs["activation_fn"] = getattr(nn, kwargs["activation_fn"])
        ensemble = cls(**kwargs, device="cpu")
        ensemble.load_state_dict(saved["state_dict"])
        return ensemble.to(get_device(device))
