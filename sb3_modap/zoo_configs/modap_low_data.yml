# MoDAP for NeoRL-like low-data runs (rl_zoo3 format): 10 elites of 15 models, as the paper's NeoRL experiments.
# Use it with:  python -m sb3_modap.train --algo modap --env Hopper-v5 --conf-file zoo_configs/modap_low_data.yml
# NeoRL itself is not on Minari: the MuJoCo entries point at the 100-trajectory medium subsets that sb3-modap's
# D4RL-style recipe writes, e.g. for Hopper:
#   python -m sb3_modap.collect --recipe d4rl --env Hopper-v5 --dataset-id local/hopper --datasets medium --n-trajectories 100
# (local/hopper/medium-100traj-v0; switch with -params dataset:"'local/hopper/medium-10traj-v0'").
# The paper's algorithm as it ran there (real_ratio 0.05, no actor BC term), not the D4RL entries' measured setting
# (modap.yml): nothing is measured here on low data. n_timesteps counts policy gradient steps. `normalize` must stay
# False: the datasets hold raw observations.

# A quick try of the 10-of-15 setting on the embedded dataset (a few minutes on 2 CPU cores).
Pendulum-v1:
  n_timesteps: 5000
  policy: MlpGruPolicy
  dataset: sb3-modap/pendulum/medium-v0
  normalize: False
  learning_rate: 0.001
  batch_size: 128
  n_init_models: 15
  n_models: 10
  rollout_length: 5
  rollout_batch_size: 2000
  rollout_freq: 250
  real_ratio: 0.05
  actor_bc_coef: 0.0
  actor_average_tau: 0.0
  diversity_regularizer: mi
  diversity_coef: 1.5
  diversity_batch_size: 256
  model_update_steps: 10
  policy_kwargs:
    net_arch: [64, 64]
    gru_hidden_size: 32
  dynamics_kwargs:
    net_arch: [64, 64]
    max_epochs: 30

# NeoRL-like: 100 trajectories of a medium-quality policy.
Hopper-v5:
  n_timesteps: !!float 1e6
  policy: MlpGruPolicy
  dataset: local/hopper/medium-100traj-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 15
  n_models: 10
  rollout_length: 5
  rollout_batch_size: 50000
  rollout_freq: 1000
  real_ratio: 0.05
  actor_bc_coef: 0.0
  actor_average_tau: 0.0
  diversity_regularizer: mi
  diversity_coef: 1.5
  model_update_steps: 50
  policy_kwargs:
    net_arch: [256, 256]
    gru_hidden_size: 128
  dynamics_kwargs:
    net_arch: [200, 200, 200, 200]
    max_epochs: null

HalfCheetah-v5:
  n_timesteps: !!float 1e6
  policy: MlpGruPolicy
  dataset: local/halfcheetah/medium-100traj-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 15
  n_models: 10
  rollout_length: 5
  rollout_batch_size: 50000
  rollout_freq: 1000
  real_ratio: 0.05
  actor_bc_coef: 0.0
  actor_average_tau: 0.0
  diversity_regularizer: mi
  diversity_coef: 1.5
  model_update_steps: 50
  policy_kwargs:
    net_arch: [256, 256]
    gru_hidden_size: 128
  dynamics_kwargs:
    net_arch: [200, 200, 200, 200]
    max_epochs: null

Walker2d-v5:
  n_timesteps: !!float 1e6
  policy: MlpGruPolicy
  dataset: local/walker2d/medium-100traj-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 15
  n_models: 10
  rollout_length: 5
  rollout_batch_size: 50000
  rollout_freq: 1000
  real_ratio: 0.05
  actor_bc_coef: 0.0
  actor_average_tau: 0.0
  diversity_regularizer: mi
  diversity_coef: 1.5
  model_update_steps: 50
  policy_kwargs:
    net_arch: [256, 256]
    gru_hidden_size: 128
  dynamics_kwargs:
    net_arch: [200, 200, 200, 200]
    max_epochs: null
