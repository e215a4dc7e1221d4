"""Make a small MoDAP zip with the checkout on PYTHONPATH, and the actions it takes on fixed observations."""

import sys
import warnings

import numpy as np

from sb3_modap import MoDAP, __version__

warnings.filterwarnings("ignore")
out = sys.argv[1]
model = MoDAP(
    "MlpGruPolicy", "Pendulum-v1", seed=0, device="cpu", n_models=2, n_init_models=3, rollout_length=3,
    rollout_batch_size=64, rollout_freq=25, batch_size=16, diversity_batch_size=16, model_update_steps=2,
    policy_kwargs=dict(net_arch=[16], gru_hidden_size=8), dynamics_kwargs=dict(net_arch=[16], max_epochs=1),
)  # fmt: skip
model.learn(50)
model.save(f"{out}.zip")
obs = np.random.default_rng(0).uniform(-1, 1, (6, 3, 3)).astype(np.float32)  # 6 steps of 3 envs
state, actions = None, []
for t in range(6):
    action, state = model.predict(obs[t], state=state, episode_start=np.array([t == 0, False, t == 3]), deterministic=True)
    actions.append(action)
np.savez(f"{out}.npz", observations=obs, actions=np.stack(actions), version=__version__)
print(__version__, np.stack(actions).ravel()[:4])
