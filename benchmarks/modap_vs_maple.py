"""MoDAP ("mi") against MAPLE-mode (frozen models, ``diversity_regularizer=None``) from one pre-trained ensemble.

Superseded by the benchmark suite, ``python -m sb3_modap.benchmark`` (``docs/benchmark.md``: several datasets,
seeds and a sweep, on Ray, resumable, with curves; ``--protocol cpu`` is this script's setting); kept for the
numbers recorded with it.

As in the paper, both methods start every seed from the same dynamics models. Prints a markdown table of
D4RL-normalised scores, wall time and updates/s, and writes it to ``benchmarks/results/modap_vs_maple.{md,json}``.

Make the dataset first (SAC behaviour policy trained here, about half an hour on 2 CPU cores)::

    python -m sb3_modap.collect --recipe d4rl --env Hopper-v5 --dataset-id local/hopper --train-steps 60000 \
        --checkpoint-freq 5000 --n-eval-episodes 5 --steps 100000 --datasets medium --n-trajectories

then::

    OMP_NUM_THREADS=1 python benchmarks/modap_vs_maple.py --dataset local/hopper/medium-v0 --env Hopper-v5
"""

from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_modap import MoDAP

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="local/hopper/medium-v0")
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=3000, help="policy gradient steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--rollout-batch-size", type=int, default=5000)
    parser.add_argument("--rollout-freq", type=int, default=250)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--gru-hidden-size", type=int, default=64)
    parser.add_argument("--dynamics-max-epochs", type=int, default=30)
    parser.add_argument("--diversity-coef", type=float, default=1.0)
    # the MI loss scores every elite on every elite's rollouts (n^2 x batch x k ensemble passes): kept small for CPUs
    parser.add_argument("--diversity-batch-size", type=int, default=256)
    parser.add_argument("--model-update-steps", type=int, default=20)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--output", default=os.path.join(RESULTS, "modap_vs_maple"))
    args = parser.parse_args()

    env = gym.make(args.env)
    common = dict(
        n_models=5,
        n_init_models=7,
        rollout_length=5,
        rollout_batch_size=args.rollout_batch_size,
        rollout_freq=args.rollout_freq,
        real_ratio=0.05,
        actor_bc_coef=0.0,
        actor_average_tau=0.0,
        diversity_coef=args.diversity_coef,
        diversity_batch_size=args.diversity_batch_size,
        model_update_steps=args.model_update_steps,
        policy_kwargs=dict(net_arch=args.net_arch, gru_hidden_size=args.gru_hidden_size),
        dynamics_kwargs=dict(net_arch=[200, 200, 200, 200], max_epochs=args.dynamics_max_epochs),
        device=args.device,
    )
    start = time.time()
    first = MoDAP("MlpGruPolicy", env, dataset=args.dataset, seed=0, **common)
    ensemble_path = args.output + "_ensemble.pt"
    if os.path.exists(ensemble_path):  # reuse the ensemble of an earlier run of the same benchmark
        first = MoDAP("MlpGruPolicy", env, dataset=args.dataset, seed=0, dynamics=ensemble_path, **common)
        summary = {"epochs": "(loaded)", "elite_indices": first.dynamics.elite_indices.cpu().numpy()}
    else:
        summary = first.pretrain_dynamics()
        os.makedirs(os.path.dirname(ensemble_path), exist_ok=True)
        first.dynamics.save(ensemble_path)
    pretrain_time = time.time() - start
    print(f"ensemble: {summary['epochs']} epochs in {pretrain_time:.0f} s, elites {summary['elite_indices'].tolist()}")
    ensemble = first.dynamics

    rows = []
    for name, regularizer in (("MoDAP (mi)", "mi"), ("MAPLE-mode (None)", None)):
        for seed in args.seeds:
            th.manual_seed(seed)
            model = MoDAP(
                "MlpGruPolicy",
                env,
                dataset=args.dataset,
                dynamics=ensemble,
                diversity_regularizer=regularizer,
                seed=seed,
                **common,
            )
            start = time.time()
            model.learn(args.steps, log_interval=0)
            wall = time.time() - start
            returns, _ = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, return_episode_rewards=True)
            score = model.normalized_score(np.mean(returns))
            row = dict(
                method=name,
                seed=seed,
                mean_return=float(np.mean(returns)),
                normalized_score=None if score is None else float(score),
                posterior_accuracy=model.dynamics_stats.get("posterior_accuracy"),
                wall_s=wall,
                updates_per_s=args.steps / wall,
            )
            print(row, flush=True)
            rows.append(row)

    lines = [
        f"MoDAP vs MAPLE-mode on `{args.dataset}` ({args.env}), {args.steps} gradient steps per run, "
        f"one ensemble pre-trained in {pretrain_time:.0f} s, device {first.device}",
        "",
        "| method | seed | return | normalised score | posterior accuracy | wall (s) | updates/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        score = "n/a" if r["normalized_score"] is None else f"{r['normalized_score']:.1f}"
        acc = "n/a" if r["posterior_accuracy"] is None else f"{r['posterior_accuracy']:.2f}"
        timing = f"{r['wall_s']:.0f} | {r['updates_per_s']:.1f}"
        lines.append(f"| {r['method']} | {r['seed']} | {r['mean_return']:.1f} | {score} | {acc} | {timing} |")
    table = "\n".join(lines)
    print(table)
    os.makedirs(os.path.dirname(args.output), exist_ok=True)
    with open(args.output + ".md", "w") as file:
        file.write(table + "\n")
    with open(args.output + ".json", "w") as file:
        json.dump({"args": vars(args), "pretrain_s": pretrain_time, "runs": rows}, file, indent=2)


if __name__ == "__main__":
    main()
