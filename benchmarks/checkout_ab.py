"""Updates/s of this checkout against another one (today's code against a baseline), alternated in one run.

Each round runs, in a fresh process for each checkout in turn (``PYTHONPATH`` set to it), at the suite's ``cpu``
protocol sizes on synthetic Hopper-shaped data, one torch thread:

- ``sac``: ``model.train(1, 128)`` after ``learn()`` filled the model buffer (the policy update alone);
- ``maple`` and ``mi``: ``learn(2000)`` end to end (two iterations: rollouts of 1,000 starts x 50 steps, the real-data
  GRU refresh, 2,000 policy updates, the model update or its probe), gradient steps per second of wall time.

The ratio is taken per round (the two processes run back to back, under the same load) and the median reported.

    python benchmarks/checkout_ab.py --baseline ../baseline-checkout [--rounds 3]

writes ``benchmarks/results/checkout_ab.{md,json}`` with the load averages.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"
HERE = Path(__file__).resolve().parents[1]

# run inside each checkout: only public API that every version since 0.1.0 has
WORKER = r"""
import json, os, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np, torch as th, minari
from minari.data_collector import EpisodeBuffer
th.set_num_threads(1)
from sb3_modap import MoDAP
rng = np.random.default_rng(0)
buffers = []
for i in range(40):
    obs = 0.1 * rng.normal(size=(251, 11)); obs[:, 0] += 1.25
    buffers.append(EpisodeBuffer(id=i, observations=obs.astype(np.float32),
        actions=rng.uniform(-1, 1, (250, 3)).astype(np.float32), rewards=rng.normal(1.0, 0.1, 250),
        terminations=np.zeros(250, bool), truncations=np.eye(250, dtype=bool)[-1], infos={}))
name = f"bench/hopper/ab{os.getpid()}-v0"
dataset = minari.create_dataset_from_buffers(name, buffers, env="Hopper-v5", algorithm_name="synthetic")
cpu = dict(n_models=5, n_init_models=7, rollout_length=5, rollout_horizon=50, rollout_batch_size=1000,
           rollout_freq=1000, real_ratio=0.05, batch_size=128, diversity_batch_size=256, model_update_steps=20,
           policy_kwargs=dict(net_arch=[128, 128], gru_hidden_size=64),
           dynamics_kwargs=dict(net_arch=[200, 200, 200, 200], max_epochs=1), seed=0, device="cpu")
out = {}
for method, regularizer, penalty in (("maple", None, 0.25), ("mi", "mi", 0.0)):
    model = MoDAP("MlpGruPolicy", "Hopper-v5", dataset=dataset, diversity_regularizer=regularizer,
                  uncertainty_penalty=penalty, **cpu)
    model.pretrain_dynamics()
    start = time.perf_counter(); model.learn(2000); out[method] = 2000 / (time.perf_counter() - start)
    if method == "maple":
        model.train(10, 128)
        best = 0.0
        for _ in range(3):
            start = time.perf_counter(); model.train(50, 128); best = max(best, 50 / (time.perf_counter() - start))
        out["sac"] = best
minari.delete_dataset(name)
out["load"] = os.getloadavg()[0]
print("RESULT " + json.dumps(out))
"""


def measure(checkout: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS="1", MINARI_DATASETS_PATH=tempfile.mkdtemp())
    done = subprocess.run([sys.executable, "-c", WORKER], cwd=checkout, env=env, capture_output=True, text=True, check=True)
    line = next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="a checkout of the code to compare with (git worktree add)")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    baseline = Path(args.baseline).resolve()
    rounds = []
    for index in range(args.rounds):
        pair = {"baseline": measure(baseline), "this": measure(HERE)}
        rounds.append(pair)
        print(f"round {index}: {pair}", flush=True)
    keys = ("sac", "maple", "mi")
    median = {key: sorted(r["this"][key] / r["baseline"][key] for r in rounds)[len(rounds) // 2] for key in keys}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=baseline, capture_output=True, text=True).stdout
    loads = ", ".join(f"{r[side]['load']:.2f}" for r in rounds for side in ("baseline", "this"))
    lines = [
        f"Updates/s at the `cpu` protocol's sizes, one thread, this checkout against `{baseline.name}` "
        f"({commit.strip()}), {args.rounds} alternated rounds; load averages {loads}.",
        "",
        "| part | baseline (median) | this (median) | ratio (median of rounds) |",
        "| --- | ---: | ---: | ---: |",
    ]
    labels = {"sac": "SAC update alone", "maple": "MAPLE-mode end to end", "mi": "MoDAP end to end"}
    for key in keys:
        base = sorted(r["baseline"][key] for r in rounds)[len(rounds) // 2]
        this = sorted(r["this"][key] for r in rounds)[len(rounds) // 2]
        lines.append(f"| {labels[key]} | {base:.1f} | {this:.1f} | {median[key]:.2f}x |")
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "checkout_ab.md").write_text("\n".join(lines) + "\n")
    (RESULTS_DIR / "checkout_ab.json").write_text(json.dumps({"rounds": rounds, "median_ratio": median}, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
