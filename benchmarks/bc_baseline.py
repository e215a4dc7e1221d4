"""Behaviour cloning on a Minari dataset: the level the learning curves are compared with ("BC reaches the data's").

A deterministic MLP policy (256x256, ReLU, tanh output in the dataset's action bounds) regresses the dataset's
actions (MSE, Adam 1e-3, batch 256), evaluated with deterministic actions in the dataset's env every
``--eval-freq`` steps (reset seeds 0-4 per evaluation, as the benchmark suite's seed-0 jobs). Writes
``results/bc_<dataset>.{md,json}``::

    OMP_NUM_THREADS=1 python benchmarks/bc_baseline.py --dataset local/hopper/medium-v0 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch as th
from torch import nn

from sb3_modap.common.data import load_offline_data
from sb3_modap.common.dataset_lookup import make_env_from_dataset, resolve_dataset

RESULTS = Path(__file__).resolve().parent / "results"


def evaluate(policy: nn.Module, env, low: th.Tensor, high: th.Tensor, episodes: int, seed: int) -> list[float]:
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            with th.no_grad():
                action = low + 0.5 * (policy(th.as_tensor(obs, dtype=th.float32)) + 1.0) * (high - low)
            obs, reward, terminated, truncated, _ = env.step(action.numpy())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-freq", type=int, default=5_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    args = parser.parse_args()
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    dataset = resolve_dataset(args.dataset)
    data = load_offline_data(dataset)
    env = make_env_from_dataset(dataset, eval_env=True)
    low, high = (th.as_tensor(bound, dtype=th.float32) for bound in (env.action_space.low, env.action_space.high))
    obs = th.as_tensor(data.observations)
    scaled_actions = (2.0 * (th.as_tensor(data.actions) - low) / (high - low) - 1.0).clamp(-0.999, 0.999)
    curves: dict[int, list[dict[str, float]]] = {}
    for seed in args.seeds:
        th.manual_seed(seed)
        rng = np.random.default_rng(seed)
        policy = nn.Sequential(
            nn.Linear(obs.shape[1], 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, low.numel()), nn.Tanh()
        )
        optimizer = th.optim.Adam(policy.parameters(), lr=1e-3)
        curves[seed] = []
        for step in range(args.steps + 1):
            if step % args.eval_freq == 0:
                returns = evaluate(policy, env, low, high, args.eval_episodes, seed)
                score = data.normalized_score(float(np.mean(returns)))
                curves[seed].append({"step": step, "mean_return": float(np.mean(returns)), "normalized_score": score})
                print(f"seed {seed} step {step}: return {np.mean(returns):.1f}, normalised {score}", flush=True)
            if step == args.steps:
                break
            index = th.as_tensor(rng.integers(0, len(obs), 256))
            loss = (policy(obs[index]) - scaled_actions[index]).square().mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    returns = np.add.reduceat(data.rewards, data.episode_starts)
    data_score = data.normalized_score(float(returns.mean()))
    steps = [point["step"] for point in curves[args.seeds[0]]]
    lines = [
        f"Behaviour cloning on `{args.dataset}` (behaviour data: normalised {data_score:.1f}); MLP 256x256, MSE, "
        f"batch 256, {args.eval_episodes} deterministic episodes per evaluation; load average {os.getloadavg()[0]:.2f}.",
        "",
        f"| seed | {' | '.join(map(str, steps))} |",
        f"| --- |{' ---: |' * len(steps)}",
    ]
    for seed, curve in curves.items():
        scores = " | ".join(f"{point['normalized_score']:.1f}" for point in curve)
        lines.append(f"| {seed} | {scores} |")
    table = "\n".join(lines) + "\n"
    print(table)
    name = args.dataset.replace("/", "-")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"bc_{name}.md").write_text(table)
    (RESULTS / f"bc_{name}.json").write_text(json.dumps({"args": vars(args), "data_score": data_score, "curves": curves}))


if __name__ == "__main__":
    main()
