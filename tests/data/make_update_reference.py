"""Record the SAC update of a saved zip, with the checkout on PYTHONPATH: three updates on one fixed minibatch.

Usage: ``PYTHONPATH=. python make_update_reference.py <tests/data>/modap-<version>-pendulum``. It loads that version's
zip, draws a minibatch of segments from a fixed seed, runs ``train(3, 16)`` on it after ``torch.manual_seed(0)`` and
saves the minibatch, the logged losses (means over the three updates), the policy's parameters after them and the
commit of the checkout that ran them (``made_at``) in ``<prefix>-update.npz``. ``tests/test_policy_update.py``
replays them with today's code through :func:`train_on`.
"""

import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

import sb3_modap
from sb3_modap import MoDAP
from sb3_modap.common.type_aliases import SegmentSamples

BATCH_SIZE, UPDATES = 16, 3
LOSSES = ("actor_loss", "critic_loss", "ent_coef")


def fixed_minibatch(model: MoDAP, seed: int = 0) -> dict[str, np.ndarray]:
    """Segments of the model's shapes: some end early, some terminate; GRU start states drawn too."""
    rng = np.random.default_rng(seed)
    n, k = BATCH_SIZE, model.rollout_length
    obs_dim, action_dim = model.observation_space.shape[0], model.action_space.shape[0]
    hidden = model.policy.actor.encoder.gru.hidden_size
    masks, terminations = np.ones((n, k)), np.zeros((n, k))
    masks[:4, k - 1 :] = 0.0
    terminations[4:6, k - 1] = 1.0
    arrays = dict(
        observations=rng.uniform(-1, 1, (n, k + 1, obs_dim)),
        actions=rng.uniform(-1, 1, (n, k, action_dim)),
        previous_actions=rng.uniform(-1, 1, (n, action_dim)),
        rewards=rng.uniform(-8, 0, (n, k)),
        terminations=terminations,
        masks=masks,
        actor_hidden=rng.uniform(-0.5, 0.5, (n, hidden)),
        critic_hidden=rng.uniform(-0.5, 0.5, (n, hidden)),
    )
    return {name: value.astype(np.float32) for name, value in arrays.items()}


def train_on(model: MoDAP, arrays: dict[str, np.ndarray]) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """``UPDATES`` SAC updates, every one on this minibatch: the logged losses and the policy's parameters after."""
    batch = SegmentSamples(**{name: th.as_tensor(value) for name, value in arrays.items()})
    model._sample_batch = lambda _: batch  # type: ignore[method-assign]
    model.set_logger(Logger(None, []))
    th.manual_seed(0)
    model.train(UPDATES, BATCH_SIZE)
    logged: dict[str, Any] = {**model.logger.name_to_value, **getattr(model, "_device_records", {})}
    losses = {key: float(logged[f"train/{key}"]) for key in LOSSES}
    return losses, {name: value.detach().numpy().copy() for name, value in model.policy.state_dict().items()}


if __name__ == "__main__":
    warnings.filterwarnings("ignore")
    prefix = sys.argv[1]
    model = MoDAP.load(f"{prefix}.zip", device="cpu")
    arrays = fixed_minibatch(model)
    losses, params = train_on(model, arrays)
    checkout = Path(sb3_modap.__file__).parent  # the version's own number was not raised until its release
    made_at = subprocess.run(["git", "-C", checkout, "rev-parse", "HEAD"], check=True, capture_output=True, text=True)
    np.savez(
        f"{prefix}-update.npz", made_at=made_at.stdout.strip(), **{f"batch/{name}": value for name, value in arrays.items()},
        **{f"loss/{name}": value for name, value in losses.items()}, **{f"param/{n}": v for n, v in params.items()},
    )  # fmt: skip
    print(made_at.stdout.strip(), losses)
