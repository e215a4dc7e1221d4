"""Where an iteration's time goes at the benchmark suite's ``cpu`` protocol, MoDAP and MAPLE-mode, end to end.

Each method runs ``learn(--steps)`` from one pre-trained ensemble with the suite's ``cpu`` settings (1,000 rollout starts
x 50 model steps in 5-step segments, 128x128 networks, GRU 64, minibatch 128, 20 model-update steps) and the suite's
evaluation (``--eval-episodes`` real-env episodes every ``--eval-freq`` updates), under ``cProfile``. The parts are the
cumulative times of the package's own steps of the loop, so no method of MoDAP is replaced:

- SAC updates (``MoDAP.train``);
- model rollouts (``model_rollout``);
- the real data's GRU-state refresh (``OfflineSegmentBuffer.refresh_hidden``);
- the model update with its diagnostics (``MoDAP._update_dynamics``, which MAPLE-mode runs as a one-step probe);
- evaluation (SB3's ``evaluate_policy``).

cProfile adds a small cost to every Python call, so shares are what this measures, not absolute rates (the rates
without the profiler are printed beside). On a Hopper-v5 dataset, one torch thread::

    OMP_NUM_THREADS=1 python benchmarks/iteration_profile.py --dataset local/hopper-d4rl/medium-v0 --steps 2000

writes ``benchmarks/results/iteration_profile.{md,json}`` with the load averages.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor

from sb3_modap import MoDAP
from sb3_modap.benchmark.spec import METHODS, PROTOCOLS
from sb3_modap.common.dataset_lookup import make_env_from_dataset, resolve_dataset

RESULTS = Path(__file__).resolve().parent / "results"

# (label, file suffix, function name) of each part, as cProfile names them
PARTS = [
    ("SAC updates", "modap.py", "train"),
    ("model rollouts", "rollout.py", "model_rollout"),
    ("GRU-state refresh of the real data", "buffers.py", "refresh_hidden"),
    ("model update and diagnostics", "modap.py", "_update_dynamics"),
    ("evaluation", "evaluation.py", "evaluate_policy"),
]


def cumulative_seconds(stats: pstats.Stats) -> dict[str, float]:
    """Each part's cumulative time (the outermost calls: recursion counted once)."""
    found = dict.fromkeys((label for label, _, _ in PARTS), 0.0)
    for (filename, _, function), (_, _, _, cumulative, _) in stats.stats.items():  # type: ignore[attr-defined]
        for label, suffix, name in PARTS:
            if function == name and filename.endswith(suffix):
                found[label] += cumulative
    return found


def run(method: str, dataset_id: str, ensemble: str, steps: int, eval_freq: int, eval_episodes: int, profiled: bool):
    dataset = resolve_dataset(dataset_id)
    kwargs = {**PROTOCOLS["cpu"]["kwargs"], **METHODS[method]}
    kwargs.pop("dynamics_kwargs")
    model = MoDAP("MlpGruPolicy", make_env_from_dataset(dataset), dataset=dataset, dynamics=ensemble, seed=0, **kwargs)
    callback = EvalCallback(
        Monitor(make_env_from_dataset(dataset, eval_env=True)), n_eval_episodes=eval_episodes, eval_freq=eval_freq,
        verbose=0,
    )  # fmt: skip
    profiler = cProfile.Profile()
    start = time.perf_counter()
    if profiled:
        profiler.enable()
    model.learn(steps, callback=callback, log_interval=None)
    if profiled:
        profiler.disable()
    wall = time.perf_counter() - start
    return wall, cumulative_seconds(pstats.Stats(profiler)) if profiled else {}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="local/hopper-d4rl/medium-v0")
    parser.add_argument("--ensemble", help="a pre-trained ensemble (DynamicsEnsemble.save); default: fit one (cpu sizes)")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--methods", nargs="+", default=["mi", "maple"], choices=["mi", "maple"])
    args = parser.parse_args()
    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    ensemble = args.ensemble
    if ensemble is None:
        dataset = resolve_dataset(args.dataset)
        cpu = PROTOCOLS["cpu"]["kwargs"]
        fit = MoDAP(
            "MlpGruPolicy", make_env_from_dataset(dataset), dataset=dataset, seed=0, n_models=cpu["n_models"],
            n_init_models=cpu["n_init_models"], dynamics_kwargs=cpu["dynamics_kwargs"],
        )  # fmt: skip
        fit.pretrain_dynamics()
        ensemble = str(RESULTS / "iteration_profile_ensemble.pt")
        fit.dynamics.save(ensemble)
    loads, rows = [os.getloadavg()[0]], {}
    for method in args.methods:
        settings = (args.dataset, ensemble, args.steps, args.eval_freq, args.eval_episodes)
        plain_wall, _ = run(method, *settings, profiled=False)
        wall, parts = run(method, *settings, profiled=True)
        loads.append(os.getloadavg()[0])
        rows[method] = {"updates_per_s": args.steps / plain_wall, "profiled_wall_s": wall, "parts_s": parts}
        print(method, json.dumps(rows[method]), flush=True)
    labels = [label for label, _, _ in PARTS]
    lines = [
        f"Share of an iteration's wall time at the `cpu` protocol on `{args.dataset}`, `learn({args.steps})` with "
        f"{args.eval_episodes} evaluation episodes every {args.eval_freq} updates, one torch thread, under cProfile; "
        f"load average {min(loads):.2f}-{max(loads):.2f}.",
        "",
        "| part | " + " | ".join(METHOD_NAMES[m] for m in rows) + " |",
        "| --- | " + " | ".join("---:" for _ in rows) + " |",
    ]
    for label in labels:
        cells = [f"{100 * row['parts_s'][label] / row['profiled_wall_s']:.1f}%" for row in rows.values()]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    rest = [1 - sum(row["parts_s"].values()) / row["profiled_wall_s"] for row in rows.values()]
    lines.append("| the rest (sampling, callbacks, logging) | " + " | ".join(f"{100 * r:.1f}%" for r in rest) + " |")
    lines.append("| updates/s without the profiler | " + " | ".join(f"{r['updates_per_s']:.1f}" for r in rows.values()) + " |")
    table = "\n".join(lines) + "\n"
    print(table)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "iteration_profile.md").write_text(table)
    (RESULTS / "iteration_profile.json").write_text(json.dumps({"args": vars(args), "loads": loads, "rows": rows}, indent=2))


METHOD_NAMES = {"mi": "MoDAP", "maple": "MAPLE-mode"}

if __name__ == "__main__":
    main()
