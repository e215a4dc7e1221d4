# MoDAP hyperparameters for `python -m sb3_modap.train` (rl_zoo3 format), keyed by Gymnasium env id.
# n_timesteps counts policy gradient steps (training is offline); `dataset` is the Minari dataset id.
# Switch dataset from the command line:  -params dataset:"'mujoco/hopper/expert-v0'"
# `normalize` must stay False: the datasets hold raw observations.

# The embedded default: a small dataset shipped with sb3-modap; small, fast settings (a few minutes on 2 CPU cores).
# The paper's algorithm (real_ratio 0.05, no actor BC term, the trained actor acting): with the README quickstart's settings on this
# easy-to-model set it scores 86-91 normalised at 4k updates against 50-53 with MoDAP's defaults (data: 41.7;
# docs/results.md).
Pendulum-v1:
  n_timesteps: 5000
  policy: MlpGruPolicy
  dataset: sb3-modap/pendulum/medium-v0
  normalize: False
  learning_rate: 0.001
  batch_size: 128
  n_init_models: 7
  n_models: 5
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

# D4RL-style Minari datasets: the paper's sizes (5 of 7 models, k = 5, 256x256 policy, 4x200 models) with the setting
# measured to learn on D4RL-quality data (docs/results.md): half of each minibatch real (real_ratio 0.5) and the
# actor's behaviour-cloning term (actor_bc_coef 1.0, TD3+BC's alpha 1), acting with the actor's weights averaged
# over about 1,000 updates (actor_average_tau 0.001). The paper's own algorithm:
#   -params real_ratio:0.05 actor_bc_coef:0.0 actor_average_tau:0.0
# The entries of the other Gymnasium MuJoCo envs with a Minari mujoco/<env>/medium-v0 dataset reuse HalfCheetah's
# (<<: *d4rl) and change the dataset; the paper has no results on those envs, so their settings are a starting point.
# Hopper rolls each start out 50 steps, cut into k = 5 segments (the same model steps: 5,000 x 50 = 50,000 x 5): with
# 5-step rollouts from the data's states its policy falls after 50-90 steps (benchmarks/results/learning_diagnostics/REPORT.md).
Hopper-v5:
  n_timesteps: !!float 1e6
  policy: MlpGruPolicy
  dataset: mujoco/hopper/medium-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 7
  n_models: 5
  rollout_length: 5
  rollout_horizon: 50
  rollout_batch_size: 5000
  rollout_freq: 1000
  real_ratio: 0.5
  actor_bc_coef: 1.0
  actor_average_tau: 0.001
  diversity_regularizer: mi
  diversity_coef: 1.5
  model_update_steps: 50
  policy_kwargs:
    net_arch: [256, 256]
    gru_hidden_size: 128
  dynamics_kwargs:
    net_arch: [200, 200, 200, 200]
    max_epochs: null

HalfCheetah-v5: &d4rl
  n_timesteps: !!float 1e6
  policy: MlpGruPolicy
  dataset: mujoco/halfcheetah/medium-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 7
  n_models: 5
  rollout_length: 5
  rollout_batch_size: 50000
  rollout_freq: 1000
  real_ratio: 0.5
  actor_bc_coef: 1.0
  actor_average_tau: 0.001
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
  dataset: mujoco/walker2d/medium-v0
  normalize: False
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  n_init_models: 7
  n_models: 5
  rollout_length: 5
  rollout_batch_size: 50000
  rollout_freq: 1000
  real_ratio: 0.5
  actor_bc_coef: 1.0
  actor_average_tau: 0.001
  diversity_regularizer: mi
  diversity_coef: 1.5
  model_update_steps: 50
  policy_kwargs:
    net_arch: [256, 256]
    gru_hidden_size: 128
  dynamics_kwargs:
    net_arch: [200, 200, 200, 200]
    max_epochs: null

Ant-v5:
  <<: *d4rl
  dataset: mujoco/ant/medium-v0

Humanoid-v5:
  <<: *d4rl
  dataset: mujoco/humanoid/medium-v0

HumanoidStandup-v5:
  <<: *d4rl
  dataset: mujoco/humanoidstandup/medium-v0

Swimmer-v5:
  <<: *d4rl
  dataset: mujoco/swimmer/medium-v0

# Short-horizon or simple tasks: the same settings, fewer gradient steps.
InvertedPendulum-v5:
  <<: *d4rl
  n_timesteps: !!float 2e5
  dataset: mujoco/invertedpendulum/medium-v0

InvertedDoublePendulum-v5:
  <<: *d4rl
  n_timesteps: !!float 2e5
  dataset: mujoco/inverteddoublependulum/medium-v0

Reacher-v5:
  <<: *d4rl
  n_timesteps: !!float 2e5
  dataset: mujoco/reacher/medium-v0

Pusher-v5:
  <<: *d4rl
  n_timesteps: !!float 2e5
  dataset: mujoco/pusher/medium-v0
