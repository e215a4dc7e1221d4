"""Updates/s of this checkout against another one (today's code against a baseline), alternated in one run.

Each round runs, in a fresh process for each checkout in turn (``PYTHONPATH`` set to it), at the suite's ``cpu``
protocol sizes on synthetic Hopper-shaped data, one torch thread:

- ``sac``: ``model.train(1, 128)`` after ``learn()`` filled the model buffer (the policy update alone);
- ``ops``: the top-level aten operations of one SAC update (torch.profiler), a count that no load changes;
- ``maple`` and ``mi``: ``learn(2000)`` end to end (two iterations: rollouts of 1,000 starts x 50 steps, the real-data
  GRU refresh, 2,000 policy updates, the model update or its probe), gradient steps per second of wall time.

The ratio is taken per round: the two checkouts run back to back, in the order baseline, this, then this, baseline in
the next round (ABBA), so that a load that drifts during a round shows as disagreeing rounds. Every round's ratios
and load averages are reported beside their median; a round whose two load averages differ by more than 0.5 is
flagged, as its ratio measures the load as much as the code.

    python benchmarks/checkout_ab.py --baseline ../baseline-checkout [--rounds 3]
    python benchmarks/checkout_ab.py --baseline ../baseline-checkout --report-only   # the table again, from the JSON

writes ``benchmarks/results/checkout_ab.{md,json}`` with the load averages.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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
import inspect
if "actor_bc_coef" in inspect.signature(MoDAP).parameters:  # the paper's update in every version: no BC term
    cpu["actor_bc_coef"] = 0.0
if "actor_average_tau" in inspect.signature(MoDAP).parameters:  # nor an averaged actor
    cpu["actor_average_tau"] = 0.0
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
        # the update's top-level aten operations: a count that no load changes
        from torch.profiler import ProfilerActivity, profile
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model.train(10, 128)
        out["ops"] = sum(1 for e in prof.events() if e.name.startswith("aten::")
                         and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))) / 10
minari.delete_dataset(name)
out["load"] = os.getloadavg()[0]
print("RESULT " + json.dumps(out))
"""


def measure(checkout: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(checkout), OMP_NUM_THREADS="1", MINARI_DATASETS_PATH=tempfile.mkdtemp())
    done = subprocess.run([sys.executable, "-c", WORKER], cwd=checkout, env=env, capture_output=True, text=True, check=True)
    line = next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def report(rounds: list[dict[str, dict[str, float]]], baseline: Path) -> str:
    keys = ("sac", "maple", "mi")
    labels = {"sac": "SAC update alone", "maple": "MAPLE-mode end to end", "mi": "MoDAP end to end"}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=baseline, capture_output=True, text=True).stdout
    head = " | ".join(f"round {i} ({r['baseline']['load']:.2f} / {r['this']['load']:.2f})" for i, r in enumerate(rounds))
    lines = [
        f"Updates/s at the `cpu` protocol's sizes, one thread, this checkout against `{baseline.name}` "
        f"({commit.strip()}); per round: this / baseline, with the load averages (baseline / this).",
        "",
        f"| part | {head} | median |",
        f"| --- | {' | '.join(['---:'] * len(rounds))} | ---: |",
    ]
    for key in keys:
        ratios = [r["this"][key] / r["baseline"][key] for r in rounds]
        cells = [
            f"{ratio:.2f}x ({r['this'][key]:.1f} / {r['baseline'][key]:.1f})"
            + (" (load moved)" if abs(r["this"]["load"] - r["baseline"]["load"]) > 0.5 else "")
            for ratio, r in zip(ratios, rounds)
        ]
        lines.append(f"| {labels[key]} | {' | '.join(cells)} | {statistics.median(ratios):.2f}x |")
    if all("ops" in r["this"] and "ops" in r["baseline"] for r in rounds):
        this, base = rounds[0]["this"]["ops"], rounds[0]["baseline"]["ops"]
        lines += ["", f"Top-level aten operations per SAC update (no load changes them): {this:.0f} against {base:.0f}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="a checkout of the code to compare with (git worktree add)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--report-only", action="store_true", help="write the table again from the saved rounds")
    args = parser.parse_args()
    baseline = Path(args.baseline).resolve()
    saved = RESULTS_DIR / "checkout_ab.json"
    if args.report_only:
        rounds = json.loads(saved.read_text())["rounds"]
    else:
        rounds = []
        for index in range(args.rounds):
            order = ("baseline", "this") if index % 2 == 0 else ("this", "baseline")
            pair = {side: measure(baseline if side == "baseline" else HERE) for side in order}
            rounds.append(pair)
            print(f"round {index}: {pair}", flush=True)
    text = report(rounds, baseline)
    RESULTS_DIR.mkdir(exist_ok=True)
    (RESULTS_DIR / "checkout_ab.md").write_text(text)
    saved.write_text(json.dumps({"rounds": rounds, "baseline": str(baseline)}, indent=1))
    print(text)


if __name__ == "__main__":
    main()
