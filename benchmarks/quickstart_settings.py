"""The README's quickstart (Pendulum, embedded dataset, 4,000 updates) with MoDAP's defaults and with the paper's
algorithm (``actor_bc_coef=0``, ``real_ratio=0.05``): normalised score over 10 evaluation episodes per seed::

    OMP_NUM_THREADS=1 python benchmarks/quickstart_settings.py --seeds 0 1
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_modap import MoDAP

SETTINGS = {"defaults": {}, "paper": dict(actor_bc_coef=0.0, actor_average_tau=0.0, real_ratio=0.05)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    args = parser.parse_args()
    print("| setting | seed | return | normalised | wall (s) | load |\n| --- | ---: | ---: | ---: | ---: | ---: |")
    for label in args.settings:
        for seed in args.seeds:
            env, start = gym.make("Pendulum-v1"), time.time()
            model = MoDAP(
                "MlpGruPolicy", env, dataset="sb3-modap/pendulum/medium-v0", n_models=3, n_init_models=4,
                rollout_batch_size=2000, rollout_freq=250, batch_size=128,
                policy_kwargs=dict(net_arch=[64, 64], gru_hidden_size=16),
                dynamics_kwargs=dict(net_arch=[64, 64], max_epochs=30), seed=seed, **SETTINGS[label],
            )  # fmt: skip
            model.learn(total_timesteps=4000)
            env.reset(seed=100)
            mean_return, _ = evaluate_policy(model, env, n_eval_episodes=10)
            score = model.normalized_score(mean_return)
            wall, load = time.time() - start, os.getloadavg()[0]
            print(f"| {label} | {seed} | {mean_return:.1f} | {score:.1f} | {wall:.0f} | {load:.2f} |", flush=True)


if __name__ == "__main__":
    main()
